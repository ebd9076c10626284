"""CLI problem flags come from the settings' declarations (issue 28): one default, one range, one help.

Every problem flag of every command (``--budget``, ``--depth-threshold``, ``--seed``, ...) is
added by :func:`qguide.cli.setting_flags.add_setting_flag`; its default (unless the command passes
another on purpose), its parse-time range, its choices and its help are those of the
``setting()`` declaration, and no ``cli*.py`` file declares one of them by hand or repeats a
declared default as a literal.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import math
from pathlib import Path

import pytest

import qguide
from qguide.cli import build_parser
from qguide.cli import main as qguide_main
from qguide.cli.setting_flags import add_setting_flag, declaration

SRC = Path(qguide.__file__).parent
#: the flags of the method's parameters (and of the run's seed, device, workers): never by hand
PROBLEM_FLAGS = {"--budget", "--depth-threshold", "--seed", "--metric", "--J", "-J", "--iterations", "--sigma",
                 "--smoothing", "--grid-fraction", "--device", "--predictor", "--workers", "--depth-scale",
                 "--source-depth-scale", "--batch"}
#: flags of a function's keyword whose value a run fixes as a constant of the method (schema 3 made
#: them constants: no setting declares them), each flag's default that constant
CONSTANT_FLAGS = {("qmaps", "--qmap-region"): ("qguide.pipeline.qmap_stage", "QMAP_REGION"),
                  ("pattern", "--compactness"): ("qguide.patterns.superpixel", "SLIC_COMPACTNESS")}


def _commands(parser, prefix=()):
    out = []
    for act in parser._actions:
        if isinstance(act, argparse._SubParsersAction):
            for name, sub in act.choices.items():
                out.extend(_commands(sub, (*prefix, name)) or [((*prefix, name), sub)])
    return out


def _flags():
    """``(command, action)`` of every flag of every command."""
    return [(" ".join(w), a) for w, p in _commands(build_parser()) for a in p._actions if a.option_strings]


def _field(act) -> dataclasses.Field:
    cls, name = act.setting
    return next(f for f in dataclasses.fields(cls) if f.name == name)


def _refused(parse, text) -> bool:
    try:
        parse(text)
    except (argparse.ArgumentTypeError, ValueError):  # argparse reports both as invalid
        return True
    return False


def _check_bounds(cmd, act, meta) -> None:
    """The flag accepts the declared bounds that are inside the range and refuses those outside."""
    integer = isinstance(_field(act).default, int) and not isinstance(_field(act).default, bool)
    step = 1 if integer else None
    for key, inside in (("ge", True), ("gt", False), ("le", True), ("lt", False)):
        b = meta.get(key)
        if b is None:
            continue
        text = str(int(b)) if integer or float(b).is_integer() and b >= 1 else repr(float(b))
        assert _refused(act.type, text) is not inside, (cmd, act.dest, key, b)
        beyond = (b - (step or max(abs(b) * 1e-3, 1e-3))) if key in ("ge", "gt") else \
            (b + (step or max(abs(b) * 1e-3, 1e-3)))
        if key in ("ge", "le"):
            text = str(int(beyond)) if integer or float(beyond).is_integer() else repr(float(beyond))
            assert _refused(act.type, text), (cmd, act.dest, key, beyond)
    assert _refused(act.type, "nan") and _refused(act.type, "x"), (cmd, act.dest)


#: flags that name a setting in some commands only (elsewhere --model is a file, --size a frame size)
PROBLEM_FLAGS_OF = {"train recon": {"--model", "--size"}, "train rgb2q": {"--model", "--size"}}


def test_every_problem_flag_is_derived_from_a_declaration():
    missing = [(cmd, max(a.option_strings, key=len)) for cmd, a in _flags()
               if set(a.option_strings) & (PROBLEM_FLAGS | PROBLEM_FLAGS_OF.get(cmd, set()))
               and not hasattr(a, "setting")]
    assert not missing, f"declared by hand: {missing}"


@pytest.mark.parametrize("cmd,act", [(c, a) for c, a in _flags() if hasattr(a, "setting")],
                         ids=lambda v: v if isinstance(v, str) else max(v.option_strings, key=len))
def test_flag_default_range_and_help_equal_the_declaration(cmd, act):
    f = _field(act)
    meta = f.metadata
    default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
    if act.setting_default:
        assert act.default == default and type(act.default) is type(default), (cmd, act.dest, act.default)
    else:  # required, or the command's own default, which then differs from the declared one
        assert act.required or act.default != default, f"{cmd} {act.dest}: passes the declared default again"
    assert act.help.replace("%%", "%").startswith(meta["doc"]), (cmd, act.dest, act.help)
    if isinstance(act.type, type) or act.type is None or act.nargs == 0:  # str, or a --flag/--no-flag
        if meta.get("choices") and act.type is str:
            assert tuple(act.choices) == tuple(meta["choices"]), (cmd, act.dest)
        return
    if any(meta.get(k) is not None for k in ("ge", "gt", "le", "lt")):
        assert getattr(act.type, "range", None), f"{cmd} {act.dest}: a range-checked flag names its range"
        _check_bounds(cmd, act, meta)


def test_the_declared_words_are_accepted_where_the_command_can_choose():
    p = build_parser()
    assert p.parse_args(["run", "tiny"]).func  # the parser builds
    acts = {(c, max(a.option_strings, key=len)): a for c, a in _flags()}
    assert acts[("pattern", "--sigma")].type("2.5") == 2.5
    assert _refused(acts[("pattern", "--sigma")].type, "auto")  # one frame: nothing to choose sigma on
    assert _refused(acts[("pattern", "--grid-fraction")].type, "auto")
    parser = argparse.ArgumentParser()
    act = add_setting_flag(parser, "sampling.sigma")
    assert parser.parse_args(["--sigma", "auto"]).sigma == "auto" and act.default == "auto"
    assert parser.parse_args(["--sigma", "3"]).sigma == 3.0
    with pytest.raises(KeyError, match="sampling.colour"):
        declaration("sampling.colour")


def test_budget_flag_keeps_count_and_fraction_apart():
    acts = {(c, max(a.option_strings, key=len)): a for c, a in _flags()}
    parse = acts[("qmaps", "--budget")].type
    assert parse("154") == 154 and isinstance(parse("154"), int)
    assert parse("0.01") == 0.01 and parse("154.0") == 154
    for bad in ("0", "-3", "2.5", "1e10"):
        assert _refused(parse, bad), bad


def test_bad_values_are_one_line_exit_2(capsys):
    for argv in (["qmaps", "--data", "d", "--out", "o", "--depth-threshold", "0"],
                 ["qmaps", "--data", "d", "--out", "o", "-J", "0"],
                 ["pattern", "--kind", "random", "--rgb", "x.png", "--budget", "5", "--out", "o.csv", "--sigma", "auto"],
                 ["toy1d", "--budget", "0.5"]):
        assert qguide_main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("qguide: error: "), err
        assert argv[-2] in err[0], err  # names the flag


def _cli_sources() -> list[Path]:
    return sorted((SRC / "cli").glob("*.py"))


def _literal(node):
    try:
        return ast.literal_eval(node)
    except ValueError:
        return _literal


def test_no_problem_flag_is_declared_by_hand_nor_its_default_repeated():
    by_hand, repeated = [], []
    for path in _cli_sources():
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.Call) or not isinstance(node.func, ast.Attribute | ast.Name):
                continue
            name = node.func.attr if isinstance(node.func, ast.Attribute) else node.func.id
            strings = [a.value for a in node.args if isinstance(a, ast.Constant) and isinstance(a.value, str)]
            if name == "add_argument" and set(strings) & PROBLEM_FLAGS:
                by_hand.append(f"{path.name}:{node.lineno} {strings[0]}")
            if name == "add_setting_flag" and len(strings) >= 1:
                f = declaration(strings[0])[1]
                given = [_literal(k.value) for k in node.keywords if k.arg == "default"]
                declared = f.default if f.default is not dataclasses.MISSING else f.default_factory()
                if given and given[0] == declared and type(given[0]) is type(declared):
                    repeated.append(f"{path.name}:{node.lineno} {strings[0]}={declared!r}")
    assert not by_hand, f"hand-declared problem flags: {by_hand}"
    assert not repeated, f"declared defaults written again: {repeated}"


def test_grep_finds_no_hand_declared_budget_depth_threshold_or_seed():
    """The issue's count: ``add_argument("--budget"|"--depth-threshold"|"--seed"`` in cli*.py (6/5/6 before)."""
    text = "\n".join(p.read_text() for p in _cli_sources())
    for flag in ("--budget", "--depth-threshold", "--seed"):
        assert f'add_argument("{flag}"' not in text, flag
    # and none of their declared defaults is a literal default of a flag there
    for key in ("sampling.budget", "sampling.depth_threshold"):
        d = declaration(key)[1].default
        assert f"default={d!r}" not in text, (key, d)


