"""Stages ``recon_<kind>`` (paper Steps 1 and 5): a depth-completion network per pattern kind.

``recon_random`` is DepthReconRand (Step 1, fresh uniformly random patterns every epoch); every
other ``recon_<kind>`` trains on that kind's stored patterns (DepthReconGrid, DepthReconSP,
DepthReconQ = ``recon_importance``, Step 5), optionally started from DepthReconRand's weights
(``train.recon_finetune.from_rand``); each trains with its recipe (:func:`recon_role`). With an
untrained P (interpolation) the stages record that nothing needs training. The training itself
is :func:`train_recon_stage`, which ``qguide train recon`` runs through the engine too.
"""

from __future__ import annotations

import dataclasses
import functools
import time

#: the predictor keys a training reads (the architecture; how it trains is its recipe)
PREDICTOR_KEYS = ("predictor.name", "predictor.size", "predictor.prior")
#: what every depth-completion training reads besides the predictor section
PROBLEM_KEYS = ("sampling.budget", "sampling.depth_threshold", "sampling.metric", "run.seed", "run.device")
#: the switch of a further metric branch's warm start (read by every ``recon_<kind>@<m>``)
WARM_START_KEY = "train.recon_branch.warm_start"


def network_kwargs(predictor) -> dict:
    """Constructor keywords of the ``predictor`` section's network: its size preset, and the
    prior when ``predictor.prior`` is not ``auto``."""
    kw = {"size": predictor.size}
    if predictor.prior != "auto":
        kw["prior"] = predictor.prior
    return kw


def train_config(cfg, role: str, seed: int = 0, device: str = "auto", progress: bool = True):
    """The library training configuration of recipe ``train.<role>`` (:data:`qguide.core.config.RECIPES`).

    Parameters
    ----------
    cfg : Config or a stage's view of one
        Read key by key (``cfg["train.recon.epochs"]``), so a stage reads only what it declares.
    role : str
        A recipe role (``rgb2q``: trained at :data:`qguide.training.recipes.Q_POWER`).
    seed, device, progress :
        See :class:`qguide.training.recipes.RunSettings`.

    Returns
    -------
    TrainConfig or RGB2QConfig
    """
    from qguide.core.config import RECIPES
    from qguide.training.recipes import RGB2QConfig, RGB2QTraining, ReconSettings, TrainConfig

    if not isinstance(role, str):  # schema 1's train_config(section, seed, device, progress)
        cfg, role, seed, device, progress = _section_as_config(cfg, role, seed, device)
    rgb2q = issubclass(RECIPES[role][0], RGB2QTraining)
    base, cls = (RGB2QTraining, RGB2QConfig) if rgb2q else (ReconSettings, TrainConfig)
    kw = {f.name: cfg[f"train.{role}.{f.name}"] for f in dataclasses.fields(base)}
    return cls(**kw, seed=int(seed), device=device, progress=progress)


def _section_as_config(section, seed, device, progress):
    """The deprecated call ``train_config(cfg.predictor or cfg.rgb2q, seed, device, progress)``:
    the recipe ``recon`` (or ``rgb2q``) of the section's configuration."""
    import warnings

    from qguide.core.config import RGB2QSection

    warnings.warn("train_config(section, seed, device, progress) is deprecated; use train_config(cfg, role, seed, "
                  "device, progress) with a recipe role of qguide.core.config.RECIPES", DeprecationWarning, stacklevel=3)
    role = "rgb2q" if isinstance(section, RGB2QSection) else "recon"
    recipes = section._recipes

    class _Keys:
        def __getitem__(self, key):
            head, _, rest = key.partition(".")
            return recipes.get(*rest.split(".", 1)) if head == "train" else getattr(section, rest)

    return _Keys(), role, seed, device, progress


