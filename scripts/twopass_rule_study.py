"""The two-pass rule with no learning: a coarse first pass places the rest, against the grid.

    python scripts/twopass_rule_study.py --out /tmp/twopass_rule
    python scripts/twopass_rule_study.py --out /tmp/tp --source 7scenes:../shared/data/7scenes-redkitchen \\
        --source tum:../shared/data/rgbd_dataset_freiburg1_rpy --size 160x120 --budget 0.01

For every source (``FORMAT:ROOT``, read by :func:`qguide.data.formats.open_dataset` with the
format's default split), the frames are resized to ``--size`` (:func:`qguide.data.resize.resize_frame`)
and, with B = ``--budget`` of the pixels and DT = ``--depth-threshold``:

* ``grid``: the evenly spaced grid of B pixels;
* ``twopass_rule``: the first ``share * B`` pixels on the coarse grid, "measured" (no return beyond
  DT), then Gaussian sampling (Eqs. 6-7, sigma) of the blurred gradient of their interpolated log
  depth (:func:`qguide.patterns.twopass.twopass_rule_pattern`) for the rest.

Both are completed by linear interpolation of the same returns; RMSE up to DT per frame. Sigma,
blur and share are chosen on the validation split of the *first* source (mean RMSE), then every
source's test split is reported: mean RMSE of each, the rule against the grid, and the share of
frames where the rule is lower. ``<out>/twopass_rule.json`` and ``.md``, written atomically.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np

from qguide.pipeline import write_text_atomic
from qguide.data.formats import open_dataset
from qguide.data.resize import parse_size, resize_frame
from qguide.core.errors import QGuideError
from qguide.patterns import grid_pattern, resolve_budget
from qguide.patterns.twopass import twopass_rule_pattern
from qguide.predictors.interpolation import linear_interpolate
from qguide.qmaps import sparse_from_mask

DEFAULT_SOURCES = ("7scenes:../shared/data/7scenes-redkitchen", "tum:../shared/data/rgbd_dataset_freiburg1_rpy")
SIGMAS = (2.0, 3.0, 4.0)
BLURS = (0.0, 1.0, 2.0)
SHARES = (0.3, 0.5, 0.7)


def frame_rmse(depth: np.ndarray, mask: np.ndarray, dt: float) -> float:
    """RMSE up to DT of linear interpolation of the returns at ``mask`` (NaN: no ground truth)."""
    sparse = sparse_from_mask(depth, mask, depth_threshold=dt)
    if not (sparse > 0).any():
        return float("nan")
    pred = linear_interpolate(sparse)
    gt = (depth > 0) & (depth <= dt)
    if not gt.any():
        return float("nan")
    return float(np.sqrt(np.mean((pred[gt] - depth[gt]) ** 2)))


def load(source: str, split: str, size: tuple[int, int], limit: int | None) -> list:
    fmt, _, root = source.partition(":")
    if not root:
        raise QGuideError(f"--source {source!r}: expected FORMAT:ROOT")
    frames = open_dataset(fmt, root, split=split)[split]
    idx = range(len(frames)) if limit is None else np.linspace(0, len(frames) - 1, min(limit, len(frames))).astype(int)
    return [resize_frame(frames[int(i)], size) for i in idx]


def evaluate(frames, budget: int, dt: float, sigma: float, blur: float, share: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame RMSE of (grid, twopass_rule), both completed by interpolation."""
    g, t = [], []
    for f in frames:
        d = np.nan_to_num(f.depth.astype(np.float64))
        g.append(frame_rmse(d, grid_pattern(d.shape, budget), dt))
        t.append(frame_rmse(d, twopass_rule_pattern(d, budget, sigma, share, blur, depth_threshold=dt), dt))
    return np.array(g), np.array(t)


def summary(grid: np.ndarray, rule: np.ndarray) -> dict:
    ok = np.isfinite(grid) & np.isfinite(rule)
    g, r = grid[ok], rule[ok]
    return {"frames": int(ok.sum()), "grid": float(g.mean()), "twopass_rule": float(r.mean()),
            "vs_grid": float(r.mean() / g.mean() - 1.0), "lower_on": float(np.mean(r < g))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--source", action="append", default=None, help="FORMAT:ROOT (repeatable)")
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--budget", default="0.01", help="samples: a count or a share of the pixels")
    ap.add_argument("--depth-threshold", type=float, default=4.0)
    ap.add_argument("--max-frames", type=int, default=None, help="frames per split (evenly spread)")
    args = ap.parse_args(argv)
    try:
        sources = args.source or list(DEFAULT_SOURCES)
        size = parse_size(args.size)
        if args.max_frames is not None and args.max_frames < 1:
            raise QGuideError(f"--max-frames must be >= 1, got {args.max_frames}")
        if not (args.depth_threshold > 0):
            raise QGuideError(f"--depth-threshold must be > 0, got {args.depth_threshold}")
        budget = resolve_budget(float(args.budget) if "." in args.budget else int(args.budget), (size[1], size[0]))
        val = load(sources[0], "validation", size, args.max_frames)
        scores = {}
        for sigma, blur, share in itertools.product(SIGMAS, BLURS, SHARES):
            _, r = evaluate(val, budget, args.depth_threshold, sigma, blur, share)
            scores[(sigma, blur, share)] = float(np.nanmean(r))
        sigma, blur, share = min(scores, key=scores.get)
        results = {}
        for src in sources:
            test = load(src, "test", size, args.max_frames)
            results[src] = summary(*evaluate(test, budget, args.depth_threshold, sigma, blur, share))
    except QGuideError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    meta = {"size": list(size), "budget": budget, "depth_threshold": args.depth_threshold,
            "chosen_on": f"{sources[0]} validation", "sigma": sigma, "blur": blur, "share": share,
            "validation_rmse": {f"sigma={k[0]} blur={k[1]} share={k[2]}": v for k, v in scores.items()}}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "twopass_rule.json", json.dumps({"meta": meta, "results": results}, indent=2) + "\n")
    lines = [f"twopass_rule (sigma {sigma}, blur {blur}, share {share}; chosen on {meta['chosen_on']}) against the grid, "
             f"both completed by linear interpolation; {size[0]}x{size[1]}, B = {budget}, DT = {args.depth_threshold} m",
             "", "| source (test split) | frames | grid RMSE | twopass_rule RMSE | vs grid | rule lower on |",
             "|---|---|---|---|---|---|"]
    for src, r in results.items():
        lines.append(f"| {src} | {r['frames']} | {r['grid']:.4f} | {r['twopass_rule']:.4f} | {100 * r['vs_grid']:+.1f}% "
                     f"| {100 * r['lower_on']:.0f}% |")
    text = "\n".join(lines) + "\n"
    write_text_atomic(out / "twopass_rule.md", text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
