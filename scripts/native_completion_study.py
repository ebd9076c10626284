"""Study: a completion network trained at the camera's own resolution, through pixel_unshuffle.

Issues 26 and 30. A model's completion networks are trained at its 160x120. At a camera's 640x480
with 1% of the pixels, the density rule (:mod:`qguide.sensor.density`) runs them on the frame as
it is: they see the training share of samples, but four times as many pixels per object, lose to
interpolation of the same samples, and cost a U-Net pass over 640x480 (about 0.4 s on 2 cores).

This study trains the same U-Net with ``unshuffle=r`` (:class:`qguide.nets.unet.UNet`): the frame
is folded by ``pixel_unshuffle(r)`` so the network runs at 1/r of it with every sample in its own
channel, trained on frames at their native size with fresh uniform patterns of 1% (the recipe of
DepthReconRand, ``train.recon`` of the preset). It then completes the model's own patterns at the
native size (``Sampler.pattern`` of ``--model``: importance and grid) and compares:

* ``linear``: interpolation of the same samples;
* ``native``: the network trained here;
* ``model``: the model's network for the kind at the frame's size (``--model-network``; slow);

on the test split of the training source and on every ``--room`` (all its frames: a room the
network never saw), with the forward's p50 latency at batch 1. The checkpoint is resumable
(``OUT/network``), the results are written atomically to ``OUT/results.json``.

Examples: the kitchen alone (300 training frames at 640x480, the preset's 6 epochs), scored on its
test split and on the TUM office, which it never saw; then both rooms, added to a copy of the
shipped ``indoor`` model::

    python scripts/native_completion_study.py --out /tmp/native \\
        --room tum=tum:../shared/data/rgbd_dataset_freiburg1_rpy
    python scripts/native_completion_study.py --out /tmp/native2 --source 7scenes:../shared/data/7scenes-redkitchen \\
        --source tum:../shared/data/rgbd_dataset_freiburg1_rpy --add-to /tmp/indoor_copy
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from qguide.core.errors import ConfigError, QGuideError
from qguide.pipeline import Run, write_json_atomic

KITCHEN = "7scenes:../shared/data/7scenes-redkitchen"


def _source(text: str, max_frames=None, options=None) -> dict:
    fmt, sep, root = text.partition(":")
    if not sep or not fmt.strip():
        raise ConfigError(f"{text!r}: expected FORMAT:ROOT (for example {KITCHEN})")
    src = {"format": fmt.strip(), "root": root.strip() or "."}
    if max_frames:
        src["max_frames"] = list(max_frames)
    if options:
        src["options"] = dict(options)
    return src


def _frames(src: dict, splits) -> list:
    from qguide.data.sources import open_source

    ds = open_source(src)
    return [ds[s][i] for s in splits if s in ds for i in range(len(ds[s]))]


def _score(sampler, net, model_net: bool, frames, budget_share: float, dt: float, kinds) -> dict:
    """Mean RMSE per kind and completion, wins of the native network over interpolation, latency."""
    from qguide.metrics import evaluate
    from qguide.predictors.interpolation import linear_interpolate

    err = {k: {"linear": [], "native": [], **({"model": []} if model_net else {})} for k in kinds}
    ms = []
    for f in frames:
        h, w = f.depth.shape
        budget = max(1, int(round(budget_share * h * w)))
        for kind in kinds:
            sparse = sampler.sense(f.depth, sampler.pattern(f.rgb, budget, kind=kind))
            t = time.perf_counter()
            native = np.asarray(net.predict(f.rgb[None], sparse[None])).reshape(h, w)
            ms.append(1e3 * (time.perf_counter() - t))
            err[kind]["linear"].append(evaluate("rmse", f.depth, linear_interpolate(sparse), dt))
            err[kind]["native"].append(evaluate("rmse", f.depth, native, dt))
            if model_net:
                err[kind]["model"].append(evaluate("rmse", f.depth, sampler.complete(f.rgb, sparse, kind=kind,
                                                                                     completion="network"), dt))
    out = {"frames": len(frames), "forward_ms_p50": round(float(np.median(ms)), 1) if ms else None}
    for kind, e in err.items():
        lin, nat = np.array(e["linear"]), np.array(e["native"])
        out[kind] = {c: round(float(np.mean(v)), 5) for c, v in e.items()}
        out[kind]["native_vs_linear"] = round(float(nat.mean() / lin.mean() - 1), 4)
        out[kind]["native_lower_on"] = round(float(np.mean(nat < lin)), 3)
    return out


def _table(res: dict, kinds) -> str:
    lines = ["| frames | pattern | linear | native network | vs linear (lower on) | model's network | forward p50 |",
             "|---|---|---|---|---|---|---|"]
    for name, r in res["scores"].items():
        for kind in kinds:
            k = r[kind]
            lines.append(f"| {name} ({r['frames']}) | {kind} | {k['linear']:.4f} | {k['native']:.4f} | "
                         f"{k['native_vs_linear']:+.1%} ({k['native_lower_on']:.0%}) | "
                         f"{k['model']:.4f} | {r['forward_ms_p50']} ms |" if "model" in k else
                         f"| {name} ({r['frames']}) | {kind} | {k['linear']:.4f} | {k['native']:.4f} | "
                         f"{k['native_vs_linear']:+.1%} ({k['native_lower_on']:.0%}) | - | {r['forward_ms_p50']} ms |")
    return "\n".join(lines)


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--source", action="append", default=[],
                    help=f"FORMAT:ROOT of training frames (repeatable: every source's splits together; default {KITCHEN})")
    ap.add_argument("--max-frames", default="300,50,50", help="train,validation,test frames of each --source (0: all)")
    ap.add_argument("--options", default="{}", help="the source's format options, as JSON (synthetic: sizes)")
    ap.add_argument("--room", action="append", default=[], metavar="NAME=FORMAT:ROOT",
                    help="also score on every frame of this source (repeatable): a room the network never saw")
    ap.add_argument("--model", default="indoor", help="the model whose patterns are completed")
    ap.add_argument("--preset", default="indoor", help="the preset whose train.recon recipe trains the network")
    ap.add_argument("--size", default="cpu", help="the U-Net's size preset (tiny, cpu, paper)")
    ap.add_argument("--width", type=int, default=None, help="the U-Net's base channels (default: the size's)")
    ap.add_argument("--unshuffle", type=int, default=4, help="r: the network runs at 1/r of the frame")
    ap.add_argument("--epochs", type=int, default=None, help="default: the recipe's")
    ap.add_argument("--budget", type=float, default=0.01, help="samples as a share of the frame's pixels")
    ap.add_argument("--depth-threshold", type=float, default=4.0)
    ap.add_argument("--kinds", default="importance,grid")
    ap.add_argument("--model-network", action="store_true",
                    help="also the model's own network for each kind at the frame's size (slow at 640x480)")
    ap.add_argument("--add-to", default=None, metavar="MODEL_FOLDER",
                    help="then add the network to this model folder (qguide.sensor.models.add_native_network)")
    a = ap.parse_args(argv)
    a.source = a.source or [KITCHEN]
    return a


def main(argv=None) -> int:
    from qguide import Sampler
    from qguide.core.config import load_config
    from qguide.predictors import create_predictor
    from qguide.training import train_recon

    a = _parse(argv)
    try:
        if a.unshuffle < 1 or not 0 < a.budget < 1:
            raise ConfigError("--unshuffle must be >= 1 and --budget in (0, 1)")
        caps = [int(v) for v in a.max_frames.split(",")]
        srcs = [_source(text, caps, json.loads(a.options)) for text in a.source]
        train, val = ([f for src in srcs for f in _frames(src, [s])] for s in ("train", "validation"))
        tests = {f"test {Path(src['root']).name}" if len(srcs) > 1 else "test": _frames(src, ["test"]) for src in srcs}
        rooms = {}
        for text in a.room:
            name, sep, spec = text.partition("=")
            if not sep or not name.strip():
                raise ConfigError(f"--room {text!r}: expected NAME=FORMAT:ROOT")
            rooms[name.strip()] = _frames(_source(spec, options=json.loads(a.options)),
                                          ("train", "validation", "test"))
        out = Path(a.out)
        run = Run(out / "config", load_config(preset=a.preset), progress=True)
        h, w = train[0].depth.shape
        budget = max(1, int(round(a.budget * h * w)))
        kwargs = {"size": a.size, "unshuffle": a.unshuffle, "prior": "linear",
                  **({"width": a.width} if a.width else {})}
        t0 = time.time()
        best = train_recon("unet", kwargs, train, val, "random", budget, "rmse", a.depth_threshold,
                           run.train_settings("recon", epochs=a.epochs), out / "network")
        seconds = time.time() - t0
        net = create_predictor("unet", checkpoint=str(best), device="cpu", batch_size=1)
        sampler = Sampler.from_pretrained(a.model, device="cpu")
        kinds = [k.strip() for k in a.kinds.split(",") if k.strip()]
        scores = {name: _score(sampler, net, a.model_network, frames, a.budget, a.depth_threshold, kinds)
                  for name, frames in {**tests, **rooms}.items()}
        if a.add_to:
            from qguide.sensor.models import add_native_network

            add_native_network(a.add_to, best, (h, w), budget)
    except (QGuideError, ValueError) as exc:
        print(f"native_completion_study: error: {exc}", file=sys.stderr)
        return 2
    res = {"sources": srcs, "frame": [h, w], "budget": budget, "network": kwargs, "model": a.model,
           "train_frames": len(train), "train_seconds": round(seconds, 1), "scores": scores,
           "added_to": a.add_to}
    write_json_atomic(out / "results.json", res)
    print(_table(res, kinds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
