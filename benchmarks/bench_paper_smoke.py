"""Benchmark: the `paper` preset at full size (1280x760) runs every stage, within the device's memory.

    python benchmarks/bench_paper_smoke.py                      # CPU or the CUDA device there is
    python benchmarks/bench_paper_smoke.py --frames 8 --keep runs/paper_smoke

A few steps of every stage of ``qguide run paper`` (both metric branches, M = RMSE and M = REL)
on synthetic 1280x760 frames: ``--frames`` frames in all, one epoch of every network at the
preset's batch of 7 (split into micro-batches by memory, ``train.recon.micro_batch = "auto"``,
float16 autocast on CUDA), J = 2 patterns per Q map, one random pattern per test frame. It
prints the wall time of every stage (from the run's ``qguide status``), the peak memory of the
process (host RSS; on CUDA also ``torch.cuda.max_memory_allocated``) and the micro-batch chosen.
The numbers are a smoke test of the full-size path, not the paper's Table 1: the networks are
trained for one epoch on a handful of frames.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=6, help="synthetic 1280x760 frames in all (default 6)")
    ap.add_argument("--keep", default=None, help="run folder to keep (default: a temporary one)")
    ap.add_argument("--timeout", type=float, default=3600, help="seconds before giving up (default 3600)")
    ap.add_argument("--preset", default="paper", help="the preset to run (default paper; tiny for a quick check)")
    args = ap.parse_args(argv)
    out = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="paper_smoke_")) / "run"
    sets = [f"data.sources.0.options.frames={args.frames}", "train.recon.epochs=1", "train.rgb2q.epochs=1", "train.gofer.epochs=1",
            "sampling.J=2", "evaluation.random_patterns=1", "evaluation.bootstrap=20", "evaluation.figures=1",
            "sampling.search.sigma=[2.0]"]
    code = (
        "import json, resource, sys, torch\n"
        "from qguide.cli import main\n"
        f"rc = main(['run', {args.preset!r}, '--out', {str(out)!r}, '--quiet'] + "
        f"sum((['--set', s] for s in {sets!r}), []))\n"
        "peak = torch.cuda.max_memory_allocated() if torch.cuda.is_available() else 0\n"
        "print('SMOKE', json.dumps({'rc': rc, 'rss_mb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "
        "'cuda_peak_mb': peak / 2**20, 'device': torch.cuda.get_device_name(0) if torch.cuda.is_available() "
        "else 'cpu'}))\n")
    env = dict(os.environ)  # qguide as this interpreter finds it (installed, or PYTHONPATH=src)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=args.timeout)
    wall = time.perf_counter() - t0
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("SMOKE ")]
    micro = [ln for ln in (r.stdout + r.stderr).splitlines() if "micro-batches of" in ln]
    if r.returncode != 0 or not lines:
        print(r.stdout[-3000:], r.stderr[-3000:], sep="\n")
        print(f"FAILED after {wall:.0f} s")
        return 1
    res = json.loads(lines[-1][len("SMOKE "):])
    print(f"{args.preset} preset, {args.frames} synthetic frames, device {res['device']}: rc {res['rc']}, "
          f"{wall:.0f} s in all")
    print(f"peak host RSS {res['rss_mb']:.0f} MB" + (f", peak CUDA memory {res['cuda_peak_mb']:.0f} MB"
                                                     if res["cuda_peak_mb"] else ""))
    for ln in sorted(set(micro)):
        print(ln.strip())
    st = subprocess.run([sys.executable, "-m", "qguide.cli", "status", str(out)], capture_output=True, text=True,
                        env=env)
    print(st.stdout.rstrip())
    table = out / "table1" / "table1.md"
    if table.is_file():
        print(table.read_text(encoding="utf-8").rstrip())
    if not args.keep:
        shutil.rmtree(out.parent, ignore_errors=True)
    return 0 if res["rc"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
