"""``qguide train recon|rgb2q`` and ``qguide predict-q``: train the networks, predict Q-hat.

* ``qguide train recon --data DIR --pattern random --metric rmse --budget 0.01
  --depth-threshold 100 --model fusionnet --size cpu --out DIR [--patterns DIR]`` trains a
  depth-completion network (``--patterns``: a folder of ``<split>/<name>.npz`` pattern files
  for fixed patterns);
* ``qguide train rgb2q --data DIR --qmaps DIR --out DIR [--model pix2pixhd|regression]`` trains
  an RGB2Q translator on Q maps ``<split>/<name>.npz`` (array ``q``);
* ``qguide predict-q --model CKPT --data DIR --split test --out DIR`` writes Q-hat maps
  ``OUT/<split>/<name>.npz`` (array ``qhat``).

Every training setting is a flag whose name, default, range and help come from its declaration
in :mod:`qguide.training.recipes` (:class:`~qguide.training.recipes.ReconSettings` for
``recon``, :class:`~qguide.training.recipes.RGB2QSettings` for ``rgb2q``, plus seed, device
and progress): ``--epochs``, ``--batch-size``, ``--lr`` (``none``: the task's default),
``--flip/--no-flip``, ... ``--help`` shows each default.

Each command runs its pipeline stage through the engine
(:func:`qguide.pipeline.engine.execute_in_folder`), with the flags as the configuration keys
that stage declares: ``train recon`` is stage ``recon_<pattern>`` (``recon_random``,
DepthReconRand, paper Step 1; a fixed kind with the recipe the pipeline gives it, e.g.
``train.recon_finetune`` for ``grid``), ``train rgb2q`` is stage ``rgb2q`` and ``predict-q`` is
stage ``qhat`` (Step 3). The same inputs and settings give the pipeline stage's files bit for
bit. ``OUT/stage.json`` (``OUT/<split>/stage.json`` for ``predict-q``) records the fingerprint
and the configuration: a rerun with the same flags resumes an interrupted run or says up to
date, raising ``--epochs`` or ``--patience`` (or another ``--device``) continues a training run,
and other flags or inputs are refused (exit 2) rather than mixed in. A training folder of an
older qguide (no ``stage.json``) is taken over when its training loop's own fingerprint matches.
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path

from qguide.cli.argtypes import count
from qguide.cli.setting_flags import add_setting_flag, add_settings_flags, settings_from_args


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: ...)`` for every optional flag that has a default (not for required ones)."""

    def _get_help_string(self, action):
        if action.required:
            return action.help
        return super()._get_help_string(action)


def _finder(root, key: str, what: str, shape=None):
    """``name -> array`` from ``ROOT/<split>/<name>.npz`` of whichever split holds the frame
    (checked against the frame ``shape`` when given, naming the file on a mismatch)."""
    from qguide.core.errors import DataError
    from qguide.core.store import FrameStore

    if not Path(root).is_dir():
        raise DataError(f"{root}: {what} folder not found")
    return functools.partial(FrameStore(root, key).find, shape=shape)


def _pattern_finder(root, shape):
    """``name -> bool mask`` from a folder of pattern files (``idx`` + ``shape``, or a ``mask``)."""
    from qguide.core.errors import DataError
    from qguide.core.store import PatternStore

    if not Path(root).is_dir():
        raise DataError(f"{root}: patterns folder not found")
    return functools.partial(PatternStore(root).find_mask, shape=shape)


# ---- the flags as the configuration a pipeline stage reads ---------------------------------
def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _config(args, keys: dict[str, str], recipe: str, settings_cls):
    """The configuration of a command's flags: ``keys`` (configuration key -> flag's dest) and
    every field of ``settings_cls`` as recipe ``train.<recipe>`` (each value checked against its
    declaration, errors naming the flag)."""
    import dataclasses

    from qguide.core.config import defaults

    cfg = defaults()
    for key, dest in keys.items():
        cfg.set(key, getattr(args, dest), where=_flag(dest))
    for f in dataclasses.fields(settings_cls):
        cfg.set(f"train.{recipe}.{f.name}", getattr(args, f.name), where=_flag(f.name))
    return cfg


def _folder_id(path) -> tuple:
    """An input folder in a fingerprint: its path, and the digest of its outputs when an engine
    stage wrote it (``qguide qmaps --out``), so that other maps in the same place count as other inputs."""
    from qguide.core.store import StageManifest

    return str(Path(path).resolve()), StageManifest(path).digest()


