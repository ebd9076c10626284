"""Compare a run's DepthReconRand with linear interpolation from the same random samples.

    python scripts/compare_with_linear.py RUNDIR [--patterns 10]

For every test frame of the run, the evaluation's random patterns (same seeds as the
``evaluate`` stage) are fed to the run's DepthReconRand and to linear interpolation; prints mean
RMSE and REL over frames and the Q-hat fidelity of the run (mean Pearson/Spearman on test).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from qguide.metrics import depth_metrics
from qguide.patterns import random_pattern
from qguide.pipeline import Run
from qguide.predictors import create_predictor
from qguide.qmaps import sparse_from_mask
from qguide.core.seeding import derive_rng


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rundir")
    ap.add_argument("--patterns", type=int, default=10)
    args = ap.parse_args(argv)
    rd = Path(args.rundir)
    run = Run.open(rd)
    test, B = run.split("test"), run.budget()
    preds = {"DepthReconRand (" + run.cfg["predictor.name"] + ")": run.predictor_for("random"),
             "linear interpolation": create_predictor("linear")}
    res = {k: {"rmse": [], "rel": []} for k in preds}
    for i in range(len(test)):
        f = test[i]
        masks = [random_pattern(f.shape, B, derive_rng(run.seed, "eval-random", f.name, k)) for k in range(args.patterns)]
        sparse = np.stack([sparse_from_mask(f.depth, m, run.dt) for m in masks])
        rgb = np.broadcast_to(f.rgb, (len(masks),) + f.rgb.shape)
        for name, p in preds.items():
            out = p.predict(rgb, sparse)
            ms = [depth_metrics(f.depth, o, run.dt) for o in out]
            for m in ("rmse", "rel"):
                res[name][m].append(np.mean([x[m] for x in ms]))
    print(f"{len(test)} test frames x {args.patterns} random patterns, B = {B}, DT = {run.dt:g} m")
    print("| predictor | RMSE [m] | REL |\n|---|---|---|")
    for name, r in res.items():
        print(f"| {name} | {np.mean(r['rmse']):.4f} | {np.mean(r['rel']):.4f} |")
    fid = run.layout.fidelity_file
    if fid.is_file():
        t = json.loads(fid.read_text())["test"]
        print(f"\nQ-hat vs true Q on test: mean Pearson {np.nanmean([x['pearson'] for x in t]):.3f}, "
              f"mean Spearman {np.nanmean([x['spearman'] for x in t]):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
