"""Where to compute a two-pass kind's second-pass map at the camera's resolution: on the frame, or at the training scale?

    python scripts/twopass_scale_study.py --model indoor --out docs/results/twopass_scale.json \
        --frames '../shared/data/7scenes-redkitchen/frame-0007*.color.jpg' --max-frames 20

At a frame larger than the model's training scale, ``Sampler.pattern(rgb, B, kind, first=...)`` of
a two-pass kind (``twopass_rule`` by default: it needs no network) can compute the second pass's
map in two places (``Sampler(twopass_at=...)``):

* ``frame``: on the frame itself, from the whole first pass as measured (what the Sampler did
  until issues 27 / 30 met: the interpolation, the rule and a translator at ``H W`` pixels);
* ``training``: at the training scale, from a first pass of the training density whose pixels
  take the nearest measured depth, then pre-blurred and resampled to the frame as Q-hat is
  (:mod:`qguide.sensor.twopass_scale`; what the Sampler does now).

Both measure the same first pass (the kind's share of B on the frame's grid) and place the rest
by Gaussian sampling on the frame with the kind's sigma (exactly B). Each frame's ground truth
(7-Scenes layout: ``frame-N.depth.png`` beside ``frame-N.color.jpg``, millimetres, 0 or 65535 = no
return) is sensed at the pattern's pixels (nothing beyond the model's DT) and completed by linear
interpolation (``Sampler.complete(..., completion="linear")``); the grid the same way. The script
prints the mean RMSE of each (metres, over the pixels with ground truth within DT) and the
second pass's seconds of each, and writes the per-frame rows to ``--out``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from qguide import Sampler
from qguide.core.atomic import write_json_atomic
from qguide.core.errors import QGuideError
from qguide.data import load_paired_glob

PLACES = ("frame", "training")


def frame_row(samplers: dict, rgb: np.ndarray, depth: np.ndarray, fraction: float, kind: str) -> dict:
    """RMSE of interpolation of each place's pattern and of the grid's, and each second pass's seconds, on one frame."""
    s = samplers["training"]
    h, w = depth.shape
    budget = max(1, int(round(fraction * h * w)))
    first = s.sense(depth, s.first_pass(rgb, budget, kind))
    masks, row = {}, {"budget": budget}
    for place, sp in samplers.items():
        t = time.perf_counter()
        masks[place] = sp.pattern(rgb, budget, kind, first=first)
        row[f"{place}_seconds"] = time.perf_counter() - t
        if int(masks[place].sum()) != budget or ((first > 0) & ~masks[place]).any():
            raise QGuideError(f"{place}: the pattern does not hold exactly B = {budget} with its first pass")
    masks["grid"] = s.pattern(rgb, budget, kind="grid")
    row["shared_samples"] = int((masks["frame"] & masks["training"]).sum())
    valid = (depth > 0) & (depth <= (s.spec.depth_threshold or np.inf))
    for name, mask in masks.items():
        y = s.complete(rgb, s.sense(depth, mask), completion="linear")
        row[f"{name}_rmse"] = float(np.sqrt(np.mean((y[valid] - depth[valid]) ** 2)))
    return row


def summary(rows: list[dict], kind: str) -> list[str]:
    """Mean RMSE of each place and the grid, the places against each other and the grid, and their seconds."""
    a, b, g = (np.array([r[f"{k}_rmse"] for r in rows]) for k in ("frame", "training", "grid"))
    ta, tb = (np.median([r[f"{k}_seconds"] for r in rows]) * 1e3 for k in PLACES)
    share = np.mean([r["shared_samples"] / r["budget"] for r in rows])
    return [f"{kind}, interpolation, {len(rows)} frames: map on the frame {a.mean():.4f} m, at the training scale "
            f"{b.mean():.4f} m, grid {g.mean():.4f} m",
            f"training scale vs frame: {100 * (b.mean() / a.mean() - 1):+.2f}% (lower on {int((b < a).sum())}/{len(rows)}); "
            f"vs grid: frame {100 * (a.mean() / g.mean() - 1):+.2f}%, training scale {100 * (b.mean() / g.mean() - 1):+.2f}% "
            f"(below the grid on {int((a < g).sum())} / {int((b < g).sum())} frames)",
            f"samples the two patterns share: {100 * share:.1f}%; second pass p50 (this run, not a benchmark): "
            f"frame {ta:.0f} ms, training scale {tb:.0f} ms"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="indoor", help="shipped model name or model folder")
    ap.add_argument("--frames", required=True, help="glob of 7-Scenes colour files (frame-N.color.jpg)")
    ap.add_argument("--max-frames", type=int, default=0, help="first N files only (0 = all)")
    ap.add_argument("--budget", type=float, default=0.01, help="share of the frame's pixels (default 1%%)")
    ap.add_argument("--kind", default="twopass_rule", help="two-pass kind (twopass needs the model's rgbd2q)")
    ap.add_argument("--out", type=Path, required=True, help="JSON of the per-frame rows and the summary")
    args = ap.parse_args(argv)
    try:
        ds = load_paired_glob(args.frames, args.frames.replace(".color.jpg", ".depth.png"), 1000.0, (0, 65535))
        files = ds.files[: args.max_frames or None]
        samplers = {p: Sampler.from_pretrained(args.model, device="cpu", twopass_at=p) for p in PLACES}
        rows = [{"frame": ff.rgb.name, **frame_row(samplers, f.rgb, f.depth, args.budget, args.kind)}
                for ff, f in zip(files, ds)]
        lines = summary(rows, args.kind)
    except QGuideError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    write_json_atomic(args.out, {"model": args.model, "frames": args.frames, "kind": args.kind, "budget": args.budget,
                                 "rows": rows, "summary": lines})
    return 0


if __name__ == "__main__":
    sys.exit(main())