def recon_role(cfg, kind: str, branch: str | None) -> str:
    """The recipe of ``recon_<kind>`` (``@branch``): ``recon`` for DepthReconRand, ``recon_finetune``
    for the fixed kinds (grid, superpixels), ``recon_importance`` for the importance kinds; in a
    further metric branch with ``train.recon_branch.warm_start``, ``recon_branch`` (patterns the
    same in every branch) or ``recon_branch_importance``."""
    same = same_patterns_in_every_branch(kind)
    if branch_start(cfg, branch):
        return "recon_branch" if same else "recon_branch_importance"
    return "recon" if kind == "random" else ("recon_finetune" if same else "recon_importance")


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
    the same pattern kind (``train.recon_branch.warm_start`` and a further branch)."""
    from qguide.predictors import is_learned

    return bool(branch) and bool(cfg[WARM_START_KEY]) and is_learned(cfg["predictor.name"])


def recon_reads(kind: str, branch: str | None = None, cfg=None) -> tuple[str, ...]:
    """The keys ``recon_<kind>`` reads: P, the problem, its recipe (and, in a further metric
    branch of ``cfg``, the warm-start switch)."""
    from qguide.patterns.kinds import get_kind

    role = recon_role(cfg, kind, branch)
    keys = PREDICTOR_KEYS + PROBLEM_KEYS + (f"train.{role}",)
    if branch:
        keys += (WARM_START_KEY,)
    k = get_kind(kind)
    if k.trained_if:
        keys += (k.trained_if,)
    return tuple(dict.fromkeys(keys))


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
    fixed = None
    if kind != "random":
        fixed = functools.partial(ctx.layout.patterns(kind).find_mask, shape=ctx.frame_shape())
    start = branch_start(c, ctx.stage.branch)
    role = recon_role(c, kind, ctx.stage.branch)
    init = None
    if start:  # retrained with this branch's M from the closest network there is
        init = branch_start_checkpoint(ctx, kind)
    elif kind != "random" and c[f"train.{role}.from_rand"]:
        init = ctx.layout.checkpoint("random")
    return train_recon_stage(c, kind, role, ctx.split("train"), ctx.split("validation"), ctx.budget(), ctx.out,
                             fixed, init, ctx.progress)


def train_recon_stage(c, kind: str, role: str, train, val, budget: int, out, fixed=None, init=None,
                      progress: bool = True) -> dict:
    """Train the network of stage ``recon_<kind>`` (paper Step 1 or 5) with recipe ``train.<role>``:
    the training of the pipeline's stage and of ``qguide train recon`` alike.

    Parameters
    ----------
    c : Config or a stage's view of one
        P (:data:`PREDICTOR_KEYS`), the problem (:data:`PROBLEM_KEYS`: B, DT, M, seed, device)
        and the recipe.
    kind : str
        ``random`` (a fresh uniform pattern per frame and epoch) or a stored pattern kind.
    role : str
        The recipe (:func:`recon_role`).
    train, val : sequence of Frame
        The training and validation frames.
    budget : int
        B in samples (``sampling.budget`` resolved for the frame size).
    out : path
        The stage's folder (checkpoints, ``log.csv``, ``done.json``).
    fixed : callable, optional
        ``name -> bool HxW`` pattern of a frame (a kind other than ``random``).
    init : path, optional
        Starting weights (DepthReconRand's, or the first branch's network).
    progress : bool
        Progress bars.

    Returns
    -------
    dict
        The stage's ``info``: ``trained``, ``checkpoint``, ``seconds``.
    """
    from qguide.training import train_recon

    t = time.time()
    best = train_recon(model_name=c.predictor.name, model_kwargs=network_kwargs(c.predictor), train_frames=train,
                       val_frames=val, pattern=kind, budget=budget, metric=c.sampling.metric,
                       depth_threshold=float(c.sampling.depth_threshold),
                       cfg=train_config(c, role, int(c.run.seed), c.run.device, progress), out_dir=out,
                       fixed_patterns=fixed, init_checkpoint=init)
    return {"trained": True, "checkpoint": str(best), "seconds": time.time() - t}
