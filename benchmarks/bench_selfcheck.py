"""Benchmark: what the self-check costs, against completion by the network alone (issue 26).

    python benchmarks/bench_selfcheck.py --data /tmp/kitchen640 --frames 3   # frames of a reference-layout split
    python benchmarks/bench_selfcheck.py --quick                             # one synthetic 160x120 frame

For every frame: the model's importance pattern (1% by default), then ``Sampler.complete`` with
``completion="network"`` and with the default ``"auto"`` (k-fold self-check, :mod:`qguide.sensor.selfcheck`),
each after a warm-up call. It prints the mean time of each and their ratio. A fixed reference
computation (20 products of 400x400 matrices) is timed before and after in the same run, so that
figures from a loaded machine can be compared: ``network / reference`` and ``auto / network``.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def reference_seconds() -> float:
    """The fixed reference computation of the module docstring."""
    a = np.random.default_rng(0).standard_normal((400, 400))
    t = time.perf_counter()
    for _ in range(20):
        a @ a
    return time.perf_counter() - t


def _frames(args):
    if args.data:
        from qguide.data import load_reference_split

        frames = load_reference_split(args.data, args.split)
        return [frames[i] for i in range(min(args.frames, len(frames)))]
    from qguide.data.frame import Frame
    from qguide.data.synthetic import synthesize_frame

    frames = [synthesize_frame(160, 120, seed=i) for i in range(args.frames)]  # street scenes in the indoor range
    return [Frame(rgb=f.rgb, depth=(f.depth * 0.04).astype(np.float32), name=f.name) for f in frames]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="indoor")
    ap.add_argument("--data", default=None)
    ap.add_argument("--split", default="test")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--budget", type=float, default=0.01)
    ap.add_argument("--quick", action="store_true", help="one synthetic frame")
    args = ap.parse_args(argv)
    if args.quick:
        args.data, args.frames = None, 1
    from qguide.sensor.sampler import load_sampler

    net = load_sampler(args.model, completion="network", device="cpu", verbose=False)
    auto = load_sampler(args.model, device="cpu", verbose=False)
    frames = _frames(args)
    r0 = reference_seconds()
    t = {"network": 0.0, "auto": 0.0}
    chose = []
    for i, f in enumerate(frames):
        mask = net.pattern(f.rgb, args.budget)
        sparse = net.sense(f.depth, mask)
        b = int(mask.sum())
        for name, s in (("network", net), ("auto", auto)):
            if i == 0:
                s.complete(f.rgb, sparse, budget=b)  # warm-up: networks loaded
            t0 = time.perf_counter()
            s.complete(f.rgb, sparse, budget=b)
            t[name] += time.perf_counter() - t0
        chose.append(auto.last_choice[0])
    ref = (r0 + reference_seconds()) / 2
    n = len(frames)
    h, w = frames[0].shape
    print(f"{n} frames of {w}x{h}, B = {args.budget:g}: network {t['network'] / n * 1e3:.0f} ms/frame, "
          f"auto (self-check, {auto.check_folds} folds) {t['auto'] / n * 1e3:.0f} ms/frame; "
          f"auto / network {t['auto'] / t['network']:.2f}; network / reference {t['network'] / n / ref:.2f} "
          f"(reference {ref * 1e3:.0f} ms); the check chose {', '.join(chose)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
