"""Pix2PixHD (Wang et al. 2018) for RGB2Q (paper Step 3): generator, multiscale discriminator,
LSGAN / feature-matching losses and an optional VGG19 perceptual loss.

Generator input: ``rgb`` (N,3,H,W) float 0..255, normalised inside to [-1, 1]; output (N,1,H,W)
in [-1, 1] (tanh) = the scaled target ``Q**power``. H and W must be multiples of
``pad_multiple = 2**(n_downsampling + n_local_enhancers)`` (16 for the paper's global
generator); use :func:`qguide.nets.common.pad_to_multiple` and crop back.

The full-width global generator (ngf 64, 4 downsamplings, 9 blocks) has about 180M parameters;
the ``cpu`` and ``tiny`` presets are narrow and shallow.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from qguide.core.settings import setting
from qguide.core.errors import QGuideError
from qguide.nets.common import TranslatorParams
from qguide.nets.registry import register_model


def _norm(ch: int) -> nn.Module:
    return nn.InstanceNorm2d(ch, affine=False)


class ResnetBlock(nn.Module):
    """Reflect-pad 3x3 conv, IN, ReLU, reflect-pad 3x3 conv, IN; residual."""

    def __init__(self, ch: int):
        super().__init__()
        self.block = nn.Sequential(
            nn.ReflectionPad2d(1), nn.Conv2d(ch, ch, 3), _norm(ch), nn.ReLU(True),
            nn.ReflectionPad2d(1), nn.Conv2d(ch, ch, 3), _norm(ch),
        )

    def forward(self, x):
        return x + self.block(x)


def _global_layers(input_nc: int, output_nc: int, ngf: int, n_downsampling: int, n_blocks: int, final: bool) -> list[nn.Module]:
    layers: list[nn.Module] = [nn.ReflectionPad2d(3), nn.Conv2d(input_nc, ngf, 7), _norm(ngf), nn.ReLU(True)]
    for i in range(n_downsampling):
        m = 2**i
        layers += [nn.Conv2d(ngf * m, ngf * m * 2, 3, stride=2, padding=1), _norm(ngf * m * 2), nn.ReLU(True)]
    m = 2**n_downsampling
    layers += [ResnetBlock(ngf * m) for _ in range(n_blocks)]
    for i in range(n_downsampling):
        m = 2 ** (n_downsampling - i)
        layers += [nn.ConvTranspose2d(ngf * m, ngf * m // 2, 3, stride=2, padding=1, output_padding=1),
                   _norm(ngf * m // 2), nn.ReLU(True)]
    if final:
        layers += [nn.ReflectionPad2d(3), nn.Conv2d(ngf, output_nc, 7), nn.Tanh()]
    return layers


@dataclass(frozen=True)
class Pix2PixHDParams(TranslatorParams):
    """The keywords of :class:`Pix2PixHDGenerator`."""

    ngf: int = setting(64, "channels of the first layer (paper 64)", ge=1, le=4096)
    n_downsampling: int = setting(4, "stride-2 stages of the global generator (paper 4)", ge=0, le=8)
    n_blocks: int = setting(9, "residual blocks of the global generator (paper 9)", ge=0, le=64)
    n_local_enhancers: int = setting(0, "local enhancers (0 or 1)", ge=0, le=1)
    n_blocks_local: int = setting(3, "residual blocks of the local enhancer", ge=0, le=64)


@register_model("pix2pixhd", task="rgb2q", params=Pix2PixHDParams, adversarial=True,
                discriminator="multiscale_discriminator", sizes={
                    "tiny": {"ngf": 4, "n_downsampling": 2, "n_blocks": 1},
                    "cpu": {"ngf": 12, "n_downsampling": 3, "n_blocks": 3},
                    "paper": {"ngf": 64, "n_downsampling": 4, "n_blocks": 9},
                }, doc="Pix2PixHD global generator vs a multiscale PatchGAN (LSGAN + feature matching).")
class Pix2PixHDGenerator(nn.Module):
    """Pix2PixHD global generator with an optional local enhancer.

    Parameters
    ----------
    input_nc, output_nc : int
        3 and 1 for RGB2Q.
    ngf : int
        Width of the finest layer (paper 64 for the global generator; with a local enhancer the
        global part runs at ``ngf * 2``, as in Pix2PixHD).
    n_downsampling, n_blocks : int
        Global generator depth (paper 4 and 9).
    n_local_enhancers : int
        0 (global generator only) or 1 (local enhancer at 2x resolution).
    n_blocks_local : int
        Residual blocks of the local enhancer (paper 3).
    """

    def __init__(self, input_nc: int = 3, output_nc: int = 1, ngf: int = 64, n_downsampling: int = 4, n_blocks: int = 9,
                 n_local_enhancers: int = 0, n_blocks_local: int = 3):
        super().__init__()
        if n_local_enhancers not in (0, 1):
            raise QGuideError(f"n_local_enhancers must be 0 or 1, got {n_local_enhancers}")
        self.n_local_enhancers = int(n_local_enhancers)
        self.pad_multiple = 2 ** (int(n_downsampling) + self.n_local_enhancers)
        if self.n_local_enhancers == 0:
            self.model = nn.Sequential(*_global_layers(input_nc, output_nc, ngf, n_downsampling, n_blocks, True))
        else:
            ngf_g = ngf * 2
            self.model = nn.Sequential(*_global_layers(input_nc, output_nc, ngf_g, n_downsampling, n_blocks, False))
            self.local_down = nn.Sequential(
                nn.ReflectionPad2d(3), nn.Conv2d(input_nc, ngf, 7), _norm(ngf), nn.ReLU(True),
                nn.Conv2d(ngf, ngf * 2, 3, stride=2, padding=1), _norm(ngf * 2), nn.ReLU(True))
            self.local_up = nn.Sequential(
                *[ResnetBlock(ngf * 2) for _ in range(n_blocks_local)],
                nn.ConvTranspose2d(ngf * 2, ngf, 3, stride=2, padding=1, output_padding=1), _norm(ngf), nn.ReLU(True),
                nn.ReflectionPad2d(3), nn.Conv2d(ngf, output_nc, 7), nn.Tanh())

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        x = rgb / 127.5 - 1.0
        if self.n_local_enhancers == 0:
            return self.model(x)
        low = F.avg_pool2d(x, 3, stride=2, padding=1, count_include_pad=False)
        return self.local_up(self.local_down(x) + self.model(low))


class NLayerDiscriminator(nn.Module):
    """PatchGAN: 4x4 convs ndf, 2ndf, 4ndf, 8ndf (capped at 512), LeakyReLU 0.2; returns every layer's output."""

    def __init__(self, input_nc: int, ndf: int = 64, n_layers: int = 3):
        super().__init__()
        kw, pw = 4, 2
        seq = [[nn.Conv2d(input_nc, ndf, kw, 2, pw), nn.LeakyReLU(0.2, True)]]
        nf = ndf
        for _ in range(1, n_layers):
            prev, nf = nf, min(nf * 2, 512)
            seq.append([nn.Conv2d(prev, nf, kw, 2, pw), _norm(nf), nn.LeakyReLU(0.2, True)])
        prev, nf = nf, min(nf * 2, 512)
        seq.append([nn.Conv2d(prev, nf, kw, 1, pw), _norm(nf), nn.LeakyReLU(0.2, True)])
        seq.append([nn.Conv2d(nf, 1, kw, 1, pw)])
        self.layers = nn.ModuleList([nn.Sequential(*s) for s in seq])

    def forward(self, x) -> list[torch.Tensor]:
        feats = []
        for layer in self.layers:
            x = layer(x)
            feats.append(x)
        return feats


