"""Benchmark: the stream's self-check in the sequence (check="sequence") or in the background ("background").

    python benchmarks/bench_stream_check.py                 # 160x120, 40 frames, the shipped indoor model
    python benchmarks/bench_stream_check.py --size 640x480 --frames 30
    python benchmarks/bench_stream_check.py --size 64x48 --frames 5 --rounds 1   # the smoke test's size

``Sampler.stream`` with ``sense`` completes every frame; ``check="sequence"`` checks the first three
and then one frame in ten before completing it (the check costs about ``2 * folds`` completions),
``check="background"`` runs the later checks in a worker thread and completes every frame at once
with the running decision (:class:`qguide.sensor.selfcheck.SequenceCheck` with ``lag=10``). Printed
per round and mode: the completion seconds per frame after the warm-up (p50, p95, max), those of
the checked frames, and the network weights used; with the reference computation of
``bench_online.py`` timed in the same run. The frames are fed as fast as the loop takes them.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np


def reference_ms(repeats: int = 5) -> list[float]:
    """bench_online.py's fixed reference computation (a sigma-8 Gaussian filter of a fixed 480x640 map), ms."""
    from scipy.ndimage import gaussian_filter

    ref = np.random.default_rng(30).random((480, 640))
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        gaussian_filter(ref, 8.0, mode="nearest")
        out.append((time.perf_counter() - t) * 1e3)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="160x120", help="frame size WxH")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=2, help="each mode this many times, alternating")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--model", default="indoor")
    args = ap.parse_args(argv)
    import torch

    from qguide.sensor.sampler import Sampler

    from qguide.data.synthetic import synthesize_frame

    torch.set_num_threads(args.threads)
    w, h = (int(v) for v in args.size.lower().split("x"))
    n = max(4, args.frames)
    s = Sampler.from_pretrained(args.model, device="cpu", verbose=False)
    frames = [(f.rgb, f.depth) for f in (synthesize_frame(w, h, seed=i) for i in range(n))]
    budget = max(1, int(round(0.01 * h * w)))
    sense = lambda i, m: s.sense(frames[i][1], m)  # noqa: E731
    list(s.stream([frames[0][0]], budget, sense=sense))  # warm-up: loads the networks
    ref = reference_ms()
    print(f"{w}x{h}, B = {budget}, {n} frames, {args.threads} threads, load average {os.getloadavg()[0]:.1f}")
    for _ in range(max(1, args.rounds)):
        for check in ("sequence", "background"):
            out = list(s.stream([f[0] for f in frames], budget, sense=sense, check=check))
            c = np.array(s.stream_stats.complete[3:]) * 1e3  # after the 3 warm-up frames (checked in both)
            idx = [r.index for r in out if r.checked and r.index >= 3]
            at = [round(1e3 * s.stream_stats.complete[i], 1) for i in idx]
            print(f"  {check:<10} after the warm-up: complete p50 {np.median(c):7.1f} ms, p95 "
                  f"{np.percentile(c, 95):7.1f}, max {c.max():7.1f}; checked frames {idx}: {at} ms; "
                  f"weights {sorted(set(r.network_weight for r in out))}")
    ref += reference_ms()
    print(f"  reference computation p50 {float(np.median(ref)):.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
