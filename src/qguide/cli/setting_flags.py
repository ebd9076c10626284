"""CLI flags derived from setting declarations: one place for a flag's type, default, range and help.

Every problem flag of every command (``--budget``, ``--depth-threshold``, ``--seed``, ``--metric``,
``--J``, ``--sigma``, ``--grid-fraction``, ``--device``, ...) is added by
:func:`add_setting_flag` from the :func:`qguide.core.settings.setting` declaration of its
configuration key (``"sampling.budget"``): the declaration holds the default, the range checked
at parse time (one line, exit 2: :class:`qguide.cli.argtypes.OneLineParser`), the metavar (the
field's name) and the help text, so none of them is written twice. A command whose default
differs from the configuration's on purpose passes ``default=`` with a comment saying why.
``qguide train``'s flags come from whole settings dataclasses (:func:`add_settings_flags`).

The declarations are read through ``dataclasses.fields`` and their metadata (not by the
position of a key in :mod:`qguide.core.config`), and each flag records the declaration it came from
(``action.setting``: ``(dataclass, field name)``), which the tests compare with the declaration.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from typing import Any, Callable

from qguide.core.settings import field_types, range_text
from qguide.cli.argtypes import MAX_SEED, count, number

__all__ = ["FROM_SETTING", "add_setting_flag", "add_settings_flags", "declaration", "setting_type",
           "settings_from_args"]

#: the default of :func:`add_setting_flag`: the declared default
FROM_SETTING: Any = object()


def declaration(key: str) -> tuple[type, dataclasses.Field]:
    """``(section dataclass, field)`` of a configuration key such as ``"sampling.budget"``, or of a
    key of a source, ``"data.sources.depth_scale"`` (:class:`qguide.data.sources.Source`)."""
    from qguide.core.config import SECTIONS

    sec, _, name = key.partition(".")
    cls = SECTIONS.get(sec)
    if key.startswith("data.sources."):
        from qguide.data.sources import Source

        cls, name = Source, key[len("data.sources."):]
    fields = {f.name: f for f in dataclasses.fields(cls)} if cls is not None else {}
    if name not in fields:
        raise KeyError(f"no setting {key!r} is declared (qguide config lists them)")
    return cls, fields[name]


def _default(f: dataclasses.Field) -> Any:
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]


def _int_type(meta) -> Callable[[str], int]:
    lo = meta.get("ge") if meta.get("ge") is not None else (None if meta.get("gt") is None else meta["gt"] + 1)
    hi = meta.get("le") if meta.get("le") is not None else (None if meta.get("lt") is None else meta["lt"] - 1)
    return count(int(lo) if lo is not None else -MAX_SEED - 1, None if hi is None else int(hi))


def _float_type(meta, unit: str = "") -> Callable[[str], float]:
    lo = meta.get("ge") if meta.get("ge") is not None else meta.get("gt")
    hi = meta.get("le") if meta.get("le") is not None else meta.get("lt")
    return number(lo, hi, lo_open=meta.get("gt") is not None, hi_open=meta.get("lt") is not None, unit=unit)


def _with_words(parse, words: tuple) -> Callable[[str], Any]:
    """``parse``, or one of the declared words (``"auto"``) as it is."""

    def parse_or_word(text: str):
        if str(text).strip() in words:
            return str(text).strip()
        try:
            return parse(text)
        except argparse.ArgumentTypeError as exc:
            head, got, tail = str(exc).rpartition(", got ")
            alt = " or ".join(map(repr, words))
            raise argparse.ArgumentTypeError(f"{head}, or {alt}{got}{tail}" if got else f"{exc} (or {alt})") from None

    parse_or_word.__name__ = parse.__name__
    parse_or_word.range = f"{parse.range}, or {'|'.join(words)}"  # type: ignore[attr-defined]
    return parse_or_word


def _budget_type(meta) -> Callable[[str], Any]:
    """The command line tells a count (``154``) from a fraction (``0.01``), which the declared
    float cannot: :func:`~qguide.patterns._checks.parse_budget`, then the declared bounds."""
    from qguide.patterns._checks import parse_budget

    hi = meta.get("le") if meta.get("le") is not None else meta.get("lt")
    return _ranged(parse_budget, meta, parse_budget.range.replace(">= 1", f"in [1, {hi:g}]") if hi else None)


#: the unit a number setting's range is given in (presentation only: the value is the declared one)
_UNITS = {"sampling.depth_threshold": "m", "data.sources.depth_scale": "per metre", "sampling.sigma": "px",
          "sampling.smoothing": "px"}

#: settings whose command-line form is richer than their declared type
_CLI_TYPES: dict[str, Callable] = {"sampling.budget": _budget_type}


def setting_type(key: str, words: bool = True) -> Callable[[str], Any] | None:
    """The argparse type of key ``key``: its declared type with its declared range checked.

    ``words=False`` leaves out the declared words of a number setting (``sigma``'s ``"auto"``)
    for a command that has no validation split to choose by. ``None`` for a plain string (its
    words, if declared, become argparse ``choices``).
    """
    cls, f = declaration(key)
    meta = f.metadata
    if key in _CLI_TYPES:
        return _CLI_TYPES[key](meta)
    allowed = [a for a in (typing.get_args(field_types(cls)[f.name]) or (field_types(cls)[f.name],))
               if a is not type(None)]
    if int in allowed and bool not in allowed:
        parse = _int_type(meta)
    elif float in allowed:
        parse = _float_type(meta, _UNITS.get(key, ""))
    elif allowed == [str]:
        return None
    else:
        raise TypeError(f"setting {key!r} ({allowed}) has no command-line form")
    if str in allowed and meta.get("choices") and words:
        parse = _with_words(parse, tuple(meta["choices"]))
    return parse


def _help(meta, note: str = "", rng: str | None = None) -> str:
    rng = range_text(meta) if rng is None else rng
    text = meta.get("doc", "") + (f"; {rng}" if rng else "") + (f" ({note})" if note else "")
    return text.replace("%", "%%")


def add_setting_flag(parser, key: str, *flags: str, default: Any = FROM_SETTING, required: bool = False,
                     words: bool = True, note: str = "", **kwargs) -> argparse.Action:
    """Add the flag of setting ``key`` to ``parser``: type, default, range, metavar and help from
    its declaration.

    Parameters
    ----------
    parser : argparse.ArgumentParser or argument group
    key : str
        A configuration key, ``"section.name"`` (``qguide config`` lists them).
    *flags : str
        The option strings (default ``--name`` with ``-`` for ``_``, e.g. ``--depth-threshold``).
    default : object
        The declared default unless given: give it only where the command means another value
        (say why beside the call), e.g. ``None`` for "the model's".
    required : bool
        The flag must be given (no default then).
    words : bool
        Accept the declared words of a number setting (``"auto"``); False where the command
        cannot choose the value itself.
    note : str
        What the value means for this command, added to the declared help in parentheses
        (``{declared}`` there is replaced by the declared default).
    **kwargs
        ``dest`` and other :meth:`argparse.ArgumentParser.add_argument` options.

    Returns
    -------
    argparse.Action
        The flag, with ``setting`` = ``(dataclass, field name)`` and ``setting_default`` = whether
        its default is the declared one.
    """
    cls, f = declaration(key)
    meta = f.metadata
    kind = setting_type(key, words=words)
    flags = flags or ("--" + f.name.replace("_", "-"),)
    if kind is None and meta.get("choices"):
        kwargs.setdefault("choices", tuple(meta["choices"]))
    else:
        kwargs.setdefault("metavar", f.name.upper())
    if not words and meta.get("choices") and kind is not None:
        note = "; ".join(filter(None, (note, f"a number here, not {'/'.join(map(repr, meta['choices']))}")))
    declared = default is FROM_SETTING
    note = note.replace("{declared}", f"{_default(f):g}" if isinstance(_default(f), float) else str(_default(f)))
    opts = {"required": True} if required else {"default": _default(f) if declared else default}
    act = parser.add_argument(*flags, type=kind or str, help=_help(meta, note, getattr(kind, "range", None)),
                              **opts, **kwargs)
    act.setting = (cls, f.name)  # type: ignore[attr-defined]
    act.setting_default = declared and not required  # type: ignore[attr-defined]
    return act


# ---- whole settings dataclasses (qguide train) -----------------------------------------------
def _optional(convert):
    """An argparse type: ``none`` (any case) or an empty string -> None, else ``convert(text)``."""

    def parse(text: str):
        if text.strip().lower() in ("", "none"):
            return None
        try:
            return convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {convert.__name__} or 'none', got {text!r}") from None

    parse.__name__ = f"{convert.__name__} or none"
    return parse


def _ranged(kind, meta, rng: str | None = None):
    """``kind`` with the setting's declared bounds checked at parse time (``None`` passes through)."""
    bounds = range_text({k: meta.get(k) for k in ("ge", "gt", "le", "lt")})
    if kind is None or not bounds:
        return kind

    def parse(text: str):
        v = kind(text)
        if v is None or isinstance(v, str):
            return v
        lo_ok = (meta.get("ge") is None or v >= meta["ge"]) and (meta.get("gt") is None or v > meta["gt"])
        hi_ok = (meta.get("le") is None or v <= meta["le"]) and (meta.get("lt") is None or v < meta["lt"])
        if not (lo_ok and hi_ok and v == v):  # v == v: NaN is out of every range
            raise argparse.ArgumentTypeError(f"must be in {bounds}, got {text!r}")
        return v

    parse.__name__ = getattr(kind, "__name__", "value")
    parse.range = rng or bounds  # type: ignore[attr-defined]
    return parse


def _flag_type(tp):
    """(argparse type, is_bool) of a settings annotation: int, float, str, bool, or X | None."""
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if args:  # X | None
        return _optional(args[0]), False
    if tp is bool:
        return None, True
    return tp, False


def add_settings_flags(parser: argparse.ArgumentParser, cls) -> None:
    """Add one ``--name`` flag per field of the settings dataclass ``cls`` (defaults from it).

    Booleans get ``--name/--no-name``; ``X | None`` fields accept ``none``. Numeric values are
    range-checked at parse time against the setting's declared bounds, and again when the
    settings object is built (:func:`settings_from_args`).
    """
    hints = field_types(cls)
    group = parser.add_argument_group(f"training settings ({cls.__name__})")
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        meta = f.metadata
        kind, is_bool = _flag_type(hints[f.name])
        choices = meta.get("choices")
        allowed = [a for a in typing.get_args(hints[f.name]) if a is not type(None)]
        if str in allowed and choices and (int in allowed or float in allowed):  # a number or a word: 0 or "auto"
            kind = _with_words(_int_type(meta) if int in allowed else _float_type(meta), tuple(choices))
            choices = None
        if is_bool:
            act = group.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=f.default,
                                     help=_help(meta))
        else:
            act = group.add_argument(flag, dest=f.name, type=_ranged(kind, meta), default=f.default,
                                     choices=choices, help=_help(meta), metavar=f.name.upper())
        act.setting, act.setting_default = (cls, f.name), True  # type: ignore[attr-defined]


def settings_from_args(cls, args):
    """``cls(**{field: args.<field>})``: the settings object of parsed flags (ConfigError if out of range)."""
    return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)})
