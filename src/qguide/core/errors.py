"""Errors that reach the user as one clear line.

Every check of user input (files, parameters, configuration) raises :class:`QGuideError`
(or a subclass) with a message that names the file or parameter and the problem. The CLI turns
it into one line on stderr and exit code 2; ``--debug`` shows the traceback.

The classes follow the built-in convention: a value that is out of range or malformed is a
:class:`ValueError` (every class here is one); a value of the wrong type is also a
:class:`TypeError` (:class:`QGuideTypeError`, :class:`ConfigTypeError`), so both
``except ValueError`` and ``except TypeError`` catch it.
"""

from __future__ import annotations


class QGuideError(ValueError):
    """A user error: bad input file, bad parameter, bad configuration."""


class DataError(QGuideError):
    """A dataset file is missing, unreadable, or holds values that cannot be depth."""


class ConfigError(QGuideError):
    """A configuration or parameter is invalid."""


class QGuideTypeError(QGuideError, TypeError):
    """A user error where a value has the wrong type (also a :class:`TypeError`)."""


class ConfigTypeError(ConfigError, QGuideTypeError):
    """A parameter or configuration value of the wrong type (a ConfigError and a TypeError)."""


__all__ = ["ConfigError", "ConfigTypeError", "DataError", "QGuideError", "QGuideTypeError"]
