"""Shared pieces of the networks: input normalisation, padding to a multiple, parameter counts.

Conventions shared by every depth-completion network in :mod:`qguide.nets`:

* ``forward(rgb, sparse)`` takes ``rgb`` as an (N, 3, H, W) float tensor in 0..255 and
  ``sparse`` as an (N, 1, H, W) float tensor in metres (0 = no sample). H and W must be
  multiples of the network's ``pad_multiple``; :func:`forward_padded` pads and crops for any
  size.
* The network normalises its own inputs: ``rgb / 255 - 0.5``; ``sparse / depth_scale`` plus a
  binary validity channel ``sparse > 0``. Depth outputs are multiplied back by
  ``depth_scale`` so they come out in metres.
* ``forward`` returns a dict of (N, 1, H, W) tensors; ``"depth"`` is the prediction.

Dense priors (the ``prior`` keyword of every depth network, :data:`PRIORS`):

* ``"none"`` - the original networks: depth from RGB and the samples alone.
* ``"pyramid"`` - a pyramid hole filling computed inside the network (:func:`dense_priors`),
  corrected by ``exp`` of a learned output (the former ``prior=True``).
* ``"linear"`` - the triangulated linear interpolation of the samples
  (:func:`qguide.predictors.interpolation.linear_interpolate`), computed on the host per
  (frame, pattern) and passed as ``forward(rgb, sparse, prior)`` ((N, 1, H, W) metres, 0 for a
  frame without samples). Every depth output is ``prior * exp(c * tanh(out))``
  (:func:`bounded_relative`) with a zero-initialised last layer: an untrained network returns
  the interpolation exactly, and a trained one can move it by at most a factor ``e**c``. A frame
  without any sample takes a learned constant depth instead.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from qguide.core.settings import setting


def normalise_inputs(rgb: torch.Tensor, sparse: torch.Tensor, depth_scale: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(rgb/255 - 0.5, sparse/depth_scale, validity) for (N,3,H,W) rgb and (N,1,H,W) sparse."""
    rgb_n = rgb / 255.0 - 0.5
    valid = (sparse > 0).to(sparse.dtype)
    return rgb_n, sparse / float(depth_scale), valid


def pad_to_multiple(x: torch.Tensor, multiple: int, mode: str = "replicate") -> torch.Tensor:
    """Pad an (N, C, H, W) tensor at the bottom/right so H and W are multiples of ``multiple``.

    ``mode`` is ``"replicate"`` (images), ``"reflect"`` or ``"zero"`` (sparse depth: padding
    must not invent samples).
    """
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph == 0 and pw == 0:
        return x
    if mode == "zero":
        return F.pad(x, (0, pw, 0, ph), mode="constant", value=0.0)
    if mode == "reflect" and (ph >= h or pw >= w):
        mode = "replicate"
    return F.pad(x, (0, pw, 0, ph), mode=mode)