def _training_splits(args) -> dict:
    """The training and validation frames of ``--data``."""
    from qguide.data import load_reference_split

    return {s: load_reference_split(args.data, s, depth_scale=args.depth_scale, scale_name="--depth-scale")
            for s in ("train", "validation")}


def _data_salt(args, dsets) -> tuple:
    """What of the data shapes a command's outputs: the folder, the splits, the depth scale, the frame size."""
    return (("data", str(Path(args.data).resolve())), ("splits", tuple(dsets)),
            ("depth_scale", tuple(ds.depth_scale for ds in dsets.values())),
            ("frame_shape", tuple(next(iter(dsets.values()))[0].shape)))


#: the files of a training folder (:mod:`qguide.training.loop`) that an older qguide wrote without stage.json
_TRAINING_FILES = {"best.safetensors", "best.safetensors.json", "last.safetensors", "last.safetensors.json",
                   "last.train.safetensors", "last.train.safetensors.json", "log.csv", "done.json", "tb"}


def _training_folder(folder: Path) -> bool:
    """Whether ``folder`` holds only a training run's files (the run's own fingerprint, checked
    by the training loop, decides whether it resumes)."""
    from qguide.core.store import LOCK_NAME

    names = {p.name for p in folder.iterdir()} - {LOCK_NAME}  # the lock: this command's, held while it runs
    return names <= _TRAINING_FILES and bool(names & {"done.json", "last.safetensors"})


def _resumable(recipe: str) -> tuple[str, ...]:
    """The keys a training folder continues under (:data:`qguide.training.recipes.RESUMABLE`):
    raising ``epochs`` or ``patience`` continues the run, which resumes on any device."""
    from qguide.training.recipes import RESUMABLE

    return tuple("run.device" if k == "device" else f"train.{recipe}.{k}" for k in RESUMABLE)


def _train_in_folder(args, stage, cfg, recipe: str) -> int:
    """Run a training stage in ``--out`` and print its best checkpoint."""
    from qguide.pipeline.engine import execute_in_folder

    t = time.time()
    execute_in_folder(args.out, stage, cfg, progress=args.progress, log=lambda _msg: None,
                      resumable=_resumable(recipe), adopt=_training_folder)
    print(f"best checkpoint: {Path(args.out) / 'best.safetensors'} ({time.time() - t:.1f} s)")
    return 0


#: what ``qguide train recon`` sets from its flags besides the recipe: configuration key -> flag's dest
_RECON_KEYS = {"predictor.name": "model", "predictor.size": "size", "sampling.metric": "metric",
               "sampling.budget": "budget", "sampling.depth_threshold": "depth_threshold", "run.seed": "seed",
               "run.device": "device"}


def _recon_stage(kind: str, body):
    """Stage ``recon_<kind>`` as the pipeline declares it (for a kind that is not registered, a
    network on fixed patterns read from files), with ``body``; and its recipe."""
    from qguide.patterns.kinds import KINDS
    from qguide.pipeline.engine import Stage
    from qguide.pipeline.recon_stages import PREDICTOR_KEYS, PROBLEM_KEYS, recon_reads, recon_role

    if kind in KINDS:
        role, reads = recon_role(None, kind, None), recon_reads(kind)
    else:
        role = "recon_finetune"
        reads = PREDICTOR_KEYS + PROBLEM_KEYS + (f"train.{role}",)
    return Stage(f"recon_{kind}", (), reads, body, f"network on {kind} patterns"), role


def cmd_train_recon(args) -> int:
    """Stage ``recon_<pattern>`` (Step 1 DepthReconRand, or a network on fixed patterns) run by the
    pipeline's engine in ``--out``: the pipeline's training with the flags' settings."""
    import dataclasses

    from qguide.core.checkpoint import read_checkpoint_meta
    from qguide.core.config import RECIPES
    from qguide.core.errors import ConfigError
    from qguide.core.store import file_digest
    from qguide.metrics import get_metric
    from qguide.patterns import resolve_budget
    from qguide.pipeline.recon_stages import train_recon_stage
    from qguide.training import ReconSettings, TrainConfig

    settings_from_args(TrainConfig, args)
    get_metric(args.metric)
    dsets = _training_splits(args)
    shape = dsets["train"][0].shape
    resolve_budget(args.budget, shape)
    fixed = None
    if args.pattern != "random":
        if not args.patterns:
            raise ConfigError(f"--pattern {args.pattern} needs --patterns DIR (per-frame pattern files)")
        fixed = _pattern_finder(args.patterns, shape)
    if args.init_checkpoint:
        read_checkpoint_meta(args.init_checkpoint)  # a missing or corrupt file: one line naming it
    salt = _data_salt(args, dsets) + (
        ("patterns", _folder_id(args.patterns) if fixed else None),
        ("init", file_digest(args.init_checkpoint) if args.init_checkpoint else None))

    def body(ctx) -> dict:
        c = ctx.cfg
        return train_recon_stage(c, args.pattern, role, dsets["train"], dsets["validation"],
                                 resolve_budget(c.sampling.budget, shape), args.out, fixed, args.init_checkpoint,
                                 ctx.progress)

    stage, role = _recon_stage(args.pattern, body)
    cfg = _config(args, _RECON_KEYS, role, ReconSettings)
    if "from_rand" in {f.name for f in dataclasses.fields(RECIPES[role][0])}:  # the pipeline's "from DepthReconRand"
        cfg.set(f"train.{role}.from_rand", bool(args.init_checkpoint), where="--init-checkpoint")
    return _train_in_folder(args, dataclasses.replace(stage, salt=salt), cfg, role)


