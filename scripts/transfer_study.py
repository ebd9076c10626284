"""Does a trained model transfer to another scene and sensor? Table 1 on frames it never saw.

    pip install scikit-image        # carries the Middlebury 2014 "Motorcycle" frame (no download)
    python scripts/transfer_study.py --model indoor --out /tmp/transfer
    python scripts/transfer_study.py --model indoor --out /tmp/transfer \\
        --variant "colour:rgb2q=runs/7s/rgb2q_study/colour/best.safetensors" \\
        --variant "half:qhat_scale=0.5" --variant "grid50:grid_fraction=0.5"

The frames of the other scene: the left image of Middlebury 2014 "Motorcycle" (Scharstein et al.,
GCPR 2014; structured-light stereo, a room and a sensor the shipped ``indoor`` model never saw),
as scikit-image ships it (741x500, ground-truth disparity, its calibration), turned into metric
depth ``Z = f * b / (d + doffs)``. Five frames are cut from it at the model's aspect ratio and
resized to its training size with :func:`qguide.data.resize.resize_frame`: the centred
full-height crop and the four non-overlapping quadrants. They are five views of one scene, not
five scenes; the note of every result says so.

For every variant of the model (its own RGB2Q, or another checkpoint; a Q-hat resolution factor;
a coarse-grid share) and every frame: the importance pattern of Q-hat (paper Step 4 with the
model's chosen sigma and blur), the grid, superpixels, image edges, 10 random patterns, and the
oracle pattern of the true Q of DepthReconRand (Algorithm 1, J = 20, on the frame itself), all with
the same budget B. Each is completed by the model's network for its kind (DepthReconQ for
importance and oracle, DepthReconRand otherwise) and by linear interpolation of the same samples
(with the oracle of linear interpolation's own Q). RMSE up to the model's DT. The summary
(``<out>/transfer.json``, ``<out>/transfer.md``) gives the mean RMSE of each pattern, importance
against the grid and random, the share of frames where it beats the grid, and the Spearman
correlation of Q-hat with the true Q. Written atomically; a rerun recomputes (a few minutes).
``--write-frames DIR`` also writes the five frames as a dataset, so that the user's own check,
``qguide simulate --model indoor --data DIR --against grid``, can be run on them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from qguide.data.middlebury import crop_boxes, depth_from_disparity, motorcycle_frames  # noqa: F401 (the study's frames)

def parse_variant(text: str) -> dict:
    """``NAME[:key=value,...]`` with keys ``rgb2q`` (checkpoint), ``qhat_scale``, ``grid_fraction``."""
    from qguide.core.errors import ConfigError

    name, _, rest = text.partition(":")
    out = {"name": name.strip()}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        k, sep, v = item.partition("=")
        if not sep or k not in ("rgb2q", "qhat_scale", "grid_fraction"):
            raise ConfigError(f"--variant {text!r}: expected NAME:rgb2q=PATH,qhat_scale=S,grid_fraction=G")
        out[k] = v if k == "rgb2q" else float(v)
    if not out["name"]:
        raise ConfigError(f"--variant {text!r}: empty name")
    return out


def rmse(frame, pred, mask, dt) -> float:
    """RMSE up to DT of ``pred`` completing what the sensor returns at ``mask`` on ``frame``."""
    from qguide.metrics import evaluate
    from qguide.qmaps import sparse_from_mask

    sparse = sparse_from_mask(frame.depth, mask, dt)
    y = pred.predict(frame.rgb[None], sparse[None])[0]
    return float(evaluate("rmse", frame.depth, y, dt))


def baselines(sampler, frames, budget: int, dt: float, J: int, seed: int) -> dict:
    """RMSE of the patterns that do not depend on RGB2Q, per frame: own network and linear."""
    from qguide.patterns.kinds import PatternInputs, build_pattern
    from qguide.predictors import create_predictor
    from qguide.qmaps import compute_qmap

    linear = create_predictor("linear")
    rand = sampler.predictor("random")
    out = {}
    for f in frames:
        rows = {}
        for kind in ("grid", "superpixel", "edges"):
            m = sampler.pattern(f.rgb, budget, kind)
            rows[kind] = (rmse(f, sampler.predictor(kind), m, dt), rmse(f, linear, m, dt))
        rnd = [sampler.pattern(f.rgb, budget, "random", seed=seed + j) for j in range(10)]
        rows["random"] = tuple(float(np.mean([rmse(f, p, m, dt) for m in rnd])) for p in (rand, linear))
        q = {}
        for net, p in (("own", rand), ("linear", linear)):  # the oracle of each predictor's own Q
            q[net] = compute_qmap(p, f.rgb, f.depth, budget, J=J, metric="rmse", depth_threshold=dt, rng=seed)
        params = sampler.sampling_for(f.shape, budget, "oracle")
        om = {net: build_pattern("oracle", PatternInputs(f.shape, qmap=q[net]), budget, params) for net in q}
        rows["oracle"] = (rmse(f, sampler.predictor("oracle"), om["own"], dt), rmse(f, linear, om["linear"], dt))
        out[f.name] = {"rmse": rows, "q": q["own"]}
    return out


def evaluate_variant(sampler, frames, base: dict, budget: int, dt: float) -> dict:
    """Importance of one variant against the baselines: mean RMSE, gains, wins, Q-hat fidelity."""
    from qguide.predictors import create_predictor
    from qguide.rgb2q.fidelity import qfidelity

    linear = create_predictor("linear")
    imp, spear = {}, []
    for f in frames:
        m = sampler.pattern(f.rgb, budget, "importance")
        imp[f.name] = (rmse(f, sampler.predictor("importance"), m, dt), rmse(f, linear, m, dt))
        spear.append(qfidelity(sampler.qhat(f.rgb), base[f.name]["q"], f.valid_mask(dt))["spearman"])
    res = {"spearman": float(np.nanmean(spear)), "frames": len(frames)}
    for col, net in ((0, "own"), (1, "linear")):
        means = {k: float(np.mean([base[n]["rmse"][k][col] for n in base])) for k in base[frames[0].name]["rmse"]}
        means["importance"] = float(np.mean([imp[n][col] for n in imp]))
        wins = float(np.mean([imp[n][col] < base[n]["rmse"]["grid"][col] for n in imp]))
        res[net] = {"rmse": {k: round(v, 5) for k, v in means.items()},
                    "importance_vs_grid": round(means["importance"] / means["grid"] - 1, 4),
                    "importance_vs_random": round(means["importance"] / means["random"] - 1, 4),
                    "oracle_vs_random": round(means["oracle"] / means["random"] - 1, 4),
                    "wins_vs_grid": wins}
    return res


def markdown(results: list[dict], meta: dict) -> str:
    lines = [f"Frames: {meta['frames']} ({meta['source']}), {meta['size'][0]}x{meta['size'][1]}, B = {meta['budget']}, "
             f"DT = {meta['dt']:g} m, RMSE in m; model `{meta['model']}`.", "",
             "| variant | Q-hat Spearman | P | random | grid | superpixels | edges | importance | oracle | "
             "importance vs grid | wins vs grid | importance vs random | oracle vs random |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        for net in ("own", "linear"):
            x = r[net]
            rm = x["rmse"]
            lines.append(f"| {r['name']} | {r['spearman']:.3f} | {'own networks' if net == 'own' else 'linear'} | "
                         + " | ".join(f"{rm[k]:.4f}" for k in ("random", "grid", "superpixel", "edges", "importance",
                                                               "oracle"))
                         + f" | {x['importance_vs_grid']:+.1%} | {x['wins_vs_grid']:.0%} | "
                         f"{x['importance_vs_random']:+.1%} | {x['oracle_vs_random']:+.1%} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from dataclasses import replace

    from qguide.pipeline import write_json_atomic, write_text_atomic
    from qguide.core.errors import QGuideError
    from qguide.patterns import resolve_budget
    from qguide.sensor.sampler import Sampler

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="indoor", help="pretrained model name or folder (default indoor)")
    ap.add_argument("--out", required=True, help="folder for transfer.json and transfer.md")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:key=value,...",
                    help="a variant (keys rgb2q, qhat_scale, grid_fraction); the model as shipped always comes first")
    ap.add_argument("--J", type=int, default=20, help="random patterns per frame of the oracle's Q (default 20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--write-frames", default=None, metavar="DIR",
                    help="also write the five frames as the test split of a dataset in the reference layout "
                         "(for qguide simulate --data DIR --against grid)")
    args = ap.parse_args(argv)
    try:
        variants = [{"name": "as shipped"}] + [parse_variant(v) for v in args.variant]
        sampler = Sampler.from_pretrained(args.model, verbose=False)
        H0, W0 = sampler.spec.train_shape
        dt = float(sampler.spec.depth_threshold)
        frames = motorcycle_frames((W0, H0))
        if args.write_frames:
            from qguide.data.convert import convert_dataset

            convert_dataset({"test": frames}, args.write_frames)
        budget = resolve_budget(sampler.spec.train_budget, (H0, W0))
        t0 = time.time()
        base = baselines(sampler, frames, budget, dt, args.J, args.seed)
        results = []
        for v in variants:
            spec = sampler.spec
            if "rgb2q" in v:
                spec = replace(spec, rgb2q=Path(v["rgb2q"]))
            if "grid_fraction" in v:
                spec = replace(spec, sampling={**spec.sampling, "grid_fraction": float(v["grid_fraction"])})
            s = Sampler(spec, qhat_scale=v.get("qhat_scale"), verbose=False)
            res = {**v, **evaluate_variant(s, frames, base, budget, dt)}
            results.append(res)
            print(json.dumps(res))
    except QGuideError as exc:
        print(f"transfer_study: error: {exc}", file=sys.stderr)
        return 2
    meta = {"model": args.model, "source": "Middlebury 2014 Motorcycle via scikit-image; full-height centre crop "
            "and its four quadrants", "frames": len(frames), "size": [W0, H0], "budget": budget, "dt": dt,
            "J": args.J, "seed": args.seed, "seconds": round(time.time() - t0, 1),
            "per_frame": {n: {k: list(v) for k, v in b["rmse"].items()} for n, b in base.items()}}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "transfer.json", {"meta": meta, "results": results})
    write_text_atomic(out / "transfer.md", markdown(results, meta))
    print(markdown(results, meta), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
