"""Benchmark: synthetic urban frame generation, one core and all cores.

    python benchmarks/bench_synthetic.py

Prints seconds per frame at 320x192 and 1280x760 on one core, and the dataset writer's
frames per second with 1 process vs all cores (``qguide.core.parallel.map_frames``), with the ratio
measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

from qguide.data.synthetic import synthesize_frame
from qguide.core.parallel import map_frames, n_workers


def _one(seed: int, size: tuple[int, int] = (320, 192)) -> int:
    synthesize_frame(size[0], size[1], seed=seed)
    return seed


def _small(seed: int) -> int:
    return _one(seed, (64, 48))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="64x48 and 160x96 frames, 4 in the parallel timing")
    args = ap.parse_args(argv)
    sizes, n, one = (((64, 48), (160, 96)), 4, _small) if args.quick else (((320, 192), (1280, 760)), 16, _one)
    print(f"load average {os.getloadavg()[0]:.2f}, {os.cpu_count()} cores\n")
    print("| frame size | seconds per frame (1 core, best of 3) |")
    print("|---|---|")
    for w, h in sizes:
        synthesize_frame(w, h, seed=0)
        best = min(_time(lambda s=s: synthesize_frame(w, h, seed=s)) for s in range(1, 4))
        print(f"| {w}x{h} | {best:.3f} |")
    w, h = sizes[0] if args.quick else (320, 192)
    t1 = _time(lambda: map_frames(one, range(n), workers=1, progress=False))
    tn = _time(lambda: map_frames(one, range(n), workers=0, progress=False))
    print(f"\n{n} frames at {w}x{h}: 1 process {n / t1:.1f} frames/s, {n_workers(0)} processes {n / tn:.1f} frames/s "
          f"({t1 / tn:.2f}x; includes process start-up)")
    return 0


def _time(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


if __name__ == "__main__":
    with tempfile.TemporaryDirectory():
        sys.exit(main())
