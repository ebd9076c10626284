"""Stage ``qmaps`` (paper Step 2): true Q maps of every frame, and :func:`write_qmaps`, which
``qguide qmaps`` calls too.

Each frame's map is seeded by the run seed and the frame name only, so maps are identical
whatever the number of worker processes or torchrun ranks, and a rerun computes exactly what an
interruption left out.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

from qguide.data.datasets import FrameDataset, load_reference_split
from qguide.core.seeding import derive_rng, derive_seed
from qguide.core.store import FrameStore

#: where Algorithm 1 draws its J random patterns of B samples: the valid region ``0 < y <= DT``
#: (a sample beyond DT returns nothing), as the reference does; ``"frame"`` (the whole frame) is
#: :func:`qguide.qmaps.compute_qmap`'s other choice, for a study, not a setting of the method
QMAP_REGION = "valid"


@dataclass(frozen=True)
class QMapParams:
    """Everything that determines a Q map besides the frame (Algorithm 1's inputs)."""

    budget: int
    J: int
    metric: str
    depth_threshold: float
    region: str = QMAP_REGION
    seed: int = 0


@dataclass(frozen=True)
class QMapJob:
    """One frame's Q map with a non-network predictor, in a worker process (picklable)."""

    root: str
    split: str
    name: str
    depth_scale: float
    predictor: str
    params: QMapParams
    out_root: str


def qmap_job(job: QMapJob) -> str:
    """Compute and store one frame's Q map on the host (Algorithm 1, :func:`qguide.qmaps.compute_qmap`)."""
    from qguide.predictors import create_predictor
    from qguide.qmaps import compute_qmap

    store = FrameStore(job.out_root, "q")
    if store.has(job.split, job.name):
        return job.name
    ds = load_reference_split(job.root, job.split, depth_scale=job.depth_scale)
    f = ds[ds.names.index(job.name)]
    p = job.params
    q = compute_qmap(create_predictor(job.predictor), f.rgb, f.depth, p.budget, p.J, p.metric, p.depth_threshold,
                     rng=derive_rng(p.seed, "qmap", f.name), region=p.region)
    store.save(job.split, job.name, q)
    return job.name


def write_qmaps(frames: Sequence[tuple[str, str]], data_root: str | Path, datasets: Mapping[str, FrameDataset],
                store: FrameStore, params: QMapParams, predictor_name: str, predictor=None, workers: int = 0,
                progress: bool = True) -> int:
    """Q maps of ``frames`` (``(split, name)`` pairs) into ``store``, skipping those already there.

    Parameters
    ----------
    frames : sequence of (split, name)
        The frames to map (this rank's share under torchrun).
    data_root : path
        The dataset in the reference layout (worker processes reopen it).
    datasets : mapping split -> FrameDataset
        Its splits, opened.
    store : FrameStore
        Output ``<root>/<split>/<frame>.npz`` (array ``q``), each written atomically.
    params : QMapParams
    predictor_name : str
        A registered predictor.
    predictor : Predictor, optional
        A network predictor (a learned P): Algorithm 1 then runs batched on its device
        (:func:`qguide.qmaps.compute_qmap_device`, its own random stream). Without it the host
        version runs per frame in ``workers`` processes.

    Returns
    -------
    int
        The number of maps computed.
    """
    from qguide.core.parallel import map_frames
    from qguide.qmaps import compute_qmap_device

    todo = [(sp, n) for sp, n in frames if not store.has(sp, n)]
    if predictor is None:
        jobs = []
        for sp, n in todo:
            jobs.append(QMapJob(str(data_root), sp, n, datasets[sp].depth_scale, predictor_name, params,
                                str(store.root)))
        map_frames(qmap_job, jobs, workers=workers, desc="Q maps", progress=progress)
        return len(jobs)
    from tqdm.auto import tqdm

    for sp, n in tqdm(todo, desc="Q maps", disable=not progress, leave=False):
        ds = datasets[sp]
        f = ds[ds.names.index(n)]
        q = compute_qmap_device(predictor, f.rgb, f.depth, params.budget, params.J, params.metric,
                                params.depth_threshold, seed=derive_seed(params.seed, "qmap", f.name),
                                batch_size=predictor.batch_size, region=params.region)
        store.save(sp, n, q)
    return len(todo)


def stage_qmaps(ctx) -> dict:
    """True Q maps of every split (Algorithm 1 with DepthReconRand, or the untrained P, as P)."""
    from qguide.core import distributed as qdist
    c = ctx.cfg
    t = time.time()
    params = QMapParams(ctx.budget(), c.sampling.J, c.sampling.metric, ctx.dt, QMAP_REGION, ctx.seed)
    # under torchrun, frame k of the (split, index) list belongs to rank k % W whether or not it
    # is done already, so ownership never depends on timing
    dist = qdist.get_context()
    datasets = {sp: ctx.split(sp) for sp in ("train", "validation", "test")}
    frames = qdist.shard([(sp, n) for sp, ds in datasets.items() for n in ds.names], dist)
    guide = c.predictor.name
    on_device = ctx.learned
    pred = ctx.predictor_for("random") if on_device else None
    n = write_qmaps(frames, ctx.run.data_root(), datasets, ctx.layout.qmaps(), params, guide, pred,
                    workers=qdist.workers_per_rank(c.run.workers, dist), progress=ctx.progress)
    n = int(qdist.all_reduce_sum(n))
    out = {"computed": n, "seconds": time.time() - t, "budget": params.budget, "predictor": guide}
    if on_device:
        out["batch"] = ctx.inference_batch()
    return out

