"""The README's promise for every command of ``qguide --help`` (issue 29).

"User errors ... print one line that names the file or parameter and exit with status 2, leaving
no half-written file." The commands are walked from the parser itself, so a command added later
is covered without editing this file:

* every command, given missing files for its inputs, exits 2 with one error line naming the
  missing file or the parameter, no traceback, and writes nothing;
* every numeric flag (each declares its range, :mod:`qguide.cli.argtypes`) refuses values outside
  its range (below, above, NaN, not a number) at parse time with one line naming the flag.

:func:`numeric_flags` is also the source of the table of numeric flags and their ranges in the
issue's closing note (``python tests/test_cli_promise.py`` prints it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pytest

from qguide.cli import build_parser
from qguide.cli import main as qguide_main

MISSING = "/nonexistent-qguide-29/input"
#: commands that read no user input at all (nothing to get wrong but their numeric flags)
NO_INPUT = {("models",), ("presets",), ("demo",), ("toy1d",), ("synth",), ("data", "fetch")}
#: what an output file must end in, by command
OUT_SUFFIX = {"pattern": ".csv", "complete": ".png"}


def commands(parser: argparse.ArgumentParser | None = None, prefix=()) -> list[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    """``(words, parser)`` of every (sub)command below ``parser``."""
    parser = parser or build_parser()
    out = []
    for act in parser._actions:
        if isinstance(act, argparse._SubParsersAction):
            for name, sub in act.choices.items():
                sub_out = commands(sub, (*prefix, name))
                out.extend(sub_out or [((*prefix, name), sub)])
    return out


def numeric_flags() -> list[tuple[str, str, str]]:
    """``(command, flag, range)`` of every flag whose type declares a range."""
    rows = []
    for words, p in commands():
        for act in p._actions:
            rng = getattr(act.type, "range", None)
            if rng and act.option_strings:
                rows.append((" ".join(words), max(act.option_strings, key=len), rng))
    return rows


def _run(argv, capsys) -> tuple[int, str]:
    capsys.readouterr()
    try:
        rc = qguide_main([str(a) for a in argv])
    except SystemExit as exc:  # argparse's own errors
        rc = int(exc.code or 0)
    return rc, capsys.readouterr().err


def _one_error_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("qguide: error: "), err  # one line, argparse's errors too
    return lines[0]


def _bad_inputs(words, p: argparse.ArgumentParser, out: Path) -> list[str]:
    """The command's required arguments, inputs pointing at a missing file, outputs under ``out``."""
    argv: list[str] = list(words)
    for act in p._actions:
        if isinstance(act, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        if not act.option_strings:  # positional
            argv.append(MISSING if act.nargs != "?" or act.dest != "preset" else MISSING + ".toml")
        elif act.required:
            flag = act.option_strings[-1]
            if act.choices:
                argv += [flag, str(next(iter(act.choices)))]
            elif act.dest in ("out", "to"):
                argv += [flag, str(out / act.dest) + OUT_SUFFIX.get(words[-1], "")]
            elif act.dest == "budget":
                argv += [flag, "0.01"]
            else:
                argv += [flag, MISSING]
    return argv


@pytest.mark.parametrize("words", [w for w, _ in commands() if w not in NO_INPUT], ids=" ".join)
def test_every_command_refuses_missing_input_in_one_line(words, tmp_path, capsys):
    parser = dict(commands())[words]
    argv = _bad_inputs(words, parser, tmp_path / "o")
    rc, err = _run(argv, capsys)
    assert rc == 2, (argv, err)
    line = _one_error_line(err)
    assert "nonexistent-qguide-29" in line or "argument" in line, line  # names the file or the parameter
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").rglob("*")), "wrote output"


@pytest.mark.parametrize("cmd,flag,rng", numeric_flags(), ids=lambda v: str(v))
def test_every_numeric_flag_is_range_checked_at_parse_time(cmd, flag, rng, tmp_path, capsys):
    words = tuple(cmd.split())
    parser = dict(commands())[words]
    act = next(a for a in parser._actions if flag in a.option_strings)
    base = _bad_inputs(words, parser, tmp_path / "o") if words not in NO_INPUT else list(words)
    for bad in ("-1e99", "1e99", "nan", "x"):
        try:
            act.type(bad)
        except (argparse.ArgumentTypeError, ValueError, TypeError):
            pass
        else:
            continue  # inside this flag's range (e.g. no upper bound)
        rc, err = _run([*base, f"{flag}={bad}"], capsys)
        assert rc == 2, (flag, bad, err)
        line = _one_error_line(err)
        assert "argument " in line and flag in line and any(w in line for w in ("must be", "expected", "invalid")), line
    assert not (tmp_path / "o").exists()


if __name__ == "__main__":  # the table of the closing note
    print("| command | flag | range checked |\n|---|---|---|")
    for c, f, r in numeric_flags():
        print(f"| {c} | `{f}` | {r} |")
    sys.exit(0)
