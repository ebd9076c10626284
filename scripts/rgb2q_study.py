"""RGB2Q variants on a finished run: how much each one's Q-hat helps, without rerunning the pipeline.

    python scripts/rgb2q_study.py --run runs/7scenes --name base
    python scripts/rgb2q_study.py --run runs/7scenes --name aug --set train.rgb2q.colour_aug=0.2 --set train.rgb2q.scale_aug=1.2
    python scripts/rgb2q_study.py --run runs/7scenes --name p2p --set rgb2q.name=pix2pixhd --set train.rgb2q.adversarial=false
    python scripts/rgb2q_study.py --run runs/7scenes --name ens3 --ensemble 3

For each variant: a resumable variant of the run (:meth:`qguide.pipeline.Run.variant`, in
``<run>/variants/<name>``, with the ``--set`` overrides) runs the pipeline's own ``rgb2q`` stage
(everything upstream is taken over from the run, not recomputed); then the study
samples importance patterns of its Q-hat with the run's chosen sigma, blur and grid share
(``sigma/sigma.json``), and feeds them, and the run's grid patterns, to the run's DepthReconRand
and to linear interpolation. ``--target-blur`` (a target no stage has) and ``--seed`` (a training
seed without changing the run's data) train the translator by hand instead, with the variant's
training settings, in ``<run>/rgb2q_study/<name>/seed<S>``; ``--ensemble K`` averages the Q-hat of
K translators trained with consecutive seeds (the study's own switch; no configuration key). It prints and appends to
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

from qguide.core.config import parse_value
from qguide.core.errors import ConfigError, QGuideError
from qguide.pipeline import Run, write_json_atomic


def _overrides(items: list[str]) -> dict:
    """``--set KEY=VALUE`` items as a dict (values parsed as TOML, as ``qguide run --set`` does)."""
    out = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected key=value")
        out[k.strip()] = parse_value(v.strip())
    return out


def _train_by_hand(args, run: Run, overrides: dict, seed: int) -> Path:
    """RGB2Q trained with the variant's settings and training seed ``seed`` on Q (or Q blurred by
    ``--target-blur``), in ``<run>/rgb2q_study/<name>/seed<seed>`` (a rerun resumes)."""
    from qguide.patterns.importance import smooth_map
    from qguide.training import train_rgb2q

    v = Run(run.rundir, run.variant(overrides, name=args.name).cfg, progress=False, log=run.log)
    find = functools.partial(v.layout.qmaps().find, shape=v.frame_shape())

    def target(name):  # Q, or Q blurred (pixels without ground truth stay 0)
        q = find(name)
        if args.target_blur <= 0:
            return q
        qs = smooth_map(q, args.target_blur).astype(np.float32)
        qs[~(q > 0)] = 0.0
        return qs

    return train_rgb2q(v.cfg.rgb2q.name, {"size": v.cfg.rgb2q.size}, v.split("train"), v.split("validation"), target,
                       v.train_settings("rgb2q", seed=seed), run.rundir / "rgb2q_study" / args.name / f"seed{seed}",
                       depth_threshold=v.dt)


def _translator(args, run: Run, overrides: dict) -> tuple[Path, float]:
    """The RGB2Q checkpoint of the variant (trained, resumed or given) and its training seconds.

    Without ``--target-blur`` or ``--seed`` the first translator is the pipeline's own ``rgb2q``
    stage on a variant of the run; ``--ensemble K`` adds K - 1 more trained with the seeds that
    follow and averages their Q-hat (:func:`qguide.rgb2q.save_ensemble`).
    """
    from qguide.rgb2q import save_ensemble

    t0 = time.time()
    if args.checkpoint:
        return Path(args.checkpoint), 0.0
    if "run.seed" in overrides:
        raise ConfigError("--set run.seed would change the run's data and every network: give the translator's "
                          "training seed with --seed S")
    seed = run.seed if args.seed is None else args.seed
    if args.target_blur <= 0 and args.seed is None:
        first = run.variant(overrides, name=args.name).execute(stages=["rgb2q"]).path("rgb2q")
    else:
        first = _train_by_hand(args, run, overrides, seed)
    if args.ensemble <= 1:
        return first, time.time() - t0
    members = [first] + [_train_by_hand(args, run, overrides, seed + k) for k in range(1, args.ensemble)]
    out = run.rundir / "rgb2q_study" / args.name / f"ensemble{args.ensemble}.safetensors"
    save_ensemble(members, out)
    return out, time.time() - t0


def main(argv=None) -> int:
    from qguide.rgb2q import load_rgb2q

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
    ap.add_argument("--seed", type=int, default=None, help="training seed of the translator (default run.seed; "
                    "trained by hand, since run.seed would also change the run's data and networks)")
    ap.add_argument("--ensemble", type=int, default=1, metavar="K",
                    help="average the Q-hat of K translators trained with seeds SEED, SEED + 1, ... (default 1)")
    ap.add_argument("--max-frames", type=int, default=0, help="score only the first N test frames (0 = all)")
    args = ap.parse_args(argv)
    rundir = Path(args.run)
    try:
        run = Run.open(rundir, log=print)
        best, seconds = _translator(args, run, _overrides(args.set))
        model = load_rgb2q(best, device=run.cfg.run.device)
        settings = [dict(zip(("sigma", "smoothing", "grid_fraction"), (float(v) for v in t.split(":"))))
                    for t in args.sampling] or [dict(run.sampling_params("importance"))]
    except (QGuideError, ValueError) as exc:
        print(f"rgb2q_study: error: {exc}", file=sys.stderr)
        return 2
    test = run.split("test")
    frames = [test[i] for i in range(len(test) if args.max_frames <= 0 else min(args.max_frames, len(test)))]
    for params in settings:
        params["border"] = int(run.cfg.sampling.border)
        res = _evaluate(args, run, model, params, seconds, frames)
        print(json.dumps(res))
        log = rundir / "rgb2q_study.json"
        prev = json.loads(log.read_text()) if log.is_file() else []
        key = (res["name"], json.dumps(res["sampling"], sort_keys=True))
        write_json_atomic(log, [r for r in prev if (r["name"], json.dumps(r["sampling"], sort_keys=True)) != key]
                          + [res])
    return 0


def _evaluate(args, run, model, params, seconds, frames) -> dict:
    """Importance vs grid on the test frames for Q-hat as predicted and with flip averaging."""
    from qguide.data.frame import valid_mask
    from qguide.evaluate.protocol import evaluate_frame
    from qguide.patterns.kinds import PatternInputs, build_pattern
    from qguide.predictors import create_predictor
    from qguide.rgb2q.fidelity import qfidelity

    qstore = run.layout.qmaps()
    rand = run.predictor_for("random")
    linear = create_predictor("linear")
    budget = run.budget()
    variants = {"plain": ([], []), "flip_tta": ([], [])}  # Q-hat as predicted / averaged with its mirror image
    for f in frames:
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
    res = {"name": args.name, "set": args.set, "target_blur": args.target_blur, "seed": args.seed,
           "ensemble": args.ensemble, "train_seconds": round(seconds, 1),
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
