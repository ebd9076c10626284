"""Typed settings: one declaration per setting (type, default, range, meaning).

Every configuration section (:mod:`qguide.core.config`) and every library settings object (for
example :class:`qguide.training.TrainSettings`) is a dataclass whose fields are declared with
:func:`setting`. The declaration is the only place that holds a setting's default, its allowed
range and its one-line meaning; ``qguide config``, ``--set``, the CLI flags' defaults and the
stage fingerprints are all derived from it.

This module imports nothing heavy (no NumPy, no torch): the CLI lists settings without loading
the numerical stack.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import numbers
import typing
from typing import Any

from qguide.core.errors import ConfigError

_MISSING = dataclasses.MISSING


def setting(default: Any, doc: str, *, ge: float | None = None, gt: float | None = None,
            le: float | None = None, lt: float | None = None, choices: tuple | None = None,
            inert: bool = False, items: tuple | None = None, table: dict | None = None) -> Any:
    """Declare one setting of a settings dataclass.

    Parameters
    ----------
    default : object
        The default value (lists are copied per instance).
    doc : str
        One line: what the setting means (shown by ``qguide config`` and ``--help``).
    ge, gt, le, lt : float, optional
        Bounds of a numeric value (``>=``, ``>``, ``<=``, ``<``). Strings allowed by ``choices``
        (for example ``"auto"``) bypass them.
    choices : tuple, optional
        The allowed values (for strings: the allowed words).
    inert : bool
        True for settings that do not change any result (worker counts, progress bars): they are
        left out of stage fingerprints, so a resumed run may change them.
    items : tuple, optional
        For list values: ``(lo, hi, length)`` bounds of every item (``None`` = unbounded) and
        the required length (``None`` = any).
    table : dict, optional
        For table (dict) values: entry name -> ``items`` bounds of that entry's list. A table
        given with some entries keeps the default of the others; an unknown entry is an error.
        ``None``: any entries (checked by the code that reads them).
    """
    meta = {"doc": doc, "ge": ge, "gt": gt, "le": le, "lt": lt, "choices": choices, "inert": inert,
            "items": items, "table": table}
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda d=default: copy.deepcopy(d), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def retune(base, name: str, default: Any) -> Any:
    """``base``'s declaration of ``name`` with another default: the same setting (meaning, range)
    where a subclass, such as a training recipe, starts from another value.

    Examples
    --------
    >>> from qguide.training.recipes import TrainSettings
    >>> @dataclasses.dataclass
    ... class Longer(TrainSettings):
    ...     epochs: int = retune(TrainSettings, "epochs", 50)
    >>> Longer().epochs, describe(Longer)[0]["doc"] == describe(TrainSettings)[0]["doc"]
    (50, True)
    """
    f = next((f for f in dataclasses.fields(base) if f.name == name), None)
    if f is None:
        raise KeyError(f"{base.__name__} declares no setting {name!r}")
    meta = dict(f.metadata)
    return setting(default, meta.pop("doc"), **meta)


def field_types(cls) -> dict[str, Any]:
    """Resolved type annotations of a settings dataclass."""
    return typing.get_type_hints(cls)


def _allowed_types(tp) -> tuple:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        out: tuple = ()
        for a in typing.get_args(tp):
            out += _allowed_types(a)
        return out
    if origin is list or tp is list:
        return (list,)
    if origin is dict or tp is dict:
        return (dict,)
    if tp is type(None):
        return (type(None),)
    return (tp,)


def _typename(types: tuple) -> str:
    names = {str: "a string", int: "an integer", float: "a number", bool: "true/false", list: "a list",
             dict: "a table", type(None): "none"}
    return " or ".join(dict.fromkeys(names.get(t, t.__name__) for t in types))


def coerce(cls, name: str, value: Any, where: str) -> Any:
    """Check (and coerce int -> float where a float is declared) one value of field ``name``."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if name not in fields:
        raise ConfigError(f"{where}: unknown key {name!r}")
    types = _allowed_types(field_types(cls)[name])
    key = f"{where}"
    if isinstance(value, bool) and bool not in types:
        raise ConfigError(f"{key} must be {_typename(types)}, got {value!r}")
    if float in types and isinstance(value, int) and not isinstance(value, bool) and int not in types:
        value = float(value)
    if not isinstance(value, types):
        raise ConfigError(f"{key} must be {_typename(types)}, got {value!r}")
    if isinstance(value, dict):
        return _check_table(fields[name], value, key)
    _check_range(fields[name].metadata, value, key)
    return value


