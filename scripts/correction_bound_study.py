"""How far may a learned P stray from interpolation? DepthReconRand with another correction bound, at home and on another scene.

    python scripts/correction_bound_study.py --run runs/7s --bound 0.25 --out /tmp/bound

The completion networks predict a bounded relative correction of linear interpolation,
``prior * exp(bound * tanh(out))`` (:func:`qguide.nets.common.bounded_relative`; the networks'
default bound is 1, a factor in [0.37, 2.7]). This trains the run's DepthReconRand again
(``predictor`` section of its configuration, seed 0, random patterns, early stopping on its
validation frames) with ``correction_bound = BOUND``, and feeds 5 random patterns per frame of
(1) the run's test frames and (2) the five Middlebury "Motorcycle" frames
(:func:`qguide.data.middlebury.motorcycle_frames`) to the run's own DepthReconRand, to the new one and to linear interpolation.
With ``--room NAME=DIR`` (repeatable) it also scores them on the test split of another room (a
dataset in the reference layout at the run's frame size, e.g. from ``qguide convert``): the bound is
then chosen on rooms the run never saw, not at home.
It prints the mean RMSE of each and its difference to interpolation, and writes them to
``<out>/bound<BOUND>.json``. The trained network is cached in ``<out>/bound<BOUND>/`` (a rerun
resumes).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from qguide.data.middlebury import motorcycle_frames
from qguide.core.errors import ConfigError, QGuideError
from qguide.evaluate.protocol import evaluate_frame
from qguide.pipeline import Run, write_json_atomic


def _scores(nets: dict, frames, budget: int, dt: float, seed: int) -> dict:
    from qguide.patterns import random_pattern

    rng = np.random.default_rng(seed)
    res = {k: [] for k in nets}
    for f in frames:
        for _ in range(5):
            mask = random_pattern(f.shape, budget, rng=rng)
            for k, p in nets.items():
                res[k].append(evaluate_frame(f, {"random": p}, {"random": mask}, dt)[0]["rmse"])
    lin = float(np.mean(res["linear"]))
    return {k: {"rmse": round(float(np.mean(v)), 5), "vs_linear": round(float(np.mean(v)) / lin - 1, 4)}
            for k, v in res.items()}


def main(argv=None) -> int:
    from qguide.predictors import create_predictor
    from qguide.training import train_recon

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a finished run folder with a learned P (e.g. the 7scenes preset)")
    ap.add_argument("--bound", type=float, required=True, help="correction bound of the new network (> 0)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--room", action="append", default=[], metavar="NAME=DIR",
                    help="also score on the test split of this dataset (repeatable): a room the run never saw")
    args = ap.parse_args(argv)
    try:
        if not args.bound > 0:
            raise ConfigError(f"--bound must be > 0, got {args.bound}")
        rooms = {}
        for text in args.room:
            name, sep, folder = text.partition("=")
            if not sep or not name.strip() or not folder.strip():
                raise ConfigError(f"--room {text!r}: expected NAME=DIR")
            from qguide.data import load_reference_split

            rooms[name.strip()] = load_reference_split(folder.strip(), "test")
        rundir, out = Path(args.run), Path(args.out)
        run = Run.open(rundir)
        cfg = run.cfg
        if not run.learned():
            raise ConfigError(f"{rundir}: P is {cfg.predictor.name}, which has no correction to bound")
        t0 = time.time()
        best = train_recon(model_name=cfg.predictor.name,
                           model_kwargs={**run.network_kwargs(), "correction_bound": args.bound},
                           train_frames=run.split("train"), val_frames=run.split("validation"), pattern="random",
                           budget=run.budget(), metric=cfg.sampling.metric, depth_threshold=run.dt,
                           cfg=run.train_settings("recon"),
                           out_dir=out / f"bound{args.bound:g}")
        seconds = time.time() - t0
        nets = {"run": run.predictor_for("random"), f"bound {args.bound:g}":
                create_predictor(cfg.predictor.name, checkpoint=str(best), device=cfg.run.device),
                "linear": create_predictor("linear")}
        H, W = run.frame_shape()
        res = {"bound": args.bound, "train_seconds": round(seconds, 1),
               "test": _scores(nets, list(run.split("test")), run.budget(), run.dt, run.seed),
               "motorcycle": _scores(nets, motorcycle_frames((W, H)), run.budget(), run.dt, run.seed),
               **{f"room {k}": _scores(nets, v, run.budget(), run.dt, run.seed) for k, v in rooms.items()}}
    except QGuideError as exc:
        print(f"correction_bound_study: error: {exc}", file=sys.stderr)
        return 2
    write_json_atomic(out / f"bound{args.bound:g}.json", res)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
