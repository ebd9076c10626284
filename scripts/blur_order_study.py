"""Where to pre-blur Q-hat at the camera's resolution: on the full-size map, or at RGB2Q's resolution first?

    python scripts/blur_order_study.py --model indoor --out /tmp/blur_order.json \
        --frames '../shared/data/7scenes-redkitchen/frame-0007*.color.jpg'

At a frame larger than the model's training scale the importance pattern starts from Q-hat at
RGB2Q's resolution (``Sampler.qhat(rgb, at="rgb2q")``) and needs a map at the frame's size,
blurred by the model's pre-blur (``Sampler.sampling_for(...)["smoothing"]``, frame pixels).
Two orders of the same two linear steps:

* ``frame``: resample bilinearly to the frame, then blur there (``smooth_map``; what the
  Sampler did until issue 30: ``H W`` pixels times the filter's taps);
* ``qhat``: blur at Q-hat's resolution with the sigma scaled to it, then resample
  (:func:`qguide.patterns.resample.upsample_smooth_reference`; what the Sampler does now, 16x
  fewer taps at 640x480 from 160x120).

Both are zero where the resampled Q-hat is 0, and both feed the same Gaussian sampling with the
model's sigma and grid share (exactly B). Each frame's ground truth (7-Scenes layout:
``frame-N.depth.png`` beside ``frame-N.color.jpg``, millimetres, 0 or 65535 = no return) is
sensed at the pattern's pixels (nothing beyond the model's DT) and completed by interpolation
and by the model's network (``Sampler.complete(..., completion=...)``); the grid the same way,
its network being the model's DepthReconRand. The ``qhat`` row is ``Sampler.pattern`` itself; the
script counts the frames where it equals the plain steps' pattern (the Sampler's float64 banded
operator and cv2's float32 resize differ by ~1e-7, which can flip a near-tie of the greedy picks).
It prints the mean RMSE of each and writes the per-frame rows to ``--out``.
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
from pathlib import Path

import numpy as np

from qguide import Sampler
from qguide.core.atomic import write_json_atomic
from qguide.core.errors import QGuideError
from qguide.patterns import make_pattern
from qguide.patterns.importance import smooth_map
from qguide.patterns.resample import upsample_smooth_reference

ORDERS = ("frame", "qhat")
COMPLETIONS = ("linear", "network")


def read_frame(colour: Path) -> tuple[np.ndarray, np.ndarray]:
    """RGB (uint8) and metres (0 = no return) of a 7-Scenes frame."""
    import cv2

    bgr = cv2.imread(str(colour), cv2.IMREAD_COLOR)
    depth_file = Path(str(colour).replace(".color.jpg", ".depth.png"))
    raw = cv2.imread(str(depth_file), cv2.IMREAD_UNCHANGED)
    if bgr is None or raw is None:
        raise QGuideError(f"{colour if bgr is None else depth_file}: not a readable image")
    if raw.shape != bgr.shape[:2]:
        raise QGuideError(f"{depth_file}: depth is {raw.shape}, the colour image {bgr.shape[:2]}")
    d = raw.astype(np.float64)
    d[raw == 65535] = 0.0
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), d / 1000.0


def order_map(small: np.ndarray, size, smoothing: float, order: str) -> np.ndarray:
    """The frame-size map of ``small`` (Q-hat at RGB2Q's resolution), blurred in ``order``."""
    import cv2

    if order == "qhat":
        return upsample_smooth_reference(small, size, smoothing)
    h, w = (int(v) for v in size)
    up = np.maximum(cv2.resize(np.asarray(small, np.float32), (w, h), interpolation=cv2.INTER_LINEAR), 0.0)
    out = smooth_map(up, smoothing)
    out[~(up > 0)] = 0.0
    return out


def frame_row(sampler: Sampler, rgb: np.ndarray, depth: np.ndarray, fraction: float) -> dict:
    """RMSE of both orders' patterns and of the grid, each completed both ways, on one frame."""
    h, w = depth.shape
    budget = max(1, int(round(fraction * h * w)))
    p = sampler.sampling_for((h, w), budget)
    small = sampler.qhat(rgb, at="rgb2q")
    masks = {o: make_pattern("importance", (h, w), budget, q=order_map(small, (h, w), p["smoothing"], o),
                             sigma=p["sigma"], smoothing=0.0, grid_fraction=p["grid_fraction"],
                             border=int(p["border"])) for o in ORDERS}
    shipped = sampler.pattern(rgb, budget)
    # the Sampler's banded float64 operator and the plain steps (cv2 resamples in float32) agree to
    # ~1e-7; where two pixels are that close the greedy picks can differ: the Sampler's is measured
    same = bool(np.array_equal(shipped, masks["qhat"]))
    masks["qhat"] = shipped
    masks["grid"] = sampler.pattern(rgb, budget, kind="grid")
    dt = sampler.spec.depth_threshold
    valid = (depth > 0) & (depth <= dt)
    row = {"budget": budget, "shared_samples": int((masks["frame"] & masks["qhat"]).sum()), "sampler_is_plain": same}
    for name, mask in masks.items():
        sparse = sampler.sense(depth, mask)
        for comp in COMPLETIONS:
            y = sampler.complete(rgb, sparse, kind="random" if name == "grid" else "importance", completion=comp)
            row[f"{name}_{comp}"] = float(np.sqrt(np.mean((y[valid] - depth[valid]) ** 2)))
    return row


def summary(rows: list[dict]) -> list[str]:
    """One line per completion: mean RMSE of each pattern, the orders against each other and the grid."""
    out = []
    for comp in COMPLETIONS:
        a, b, g = (np.array([r[f"{k}_{comp}"] for r in rows]) for k in ("frame", "qhat", "grid"))
        out.append(f"{comp:<8} blur at frame res {a.mean():.4f}  at Q-hat res {b.mean():.4f}  grid {g.mean():.4f}  "
                   f"Q-hat res vs frame res {100 * (b.mean() / a.mean() - 1):+.2f}% (lower on {int((b < a).sum())}"
                   f"/{len(rows)})  vs grid: {100 * (a.mean() / g.mean() - 1):+.2f}% / {100 * (b.mean() / g.mean() - 1):+.2f}%")
    share = np.mean([r["shared_samples"] / r["budget"] for r in rows])
    out.append(f"samples the two orders share: {100 * share:.1f}%; Sampler.pattern is the plain 'qhat' steps' pattern "
               f"on {sum(bool(r['sampler_is_plain']) for r in rows)} of {len(rows)} frames")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="indoor", help="shipped model name or model folder")
    ap.add_argument("--frames", required=True, help="glob of 7-Scenes colour files (frame-N.color.jpg)")
    ap.add_argument("--max-frames", type=int, default=0, help="first N files only (0 = all)")
    ap.add_argument("--budget", type=float, default=0.01, help="share of the frame's pixels (default 1%%)")
    ap.add_argument("--out", type=Path, required=True, help="JSON of the per-frame rows and the summary")
    args = ap.parse_args(argv)
    try:
        files = sorted(glob.glob(args.frames))[: args.max_frames or None]
        if not files:
            raise QGuideError(f"--frames {args.frames}: no file matches")
        sampler = Sampler.from_pretrained(args.model)
        rows = []
        for fn in files:
            rgb, depth = read_frame(Path(fn))
            rows.append({"frame": Path(fn).name, **frame_row(sampler, rgb, depth, args.budget)})
        lines = summary(rows)
    except QGuideError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    write_json_atomic(args.out, {"model": args.model, "frames": args.frames, "rows": rows, "summary": lines})
    return 0


if __name__ == "__main__":
    sys.exit(main())
