"""FusionNet (Van Gansbeke et al. 2019, "Sparse and noisy LiDAR completion with RGB guidance and
uncertainty"), the predictor P of the paper.

* **Global branch**: an ERFNet encoder-decoder on [RGB, sparse depth, validity]. Downsampler
  blocks concatenate a strided 3x3 conv with a 2x2 max-pool (then BN + ReLU); the encoder holds
  factorised "non-bottleneck-1d" residual blocks (3x1 / 1x3 convs), the last stage at 1/8 scale
  with dilations 2, 4, 8, 16; the decoder upsamples with transposed convs. Its 3 output
  channels are the guidance map, the global depth and the global confidence.
* **Local branch**: two stacked hourglass modules on [sparse depth, guidance], fed with the
  global decoder's features at 1/2 and 1/4 scale; outputs a local depth and a local confidence.
* **Fusion**: per-pixel softmax over the two confidences weights the two depths.

Inputs (see :mod:`qguide.nets.common`): ``rgb`` (N,3,H,W) float 0..255, ``sparse`` (N,1,H,W)
metres, H and W multiples of 8. The network normalises them itself (``rgb/255 - 0.5``,
``sparse/depth_scale`` and a validity channel). Output: a dict of (N,1,H,W) tensors in metres,
``depth`` (fused), ``local``, ``global`` and ``guidance`` (guidance is supervised like a depth,
as in the reference).

With ``prior="linear"`` (the CPU sizes) both branches also see the linear interpolation of the
samples (computed on the host, passed as ``forward(rgb, sparse, prior)``) as ``log(prior / m)``
(``m``: the frame's mean prior; depths are fed as ``sparse / m``), and every depth output is
``prior * exp(c * tanh(out))`` with zero-initialised output layers and equal confidences: an
untrained FusionNet returns the interpolation exactly (see :mod:`qguide.nets.common`).

Width: ``width`` is the ERFNet base width (16 in the paper: 16/64/128 channels at 1/2, 1/4,
1/8); the hourglasses use ``2 * width`` channels. ``n_enc_blocks`` non-bt-1d blocks at 1/4
(paper 5), ``n_dilated_groups`` groups of 4 dilated blocks at 1/8 (paper 2), ``n_dec_blocks``
per decoder stage (paper 2). The paper size has about 2.5M parameters.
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
    convbn,
    dense_priors,
    normalise_inputs,
    prior_mode,
)
from qguide.nets.registry import register_model


class DownsamplerBlock(nn.Module):
    """ERFNet downsampler: cat(conv3x3 stride 2 -> cout - cin channels, maxpool 2x2) + BN + ReLU."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.pool = cout > cin
        self.conv = nn.Conv2d(cin, cout - cin if self.pool else cout, 3, stride=2, padding=1, bias=True)
        self.bn = nn.BatchNorm2d(cout, eps=1e-3)

    def forward(self, x):
        y = self.conv(x)
        if self.pool:
            y = torch.cat([y, F.max_pool2d(x, 2, 2)], 1)
        return F.relu(self.bn(y))


class NonBottleneck1d(nn.Module):
    """ERFNet factorised residual block: 3x1, 1x3, then dilated 3x1, 1x3; BN, dropout, residual."""

    def __init__(self, ch: int, dropout: float = 0.0, dilation: int = 1):
        super().__init__()
        d = dilation
        self.conv3x1_1 = nn.Conv2d(ch, ch, (3, 1), padding=(1, 0), bias=True)
        self.conv1x3_1 = nn.Conv2d(ch, ch, (1, 3), padding=(0, 1), bias=True)
        self.bn1 = nn.BatchNorm2d(ch, eps=1e-3)
        self.conv3x1_2 = nn.Conv2d(ch, ch, (3, 1), padding=(d, 0), dilation=(d, 1), bias=True)
        self.conv1x3_2 = nn.Conv2d(ch, ch, (1, 3), padding=(0, d), dilation=(1, d), bias=True)
        self.bn2 = nn.BatchNorm2d(ch, eps=1e-3)
        self.dropout = nn.Dropout2d(dropout) if dropout > 0 else nn.Identity()

    def forward(self, x):
        y = F.relu(self.conv3x1_1(x))
        y = F.relu(self.bn1(self.conv1x3_1(y)))
        y = F.relu(self.conv3x1_2(y))
        y = self.dropout(self.bn2(self.conv1x3_2(y)))
        return F.relu(y + x)


