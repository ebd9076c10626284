"""RGB2Q inference: Q-hat from RGB alone with a trained translator (paper Step 3).

Target scaling (stored in the checkpoint sidecar under ``extra.q_power`` / ``extra.q_scale``):
``t = clip(Q**power / scale, 0, 1) * 2 - 1`` in [-1, 1]; inference undoes it:
``Q-hat = (clip((out + 1) / 2, 0) * scale) ** (1 / power)``.

An ensemble (``rgb2q.ensemble = K``: K translators trained with different seeds) is stored as one
checkpoint (:func:`save_ensemble`) holding an :class:`EnsembleTranslator`, whose output is the mean
of its members' Q-hat in the target space of its first member; :func:`load_rgb2q` loads either.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from qguide.core.checkpoint import load_weights, read_checkpoint_meta, resolve_device
from qguide.core.errors import ConfigError, QGuideError
from qguide.nets.common import fold_batch_norms, pad_to_multiple


def q_to_target(q, power: float, scale: float):
    """Q (NumPy or torch) -> network target in [-1, 1]."""
    if isinstance(q, torch.Tensor):
        t = q.clamp_min(0) ** power / scale
        return t.clamp(0, 1) * 2 - 1
    t = np.maximum(np.asarray(q, dtype=np.float32), 0) ** power / scale
    return (np.clip(t, 0, 1) * 2 - 1).astype(np.float32)


def target_to_q(t, power: float, scale: float):
    """Network output in [-1, 1] (NumPy or torch) -> Q-hat in Q's units, >= 0."""
    if isinstance(t, torch.Tensor):
        return (((t + 1) * 0.5).clamp_min(0) * scale) ** (1.0 / power)
    return ((np.maximum((np.asarray(t) + 1) * 0.5, 0) * scale) ** (1.0 / power)).astype(np.float32)


class RGB2QPredictor:
    """Q-hat from RGB with a trained generator.

    Attributes
    ----------
    model : nn.Module
    power, scale : float
        Target scaling of training.
    device : torch.device
    batch_size : int
    meta : dict
        The checkpoint sidecar.
    memory_format : torch.memory_format
        The layout :attr:`net` runs in: channels-last (NHWC) unless ``channels_last=False``. Its
        maps are the NCHW network's up to float rounding (convolutions sum in another order:
        ~3e-6 of the largest value); on CPU (oneDNN) the shipped ``indoor`` translator's forward
        at 160x128, batch 1, 2 threads, takes 9 ms against 16 ms contiguous
        (``docs/results/online.md``).
    """

    def __init__(self, model: nn.Module, power: float, scale: float, device="auto", batch_size: int = 4,
                 meta: dict | None = None, channels_last: bool = True):
        if int(batch_size) < 1:
            raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
        self.device = resolve_device(device)
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        self.model = model.to(self.device).eval()
        self._net = self._net_of = None
        self.power = float(power)
        self.scale = float(scale)
        self.batch_size = int(batch_size)
        self.meta = meta or {}

    @property
    def net(self) -> nn.Module:
        """What runs the forward passes: :attr:`model` with its convolutions and batch norms
        folded into one (:func:`qguide.nets.common.fold_batch_norms`; maps equal to the
        model's up to float rounding), made again whenever :attr:`model` is replaced (an
        onnxruntime session, :mod:`qguide.sensor.onnx_backend`, is used as it is).
        :attr:`model` stays the checkpoint's network: exports and ensembles are made of it."""
        if self._net_of is not self.model:
            self._net = fold_batch_norms(self.model).to(memory_format=self.memory_format)
            self._net_of = self.model
        return self._net

    def predict_q_tensor(self, rgb_u8: torch.Tensor) -> torch.Tensor:
        """(N,H,W,3) uint8 tensor -> (N,H,W) float32 Q-hat tensor on the device."""
        h, w = rgb_u8.shape[1:3]
        m = int(getattr(self.model, "pad_multiple", 16))
        outs = []
        with torch.inference_mode():
            for i in range(0, rgb_u8.shape[0], self.batch_size):
                x = rgb_u8[i:i + self.batch_size].to(self.device).permute(0, 3, 1, 2).float()
                x = pad_to_multiple(x, m, "reflect").contiguous(memory_format=self.memory_format)
                y = self.net(x)[:, 0, :h, :w].float()
                outs.append(target_to_q(y, self.power, self.scale))
        return torch.cat(outs, 0)

    def predict_q(self, rgb: np.ndarray) -> np.ndarray:
        """Q-hat for RGB frames.

        Parameters
        ----------
        rgb : ndarray (N, H, W, 3) or (H, W, 3), uint8

        Returns
        -------
        ndarray (N, H, W) (or (H, W)) float32, in Q's units, >= 0.
        """
        rgb = np.asarray(rgb)
        single = rgb.ndim == 3
        if single:
            rgb = rgb[None]
        if rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ConfigError(f"rgb batch must be (N, H, W, 3), got {rgb.shape}")
        out = self.predict_q_tensor(torch.from_numpy(np.array(rgb, dtype=np.uint8, order="C"))).cpu().numpy()
        return out[0] if single else out


#: the ``model_name`` of an ensemble checkpoint (:func:`save_ensemble`)
ENSEMBLE_NAME = "rgb2q-ensemble"


