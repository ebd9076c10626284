"""The completion side of the resolution rule: the size at which a network sees its training density.

A completion network trained on (H0, W0) frames with B0 samples learnt from samples at the density
``B0 / (H0 * W0)``. For a frame of (H, W) with B samples, :func:`completion_size` gives the size the
network runs at:

* ``f = sqrt(B * H0 * W0 / (B0 * H * W))`` is the resize that restores the training density
  (``B / (f^2 H W) = B0 / (H0 W0)``).
* When ``1 / (1 + tol) <= f <= 1 + tol`` the frame already holds samples at the training density
  (for example 640x480 at 1% for a model trained at 160x120 and 1%): the network runs on the frame
  as it is, fully convolutionally.
* Otherwise the network runs at ``round(f * (H, W))``; the samples are scattered there
  (:func:`qguide.sensor.sampler.scatter_sparse`). When shrinking would put two samples on one pixel,
  ``f`` grows (in steps of 5%) until no two do, up to the frame's own size: samples are never merged.

This is separate from the pattern's rule (Q-hat at the training *scale*, :meth:`Sampler.scale`).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["completion_size", "density_factor", "merges"]


def density_factor(shape, budget: int, train_shape, train_budget: int | None) -> float:
    """``f``, the resize of an (H, W) frame with ``budget`` samples that gives the training density
    (1 when the model records no training size or budget, or the frame has no sample)."""
    if train_shape is None or not train_budget or budget < 1:
        return 1.0
    (h, w), (H0, W0) = shape, train_shape
    return math.sqrt(budget * H0 * W0 / (train_budget * h * w))


def merges(sparse: np.ndarray, size) -> bool:
    """Whether scattering the samples of (H, W) ``sparse`` onto ``size`` puts two on one pixel."""
    H, W = sparse.shape
    h, w = (int(v) for v in size)
    r, c = np.nonzero(sparse > 0)
    tr = np.minimum(((r + 0.5) * h / H).astype(np.int64), h - 1)
    tc = np.minimum(((c + 0.5) * w / W).astype(np.int64), w - 1)
    return np.unique(tr * w + tc).size < r.size


def completion_size(sparse: np.ndarray, budget: int, train_shape, train_budget: int | None,
                    tolerance: float) -> tuple[int, int]:
    """The (h, w) a completion network runs at for one frame (module docstring).

    Parameters
    ----------
    sparse : ndarray (H, W)
        The frame's samples (metres, 0 = none): shrinking stops before two would merge.
    budget : int
        The pattern's sample count B (samples without a return included).
    train_shape, train_budget
        (H0, W0) and B0 of the model (None: the frame's own size).
    tolerance : float
        ``scale_tolerance`` of the Sampler.

    Returns
    -------
    (int, int)

    Examples
    --------
    >>> completion_size(np.zeros((480, 640)), 3072, (120, 160), 192, 0.25)  # 1% at 1%: as it is
    (480, 640)
    >>> completion_size(np.zeros((480, 640)), 192, (120, 160), 192, 0.25)   # 192 samples: 160x120
    (120, 160)
    """
    h, w = sparse.shape
    f = density_factor((h, w), budget, train_shape, train_budget)
    if 1.0 / (1.0 + tolerance) <= f <= 1.0 + tolerance:
        return int(h), int(w)
    while True:
        size = max(8, int(round(h * f))), max(8, int(round(w * f)))
        if f >= 1.0 or size[0] >= h or not merges(sparse, size):
            return (int(h), int(w)) if f < 1.0 and size[0] >= h else size
        f *= 1.05
