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
PREDICTOR_TRAIN_KEYS = tuple(["predictor.name", "predictor.size", "predictor.prior"]
                             + [f"predictor.{f.name}" for f in dataclasses.fields(ReconSettings)])
#: what every depth-completion training reads besides the predictor section
PROBLEM_KEYS = ("sampling.budget", "sampling.depth_threshold", "sampling.metric", "run.seed", "run.device")
FINETUNE_KEYS = ("predictor.init_from_rand", "predictor.finetune_epochs")
#: what a network of a further metric branch (``recon_<kind>@<m>``) reads besides
BRANCH_KEYS = ("predictor.branch_finetune_epochs",)
#: read, besides BRANCH_KEYS, by a further branch's networks of kinds whose patterns are the branch's own
BRANCH_OWN_PATTERN_KEYS = ("predictor.branch_importance_epochs",)


def network_kwargs(predictor) -> dict:
    """Constructor keywords of the ``predictor`` section's network: its size preset, and the
    prior when ``predictor.prior`` is not ``auto``."""
    kw = {"size": predictor.size}
    if predictor.prior != "auto":
        kw["prior"] = predictor.prior
    return kw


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


def predictor_train_config(ctx, finetune: bool, branch_start: bool = False, own_patterns: bool = False):
    """Training settings of ``recon_*`` (``finetune``: a network started from DepthReconRand;
    ``branch_start``: a further metric branch's network started from the closest one there is;
    ``own_patterns``: of a kind whose patterns are that branch's own, started from the branch's
    DepthReconRand: ``predictor.branch_importance_epochs`` when set)."""
    p = ctx.cfg.predictor
    epochs = None
    if branch_start:
        epochs = p.branch_importance_epochs if own_patterns and p.branch_importance_epochs else \
            p.branch_finetune_epochs
    elif finetune and p.init_from_rand and p.finetune_epochs:
        epochs = p.finetune_epochs
    return train_config(p, ctx.seed, ctx.cfg.run.device, ctx.progress, epochs)


def same_patterns_in_every_branch(kind: str) -> bool:
    """Whether a kind's patterns are the same in every metric branch (random draws and the fixed
    kinds: grid, superpixels); an importance kind samples its branch's own map and sigma."""
    from qguide.patterns.kinds import get_kind

    return kind == "random" or get_kind(kind).when == "fixed"


def branch_start_checkpoint(ctx, kind: str):
    """The starting weights of ``recon_<kind>@<m>``: the first branch's network of the same kind
    when the patterns are the same in every branch, else this branch's DepthReconRand (which has
    seen this branch's M, and from which an importance network of the first branch differs in
    patterns as well as in M)."""
    if same_patterns_in_every_branch(kind):
        return ctx.run.layout_for(None).checkpoint(kind)
    return ctx.layout.checkpoint("random")


def branch_start(cfg, branch: str | None) -> bool:
    """Whether the networks of metric branch ``branch`` start from the first branch's network of
    the same pattern kind (``predictor.branch_finetune_epochs`` > 0 and a further branch)."""
    from qguide.predictors import is_learned

    return bool(branch) and int(cfg["predictor.branch_finetune_epochs"]) > 0 and is_learned(cfg.predictor.name)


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
    start = branch_start(c, ctx.stage.branch)
    kwargs = dict(model_name=c.predictor.name, model_kwargs=network_kwargs(c.predictor),
                  train_frames=ctx.split("train"), val_frames=ctx.split("validation"), pattern=kind,
                  budget=ctx.budget(), metric=c.sampling.metric, depth_threshold=ctx.dt,
                  cfg=predictor_train_config(ctx, finetune=kind != "random", branch_start=start,
                                             own_patterns=not same_patterns_in_every_branch(kind)), out_dir=ctx.out,
                  fixed_patterns=fixed)
    if start:  # retrained with this branch's M from the closest network there is
        kwargs["init_checkpoint"] = branch_start_checkpoint(ctx, kind)
    elif kind != "random" and c.predictor.init_from_rand:
        kwargs["init_checkpoint"] = ctx.layout.checkpoint("random")
    t = time.time()
    best = train_recon(**kwargs)
    return {"trained": True, "checkpoint": str(best), "seconds": time.time() - t}
