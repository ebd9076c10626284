"""Benchmark: fast Gaussian sampling kernel vs the plain reference (paper Step 4, Eqs. 6-7).

    python benchmarks/bench_gaussian.py            # 1280x760, B = 9728, sigma 1, 2, 3
    python benchmarks/bench_gaussian.py --quick    # 320x190, B = 608

For each sigma the reference runs best-of-2 (``--ref-repeats``), the fast version best-of-N
after a warm-up call (so the Numba compile is excluded), interleaved; the pick orders must be
identical. The same is done once under sensor constraints (the feasibility check inside the same
compiled loop) and for a sigma far wider than the frame (the window cut at the frame). On a shared
machine single timings vary by 10-20 %; the best of several is the figure least disturbed by
other jobs. Then the batch API is timed on a few frames with 1 and 2 workers. Exits 1 if any
picks differ.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from qguide.patterns.constraints import SensorConstraints
from qguide.patterns.gaussian import (
    HAVE_NUMBA,
    gaussian_sampling,
    gaussian_sampling_batch,
    gaussian_sampling_reference,
)


def smooth_field(rng: np.random.Generator, h: int, w: int, cell: int = 24) -> np.ndarray:
    """A smooth random field in [0, 1]: bilinear upsampling of coarse noise, separable blur."""
    ch, cw = h // cell + 3, w // cell + 3
    coarse = rng.standard_normal((ch, cw))
    ys = np.linspace(1.0, ch - 2.0, h)
    xs = np.linspace(1.0, cw - 2.0, w)
    y0 = np.floor(ys).astype(int)
    x0 = np.floor(xs).astype(int)
    fy = (ys - y0)[:, None]
    fx = (xs - x0)[None, :]
    a = coarse[np.ix_(y0, x0)]
    b = coarse[np.ix_(y0, x0 + 1)]
    c = coarse[np.ix_(y0 + 1, x0)]
    d = coarse[np.ix_(y0 + 1, x0 + 1)]
    f = (1 - fy) * ((1 - fx) * a + fx * b) + fy * ((1 - fx) * c + fx * d)
    f += 0.05 * rng.standard_normal((h, w))  # fine texture
    f -= f.min()
    f /= f.max()
    return f


def realistic_map(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Importance-like map: a smooth field raised to a power, with zero regions (e.g. sky)."""
    q = smooth_field(rng, h, w) ** 3
    q[: h // 8, :] = 0.0
    q[h // 2 : h // 2 + h // 10, w // 5 : w // 3] = 0.0
    return q


def best_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="320x190 with B = 608 instead of 1280x760, B = 9728")
    ap.add_argument("--repeats", type=int, default=7, help="best-of runs for the fast version")
    ap.add_argument("--frames", type=int, default=8, help="frames for the batch timing")
    ap.add_argument("--ref-repeats", type=int, default=2, help="best-of runs for the plain reference")
    args = ap.parse_args(argv)

    if args.quick:
        h, w, budget = 190, 320, 608
    else:
        h, w, budget = 760, 1280, 9728
    alpha = 0.05
    rng = np.random.default_rng(2022)
    q = realistic_map(rng, h, w)
    print(f"Gaussian sampling, {w}x{h}, B = {budget}, grid fraction {alpha}, numba: {HAVE_NUMBA}")

    t = time.perf_counter()
    gaussian_sampling(q[:32, :32], 50, 2.0)  # compile (or load the cache)
    print(f"first call (compile / cache load): {time.perf_counter() - t:.2f} s\n")

    ok = True
    cons = SensorConstraints(max_per_row=max(4, budget // h * 2), column_bands=16, max_per_band=budget // 8,
                             min_distance=2.0)
    rows = [(f"{s:g}", s, None, budget) for s in (1.0, 2.0, 3.0)]
    rows += [("2, constrained", 2.0, cons, budget), ("1e6 (window cut)", 1e6, None, 20)]
    print(f"{'sigma':>16}  {'reference s':>11}  {'fast s':>9}  {'speed-up':>9}  {'identical':>9}")
    for label, sigma, c, b in rows:
        t_ref = float("inf")
        for _ in range(max(1, args.ref_repeats if c is None else 1)):
            t = time.perf_counter()
            _, o_ref = gaussian_sampling_reference(q, b, sigma, alpha, constraints=c, return_order=True)
            t_ref = min(t_ref, time.perf_counter() - t)
        _, o_fast = gaussian_sampling(q, b, sigma, alpha, constraints=c, return_order=True)
        same = np.array_equal(o_ref, o_fast)
        ok &= same
        t_fast = best_of(lambda: gaussian_sampling(q, b, sigma, alpha, constraints=c, return_order=True), args.repeats)
        print(f"{label:>16}  {t_ref:11.3f}  {t_fast:9.5f}  {t_ref / t_fast:8.0f}x  {'yes' if same else 'NO':>9}")

    frames = [realistic_map(rng, h, w) for _ in range(args.frames)]
    seq = [gaussian_sampling(f, budget, 2.0, alpha) for f in frames]
    print(f"\nbatch of {len(frames)} frames, sigma 2 (os.cpu_count() = {os.cpu_count()}):")
    for workers in (1, 2):
        out = gaussian_sampling_batch(frames, budget, 2.0, alpha, workers=workers)
        same = all(np.array_equal(a, b) for a, b in zip(out, seq))
        ok &= same
        t_b = best_of(lambda: gaussian_sampling_batch(frames, budget, 2.0, alpha, workers=workers), max(1, args.repeats // 2))
        print(f"  workers={workers}: {t_b:.4f} s ({t_b / len(frames) * 1e3:.2f} ms/frame), identical: {'yes' if same else 'NO'}")

    if not ok:
        print("\nFAIL: the fast picks differ from the reference", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
