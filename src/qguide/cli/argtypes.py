"""Range-checked argparse types for every numeric flag of the CLI, and the output checks of commands.

``type=count(1)`` instead of ``type=int`` makes argparse refuse ``--max-frames -1`` at parse time
with one line (``qguide: error: qguide simulate: argument --max-frames: must be an integer >= 0,
got '-1'``, exit 2; :class:`OneLineParser`) instead of a traceback or a silently wrong run. :data:`SEED` is the type of the seeds of
``qguide sweep --seeds`` (the range of ``run.seed``, from which every ``--seed`` flag is derived:
:mod:`qguide.cli.setting_flags`). :func:`check_distinct_outputs` refuses, before anything is written,
outputs that two inputs would write to the same file; :func:`note` prints what one option
overrides of another.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Callable, Iterable

from qguide.core.errors import ConfigError

__all__ = ["SEED", "OneLineParser", "check_distinct_outputs", "count", "number", "note", "seeds_list"]

class OneLineParser(argparse.ArgumentParser):
    """argparse with its parse errors as one line: a :class:`~qguide.core.errors.ConfigError` naming the
    command and the flag, which ``qguide``'s ``main`` prints as ``qguide: error: ...`` with exit
    status 2 (the README's promise for every user error). Subcommand parsers inherit the class."""

    def error(self, message: str):
        raise ConfigError(f"{self.prog}: {message} (see {self.prog} --help)")


#: the largest seed (that of ``run.seed``: numpy's and torch's generators take it)
MAX_SEED = 2**63 - 1


def _bounds(lo, hi, lo_open: bool, hi_open: bool) -> str:
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi:g}"
    return "finite"


def count(lo: int = 0, hi: int | None = None, what: str = "an integer") -> Callable[[str], int]:
    """An argparse type: an integer in ``[lo, hi]``."""
    if hi == MAX_SEED:
        rng = f"in [{lo}, 2**63 - 1]"
    else:
        rng = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"

    def parse(text: str) -> int:
        try:
            v = int(str(text).strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what} {rng}, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be {what} {rng}, got {text!r}")
        return v

    parse.__name__ = f"integer {rng}"  # argparse names the type in its fallback message
    parse.range = rng  # type: ignore[attr-defined]
    return parse


def number(lo: float | None = None, hi: float | None = None, lo_open: bool = False, hi_open: bool = False,
           unit: str = "") -> Callable[[str], float]:
    """An argparse type: a finite number within the bounds (open or closed)."""
    rng = _bounds(lo, hi, lo_open, hi_open) + (f" {unit}" if unit else "")

    def parse(text: str) -> float:
        try:
            v = float(str(text).strip())
        except ValueError:
            v = float("nan")
        ok = math.isfinite(v) and not (lo is not None and (v < lo or (lo_open and v == lo))) \
            and not (hi is not None and (v > hi or (hi_open and v == hi)))
        if not ok:
            raise argparse.ArgumentTypeError(f"must be a finite number {rng}, got {text!r}")
        return v

    parse.__name__ = f"number {rng}"
    parse.range = rng  # type: ignore[attr-defined]
    return parse


#: the type of a seed of ``--seeds`` (``--seed`` flags: ``add_setting_flag(parser, "run.seed")``)
SEED = count(0, MAX_SEED)


def seeds_list(text: str) -> list[int]:
    """``--seeds 0,1,2``: one or more distinct seeds in [0, 2**63 - 1]."""
    out = []
    for item in str(text).split(","):
        if item.strip():
            try:
                out.append(SEED(item))
            except argparse.ArgumentTypeError:
                raise argparse.ArgumentTypeError(f"must be comma-separated integers in [0, 2**63 - 1], got {text!r}"
                                                 ) from None
    if not out:
        raise argparse.ArgumentTypeError(f"give at least one seed, e.g. 0,1,2, got {text!r}")
    if len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(f"lists a seed twice (two runs would write one folder): {text!r}")
    return out


seeds_list.range = "integers in [0, 2**63 - 1], distinct"  # type: ignore[attr-defined]


def check_distinct_outputs(pairs: Iterable[tuple[str, str]], flag: str = "--out") -> None:
    """Refuse outputs that two inputs would write: ``pairs`` are ``(input, output path)``."""
    seen: dict[str, str] = {}
    for src, dst in pairs:
        key = str(dst)
        if key in seen:
            raise ConfigError(f"{flag}: {seen[key]} and {src} would both write {dst}; rename one of them "
                              f"(nothing was written)")
        seen[key] = src


def note(text: str) -> None:
    """Print what an option overrides (stderr, one line)."""
    print(f"qguide: note: {text}", file=sys.stderr)