def test_toy_flags_keep_the_figure_defaults():
    a = build_parser().parse_args(["toy1d"])
    assert (a.budget, a.iterations, a.sigma, a.seed) == (15, 200, 6.0, 0)
    q = build_parser().parse_args(["qmaps", "--data", "d", "--out", "o"])
    assert (q.predictor, q.budget, q.iterations, q.metric, q.depth_threshold, q.region, q.seed, q.workers,
            q.device) == ("linear", 0.01, 100, "rmse", 100.0, "valid", 0, 0, "auto")
    assert math.isclose(build_parser().parse_args(["pattern", "--kind", "grid", "--rgb", "x", "--budget", "0.01",
                                                   "--out", "o.csv"]).grid_fraction, 0.05)


def test_a_number_or_word_setting_takes_both_on_the_command_line():
    """``micro_batch: int | str`` (0, a count, or "auto"): every form parses; out of range is refused."""
    import argparse

    from qguide.cli.setting_flags import add_settings_flags, settings_from_args
    from qguide.training.recipes import TrainConfig

    p = argparse.ArgumentParser()
    add_settings_flags(p, TrainConfig)
    for text, want in (("0", 0), ("8", 8), ("auto", "auto")):
        assert settings_from_args(TrainConfig, p.parse_args(["--micro-batch", text])).micro_batch == want
    for bad in ("-1", "lots", "5000"):
        with pytest.raises(SystemExit):
            p.parse_args(["--micro-batch", bad])


def test_the_flags_of_the_method_constants_default_to_the_constants():
    import importlib

    acts = {(c, max(a.option_strings, key=len)): a for c, a in _flags()}
    for (cmd, flag), (module, name) in CONSTANT_FLAGS.items():
        act = acts[(cmd, flag)]
        assert not hasattr(act, "setting") and act.default == getattr(importlib.import_module(module), name), flag
