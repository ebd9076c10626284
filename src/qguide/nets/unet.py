"""A small RGB-guided U-Net baseline for depth completion.

Input ``[rgb/255 - 0.5, sparse/depth_scale, validity]`` (5 channels); ``levels`` poolings with
``width * 2**i`` channels (two conv-BN-ReLU per level), transposed-conv upsampling with skip
connections, a 1x1 output conv; the output is multiplied by ``depth_scale`` (metres). H and W
must be multiples of ``2**levels`` (:func:`qguide.nets.common.forward_padded` pads any size).
``forward(rgb (N,3,H,W) 0..255, sparse (N,1,H,W) metres, prior=None) -> {"depth": (N,1,H,W)}``.

With ``prior="linear"`` the input holds ``[rgb/255 - 0.5, sparse / m, validity, log(prior / m)]``
(``m``: the frame's mean prior) and the output is ``prior * exp(c * tanh(out))``
(:func:`qguide.nets.common.bounded_relative`, zero-initialised: an untrained U-Net returns the
linear interpolation of the samples exactly).

With ``unshuffle=r`` (> 1) the U-Net runs at 1/r of the frame's size: its input is first folded by
``pixel_unshuffle(r)`` (each r x r block of the frame becomes r*r channels of one cell, so every
sample keeps its own channel and no two are merged) and its output unfolded by
``pixel_shuffle(r)``. A network trained so on camera frames sees the samples at the camera's own
density (the completion side of the resolution rule, :mod:`qguide.sensor.density`) at about the
cost of the plain U-Net on a frame r times smaller; ``pad_multiple`` is ``r * 2**levels``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from qguide.core.settings import setting
from qguide.nets.common import (
    DepthNetParams,
    LinearPrior,
    check_depth_kwargs,
    dense_priors,
    normalise_inputs,
    prior_mode,
)
from qguide.nets.registry import register_model


def _double_conv(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
    )


@dataclass(frozen=True)
class UNetParams(DepthNetParams):
    """The keywords of :class:`UNet`."""

    width: int = setting(16, "channels of the finest level (doubled per level down)", ge=1, le=4096)
    levels: int = setting(3, "poolings (pad_multiple = 2**levels)", ge=0, le=8)
    unshuffle: int = setting(1, "r: run at 1/r of the frame through pixel_unshuffle(r), every sample kept "
                             "in its own channel (1: at the frame's size)", ge=1, le=16)


@register_model("unet", task="depth", check=check_depth_kwargs, params=UNetParams, sizes={
    "tiny": {"width": 4, "levels": 2, "prior": "linear"},
    "cpu": {"width": 24, "levels": 3, "prior": "linear"},
    "paper": {"width": 32, "levels": 4},
})
class UNet(nn.Module):
    """RGB-guided U-Net: ``width`` base channels, ``levels`` downsamplings, ``depth_scale`` metres -> 1.

    ``prior``: ``"none"`` (depth from scratch), ``"pyramid"`` (additive correction of the
    in-network pyramid fill, the former ``True``) or ``"linear"`` (bounded relative correction
    of the host-computed linear interpolation, at most a factor ``e**correction_bound``); see
    :mod:`qguide.nets.common`.
    """

    def __init__(self, width: int = 16, levels: int = 3, depth_scale: float = 100.0, prior: str | bool = "none",
                 correction_bound: float = 1.0, unshuffle: int = 1):
        super().__init__()
        self.depth_scale = float(depth_scale)
        self.prior = prior_mode(prior)
        self.levels = int(levels)
        self.unshuffle = r = int(unshuffle)
        self.pad_multiple = r * 2 ** self.levels
        chans = [width * 2**i for i in range(levels + 1)]
        self.linear = LinearPrior(self.depth_scale, correction_bound) if self.prior == "linear" else None
        self.inc = _double_conv({"none": 5, "pyramid": 7, "linear": 6}[self.prior] * r * r, chans[0])
        self.down = nn.ModuleList([_double_conv(chans[i], chans[i + 1]) for i in range(levels)])
        self.pool = nn.MaxPool2d(2)
        self.up = nn.ModuleList([nn.ConvTranspose2d(chans[i + 1], chans[i], 2, stride=2) for i in reversed(range(levels))])
        self.dec = nn.ModuleList([_double_conv(2 * chans[i], chans[i]) for i in reversed(range(levels))])
        self.out = nn.Conv2d(chans[0], r * r, 1)
        if self.prior != "none":  # start exactly at the prior
            nn.init.zeros_(self.out.weight)
            nn.init.zeros_(self.out.bias)

    def forward(self, rgb: torch.Tensor, sparse: torch.Tensor, prior: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        rgb_n, s, valid = normalise_inputs(rgb, sparse, self.depth_scale)
        if self.prior == "linear":
            prior, m = self.linear.resolve(sparse, prior)
            x = torch.cat([rgb_n, sparse / m, valid, self.linear.log_ratio(prior, m)], 1)
        else:
            pa, p = dense_priors(s, valid) if self.prior == "pyramid" else (None, None)
            x = torch.cat([rgb_n, s, valid] + ([pa, p] if self.prior == "pyramid" else []), 1)
        x = self.inc(self.fold(x))
        skips = [x]
        for down in self.down:
            x = down(self.pool(x))
            skips.append(x)
        skips.pop()
        for up, dec in zip(self.up, self.dec):
            x = dec(torch.cat([up(x), skips.pop()], 1))
        x = self.out(x)
        if self.unshuffle > 1:
            x = F.pixel_shuffle(x, self.unshuffle)
        if self.prior == "linear":
            return {"depth": self.linear.relative(prior, x)}
        out = x + p if self.prior == "pyramid" else x
        return {"depth": out * self.depth_scale}

    def fold(self, x: torch.Tensor) -> torch.Tensor:
        """The input as the first convolution sees it: (N, C, H, W) as it is, or with ``unshuffle=r``
        (N, C*r*r, H/r, W/r), each r x r block of pixels in the channels of one cell
        (``pixel_unshuffle``'s order: channel ``c * r * r + i * r + j`` holds pixel (i, j) of the
        block). A channels-last input is folded by one copy in that layout (about 2x faster on CPU
        than ``pixel_unshuffle``, equal values)."""
        r = self.unshuffle
        if r == 1:
            return x
        if not x.is_contiguous(memory_format=torch.channels_last):
            return F.pixel_unshuffle(x, r)
        n, c, h, w = x.shape
        y = x.permute(0, 2, 3, 1).reshape(n, h // r, r, w // r, r, c).permute(0, 1, 3, 5, 2, 4)
        return y.reshape(n, h // r, w // r, c * r * r).permute(0, 3, 1, 2)
