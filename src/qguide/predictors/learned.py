"""Learned depth-completion predictors: every ``"depth"`` network of the model registry.

``create_predictor("fusionnet", checkpoint=PATH, device="auto", batch_size=8)`` rebuilds a
trained network from its checkpoint alone; without ``checkpoint`` it builds an *untrained*
network from ``size=`` ("tiny", "cpu", "paper") and keyword overrides (``trained`` is then
False). Predictions are clipped at 0 m.

A network built on the linear-interpolation prior (``prior="linear"``, the ``tiny`` and ``cpu``
sizes) gets the interpolation of every (frame, pattern), computed on the host by
:func:`qguide.predictors.interpolation.linear_interpolate`; such a network untrained (or with a
zero correction) predicts exactly what the ``linear`` predictor does.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from qguide.core.checkpoint import load_checkpoint, resolve_device
from qguide.core.errors import ConfigError, QGuideError
from qguide.nets.common import forward_padded, linear_prior, uses_linear_prior
from qguide.nets.registry import create_model, model_task
from qguide.predictors.base import Predictor


class NetworkPredictor(Predictor):
    """A depth-completion network as a :class:`Predictor`.

    Parameters
    ----------
    model : nn.Module
        A network of :mod:`qguide.nets` with the depth-completion interface.
    name : str
        Registry name (``fusionnet``, ``penet``, ``unet``).
    device : str or torch.device
        ``"auto"``: CUDA when available, else CPU.
    batch_size : int
        Frames per forward pass.
    meta : dict, optional
        The checkpoint sidecar (empty for an untrained network).
    trained : bool
        Whether the weights come from a checkpoint.
    channels_last : bool
        Run the network in channels-last (NHWC) memory format, converting ``model`` in place.
        The outputs are those of the NCHW network up to float rounding (convolutions sum in
        another order: Q maps agree to ~1e-7 of their largest value), and convolutions run
        1.0-1.7x faster on CPU (oneDNN) and use tensor-core-friendly layouts on CUDA; see
        ``benchmarks/bench_qmaps.py``.
    """

    uses_rgb = True

    def __init__(self, model: nn.Module, name: str = "network", device="auto", batch_size: int = 8,
                 meta: dict | None = None, trained: bool = False, channels_last: bool = True):
        if int(batch_size) < 1:
            raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
        self.name = name
        self.device = resolve_device(device)
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        self.model = model.to(self.device).eval().to(memory_format=self.memory_format)
        self.batch_size = int(batch_size)
        self.meta = meta or {}
        self.trained = bool(trained)
        #: whether the network takes the host-computed linear interpolation of the samples
        self.linear_prior = uses_linear_prior(self.model)

    def priors(self, sparse: np.ndarray) -> np.ndarray | None:
        """The linear-interpolation prior of every pattern of (N, H, W) ``sparse`` (None when the
        network takes none): :func:`qguide.nets.linear_prior`, on the host."""
        if not self.linear_prior:
            return None
        sparse = np.asarray(sparse, dtype=np.float32)
        return np.stack([linear_prior(s) for s in sparse]) if len(sparse) else np.zeros(sparse.shape, np.float32)

    def predict_tensor(self, rgb_u8: torch.Tensor, sparse: torch.Tensor, prior: torch.Tensor | None = None) -> torch.Tensor:
        """Predict on device tensors (a network on the linear prior computes it on the host
        unless ``prior`` is given: one round-trip of the sparse inputs).

        Parameters
        ----------
        rgb_u8 : Tensor (N, H, W, 3) uint8
        sparse : Tensor (N, H, W) float32, metres (0 = no sample)
        prior : Tensor (N, H, W) float32, optional
            The linear interpolation of ``sparse`` (:meth:`priors`); ignored by networks
            without the linear prior.

        Returns
        -------
        Tensor (N, H, W) float32 on the same device, clipped at 0.
        """
        outs = []
        with torch.inference_mode():
            for i in range(0, rgb_u8.shape[0], self.batch_size):
                rgb = rgb_u8[i:i + self.batch_size].to(self.device).permute(0, 3, 1, 2).float()
                rgb = rgb.contiguous(memory_format=self.memory_format)
                sp = sparse[i:i + self.batch_size].to(self.device, torch.float32)[:, None]
                pr = None
                if self.linear_prior:
                    pr = (torch.from_numpy(self.priors(sp[:, 0].cpu().numpy())) if prior is None
                          else prior[i:i + self.batch_size]).to(self.device, torch.float32)[:, None]
                outs.append(forward_padded(self.model, rgb, sp, pr)["depth"][:, 0].float().clamp_min_(0.0))
        return torch.cat(outs, 0) if outs else torch.zeros(sparse.shape, dtype=torch.float32, device=self.device)

    def predict(self, rgb: np.ndarray, sparse: np.ndarray, priors: np.ndarray | None = None) -> np.ndarray:
        """Dense depth (N, H, W) float32 of a batch (:class:`~qguide.predictors.base.Predictor`).

        ``priors``: :meth:`priors` of ``sparse`` computed already ((N, H, W) float32: a caller that
        interpolates the same samples anyway, such as the Sampler's self-check, passes them so they
        are triangulated once); None: computed here. Ignored by networks without the linear prior.
        """
        rgb, sparse = self.check_batch(rgb, sparse)
        rgb = np.array(rgb, dtype=np.uint8, order="C")  # a writable copy (frames may be read-only)
        sparse = np.nan_to_num(np.array(sparse, dtype=np.float32, order="C"), nan=0.0)
        if priors is not None and self.linear_prior:
            priors = np.asarray(priors, dtype=np.float32)
            if priors.shape != sparse.shape:
                raise ConfigError(f"priors of shape {priors.shape} for sparse depth of shape {sparse.shape}")
        out = np.empty(sparse.shape, dtype=np.float32)
        for i in range(0, rgb.shape[0], self.batch_size):
            r = torch.from_numpy(rgb[i:i + self.batch_size]).to(self.device)
            s = torch.from_numpy(sparse[i:i + self.batch_size]).to(self.device)
            pr = (self.priors(sparse[i:i + self.batch_size]) if priors is None
                  else np.ascontiguousarray(priors[i:i + self.batch_size]))
            pr = None if pr is None else torch.from_numpy(pr).to(self.device)
            out[i:i + self.batch_size] = self.predict_tensor(r, s, pr).cpu().numpy()
        return out


def load_network_predictor(checkpoint, name: str | None = None, device="auto", batch_size: int = 8) -> NetworkPredictor:
    """A :class:`NetworkPredictor` from a checkpoint; ``name`` (if given) must match the stored model."""
    model, meta = load_checkpoint(checkpoint, device=resolve_device(device))
    stored = meta["model_name"]
    if name is not None and stored != name:
        raise QGuideError(f"{checkpoint}: checkpoint holds a {stored!r} model, not {name!r}")
    if not hasattr(model, "pad_multiple") or model_task(stored) != "depth":
        raise QGuideError(f"{checkpoint}: a {stored!r} model is not a depth-completion network")
    return NetworkPredictor(model, stored, device, batch_size, meta, trained=True)


def network_predictor(name: str, checkpoint=None, device="auto", batch_size: int = 8, size: str = "cpu",
                      **overrides) -> NetworkPredictor:
    """The predictor of depth network ``name``: trained from ``checkpoint``, else untrained at ``size`` + ``overrides``."""
    if checkpoint is not None:
        if overrides:
            raise ConfigError(f"{name}: model options {sorted(overrides)} cannot be combined with a checkpoint")
        return load_network_predictor(checkpoint, name, device, batch_size)
    model = create_model(name, size=size, **overrides)
    return NetworkPredictor(model, name, device, batch_size, {}, trained=False)
