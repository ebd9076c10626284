"""Stages ``rgb2q`` and ``qhat`` (paper Step 3): train the RGB-to-Q translator, predict Q-hat.

The commands run the same code through the engine: ``qguide train rgb2q`` is
:func:`train_rgb2q_stage`, ``qguide predict-q`` is :func:`write_qhats`.
"""

from __future__ import annotations

import functools
import time
from typing import Mapping, Sequence

import numpy as np

from qguide.core.atomic import write_json_atomic
from qguide.data.datasets import SPLITS, FrameDataset
from qguide.data.frame import valid_mask
from qguide.core.store import FrameStore

#: what stage ``rgb2q`` reads: the translator, its objective and its recipe
RGB2Q_KEYS = ("rgb2q.name", "rgb2q.size", "train.rgb2q")


#: the switch of a further metric branch's translators (:class:`~qguide.training.recipes.RGB2QBranchRecipe`)
TRANSLATOR_WARM_START_KEY = "train.rgb2q_branch.warm_start"


def translator_branch_start(cfg, stage: str, branch: str | None) -> bool:
    """Whether translator stage ``stage`` (``rgb2q``, ``rgbd2q``) of metric branch ``branch`` starts
    from the first branch's translator: :data:`TRANSLATOR_WARM_START_KEY` in a further branch,
    trained with the recipe ``train.<stage>_branch``. The branch's Q maps (its targets) are its
    own: only the starting weights are shared."""
    from qguide.core.config import RECIPES

    return bool(branch) and f"{stage}_branch" in RECIPES and bool(cfg[TRANSLATOR_WARM_START_KEY])


def _branch_start(ctx, name: str) -> tuple[str, object]:
    """The recipe role and starting checkpoint (or None) of translator stage ``name`` in ``ctx``'s branch."""
    if ctx.stage.branch and name in ctx.stage.deps:  # warm: it waits for the first branch's translator
        return f"{name}_branch", ctx.run.layout_for(None).stage_dir(name) / "best.safetensors"
    return name, None


def stage_rgb2q(ctx) -> dict:
    """Train RGB2Q on (RGB, Q) pairs of the training split (validation split for early stopping),
    with the ``[train.rgb2q]`` recipe (in a further metric branch with a warm start: from the first
    branch's RGB2Q, with ``[train.rgb2q_branch]``)."""
    qmap = functools.partial(ctx.layout.qmaps().find, shape=ctx.frame_shape())
    role, init = _branch_start(ctx, "rgb2q")
    return train_rgb2q_stage(ctx.cfg, ctx.split("train"), ctx.split("validation"), qmap, ctx.out, ctx.progress,
                             role=role, init=init)


def train_rgb2q_stage(c, train, val, qmap, out, progress: bool = True, role: str = "rgb2q", init=None) -> dict:
    """Train the translator of stage ``rgb2q`` (paper Step 3): the training of the pipeline's
    stage and of ``qguide train rgb2q`` alike.

    Parameters
    ----------
    c : Config or a stage's view of one
        Reads :data:`RGB2Q_KEYS`, ``sampling.depth_threshold`` (the validation correlation's
        pixels), ``run.seed`` and ``run.device``.
    train, val : sequence of Frame
    qmap : callable
        ``name -> Q`` (float32 HxW) of a frame.
    out : path
        The stage's folder (checkpoints, ``log.csv``, ``done.json``).
    progress : bool
    role : str
        The recipe (``rgb2q``; ``rgb2q_branch`` for a further branch's warm start).
    init : path, optional
        Starting weights (the first branch's RGB2Q).

    Returns
    -------
    dict
        The stage's ``info``: ``checkpoint``, ``seconds`` (and ``started_from``).
    """
    from qguide.pipeline.recon_stages import train_config
    from qguide.training import train_rgb2q

    t = time.time()
    best = train_rgb2q(c.rgb2q.name, {"size": c.rgb2q.size}, train, val, qmap,
                       train_config(c, role, int(c.run.seed), c.run.device, progress), out,
                       depth_threshold=float(c.sampling.depth_threshold), init_checkpoint=init)
    return {"checkpoint": str(best), "seconds": time.time() - t, **({"started_from": str(init)} if init else {})}


#: what stage ``rgbd2q`` reads: the translator's size and its guide (the run's RGB2Q), its recipe, and
#: what its first passes are
RGBD2Q_KEYS = ("rgb2q.name", "rgb2q.size", "train.rgbd2q", "sampling.budget", "sampling.depth_threshold", "run.seed",
               "run.device")