@dataclass(frozen=True)
class MultiscaleDiscriminatorParams:
    """The keywords of :class:`MultiscaleDiscriminator`."""

    input_nc: int = setting(4, "input channels (4: RGB and the Q target)", ge=1, le=64)
    ndf: int = setting(64, "channels of the first layer (paper 64)", ge=1, le=4096)
    n_layers: int = setting(3, "stride-2 layers of each PatchGAN (paper 3)", ge=1, le=8)
    num_D: int = setting(2, "PatchGANs, at scales 1, 1/2, 1/4 ... (paper 2)", ge=1, le=8)


@register_model("multiscale_discriminator", task="discriminator", params=MultiscaleDiscriminatorParams, sizes={
    "tiny": {"ndf": 4, "n_layers": 2, "num_D": 2},
    "cpu": {"ndf": 12, "n_layers": 3, "num_D": 2},
    "paper": {"ndf": 64, "n_layers": 3, "num_D": 2},
})
class MultiscaleDiscriminator(nn.Module):
    """``num_D`` PatchGANs at scales 1, 1/2, 1/4 on concatenated (RGB, Q) pairs.

    ``forward(x)`` with x = cat(rgb in [-1,1], q in [-1,1]) returns a list (one per scale) of
    lists of intermediate features; the last entry of each is the patch prediction.
    """

    def __init__(self, input_nc: int = 4, ndf: int = 64, n_layers: int = 3, num_D: int = 2):
        super().__init__()
        self.num_D = int(num_D)
        self.discs = nn.ModuleList([NLayerDiscriminator(input_nc, ndf, n_layers) for _ in range(self.num_D)])

    def forward(self, x) -> list[list[torch.Tensor]]:
        out = []
        for i, d in enumerate(self.discs):
            out.append(d(x))
            if i != self.num_D - 1:
                x = F.avg_pool2d(x, 3, stride=2, padding=1, count_include_pad=False)
        return out


