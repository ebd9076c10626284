"""Training settings: the one declaration of every training setting, its default and its range.

Torch-free: the command line and ``qguide config`` read these classes without loading the
numerical stack.

* :class:`TrainSettings` - the settings of the shared loop (:mod:`qguide.training.loop`):
  epochs, batch, Adam, plateau learning rate, early stopping, precision, augmentation.
* :class:`ReconSettings` - depth-completion networks P (paper Steps 1 and 5), with the
  pipeline's ``[train.recon]`` defaults.
* :class:`RGB2QTraining` / :class:`RGB2QSettings` - how the RGB2Q translator (paper Step 3) is
  trained (the ``[train.rgb2q]`` recipe, its objective included), and that plus the target's
  ``power`` (:data:`Q_POWER`).
* :class:`FinetuneRecipe` / :class:`BranchRecipe` - the recipes of the networks started from
  other networks' weights (``[train.recon_finetune]``, ``[train.recon_branch]``).
* :class:`TrainConfig` / :class:`RGB2QConfig` - the above plus what a library call needs
  besides: seed, device, progress bars.

Every field is declared with :func:`qguide.core.settings.setting` and checked at construction
(:func:`qguide.core.settings.validate_settings`); a bad value raises :class:`~qguide.core.errors.ConfigError`
naming the field.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from qguide.core.settings import retune, setting, validate_settings
from qguide.core.errors import ConfigError

_BIG = 100_000  # upper bound of epoch and patience counts

#: RGB2Q's targets are ``Q**Q_POWER`` scaled to [-1, 1]: the reference's 0.25 (paper Step 3). A
#: property of the method, not a setting of a run; every RGB2Q checkpoint records the power it
#: was trained with (``extra.q_power``), which inference inverts
Q_POWER = 0.25


@dataclass
class TrainSettings:
    """Settings of the shared training loop (every network).

    These defaults serve a task without settings of its own; :class:`ReconSettings` and
    :class:`RGB2QTraining` start ``epochs``, ``batch_size``, ``lr`` and ``patience`` of their
    networks from other values, the same declarations retuned
    (:func:`qguide.core.settings.retune`: one meaning and range, another default).

    Attributes
    ----------
    epochs : int
        Maximum number of epochs; raising it on a finished run continues that run.
    batch_size : int
        The global batch: under ``torchrun`` each rank takes ``batch_size / W`` of it.
    lr : float or None
        Adam learning rate; None: the task's default (1e-3 for depth completion and L1
        regression, 2e-4 for adversarial RGB2Q).
    lr_factor, lr_patience, min_lr :
        ``ReduceLROnPlateau`` on the validation metric.
    patience : int
        Early stop after this many epochs without improvement of the validation metric.
    amp : bool
        float16 autocast + gradient scaling (CUDA only).
    flip : bool
        Random horizontal flips of every input and target together.
    weight_decay : float
        Adam weight decay (the generator's only, for RGB2Q).
    num_workers : int
        DataLoader workers; inert (no result depends on it).
    tensorboard : bool
        Also write the training and validation curves as TensorBoard event files under the
        training folder's ``tb/`` (when ``torch.utils.tensorboard`` can be imported, which needs
        the ``tensorboard`` package; otherwise nothing is written). Inert: ``log.csv`` holds the
        same curves whatever its value.
    """

    epochs: int = setting(20, "maximum number of training epochs", ge=1, le=_BIG)
    batch_size: int = setting(4, "global batch size (split over the ranks under torchrun)", ge=1, le=4096)
    lr: float | None = setting(None, "Adam learning rate (none: the task's default)", gt=0, le=10)
    lr_factor: float = setting(0.5, "plateau schedule: factor applied to the learning rate", gt=0, lt=1)
    lr_patience: int = setting(2, "plateau schedule: epochs without improvement before the learning rate drops",
                               ge=0, le=_BIG)
    min_lr: float = setting(1e-6, "plateau schedule: lowest learning rate", ge=0, le=10)
    patience: int = setting(6, "early stop after this many epochs without improvement", ge=1, le=_BIG)
    amp: bool = setting(False, "mixed precision: float16 autocast and gradient scaling (CUDA only)")
    flip: bool = setting(True, "random horizontal flips of the training frames")
    weight_decay: float = setting(0.0, "Adam weight decay", ge=0, le=1)
    num_workers: int = setting(0, "DataLoader worker processes", ge=0, le=256, inert=True)
    tensorboard: bool = setting(False, "also log the training curves as TensorBoard event files in <training "
                                "folder>/tb (needs the tensorboard package; without it nothing is written)",
                                inert=True)

    def __post_init__(self):
        validate_settings(self)


@dataclass
class ReconSettings(TrainSettings):
    """Settings of a depth-completion network P (paper Step 1 DepthReconRand, Step 5 the others).

    The defaults are the pipeline's ``[train.recon]`` recipe (:mod:`qguide.core.config`).

    Attributes
    ----------
    aux_weight : float
        Weight of the auxiliary outputs (FusionNet's local, global and guidance maps) in the
        loss; networks without auxiliary outputs ignore it.
    lr_schedule : str
        ``"cosine"``: a linear warm-up over ``warmup_epochs`` then a cosine decay to ``min_lr``
        at ``epochs``, set before every step (:class:`qguide.training.loop.WarmupCosine`);
        ``"plateau"``: ``ReduceLROnPlateau`` on the validation metric (``lr_factor``,
        ``lr_patience``, ``min_lr``). With ``"cosine"`` the curve depends on ``epochs``: raising
        ``epochs`` of a finished run continues it on the stretched curve.
    warmup_epochs : float
        Warm-up of the cosine schedule, in epochs (fractions allowed).
    init_lr_factor : float
        Factor on ``lr`` for a network started from other weights (``init_checkpoint``: the
        DepthReconGrid / SP / Q networks started from DepthReconRand's).
    scale_aug : float
        Largest zoom of the training frames (resize by ``[1, scale_aug]``, crop back to the frame
        size; 1 = off), see :class:`qguide.training.data.Augment`.
    colour_aug : float
        Colour jitter of the training RGB (brightness, contrast, saturation in
        ``[1 - colour_aug, 1 + colour_aug]``; 0 = off).
    micro_batch : int or "auto"
        Frames per forward/backward pass. A batch larger than it is split into micro-batches
        whose gradients are accumulated (each weighted by its share of the batch's valid
        pixels), so the optimizer step is the one of the whole batch (exactly, for a network
        without BatchNorm; BatchNorm then normalises over each micro-batch). 0: the whole batch
        at once. ``"auto"``: the largest micro-batch whose estimated activation memory fits
        the free memory of the device (:func:`qguide.training.memory.auto_micro_batch`).
    """

    epochs: int = retune(TrainSettings, "epochs", 20)
    batch_size: int = retune(TrainSettings, "batch_size", 8)
    lr: float | None = retune(TrainSettings, "lr", 1e-3)
    patience: int = retune(TrainSettings, "patience", 8)
    aux_weight: float = setting(0.1, "weight of the auxiliary outputs (FusionNet) in the loss", ge=0, le=1000)
    lr_schedule: str = setting("cosine", "learning-rate schedule: cosine (warm-up, then cosine decay over the "
                               "epochs) or plateau (halve on a validation plateau)", choices=("cosine", "plateau"))
    warmup_epochs: float = setting(1.0, "cosine schedule: epochs of linear warm-up", ge=0, le=_BIG)
    init_lr_factor: float = setting(1.0, "learning-rate factor of a network started from DepthReconRand's weights",
                                    gt=0, le=10)
    scale_aug: float = setting(1.25, "training augmentation: largest zoom (resize + crop; 1 = off)", ge=1, le=4)
    colour_aug: float = setting(0.2, "training augmentation: colour jitter strength (0 = off)", ge=0, lt=1)
    micro_batch: int | str = setting(0, "frames per forward/backward pass, gradients accumulated over the batch "
                                     "(0 = the whole batch; auto = sized to the device's free memory)",
                                     ge=0, le=4096, choices=("auto",))


@dataclass
class RGB2QTraining(TrainSettings):
    """How the RGB2Q translator (paper Step 3) is trained: the ``[train.rgb2q]`` recipe.

    :class:`RGB2QSettings` adds the target's power (:class:`RGB2QObjective`).

    Attributes
    ----------
    adversarial : bool
        The Pix2PixHD objective (LSGAN + feature matching + optional VGG) for a translator
        registered as adversarial; False: L1 regression. Translators registered without a
        discriminator (``regression``) always train by regression.
    l1_weight : float or None
        Weight of an L1 term; None: 0 with the adversarial objective, 1 without.
    fm_weight, vgg_weight : float
        Weights of discriminator feature matching and of the VGG19 perceptual loss.
    vgg_weights : str
        A local VGG19 state dict for the perceptual loss; ``""``: no perceptual loss.
    discriminator_width, discriminator_layers, discriminator_scales : int
        The multiscale PatchGAN: ``ndf`` (0: ``min(64, ngf)`` of the generator), layers per
        scale, scales.
    scale_aug, colour_aug : float
        Training augmentation beyond flips: a zoom drawn from ``[1, scale_aug]`` with a crop of
        the original size (RGB bilinear, Q and depth nearest) and colour jitter of the RGB input
        (brightness, contrast, saturation in ``[1 - colour_aug, 1 + colour_aug]``); Q does not
        depend on colour, so jitter teaches the translator to ignore it.
    """

    epochs: int = retune(TrainSettings, "epochs", 30)
    batch_size: int = retune(TrainSettings, "batch_size", 4)
    lr: float | None = retune(TrainSettings, "lr", 2e-4)
    patience: int = retune(TrainSettings, "patience", 10)
    adversarial: bool = setting(True, "Pix2PixHD losses where the translator has a discriminator (false: L1 regression)")
    l1_weight: float | None = setting(None, "weight of the L1 term (none: 0 adversarial, 1 regression)", ge=0, le=1000)
    fm_weight: float = setting(10.0, "weight of the discriminator feature-matching loss", ge=0, le=1000)
    vgg_weight: float = setting(10.0, "weight of the VGG19 perceptual loss (with vgg_weights)", ge=0, le=1000)
    vgg_weights: str = setting("", "local VGG19 state dict for the perceptual loss ('' = none)")
    discriminator_width: int = setting(0, "discriminator ndf (0 = min(64, generator ngf))", ge=0, le=1024)
    discriminator_layers: int = setting(3, "PatchGAN layers per discriminator scale", ge=1, le=8)
    discriminator_scales: int = setting(2, "discriminator scales (1, 1/2, 1/4, ...)", ge=1, le=6)
    scale_aug: float = retune(ReconSettings, "scale_aug", 1.0)  # of RGB, Q and depth together
    colour_aug: float = retune(ReconSettings, "colour_aug", 0.0)  # of the RGB input only


@dataclass
class RGB2QObjective:
    """What the RGB2Q translator learns, for a library call (:func:`~qguide.training.train_rgb2q`);
    a pipeline run trains at :data:`Q_POWER`.

    Attributes
    ----------
    power : float
        Targets are ``Q**power`` (:data:`Q_POWER`, the reference's 0.25), scaled to [-1, 1].
    """

    power: float = setting(Q_POWER, "train on Q**power (0.25 in the reference)", gt=0, le=10)


@dataclass
class RGB2QSettings(RGB2QTraining, RGB2QObjective):
    """Settings of the RGB2Q translator (paper Step 3): its training (:class:`RGB2QTraining`, the
    pipeline's ``[train.rgb2q]`` recipe, objective included) and its target's power
    (:class:`RGB2QObjective`, :data:`Q_POWER` in a pipeline run)."""


@dataclass
class RGBD2QTraining(RGB2QTraining):
    """How the two-pass translator ``rgbd2q`` is trained (``[train.rgbd2q]``): RGB2Q's loop and L1
    regression onto the same targets (:mod:`qguide.rgb2q.rgbd2q`; it has no discriminator)."""

    adversarial: bool = retune(RGB2QTraining, "adversarial", False)
    lr: float | None = retune(RGB2QTraining, "lr", 1e-3)
    epochs: int = retune(RGB2QTraining, "epochs", 10)


@dataclass
class FinetuneRecipe(ReconSettings):
    """The recipe of the networks that may start from DepthReconRand's weights (``[train.recon_finetune]``,
    ``[train.recon_importance]``).

    Attributes
    ----------
    from_rand : bool
        Start DepthReconGrid / SP / Q (and the oracle's and Gofer's final network) from
        DepthReconRand's weights; False: from scratch, as the paper trains them.
    """

    from_rand: bool = setting(True, "start from DepthReconRand's weights (false: from scratch, the paper's)")


@dataclass
class BranchRecipe(ReconSettings):
    """The recipe of a further metric branch's networks (``[train.recon_branch]``).

    Attributes
    ----------
    warm_start : bool
        The networks of a further metric branch (``evaluation.metrics``) retrain from the
        closest network there is: DepthReconRand, DepthReconGrid and DepthReconSP from the first
        branch's network of their kind (with this recipe), the importance networks from the
        branch's DepthReconRand (with ``[train.recon_branch_importance]``). False: every branch
        trains its networks like the first (``[train.recon]``, ``[train.recon_finetune]``). The
        translators have switches of their own (:class:`RGB2QBranchRecipe`).
    """

    warm_start: bool = setting(False, "further metric branches retrain from the first branch's networks "
                                      "(false: trained like the first branch's)")


@dataclass
class RGB2QBranchRecipe(RGB2QTraining):
    """The recipe of a further metric branch's RGB2Q (``[train.rgb2q_branch]``), and the switch of
    the branch's translators.

    Attributes
    ----------
    warm_start : bool
        The translators of a further metric branch (``evaluation.metrics``) retrain on the
        branch's own Q maps from the first branch's: RGB2Q with this recipe (what it does not set
        is ``[train.rgb2q]``'s), the two-pass ``rgbd2q`` with ``[train.rgbd2q_branch]`` (the
        branch's own RGB2Q loaded over the guide it carried). False: both train from scratch like
        the first branch's.
    """

    warm_start: bool = setting(False, "a further metric branch's translators (RGB2Q, rgbd2q) retrain from the "
                                      "first branch's (false: from scratch, like the first branch's)")


@dataclass
class RunSettings:
    """What a library training call needs besides the training settings.

    Attributes
    ----------
    seed : int
        Seeds weights, data order, patterns and augmentation.
    device : str
        ``"auto"`` (CUDA if available), ``"cpu"``, ``"cuda"``, ``"cuda:1"`` ...; a run resumes
        on any device.
    progress : bool
        tqdm progress bars with the loss and the validation metric; inert.
    """

    seed: int = setting(0, "seed; every random stream (weights, data order, patterns, augmentation) derives from "
                           "it", ge=0, le=2**63 - 1)
    device: str = setting("auto", "auto (CUDA if available) | cpu | cuda | cuda:N (checked before anything runs)")
    progress: bool = setting(True, "progress bars", inert=True)


@dataclass
class TrainConfig(RunSettings, ReconSettings):
    """A training call's settings: :class:`ReconSettings` + :class:`RunSettings`.

    Accepted by :func:`~qguide.training.train_recon` and, with its RGB2Q options as keyword
    arguments, by :func:`~qguide.training.train_rgb2q`.
    """


@dataclass
class RGB2QConfig(RunSettings, RGB2QSettings):
    """An RGB2Q training call's settings: :class:`RGB2QSettings` + :class:`RunSettings`."""


def run_config(settings: TrainSettings, *, seed: int = 0, device: str = "auto", progress: bool = True):
    """The :class:`TrainConfig` (or :class:`RGB2QConfig`) of ``settings`` plus seed, device and progress.

    Parameters
    ----------
    settings : ReconSettings or RGB2QSettings
        Any instance, subclasses included (a configuration section); fields beyond the
        settings class's own are left out.
    seed, device, progress :
        See :class:`RunSettings`.

    Returns
    -------
    TrainConfig or RGB2QConfig

    Raises
    ------
    ConfigError
        ``settings`` is neither, or a value is out of range.
    """
    for base, cls in ((RGB2QSettings, RGB2QConfig), (ReconSettings, TrainConfig)):
        if isinstance(settings, base):
            values = {f.name: getattr(settings, f.name) for f in dataclasses.fields(base)}
            return cls(**values, seed=seed, device=device, progress=progress)
    raise ConfigError(f"expected ReconSettings or RGB2QSettings, got {type(settings).__name__}")


#: settings left out of a run's training fingerprint besides the inert ones: a run may raise
#: ``epochs`` or ``patience`` to continue, and resumes on any device
RESUMABLE = ("epochs", "patience", "device")


def own_fields(cls, base=TrainSettings) -> tuple[str, ...]:
    """The field names ``cls`` declares beyond those of ``base`` (in declaration order)."""
    inherited = {f.name for f in dataclasses.fields(base)}
    return tuple(f.name for f in dataclasses.fields(cls) if f.name not in inherited)


def loop_fields() -> tuple[str, ...]:
    """The settings of :class:`TrainSettings` and ``seed`` that a run's fingerprint holds."""
    return tuple(f.name for f in dataclasses.fields(TrainSettings)
                 if not f.metadata.get("inert") and f.name not in RESUMABLE) + ("seed",)


__all__ = ["BranchRecipe", "FinetuneRecipe", "RGB2QBranchRecipe", "Q_POWER", "RGB2QConfig", "RGB2QObjective", "RGB2QSettings", "RGB2QTraining", "RGBD2QTraining", "ReconSettings", "RunSettings", "TrainConfig", "TrainSettings", "run_config"]
