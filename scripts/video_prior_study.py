"""Does the previous frame's depth place this frame's samples? The video prior of two-pass guidance.

    qguide convert --from 7scenes ../shared/data/7scenes-redkitchen --to /tmp/kitchen160 --resize 160x120
    qguide convert --from tum ../shared/data/rgbd_dataset_freiburg1_rpy --to /tmp/tum160 --resize 160x120 --split test
    python scripts/video_prior_study.py --data /tmp/kitchen160 --split test --gaps 1 2 4 --out /tmp/vp/kitchen
    python scripts/video_prior_study.py --data /tmp/tum160 --split test --out /tmp/vp/tum

Two-pass sampling (:mod:`qguide.patterns.twopass`) measures a first pass (the coarse grid share
of Step 4) and places the rest where the first pass's interpolated log depth changes fast. In a
sequence, the depth completed for the previous frame can stand in for that first pass
(:func:`qguide.patterns.twopass.previous_frame_importance`). Then all of B is placed at once,
with no wait for a first pass, from a map that is denser than a first pass but as old as one frame.

The frames of a split are taken in their order as a sequence. ``--gaps`` keeps one frame in
``g``, which emulates a slower camera or faster motion. Every pattern has exactly B samples
(``--budget``, a fraction of the frame). The sensor returns the ground truth at them, up to DT.
Every frame is completed by linear interpolation, so that only the pattern differs. The patterns:

* ``grid``: the evenly spaced grid;
* ``rule``: the two-pass rule (first pass ``--rule-share`` of B on the grid, the rest by Gaussian
  sampling of its depth edges, sigma ``--sigma``);
* ``previous@s``: Gaussian sampling (sigma ``--sigma``, grid share ``s``) of the depth edges of the
  previous frame's own completion, standing in for a first pass (one pass; a closed loop: each
  frame's completion is the next frame's prior). The first frame of a sequence has no previous one
  and takes ``rule``;
* ``rule+previous``: the two-pass rule whose second-pass map also has the previous frame's depth
  edges (:func:`qguide.patterns.twopass.with_previous`; a closed loop as well).

Rows (one per frame, gap and pattern) go to ``<out>/rows.csv``. The summary goes to
``<out>/summary.json`` and ``<out>/summary.md``. All are written atomically with the arguments that
made them. Per gap and pattern, the summary gives the mean RMSE, the change against the grid, and
the share of frames below the grid. It also splits the frames by how far the previous frame's
completion was from this frame's depth (its RMSE against this frame's ground truth, a proxy for
motion), in halves. A rerun recomputes (a few seconds per frame at 160x120).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from qguide.core.atomic import write_rows_atomic, write_text_atomic


def _sense(depth: np.ndarray, mask: np.ndarray, dt: float) -> np.ndarray:
    from qguide.qmaps import sparse_from_mask

    return sparse_from_mask(depth, mask, dt)


def sequence_rows(frames, budget: int, sigma: float, rule_share: float, shares, blur: float, dt: float,
                  gap: int) -> list[dict]:
    """The rows of one gap: every pattern on every ``gap``-th frame, in order (a closed loop for ``previous``)."""
    from qguide.metrics import evaluate
    from qguide.patterns.gaussian import gaussian_sampling
    from qguide.patterns.grid import grid_pattern
    from qguide.patterns.twopass import (
        depth_edge_importance,
        first_pass,
        previous_frame_importance,
        second_pass,
        twopass_rule_pattern,
        with_previous,
    )
    from qguide.predictors import create_predictor

    lin = create_predictor("linear")

    def complete(f, mask):
        return lin.predict(f.rgb[None], _sense(f.depth, mask, dt)[None])[0]

    seq = [frames[i] for i in range(0, len(frames), gap)]
    keys = {f"previous@{s:g}": s for s in shares}
    prev: dict[str, np.ndarray | None] = dict.fromkeys(list(keys) + ["rule+previous"])  # each one's last completion
    rows = []
    for t, f in enumerate(seq):
        masks = {"grid": grid_pattern(f.shape, budget),
                 "rule": twopass_rule_pattern(f.depth, budget, sigma, rule_share, blur, dt)}
        stale = dict.fromkeys(masks, float("nan"))
        for k, s in keys.items():
            if prev[k] is None:  # the first frame: no previous one, the rule's two passes
                masks[k], stale[k] = masks["rule"], float("nan")
            else:
                masks[k] = gaussian_sampling(previous_frame_importance(prev[k], blur), budget, sigma, grid_fraction=s)
                stale[k] = float(evaluate("rmse", f.depth, prev[k], dt))
        first = _sense(f.depth, first_pass(f.shape, budget, rule_share), dt)
        q2 = with_previous(depth_edge_importance(first, blur), prev["rule+previous"], blur)
        masks["rule+previous"] = second_pass(q2, budget, sigma, rule_share)
        stale["rule+previous"] = float("nan") if prev["rule+previous"] is None else \
            float(evaluate("rmse", f.depth, prev["rule+previous"], dt))
        for k, m in masks.items():
            assert int(m.sum()) == budget
            y = complete(f, m)
            if k in prev:
                prev[k] = y
            rows.append({"gap": gap, "t": t, "frame": f.name, "pattern": k, "samples": int(m.sum()),
                         "rmse": float(evaluate("rmse", f.depth, y, dt)), "prior_rmse": stale[k]})
    return rows


def summarize(rows: list[dict]) -> dict:
    """Per gap and pattern: mean RMSE, change against the grid, share of frames below it, by motion half."""
    out = {}
    for gap in sorted({int(r["gap"]) for r in rows}):
        rs = [r for r in rows if int(r["gap"]) == gap]
        grid = {r["frame"]: float(r["rmse"]) for r in rs if r["pattern"] == "grid"}
        g = out.setdefault(str(gap), {})
        for pat in dict.fromkeys(r["pattern"] for r in rs):
            mine = [r for r in rs if r["pattern"] == pat]
            e = np.array([float(r["rmse"]) for r in mine])
            ge = np.array([grid[r["frame"]] for r in mine])
            m = {"frames": len(mine), "rmse": float(e.mean()), "vs_grid": float(e.mean() / ge.mean() - 1),
                 "below_grid": float(np.mean(e < ge))}
            stale = np.array([float(r["prior_rmse"]) for r in mine])
            ok = np.isfinite(stale)
            if ok.sum() >= 4:  # halves by the prior's error against this frame (a proxy for motion)
                cut = float(np.median(stale[ok]))
                for name, sel in (("slow", ok & (stale <= cut)), ("fast", ok & (stale > cut))):
                    m[name] = {"frames": int(sel.sum()), "vs_grid": float(e[sel].mean() / ge[sel].mean() - 1),
                               "prior_rmse_max" if name == "slow" else "prior_rmse_min":
                                   cut if name == "slow" else float(stale[sel].min())}
            g[pat] = m
    return out


def markdown(summary: dict, meta: dict) -> str:
    lines = [f"# Video prior study: {meta['data']} ({meta['split']}), B = {meta['budget']}, DT {meta['dt']:g} m",
             "", f"`{meta['command']}`", "",
             "| gap | pattern | frames | RMSE | vs grid | frames below grid | slow half vs grid | fast half vs grid |",
             "|---|---|---|---|---|---|---|---|"]
    for gap, pats in summary.items():
        for pat, m in pats.items():
            slow = f"{m['slow']['vs_grid']:+.1%}" if "slow" in m else ""
            fast = f"{m['fast']['vs_grid']:+.1%}" if "fast" in m else ""
            lines.append(f"| {gap} | {pat} | {m['frames']} | {m['rmse']:.4f} | {m['vs_grid']:+.1%} | "
                         f"{m['below_grid']:.0%} | {slow} | {fast} |")
    return "\n".join(lines) + "\n"



def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a dataset in the reference layout (frames in time order)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--budget", type=float, default=0.01, help="a fraction of the frame (default 1%%)")
    ap.add_argument("--dt", type=float, default=4.0, help="DT in metres (default 4)")
    ap.add_argument("--sigma", type=float, default=3.0, help="Gaussian sampling sigma in px (default 3)")
    ap.add_argument("--rule-share", type=float, default=0.5, help="the two-pass rule's first-pass share (0.5)")
    ap.add_argument("--shares", type=float, nargs="+", default=[0.05, 0.5], help="grid shares of previous@s")
    ap.add_argument("--blur", type=float, default=1.0, help="blur of the depth-edge maps in px (default 1)")
    ap.add_argument("--gaps", type=int, nargs="+", default=[1], help="keep one frame in g (default 1)")
    ap.add_argument("--max-frames", type=int, default=0, help="the first N frames only (0 = all)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    from qguide.data import load_reference_split

    frames = load_reference_split(args.data, args.split)
    frames = [frames[i] for i in range(len(frames) if not args.max_frames else min(args.max_frames, len(frames)))]
    h, w = frames[0].shape
    budget = int(round(args.budget * h * w)) if args.budget < 1 else int(args.budget)
    rows = []
    for gap in args.gaps:
        rows += sequence_rows(frames, budget, args.sigma, args.rule_share, args.shares, args.blur, args.dt, gap)
    out = Path(args.out)
    write_rows_atomic(out / "rows.csv", rows)
    summary = summarize(rows)
    meta = {"data": args.data, "split": args.split, "frame_size": [h, w], "budget": budget, "dt": args.dt,
            "sigma": args.sigma, "rule_share": args.rule_share, "shares": args.shares, "blur": args.blur,
            "gaps": args.gaps, "completion": "linear interpolation",
            "command": "python scripts/video_prior_study.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    write_text_atomic(out / "summary.json", json.dumps({"meta": meta, "summary": summary}, indent=2))
    write_text_atomic(out / "summary.md", markdown(summary, meta))
    print(markdown(summary, meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
