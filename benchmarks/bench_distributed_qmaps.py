"""Q-map stage: 1 rank x 1 thread vs N ranks x 1 thread each (torchrun-style, gloo on CPU).

    python benchmarks/bench_distributed_qmaps.py [--frames 16] [--size 160 96] [--J 20] [--ranks 2]

16 synthetic 160x96 frames, an untrained FusionNet "cpu" predictor (the timing does not depend
on the weights), J = 20 patterns per frame. Each configuration runs the ``qmaps`` stage of
:func:`qguide.pipeline.run_pipeline` in freshly spawned processes (``OMP_NUM_THREADS=1``,
``torch.set_num_threads(1)``); the time is the stage's wall time on rank 0 from a barrier at
the start to the end (process start-up excluded, printed separately). The maps of both runs
are checked to be identical. The machine's load average is printed before and after: on a
shared machine other jobs take cores and lower the speed-up.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def _worker(rundir: str, cfg: dict, out_json: str) -> None:
    import torch

    from qguide.core import distributed as qdist
    from qguide.pipeline import run_pipeline

    torch.set_num_threads(1)
    ctx = qdist.init_distributed("cpu")
    ctx.barrier()
    t, c = time.perf_counter(), time.process_time()
    run_pipeline(rundir, cfg, stages=["qmaps"], progress=False, log=lambda _m: None, distributed=True)
    cpu = time.process_time() - c
    ctx.barrier()
    el = time.perf_counter() - t
    cpus = qdist.all_gather_object(cpu)
    if ctx.is_main:
        Path(out_json).write_text(json.dumps({"seconds": el, "world_size": ctx.world_size, "cpu": cpus}))


def _prepare(root: Path, cfg: dict) -> Path:
    import torch

    from qguide.core.checkpoint import save_checkpoint
    from qguide.nets import create_model
    from qguide.pipeline import STAGES, Run, run_pipeline, stage_config
    from qguide.core.store import StageManifest

    by = {s.name: s for s in STAGES}
    need, todo = set(), list(by["recon_random"].deps)
    while todo:
        s = todo.pop()
        if s not in need:
            need.add(s)
            todo.extend(by[s].deps)
    rundir = root / "prepared"
    run_pipeline(rundir, cfg, stages=[s.name for s in STAGES if s.name in need], progress=False,
                 log=lambda _m: None)
    run = Run(rundir, cfg)
    torch.manual_seed(0)
    m = create_model("fusionnet", size="cpu")
    save_checkpoint(run.dir("recon_random") / "best.safetensors", m, "fusionnet", m.init_kwargs)
    StageManifest(run.dir("recon_random")).finish(run.fps["recon_random"], stage_config(cfg, by["recon_random"]))
    return rundir


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--size", type=int, nargs=2, default=(160, 96), metavar=("W", "H"))
    ap.add_argument("--J", type=int, default=20)
    ap.add_argument("--ranks", type=int, default=2)
    ap.add_argument("--keep", default=None, help="keep the run folders here")
    args = ap.parse_args(argv)

    import numpy as np

    from qguide.core import distributed as qdist
    from qguide.core.config import load_config

    w, h = args.size
    cfg = load_config(preset="tiny", overrides=[f"data.sources.0.options.frames={args.frames}", f"data.sources.0.options.width={w}", f"data.sources.0.options.height={h}",
                                                "predictor.name=fusionnet", "predictor.size=cpu",
                                                f"sampling.J={args.J}", "run.device=cpu", "run.workers=1",
                                                "predictor.qmap_batch=10"])
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_dist_qmaps_"))
    root.mkdir(parents=True, exist_ok=True)
    print(f"Q-map stage: {args.frames} synthetic {w}x{h} frames, untrained FusionNet 'cpu', J={args.J}; "
          f"{os.cpu_count()} CPUs")
    load0 = os.getloadavg()
    print(f"load average before (1/5/15 min): {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")
    prepared = _prepare(root, cfg)
    res = {}
    for ws in (1, args.ranks):
        rundir = root / f"ranks{ws}"
        if rundir.exists():
            shutil.rmtree(rundir)
        shutil.copytree(prepared, rundir)
        out = root / f"ranks{ws}.json"
        t = time.perf_counter()
        qdist.launch_local(_worker, ws, args=(str(rundir), cfg, str(out)), threads=1)
        wall = time.perf_counter() - t
        r = json.loads(out.read_text())
        res[ws] = (r["seconds"], wall)
        print(f"  {ws} rank(s) x 1 thread: stage {r['seconds']:.2f} s   (with process start-up {wall:.2f} s); "
              f"CPU seconds per rank: {', '.join(f'{c:.2f}' for c in r['cpu'])}")
    a = sorted((root / "ranks1" / "qmaps").glob("*/*.npz"))
    b = sorted((root / f"ranks{args.ranks}" / "qmaps").glob("*/*.npz"))
    same = len(a) == len(b) == args.frames and all(
        np.array_equal(np.load(x)["q"], np.load(y)["q"]) for x, y in zip(a, b))
    load1 = os.getloadavg()
    s1, sn = res[1][0], res[args.ranks][0]
    print(f"speed-up {args.ranks} ranks vs 1: {s1 / sn:.2f}x (stage), {res[1][1] / res[args.ranks][1]:.2f}x "
          f"(with start-up); maps identical: {same}")
    print(f"load average after (1/5/15 min): {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
