"""The ``qguide`` command line.

User errors (bad files, parameters, configurations) print one line ``qguide: error: ...`` on
stderr and exit with status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from qguide import __version__
from qguide.cli.argtypes import OneLineParser, count, seeds_list
from qguide.cli.setting_flags import add_setting_flag
from qguide.core.errors import ConfigError, QGuideError


def _size(text: str) -> tuple[int, int]:
    """A synthetic frame size: WxH, at least 16x16."""
    from qguide.data.resize import parse_size

    return parse_size(text, minimum=16)


_size.range = "WxH, each side in [16, 16384], at most 2**26 pixels"  # type: ignore[attr-defined]


# ---- synth --------------------------------------------------------------------------------
def _synth_stage(out: Path):
    """The pipeline's synthetic data stage in ``out`` (``data_stages.write_synthetic_source``)."""
    from qguide.pipeline.data_stages import write_synthetic_source
    from qguide.pipeline.engine import Stage

    def body(ctx) -> dict:
        c = ctx.cfg
        return write_synthetic_source(out, c.data.sources[0], c.run.seed, c.run.workers, ctx.progress)

    return Stage("data", (), ("data.sources", "run.seed", "run.workers"), body, "synthetic frames", per_frame=True)


def _old_synth_folder(out: Path, source: dict, seed: int) -> bool:
    """Whether ``out`` (no stage.json) holds the frames an older ``qguide synth`` wrote with these
    flags: only its layout.json and frames named as these flags name them, and its first frame's
    files the same bytes as that frame rendered again."""
    import tempfile

    from qguide.core.atomic import read_json
    from qguide.data.synthetic import synthetic_options, synthesize_split_names
    from qguide.data.synthetic.writer import write_synthetic_frame

    o = synthetic_options(source["options"])
    names = synthesize_split_names(o.frames)
    want = {f"{s}/{d}/synth_{i:06d}.png" for s, idx in names.items() for i in idx for d in ("RGB", "GT")}
    have = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file() and p.name != ".lock"}
    if "layout.json" not in have or not (have - {"layout.json"}) <= want or len(have) < 3 \
            or read_json(out / "layout.json").get("written_by") != "synth":
        return False
    split, i = next((s, i) for s, idx in names.items() for i in idx if f"{s}/RGB/synth_{i:06d}.png" in have)
    with tempfile.TemporaryDirectory() as tmp:
        write_synthetic_frame(tmp, split, i, o.width, o.height, seed)
        return all((Path(tmp) / split / d / f"synth_{i:06d}.png").read_bytes()
                   == (out / split / d / f"synth_{i:06d}.png").read_bytes() for d in ("RGB", "GT"))


