"""Stages ``recon_<kind>`` (paper Steps 1 and 5): a depth-completion network per pattern kind.

``recon_random`` is DepthReconRand (Step 1, fresh uniformly random patterns every epoch); every
other ``recon_<kind>`` trains on that kind's stored patterns (DepthReconGrid, DepthReconSP,
DepthReconQ = ``recon_importance``, Step 5), optionally started from DepthReconRand's weights
(``predictor.init_from_rand``). With an untrained P (interpolation) the stages record that
nothing needs training.
"""

from __future__ import annotations

import dataclasses
import functools
import time

from qguide.training.settings import ReconSettings

#: the predictor keys a training reads (every training setting, plus the architecture)
PREDICTOR_TRAIN_KEYS = tuple(["predictor.name", "predictor.size"]
                             + [f"predictor.{f.name}" for f in dataclasses.fields(ReconSettings)])
#: what every depth-completion training reads besides the predictor section
PROBLEM_KEYS = ("sampling.budget", "sampling.depth_threshold", "sampling.metric", "run.seed", "run.device")
FINETUNE_KEYS = ("predictor.init_from_rand", "predictor.finetune_epochs")


def train_config(section, seed: int, device: str, progress: bool, epochs: int | None = None):
    """The training configuration of a ``predictor`` or ``rgb2q`` section (or a stage's view of
    one): :class:`qguide.training.TrainConfig` or :class:`qguide.training.RGB2QConfig`, every
    training setting read through the view, plus seed, device and progress."""
    from qguide.pipeline.engine import section_type
    from qguide.training.settings import RGB2QConfig, RGB2QSettings, TrainConfig

    base, cls = (RGB2QSettings, RGB2QConfig) if issubclass(section_type(section), RGB2QSettings) else \
        (ReconSettings, TrainConfig)
    kw = {f.name: getattr(section, f.name) for f in dataclasses.fields(base)}
    if epochs:
        kw["epochs"] = int(epochs)
    return cls(**kw, seed=int(seed), device=device, progress=progress)


def predictor_train_config(ctx, finetune: bool):
    """Training settings of ``recon_*`` (``finetune``: a network started from DepthReconRand)."""
    p = ctx.cfg.predictor
    epochs = None
    if finetune and p.init_from_rand and p.finetune_epochs:
        epochs = p.finetune_epochs
    return train_config(p, ctx.seed, ctx.cfg.run.device, ctx.progress, epochs)


def recon_reads(kind: str) -> tuple[str, ...]:
    from qguide.patterns.kinds import get_kind

    keys = PREDICTOR_TRAIN_KEYS + PROBLEM_KEYS
    if kind != "random":
        keys += FINETUNE_KEYS
    k = get_kind(kind)
    if k.trained_if:
        keys += (k.trained_if,)
    return keys


def make_recon_body(kind: str):
    """The body of stage ``recon_<kind>``."""
    return functools.partial(_train_recon, kind=kind)


def _train_recon(ctx, kind: str) -> dict:
    from qguide.patterns.kinds import get_kind

    c = ctx.cfg
    if not ctx.learned:
        return {"trained": False, "note": f"{c.predictor.name} needs no training"}
    k = get_kind(kind)
    if k.trained_if and not c[k.trained_if]:
        return {"trained": False, "note": f"patterns of {kind} are fed to the {k.fallback} network "
                                          f"({k.trained_if} = false)"}
    from qguide.training import train_recon

    fixed = None
    if kind != "random":
        fixed = functools.partial(ctx.layout.patterns(kind).find_mask, shape=ctx.frame_shape())
    kwargs = dict(model_name=c.predictor.name, model_kwargs={"size": c.predictor.size},
                  train_frames=ctx.split("train"), val_frames=ctx.split("validation"), pattern=kind,
                  budget=ctx.budget(), metric=c.sampling.metric, depth_threshold=ctx.dt,
                  cfg=predictor_train_config(ctx, finetune=kind != "random"), out_dir=ctx.out, fixed_patterns=fixed)
    if kind != "random" and c.predictor.init_from_rand:
        kwargs["init_checkpoint"] = ctx.layout.checkpoint("random")
    t = time.time()
    best = train_recon(**kwargs)
    return {"trained": True, "checkpoint": str(best), "seconds": time.time() - t}
