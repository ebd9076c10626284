"""CLI subcommand ``qguide pattern``: build one sampling pattern under sensor constraints and export it.

``register(subparsers)`` adds it to the main parser and sets ``func`` (and ``handler``) to
:func:`cmd_pattern` ``(args) -> int``. User errors are raised as :class:`~qguide.core.errors.QGuideError`.

Examples::

    qguide pattern --kind grid --rgb frame.png --budget 0.01 --out grid.csv
    qguide pattern --kind importance --rgb frame.png --q qhat.npz --budget 614 --sigma 2 \\
        --max-per-row 4 --column-bands 8 --max-per-band 90 --min-distance 3 \\
        --intrinsics 585,585,320,240 --out pattern.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from qguide.cli.argtypes import count, number
from qguide.cli.setting_flags import add_setting_flag
from qguide.core.errors import ConfigError, DataError

__all__ = ["register", "cmd_pattern", "KINDS"]

KINDS = ("random", "grid", "superpixel", "importance")


def _read_mask(path: str, shape, what: str) -> np.ndarray:
    """A PNG (or other image) as a boolean mask: nonzero (in any channel) = True."""
    from pathlib import Path

    from qguide.data.formats import read_png_array

    if not Path(path).is_file():
        raise DataError(f"{path}: {what} not found")
    arr = read_png_array(path)
    if arr.ndim == 3:
        arr = arr.any(axis=2)
    mask = np.asarray(arr) != 0
    if mask.shape != tuple(shape):
        raise DataError(f"{path}: {what} is {mask.shape[1]}x{mask.shape[0]}, the RGB image is {shape[1]}x{shape[0]} (WxH)")
    return mask


def _read_q(path: str, shape) -> np.ndarray:
    from qguide.core.atomic import load_npz

    arrays = load_npz(path)
    for key in ("q", "qhat"):
        if key in arrays:
            q = np.asarray(arrays[key])
            break
    else:
        raise DataError(f"{path}: no array named 'q' or 'qhat' (found: {', '.join(sorted(arrays)) or 'none'})")
    q = np.squeeze(q)
    if q.shape != tuple(shape):
        raise DataError(f"{path}: importance map is {q.shape}, the RGB image is {tuple(shape)} (HxW)")
    if not np.issubdtype(q.dtype, np.number):
        raise DataError(f"{path}: importance map must be numeric, got {q.dtype}")
    bad = ~np.isfinite(q.astype(np.float64)) | (q < 0)
    if bad.any():
        raise DataError(f"{path} (--q): importance map must be finite and >= 0: {int(bad.sum())} value(s) are NaN, "
                        f"infinite or negative")
    return q


def cmd_pattern(args: argparse.Namespace) -> int:
    """``qguide pattern``: write the pattern's pixels (and beam angles) to ``--out``."""
    from qguide.data import read_rgb
    from qguide.patterns import check_pattern, make_pattern, resolve_budget
    from qguide.patterns.constraints import SensorConstraints
    from qguide.patterns.pattern_files import parse_intrinsics, write_pattern

    out = Path(args.out)
    if out.suffix.lower() not in (".csv", ".json"):
        raise ConfigError(f"--out {out}: must end in .csv or .json")
    intr = parse_intrinsics(args.intrinsics) if args.intrinsics else None
    rgb = read_rgb(args.rgb)
    shape = rgb.shape[:2]
    budget = resolve_budget(args.budget, shape)
    q = None
    if args.kind == "importance":
        if not args.q:
            raise ConfigError("--kind importance needs --q Q.npz (an array named q or qhat)")
        q = _read_q(args.q, shape)
    elif args.q:
        raise ConfigError(f"--q is only used by --kind importance, not {args.kind}")
    if (args.column_bands is None) != (args.max_per_band is None):
        raise ConfigError("--column-bands and --max-per-band must be given together")
    roi = _read_mask(args.roi, shape, "--roi mask") if args.roi else None
    far = _read_mask(args.max_range_mask, shape, "--max-range-mask mask") if args.max_range_mask else None
    cons = SensorConstraints(max_per_row=args.max_per_row, column_bands=args.column_bands,
                             max_per_band=args.max_per_band, min_distance=float(args.min_distance),
                             roi=roi, max_range_mask=far)
    mask = make_pattern(args.kind, shape, budget, rng=np.random.default_rng(args.seed), rgb=rgb, q=q,
                        sigma=args.sigma, smoothing=args.smoothing, grid_fraction=args.grid_fraction,
                        compactness=args.compactness, constraints=cons)
    problems = check_pattern(mask, cons)
    if problems or int(mask.sum()) != budget:  # pragma: no cover - guarded by the generators
        raise ConfigError(f"internal: pattern violates the constraints ({'; '.join(problems)})")
    meta = {"kind": args.kind, "budget": budget, "rgb": str(args.rgb), "constraints": cons.describe(),
            "sigma": args.sigma, "smoothing": args.smoothing, "grid_fraction": args.grid_fraction, "seed": args.seed}
    if args.q:
        meta["q"] = str(args.q)
    write_pattern(out, mask, intr, meta)
    print(f"wrote {budget} samples ({args.kind}; constraints: {cons.describe()}) to {out}")
    return 0


