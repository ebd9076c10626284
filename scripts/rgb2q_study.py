"""RGB2Q variants on a finished run: how much each one's Q-hat helps, without rerunning the pipeline.

    python scripts/rgb2q_study.py --run runs/7scenes --name base
    python scripts/rgb2q_study.py --run runs/7scenes --name aug --set rgb2q.colour_aug=0.2 --set rgb2q.scale_aug=1.2
    python scripts/rgb2q_study.py --run runs/7scenes --name p2p --set rgb2q.name=pix2pixhd --set rgb2q.adversarial=false

For each variant: train RGB2Q on the run's training frames and Q maps (validation frames for
early stopping, as the ``rgb2q`` stage does, with the run's configuration and the ``--set``
overrides), predict Q-hat on the test frames, sample importance patterns with the run's chosen
sigma, blur and grid share (``sigma/sigma.json``), and feed them, and the run's grid patterns, to
the run's DepthReconRand and to linear interpolation. It prints and appends to
``<run>/rgb2q_study.json`` the test Spearman of Q-hat with Q, the RMSE of both patterns and the
share of test frames where importance beats the grid, for Q-hat as predicted and averaged with
the Q-hat of the mirrored frame (flip test-time augmentation). A proxy for the ``qhat`` ->
``recon_importance`` chain (no DepthReconQ is trained): it ranks translators at a fraction of the
cost of a rerun.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    from qguide._io import write_json_atomic
    from qguide.config import load_config
    from qguide.patterns.importance import smooth_map
    from qguide.pipeline.recon import train_config
    from qguide.pipeline.run import Run
    from qguide.rgb2q import load_rgb2q
    from qguide.training import train_rgb2q

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a finished run folder (qguide run)")
    ap.add_argument("--name", required=True, help="name of the variant (its training folder and result row)")
    ap.add_argument("--set", action="append", default=[], help="configuration override KEY=VALUE (repeatable)")
    ap.add_argument("--target-blur", type=float, default=0.0,
                    help="train on Q blurred by this many pixels (Gaussian; zeros kept), not on Q as computed")
    ap.add_argument("--sampling", action="append", default=[], metavar="SIGMA:BLUR:SHARE",
                    help="sample Q-hat with these parameters instead of the run's choice (repeatable: one result each)")
    ap.add_argument("--checkpoint", default=None, help="evaluate this RGB2Q checkpoint instead of training one "
                    "(e.g. the run's own, <run>/rgb2q/best.safetensors)")
    args = ap.parse_args(argv)
    rundir = Path(args.run)
    cfg = load_config(rundir / "config.toml", overrides=args.set)
    run = Run(rundir, cfg, progress=False, log=lambda s: None)
    train, val, test = run.split("train"), run.split("validation"), run.split("test")
    out = rundir / "rgb2q_study" / args.name
    qstore = run.layout.qmaps()
    t0 = time.time()
    find = functools.partial(qstore.find, shape=run.frame_shape())

    def target(name):  # the training target: Q, or Q blurred (pixels without ground truth stay 0)
        q = find(name)
        if args.target_blur <= 0:
            return q
        qs = smooth_map(q, args.target_blur).astype(np.float32)
        qs[~(q > 0)] = 0.0
        return qs

    best = Path(args.checkpoint) if args.checkpoint else train_rgb2q(cfg.rgb2q.name, {"size": cfg.rgb2q.size}, train, val,
                       target,
                       train_config(cfg.rgb2q, run.seed, cfg.run.device, False), out, depth_threshold=run.dt)
    seconds = time.time() - t0
    model = load_rgb2q(best, device=cfg.run.device)
    settings = [dict(zip(("sigma", "smoothing", "grid_fraction"), (float(v) for v in t.split(":"))))
                for t in args.sampling] or [dict(run.sampling_params("importance"))]
    for params in settings:
        params["border"] = int(cfg.sampling.border)
        res = _evaluate(args, run, model, params, seconds, test, qstore)
        print(json.dumps(res))
        log = rundir / "rgb2q_study.json"
        prev = json.loads(log.read_text()) if log.is_file() else []
        key = (res["name"], json.dumps(res["sampling"], sort_keys=True))
        write_json_atomic(log, [r for r in prev if (r["name"], json.dumps(r["sampling"], sort_keys=True)) != key]
                          + [res])
    return 0


def _evaluate(args, run, model, params, seconds, test, qstore) -> dict:
    """Importance vs grid on the test frames for Q-hat as predicted and with flip averaging."""
    from qguide.data.frame import valid_mask
    from qguide.evaluate import evaluate_frame
    from qguide.patterns.kinds import PatternInputs, build_pattern
    from qguide.predictors import create_predictor
    from qguide.rgb2q.fidelity import qfidelity

    rand = run.predictor_for("random")
    linear = create_predictor("linear")
    budget = run.budget()
    variants = {"plain": ([], []), "flip_tta": ([], [])}  # Q-hat as predicted / averaged with its mirror image
    for i in range(len(test)):
        f = test[i]
        qh = model.predict_q(f.rgb)
        q_tta = 0.5 * (qh + model.predict_q(np.ascontiguousarray(f.rgb[:, ::-1]))[:, ::-1])
        grid = run.layout.patterns("grid").load_mask("test", f.name, f.shape)
        q = qstore.load("test", f.name, f.shape)
        for key, m in (("plain", qh), ("flip_tta", q_tta)):
            rows, spearman = variants[key]
            spearman.append(qfidelity(m, q, valid_mask(f.depth, run.dt))["spearman"])
            mask = build_pattern("importance", PatternInputs(f.shape, qmap=m), budget, params)
            rows.extend(evaluate_frame(f, {"importance": rand, "grid": rand}, {"importance": mask, "grid": grid},
                                       run.dt, columns={"linear": linear}))
    res = {"name": args.name, "set": args.set, "target_blur": args.target_blur, "train_seconds": round(seconds, 1),
           "sampling": params}
    for key, (rows, spearman) in variants.items():
        res[key] = {"test_spearman": float(np.nanmean(spearman))}
        for net in ("own", "linear"):
            by = {k: {r["frame"]: r["rmse"] for r in rows if r["pattern"] == k and r["network"] == net}
                  for k in ("importance", "grid")}
            imp = np.array([by["importance"][n] for n in by["grid"]])
            grd = np.array(list(by["grid"].values()))
            res[key]["depthreconrand" if net == "own" else "linear"] = {
                "importance_rmse": round(float(imp.mean()), 5), "grid_rmse": round(float(grd.mean()), 5),
                "vs_grid": round(float(imp.mean() / grd.mean() - 1), 4), "wins": float((imp < grd).mean())}
    return res

if __name__ == "__main__":
    sys.exit(main())
