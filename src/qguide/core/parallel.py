"""Per-frame parallelism: map a picklable function over frames with worker processes.

Results never depend on the number of workers: every random stream is derived from the run
seed and the frame name (:mod:`qguide.core.seeding`), and each frame's output is written atomically
by exactly one worker.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import warnings
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterable, Sequence

from tqdm.auto import tqdm


def n_workers(requested: int = 0) -> int:
    """0 means all cores."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return cores if requested <= 0 else min(requested, cores * 4)


def _init_worker() -> None:
    # one thread per worker process: the processes already use every core
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"


def map_frames(fn: Callable, items: Sequence, workers: int = 0, desc: str = "", progress: bool = True) -> list:
    """``[fn(item) for item in items]``, in worker processes when ``workers != 1``; order kept."""
    items = list(items)
    w = min(n_workers(workers), max(1, len(items)))
    bar = tqdm(total=len(items), desc=desc, disable=not progress or not items, leave=False)
    try:
        if w <= 1:
            out = []
            for it in items:
                out.append(fn(it))
                bar.update(1)
            return out
        ctx = mp.get_context("spawn")
        out = []
        try:
            with ProcessPoolExecutor(max_workers=w, mp_context=ctx, initializer=_init_worker) as ex:
                for r in ex.map(fn, items, chunksize=max(1, len(items) // (w * 8))):
                    out.append(r)
                    bar.update(1)
            return out
        except BrokenProcessPool:
            # worker processes could not start: typically a script that calls the pipeline
            # without `if __name__ == "__main__":` (spawned workers re-run the script). Results do
            # not depend on the number of workers, so the remaining items run here.
            warnings.warn("worker processes could not start (a script without `if __name__ == \"__main__\":`?); "
                          "continuing in this process", RuntimeWarning, stacklevel=2)
            for it in items[len(out):]:
                out.append(fn(it))
                bar.update(1)
            return out
    finally:
        bar.close()
