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


def cmd_train_recon(args) -> int:
    from qguide.data import load_reference_split
    from qguide.core.errors import ConfigError
    from qguide.metrics import get_metric
    from qguide.patterns import resolve_budget
    from qguide.training import TrainConfig, train_recon

    cfg = settings_from_args(TrainConfig, args)
    get_metric(args.metric)
    train = load_reference_split(args.data, "train", depth_scale=args.depth_scale, scale_name="--depth-scale")
    val = load_reference_split(args.data, "validation", depth_scale=args.depth_scale, scale_name="--depth-scale")
    shape = train[0].shape
    budget = resolve_budget(args.budget, shape)
    fixed = None
    if args.pattern != "random":
        if not args.patterns:
            raise ConfigError(f"--pattern {args.pattern} needs --patterns DIR (per-frame pattern files)")
        fixed = _pattern_finder(args.patterns, shape)
    t = time.time()
    best = train_recon(args.model, {"size": args.size}, train, val, args.pattern, budget, args.metric,
                       args.depth_threshold, cfg, args.out, fixed_patterns=fixed, init_checkpoint=args.init_checkpoint)
    print(f"best checkpoint: {best} ({time.time() - t:.1f} s)")
    return 0


def cmd_train_rgb2q(args) -> int:
    from qguide.data import load_reference_split
    from qguide.training import RGB2QConfig, train_rgb2q

    cfg = settings_from_args(RGB2QConfig, args)
    train = load_reference_split(args.data, "train", depth_scale=args.depth_scale, scale_name="--depth-scale")
    val = load_reference_split(args.data, "validation", depth_scale=args.depth_scale, scale_name="--depth-scale")
    t = time.time()
    best = train_rgb2q(args.model, {"size": args.size}, train, val, _finder(args.qmaps, "q", "Q map", train[0].shape),
                       cfg, args.out, depth_threshold=args.depth_threshold)
    print(f"best checkpoint: {best} ({time.time() - t:.1f} s)")
    return 0


def cmd_predict_q(args) -> int:
    """Q-hat of one split (the pipeline's ``qhat`` stage calls the same :func:`write_qhats`)."""
    from qguide.data import load_reference_split
    from qguide.pipeline.rgb2q_stages import write_qhats
    from qguide.rgb2q import load_rgb2q
    from qguide.core.store import FrameStore

    model = load_rgb2q(args.model, device=args.device, batch_size=args.batch_size)
    ds = load_reference_split(args.data, args.split, depth_scale=args.depth_scale, scale_name="--depth-scale")
    store = FrameStore(args.out, "qhat")
    done = write_qhats(model, [(args.split, n) for n in ds.names], {args.split: ds}, store, overwrite=True)
    print(f"wrote {len(done)} Q-hat maps to {Path(args.out) / args.split}")
    return 0


def _data_flags(p, size_key: str) -> None:
    p.add_argument("--data", required=True, help="dataset root in the reference layout ROOT/{train,validation,test}/{RGB,GT}")
    # None: the scale the dataset's layout.json records (else the declared one)
    add_setting_flag(p, "data.depth_scale", default=None, note="default: the dataset's layout.json, else {declared}")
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
    # None: the scale the dataset's layout.json records (else the declared one)
    add_setting_flag(p, "data.depth_scale", default=None, note="default: the dataset's layout.json, else {declared}")
    p.add_argument("--split", default="test", choices=("train", "validation", "test"), help="which split")
    p.add_argument("--out", required=True)
    add_setting_flag(p, "run.device")
    p.add_argument("--batch-size", type=count(1), default=4, help="frames per forward pass")
    p.set_defaults(func=cmd_predict_q, handler=cmd_predict_q)
