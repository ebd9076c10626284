"""The two training tasks of the pipeline, run by the one loop of :mod:`qguide.training.loop`.

* :class:`ReconTask` / :func:`train_recon` - a depth-completion network P (FusionNet, PENet,
  U-Net) on random patterns (DepthReconRand, paper Step 1) or on fixed per-frame patterns
  (grid, superpixel, importance, oracle: DepthReconGrid / SP / Q, Step 5). The loss follows
  the error measure M (:func:`loss_for_metric`) on valid pixels ``0 < y <= DT``.
* :class:`RGB2QTask` / :func:`train_rgb2q` - any registered RGB2Q translator
  (:mod:`qguide.rgb2q.translators`, Step 3) on (RGB, Q**power) pairs: the Pix2PixHD objective
  (LSGAN + feature matching, + optional VGG and L1) for an adversarial translator, plain L1
  regression otherwise.

Each task builds its networks, optimizers, schedulers and datasets (in a fixed order: the
same seed gives the same weights) and supplies ``training_step`` and ``validation_step``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from qguide.core.settings import coerce
from qguide.core.checkpoint import load_weights, read_checkpoint_meta, sidecar_path
from qguide.data.frame import Frame, valid_mask
from qguide.core.errors import ConfigError, DataError
from qguide.metrics import evaluate, get_metric
from qguide.nets import DEPTH_MODELS, create_model, forward_padded, pad_to_multiple, uses_linear_prior
from qguide.core.seeding import derive_rng, derive_seed
from qguide.training.data import Augment, FirstPass, RGB2QDataset, ReconDataset, load_q
from qguide.training.loop import Share, TrainEnv, WarmupCosine, config_record, fingerprint, fit, names_hash
from qguide.training.memory import micro_slices
from qguide.training.recipes import ReconSettings, RGB2QSettings, own_fields


# ------------------------------------------------------------------ losses
def loss_for_metric(metric) -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]:
    """The training loss that follows error measure M: the mean of its pointwise q over valid pixels.

    Parameters
    ----------
    metric : str or Metric
        MSE for ``rmse``, relative L1 for ``rel``, L1 for ``mad``, the pointwise q of any
        registered metric otherwise (:func:`qguide.metrics.get_metric`).

    Returns
    -------
    callable
        ``loss(pred, y, valid)``: the mean over the valid pixels of the whole batch; pixels
        outside ``valid`` get no gradient, and a batch without valid pixels gives a zero loss
        (no NaN): :meth:`qguide.metrics.Metric.loss`. ``loss.metric`` names the measure.
    """
    m = get_metric(metric)

    def loss(pred: torch.Tensor, y: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        return m.loss(pred, y, valid)

    loss.metric = m.name  # type: ignore[attr-defined]
    return loss


def _valid_t(y: torch.Tensor, dt: float) -> torch.Tensor:
    return (y > 0) & (y <= dt) & torch.isfinite(y)


def _build(name: str, model_kwargs: dict):
    """Build a depth network from kwargs; a ``"size"`` key picks a preset that the other keys override."""
    kw = dict(model_kwargs or {})
    size = kw.pop("size", None)
    return create_model(name, size=size, **kw)


# ------------------------------------------------------------------ reconstruction
def _start_from(init_checkpoint, model, out_dir) -> str | None:
    """Load the starting weights ``init_checkpoint`` into ``model`` unless ``out_dir`` holds a run
    to resume; returns their content digest for the fingerprint (None without a start): their
    content, not their path, so that a copied or moved run folder resumes."""
    if init_checkpoint is None:
        return None
    from qguide.core.store import file_digest

    if not (Path(out_dir) / "last.safetensors").is_file():
        load_weights(init_checkpoint, model)
    return file_digest(init_checkpoint)


class ReconTask:
    """Depth completion: ``P(RGB, sparse) -> depth`` with the loss of error measure M.

    Parameters are those of :func:`train_recon` (validated there) and ``env``
    (:class:`~qguide.training.loop.TrainEnv`).

    Attributes
    ----------
    modules, optimizers, schedulers : dict
        ``"model"``: the network, Adam (``lr`` default 1e-3, times ``init_lr_factor`` when
        started from ``init_checkpoint``), and :class:`~qguide.training.loop.WarmupCosine`
        (``lr_schedule = "cosine"``) or ``ReduceLROnPlateau`` (min).
    train_data, val_data : ReconDataset
        Training frames augmented by ``flip``, ``scale_aug`` and ``colour_aug``; both give
        the linear-interpolation prior of every item to a network that takes it.
    fingerprint, extra : dict
        What identifies the run, and the sidecars' ``extra``.
    validate_start : bool
        The starting weights are validated before the first epoch and kept as the best
        checkpoint (epoch 0) unless an epoch beats them: true for a network on the linear
        prior (which starts at interpolation exactly) and for one started from
        ``init_checkpoint``.
    """

    higher_better = False
    empty_value = float("nan")

    def __init__(self, model_name: str, model_kwargs: dict, train_frames: Sequence[Frame], val_frames: Sequence[Frame],
                 pattern: str, budget: int, metric: str, depth_threshold: float, cfg, env: TrainEnv, out_dir,
                 fixed_patterns: Callable[[str], np.ndarray] | None = None, init_checkpoint=None, phases: int = 1):
        self.cfg, self.env = cfg, env
        self.metric = get_metric(metric)
        self.loss_fn = loss_for_metric(self.metric)
        self.metric_name = self.metric.name
        self.dt = float(depth_threshold)
        self.model_name = self.label = model_name

        torch.manual_seed(derive_seed(cfg.seed, "init", model_name))
        model = env.place(_build(model_name, model_kwargs))
        self.model_kwargs = model.init_kwargs
        init_from = _start_from(init_checkpoint, model, out_dir)
        # under torchrun: BatchNorm on the global batch, DDP averages the gradients (``net``); ``model``
        # stays the un-wrapped module that validates and goes to the checkpoints
        ctx = env.ctx
        from qguide.core import distributed as qdist
        model = qdist.convert_sync_batchnorm(model, ctx)
        self.net = qdist.wrap_ddp(model, ctx)
        self.model = model
        lr = (cfg.lr or 1e-3) * (cfg.init_lr_factor if init_checkpoint is not None else 1.0)
        opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=cfg.weight_decay)
        prior = uses_linear_prior(model)
        augment = Augment(flip=bool(cfg.flip), scale=float(cfg.scale_aug), colour=float(cfg.colour_aug))
        self.train_data = ReconDataset(train_frames, pattern, budget, self.dt, cfg.seed, fixed_patterns, True, augment,
                                       phases=phases, prior=prior)
        self.val_data = ReconDataset(val_frames, pattern, budget, self.dt, cfg.seed, fixed_patterns, False, False,
                                     phases=phases, prior=prior)
        if cfg.lr_schedule == "cosine":
            steps = math.ceil(len(self.train_data) / cfg.batch_size)
            sched = WarmupCosine(opt, lr, cfg.epochs, steps, cfg.warmup_epochs, min(cfg.min_lr, lr))
        else:
            sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=cfg.lr_factor,
                                                               patience=cfg.lr_patience, min_lr=cfg.min_lr)
        self.modules, self.optimizers, self.schedulers = {"model": model}, {"model": opt}, {"model": sched}
        self.aux_keys = tuple(getattr(model, "aux_outputs", ("local", "global", "guidance")))
        #: the starting weights compete for best.safetensors (epoch 0): a network that starts at
        #: linear interpolation, or from another network's weights, never ends worse on validation
        self.validate_start = bool(prior or init_checkpoint is not None)
        self._auto_micro: int | None = None
        ph = {"phases": int(phases)} if pattern == "random_phases" else {}  # older fingerprints unchanged
        recon = {k: getattr(cfg, k) for k in own_fields(ReconSettings)}
        self.fingerprint = fingerprint("recon", cfg, recon, model_name=model_name,
                                       model_kwargs=self.model_kwargs, pattern=pattern, budget=budget,
                                       metric=self.metric_name, depth_threshold=self.dt, init_from=init_from,
                                       train=names_hash(train_frames), val=names_hash(val_frames), **ph)
        self.extra = {"task": "recon", "pattern": pattern, "budget": budget, "metric": self.metric_name,
                      "depth_threshold": self.dt, "train_config": config_record(cfg), **ph}

    def training_step(self, batch: tuple, share: Share) -> torch.Tensor:
        """Loss of M (+ ``aux_weight`` x the auxiliary outputs' losses) on a batch, and one Adam step.

        Under DDP the loss averages over the valid pixels of the *global* batch: this rank's
        mean is weighted by W x (its valid pixels / all ranks' valid pixels), so that DDP's
        gradient mean over ranks is the single-process gradient.
        """
        rgb, sparse, target, *rest = batch
        if share.empty:  # an empty share of a short last batch: still in the collectives
            rgb, sparse, target, rest = rgb[:0], sparse[:0], target[:0], [r[:0] for r in rest]
        dev = self.env.device
        rgb = rgb.to(dev).permute(0, 3, 1, 2).float()
        sparse = sparse.to(dev)[:, None]
        target = target.to(dev)[:, None]
        prior = rest[0].to(dev)[:, None] if rest else None
        valid = _valid_t(target, self.dt)
        cnt = valid.sum().double()
        # the batch's loss is the mean over its valid pixels: a micro-batch's mean, weighted by its
        # share of them, sums to it (and its gradient to the batch's)
        scale = torch.ones((), dtype=torch.float64, device=dev)
        if share.distributed:
            from qguide.core import distributed as qdist
            gcnt = qdist.all_reduce_sum(cnt.detach())
            scale = share.world_size * cnt / gcnt.clamp_min(1)
        parts = micro_slices(rgb.shape[0], self._micro_batch(rgb, sparse, prior))
        opt = self.optimizers["model"]
        opt.zero_grad(set_to_none=True)
        total = torch.zeros((), device=dev)
        for i, sl in enumerate(parts):
            v = valid[sl]
            w = (scale * (v.sum().double() / cnt.clamp_min(1) if len(parts) > 1 else 1.0)).float()
            sync = i == len(parts) - 1 or not hasattr(self.net, "no_sync")
            with (contextlib.nullcontext() if sync else self.net.no_sync()):
                with self.env.autocast():
                    out = forward_padded(self.net, rgb[sl], sparse[sl], None if prior is None else prior[sl])
                loss = self.loss_fn(out["depth"], target[sl], v)
                aux = [self.loss_fn(out[k], target[sl], v) for k in self.aux_keys if k in out]
                if aux and self.cfg.aux_weight:
                    loss = loss + self.cfg.aux_weight * sum(aux)
                self.env.backward(loss * w)
            total = total + (loss * w).detach()
        self.env.step(opt)
        return total

    def _micro_batch(self, rgb: torch.Tensor, sparse: torch.Tensor, prior) -> int:
        """Frames per pass (``micro_batch``); ``"auto"`` is sized once, on the first batch."""
        mb = self.cfg.micro_batch
        if mb != "auto":
            return int(mb)
        if self._auto_micro is None:
            from qguide.training.memory import activation_bytes, auto_micro_batch, free_memory

            one = (rgb[:1], sparse[:1]) + (() if prior is None else (prior[:1],))
            per = activation_bytes(self.model, lambda: one)
            self._auto_micro = auto_micro_batch(self.cfg.batch_size, per, free_memory(self.env.device))
            if self._auto_micro < self.cfg.batch_size:
                print(f"{self.label}: micro-batches of {self._auto_micro} frames (about {per / 2**20:.0f} MB of "
                      f"activations per frame), gradients accumulated over batches of {self.cfg.batch_size}",
                      flush=True)
        return self._auto_micro

    def validation_step(self, batch: tuple) -> list[float]:
        """Error measure M of each frame of the batch (predictions clamped at 0)."""
        rgb, sparse, target, *rest = batch
        dev = self.env.device
        rgb = rgb.to(dev).permute(0, 3, 1, 2).float()
        prior = rest[0].to(dev)[:, None] if rest else None
        with self.env.autocast():
            pred = forward_padded(self.model, rgb, sparse.to(dev)[:, None], prior)["depth"][:, 0].float().clamp_min(0)
        return [evaluate(self.metric, y, p, self.dt) for y, p in zip(target.numpy(), pred.cpu().numpy())]


def train_recon(model_name: str, model_kwargs: dict, train_frames: Sequence[Frame], val_frames: Sequence[Frame],
                pattern: str, budget: int, metric: str, depth_threshold: float, cfg, out_dir,
                fixed_patterns: Callable[[str], np.ndarray] | None = None, init_checkpoint=None,
                phases: int = 1) -> Path:
    """Train a depth-completion network; returns the best checkpoint (``out_dir/best.safetensors``).

    Parameters
    ----------
    model_name : str
        ``fusionnet``, ``penet`` or ``unet`` (:data:`qguide.nets.DEPTH_MODELS`).
    model_kwargs : dict
        Constructor kwargs (e.g. ``qguide.nets.model_kwargs("fusionnet", "cpu")``); a ``"size"``
        key selects a preset of :data:`qguide.nets.MODEL_PRESETS` that the other keys override.
    train_frames, val_frames : sequence of Frame
        Read lazily, one frame per index.
    pattern : str
        ``random`` (fresh uniform pattern of ``budget`` pixels per frame per epoch) or any fixed
        pattern name (``grid``, ``superpixel``, ``importance``, ``oracle``) read from
        ``fixed_patterns(frame name) -> bool HxW``. ``random_phases``: a uniform pattern whose
        size is drawn per frame per epoch from the ``phases`` phase counts ``{0, B/K, ...,
        (K-1)B/K}`` (Gofer et al. 2021 ensemble members, :mod:`qguide.patterns.gofer`).
    budget : int
        Samples per frame B (random patterns).
    metric : str
        The error measure M: the loss follows it and validation reports it (lower is better).
    depth_threshold : float
        DT in metres: samples and loss only where ``0 < y <= DT``.
    cfg : TrainConfig
        :class:`~qguide.training.recipes.ReconSettings` + seed, device, progress.
    out_dir : path
        Checkpoints, ``log.csv``, ``done.json`` (:mod:`qguide.training.loop`); rerun to resume.
    fixed_patterns : callable, optional
        ``name -> bool HxW`` pattern of a frame for the non-random patterns.
    init_checkpoint : path, optional
        Start from these weights (e.g. the DepthReconRand network) instead of a random init.
    phases : int
        K for ``pattern="random_phases"`` (ignored otherwise).

    Returns
    -------
    Path
        ``out_dir/best.safetensors``.

    Raises
    ------
    ConfigError
        Not a depth network, a fixed pattern without ``fixed_patterns``, bad settings, or an
        ``out_dir`` holding a run of another configuration.
    DataError
        An empty training or validation set.
    """
    model_name = str(model_name).lower()
    if model_name not in DEPTH_MODELS:
        raise ConfigError(f"{model_name!r} is not a depth-completion network; use one of {', '.join(DEPTH_MODELS)}")
    if not isinstance(cfg, ReconSettings):
        raise ConfigError(f"cfg must be a TrainConfig (depth-completion settings), got {type(cfg).__name__}")
    if pattern == "random_phases" and int(phases) < 1:
        raise ConfigError(f"phases must be >= 1, got {phases}")
    if pattern not in ("random", "random_phases") and fixed_patterns is None:
        raise ConfigError(f"pattern {pattern!r} needs fixed_patterns (a pattern per frame name)")
    if len(train_frames) == 0 or len(val_frames) == 0:
        raise DataError("training and validation sets must each hold at least one frame")
    get_metric(metric)
    env = TrainEnv.setup(cfg)
    task = ReconTask(model_name, model_kwargs, train_frames, val_frames, pattern, int(budget), metric, depth_threshold,
                     cfg, env, out_dir, fixed_patterns=fixed_patterns, init_checkpoint=init_checkpoint, phases=phases)
    return fit(task, cfg, out_dir)


# ------------------------------------------------------------------ RGB2Q
def q_target_scale(qmaps, frames: Sequence[Frame], power: float, seed: int, n_maps: int = 32,
                   percentile: float = 99.5) -> float:
    """The scale of RGB2Q targets: the ``percentile`` of ``Q**power`` over up to ``n_maps`` training maps.

    Parameters
    ----------
    qmaps : callable
        ``name -> Q``.
    frames : sequence of Frame
    power : float
    seed : int
        Chooses the maps (``derive_rng(seed, "q-scale")``).
    n_maps : int
    percentile : float

    Returns
    -------
    float
        The percentile; 1.0 if it is not a positive finite number.
    """
    n = len(frames)
    idx = np.sort(derive_rng(seed, "q-scale").choice(n, size=min(n, n_maps), replace=False))
    vals = []
    for i in idx:
        f = frames[int(i)]
        vals.append(load_q(qmaps, f).ravel() ** power)
    v = float(np.percentile(np.concatenate(vals), percentile))
    return v if math.isfinite(v) and v > 0 else 1.0


#: the RGB2Q options: the fields :class:`RGB2QSettings` adds to the loop's settings
RGB2Q_OPTIONS = own_fields(RGB2QSettings)


def rgb2q_options(cfg, **given) -> dict:
    """The RGB2Q options of a run: ``cfg``'s (an :class:`RGB2QSettings`) or the defaults, ``given`` on top.

    Parameters
    ----------
    cfg : TrainConfig or RGB2QConfig
    **given
        Options passed as keyword arguments (None = not given); they override ``cfg``.

    Returns
    -------
    dict
        Every name of :data:`RGB2Q_OPTIONS`, validated.

    Raises
    ------
    ConfigError
        An unknown option, or a value out of its declared range.
    """
    if isinstance(cfg, RGB2QSettings):
        opts = {k: getattr(cfg, k) for k in RGB2Q_OPTIONS}
    else:
        defaults = {f.name: f.default for f in dataclasses.fields(RGB2QSettings)}
        opts = {k: defaults[k] for k in RGB2Q_OPTIONS}
    for k, v in given.items():
        if k not in opts:
            raise ConfigError(f"unknown RGB2Q option {k!r}; known: {', '.join(RGB2Q_OPTIONS)}")
        if v is not None:
            opts[k] = coerce(RGB2QSettings, k, str(v) if k == "vgg_weights" else v, k)
    return opts


def rgb2q_objective(options: dict, adversarial_translator: bool, generator_kwargs: dict,
                    discriminator_kwargs: dict | None = None) -> dict:
    """What an RGB2Q run optimises, from its options (the RGB2Q part of the run's fingerprint).

    Parameters
    ----------
    options : dict
        :func:`rgb2q_options`.
    adversarial_translator : bool
        Whether the translator is registered as adversarial.
    generator_kwargs : dict
        The generator's ``init_kwargs`` (``ngf`` sets the default discriminator width).
    discriminator_kwargs : dict, optional
        Extra discriminator kwargs.

    Returns
    -------
    dict
        ``power``, ``adversarial`` (the option and the translator's flag), ``discriminator``
        (its kwargs, None without), ``l1_weight`` (resolved: 0 adversarial, 1 otherwise, when
        None), ``fm_weight``, ``vgg`` (a perceptual loss is used: a VGG19 file given and
        adversarial), ``vgg_weight``.
    """
    adversarial = bool(options["adversarial"]) and bool(adversarial_translator)
    l1 = options["l1_weight"]
    dk = None
    if adversarial:
        dk = {"input_nc": 4,
              "ndf": int(options["discriminator_width"]) or min(64, int(generator_kwargs.get("ngf", 64))),
              "n_layers": int(options["discriminator_layers"]), "num_D": int(options["discriminator_scales"]),
              **(discriminator_kwargs or {})}
    return {"power": float(options["power"]), "adversarial": adversarial, "discriminator": dk,
            "l1_weight": float(l1) if l1 is not None else (0.0 if adversarial else 1.0),
            "fm_weight": float(options["fm_weight"]), "vgg": bool(options["vgg_weights"]) and adversarial,
            "vgg_weight": float(options["vgg_weight"])}


class RGB2QTask:
    """RGB2Q: ``translator(RGB) -> Q**power`` scaled to [-1, 1] (paper Step 3).

    Parameters are those of :func:`train_rgb2q` (validated there), the resolved ``options``
    (:func:`rgb2q_options`) and ``env``.

    Attributes
    ----------
    modules, optimizers, schedulers : dict
        ``"model"``: the generator; ``"discriminator"`` too for the adversarial objective.
        Adam (betas 0.5, 0.999 adversarial), ``ReduceLROnPlateau`` (max) on the correlation.
    adversarial : bool
        The objective in use: ``options["adversarial"]`` and the translator is adversarial.
    scale : float
        Target scale (:func:`q_target_scale`, or the one of the run being resumed).
    """

    label = "rgb2q"
    metric_name = "spearman"
    higher_better = True
    empty_value = 0.0

    def __init__(self, model_name: str, model_kwargs: dict, train_frames: Sequence[Frame], val_frames: Sequence[Frame],
                 qmaps: Callable[[str], np.ndarray], cfg, env: TrainEnv, out_dir, options: dict,
                 depth_threshold: float = np.inf, discriminator_kwargs: dict | None = None,
                 first: FirstPass | None = None, init_checkpoint=None):
        from qguide.nets.pix2pixhd import VGG19Features
        from qguide.rgb2q.translators import create_translator, translator_spec

        spec = translator_spec(model_name)
        if spec.two_pass != (first is not None):
            raise ConfigError(f"translator {spec.name!r} " + ("sees a first pass: give its first passes (first=)"
                                                              if spec.two_pass else "sees RGB only: first= is not for it"))
        self.label = "rgbd2q" if first is not None else "rgb2q"
        self.cfg, self.env = cfg, env
        self.model_name = model_name = spec.name
        self.dt = dt = float(depth_threshold)

        torch.manual_seed(derive_seed(cfg.seed, "init", model_name))
        kw = dict(model_kwargs or {})
        G = env.place(create_translator(model_name, size=kw.pop("size", None), **kw))
        self.model_kwargs = kwargs = G.init_kwargs
        init_from = _start_from(init_checkpoint, G, out_dir)
        self.validate_start = init_from is not None  # the starting weights compete for best (epoch 0)
        obj = rgb2q_objective(options, spec.adversarial, kwargs, discriminator_kwargs)
        self.power = power = obj["power"]
        self.adversarial = adversarial = obj["adversarial"]
        self.l1w, self.fm_weight, self.vgg_weight = obj["l1_weight"], obj["fm_weight"], obj["vgg_weight"]
        self.dk = obj["discriminator"]
        self.mult = int(G.pad_multiple)
        self.model = G
        modules = {"model": G}
        lr = cfg.lr or (2e-4 if adversarial else 1e-3)
        betas = (0.5, 0.999) if adversarial else (0.9, 0.999)
        optimizers = {"model": torch.optim.Adam(G.parameters(), lr=lr, betas=betas, weight_decay=cfg.weight_decay)}
        if adversarial:
            try:
                D = env.place(spec.discriminator(**self.dk))
            except TypeError as exc:
                raise ConfigError(f"bad parameters for the discriminator of {model_name!r}: {exc}") from None
            modules["discriminator"] = D
            optimizers["discriminator"] = torch.optim.Adam(D.parameters(), lr=lr, betas=betas)
        schedulers = {k: torch.optim.lr_scheduler.ReduceLROnPlateau(o, mode="max", factor=cfg.lr_factor,
                                                                    patience=cfg.lr_patience, min_lr=cfg.min_lr)
                      for k, o in optimizers.items()}
        self.vgg = env.place(VGG19Features.from_file(options["vgg_weights"])) if obj["vgg"] else None
        # under torchrun: generator and discriminator in DDP (their gradients averaged over ranks);
        # ``modules`` keeps the un-wrapped networks for validation and checkpoints. Pix2PixHD uses
        # InstanceNorm (per sample), so there is no BatchNorm to synchronise (converted anyway).
        self.nets = {k: env.wrap(m) for k, m in modules.items()}
        self.modules, self.optimizers, self.schedulers = modules, optimizers, schedulers

        last = Path(out_dir) / "last.safetensors"
        scale = None
        if sidecar_path(last).is_file():
            scale = read_checkpoint_meta(last)["extra"].get("q_scale")
        if scale is None:
            scale = q_target_scale(qmaps, train_frames, power, cfg.seed)
        self.scale = scale
        if first is not None and first.guide is not None:
            _attach_guide(G, first.guide, power, scale)
        augment = Augment(flip=bool(cfg.flip), scale=float(options["scale_aug"]), colour=float(options["colour_aug"]))
        self.train_data = RGB2QDataset(train_frames, qmaps, power, scale, cfg.seed, True, cfg.flip, augment, first)
        self.val_data = RGB2QDataset(val_frames, qmaps, power, scale, cfg.seed, False, False, first=first)
        augmentation = {"augment": {"scale": augment.scale, "colour": augment.colour}}
        first_record = first.record() if first is not None else None  # (hashes a guide's checkpoint: once)
        if first is not None:  # (an RGB-only translator's fingerprint is unchanged)
            augmentation["first_pass"] = first_record
        self.fingerprint = fingerprint("rgb2q", cfg, augmentation, model_name=model_name, model_kwargs=kwargs, power=power,
                                       adversarial=adversarial, depth_threshold=dt, discriminator=self.dk,
                                       l1_weight=self.l1w, fm_weight=self.fm_weight, vgg=obj["vgg"],
                                       vgg_weight=self.vgg_weight, train=names_hash(train_frames),
                                       val=names_hash(val_frames), **({"init_from": init_from} if init_from else {}))
        self.extra = {"task": "rgb2q", "q_power": power, "q_scale": float(scale), "adversarial": adversarial,
                      "depth_threshold": dt, "discriminator_kwargs": self.dk, "train_config": config_record(cfg),
                      **({"first_pass": first_record} if first is not None else {})}

    def training_step(self, batch: tuple, share: Share) -> torch.Tensor:
        """One generator step (and, adversarially, one discriminator step); returns the generator loss.

        Every loss term is a mean over the batch's samples: under DDP this rank's means are
        weighted by ``share.weight`` (W x its samples / the global batch) so that DDP's mean
        over ranks is the single-process gradient; an empty share runs one sample with weight 0.
        """
        from qguide.nets.pix2pixhd import feature_matching_loss, lsgan_loss, vgg_loss

        rgb, target, _q, _d = batch
        env, dd = self.env, share.distributed
        wr = share.weight
        rgb = rgb.to(env.device).permute(0, 3, 1, 2).float()
        real = target.to(env.device)[:, None]
        h, w = rgb.shape[-2:]
        with env.autocast():
            fake = self.nets["model"](pad_to_multiple(rgb, self.mult, "reflect"))[..., :h, :w]
        fake = fake.float()
        loss_g = self.l1w * F.l1_loss(fake, real) if self.l1w else fake.new_zeros(())
        if self.adversarial:
            D = self.modules["discriminator"]
            rgb_n = rgb / 127.5 - 1.0
            Dn = self.nets["discriminator"]
            with env.autocast():
                pred_fake_pool = Dn(torch.cat([rgb_n, fake.detach()], 1))
                pred_real = Dn(torch.cat([rgb_n, real], 1))
                if dd:
                    # the generator's pass: gradients to the fake only (D's from it are
                    # discarded anyway), so D's DDP hooks fire once, in loss_d's backward
                    D.requires_grad_(False)
                    pred_fake = D(torch.cat([rgb_n, fake], 1))
                    D.requires_grad_(True)
                else:
                    pred_fake = D(torch.cat([rgb_n, fake], 1))
            loss_g = loss_g + lsgan_loss(pred_fake, True) + self.fm_weight * feature_matching_loss(
                pred_fake, pred_real, int(self.dk["n_layers"]))
            if self.vgg is not None:
                loss_g = loss_g + self.vgg_weight * vgg_loss(self.vgg, fake, real)
            loss_d = 0.5 * (lsgan_loss(pred_fake_pool, False) + lsgan_loss(pred_real, True))
            if dd:
                loss_g, loss_d = loss_g * wr, loss_d * wr
            env.backward_step(loss_g, self.optimizers["model"])
            env.backward_step(loss_d, self.optimizers["discriminator"])
        else:
            if dd:
                loss_g = loss_g * wr
            env.backward_step(loss_g, self.optimizers["model"])
        return loss_g

    def validation_step(self, batch: tuple) -> list[float]:
        """Spearman correlation of Q-hat and Q over each frame's pixels with ``0 < y <= DT``."""
        from qguide.rgb2q.fidelity import qfidelity
        from qguide.rgb2q.model import target_to_q

        rgb, _t, q, depth = batch
        rgb = rgb.to(self.env.device).permute(0, 3, 1, 2).float()
        h, w = rgb.shape[-2:]
        out = self.model(pad_to_multiple(rgb, self.mult, "reflect"))[:, 0, :h, :w].float()
        qhat = target_to_q(out, self.power, self.scale).cpu().numpy()
        return [qfidelity(qh, qq, valid_mask(d, self.dt))["spearman"] for qh, qq, d in zip(qhat, q.numpy(), depth.numpy())]


def _attach_guide(model, path, power: float, scale: float) -> None:
    """Load the RGB-only translator of checkpoint ``path`` into a guided two-pass translator's
    frozen guide (:meth:`qguide.rgb2q.rgbd2q.RGBD2Q.load_guide`), its target mapped to ``scale``."""
    from qguide.rgb2q.model import load_rgb2q

    if getattr(model, "guide", None) is None:
        raise ConfigError(f"{path}: a guide was given, but translator {getattr(model, 'model_name', '?')!r} "
                          "was built without one (guide='none')")
    guide = load_rgb2q(path, device="cpu")
    if abs(float(guide.power) - float(power)) > 1e-9:
        raise ConfigError(f"{path}: the guide's target power {guide.power} is not this translator's {power}")
    if type(guide.model) is not type(model.guide):
        raise ConfigError(f"{path}: the guide is a {guide.meta.get('model_name')!r} translator, "
                          f"not the {type(model.guide).__name__} this translator was built with")
    model.load_guide(guide.model, float(guide.scale) / float(scale))


def train_rgb2q(model_name: str, model_kwargs: dict, train_frames: Sequence[Frame], val_frames: Sequence[Frame],
                qmaps: Callable[[str], np.ndarray], cfg, out_dir, power: float | None = None,
                adversarial: bool | None = None, depth_threshold: float = np.inf, discriminator_kwargs: dict | None = None,
                l1_weight: float | None = None, fm_weight: float | None = None, vgg_weights=None,
                vgg_weight: float | None = None, first: FirstPass | None = None, init_checkpoint=None) -> Path:
    """Train an RGB2Q translator on (RGB, Q) pairs (paper Step 3); returns the best checkpoint path.

    Parameters
    ----------
    model_name : str
        A registered translator (:func:`qguide.rgb2q.available_translators`): ``pix2pixhd``,
        ``regression``, or one of your own.
    model_kwargs : dict
        Translator kwargs; a ``"size"`` key picks a preset that the other keys override.
    train_frames, val_frames : sequence of Frame
    qmaps : callable
        ``qmaps(frame name) -> Q`` (float32 HxW, Q units).
    cfg : RGB2QConfig or TrainConfig
        Training settings, seed, device; an :class:`~qguide.training.recipes.RGB2QSettings`
        config also supplies the RGB2Q options below (with a TrainConfig they take the
        RGB2QSettings defaults).
    out_dir : path
        Checkpoints, ``log.csv``, ``done.json`` (:mod:`qguide.training.loop`); rerun to resume.
    power, adversarial, l1_weight, fm_weight, vgg_weights, vgg_weight : optional
        Override ``cfg``'s options when given (not None); see
        :class:`~qguide.training.recipes.RGB2QSettings`. Targets are ``Q**power`` (0.25 in
        the paper) scaled to [-1, 1] by the 99.5th percentile over up to 32 training maps
        (:func:`q_target_scale`; values above are clipped); the scale goes to the sidecar
        (``extra.q_power``, ``extra.q_scale``). Adversarial (a translator registered as
        adversarial and ``adversarial`` true): LSGAN + ``fm_weight`` x feature matching with
        its discriminator, + ``vgg_weight`` x VGG19 perceptual loss when ``vgg_weights`` names
        a local VGG19 state dict, + ``l1_weight`` x L1 (default 0). Otherwise plain L1
        regression (``l1_weight`` default 1).
    depth_threshold : float
        Validation correlation is computed over pixels with ``0 < y <= DT``.
    discriminator_kwargs : dict, optional
        Extra discriminator kwargs over ``input_nc=4``, ``ndf``, ``n_layers``, ``num_D`` of the
        options (default ``ndf = min(64, ngf)``, 3 layers, 2 scales).
    first : FirstPass, optional
        For a two-pass translator (``rgbd2q``, :mod:`qguide.rgb2q.rgbd2q`), required there and
        refused elsewhere: the first passes its inputs are made of
        (:class:`~qguide.training.data.FirstPass`); the target, loss and loop are RGB2Q's.
    init_checkpoint : path, optional
        Start from this checkpoint of the same translator (a further metric branch's warm start;
        a guide given by ``first`` is loaded over the one it holds); the starting weights compete
        for ``best.safetensors`` as epoch 0, and their content enters the fingerprint.

    Returns
    -------
    Path
        ``out_dir/best.safetensors``: the best mean Spearman correlation of Q-hat and Q over
        the validation frames (higher is better; early stopping follows it).

    Raises
    ------
    ConfigError
        An unknown translator, an option out of range, or an ``out_dir`` holding a run of
        another configuration.
    DataError
        An empty training or validation set, or a Q map of the wrong shape.
    """
    from qguide.rgb2q.translators import translator_spec

    spec = translator_spec(model_name)
    if len(train_frames) == 0 or len(val_frames) == 0:
        raise DataError("training and validation sets must each hold at least one frame")
    options = rgb2q_options(cfg, power=power, adversarial=adversarial, l1_weight=l1_weight, fm_weight=fm_weight,
                            vgg_weights=vgg_weights, vgg_weight=vgg_weight)
    env = TrainEnv.setup(cfg)
    task = RGB2QTask(spec.name, model_kwargs, train_frames, val_frames, qmaps, cfg, env, out_dir, options,
                     depth_threshold=depth_threshold, discriminator_kwargs=discriminator_kwargs, first=first,
                     init_checkpoint=init_checkpoint)
    return fit(task, cfg, out_dir)


__all__ = ["RGB2QTask", "RGB2Q_OPTIONS", "ReconTask", "loss_for_metric", "q_target_scale", "rgb2q_objective", "rgb2q_options",
           "train_recon", "train_rgb2q"]
