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
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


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


def forward_padded(model: nn.Module, rgb: torch.Tensor, sparse: torch.Tensor) -> dict[str, torch.Tensor]:
    """Run a depth-completion network on any H x W.

    ``rgb`` (N,3,H,W) float 0..255 is replicate-padded and ``sparse`` (N,1,H,W) metres is
    zero-padded to the model's ``pad_multiple``; every output is cropped back to H x W.
    """
    h, w = rgb.shape[-2:]
    m = int(getattr(model, "pad_multiple", 1))
    out = model(pad_to_multiple(rgb, m, "replicate"), pad_to_multiple(sparse, m, "zero"))
    return {k: v[..., :h, :w] for k, v in out.items()}


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def convbn(cin: int, cout: int, k: int = 3, stride: int = 1, pad: int = 1, dilation: int = 1) -> nn.Sequential:
    """Conv (no bias) + BatchNorm."""
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, pad, dilation=dilation, bias=False), nn.BatchNorm2d(cout))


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