class EnsembleTranslator(nn.Module):
    """The mean Q-hat of several trained translators, as one network.

    Each member keeps its own target scaling ``(power_k, scale_k)``. ``forward`` maps every
    member's output to Q (:func:`target_to_q`), averages, and maps the mean back to the target
    space of ``(power, scale)`` without clipping, so that :class:`RGB2QPredictor` with that
    scaling returns the mean exactly. Averaging the Q-hat of translators trained with different
    seeds lowers the variance of the fit (a qguide addition to paper Step 3).

    Parameters
    ----------
    members : sequence of nn.Module
        Translators (single-channel output, first channel used).
    scalings : sequence of (float, float)
        ``(power_k, scale_k)`` of each member's training.
    """

    def __init__(self, members, scalings):
        super().__init__()
        if len(members) < 1 or len(members) != len(scalings):
            raise ConfigError(f"an ensemble needs one scaling per member, got {len(members)} and {len(scalings)}")
        self.members = nn.ModuleList(members)
        self.scalings = [(float(p), float(s)) for p, s in scalings]
        self.power, self.scale = self.scalings[0]
        self.pad_multiple = int(np.lcm.reduce([int(getattr(m, "pad_multiple", 1)) for m in members]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q = None
        for m, (p, s) in zip(self.members, self.scalings):
            qk = target_to_q(m(x)[:, :1].float(), p, s)
            q = qk if q is None else q + qk
        q = q / len(self.members)
        return 2.0 * (q ** self.power / self.scale) - 1.0


def save_ensemble(member_paths, out_path):
    """Write one RGB2Q checkpoint averaging the translators of ``member_paths`` (see
    :class:`EnsembleTranslator`); its sidecar names each member's translator, kwargs, scaling and
    SHA-256, so it loads with :func:`load_rgb2q` like a single translator.

    Raises
    ------
    QGuideError
        A member that is not an RGB2Q checkpoint, or one that is itself an ensemble.
    """
    import hashlib
    from pathlib import Path

    from qguide.core.checkpoint import save_checkpoint

    members, scalings, desc = [], [], []
    for p in map(Path, member_paths):
        pred = load_rgb2q(p, device="cpu")
        if pred.meta.get("model_name") == ENSEMBLE_NAME:
            raise QGuideError(f"{p}: is an ensemble already; give its members")
        members.append(pred.model)
        scalings.append((pred.power, pred.scale))
        desc.append({"model_name": pred.meta["model_name"], "model_kwargs": pred.meta["model_kwargs"],
                     "q_power": pred.power, "q_scale": pred.scale,
                     "sha256": hashlib.sha256(p.read_bytes()).hexdigest()})
    ens = EnsembleTranslator(members, scalings)
    return save_checkpoint(out_path, ens, ENSEMBLE_NAME, {"members": desc},
                           extra={"q_power": ens.power, "q_scale": ens.scale, "ensemble": len(members)})


def load_rgb2q(path, device="auto", batch_size: int = 4) -> RGB2QPredictor:
    """Rebuild an RGB2Q predictor from a checkpoint written by :func:`qguide.training.train_rgb2q`.

    Parameters
    ----------
    path : path
        ``best.safetensors`` (or ``last.safetensors``) of an RGB2Q run; its sidecar names the
        translator (any registered one, :func:`qguide.rgb2q.available_translators`), its
        kwargs and the target scaling.
    device : str
    batch_size : int
        Frames per forward pass.

    Returns
    -------
    RGB2QPredictor
        An :class:`~qguide.rgb2q.rgbd2q.RGBD2QPredictor` for a two-pass translator (``rgbd2q``).

    Raises
    ------
    QGuideError
        The file or sidecar is missing or corrupt, the sidecar names no registered translator
        or lacks the Q scaling, or the weights do not match the architecture.
    """
    from qguide.rgb2q.translators import TRANSLATORS, create_translator

    meta = read_checkpoint_meta(path)
    extra = meta.get("extra", {})
    name = str(meta["model_name"])
    if name == ENSEMBLE_NAME:
        return _load_ensemble(path, meta, device, batch_size)
    if name not in TRANSLATORS or "q_scale" not in extra or "q_power" not in extra:
        raise QGuideError(f"{path}: not an RGB2Q checkpoint (model {name!r}, no Q scaling in its sidecar)")
    try:
        model = create_translator(name, size=None, **meta["model_kwargs"])
    except QGuideError as exc:
        raise QGuideError(f"{path}: cannot rebuild translator {name!r} ({exc})") from None
    load_weights(path, model)
    # a translator may name its own predictor (rgbd2q: a map of RGB and a first pass)
    cls = getattr(type(model), "predictor", RGB2QPredictor)
    return cls(model, extra["q_power"], extra["q_scale"], device, batch_size, meta)


def _load_ensemble(path, meta: dict, device, batch_size: int) -> RGB2QPredictor:
    from qguide.rgb2q.translators import TRANSLATORS, create_translator

    extra = meta.get("extra", {})
    desc = meta.get("model_kwargs", {}).get("members")
    if not isinstance(desc, list) or not desc or "q_scale" not in extra or "q_power" not in extra:
        raise QGuideError(f"{path}: corrupt RGB2Q ensemble sidecar (no members or no Q scaling)")
    members, scalings = [], []
    for k, d in enumerate(desc):
        try:
            name = str(d["model_name"])
            if name not in TRANSLATORS:
                raise QGuideError(f"unknown translator {name!r}")
            members.append(create_translator(name, size=None, **d["model_kwargs"]))
            scalings.append((float(d["q_power"]), float(d["q_scale"])))
        except (KeyError, TypeError, ValueError, QGuideError) as exc:
            raise QGuideError(f"{path}: cannot rebuild member {k} of the RGB2Q ensemble ({exc})") from None
    model = EnsembleTranslator(members, scalings)
    load_weights(path, model)
    return RGB2QPredictor(model, extra["q_power"], extra["q_scale"], device, batch_size, meta)