def cmd_synth(args) -> int:
    """``qguide synth``: the pipeline's data stage of a synthetic source, run by its engine in
    ``--out`` (resumable; a rerun with the same flags is up to date, other flags are refused)."""
    from qguide.core.atomic import read_json
    from qguide.core.config import defaults
    from qguide.pipeline.engine import execute_in_folder

    w, h = args.size
    cfg = defaults()
    cfg.set("data.sources", [{"format": "synthetic", "options": {"frames": args.frames, "width": w, "height": h}}],
            "--frames/--size")
    cfg.set("run.seed", args.seed, "--seed")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    ran = execute_in_folder(out, _synth_stage(out), cfg, progress=not args.quiet, log=lambda _msg: None,
                            adopt=lambda d: _old_synth_folder(d, cfg.data.sources[0], args.seed))
    counts = read_json(out / "stage.json")["info"]["counts"]
    counts = {s: counts[s] for s in ("train", "validation", "test") if s in counts}  # stage.json sorts its keys
    print(f"{out}: {sum(counts.values())} synthetic frames up to date" if not ran else
          f"wrote {sum(counts.values())} frames to {out}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return 0


# ---- qmaps --------------------------------------------------------------------------------
#: what ``qguide qmaps`` sets from its flags: configuration key -> flag's dest
_QMAP_KEYS = {"predictor.name": "predictor", "sampling.budget": "budget", "sampling.J": "iterations",
              "sampling.metric": "metric", "sampling.depth_threshold": "depth_threshold",
              "run.seed": "seed", "run.workers": "workers", "run.device": "device"}


def _qmaps_config(args):
    """The configuration of the flags (each checked against its declaration)."""
    from qguide.core.config import defaults

    cfg = defaults()
    for key, dest in _QMAP_KEYS.items():
        cfg.set(key, getattr(args, dest), where=f"--{dest.replace('_', '-')}")
    return cfg


def _qmaps_stage(args, dsets, shape, budget: int, pred):
    """Stage ``qmaps`` of a dataset folder: Algorithm 1 with the flags' predictor, in ``--out``."""
    from qguide.pipeline.engine import Stage
    from qguide.pipeline.qmap_stage import QMapParams, write_qmaps
    from qguide.qmaps import choose_batch_size
    from qguide.core.store import FrameStore

    frames = [(s, n) for s, ds in dsets.items() for n in ds.names]
    salt = (("data", str(Path(args.data).resolve())), ("splits", tuple(dsets)), ("frame_shape", tuple(shape)),
            ("depth_scale", tuple(ds.depth_scale for ds in dsets.values())),
            ("checkpoint", str(Path(args.checkpoint).resolve()) if args.checkpoint else None), ("region", args.region))

    def body(ctx) -> dict:
        c = ctx.cfg
        params = QMapParams(budget, c.sampling.J, c.sampling.metric, c.sampling.depth_threshold, args.region,
                            c.run.seed)
        store = FrameStore(args.out, "q")
        if args.checkpoint and any(not store.has(s, n) for s, n in frames):  # learned P: batched on its device
            pred.batch_size = (choose_batch_size(pred, shape, budget, params.J) if args.batch == "auto"
                               else args.batch)
            if ctx.progress:
                print(f"{pred.device}: {pred.batch_size} patterns per forward pass")
        n = write_qmaps(frames, args.data, dsets, store, params, c.predictor.name, pred if args.checkpoint else None,
                        workers=c.run.workers, progress=ctx.progress)
        return {"computed": n, "budget": budget, "budget_arg": args.budget, **dict(salt),
                "engine": "device" if args.checkpoint else "host"}

    reads = tuple(k for k in _QMAP_KEYS if k != "run.device" or args.checkpoint)
    return Stage("qmaps", (), reads, body, f"Q maps of {len(frames)} frames (Algorithm 1)", salt=salt,
                 per_frame=True)


def cmd_qmaps(args) -> int:
    """Q maps of a dataset folder: stage ``qmaps`` run by the pipeline's engine in ``--out``, so the
    folder resumes and is verified as a run's (``OUT/stage.json``: fingerprint, output hashes)."""
    from qguide.data import SPLITS, load_reference_split
    from qguide.metrics import get_metric
    from qguide.patterns import resolve_budget
    from qguide.pipeline.engine import execute_in_folder
    from qguide.predictors import create_predictor, is_learned

    get_metric(args.metric)
    cfg = _qmaps_config(args)
    splits = SPLITS if args.split == "all" else [args.split]
    dsets = {s: load_reference_split(args.data, s, depth_scale=args.depth_scale, scale_name="--depth-scale")
             for s in splits}
    shape = dsets[splits[0]][0].shape
    budget = resolve_budget(args.budget, shape)
    if is_learned(args.predictor) and not args.checkpoint:
        raise ConfigError(f"--predictor {args.predictor}: a learned predictor needs --checkpoint")
    opts = {"checkpoint": args.checkpoint, "device": args.device} if args.checkpoint else {}
    pred = create_predictor(args.predictor, **opts)  # validates the name before any work
    out = Path(args.out)
    if (out / "qmaps.json").is_file() and not (out / "stage.json").is_file():
        raise ConfigError(f"{out}: holds Q maps of an older qguide (qmaps.json) whose parameters cannot be "
                          "checked; use another --out")
    stage = _qmaps_stage(args, dsets, shape, budget, pred)
    t = time.time()
    # a folder this call created is removed by the engine when the stage fails before any output
    ran = execute_in_folder(out, stage, cfg, progress=not args.quiet, log=lambda _msg: None)
    if not ran:
        print(f"{out}: Q maps up to date")
        return 0
    print(f"Q maps of {sum(len(ds) for ds in dsets.values())} frames (B={budget}, J={args.iterations}, "
          f"{args.metric}) in {out} [{time.time() - t:.1f} s]")
    return 0


# ---- toy1d --------------------------------------------------------------------------------
def cmd_toy1d(args) -> int:
    from qguide.toy1d import plot_toy, run_toy

    if not isinstance(args.budget, int):
        raise ConfigError(f"--budget {args.budget:g}: the 1-D toy takes a count of samples, not a fraction")
    r = run_toy(budget=args.budget, J=args.iterations, sigma=args.sigma, rng=args.seed)
    print(f"random patterns: mean RMSE {r.random_rmse:.3f}")
    print(f"Q-guided pattern: RMSE {r.adaptive_rmse:.3f}  ({r.random_rmse / r.adaptive_rmse:.1f}x lower)")
    print("paper (Fig. 2): 0.392 vs 0.075")
    if args.out:
        plot_toy(r, args.out)
        print(f"figure: {args.out}")
    return 0


# ---- run / status / evaluate / demo ----------------------------------------------------------
def _rundir_for(cfg, out) -> Path:
    return Path(out) if out else Path("runs") / cfg.run.name


def _print_table(rundir: Path) -> None:
    from qguide.core.atomic import read_json
    from qguide.evaluate.protocol import table_markdown

    table = read_json(rundir / "table1" / "table1.json")
    print()
    print(table_markdown(table))


def cmd_run(args) -> int:
    from qguide.core.config import load_config
    from qguide.pipeline import run_pipeline

    cfg = load_config(args.config, args.set)
    rundir = _rundir_for(cfg, args.out)
    t = time.time()
    run_pipeline(rundir, cfg, stages=args.stage or None, progress=not args.quiet, force=args.force,
                 distributed=args.distributed)
    from qguide.core import distributed as qdist
    if not qdist.get_context().is_main:  # under torchrun: rank 0 prints
        return 0
    if (rundir / "table1" / "table1.json").is_file() and (not args.stage or "table1" in args.stage):
        _print_table(rundir)
    print(f"run folder: {rundir}  ({time.time() - t:.0f} s)")
    if (rundir / "report.html").is_file():
        print(f"report: {rundir / 'report.html'}")
    return 0


def _stored_config(rundir: Path):
    from qguide.core.config import load_config

    p = Path(rundir) / "config.toml"
    if not p.is_file():
        raise ConfigError(f"{rundir}: not a run folder (no config.toml)")
    return load_config(p)


def cmd_status(args) -> int:
    from qguide.pipeline import Run

    run = Run(Path(args.rundir), _stored_config(args.rundir))
    width = max(len(s) for s, _, _ in run.status())
    for name, state, el in run.status():
        print(f"{name:<{width}}  {state:<30} {el:8.1f} s")
    return 0


def cmd_evaluate(args) -> int:
    from qguide.pipeline import run_pipeline

    cfg = _stored_config(args.rundir)
    stages = [s for s in ("evaluate", *(f"evaluate@{m}" for m in cfg.branches[1:]), "table1", "report")]
    run_pipeline(args.rundir, cfg, stages=stages, progress=not args.quiet, force=True)
    _print_table(Path(args.rundir))
    print(f"report: {Path(args.rundir) / 'report.html'}")
    return 0


def cmd_demo(args) -> int:
    from qguide.core.config import load_config
    from qguide.pipeline import run_pipeline

    cfg = load_config(preset="quick", overrides=args.set)
    rundir = Path(args.out)
    t = time.time()
    print(f"qguide demo: synthetic urban frames -> the 'quick' preset -> {rundir / 'report.html'}")
    run_pipeline(rundir, cfg, progress=not args.quiet)
    _print_table(rundir)
    print(f"report: {rundir / 'report.html'}   table: {rundir / 'table1.json'}   ({time.time() - t:.0f} s)")
    return 0


def cmd_sweep(args) -> int:
    """Run one configuration over several seeds (and a small grid of --set values), each a normal
    resumable run in OUT/<label>/, and aggregate Table 1: mean and spread of every row."""
    import itertools

    from qguide.core.atomic import read_json, write_json_atomic, write_text_atomic
    from qguide.core.config import load_config
    from qguide.evaluate.protocol import aggregate_markdown, aggregate_tables
    from qguide.pipeline import run_pipeline

    seeds = list(args.seeds)  # checked by seeds_list at parse time
    grid = []
    for item in args.grid:
        if "=" not in item or not item.split("=", 1)[1]:
            raise ConfigError(f"--grid {item!r}: expected key=v1,v2,...")
        k, vals = item.split("=", 1)
        grid.append([f"{k.strip()}={v.strip()}" for v in vals.split(",")])
    combos = list(itertools.product(*grid)) if grid else [()]
    out = Path(args.out)
    runs = []
    for combo in combos:
        for seed in seeds:
            sets = [*args.set, *combo, f"run.seed={seed}"]
            cfg = load_config(args.config, sets)  # every configuration is checked before any runs
            label = "_".join([f"seed{seed}"] + [c.replace("=", "-").replace("/", "_") for c in combo])
            runs.append((label, cfg, combo))
    tables = {}
    for label, cfg, combo in runs:
        print(f"[sweep] {label}")
        run_pipeline(out / label, cfg, progress=not args.quiet)
        tables[label] = read_json(out / label / "table1" / "table1.json")
    summary = {}
    md = []
    for combo in combos:
        sub = {lab: tables[lab] for lab, _, c in runs if c == combo}
        agg = aggregate_tables(sub)
        key = " ".join(combo) or "all"
        summary[key] = agg
        md += [f"## {key}", "", aggregate_markdown(agg)]
    write_json_atomic(out / "sweep.json", summary)
    write_text_atomic(out / "sweep.md", "\n".join(md))
    print("\n".join(md))
    print(f"sweep: {out / 'sweep.md'}")
    return 0


def cmd_config(args) -> int:
    """List every configuration key with its type, range, default and meaning (or write TOML)."""
    from qguide.core.config import defaults, describe_config, load_config, to_toml

    cfg = load_config(args.preset, args.set) if args.preset else (load_config(overrides=args.set) if args.set
                                                                   else defaults())
    if args.toml:
        print(to_toml(cfg, comments=True), end="")
        return 0
    rows = describe_config(cfg)
    wk = max(len("key"), *(len(r["key"]) for r in rows)) + 2
    wt = max(len("type"), *(len(r["type"]) for r in rows)) + 2
    wv = max(len("value"), *(min(len(_fmt_value(r["value"])), 24) for r in rows)) + 2
    print(f"{'key':<{wk}}{'type':<{wt}}{'value':<{wv}}meaning")
    for r in rows:
        value = _fmt_value(r["value"])
        note = f" [{r['range']}]" if r["range"] else ""
        default = "" if r["value"] == r["default"] else f" (default {_fmt_value(r['default'])})"
        print(f"{r['key']:<{wk}}{r['type']:<{wt}}{value + ' ':<{wv}}{r['doc']}{note}{default}")
    return 0


def _fmt_value(v) -> str:
    if v is None:
        return "none"
    if isinstance(v, str):
        return repr(v)
    return str(v).lower() if isinstance(v, bool) else str(v)


def cmd_presets(args) -> int:
    from qguide.core.config import list_presets, preset_text

    for p in list_presets():
        first = preset_text(p).splitlines()[0].lstrip("# ").strip()
        print(f"{p:<10} {first}")
    return 0


# ---- parser -----------------------------------------------------------------------------------
def _parser(sub, name: str, **kw) -> argparse.ArgumentParser:
    """A subcommand whose --help shows every option's default."""
    return sub.add_parser(name, formatter_class=argparse.ArgumentDefaultsHelpFormatter, **kw)


def build_parser() -> argparse.ArgumentParser:
    """The ``qguide`` parser: every subcommand, this module's and those of the ``*_commands`` modules."""
    p = OneLineParser(prog="qguide", description="RGB-guided adaptive depth sampling (Q maps, RGB2Q, "
                                "Gaussian sampling) after Tcenov & Gilboa, CVPR 2022.")
    p.add_argument("--version", action="version", version=f"qguide {__version__}")
    p.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    _register_frame_commands(sub)
    _register_run_commands(sub)
    for mod in ("qguide.cli.data_commands", "qguide.cli.train_commands", "qguide.cli.pattern_commands", "qguide.cli.sensor_commands"):
        __import__(mod, fromlist=["register"]).register(sub)
    return p


def _register_frame_commands(sub) -> None:
    """Subcommands ``synth``, ``qmaps`` and ``toy1d``: synthetic frames, Q maps of a folder, the 1-D toy."""
    s = _parser(sub, "synth", help="write synthetic urban RGB-D frames in the reference layout")
    s.add_argument("--out", required=True, help="output folder (DIR/{train,validation,test}/{RGB,GT}, and "
                   "stage.json: the pipeline's data stage; rerun to resume, other flags are refused)")
    s.add_argument("--frames", type=count(3), default=40, help="number of frames (70/15/15%% split)")
    s.add_argument("--size", type=_size, default="320x192", help="WxH")
    add_setting_flag(s, "run.seed", note="the scenes derive from it")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_synth)

    s = _parser(sub, "qmaps", help="compute Q maps (Algorithm 1) for a dataset folder")
    s.add_argument("--data", required=True, help="dataset in the reference layout")
    s.add_argument("--out", required=True, help="output folder: OUT/<split>/<name>.npz (array q) + stage.json (parameters, hashes; rerun to resume)")
    # linear, not the configuration's fusionnet: a network predictor needs --checkpoint, interpolation does not
    add_setting_flag(s, "predictor.name", "--predictor", default="linear", note="a learned one needs --checkpoint")
    s.add_argument("--checkpoint", default=None, help="checkpoint of a learned predictor")
    add_setting_flag(s, "sampling.budget")
    add_setting_flag(s, "sampling.J", "-J", "--J", "--iterations", dest="iterations")
    add_setting_flag(s, "sampling.metric")
    add_setting_flag(s, "sampling.depth_threshold")
    # the declared None: the scale the dataset's layout.json records (else 256)
    add_setting_flag(s, "data.sources.depth_scale", note="default: the dataset's layout.json, else 256")
    s.add_argument("--split", default="all", choices=["all", "train", "validation", "test"])
    # Algorithm 1's keyword, not a setting: a run draws in the valid region (qmap_stage.QMAP_REGION)
    s.add_argument("--qmap-region", "--region", dest="region", choices=("valid", "frame"), default="valid",
                   help="where the random patterns are drawn: valid (0 < depth <= DT, the reference's) or the "
                        "whole frame (default: valid)")
    add_setting_flag(s, "run.seed")
    add_setting_flag(s, "run.workers")
    add_setting_flag(s, "run.device", note="of a learned predictor")
    add_setting_flag(s, "predictor.qmap_batch", "--batch", note="of a learned predictor")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_qmaps)

    s = _parser(sub, "toy1d", help="the paper's 1-D toy example (Fig. 2)")
    s.add_argument("--out", default=None, help="write the four-panel figure here (PNG)")
    # the paper's Fig. 2 toy (a 1-D signal of its own): its B = 15, J = 200 and sigma = 6 are the figure's,
    # not a frame's configuration; B is a count there (cmd_toy1d refuses a fraction)
    add_setting_flag(s, "sampling.budget", default=15)
    add_setting_flag(s, "sampling.J", "--iterations", "-J", default=200)
    add_setting_flag(s, "sampling.sigma", default=6.0, words=False)
    add_setting_flag(s, "run.seed")
    s.set_defaults(func=cmd_toy1d)