def forward_padded(model: nn.Module, rgb: torch.Tensor, sparse: torch.Tensor,
                   prior: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Run a depth-completion network on any H x W.

    ``rgb`` (N,3,H,W) float 0..255 is replicate-padded and ``sparse`` (N,1,H,W) metres is
    zero-padded to the model's ``pad_multiple``; every output is cropped back to H x W. A
    network with ``prior = "linear"`` gets ``prior`` (N,1,H,W) metres replicate-padded; when it
    is not given, the interpolation of ``sparse`` is computed here, on the host, before padding
    (:func:`linear_prior_tensor`).
    """
    h, w = rgb.shape[-2:]
    m = int(getattr(model, "pad_multiple", 1))
    args = [pad_to_multiple(rgb, m, "replicate"), pad_to_multiple(sparse, m, "zero")]
    if uses_linear_prior(model):
        if prior is None:
            prior = linear_prior_tensor(sparse)
        args.append(pad_to_multiple(prior.to(sparse.dtype), m, "replicate"))
    out = model(*args)
    return {k: v[..., :h, :w] for k, v in out.items()}


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def convbn(cin: int, cout: int, k: int = 3, stride: int = 1, pad: int = 1, dilation: int = 1) -> nn.Sequential:
    """Conv (no bias) + BatchNorm."""
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, pad, dilation=dilation, bias=False), nn.BatchNorm2d(cout))


def fold_batch_norms(model: nn.Module) -> nn.Module:
    """An inference copy of ``model`` with every ``Conv2d`` followed by a ``BatchNorm2d`` in an
    ``nn.Sequential`` folded into one convolution (the norm's running statistics and affine
    scale moved into the convolution's weight and bias; the norm becomes ``nn.Identity``).

    The copy computes what ``model`` computes in eval mode, up to float rounding (one multiply
    and add fewer per element: ~1e-6 of the outputs' range), in one pass over each activation
    fewer. Its weights are another set (the convolutions gain biases), so it is not for training
    or for checkpoints: those keep ``model``. ``model`` itself is returned when nothing folds
    (no such pair, or a module in training mode).

    Parameters
    ----------
    model : nn.Module

    Returns
    -------
    nn.Module
        A deep copy in eval mode, or ``model``.
    """
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    def pairs(root):
        for seq in root.modules():
            if isinstance(seq, nn.Sequential):
                kids = list(seq._modules.items())
                for (na, a), (nb, b) in zip(kids, kids[1:]):
                    if (type(a) is nn.Conv2d and type(b) is nn.BatchNorm2d and b.track_running_stats
                            and b.running_mean is not None):
                        yield seq, na, nb

    if model.training or next(pairs(model), None) is None:
        return model
    folded = copy.deepcopy(model).eval()
    for seq, na, nb in list(pairs(folded)):
        seq._modules[na] = fuse_conv_bn_eval(seq._modules[na], seq._modules[nb])
        seq._modules[nb] = nn.Identity()
    return folded.requires_grad_(False)


def densify(sparse: torch.Tensor, valid: torch.Tensor, levels: int = 7) -> torch.Tensor:
    """A dense first guess from sparse samples by pyramid hole filling (all on the device).

    The samples' sums and counts are average-pooled ``levels`` times (2x2, ceil mode); from the
    coarsest level down, every cell with samples takes their mean and every empty cell the
    bilinear upsampling of the coarser estimate; cells empty even at the coarsest level take the
    frame's sample mean. Sampled pixels keep their exact value. Used as the ``prior`` input of the
    depth networks, which then predict a correction to it instead of depth from scratch: this
    makes small networks trained briefly on CPU reach a useful accuracy (an addition to the
    paper's FusionNet; ``prior=False`` gives the original).

    Parameters
    ----------
    sparse : Tensor (N, 1, H, W)
        Normalised depth at samples, 0 elsewhere.
    valid : Tensor (N, 1, H, W)
        1 at samples, 0 elsewhere.
    """
    num, den = sparse * valid, valid
    pyr = [(num, den)]
    for _ in range(levels):
        if min(num.shape[-2:]) <= 1:
            break
        num = F.avg_pool2d(num, 2, ceil_mode=True)
        den = F.avg_pool2d(den, 2, ceil_mode=True)
        pyr.append((num, den))
    total = valid.sum(dim=(2, 3), keepdim=True)
    mean = (sparse * valid).sum(dim=(2, 3), keepdim=True) / total.clamp_min(1.0)
    num, den = pyr[-1]
    est = torch.where(den > 0, num / den.clamp_min(1e-12), mean.expand_as(num))
    for num, den in reversed(pyr[:-1]):
        up = F.interpolate(est, size=num.shape[-2:], mode="bilinear", align_corners=False)
        est = torch.where(den > 0, num / den.clamp_min(1e-12), up)
    return est


def dense_priors(s: torch.Tensor, valid: torch.Tensor, empty: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """Two dense first guesses from normalised sparse depth ``s``: the pyramid fill of depth and
    the pyramid fill of log-depth (a geometric mean, which does not smear far depths over near
    objects the way averaging depths does; lower relative error, higher absolute error).

    A frame without any sample (e.g. the first phase of Gofer et al.'s sampler) gets the constant
    ``empty`` (normalised units: 10 m at the default depth scale of 100 m) in both, so a network
    predicting a relative correction of the prior can still predict depth from RGB alone.
    """
    has = valid.sum(dim=(2, 3), keepdim=True) > 0
    arith = torch.where(has, densify(s, valid), torch.full_like(s, empty))
    logs = torch.where(valid > 0, torch.log(s.clamp_min(1e-6)), torch.zeros_like(s))
    geo = torch.where(has, torch.exp(densify(logs, valid)), torch.full_like(s, empty))
    return arith, geo


# ---------------------------------------------------------------- the linear-interpolation prior
#: the dense first guesses a depth network can start from (its ``prior`` keyword)
PRIORS = ("none", "pyramid", "linear")


@dataclass(frozen=True)
class DepthNetParams:
    """The keywords every depth-completion network shares (declared once, :func:`qguide.core.settings.setting`)."""

    depth_scale: float = setting(100.0, "metres that map to 1.0 inside the network", gt=0, le=1e6)
    prior: str | bool = setting("none", "dense first guess: none (the original network), pyramid or linear "
                                "(true / false in checkpoints older than linear: pyramid / none)", choices=PRIORS)
    correction_bound: float = setting(1.0, "c of the linear prior's correction prior * exp(c * tanh(out))",
                                      gt=0, le=20)


@dataclass(frozen=True)
class TranslatorParams:
    """The keywords every RGB2Q translator shares (declared once, :func:`qguide.core.settings.setting`)."""

    input_nc: int = setting(3, "input channels (3: RGB)", ge=1, le=64)
    output_nc: int = setting(1, "output channels (1: the scaled Q target)", ge=1, le=64)


def check_depth_kwargs(kwargs: dict, where: str) -> None:
    """The ``check`` of the depth networks' registrations: ``prior`` true / false (older checkpoints)
    normalised to ``"pyramid"`` / ``"none"`` in the checked kwargs."""
    if isinstance(kwargs.get("prior"), bool):
        kwargs["prior"] = prior_mode(kwargs["prior"])


def prior_mode(prior) -> str:
    """The prior of a network's ``prior`` keyword: one of :data:`PRIORS`; ``True`` / ``False``
    (checkpoints written before the linear prior existed) mean ``"pyramid"`` / ``"none"``."""
    if prior is True:
        return "pyramid"
    if prior is False or prior is None:
        return "none"
    if prior not in PRIORS:
        raise ValueError(f"prior must be one of {', '.join(PRIORS)}, got {prior!r}")
    return str(prior)


def uses_linear_prior(model: nn.Module) -> bool:
    """Whether ``model`` (or the module a DDP wrapper holds) takes the host-computed linear prior."""
    inner = getattr(model, "module", model)
    return getattr(inner, "prior", None) == "linear"


def linear_prior(sparse: np.ndarray) -> np.ndarray:
    """The prior of one (frame, pattern): linear interpolation of the samples (H, W) float32.

    :func:`qguide.predictors.interpolation.linear_interpolate` (triangulated, nearest sample
    outside the convex hull); zeros when the frame has no sample (the network then uses its
    learned constant).
    """
    from qguide.predictors.interpolation import linear_interpolate

    s = np.asarray(sparse, dtype=np.float32)
    if not (s > 0).any():
        return np.zeros(s.shape, dtype=np.float32)
    return linear_interpolate(np.where(s > 0, s, 0).astype(np.float32))


def linear_prior_tensor(sparse: torch.Tensor) -> torch.Tensor:
    """:func:`linear_prior` of every frame of (N, 1, H, W) or (N, H, W) ``sparse``, computed on the
    host and returned float32 in the same shape on ``sparse``'s device."""
    s = sparse.detach().to("cpu", torch.float32).numpy()
    flat = s.reshape((-1,) + s.shape[-2:])
    out = np.stack([linear_prior(f) for f in flat]) if flat.shape[0] else np.zeros(flat.shape, np.float32)
    return torch.from_numpy(out.reshape(s.shape)).to(sparse.device)


def bounded_relative(prior: torch.Tensor, out: torch.Tensor, bound: float) -> torch.Tensor:
    """``prior * exp(bound * tanh(out))``: a relative correction of ``prior`` by a factor in
    ``[e**-bound, e**bound]``, symmetric in log-depth (equally easy near and far). ``out = 0``
    gives ``prior`` exactly (``tanh(0) = 0``, ``exp(0) = 1``), so a zero-initialised last layer
    starts the network at its prior, and the bound keeps a badly trained network from straying
    far from it."""
    return prior * torch.exp(float(bound) * torch.tanh(out.to(prior.dtype)))


class LinearPrior(nn.Module):
    """Inputs and output form of a network built on the linear-interpolation prior.

    Holds the learned log-depth used where a frame has no sample (initialised at
    ``0.1 * depth_scale``, 10 m by default) and the correction bound. :meth:`inputs` makes the
    scale-free input channels: with ``m`` the mean of the prior over the frame,
    ``sparse / m`` (0 without a sample) and ``log(prior / m)``. Scale-free inputs suit a relative
    correction: the same shape of error is corrected the same way at 1 m and at 50 m.
    """

    def __init__(self, depth_scale: float, bound: float):
        super().__init__()
        self.bound = float(bound)
        if not (self.bound > 0 and math.isfinite(self.bound)):
            raise ValueError(f"correction_bound must be a positive number, got {bound!r}")
        self.empty_log_depth = nn.Parameter(torch.tensor(math.log(0.1 * float(depth_scale)), dtype=torch.float32))

    def resolve(self, sparse: torch.Tensor, prior: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(prior, m)``: the prior in metres with the learned constant in frames without samples
        (computed on the host when ``prior`` is None), and the per-frame scale ``m`` (N,1,1,1)."""
        if prior is None:
            prior = linear_prior_tensor(sparse)
        prior = prior.to(sparse.dtype)
        has = (sparse > 0).flatten(1).any(1).view(-1, 1, 1, 1)
        const = torch.exp(self.empty_log_depth).to(prior.dtype).expand_as(prior)
        prior = torch.where(has, prior, const)
        m = prior.mean(dim=(2, 3), keepdim=True).clamp_min(1e-6)
        return prior, m

    @staticmethod
    def log_ratio(depth: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        """``log(depth / m)``, the scale-free form of a depth map fed to a network."""
        return torch.log(depth.clamp_min(1e-6) / m)

    def relative(self, prior: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """:func:`bounded_relative` with this network's bound."""
        return bounded_relative(prior, out, self.bound)