#: what ``qguide train rgb2q`` sets from its flags besides the recipe
_RGB2Q_KEYS = {"rgb2q.name": "model", "rgb2q.size": "size", "sampling.depth_threshold": "depth_threshold",
               "run.seed": "seed", "run.device": "device"}


def _pipeline_stage(name: str):
    """The pipeline's declaration of stage ``name`` (its configuration keys)."""
    from qguide.pipeline.stages import build_stages

    return next(s for s in build_stages() if s.name == name)


def cmd_train_rgb2q(args) -> int:
    """Stage ``rgb2q`` (Step 3) run by the pipeline's engine in ``--out`` on the Q maps of ``--qmaps``."""
    import dataclasses

    from qguide.pipeline.rgb2q_stages import train_rgb2q_stage
    from qguide.rgb2q.translators import translator_spec
    from qguide.training import RGB2QConfig
    from qguide.training.recipes import RGB2QTraining

    from qguide.core.errors import ConfigError
    from qguide.training.recipes import Q_POWER

    settings_from_args(RGB2QConfig, args)
    if args.power != Q_POWER:  # the stage trains the method's target; another power is a study's keyword
        raise ConfigError(f"--power {args.power:g}: the target's power is the method's {Q_POWER:g} "
                          "(qguide.training.recipes.Q_POWER); a study of another one calls "
                          "qguide.training.train_rgb2q(..., power=...)")
    translator_spec(args.model)
    dsets = _training_splits(args)
    qmap = _finder(args.qmaps, "q", "Q map", dsets["train"][0].shape)

    def body(ctx) -> dict:
        return train_rgb2q_stage(ctx.cfg, dsets["train"], dsets["validation"], qmap, args.out, ctx.progress)

    stage = dataclasses.replace(_pipeline_stage("rgb2q"), deps=(), body=body,
                                salt=_data_salt(args, dsets) + (("qmaps", _folder_id(args.qmaps)),))
    return _train_in_folder(args, stage, _config(args, _RGB2Q_KEYS, "rgb2q", RGB2QTraining), "rgb2q")


def cmd_predict_q(args) -> int:
    """Q-hat of one split: the pipeline's ``qhat`` (:func:`write_qhats`) run by its engine in
    ``--out/<split>`` (``stage.json`` there), so a rerun resumes or says up to date."""
    from qguide.core.config import defaults
    from qguide.core.store import FrameStore, file_digest
    from qguide.core.checkpoint import sidecar_path
    from qguide.data import load_reference_split
    from qguide.pipeline.engine import Stage, execute_in_folder
    from qguide.pipeline.rgb2q_stages import write_qhats
    from qguide.rgb2q import load_rgb2q

    cfg = defaults()
    cfg.set("run.device", args.device, where="--device")
    model = load_rgb2q(args.model, device=args.device, batch_size=args.batch_size)
    ds = load_reference_split(args.data, args.split, depth_scale=args.depth_scale, scale_name="--depth-scale")
    folder = Path(args.out) / args.split
    # maps of an older qguide (no stage.json): made by an unknown model, so all are made again
    from qguide.core.store import LOCK_NAME

    found = [p for p in folder.iterdir() if p.name != LOCK_NAME] if folder.is_dir() else []  # lock: the engine's
    legacy = not (folder / "stage.json").exists() and bool(found) and all(p.suffix == ".npz" for p in found)

    def body(ctx) -> dict:
        done = write_qhats(model, [(args.split, n) for n in ds.names], {args.split: ds},
                           FrameStore(args.out, "qhat"), overwrite=legacy)
        return {"frames": len(done)}

    salt = _data_salt(args, {args.split: ds}) + (
        ("model", file_digest(args.model), file_digest(sidecar_path(Path(args.model)))),)
    stage = Stage("qhat", (), ("run.device",), body, f"Q-hat of {len(ds)} frames", salt=salt, per_frame=True)
    if not execute_in_folder(folder, stage, cfg, progress=False, log=lambda _msg: None, adopt=lambda _f: legacy):
        print(f"{folder}: {len(ds)} Q-hat maps up to date")
        return 0
    print(f"wrote {len(ds)} Q-hat maps to {folder}")
    return 0


