"""PENet (Hu et al., ICRA 2021, "PENet: Towards Precise and Efficient Image Guided Depth
Completion"): a two-branch backbone with confidence fusion and an optional CSPN++-style
refinement head. The paper builds Q maps for PENet as well as for FusionNet.

* **Colour-dominant (CD) branch**: an encoder-decoder on [RGB, sparse depth, validity]. A 5x5
  stem conv (``width`` channels, full resolution), then ``levels`` encoder stages of ResNet
  basic blocks (the first of each stage with stride 2; channels ``width * 2**i``), then
  ``levels`` decoder stages of 5x5 transposed convs (stride 2) whose outputs are added to the
  encoder features of the same scale. A 3x3 output conv gives the colour-dominant dense depth
  and its confidence.
* **Depth-dominant (DD) branch**: the same encoder-decoder on [sparse depth, validity, CD
  depth]. Before each of its encoder stages the CD branch's decoder features of that scale are
  concatenated to its features ("feature fusion" of the paper); at the bottleneck the CD
  encoder's deepest features are added; its decoder adds its own encoder features. Output:
  the depth-dominant dense depth and its confidence.
* **Fusion**: a per-pixel softmax over the two confidences weights the two depths.
* **Refinement** (``refine=True``, the paper's DA-CSPN++ stage, simplified): from the two
  branches' full-resolution decoder features a head predicts 8 neighbour affinities per pixel
  for 3x3 kernels at each dilation of ``refine_dilations`` (the dilated kernels of DA-CSPN++)
  and, for more than one dilation, per-pixel softmax weights that mix the kernels (CSPN++'s
  adaptive kernel selection). ``refine_iters`` propagation steps
  ``d <- a_c * d + sum_i a_i * d(neighbour_i)`` (affinities ``tanh``-squashed and scaled so
  that ``sum |a_i| <= 1``, ``a_c = 1 - sum a_i``, as in CSPN/NLSPN) follow, and after every
  step the sparse measurements are written back: at sampled pixels the refined depth equals
  the measurement exactly.

With ``prior="linear"`` (the CPU sizes) both branches also see the host-computed linear
interpolation of the samples (``forward(rgb, sparse, prior)``) as ``log(prior / m)`` (``m``: the
frame's mean prior; depths are fed as ``sparse / m``, the CD depth as ``log(cd / m)``); both
branch depths are ``prior * exp(c * tanh(out))`` with zero-initialised output layers, equal
confidences and an identity refinement: an untrained PENet returns the interpolation exactly
(it holds the samples already, so writing them back changes nothing).

Left out of the original: the geometric (3D position) encoding of the encoder blocks, which
needs camera intrinsics that the reference layout does not store; the learned confidence of
the sparse input in DA-CSPN++ (the measurements are kept as they are); the multi-resolution
propagation schedule of DA-CSPN++ (here: full resolution, all dilations every step).

Inputs (see :mod:`qguide.nets.common`): ``rgb`` (N,3,H,W) float 0..255, ``sparse`` (N,1,H,W)
metres, H and W multiples of ``pad_multiple = 2**levels``. The network normalises them itself
(``rgb/255 - 0.5``, ``sparse/depth_scale`` and a validity channel). Output: a dict of
(N,1,H,W) tensors in metres: ``depth`` (the prediction: refined if ``refine``, else the
fused backbone output), ``colour`` (CD depth), ``depth_branch`` (DD depth) and, with
``refine``, ``backbone`` (the fused output before refinement). Every auxiliary output is a
depth and can be supervised like one (:attr:`PENet.aux_outputs`).

Size: the original (``width=32, levels=5, n_blocks=2``) has 32-64-128-256-512-1024 channels
at 1 .. 1/32 scale and 131.4M parameters with the refinement head (131.3M without), about the
size of the original (``model_kwargs("penet", "paper")``); the 5x5 transposed convs of the
decoders hold much of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from qguide.core.settings import setting
from qguide.core.errors import ConfigError
from qguide.nets.common import (
    DepthNetParams,
    LinearPrior,
    check_depth_kwargs,
    dense_priors,
    normalise_inputs,
    prior_mode,
)
from qguide.nets.registry import register_model


def _convbnrelu(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _deconvbnrelu(cin: int, cout: int) -> nn.Sequential:
    """5x5 transposed conv, stride 2 (exact 2x upsampling) + BN + ReLU, as in PENet's decoders."""
    return nn.Sequential(nn.ConvTranspose2d(cin, cout, 5, 2, 2, output_padding=1, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class BasicBlock(nn.Module):
    """ResNet basic block: 3x3 conv (stride) - BN - ReLU - 3x3 conv - BN, plus a (1x1 conv + BN)
    shortcut when the shape changes, then ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.shortcut = (nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
                         if stride != 1 or cin != cout else nn.Identity())

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.shortcut(x))


def _stage(cin: int, cout: int, n_blocks: int) -> nn.Sequential:
    """One encoder stage: a stride-2 basic block then ``n_blocks - 1`` stride-1 blocks."""
    return nn.Sequential(BasicBlock(cin, cout, 2), *[BasicBlock(cout, cout, 1) for _ in range(n_blocks - 1)])


def _neighbours(x: torch.Tensor, dilation: int) -> torch.Tensor:
    """The 8 neighbours at ``dilation`` of every pixel of (N,1,H,W) ``x`` -> (N,8,H,W); replicate border."""
    d = int(dilation)
    h, w = x.shape[-2:]
    xp = F.pad(x, (d, d, d, d), mode="replicate")
    views = [xp[..., d + dy: d + dy + h, d + dx: d + dx + w]
             for dy in (-d, 0, d) for dx in (-d, 0, d) if (dy, dx) != (0, 0)]
    return torch.cat(views, 1)


class CSPNRefine(nn.Module):
    """Convolutional spatial propagation with learned 3x3 affinities (CSPN++ / DA-CSPN++ style).

    Parameters
    ----------
    cin : int
        Channels of the guidance features.
    iters : int
        Propagation steps.
    dilations : sequence of int
        Dilations of the 3x3 kernels; several are mixed per pixel with learned softmax weights.
    zero_init : bool
        Zero-initialise the affinity layer: the head then starts as the identity (all
        neighbour affinities 0) and learns from there.
    """

    def __init__(self, cin: int, iters: int = 6, dilations: Sequence[int] = (1, 2), zero_init: bool = False):
        super().__init__()
        self.iters = int(iters)
        self.dilations = tuple(int(d) for d in dilations)
        if self.iters < 0 or not self.dilations or min(self.dilations) < 1:
            raise ValueError(f"refine_iters must be >= 0 and refine_dilations positive, got {iters}, {list(dilations)}")
        nd = len(self.dilations)
        self.guide = _convbnrelu(cin, cin, 3)
        self.affinity = nn.Conv2d(cin, 8 * nd + (nd if nd > 1 else 0), 3, 1, 1, bias=True)
        if zero_init:
            nn.init.zeros_(self.affinity.weight)
            nn.init.zeros_(self.affinity.bias)

    def forward(self, feats: torch.Tensor, depth: torch.Tensor, sparse: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Refine (N,1,H,W) ``depth`` guided by ``feats``; ``sparse`` values at ``valid`` stay fixed."""
        raw = self.affinity(self.guide(feats)).float()
        nd = len(self.dilations)
        affs = []
        for i in range(nd):
            a = torch.tanh(raw[:, 8 * i: 8 * (i + 1)])
            a = a / a.abs().sum(1, keepdim=True).clamp_min(1.0)  # sum |a_i| <= 1
            affs.append((a, 1.0 - a.sum(1, keepdim=True)))
        mix = torch.softmax(raw[:, 8 * nd:], 1) if nd > 1 else None
        d = depth.float()
        sparse, valid = sparse.float(), valid.float()
        d = valid * sparse + (1.0 - valid) * d
        for _ in range(self.iters):
            steps = [ac * d + (a * _neighbours(d, dil)).sum(1, keepdim=True) for (a, ac), dil in zip(affs, self.dilations)]
            d = steps[0] if mix is None else sum(mix[:, i: i + 1] * s for i, s in enumerate(steps))
            d = valid * sparse + (1.0 - valid) * d
        return d.to(depth.dtype)


@dataclass(frozen=True)
class PENetParams(DepthNetParams):
    """The keywords of :class:`PENet`."""

    width: int = setting(32, "channels of the full-resolution stem (original 32)", ge=1, le=4096)
    n_blocks: int = setting(2, "basic blocks per encoder stage (original 2)", ge=1, le=64)
    levels: int = setting(5, "encoder stages, stride-2 each (original 5; pad_multiple = 2**levels)", ge=1, le=8)
    refine: bool = setting(False, "add the CSPN++-style refinement head")
    refine_iters: int = setting(6, "propagation steps of the refinement (DA-CSPN++ 12)", ge=0, le=64)
    refine_dilations: list[int] = setting([1, 2], "dilations of the 3x3 propagation kernels (1 to 8 of them)",
                                          items=(1, 64, None))


def _check_penet(kwargs: dict, where: str) -> None:
    check_depth_kwargs(kwargs, where)
    if len(kwargs.get("refine_dilations", ())) > 8:
        raise ConfigError(f"{where}: refine_dilations must hold 1 to 8 integers, got {len(kwargs['refine_dilations'])}")


@register_model("penet", task="depth", params=PENetParams, check=_check_penet, sizes={
    "tiny": {"width": 4, "n_blocks": 1, "levels": 3, "refine": True, "refine_iters": 2, "prior": "linear"},
    "cpu": {"width": 8, "n_blocks": 1, "levels": 4, "refine": True, "refine_iters": 4, "prior": "linear"},
    "paper": {"width": 32, "n_blocks": 2, "levels": 5, "refine": True, "refine_iters": 12},
})
class PENet(nn.Module):
    """PENet depth completion: colour-dominant + depth-dominant branches, confidence fusion,
    optional CSPN++-style refinement (Hu et al., ICRA 2021).

    Parameters
    ----------
    width : int
        Channels of the full-resolution stem (original 32); stage ``i`` has ``width * 2**i``.
    n_blocks : int
        Basic blocks per encoder stage (original 2: one with stride 2, one without).
    levels : int
        Encoder stages, i.e. stride-2 downsamplings (original 5: down to 1/32, 1024 channels
        for ``width=32``). ``pad_multiple = 2**levels``.
    refine : bool
        Add the spatial-propagation refinement head; ``depth`` is then the refined output,
        which keeps the sparse measurements exactly.
    refine_iters : int
        Propagation steps of the refinement (DA-CSPN++ uses 12).
    refine_dilations : sequence of int
        Dilations of the 3x3 propagation kernels (default 1 and 2), mixed per pixel.
    depth_scale : float
        Metres that map to 1.0 inside the network (default 100).
    prior : {"none", "pyramid", "linear"}
        Not in the original PENet (``"none"``); both priors let the small CPU-size networks
        learn in a few epochs, starting from zero corrections, equal confidences and an
        identity refinement. ``"pyramid"`` (the former ``True``): two dense first guesses
        (:func:`qguide.nets.common.dense_priors`) fed to both branches, both branch depths the
        geometric prior plus a learned correction. ``"linear"``: the host-computed linear
        interpolation, both branch depths a bounded relative correction of it
        (:func:`qguide.nets.common.bounded_relative`).
    correction_bound : float
        ``c`` of the linear prior's correction ``prior * exp(c * tanh(out))``.
    """

    #: auxiliary outputs (depths in metres) that training may supervise like ``depth``
    aux_outputs: tuple[str, ...] = ("colour", "depth_branch")

    def __init__(self, width: int = 32, n_blocks: int = 2, levels: int = 5, refine: bool = False,
                 refine_iters: int = 6, refine_dilations: Sequence[int] = (1, 2), depth_scale: float = 100.0,
                 prior: str | bool = "none", correction_bound: float = 1.0):
        super().__init__()
        if int(width) < 1 or int(n_blocks) < 1 or int(levels) < 1:
            raise ValueError(f"width, n_blocks and levels must be >= 1, got {width}, {n_blocks}, {levels}")
        self.depth_scale = float(depth_scale)
        self.prior = prior_mode(prior)
        self.linear = LinearPrior(self.depth_scale, correction_bound) if self.prior == "linear" else None
        self.refine = bool(refine)
        self.levels = int(levels)
        self.pad_multiple = 2 ** self.levels
        if self.refine:
            self.aux_outputs = ("colour", "depth_branch", "backbone")
        ch = [int(width) * 2 ** i for i in range(self.levels + 1)]
        extra = {"none": 0, "pyramid": 2, "linear": 1}[self.prior]
        # colour-dominant branch
        self.cd_stem = _convbnrelu(5 + extra, ch[0], 5)
        self.cd_enc = nn.ModuleList([_stage(ch[i], ch[i + 1], n_blocks) for i in range(self.levels)])
        self.cd_dec = nn.ModuleList([_deconvbnrelu(ch[i + 1], ch[i]) for i in range(self.levels)])
        self.cd_out = nn.Conv2d(ch[0], 2, 3, 1, 1, bias=True)
        # depth-dominant branch (its encoder stages also see the CD decoder features)
        self.dd_stem = _convbnrelu(3 + extra, ch[0], 5)
        self.dd_enc = nn.ModuleList([_stage(2 * ch[i], ch[i + 1], n_blocks) for i in range(self.levels)])
        self.dd_dec = nn.ModuleList([_deconvbnrelu(ch[i + 1], ch[i]) for i in range(self.levels)])
        self.dd_out = nn.Conv2d(ch[0], 2, 3, 1, 1, bias=True)
        if self.prior != "none":  # start exactly at the prior: zero corrections, equal confidences
            for layer in (self.cd_out, self.dd_out):
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)
        self.refiner = (CSPNRefine(2 * ch[0], refine_iters, refine_dilations, zero_init=self.prior != "none")
                        if self.refine else None)

    def forward(self, rgb: torch.Tensor, sparse: torch.Tensor, prior: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        lin = self.linear
        if lin is not None:  # scale-free inputs; depths in metres throughout
            rgb_n = rgb / 255.0 - 0.5
            valid = (sparse > 0).to(sparse.dtype)
            p, m = lin.resolve(sparse, prior)
            s = sparse / m
            priors = [lin.log_ratio(p, m)]
        else:
            rgb_n, s, valid = normalise_inputs(rgb, sparse, self.depth_scale)
            priors = list(dense_priors(s, valid)) if self.prior == "pyramid" else []
            p = priors[1] if priors else None
        # colour-dominant branch
        enc = [self.cd_stem(torch.cat([rgb_n, s, valid] + priors, 1))]
        for stage in self.cd_enc:
            enc.append(stage(enc[-1]))
        cd_feats = [None] * self.levels  # decoder + encoder features at scales 1 .. 1/2**(levels-1)
        x = enc[-1]
        for i in reversed(range(self.levels)):
            x = self.cd_dec[i](x) + enc[i]
            cd_feats[i] = x
        cd = self.cd_out(x)
        cd_depth, cd_conf = cd[:, 0:1], cd[:, 1:2]
        if lin is not None:
            cd_depth = lin.relative(p, cd_depth)
            cd_in = lin.log_ratio(cd_depth, m)
        else:
            if self.prior == "pyramid":
                cd_depth = cd_depth + p
            cd_in = cd_depth
        # depth-dominant branch
        y = self.dd_stem(torch.cat([s, valid, cd_in] + priors, 1))
        dd_enc = [y]
        for i, stage in enumerate(self.dd_enc):
            y = stage(torch.cat([cd_feats[i], y], 1))
            dd_enc.append(y)
        y = dd_enc[-1] + enc[-1]
        for i in reversed(range(self.levels)):
            y = self.dd_dec[i](y)
            if i > 0:
                y = y + dd_enc[i]
        dd = self.dd_out(y)
        dd_depth, dd_conf = dd[:, 0:1], dd[:, 1:2]
        if lin is not None:
            dd_depth = lin.relative(p, dd_depth)
        elif self.prior == "pyramid":
            dd_depth = dd_depth + p
        w = torch.softmax(torch.cat([cd_conf, dd_conf], 1), dim=1)
        fused = w[:, 0:1] * cd_depth + w[:, 1:2] * dd_depth
        k = 1.0 if lin is not None else self.depth_scale
        out = {"colour": cd_depth * k, "depth_branch": dd_depth * k}
        if self.refiner is not None:
            out["backbone"] = fused * k  # propagation is linear: refine in metres, keep samples exact
            out["depth"] = self.refiner(torch.cat([cd_feats[0], y], 1), out["backbone"], sparse, valid)
        else:
            out["depth"] = fused * k
        return {"depth": out.pop("depth"), **out}
