"""Benchmark: Q-map throughput (paper Step 2, Algorithm 1).

    python benchmarks/bench_qmaps.py                 # fusionnet "cpu", 160x96, J = 40, 6 frames
    python benchmarks/bench_qmaps.py --size 320x192 --model-size cpu --J 40 --frames 4 --batch 16
    python benchmarks/bench_qmaps.py --size 1280x760 --model-size paper --J 100   # on a GPU

Measured in one run, on the same frames and network (untrained weights: the cost of a forward
pass does not depend on them):

* pipeline: ``compute_qmap_device`` (patterns drawn, batched, predicted and accumulated on the
  predictor's device, no per-pattern host round-trips), channels-last network, batch size
  ``auto`` (:func:`qguide.qmaps.choose_batch_size`, reported) unless ``--batch``;
* pure forward: ``predict_tensor`` on prebuilt sparse batches of the same size, same number of
  passes: the ceiling for the pipeline; the report gives the pipeline's share of it;
* reference-style loop: batches of 5 patterns, host-side NumPy patterns and accumulation after
  every prediction (the structure of the authors' script), via ``compute_qmap(batch_size=5)``,
  with the plain PyTorch forward of the same weights (NCHW, as their script runs it); and the
  same loop with qguide's channels-last forward, to separate the two gains.

Also for linear interpolation: the compiled triangle rasteriser vs the find_simplex version.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time

import numpy as np
import torch

from qguide.data.synthetic import synthesize_frame
from qguide.predictors import create_predictor
from qguide.predictors.base import Predictor
from qguide.predictors.learned import NetworkPredictor
from qguide.predictors.interpolation import linear_interpolate_reference
from qguide.qmaps import choose_batch_size, compute_qmap, compute_qmap_device


class ReferenceLinear(Predictor):
    def predict(self, rgb, sparse):
        return np.stack([linear_interpolate_reference(s) for s in sparse])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="160x96")
    ap.add_argument("--model", default="fusionnet")
    ap.add_argument("--model-size", default="cpu")
    ap.add_argument("--J", type=int, default=40)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--batch", default="auto", help="pipeline batch size, or auto")
    ap.add_argument("--budget", type=float, default=0.01)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    ap.add_argument("--repeats", type=int, default=2, help="rounds; each figure is the best round")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    w, h = (int(v) for v in args.size.split("x"))
    frames = [synthesize_frame(w, h, seed=100 + i) for i in range(args.frames)]
    B = max(1, int(round(args.budget * w * h)))
    pred = create_predictor(args.model, size=args.model_size)
    # random weights everywhere: a fresh network starts its correction heads at zero, which would
    # make every layout give the same output trivially
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for prm in pred.model.parameters():
            prm.add_(0.05 * torch.randn(prm.shape, generator=g).to(prm.device))
    J = args.J
    t = time.perf_counter()
    bs = choose_batch_size(pred, (h, w), B, J) if args.batch == "auto" else int(args.batch)
    t_choose = time.perf_counter() - t
    pred.batch_size = bs
    print(f"machine: {os.cpu_count()} cores, torch threads {torch.get_num_threads()}, device {pred.device}, "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"{args.model} '{args.model_size}', {w}x{h}, B={B}, J={J}, {len(frames)} frames, batch {bs}"
          + (f" (auto, chosen in {t_choose:.1f} s)" if args.batch == "auto" else "")
          + "; weights: random (the cost of a pass does not depend on them)")

    # inputs of the pure forward: the same passes (sizes bs, ..., J mod bs per frame), prebuilt
    sizes = [min(bs, J - k) for k in range(0, J, bs)] * len(frames)
    rgb_t = torch.from_numpy(np.stack([frames[0].rgb] * bs)).to(pred.device)
    sp = np.zeros((bs, h, w), np.float32)
    rng = np.random.default_rng(0)
    for k in range(bs):
        sp[k].flat[rng.choice(h * w, B, replace=False)] = 10.0
    sp_t = torch.from_numpy(sp).to(pred.device)
    # the reference's forward: the same weights, plain NCHW eager PyTorch
    plain = NetworkPredictor(copy.deepcopy(pred.model), pred.name, pred.device, 5, channels_last=False)

    def pipeline():
        return [compute_qmap_device(pred, f.rgb, f.depth, B, J=J, seed=i, batch_size=bs) for i, f in enumerate(frames)]

    def pure_forward():
        with torch.inference_mode():
            for n in sizes:
                pred.predict_tensor(rgb_t[:n], sp_t[:n])
            if pred.device.type == "cuda":
                torch.cuda.synchronize()

    def reference(p):
        return [compute_qmap(p, f.rgb, f.depth, B, J=J, rng=i, batch_size=5) for i, f in enumerate(frames)]

    # warm-up, then best of --repeats rounds, the four measurements interleaved in each round
    compute_qmap_device(pred, frames[0].rgb, frames[0].depth, B, J=bs, seed=0, batch_size=bs)
    compute_qmap(plain, frames[0].rgb, frames[0].depth, B, J=5, rng=0, batch_size=5)
    best = {"pipe": float("inf"), "fwd": float("inf"), "ref": float("inf"), "ref_cl": float("inf")}
    out = {}
    for _ in range(max(1, args.repeats)):
        for key, fn in (("pipe", pipeline), ("fwd", pure_forward), ("ref", lambda: reference(plain)),
                        ("ref_cl", lambda: reference(pred))):
            t = time.perf_counter()
            out[key] = fn()
            best[key] = min(best[key], time.perf_counter() - t)
    t_pipe, t_fwd, t_ref, t_ref_cl = best["pipe"], best["fwd"], best["ref"], best["ref_cl"]
    rel = max(float(np.abs(a - b).max() / max(np.abs(a).max(), 1e-30)) for a, b in zip(out["ref"], out["ref_cl"]))

    print()
    print("| Q-map computation | seconds | frames/s | vs pipeline |")
    print("|---|---|---|---|")
    print(f"| pipeline (device, batch {bs}, channels-last) | {t_pipe:.2f} | {len(frames) / t_pipe:.2f} | 1.00 |")
    print(f"| pure forward, same passes | {t_fwd:.2f} | {len(frames) / t_fwd:.2f} | {t_fwd / t_pipe:.2f} |")
    print(f"| reference-style loop (batch 5, host, NCHW forward) | {t_ref:.2f} | {len(frames) / t_ref:.2f} | {t_ref / t_pipe:.2f} |")
    print(f"| reference-style loop with the channels-last forward | {t_ref_cl:.2f} | {len(frames) / t_ref_cl:.2f} | {t_ref_cl / t_pipe:.2f} |")
    print(f"\npipeline reaches {100 * t_fwd / t_pipe:.0f}% of the pure forward throughput; "
          f"{t_ref / t_pipe:.2f}x the reference-style loop ({t_ref_cl / t_pipe:.2f}x of it with the same forward); "
          f"NCHW vs channels-last Q maps: max difference {rel:.1e} of the largest Q")

    # linear interpolation
    lin = create_predictor("linear")
    f = frames[0]
    Jl = max(10, J // 2)
    compute_qmap(lin, f.rgb, f.depth, B, J=2, rng=0)
    t = time.perf_counter()
    q_fast = compute_qmap(lin, f.rgb, f.depth, B, J=Jl, rng=0)
    t_fast = time.perf_counter() - t
    t = time.perf_counter()
    q_ref = compute_qmap(ReferenceLinear(), f.rgb, f.depth, B, J=Jl, rng=0)
    t_slow = time.perf_counter() - t
    same = np.allclose(q_fast, q_ref, rtol=1e-4, atol=1e-6)
    print(f"\nlinear interpolation, J={Jl}, one frame: rasteriser {t_fast:.3f} s, find_simplex {t_slow:.3f} s, "
          f"{t_slow / t_fast:.1f}x, same Q map: {'yes' if same else 'NO'}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
