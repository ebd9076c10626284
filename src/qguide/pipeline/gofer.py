"""Stage ``gofer``: Gofer et al. 2021 (ensemble variance) as a competitor row of Table 1.

Trains the ensemble, samples every frame in K closed-loop phases (each phase sees only the
depths sampled so far), trains the final network on the resulting patterns; the time of each
part goes into the report.
"""

from __future__ import annotations

import functools
import time

from qguide.data.datasets import SPLITS
from qguide.pipeline.recon import (FINETUNE_KEYS, PREDICTOR_TRAIN_KEYS, PROBLEM_KEYS, network_kwargs,
                                   predictor_train_config)
from qguide.seeding import derive_rng

GOFER_READS = ("gofer", "predictor.qmap_batch", "sampling.J") + PREDICTOR_TRAIN_KEYS + PROBLEM_KEYS + FINETUNE_KEYS


def stage_gofer(ctx) -> dict:
    c = ctx.cfg
    if not c.gofer.enabled:
        return {"enabled": False}
    if not ctx.learned:
        return {"enabled": False, "note": "Gofer needs a learned predictor for its ensemble"}
    from tqdm.auto import tqdm

    from qguide.gofer import gofer_pattern, load_ensemble, train_gofer_ensemble
    from qguide.training import train_recon

    g = c.gofer
    budget, out = ctx.budget(), ctx.out
    tcfg = predictor_train_config(ctx, finetune=False)
    if g.epochs:
        tcfg.epochs = int(g.epochs)
    t0 = time.time()
    paths = train_gofer_ensemble(c.predictor.name, network_kwargs(c.predictor), ctx.split("train"),
                                 ctx.split("validation"), budget, g.K, g.M, c.sampling.metric, ctx.dt, tcfg,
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
            mask = gofer_pattern(f.rgb, f.depth, budget, ens, K=g.K, depth_threshold=ctx.dt, selection=g.selection,
                                 rng=derive_rng(ctx.seed, "gofer-pattern", name), nms_radius=g.nms_radius)
            store.save_mask(sp, name, mask)
    t2 = time.time()
    fixed = functools.partial(store.find_mask, shape=ctx.frame_shape())
    kwargs = {}
    if c.predictor.init_from_rand:
        kwargs["init_checkpoint"] = ctx.layout.checkpoint("random")
    train_recon(c.predictor.name, network_kwargs(c.predictor), ctx.split("train"), ctx.split("validation"),
                "gofer", budget, c.sampling.metric, ctx.dt, predictor_train_config(ctx, finetune=True), out / "final",
                fixed_patterns=fixed, **kwargs)
    t3 = time.time()
    return {"enabled": True, "ensemble_seconds": t1 - t0, "pattern_seconds": t2 - t1, "final_seconds": t3 - t2,
            "members": len(paths)}
