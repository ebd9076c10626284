"""Does Q-hat know where a room's depth is hard? The pattern check's statistic on every frame.

    python scripts/pattern_check_study.py --model indoor --data /tmp/tum100 --out /tmp/pcs/tum
    python scripts/pattern_check_study.py --model indoor --data /tmp/kitchen160 --out /tmp/pcs/kitchen

For every frame of a split with ground truth, at the model's training share of the frame: the
importance pattern (Q-hat at the model's grid share, paper Step 4) and the grid, each with exactly
B samples, both completed by linear interpolation and scored against the ground truth (RMSE up
to DT); and on the importance samples, Q-hat's agreement with their held-out interpolation error
(:func:`qguide.sensor.patterncheck.qhat_agreement`), which needs no ground truth. The frame's
rows go to ``<out>/rows.csv``, the summary (mean gain against the grid, share of frames won,
mean agreement and its spread, and the rank correlation of per-frame agreement and gain) to
``<out>/summary.json``, written atomically with the arguments.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def study(sampler, frames, budget=None) -> tuple[list[dict], dict]:
    """Rows (one per frame) and the summary; pure apart from the sampler's networks."""
    from scipy.stats import spearmanr

    from qguide.metrics import evaluate
    from qguide.patterns import resolve_budget
    from qguide.patterns.twopass import first_pass
    from qguide.predictors import create_predictor
    from qguide.sensor.patterncheck import qhat_agreement

    dt = float(sampler.spec.depth_threshold or np.inf)
    lin = create_predictor("linear")
    h0, w0 = sampler.spec.train_shape
    share = sampler.spec.train_budget / (h0 * w0) if budget is None else budget
    rows = []
    for f in frames:
        B = resolve_budget(share, f.depth.shape)
        row = {"frame": f.name, "samples": B}
        for kind in ("importance", "grid"):
            mask = sampler.pattern(f.rgb, B, kind)
            sparse = sampler.sense(f.depth, mask, dt)
            y = lin.predict(f.rgb[None], sparse[None])[0]
            row[f"{kind}_rmse"] = float(evaluate("rmse", f.depth, y, dt))
            if kind == "importance":
                g = sampler.sampling_for(f.depth.shape, B)["grid_fraction"]
                placed = mask & ~first_pass(mask.shape, B, g)
                row["agreement"] = qhat_agreement(sampler.qhat(f.rgb), sparse, placed,
                                                  lambda s: lin.predict(f.rgb[None], s[None])[0])
        row["gain"] = row["importance_rmse"] / row["grid_rmse"] - 1.0
        rows.append(row)
    a = np.array([r["agreement"] for r in rows], dtype=np.float64)
    gain = np.array([r["gain"] for r in rows], dtype=np.float64)
    ok = np.isfinite(a)
    summary = {"frames": len(rows), "importance_rmse": float(np.mean([r["importance_rmse"] for r in rows])),
               "grid_rmse": float(np.mean([r["grid_rmse"] for r in rows])),
               "importance_wins": float((gain < 0).mean()), "agreement_mean": float(np.mean(a[ok])) if ok.any() else None,
               "agreement_sd": float(np.std(a[ok])) if ok.any() else None,
               "agreement_vs_gain_spearman": float(spearmanr(a[ok], gain[ok]).statistic) if ok.sum() > 2 else None}
    summary["importance_vs_grid"] = summary["importance_rmse"] / summary["grid_rmse"] - 1.0
    return rows, summary


def main(argv=None) -> int:
    from qguide.core.atomic import write_rows_atomic, write_text_atomic
    from qguide.data import load_reference_split
    from qguide.sensor.sampler import Sampler

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="a pretrained model name, model folder or run folder")
    ap.add_argument("--data", required=True, help="a dataset in the reference layout")
    ap.add_argument("--split", default="test")
    ap.add_argument("--max-frames", type=int, default=0)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    model = Path(args.model)
    sampler = (Sampler.from_run(model, device="cpu", verbose=False) if (model / "config.toml").is_file()
               and not (model / "model.json").is_file() else Sampler.from_pretrained(args.model, device="cpu", verbose=False))
    frames = load_reference_split(args.data, args.split)
    if args.max_frames:
        from qguide.data.resize import evenly

        frames = evenly(frames, min(args.max_frames, len(frames)))
    rows, summary = study(sampler, frames)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_rows_atomic(out / "rows.csv", rows)
    write_text_atomic(out / "summary.json", json.dumps({"args": vars(args), **summary}, indent=2) + "\n")
    print(f"{args.model} on {args.data} {args.split}: {summary['frames']} frames, importance vs grid (interpolated) "
          f"{summary['importance_vs_grid']:+.1%}, wins {summary['importance_wins']:.0%}; Q-hat agreement "
          f"{summary['agreement_mean']:.3f} (sd {summary['agreement_sd']:.3f}); agreement vs gain, per frame: "
          f"{summary['agreement_vs_gain_spearman']:+.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