def register(subparsers) -> None:
    """Add ``pattern`` to an argparse ``subparsers`` object."""
    p = subparsers.add_parser(
        "pattern", help="build a sampling pattern under sensor constraints and export it (CSV/JSON)",
        description="Build one sampling pattern with exactly B samples that respects the sensor's constraints, "
                    "and write its pixels (row-major) and, with --intrinsics, beam angles.")
    p.add_argument("--kind", required=True, choices=KINDS, help="pattern generator")
    p.add_argument("--rgb", required=True, metavar="RGB.png", help="the frame's colour image (sets the size)")
    p.add_argument("--q", default=None, metavar="Q.npz", help="importance map (array q or qhat) for --kind importance")
    add_setting_flag(p, "sampling.budget", required=True)
    # one frame, no validation split to choose by: numbers instead of the configuration's "auto"
    # (sigma 2 px, no blur, and the paper's grid share 0.05)
    add_setting_flag(p, "sampling.sigma", default=2.0, words=False, note="the attenuation kernel of Eq. 6")
    add_setting_flag(p, "sampling.smoothing", default=0.0, words=False)
    add_setting_flag(p, "sampling.grid_fraction", default=0.05, words=False)
    # superpixel_pattern's keyword, not a setting: a run uses the reference's SLIC_COMPACTNESS (20)
    p.add_argument("--compactness", type=number(0, 1e4, lo_open=True), default=20.0, metavar="C",
                   help="SLIC compactness of --kind superpixel, > 0 (default: 20, the reference's)")
    add_setting_flag(p, "run.seed", note="of --kind random")
    g = p.add_argument_group("sensor constraints")
    g.add_argument("--max-per-row", type=count(1), default=None, metavar="K", help="at most K samples per image row")
    g.add_argument("--column-bands", type=count(1), default=None, metavar="N", help="split the columns into N bands")
    g.add_argument("--max-per-band", type=count(1), default=None, metavar="K", help="at most K samples per column band")
    g.add_argument("--min-distance", type=number(0, unit="px"), default=0.0, metavar="D", help="minimum distance between samples in px")
    g.add_argument("--roi", default=None, metavar="MASK.png", help="sample only where this mask is nonzero")
    g.add_argument("--max-range-mask", default=None, metavar="MASK.png",
                   help="sample only where this mask is nonzero (e.g. where depth is predicted within DT)")
    p.add_argument("--intrinsics", default=None, metavar="fx,fy,cx,cy", help="pinhole intrinsics: also write angles")
    p.add_argument("--out", required=True, metavar="FILE.csv|FILE.json", help="output file")
    p.set_defaults(func=cmd_pattern, handler=cmd_pattern)