def _check_table(f: dataclasses.Field, value: dict, key: str) -> dict:
    """A table value: its declared entries (the defaults of those not given), each checked."""
    spec = f.metadata.get("table")
    if spec is None:
        return copy.deepcopy(value)
    out = copy.deepcopy(f.default_factory())  # type: ignore[misc]
    for name, v in value.items():
        if name not in spec:
            hint = difflib.get_close_matches(str(name), list(spec), n=1)
            raise ConfigError(f"{key}: unknown entry {name!r}" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                              + f"; known: {', '.join(spec)}")
        if not isinstance(v, list):
            raise ConfigError(f"{key}.{name} must be a list, got {v!r}")
        _check_range({"items": spec[name]}, v, f"{key}.{name}")
        out[name] = copy.deepcopy(v)
    return out


def _check_range(meta, value: Any, key: str) -> None:
    choices = meta.get("choices")
    if isinstance(value, str):
        if choices is not None and value not in choices:
            raise ConfigError(f"{key} must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return
    if isinstance(value, list):
        items = meta.get("items")
        if items is not None:
            lo, hi, n = items
            if n is not None and len(value) not in (0, n):
                raise ConfigError(f"{key} must be a list of {n} values (or empty), got {value!r}")
            for v in value:
                if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) \
                        or (lo is not None and v < lo) or (hi is not None and v > hi):
                    raise ConfigError(f"{key}: every item must be a number in [{lo}, {hi}], got {v!r}")
        return
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return
    if not math.isfinite(value):
        raise ConfigError(f"{key} must be finite, got {value!r}")
    for bound, ok, word in (("ge", lambda v, b: v >= b, ">="), ("gt", lambda v, b: v > b, ">"),
                            ("le", lambda v, b: v <= b, "<="), ("lt", lambda v, b: v < b, "<")):
        b = meta.get(bound)
        if b is not None and not ok(value, b):
            raise ConfigError(f"{key} must be {word} {b:g}, got {value!r}")


def validate_settings(obj, prefix: str = "") -> None:
    """Check every field of a settings dataclass instance against its declaration."""
    for f in dataclasses.fields(obj):
        coerced = coerce(type(obj), f.name, getattr(obj, f.name), f"{prefix}{f.name}")
        object.__setattr__(obj, f.name, coerced)


def describe(cls) -> list[dict]:
    """One row per field: name, type, default, range and meaning (for ``qguide config``)."""
    rows = []
    hints = field_types(cls)
    for f in dataclasses.fields(cls):
        m = f.metadata
        default = f.default if f.default is not _MISSING else f.default_factory()  # type: ignore[misc]
        rows.append({"name": f.name, "type": _typename(_allowed_types(hints[f.name])), "default": default,
                     "range": range_text(m), "doc": m.get("doc", ""), "inert": bool(m.get("inert"))})
    return rows


def range_text(meta) -> str:
    parts = []
    if meta.get("choices"):
        parts.append("|".join(map(str, meta["choices"])))
    lo = meta.get("ge") if meta.get("ge") is not None else meta.get("gt")
    hi = meta.get("le") if meta.get("le") is not None else meta.get("lt")
    if lo is not None or hi is not None:
        lb = "[" if meta.get("ge") is not None else "("
        rb = "]" if meta.get("le") is not None else ")"
        parts.append(f"{lb}{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}{rb}")
    if meta.get("items"):
        lo, hi, n = meta["items"]
        parts.append(f"items in [{lo}, {hi}]" + (f", {n} values" if n else ""))
    if meta.get("table"):
        parts.append("entries " + ", ".join(meta["table"]))
    return ", ".join(parts)


def result_fields(obj) -> dict[str, Any]:
    """The fields of ``obj`` that can change a result (``inert`` ones left out)."""
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if not f.metadata.get("inert")}