def stage_rgbd2q(ctx) -> dict:
    """Train the two-pass translator ``rgbd2q`` (:mod:`qguide.rgb2q.rgbd2q`) on the training
    split's true Q maps with the ``[train.rgbd2q]`` recipe: RGB2Q's loop and target, its inputs
    a first pass of a share drawn per item from the shares of the kinds that use it, the branch's
    trained RGB2Q riding inside it, frozen, as its guide (``RGBD2Q(guide=...)``). In a further
    metric branch with a warm start it starts from the first branch's translator (its own guide
    loaded over that one's), with ``[train.rgbd2q_branch]``."""
    from qguide.patterns.kinds import get_kind
    from qguide.pipeline.recon_stages import train_config
    from qguide.pipeline.sampling_stages import importance_kinds
    from qguide.training import train_rgb2q
    from qguide.training.data import FirstPass

    c = ctx.cfg
    name = ctx.stage.name.partition("@")[0]
    shares = tuple(sorted({a for k in importance_kinds(name) for a in get_kind(k).shares}))
    dt = float(c.sampling.depth_threshold)
    qmap = functools.partial(ctx.layout.qmaps().find, shape=ctx.frame_shape())
    t = time.time()
    kwargs = {"size": c.rgb2q.size, "guide": c.rgb2q.name, "guide_size": c.rgb2q.size}
    first = FirstPass(ctx.budget(), shares, dt, guide=str(ctx.layout.rgb2q_checkpoint))
    role, init = _branch_start(ctx, name)
    best = train_rgb2q(name, kwargs, ctx.split("train"), ctx.split("validation"), qmap,
                       train_config(c, role, int(c.run.seed), c.run.device, ctx.progress), ctx.out,
                       depth_threshold=dt, first=first, init_checkpoint=init)
    return {"checkpoint": str(best), "seconds": time.time() - t, "shares": list(shares), "guide": c.rgb2q.name,
            **({"started_from": str(init)} if init else {})}


def write_qhats(model, frames: Sequence[tuple[str, str]], datasets: Mapping[str, FrameDataset],
                store: FrameStore, overwrite: bool = False) -> list[tuple[str, str, np.ndarray]]:
    """Q-hat of ``frames`` (``(split, name)`` pairs) into ``store`` (array ``qhat``).

    Maps already stored are read back (a resumed stage), unless ``overwrite``. Returns
    ``(split, name, qhat)`` in the order given."""
    out = []
    for sp, name in frames:
        ds = datasets[sp]
        f = ds[ds.names.index(name)]
        if store.has(sp, name) and not overwrite:
            qh = store.load(sp, name, f.shape)
        else:
            qh = model.predict_q(f.rgb[None])[0].astype(np.float32)
            store.save(sp, name, qh)
        out.append((sp, name, qh))
    return out


def stage_qhat(ctx) -> dict:
    """Q-hat for every frame and its fidelity to the true Q (Pearson, Spearman over valid pixels)."""
    from qguide.core import distributed as qdist
    from qguide.rgb2q import load_rgb2q
    from qguide.rgb2q.fidelity import qfidelity

    model = load_rgb2q(ctx.layout.rgb2q_checkpoint, device=ctx.cfg.run.device)
    datasets = {sp: ctx.split(sp) for sp in SPLITS}
    items = [(sp, name) for sp in SPLITS for name in datasets[sp].names]
    order = {it: k for k, it in enumerate(items)}
    dist = qdist.get_context()  # frame k to rank k % W; fidelity rows gathered in frame order
    qstore, dt = ctx.layout.qmaps(), ctx.dt
    mine = []
    for sp, name, qh in write_qhats(model, qdist.shard(items, dist), datasets, ctx.layout.qhats()):
        f = datasets[sp][datasets[sp].names.index(name)]
        r = qfidelity(qh, qstore.load(sp, name, f.shape), valid_mask(f.depth, dt))
        mine.append((order[(sp, name)], sp, {"frame": name, **r}))
    fid = {sp: [] for sp in SPLITS}
    for _, sp, row in sorted((x for part in qdist.all_gather_object(mine) for x in part), key=lambda x: x[0]):
        fid[sp].append(row)
    if dist.is_main:
        write_json_atomic(ctx.layout.fidelity_file, fid)
    return {sp: {"pearson": float(np.nanmean([r["pearson"] for r in rows])),
                 "spearman": float(np.nanmean([r["spearman"] for r in rows]))} for sp, rows in fid.items()}
