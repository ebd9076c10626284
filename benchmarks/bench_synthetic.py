"""Benchmark: synthetic urban frame generation, one core and all cores.

    python benchmarks/bench_synthetic.py

Prints seconds per frame at 320x192 and 1280x760 on one core, and the dataset writer's
frames per second with 1 process vs all cores (``qguide.parallel.map_frames``), with the ratio
measured in the same run.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src"))
os.environ.setdefault("OMP_NUM_THREADS", "1")

from qguide.data.synthetic import synthesize_frame  # noqa: E402
from qguide.parallel import map_frames, n_workers  # noqa: E402


def _one(seed: int) -> int:
    synthesize_frame(320, 192, seed=seed)
    return seed


def main() -> int:
    print(f"load average {os.getloadavg()[0]:.2f}, {os.cpu_count()} cores\n")
    print("| frame size | seconds per frame (1 core, best of 3) |")
    print("|---|---|")
    for w, h in ((320, 192), (1280, 760)):
        synthesize_frame(w, h, seed=0)
        best = min(_time(lambda s=s: synthesize_frame(w, h, seed=s)) for s in range(1, 4))
        print(f"| {w}x{h} | {best:.3f} |")
    n = 16
    t1 = _time(lambda: map_frames(_one, range(n), workers=1, progress=False))
    tn = _time(lambda: map_frames(_one, range(n), workers=0, progress=False))
    print(f"\n{n} frames at 320x192: 1 process {n / t1:.1f} frames/s, {n_workers(0)} processes {n / tn:.1f} frames/s "
          f"({t1 / tn:.2f}x; includes process start-up)")
    return 0


def _time(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


if __name__ == "__main__":
    with tempfile.TemporaryDirectory():
        sys.exit(main())