class UpsamplerBlock(nn.Module):
    """Transposed 3x3 conv stride 2 + BN + ReLU."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.ConvTranspose2d(cin, cout, 3, stride=2, padding=1, output_padding=1, bias=True)
        self.bn = nn.BatchNorm2d(cout, eps=1e-3)

    def forward(self, x):
        return F.relu(self.bn(self.conv(x)))


class ERFNet(nn.Module):
    """ERFNet encoder-decoder returning (output at full res, features at 1/2, features at 1/4)."""

    def __init__(self, cin: int, cout: int, width: int = 16, n_enc_blocks: int = 5, n_dilated_groups: int = 2,
                 n_dec_blocks: int = 2, dropout: float = 0.0):
        super().__init__()
        w1, w2, w3 = width, 4 * width, 8 * width
        self.initial = DownsamplerBlock(cin, w1)
        layers = [DownsamplerBlock(w1, w2)]
        layers += [NonBottleneck1d(w2, dropout * 0.1, 1) for _ in range(n_enc_blocks)]
        layers.append(DownsamplerBlock(w2, w3))
        for _ in range(n_dilated_groups):
            layers += [NonBottleneck1d(w3, dropout, d) for d in (2, 4, 8, 16)]
        self.encoder = nn.Sequential(*layers)
        self.up1 = UpsamplerBlock(w3, w2)
        self.dec1 = nn.Sequential(*[NonBottleneck1d(w2, 0.0, 1) for _ in range(n_dec_blocks)])
        self.up2 = UpsamplerBlock(w2, 2 * width)
        self.dec2 = nn.Sequential(*[NonBottleneck1d(2 * width, 0.0, 1) for _ in range(n_dec_blocks)])
        self.output_conv = nn.ConvTranspose2d(2 * width, cout, 2, stride=2, padding=0, output_padding=0, bias=True)

    def forward(self, x):
        x = self.encoder(self.initial(x))
        em2 = self.dec1(self.up1(x))  # 1/4, 4w channels
        em1 = self.dec2(self.up2(em2))  # 1/2, 2w channels
        return self.output_conv(em1), em1, em2


class Hourglass1(nn.Module):
    """First hourglass of the local branch; concatenates the global decoder features."""

    def __init__(self, ch: int):
        super().__init__()
        self.conv1 = nn.Sequential(convbn(ch, ch, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv2 = convbn(ch, ch, 3, 1, 1)
        self.conv3 = nn.Sequential(convbn(2 * ch, 2 * ch, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv4 = convbn(2 * ch, 2 * ch, 3, 1, 1)
        self.conv5 = nn.Sequential(nn.ConvTranspose2d(4 * ch, 2 * ch, 3, 2, 1, output_padding=1, bias=False),
                                   nn.BatchNorm2d(2 * ch), nn.ReLU(inplace=True))
        self.conv6 = nn.Sequential(nn.ConvTranspose2d(2 * ch, ch, 3, 2, 1, output_padding=1, bias=False), nn.BatchNorm2d(ch))

    def forward(self, x, em1, em2):
        x = F.relu(self.conv2(self.conv1(x)))
        x = torch.cat([x, em1], 1)  # 2ch at 1/2
        xp = F.relu(self.conv4(self.conv3(x)))
        xp = torch.cat([xp, em2], 1)  # 4ch at 1/4
        return self.conv6(self.conv5(xp)), x, xp


class Hourglass2(nn.Module):
    """Second hourglass; adds the first hourglass's features."""

    def __init__(self, ch: int):
        super().__init__()
        self.conv1 = nn.Sequential(convbn(ch, 2 * ch, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv2 = convbn(2 * ch, 2 * ch, 3, 1, 1)
        self.conv3 = nn.Sequential(convbn(2 * ch, 2 * ch, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv4 = convbn(2 * ch, 4 * ch, 3, 1, 1)
        self.conv5 = nn.Sequential(nn.ConvTranspose2d(4 * ch, 2 * ch, 3, 2, 1, output_padding=1, bias=False),
                                   nn.BatchNorm2d(2 * ch), nn.ReLU(inplace=True))
        self.conv6 = nn.Sequential(nn.ConvTranspose2d(2 * ch, ch, 3, 2, 1, output_padding=1, bias=False), nn.BatchNorm2d(ch))

    def forward(self, x, em1, em2):
        x = F.relu(self.conv2(self.conv1(x)) + em1)
        xp = F.relu(self.conv4(self.conv3(x)) + em2)
        return self.conv6(self.conv5(xp))


def _relative(prior: torch.Tensor, correction: torch.Tensor) -> torch.Tensor:
    """``prior * exp(correction)``: a relative correction of the dense prior, equally easy to learn
    near the camera and far away (measured on 160x96 synthetic frames, 30 epochs: RMSE 4.35 m /
    REL 0.112 against 4.44 m / 0.116 for an additive correction; linear interpolation 5.50 / 0.113)."""
    return prior * torch.exp(correction.clamp(-5.0, 5.0))


@dataclass(frozen=True)
class FusionNetParams(DepthNetParams):
    """The keywords of :class:`FusionNet`."""

    width: int = setting(16, "ERFNet base width (paper 16); the hourglasses have 2 * width channels", ge=1, le=4096)
    n_enc_blocks: int = setting(5, "ERFNet encoder blocks (paper 5)", ge=0, le=64)
    n_dilated_groups: int = setting(2, "ERFNet groups of dilated blocks (paper 2)", ge=0, le=64)
    n_dec_blocks: int = setting(2, "ERFNet decoder blocks per stage (paper 2)", ge=0, le=64)
    dropout: float = setting(0.0, "dropout of the dilated blocks (ERFNet 0.3)", ge=0, lt=1)


@register_model("fusionnet", task="depth", check=check_depth_kwargs, params=FusionNetParams, sizes={
    "tiny": {"width": 4, "n_enc_blocks": 1, "n_dilated_groups": 1, "n_dec_blocks": 1, "prior": "linear"},
    "cpu": {"width": 8, "n_enc_blocks": 2, "n_dilated_groups": 1, "n_dec_blocks": 1, "prior": "linear"},
    "paper": {"width": 16, "n_enc_blocks": 5, "n_dilated_groups": 2, "n_dec_blocks": 2, "dropout": 0.3},
})
class FusionNet(nn.Module):
    """FusionNet depth completion (global ERFNet + local stacked hourglasses + confidence fusion).

    Parameters
    ----------
    width : int
        ERFNet base width (paper 16); hourglass channels are ``2 * width``.
    n_enc_blocks, n_dilated_groups, n_dec_blocks : int
        Depth of the ERFNet (paper 5, 2, 2).
    dropout : float
        Dropout of the dilated blocks (ERFNet uses 0.3; 0 disables it).
    depth_scale : float
        Metres that map to 1.0 inside the network (default 100).
    prior : {"none", "pyramid", "linear"}
        Not in the original FusionNet (``"none"``); both priors let the small CPU-size networks
        learn in a few epochs. ``"pyramid"`` (the former ``True``): two dense first guesses
        (:func:`qguide.nets.common.dense_priors`) fed to both branches, every depth output the
        geometric prior times ``exp`` of a learned correction. ``"linear"``: the host-computed
        linear interpolation of the samples, every depth output a bounded relative correction of
        it (:func:`qguide.nets.common.bounded_relative`).
    correction_bound : float
        ``c`` of the linear prior's correction ``prior * exp(c * tanh(out))``.
    """

    pad_multiple = 8

    def __init__(self, width: int = 16, n_enc_blocks: int = 5, n_dilated_groups: int = 2, n_dec_blocks: int = 2,
                 dropout: float = 0.0, depth_scale: float = 100.0, prior: str | bool = "none",
                 correction_bound: float = 1.0):
        super().__init__()
        self.depth_scale = float(depth_scale)
        self.prior = prior_mode(prior)
        self.linear = LinearPrior(self.depth_scale, correction_bound) if self.prior == "linear" else None
        extra = {"none": 0, "pyramid": 2, "linear": 1}[self.prior]
        self.global_net = ERFNet(5 + extra, 3, width, n_enc_blocks, n_dilated_groups, n_dec_blocks, dropout)
        ch = 2 * width
        self.local_in = nn.Sequential(convbn(2 + extra, ch, 3, 1, 1), nn.ReLU(inplace=True))
        self.hourglass1 = Hourglass1(ch)
        self.hourglass2 = Hourglass2(ch)
        self.fuse = nn.Sequential(convbn(ch, ch, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(ch, 2, 3, 1, 1, bias=True))
        if self.prior != "none":  # start exactly at the prior: zero corrections, equal confidences
            for layer in (self.global_net.output_conv, self.fuse[-1]):
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)

    def forward(self, rgb: torch.Tensor, sparse: torch.Tensor, prior: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        if self.prior == "linear":
            return self._forward_linear(rgb, sparse, prior)
        rgb_n, s, valid = normalise_inputs(rgb, sparse, self.depth_scale)
        if self.prior == "pyramid":
            pa, p = dense_priors(s, valid)
            g, em1, em2 = self.global_net(torch.cat([rgb_n, s, valid, pa, p], 1))
        else:
            g, em1, em2 = self.global_net(torch.cat([rgb_n, s, valid], 1))
        guidance, global_depth, global_conf = g[:, 0:1], g[:, 1:2], g[:, 2:3]
        if self.prior == "pyramid":
            guidance, global_depth = _relative(p, guidance), _relative(p, global_depth)
            x = self.local_in(torch.cat([s, guidance, pa, p], 1))
        else:
            x = self.local_in(torch.cat([s, guidance], 1))
        out1, f1, f2 = self.hourglass1(x, em1, em2)
        out1 = out1 + x
        out2 = self.hourglass2(out1, f1, f2) + x
        local = self.fuse(out2)
        local_depth, local_conf = local[:, 0:1], local[:, 1:2]
        if self.prior == "pyramid":
            local_depth = _relative(p, local_depth)
        w = torch.softmax(torch.cat([local_conf, global_conf], 1), dim=1)
        fused = w[:, 0:1] * local_depth + w[:, 1:2] * global_depth
        k = self.depth_scale
        return {"depth": fused * k, "local": local_depth * k, "global": global_depth * k, "guidance": guidance * k}

    def _forward_linear(self, rgb: torch.Tensor, sparse: torch.Tensor, prior: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """FusionNet on the linear prior: outputs in metres, each a bounded relative correction of it."""
        lin = self.linear
        rgb_n = rgb / 255.0 - 0.5
        valid = (sparse > 0).to(sparse.dtype)
        prior, m = lin.resolve(sparse, prior)
        s, lp = sparse / m, lin.log_ratio(prior, m)
        g, em1, em2 = self.global_net(torch.cat([rgb_n, s, valid, lp], 1))
        guidance, global_depth = lin.relative(prior, g[:, 0:1]), lin.relative(prior, g[:, 1:2])
        global_conf = g[:, 2:3]
        x = self.local_in(torch.cat([s, lin.log_ratio(guidance, m), lp], 1))
        out1, f1, f2 = self.hourglass1(x, em1, em2)
        out1 = out1 + x
        out2 = self.hourglass2(out1, f1, f2) + x
        local = self.fuse(out2)
        local_depth, local_conf = lin.relative(prior, local[:, 0:1]), local[:, 1:2]
        w = torch.softmax(torch.cat([local_conf, global_conf], 1), dim=1)
        fused = w[:, 0:1] * local_depth + w[:, 1:2] * global_depth
        return {"depth": fused, "local": local_depth, "global": global_depth, "guidance": guidance}