def _register_run_commands(sub) -> None:
    """Subcommands of a pipeline run: ``run``, ``status``, ``evaluate``, ``demo``, ``sweep``, ``config``, ``presets``."""
    s = _parser(sub, "run", help="run or resume the whole pipeline from a configuration")
    s.add_argument("config", help="a TOML configuration file or a preset name (qguide presets)")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a configuration key")
    s.add_argument("--out", default=None, help="run folder (default runs/<run.name>)")
    s.add_argument("--stage", action="append", default=[], help="run only this stage (repeatable)")
    s.add_argument("--force", action="store_true", help="redo the selected stages even if up to date")
    s.add_argument("--quiet", action="store_true")
    s.add_argument("--distributed", action="store_true", help="join the torchrun job (automatic when WORLD_SIZE > 1; docs/distributed.md)")
    s.set_defaults(func=cmd_run)

    s = _parser(sub, "status", help="which stages of a run are done")
    s.add_argument("rundir")
    s.set_defaults(func=cmd_status)

    s = _parser(sub, "evaluate", help="recompute the evaluation and report from stored artifacts")
    s.add_argument("rundir")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_evaluate)

    s = _parser(sub, "demo", help="synthetic data -> quick preset -> report (the README's main command)")
    s.add_argument("--out", default="runs/demo")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_demo)

    s = _parser(sub, "sweep", help="run a configuration over several seeds (and --grid values), aggregate Table 1")
    s.add_argument("config", help="a TOML configuration file or a preset name")
    s.add_argument("--seeds", type=seeds_list, default="0,1,2", help="comma-separated run seeds (default: 0,1,2)")
    s.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                   help="also sweep a key over values (repeatable: the runs are the product)")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a configuration key")
    s.add_argument("--out", required=True, help="folder of the runs (OUT/<label>/) and of sweep.json / sweep.md")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_sweep)

    s = _parser(sub, "config", help="list every configuration key: type, value, range, meaning")
    s.add_argument("preset", nargs="?", default=None, help="a preset name or TOML file (default: the defaults)")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a configuration key")
    s.add_argument("--toml", action="store_true", help="print a commented TOML configuration to start from")
    s.set_defaults(func=cmd_config)

    s = _parser(sub, "presets", help="list the shipped presets")
    s.set_defaults(func=cmd_presets)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or os.environ.get("QGUIDE_DEBUG") == "1"
    argv = [a for a in argv if a != "--debug"]  # accepted anywhere on the line
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        return int(args.func(args) or 0)
    except QGuideError as exc:
        if debug:
            raise
        print(f"qguide: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("qguide: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