def _data_flags(p, size_key: str) -> None:
    p.add_argument("--data", required=True, help="dataset root in the reference layout ROOT/{train,validation,test}/{RGB,GT}")
    # the declared None: the scale the dataset's layout.json records (else 256)
    add_setting_flag(p, "data.sources.depth_scale", note="default: the dataset's layout.json, else 256")
    p.add_argument("--out", required=True, help="output folder (checkpoints, log.csv, done.json); rerun to resume")
    add_setting_flag(p, size_key)


def _run_flags(p, config_cls) -> None:
    add_settings_flags(p, config_cls)
    p.add_argument("--quiet", dest="progress", action="store_false", default=argparse.SUPPRESS,
                   help="no progress bars (same as --no-progress)")


def register(subparsers) -> None:
    """Add ``train`` (``recon``, ``rgb2q``) and ``predict-q`` to the qguide command line."""
    from qguide.rgb2q.translators import available_translators
    from qguide.training.recipes import RGB2QConfig, TrainConfig

    tr = subparsers.add_parser("train", help="train a reconstruction network or RGB2Q",
                               description="Train the networks of the pipeline (resumable: rerun with the same --out).")
    tsub = tr.add_subparsers(dest="train_command", metavar="{recon,rgb2q}")
    tsub.required = True

    r = tsub.add_parser("recon", help="train a depth-completion network P", formatter_class=_Help,
                        description="Train a depth-completion network on random or fixed sampling patterns.")
    _data_flags(r, "predictor.size")
    r.add_argument("--pattern", default="random",
                   help="random (a fresh pattern per epoch) or grid/superpixel/importance/oracle (with --patterns)")
    r.add_argument("--patterns", default=None, help="folder of <split>/<name>.npz patterns for a fixed pattern")
    add_setting_flag(r, "sampling.metric", note="the loss follows it")
    add_setting_flag(r, "sampling.budget", note="samples per frame")
    add_setting_flag(r, "sampling.depth_threshold")
    add_setting_flag(r, "predictor.name", "--model", note="a network: fusionnet, penet or unet")
    r.add_argument("--init-checkpoint", default=None, help="start from these weights (e.g. the random-pattern network)")
    _run_flags(r, TrainConfig)
    r.set_defaults(func=cmd_train_recon, handler=cmd_train_recon)

    g = tsub.add_parser("rgb2q", help="train the RGB->Q translator", formatter_class=_Help,
                        description="Train RGB2Q on (RGB, Q) pairs; Q maps in QMAPS/<split>/<name>.npz (array q).")
    _data_flags(g, "rgb2q.size")
    g.add_argument("--qmaps", required=True, help="folder of Q maps <split>/<name>.npz (array q)")
    add_setting_flag(g, "rgb2q.name", "--model", note=", ".join(available_translators()))
    add_setting_flag(g, "sampling.depth_threshold", note="for the validation correlation")
    _run_flags(g, RGB2QConfig)
    g.set_defaults(func=cmd_train_rgb2q, handler=cmd_train_rgb2q)

    p = subparsers.add_parser("predict-q", help="predict Q-hat maps from RGB with a trained RGB2Q network",
                              formatter_class=_Help,
                              description="Write OUT/<split>/<name>.npz (array qhat) for every frame of a split.")
    p.add_argument("--model", required=True, help="RGB2Q checkpoint (.safetensors)")
    p.add_argument("--data", required=True)
    # the declared None: the scale the dataset's layout.json records (else 256)
    add_setting_flag(p, "data.sources.depth_scale", note="default: the dataset's layout.json, else 256")
    p.add_argument("--split", default="test", choices=("train", "validation", "test"), help="which split")
    p.add_argument("--out", required=True)
    add_setting_flag(p, "run.device")
    p.add_argument("--batch-size", type=count(1), default=4, help="frames per forward pass")
    p.set_defaults(func=cmd_predict_q, handler=cmd_predict_q)
