"""Benchmark: peak memory of a stage does not grow with the number of frames (streaming from disk).

    python benchmarks/bench_memory.py                  # 10 vs 40 frames at 160x96
    python benchmarks/bench_memory.py --small 20 --large 80 --size 320x192

For each dataset size a fresh process runs (1) the Q-map stage with linear interpolation and
(2) a 2-epoch DepthReconRand training of FusionNet "tiny"; the peak resident memory of each
process (ru_maxrss) is printed with the ratio large/small measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STAGE = {
    "qmaps": "from qguide.cli import main; import sys; sys.exit(main(['qmaps', '--data', '{data}', '--out', '{out}', "
             "'-J', '8', '--workers', '1', '--quiet']))",
    "train": "from qguide.cli import main; import sys; sys.exit(main(['train', 'recon', '--data', '{data}', "
             "'--model', 'fusionnet', '--size', 'tiny', '--epochs', '2', '--batch-size', '4', '--out', '{out}', "
             "'--quiet']))",
}


def peak_rss_mb(code: str) -> tuple[float, float]:
    """Run ``code`` in a fresh interpreter; return (peak RSS in MB, seconds)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")  # qguide as this interpreter finds it (installed or PYTHONPATH)
    wrapper = (f"import resource, sys\n{code.replace('sys.exit(', 'rc=(')}\n"
               "print('RSS', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)\n")
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", wrapper], capture_output=True, text=True, env=env)
    if r.returncode != 0:
        raise SystemExit(r.stderr[-2000:])
    kb = int([line for line in r.stdout.splitlines() if line.startswith("RSS")][-1].split()[1])
    return kb / 1024.0, time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", type=int, default=10)
    ap.add_argument("--large", type=int, default=40)
    ap.add_argument("--size", default="160x96")
    args = ap.parse_args(argv)
    from qguide.data.synthetic import write_synthetic_dataset

    w, h = (int(v) for v in args.size.split("x"))
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in (args.small, args.large):
            data = Path(tmp) / f"d{n}"
            write_synthetic_dataset(data, n, w, h, seed=1)
            for stage, code in STAGE.items():
                res[(stage, n)] = peak_rss_mb(code.format(data=data, out=Path(tmp) / f"{stage}{n}"))
    print(f"peak resident memory, {w}x{h} frames (load average {os.getloadavg()[0]:.2f})\n")
    print(f"| stage | {args.small} frames [MB] | {args.large} frames [MB] | ratio |")
    print("|---|---|---|---|")
    ok = True
    for stage in STAGE:
        a, b = res[(stage, args.small)][0], res[(stage, args.large)][0]
        print(f"| {stage} | {a:.0f} | {b:.0f} | {b / a:.2f} |")
        ok &= b / a < 1.25
    print("\nflat" if ok else "\nNOT flat: memory grows with the dataset")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