def lsgan_loss(preds: list[list[torch.Tensor]], target_real: bool) -> torch.Tensor:
    """LSGAN loss summed over the discriminator scales (on each scale's last output)."""
    total = 0.0
    for feats in preds:
        p = feats[-1]
        t = torch.ones_like(p) if target_real else torch.zeros_like(p)
        total = total + F.mse_loss(p, t)
    return total


def feature_matching_loss(fake: list[list[torch.Tensor]], real: list[list[torch.Tensor]], n_layers: int) -> torch.Tensor:
    """Pix2PixHD feature matching: L1 between D features of fake and real, weighted 4/(n_layers+1) / num_D."""
    fw = 4.0 / (n_layers + 1)
    dw = 1.0 / len(fake)
    total = 0.0
    for f, r in zip(fake, real):
        for a, b in zip(f[:-1], r[:-1]):
            total = total + dw * fw * F.l1_loss(a, b.detach())
    return total


_VGG19_CFG = [64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M", 512, 512, 512, 512, "M", 512, 512, 512, 512, "M"]


class VGG19Features(nn.Module):
    """VGG19 ``features`` (same layer indices as torchvision's), sliced at relu1_1 .. relu5_1.

    Load ImageNet weights with :meth:`from_file` (a state dict with keys ``features.N.weight``
    or ``N.weight``; ``.safetensors`` or a ``torch.save`` file read with ``weights_only=True``).
    """

    SLICES = (2, 7, 12, 21, 30)
    WEIGHTS = (1.0 / 32, 1.0 / 16, 1.0 / 8, 1.0 / 4, 1.0)

    def __init__(self):
        super().__init__()
        layers: list[nn.Module] = []
        c = 3
        for v in _VGG19_CFG:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(c, v, 3, padding=1), nn.ReLU(inplace=False)]
                c = v
        self.features = nn.Sequential(*layers[:30])
        for p in self.parameters():
            p.requires_grad_(False)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "VGG19Features":
        path = Path(path)
        try:
            if path.suffix == ".safetensors":
                from safetensors.torch import load_file

                sd = load_file(str(path))
            else:
                sd = torch.load(str(path), map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise QGuideError(f"{path}: VGG19 weights not found") from None
        except Exception as exc:
            raise QGuideError(f"{path}: cannot read VGG19 weights ({exc})") from None
        sd = {k[len("features."):] if k.startswith("features.") else k: v for k, v in sd.items()}
        sd = {k: v for k, v in sd.items() if k.split(".")[0].isdigit() and int(k.split(".")[0]) < 30}
        net = cls()
        try:
            net.features.load_state_dict(sd, strict=True)
        except RuntimeError as exc:
            raise QGuideError(f"{path}: not a VGG19 state dict ({str(exc).splitlines()[0]})") from None
        return net.eval()

    def forward(self, x) -> list[torch.Tensor]:
        outs, start = [], 0
        for end in self.SLICES:
            x = self.features[start:end](x)
            outs.append(x)
            start = end
        return outs


def vgg_loss(vgg: VGG19Features, fake: torch.Tensor, real: torch.Tensor) -> torch.Tensor:
    """Pix2PixHD VGG perceptual loss; 1-channel maps are repeated to 3 channels."""
    if fake.shape[1] == 1:
        fake, real = fake.repeat(1, 3, 1, 1), real.repeat(1, 3, 1, 1)
    total = 0.0
    for w, a, b in zip(VGG19Features.WEIGHTS, vgg(fake), vgg(real)):
        total = total + w * F.l1_loss(a, b.detach())
    return total
