"""The learned two-pass translator ``rgbd2q``: Q-hat from the RGB image and a first pass.

The two-pass kinds (:mod:`qguide.patterns.twopass`) measure a first pass, the coarse grid share
of Step 4, before placing the rest. ``twopass_rule`` places the rest on the depth edges of the
first pass (:func:`~qguide.patterns.twopass.depth_edge_importance`, map ``r``); ``twopass``
places it on this translator's map, which **contains the rule**:

* input (:func:`rgbd2q_inputs`, 6 channels): the RGB image (0..255); the first pass's
  interpolated log depth minus the median log depth of its returns (a room's scale does not
  matter; 0 everywhere when nothing returned); the mask of its returns; and the rule's map in
  RGB2Q's target space, ``u = (r / max r) ** power`` (normalised per frame, in [0, 1]);
* output: a bounded correction of the rule in that target space,
  ``t = 2 clip(u + bound tanh(z), 0, 1) - 1`` (``z`` a U-Net's output, :class:`RGBD2Q`), trained
  by L1 onto the same targets as RGB2Q (paper Step 3: ``Q**power`` scaled to [-1, 1], same P,
  same M), so it learns where the rule is wrong (sky, distant facades) and keeps it elsewhere;
* the last layer starts at zero, so an untrained translator's correction is exactly 0 and its
  map (:meth:`RGBD2QPredictor.predict_map`, ``r * ((u + c) / u) ** (1 / power)``) is the
  rule's map bit for bit: ``twopass`` then places exactly ``twopass_rule``'s pattern.

**Guided by RGB2Q** (``guide``, what the pipeline trains): the run's trained RGB-only translator
rides inside the network, frozen, and its map ``g`` (the same target space) is one more feature
and a second, gated base: the correction is ``a (g - u) + bound tanh(z)`` with the gate
``a = clip(z_a, 0, 1)`` per pixel, so the translator can take RGB2Q's map where RGB knows better
(sky, distant facades of a street) and the rule where the depth does (a room it never saw). Both
heads start at zero, so ``a = 0`` and a guided translator also starts at the rule exactly. The
guide's weights are part of the checkpoint (one self-contained network, one ONNX graph).

**Kept only where it helps.** The correction is fitted to the Q maps of the rooms a run trains on;
the rule holds in rooms it never saw. So the run's ``sigma_rgbd2q`` stage compares the learned map
with the rule's on its validation frames, frame for frame
(:func:`qguide.patterns.twopass.learned_map_check`), and ``twopass`` keeps the rule's map where the
learned one is not shown to be better (the shipped ``indoor`` model; the demo keeps its learned map).

Why a correction and not the rule as one more input: a network that merely sees ``u`` starts
from noise and must relearn the rule from the few rooms it is trained on (the issue's check:
behind the rule away from home); a bounded correction starts at the rule and can move only
``bound`` away from it in the target space.

References
----------
Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022, Step 3 (the translator and
its target) and Step 4 (the coarse grid, here the first pass).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from qguide.core.errors import ConfigError
from qguide.core.settings import setting
from qguide.nets.registry import register_model
from qguide.rgb2q.model import RGB2QPredictor
from qguide.rgb2q.plain import PlainTranslator
from qguide.training.recipes import Q_POWER

#: channels of the translator's input (RGB, normalised log depth, return mask, rule map)
INPUT_CHANNELS = 6

#: size -> constructor kwargs (the backbone of the ``regression`` translator)
PRESETS = {
    "tiny": {"width": 4, "levels": 2},
    "cpu": {"width": 12, "levels": 3},
    "paper": {"width": 32, "levels": 4},
}


def rgbd2q_inputs(rgb: np.ndarray, first_sparse: np.ndarray, power: float = Q_POWER):
    """The translator's input for one frame and the rule's map it corrects.

    Parameters
    ----------
    rgb : ndarray (H, W, 3) uint8
    first_sparse : ndarray (H, W)
        Metres at the first-pass pixels that returned, 0 elsewhere (``sparse_from_mask``).
    power : float
        RGB2Q's target power (:data:`~qguide.training.recipes.Q_POWER`).

    Returns
    -------
    x : ndarray (H, W, 6) float32
        RGB (0..255), log depth minus the median log depth of the returns (0 without a return),
        the returns' mask (0/1), ``u = (r / max r) ** power``.
    r : ndarray (H, W) float64
        The rule's map, :func:`~qguide.patterns.twopass.depth_edge_importance` with no blur
        (the sigma stage chooses the blur, as for ``twopass_rule``).
    """
    from qguide.patterns.twopass import depth_edge_importance, first_pass_depth

    rgb = np.asarray(rgb)
    sp = np.nan_to_num(np.asarray(first_sparse, dtype=np.float64), nan=0.0)
    if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.shape[:2] != sp.shape:
        raise ConfigError(f"rgbd2q: the RGB image {rgb.shape} and the first pass {sp.shape} do not match")
    logd = first_pass_depth(sp)  # interpolated once: the rule's map and the depth channel share it
    r = depth_edge_importance(sp, blur=0.0, logd=logd)
    u = (r / float(r.max())) ** float(power)
    if logd is None:
        logd = np.zeros(sp.shape)
    else:
        logd = logd - float(np.median(np.log(sp[sp > 0])))
    x = np.concatenate([rgb.astype(np.float32), logd[..., None].astype(np.float32),
                        (sp > 0)[..., None].astype(np.float32), u[..., None].astype(np.float32)], axis=-1)
    return x, r


@dataclass(frozen=True)
class RGBD2QParams:
    """The keywords of :class:`RGBD2Q`."""

    width: int = setting(32, "channels of the finest level of the U-Net (doubled per level down)", ge=1, le=4096)
    levels: int = setting(4, "stride-2 stages (pad_multiple = 2**levels)", ge=1, le=6)
    bound: float = setting(0.5, "largest correction of the rule's map in the target space [0, 1]", gt=0, le=1)
    guide: str = setting("none", "an RGB-only translator (a registered name) riding inside, frozen, whose map the "
                         "gate may take instead of the rule's; none: the rule alone")
    guide_size: str = setting("cpu", "the guide's size preset")


@register_model("rgbd2q", task="rgb2q", params=RGBD2QParams, sizes=PRESETS, inputs=("rgb", "first"),
                doc="Two-pass translator: a bounded correction of the depth-edge rule from RGB + a first pass.")
class RGBD2Q(nn.Module):
    """``forward(x (N, 6, H, W)) -> t (N, 1, H, W)`` in [-1, 1]: the rule corrected (module notes).

    Parameters
    ----------
    width, levels : int
        The U-Net backbone (:class:`~qguide.rgb2q.plain.PlainTranslator`, 6 input channels).
    bound : float
        The correction's bound in the target space ``u`` in [0, 1].
    """

    def __init__(self, width: int = 32, levels: int = 4, bound: float = 0.5, guide: str = "none",
                 guide_size: str = "cpu"):
        super().__init__()
        guided = str(guide) != "none"
        self.body = PlainTranslator(INPUT_CHANNELS + guided, 1 + guided, width, levels)
        nn.init.zeros_(self.body.head.weight)  # an untrained translator gives the rule exactly
        nn.init.zeros_(self.body.head.bias)
        self.pad_multiple = self.body.pad_multiple
        self.bound = float(bound)
        self.guide = None
        if guided:
            from qguide.rgb2q.translators import create_translator, translator_spec

            if translator_spec(str(guide)).two_pass:
                raise ConfigError(f"rgbd2q: its guide must be an RGB-only translator, not {guide!r}")
            self.guide = create_translator(str(guide), size=str(guide_size)).requires_grad_(False).eval()
            self.pad_multiple = max(self.pad_multiple, int(self.guide.pad_multiple))  # powers of two: the lcm
            # the guide's target scale over this translator's (set by load_guide; 1: the same maps)
            self.register_buffer("guide_gain", torch.ones(()))

    def train(self, mode: bool = True):
        """As :meth:`torch.nn.Module.train`, the frozen guide always in evaluation mode."""
        super().train(mode)
        if self.guide is not None:
            self.guide.eval()
        return self

    def load_guide(self, model: nn.Module, gain: float = 1.0) -> "RGBD2Q":
        """Copy a trained RGB-only translator's weights into the guide (frozen); ``gain`` = its
        target scale over this translator's (``Q**power / scale`` of one is ``gain`` x the other's)."""
        if self.guide is None:
            raise ConfigError("rgbd2q: this translator was built without a guide (guide='none')")
        self.guide.load_state_dict(model.state_dict())
        self.guide_gain.fill_(float(gain))
        return self

    def guide_map(self, x: torch.Tensor) -> torch.Tensor:
        """The guide's map of the RGB channels in this translator's target space [0, 1] (N, 1, H, W)."""
        with torch.no_grad():
            t = self.guide(x[:, :3])[:, :1].clamp(-1.0, 1.0)
        return ((t + 1.0) * 0.5 * self.guide_gain).clamp(0.0, 1.0)

    def correction(self, x: torch.Tensor, g: torch.Tensor | None = None) -> torch.Tensor:
        """What is added to the rule's ``u`` (N, 1, H, W): ``bound * tanh(z)``, plus
        ``clip(z_a, 0, 1) * (g - u)`` with a guide's map ``g``.

        ``g``: the guide's map of these RGB channels (:meth:`guide_map`), computed already (while
        the sensor measured the first pass, :class:`qguide.sensor.guide_ahead.GuideAhead`); None:
        computed here. Ignored without a guide."""
        feats = [x[:, :3] / 127.5 - 1.0, x[:, 3:4], x[:, 4:6] * 2.0 - 1.0]
        if self.guide is None:
            return self.bound * torch.tanh(self.body.raw(torch.cat(feats, 1)))
        if g is None:
            g = self.guide_map(x)
        elif g.shape != (x.shape[0], 1, *x.shape[-2:]):
            raise ConfigError(f"rgbd2q: a guide map of shape {tuple(g.shape)} for an input of {tuple(x.shape)}")
        z = self.body.raw(torch.cat([*feats, g * 2.0 - 1.0], 1))
        u = x[:, 5:6]
        return z[:, 1:2].clamp(0.0, 1.0) * (g - u) + self.bound * torch.tanh(z[:, :1])

    def forward(self, x: torch.Tensor, output: str = "target", g: torch.Tensor | None = None) -> torch.Tensor:
        """``output="target"``: ``t`` (training, Step 3's L1 target space); ``"correction"``: the
        correction alone (:meth:`correction`, what :meth:`RGBD2QPredictor.predict_map` needs; a
        constant of the ONNX export, :mod:`qguide.sensor.onnx_backend`). ``g``: the guide's map
        computed ahead (:meth:`correction`); the ONNX export never passes it, its graph holds the guide."""
        if output == "correction":
            return self.correction(x, g)
        if output != "target":
            raise ConfigError(f"rgbd2q: output must be 'target' or 'correction', got {output!r}")
        u = x[:, 5:6]
        return 2.0 * (u + self.correction(x, g)).clamp(0.0, 1.0) - 1.0


class RGBD2QPredictor(RGB2QPredictor):
    """A trained (or untrained) ``rgbd2q`` translator: the map of the ``twopass`` kind.

    Loaded by :func:`qguide.rgb2q.load_rgb2q` (or :func:`load_rgbd2q`) from a checkpoint of
    :func:`qguide.training.train_rgb2q`; weights only (safetensors), no pickled code.
    """

    def predict_q(self, rgb: np.ndarray) -> np.ndarray:
        raise ConfigError(f"translator {self.meta.get('model_name', 'rgbd2q')!r} needs a first pass: "
                          "use predict_map(rgb, first_sparse)")

    @property
    def guided(self) -> bool:
        """Whether :meth:`guide_map` gives a map: a guided translator whose network runs in PyTorch."""
        return isinstance(self.model, RGBD2Q) and self.model.guide is not None

    def guide_map(self, rgb: np.ndarray) -> torch.Tensor | None:
        """The guide's map of one frame, the part of :meth:`predict_map` that sees the RGB image alone.

        It does not depend on the first pass, so it can run while the sensor measures it
        (:class:`qguide.sensor.guide_ahead.GuideAhead`) and be given to :meth:`predict_map` as
        ``guide=``; the map is then the same, bit for bit.

        Parameters
        ----------
        rgb : ndarray (H, W, 3) uint8
            The frame :meth:`predict_map` will be given (at the translator's scale).

        Returns
        -------
        torch.Tensor (1, 1, H', W') or None
            The guide's map in the target space on the padded frame (H', W' multiples of the
            network's ``pad_multiple``); None for a translator without a guide, or one whose network
            runs outside PyTorch (onnxruntime: its graph holds the guide).
        """
        from qguide.nets.common import pad_to_multiple

        if not self.guided:
            return None
        model = self.net
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[-1] != 3:
            raise ConfigError(f"rgbd2q: the guide needs one (H, W, 3) RGB image, got shape {rgb.shape}")
        xt = torch.from_numpy(rgb.astype(np.float32)).permute(2, 0, 1)[None].to(self.device)
        with torch.inference_mode():
            xt = pad_to_multiple(xt, int(model.pad_multiple), "reflect").contiguous(memory_format=self.memory_format)
            return model.guide_map(xt)

    def predict_map(self, rgb: np.ndarray, first_sparse: np.ndarray, guide: torch.Tensor | None = None) -> np.ndarray:
        """The second pass's map of one frame: the rule's map ``r`` times the correction's factor.

        Parameters
        ----------
        rgb : ndarray (H, W, 3) uint8
        first_sparse : ndarray (H, W)
            The first pass's returns in metres (0 elsewhere).
        guide : torch.Tensor, optional
            :meth:`guide_map` of ``rgb``, computed already (None: computed here, inside the forward).

        Returns
        -------
        ndarray (H, W) float64
            ``r * (clip(u + c, 0, 1) / u) ** (1 / power)``: finite, >= 0; ``r`` exactly where
            the correction ``c`` is 0 (an untrained translator). Gaussian sampling does not
            depend on a map's scale, so the map keeps the rule's units.
        """
        from qguide.nets.common import pad_to_multiple

        x, r = rgbd2q_inputs(rgb, first_sparse, self.power)
        h, w = r.shape
        xt = torch.from_numpy(x).permute(2, 0, 1)[None].to(self.device)
        with torch.inference_mode():
            kw = {} if guide is None else {"g": guide.to(self.device)}
            xt = pad_to_multiple(xt, int(self.model.pad_multiple), "reflect").contiguous(memory_format=self.memory_format)
            c = self.net(xt, output="correction", **kw)
            c = c[0, 0, :h, :w].float().cpu().numpy()
        u = x[..., 5]  # > 0: the rule's map has a floor (depth_edge_importance)
        factor = (np.clip(u + c, 0.0, 1.0) / u) ** np.float32(1.0 / self.power)
        return r * factor.astype(np.float64)


#: what :func:`qguide.rgb2q.load_rgb2q` returns for an rgbd2q checkpoint
RGBD2Q.predictor = RGBD2QPredictor


def untrained_rgbd2q(size: str = "tiny", power: float = Q_POWER, device="cpu") -> RGBD2QPredictor:
    """An ``rgbd2q`` predictor with fresh weights (its map is the rule's exactly)."""
    from qguide.rgb2q.translators import create_translator

    return RGBD2QPredictor(create_translator("rgbd2q", size=size), power, 1.0, device)


def load_rgbd2q(path, device="auto") -> RGBD2QPredictor:
    """:func:`qguide.rgb2q.load_rgb2q` for a two-pass translator; ConfigError for any other."""
    from qguide.rgb2q.model import load_rgb2q

    pred = load_rgb2q(path, device=device)
    if not isinstance(pred, RGBD2QPredictor):
        raise ConfigError(f"{path}: translator {pred.meta.get('model_name')!r} is not a two-pass translator "
                          f"(an rgbd2q checkpoint is needed)")
    return pred


__all__ = ["INPUT_CHANNELS", "RGBD2Q", "RGBD2QParams", "RGBD2QPredictor", "load_rgbd2q", "rgbd2q_inputs",
           "untrained_rgbd2q"]
