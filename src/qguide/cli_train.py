"""``qguide train recon|rgb2q`` and ``qguide predict-q``: train the networks, predict Q-hat.

* ``qguide train recon --data DIR --pattern random --metric rmse --budget 0.01
  --depth-threshold 100 --model fusionnet --size cpu --epochs N --batch-size B --out DIR
  [--patterns DIR]`` trains a depth-completion network (``--patterns``: a folder of
  ``<split>/<name>.npz`` pattern files for fixed patterns);
* ``qguide train rgb2q --data DIR --qmaps DIR --out DIR`` trains RGB2Q on Q maps
  ``<split>/<name>.npz`` (array ``q``);
* ``qguide predict-q --model CKPT --data DIR --split test --out DIR`` writes Q-hat maps
  ``OUT/<split>/<name>.npz`` (array ``qhat``).
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path

from qguide.patterns._checks import parse_budget


def _common(p, lr_default_help: str) -> None:
    p.add_argument("--data", required=True, help="dataset root in the reference layout ROOT/{train,validation,test}/{RGB,GT}")
    p.add_argument("--depth-scale", type=float, default=256.0, help="stored depth values per metre (default 256)")
    p.add_argument("--out", required=True, help="output folder (checkpoints, log.csv, done.json); rerun to resume")
    p.add_argument("--size", default="cpu", help="model preset: tiny, cpu or paper (default cpu)")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--lr", type=float, default=None, help=lr_default_help)
    p.add_argument("--patience", type=int, default=6, help="early stop after this many epochs without improvement")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto (CUDA if available), cpu, cuda, cuda:N")
    p.add_argument("--amp", action="store_true", help="mixed precision (CUDA only)")
    p.add_argument("--no-flip", action="store_true", help="disable horizontal-flip augmentation")
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _cfg(args, **extra):
    from qguide.training import TrainConfig

    return TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, patience=args.patience,
                       seed=args.seed, device=args.device, amp=args.amp, flip=not args.no_flip,
                       num_workers=args.num_workers, progress=not args.quiet, **extra)


def _finder(root, key: str, what: str, shape=None):
    """``name -> array`` from ``ROOT/<split>/<name>.npz`` of whichever split holds the frame
    (checked against the frame ``shape`` when given, naming the file on a mismatch)."""
    from qguide.errors import DataError
    from qguide.store import FrameStore

    if not Path(root).is_dir():
        raise DataError(f"{root}: {what} folder not found")
    return functools.partial(FrameStore(root, key).find, shape=shape)


def _pattern_finder(root, shape):
    """``name -> bool mask`` from a folder of pattern files (``idx`` + ``shape``, or a ``mask``)."""
    from qguide.errors import DataError
    from qguide.store import PatternStore

    if not Path(root).is_dir():
        raise DataError(f"{root}: patterns folder not found")
    return functools.partial(PatternStore(root).find_mask, shape=shape)


def cmd_train_recon(args) -> int:
    from qguide.data import load_reference_split
    from qguide.errors import ConfigError
    from qguide.metrics import get_metric
    from qguide.patterns import resolve_budget
    from qguide.training import train_recon

    get_metric(args.metric)
    train = load_reference_split(args.data, "train", depth_scale=args.depth_scale)
    val = load_reference_split(args.data, "validation", depth_scale=args.depth_scale)
    shape = train[0].shape
    budget = resolve_budget(args.budget, shape)
    fixed = None
    if args.pattern != "random":
        if not args.patterns:
            raise ConfigError(f"--pattern {args.pattern} needs --patterns DIR (per-frame pattern files)")
        fixed = _pattern_finder(args.patterns, shape)
    t = time.time()
    best = train_recon(args.model, {"size": args.size}, train, val, args.pattern, budget, args.metric,
                       args.depth_threshold, _cfg(args, aux_weight=args.aux_weight), args.out,
                       fixed_patterns=fixed, init_checkpoint=args.init_checkpoint)
    print(f"best checkpoint: {best} ({time.time() - t:.1f} s)")
    return 0


def cmd_train_rgb2q(args) -> int:
    from qguide.data import load_reference_split
    from qguide.training import train_rgb2q

    train = load_reference_split(args.data, "train", depth_scale=args.depth_scale)
    val = load_reference_split(args.data, "validation", depth_scale=args.depth_scale)
    t = time.time()
    best = train_rgb2q(args.model, {"size": args.size}, train, val, _finder(args.qmaps, "q", "Q map", train[0].shape), _cfg(args),
                       args.out, power=args.power, adversarial=not args.no_adversarial,
                       depth_threshold=args.depth_threshold, l1_weight=args.l1_weight, vgg_weights=args.vgg_weights)
    print(f"best checkpoint: {best} ({time.time() - t:.1f} s)")
    return 0


def cmd_predict_q(args) -> int:
    from qguide._io import write_npz_atomic
    from qguide.data import load_reference_split
    from qguide.rgb2q import load_rgb2q
    from qguide.store import safe_name

    model = load_rgb2q(args.model, device=args.device, batch_size=args.batch_size)
    ds = load_reference_split(args.data, args.split, depth_scale=args.depth_scale)
    out = Path(args.out) / args.split
    n = 0
    for f in ds:
        write_npz_atomic(out / f"{safe_name(f.name)}.npz", qhat=model.predict_q(f.rgb[None])[0].astype("float32"))
        n += 1
    print(f"wrote {n} Q-hat maps to {out}")
    return 0


def register(subparsers) -> None:
    """Add ``train`` (``recon``, ``rgb2q``) and ``predict-q`` to the qguide command line."""
    tr = subparsers.add_parser("train", help="train a reconstruction network or RGB2Q",
                               description="Train the networks of the pipeline (resumable: rerun with the same --out).")
    tsub = tr.add_subparsers(dest="train_command", metavar="{recon,rgb2q}")
    tsub.required = True

    r = tsub.add_parser("recon", help="train a depth-completion network P",
                        description="Train a depth-completion network on random or fixed sampling patterns.")
    _common(r, "Adam learning rate (default 1e-3)")
    r.add_argument("--pattern", default="random",
                   help="random (a fresh pattern per epoch) or grid/superpixel/importance/oracle (with --patterns)")
    r.add_argument("--patterns", default=None, help="folder of <split>/<name>.npz patterns for a fixed pattern")
    r.add_argument("--metric", default="rmse", help="error measure M the loss follows (rmse, rel, mad, ...)")
    r.add_argument("--budget", type=parse_budget, default=0.01, help="samples per frame: a count or a fraction (default 0.01)")
    r.add_argument("--depth-threshold", type=float, default=100.0, help="sensor range DT in metres (default 100)")
    r.add_argument("--model", default="fusionnet", help="fusionnet or unet")
    r.add_argument("--aux-weight", type=float, default=0.1, help="weight of FusionNet's auxiliary outputs")
    r.add_argument("--init-checkpoint", default=None, help="start from these weights (e.g. the random-pattern network)")
    r.set_defaults(func=cmd_train_recon, handler=cmd_train_recon)

    g = tsub.add_parser("rgb2q", help="train the RGB->Q translator (Pix2PixHD)",
                        description="Train RGB2Q on (RGB, Q) pairs; Q maps in QMAPS/<split>/<name>.npz (array q).")
    _common(g, "Adam learning rate (default 2e-4 adversarial, 1e-3 L1)")
    g.add_argument("--qmaps", required=True, help="folder of Q maps <split>/<name>.npz (array q)")
    g.add_argument("--model", default="pix2pixhd")
    g.add_argument("--power", type=float, default=0.25, help="train on Q**power (default 0.25)")
    g.add_argument("--no-adversarial", action="store_true", help="plain L1 regression instead of the GAN losses")
    g.add_argument("--l1-weight", type=float, default=None, help="L1 term weight (default 0 with GAN, 1 without)")
    g.add_argument("--vgg-weights", default=None, help="local VGG19 state dict for the perceptual loss (optional)")
    g.add_argument("--depth-threshold", type=float, default=100.0, help="DT for the validation correlation")
    g.set_defaults(func=cmd_train_rgb2q, handler=cmd_train_rgb2q)

    p = subparsers.add_parser("predict-q", help="predict Q-hat maps from RGB with a trained RGB2Q network",
                              description="Write OUT/<split>/<name>.npz (array qhat) for every frame of a split.")
    p.add_argument("--model", required=True, help="RGB2Q checkpoint (.safetensors)")
    p.add_argument("--data", required=True)
    p.add_argument("--depth-scale", type=float, default=256.0)
    p.add_argument("--split", default="test", choices=("train", "validation", "test"))
    p.add_argument("--out", required=True)
    p.add_argument("--device", default="auto")
    p.add_argument("--batch-size", type=int, default=4)
    p.set_defaults(func=cmd_predict_q, handler=cmd_predict_q)
