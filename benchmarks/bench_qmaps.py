"""Benchmark: Q-map throughput (paper Step 2, Algorithm 1).

    python benchmarks/bench_qmaps.py                 # fusionnet "cpu", 160x96, J = 40, 6 frames
    python benchmarks/bench_qmaps.py --size 320x192 --model-size cpu --J 40 --frames 4 --batch 16

Measured in one run, on the same frames and network (untrained weights: the cost of a forward
pass does not depend on them):

* pipeline: ``compute_qmap_device`` (patterns drawn, batched, predicted and accumulated on the
  predictor's device, no per-pattern host round-trips);
* pure forward: ``predict_tensor`` on prebuilt sparse batches of the same size, same number of
  passes: the ceiling for the pipeline; the report gives the pipeline's share of it;
* reference-style loop: batches of 5 patterns, host-side NumPy patterns and accumulation after
  every prediction (the structure of the authors' script), via ``compute_qmap(batch_size=5)``.

Also for linear interpolation: the compiled triangle rasteriser vs the find_simplex version.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from qguide.data.synthetic import synthesize_frame  # noqa: E402
from qguide.predictors import create_predictor  # noqa: E402
from qguide.predictors.base import Predictor  # noqa: E402
from qguide.predictors.interpolation import linear_interpolate_reference  # noqa: E402
from qguide.qmaps import compute_qmap, compute_qmap_device  # noqa: E402


class ReferenceLinear(Predictor):
    def predict(self, rgb, sparse):
        return np.stack([linear_interpolate_reference(s) for s in sparse])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="160x96")
    ap.add_argument("--model", default="fusionnet")
    ap.add_argument("--model-size", default="cpu")
    ap.add_argument("--J", type=int, default=40)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--batch", type=int, default=20)
    ap.add_argument("--budget", type=float, default=0.01)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    w, h = (int(v) for v in args.size.split("x"))
    frames = [synthesize_frame(w, h, seed=100 + i) for i in range(args.frames)]
    B = max(1, int(round(args.budget * w * h)))
    pred = create_predictor(args.model, size=args.model_size, batch_size=args.batch)
    J, bs = args.J, args.batch
    print(f"machine: {os.cpu_count()} cores, torch threads {torch.get_num_threads()}, device {pred.device}, "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"{args.model} '{args.model_size}', {w}x{h}, B={B}, J={J}, {len(frames)} frames, batch {bs}")

    # warm-up
    compute_qmap_device(pred, frames[0].rgb, frames[0].depth, B, J=bs, seed=0, batch_size=bs)

    t = time.perf_counter()
    for i, f in enumerate(frames):
        compute_qmap_device(pred, f.rgb, f.depth, B, J=J, seed=i, batch_size=bs)
    t_pipe = time.perf_counter() - t

    # pure forward: same number of passes at the same batch size on prebuilt inputs
    n_pass = len(frames) * int(np.ceil(J / bs))
    rgb_t = torch.from_numpy(np.stack([frames[0].rgb] * bs)).to(pred.device)
    sp = np.zeros((bs, h, w), np.float32)
    rng = np.random.default_rng(0)
    for k in range(bs):
        sp[k].flat[rng.choice(h * w, B, replace=False)] = 10.0
    sp_t = torch.from_numpy(sp).to(pred.device)
    with torch.inference_mode():
        t = time.perf_counter()
        for _ in range(n_pass):
            pred.predict_tensor(rgb_t, sp_t)
        if pred.device.type == "cuda":
            torch.cuda.synchronize()
        t_fwd = time.perf_counter() - t

    t = time.perf_counter()
    for i, f in enumerate(frames):
        compute_qmap(pred, f.rgb, f.depth, B, J=J, rng=i, batch_size=5)
    t_ref = time.perf_counter() - t

    print()
    print("| Q-map computation | seconds | frames/s | vs pipeline |")
    print("|---|---|---|---|")
    print(f"| pipeline (device, batch {bs}) | {t_pipe:.2f} | {len(frames) / t_pipe:.2f} | 1.00 |")
    print(f"| pure forward, same passes | {t_fwd:.2f} | {len(frames) / t_fwd:.2f} | {t_fwd / t_pipe:.2f} |")
    print(f"| reference-style loop (batch 5, host) | {t_ref:.2f} | {len(frames) / t_ref:.2f} | {t_ref / t_pipe:.2f} |")
    print(f"\npipeline reaches {100 * t_fwd / t_pipe:.0f}% of the pure forward throughput; "
          f"{t_ref / t_pipe:.2f}x the reference-style loop")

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
