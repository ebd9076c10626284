"""Stage ``gofer``: Gofer et al. 2021 (ensemble variance) as a competitor row of Table 1.

Trains the ensemble, samples every frame in K closed-loop phases (each phase sees only the
depths sampled so far), trains the final network on the resulting patterns; the time of each
part goes into the report. The members train with the ``[train.gofer]`` recipe, the final network
with ``[train.recon_finetune]`` (it starts from DepthReconRand like DepthReconGrid / SP / Q).
That method's own parameters are its authors' values, constants here (:data:`GOFER_K`,
:data:`GOFER_M`, :data:`GOFER_SELECTION`); the library functions
(:func:`qguide.patterns.gofer.gofer_pattern`, ``train_gofer_ensemble``) take others.
"""

from __future__ import annotations

import functools
import time

from qguide.data.datasets import SPLITS
from qguide.pipeline.recon_stages import PREDICTOR_KEYS, PROBLEM_KEYS, network_kwargs, train_config
from qguide.core.seeding import derive_rng

#: Gofer et al.'s phases: each samples B/K of the budget, seeing the depths of the phases before
GOFER_K = 4
#: Gofer et al.'s ensemble size: members trained on disjoint subsets of the training split
GOFER_M = 5
#: how the ensemble's variance picks a phase's samples (``gofer_pattern(selection=...)``)
GOFER_SELECTION = "proportional"

#: the method's own keys, P, the problem, and two recipes: the members' and the final network's
GOFER_READS = (("gofer", "predictor.qmap_batch", "sampling.J") + PREDICTOR_KEYS + PROBLEM_KEYS
               + ("train.gofer", "train.recon_finetune"))


def stage_gofer(ctx) -> dict:
    c = ctx.cfg
    if not c.gofer.enabled:
        return {"enabled": False}
    if not ctx.learned:
        return {"enabled": False, "note": "Gofer needs a learned predictor for its ensemble"}
    from tqdm.auto import tqdm

    from qguide.patterns.gofer import gofer_pattern, load_ensemble, train_gofer_ensemble
    from qguide.training import train_recon

    budget, out = ctx.budget(), ctx.out
    tcfg = train_config(c, "gofer", ctx.seed, c.run.device, ctx.progress)
    t0 = time.time()
    paths = train_gofer_ensemble(c.predictor.name, network_kwargs(c.predictor), ctx.split("train"),
                                 ctx.split("validation"), budget, GOFER_K, GOFER_M, c.sampling.metric, ctx.dt, tcfg,
                                 out / "ensemble")
    t1 = time.time()
    ens = load_ensemble(paths, device=c.run.device, batch_size=ctx.inference_batch())
    store = ctx.layout.patterns("gofer")
    for sp in SPLITS:
        ds = ctx.split(sp)
        for i in tqdm(range(len(ds)), desc=f"Gofer patterns [{sp}]", disable=not ctx.progress, leave=False):
            name = ds.names[i]
            if store.has(sp, name):
                continue
            f = ds[i]
            mask = gofer_pattern(f.rgb, f.depth, budget, ens, K=GOFER_K, depth_threshold=ctx.dt, selection=GOFER_SELECTION,
                                 rng=derive_rng(ctx.seed, "gofer-pattern", name))
            store.save_mask(sp, name, mask)
    t2 = time.time()
    fixed = functools.partial(store.find_mask, shape=ctx.frame_shape())
    kwargs = {}
    if c["train.recon_finetune.from_rand"]:
        kwargs["init_checkpoint"] = ctx.layout.checkpoint("random")
    final = train_config(c, "recon_finetune", ctx.seed, c.run.device, ctx.progress)
    train_recon(c.predictor.name, network_kwargs(c.predictor), ctx.split("train"), ctx.split("validation"),
                "gofer", budget, c.sampling.metric, ctx.dt, final, out / "final",
                fixed_patterns=fixed, **kwargs)
    t3 = time.time()
    return {"enabled": True, "ensemble_seconds": t1 - t0, "pattern_seconds": t2 - t1, "final_seconds": t3 - t2,
            "members": len(paths)}
