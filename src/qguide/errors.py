"""Errors that reach the user as one clear line.

Every check of user input (files, parameters, configuration) raises :class:`QGuideError`
(or a subclass) with a message that names the file or parameter and the problem. The CLI turns
it into one line on stderr and exit code 2; ``--debug`` shows the traceback.
"""

from __future__ import annotations


class QGuideError(ValueError):
    """A user error: bad input file, bad parameter, bad configuration."""


class DataError(QGuideError):
    """A dataset file is missing, unreadable, or holds values that cannot be depth."""


class ConfigError(QGuideError):
    """A configuration or parameter is invalid."""
