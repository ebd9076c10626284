"""A plain U-Net image translator for RGB2Q by regression (the ``regression`` translator).

Input ``rgb`` (N,3,H,W) float 0..255, normalised inside to [-1, 1]; output (N,1,H,W) in
[-1, 1] (tanh), the scaled target ``Q**power`` of :mod:`qguide.rgb2q.model`. ``levels``
stride-2 stages down and bilinear 2x stages up with skip connections; H and W must be
multiples of ``pad_multiple = 2**levels`` (training and :class:`qguide.rgb2q.RGB2QPredictor`
reflect-pad to it).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from qguide.core.settings import setting
from qguide.core.errors import ConfigError
from qguide.nets.common import TranslatorParams
from qguide.nets.registry import register_model

#: size -> constructor kwargs
PRESETS = {
    "tiny": {"width": 4, "levels": 2},
    "cpu": {"width": 12, "levels": 3},
    "paper": {"width": 32, "levels": 4},
}


@dataclass(frozen=True)
class PlainTranslatorParams(TranslatorParams):
    """The keywords of :class:`PlainTranslator`."""

    width: int = setting(32, "channels of the finest level (doubled per level down, capped at 512)", ge=1, le=4096)
    levels: int = setting(4, "stride-2 stages (pad_multiple = 2**levels)", ge=1, le=6)


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(True),
                         nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(True))


@register_model("regression", task="rgb2q", params=PlainTranslatorParams, sizes=PRESETS,
                doc="Plain U-Net translator trained by L1 regression (no discriminator).")
class PlainTranslator(nn.Module):
    """U-Net RGB -> target translator.

    Parameters
    ----------
    input_nc, output_nc : int
        3 and 1 for RGB2Q.
    width : int
        Channels of the finest level (doubled per level down, capped at 512).
    levels : int
        Stride-2 stages (1 to 6).
    """

    def __init__(self, input_nc: int = 3, output_nc: int = 1, width: int = 32, levels: int = 4):
        super().__init__()
        if not 1 <= int(levels) <= 6 or int(width) < 1:
            raise ConfigError(f"PlainTranslator needs 1 <= levels <= 6 and width >= 1, got levels={levels}, width={width}")
        chans = [min(int(width) * 2**k, 512) for k in range(int(levels) + 1)]
        self.pad_multiple = 2 ** int(levels)
        self.inc = _block(input_nc, chans[0])
        self.down = nn.ModuleList([_block(chans[k], chans[k + 1], 2) for k in range(int(levels))])
        self.up = nn.ModuleList([_block(chans[k + 1] + chans[k], chans[k]) for k in reversed(range(int(levels)))])
        self.head = nn.Conv2d(chans[0], output_nc, 1)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.raw(rgb / 127.5 - 1.0))

    def raw(self, x: torch.Tensor) -> torch.Tensor:
        """The U-Net on an input already normalised (about [-1, 1]), before the final tanh."""
        x = self.inc(x)
        skips = [x]
        for d in self.down:
            x = d(x)
            skips.append(x)
        skips.pop()
        for u in self.up:
            s = skips.pop()
            x = u(torch.cat([F.interpolate(x, size=s.shape[-2:], mode="bilinear", align_corners=False), s], 1))
        return self.head(x)


__all__ = ["PRESETS", "PlainTranslator"]
