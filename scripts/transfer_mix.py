"""What makes RGB2Q transfer to another scene? Training data varied by synthetic scenes, measured on a scene it never saw.

    python scripts/transfer_mix.py --run runs/7scenes --out /tmp/transfer_mix
    python scripts/transfer_mix.py --run runs/7scenes --out /tmp/transfer_mix --variants kitchen,mix --seeds 0,1

Linear interpolation is P throughout (its Q maps are cheap and need no network, as in the issue's
transfer check). From a finished ``7scenes`` run (its converted frames and configuration) this
trains the run's RGB2Q (``rgb2q.*`` of its configuration) on:

- ``kitchen``: the run's training frames and their Q maps (Algorithm 1, J from the run);
- ``mix``: the same frames plus as many frames of qguide's synthetic street scenes
  (:func:`qguide.data.synthetic.synthesize_frame` at the run's frame size), their depth scaled by
  DT / 100 m into the sensor's range (interpolation commutes with the scale, so their Q is the
  street's Q in the kitchen's units): colour edges without depth edges, depth edges without colour
  edges, in a layout nothing like the kitchen's;
- ``synthetic``: the synthetic frames alone;
- ``kitchen_aug``: the kitchen frames with colour jitter 0.2 and scale augmentation 1.2.

Every variant stops early on the run's kitchen validation frames, so none sees the test scene.
Each is scored with the run's sampling parameters (``sigma/sigma.json``) on (1) the run's kitchen
test frames and (2) the five Middlebury "Motorcycle" frames (:mod:`qguide.data.middlebury`, another
room and sensor): importance (Q-hat) against the grid and random patterns, all completed by
interpolation, and the oracle of the true Q. Results go to ``<out>/transfer_mix.json`` and
``<out>/transfer_mix.md`` (atomic writes); Q maps and trained translators are cached under
``<out>`` so a rerun resumes.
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
from qguide.pipeline import Run, write_json_atomic, write_text_atomic
from qguide.core.store import FrameStore

VARIANTS = ("kitchen", "mix", "synthetic", "kitchen_aug")
SYNTH_RANGE_M = 100.0  # the synthetic scenes' sensor range, mapped onto the run's DT


def synthetic_frames(n: int, size: tuple[int, int], dt: float, seed0: int):
    """``n`` synthetic street frames at ``size = (W, H)``, depth scaled by ``dt / 100 m``, nothing beyond ``dt``."""
    from qguide.data.frame import Frame
    from qguide.data.synthetic import synthesize_frame

    out = []
    for i in range(n):
        f = synthesize_frame(size[0], size[1], seed=seed0 + i)
        d = f.depth * np.float32(dt / SYNTH_RANGE_M)
        d[~(d <= dt)] = 0.0
        out.append(Frame(rgb=f.rgb, depth=d.astype(np.float32), name=f"synth-{seed0 + i:05d}"))
    return out


def qmaps_for(frames, store: FrameStore, group: str, budget: int, J: int, dt: float, seed: int) -> dict:
    """Q of linear interpolation for every frame (cached per frame in ``store`` under ``group``)."""
    from qguide.predictors import create_predictor
    from qguide.qmaps import compute_qmap

    P = create_predictor("linear")
    for i, f in enumerate(frames):
        if not store.has(group, f.name):
            store.save(group, f.name, compute_qmap(P, f.rgb, f.depth, budget, J=J, metric="rmse", depth_threshold=dt,
                                                   rng=seed * 100003 + i).astype(np.float32))
    return {f.name: store.load(group, f.name) for f in frames}


def score(model, frames, q: dict, budget: int, dt: float, params: dict, seed: int) -> dict:
    """Importance (Q-hat), grid, random (5 patterns) and oracle, completed by interpolation: mean RMSE, gains, wins."""
    from qguide.patterns import grid_pattern, random_pattern
    from qguide.patterns.kinds import PatternInputs, build_pattern
    from qguide.predictors import create_predictor
    from qguide.rgb2q.fidelity import qfidelity

    P = create_predictor("linear")

    def rmse(f, m):
        return evaluate_frame(f, {"p": P}, {"p": m}, dt)[0]["rmse"]

    rows, spear = [], []
    rng = np.random.default_rng(seed)
    for f in frames:
        qh = model.predict_q(f.rgb)
        spear.append(qfidelity(qh, q[f.name], f.valid_mask(dt))["spearman"])
        rows.append({"importance": rmse(f, build_pattern("importance", PatternInputs(f.shape, qmap=qh), budget, params)),
                     "oracle": rmse(f, build_pattern("oracle", PatternInputs(f.shape, qmap=q[f.name]), budget, params)),
                     "grid": rmse(f, grid_pattern(f.shape, budget)),
                     "random": float(np.mean([rmse(f, random_pattern(f.shape, budget, rng=rng)) for _ in range(5)]))})
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    return {"frames": len(frames), "spearman": float(np.nanmean(spear)), "rmse": {k: round(v, 5) for k, v in mean.items()},
            "importance_vs_grid": round(mean["importance"] / mean["grid"] - 1, 4),
            "importance_vs_random": round(mean["importance"] / mean["random"] - 1, 4),
            "oracle_vs_random": round(mean["oracle"] / mean["random"] - 1, 4),
            "wins_vs_grid": float(np.mean([r["importance"] < r["grid"] for r in rows]))}


def markdown(results: list[dict]) -> str:
    lines = ["| variant | seed | train frames | test scene | frames | Q-hat Spearman | random | grid | importance | oracle | "
             "importance vs grid | wins vs grid | importance vs random | oracle vs random |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        for scene in ("kitchen", "motorcycle"):
            x = r[scene]
            lines.append(f"| {r['variant']} | {r['seed']} | {r['train_frames']} | {scene} | {x['frames']} | "
                         f"{x['spearman']:.3f} | " + " | ".join(f"{x['rmse'][k]:.4f}" for k in
                                                               ("random", "grid", "importance", "oracle"))
                         + f" | {x['importance_vs_grid']:+.1%} | {x['wins_vs_grid']:.0%} | "
                         f"{x['importance_vs_random']:+.1%} | {x['oracle_vs_random']:+.1%} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from qguide.rgb2q import load_rgb2q
    from qguide.training import train_rgb2q

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a finished 7scenes run folder (its frames, config and sigma)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument("--seeds", default="0", help="comma-separated training seeds (default 0)")
    args = ap.parse_args(argv)
    try:
        variants = [v.strip() for v in args.variants.split(",") if v.strip()]
        for v in variants:
            if v not in VARIANTS:
                raise ConfigError(f"--variants: unknown variant {v!r}; known: {', '.join(VARIANTS)}")
        seeds = [int(s) for s in args.seeds.split(",")]
        rundir, out = Path(args.run), Path(args.out)
        run = Run.open(rundir)
        cfg = run.cfg
        aug = Run.open(rundir, {"train.rgb2q.colour_aug": 0.2, "train.rgb2q.scale_aug": 1.2})
        train, val, test = (list(run.split(s)) for s in ("train", "validation", "test"))
        H, W = run.frame_shape()
        dt, budget, J = run.dt, run.budget(), int(cfg.sampling.J)
        params = {**run.sampling_params("importance"), "border": int(cfg.sampling.border)}
        synth = synthetic_frames(len(train), (W, H), dt, seed0=10_000)
        moto = motorcycle_frames((W, H))
        t0 = time.time()
        q, store = {}, FrameStore(out / "qmaps", "q")
        for name, frames in (("kitchen_train", train), ("kitchen_val", val), ("kitchen_test", test),
                             ("synthetic", synth), ("motorcycle", moto)):
            q.update(qmaps_for(frames, store, name, budget, J, dt, run.seed))
        print(f"Q maps: {time.time() - t0:.0f} s", flush=True)
        results = []
        log = out / "transfer_mix.json"
        prev = json.loads(log.read_text()) if log.is_file() else []
        for seed in seeds:
            for v in variants:
                frames = {"kitchen": train, "kitchen_aug": train, "mix": train + synth, "synthetic": synth}[v]
                trun = aug if v == "kitchen_aug" else run
                t1 = time.time()
                best = train_rgb2q(trun.cfg.rgb2q.name, {"size": trun.cfg.rgb2q.size}, frames, val, q.__getitem__,
                                   trun.train_settings("rgb2q", seed=seed), out / f"{v}_s{seed}", depth_threshold=dt)
                model = load_rgb2q(best, device=cfg.run.device)
                res = {"variant": v, "seed": seed, "train_frames": len(frames), "train_seconds": round(time.time() - t1, 1),
                       "kitchen": score(model, test, q, budget, dt, params, seed),
                       "motorcycle": score(model, moto, q, budget, dt, params, seed)}
                print(json.dumps(res), flush=True)
                results.append(res)
                prev = [r for r in prev if (r["variant"], r["seed"]) != (v, seed)] + [res]
                write_json_atomic(log, prev)
                write_text_atomic(out / "transfer_mix.md", markdown(prev))
    except QGuideError as exc:
        print(f"transfer_mix: error: {exc}", file=sys.stderr)
        return 2
    print(markdown(prev), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
