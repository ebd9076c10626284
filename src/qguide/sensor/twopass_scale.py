"""The second pass's map at the translator's training scale (issues #27 and #30).

At a frame larger than the model's training scale (the resolution rule of
:mod:`qguide.sensor.sampler`) the two-pass kinds (``twopass_rule``, ``twopass``) compute the
second pass's map where RGB2Q runs, at the training scale ``(h0, w0)``, and resample it to the
frame exactly as Q-hat is (the pre-blur at the map's own resolution, then bilinear:
:func:`qguide.patterns.resample.upsample_smooth`, :func:`qguide.sensor.online.importance_masks`):

1. the first pass is measured at the frame's size, ``floor(share * B)`` grid pixels
   (:func:`qguide.patterns.twopass.first_pass`);
2. for the learned ``twopass``, the translator's first pass is the one of the training scale and
   the training *density*: ``first_pass((h0, w0), B0, share)`` with ``B0`` the same share of the
   low-resolution frame as ``B`` is of the frame (:func:`lowres_budget`); each of its pixels takes
   the depth of the nearest pixel of the measured first pass (0 when that pixel returned nothing
   or when none lies within the measured grid's spacing: :func:`lowres_first_pass`). No depth is
   averaged, and the translator never sees more samples in fewer pixels than it was trained on.
   The hand-made rule of ``twopass_rule`` has no training density: it maps every return, each
   moved to the low-resolution pixel holding its centre
   (:func:`qguide.sensor.sampler.scatter_sparse`, no depth mixed). On 20 of the kitchen's test
   frames at 640x480 the rule of the density-matched first pass (a sixteenth of the returns) was
   11.6% behind the frame-size map on RMSE, the rule of every return 1.4% behind it
   (``docs/results/online.md``);
3. the rule (or the ``rgbd2q`` translator) maps that first pass with the RGB image resized to
   ``(h0, w0)``;
4. Gaussian sampling (Eqs. 6-7) at the frame's size with the kind's sigma and grid share places
   the other ``B - floor(share * B)`` pixels; its grid share *is* the measured first pass, so the
   pattern holds exactly B pixels and never re-measures one.

At the training scale itself nothing of this runs: the map is computed on the frame as before
(the pipeline and Table 1 run there).

References
----------
Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022, Steps 3-4 (the translator at
its training scale, Gaussian sampling with a coarse grid), with the two-pass extension of
:mod:`qguide.patterns.twopass`.
"""

from __future__ import annotations

import math

import numpy as np

from qguide.core.errors import DataError

__all__ = ["lowres_budget", "lowres_first_pass"]


def lowres_budget(budget: int, frame, small) -> int:
    """The budget of the ``small`` grid with the frame's density: ``round(B h0 w0 / (H W))``, in [1, h0 w0].

    Examples
    --------
    >>> lowres_budget(3072, (480, 640), (120, 160)), lowres_budget(9216, (720, 1280), (104, 185))
    (192, 192)
    """
    H, W = (int(v) for v in frame)
    h0, w0 = (int(v) for v in small)
    return int(min(h0 * w0, max(1, round(int(budget) * h0 * w0 / (H * W)))))


def lowres_first_pass(first_sparse: np.ndarray, measured, small, budget: int, share: float) -> np.ndarray:
    """The first pass of the ``small`` grid at the frame's density, its depths from the measured one.

    Parameters
    ----------
    first_sparse : ndarray (H, W)
        Metres the sensor returned at the frame's first pass (0: no return), finite, >= 0.
    measured : (ndarray, ndarray)
        Rows and columns of the frame's first pass (``np.nonzero`` of
        :func:`~qguide.patterns.twopass.first_pass` of ``(H, W)``, B, share, or
        :func:`~qguide.patterns.grid.grid_points` of its size).
    small : (int, int)
        The training scale's ``(h0, w0)``.
    budget : int
        The frame's whole budget B.
    share : float
        The first pass's share of B.

    Returns
    -------
    ndarray (h0, w0) float32
        At the pixels of ``first_pass((h0, w0), lowres_budget(B, (H, W), small), share)`` the
        depth of the nearest measured pixel (frame coordinates of the pixels' centres; a tie goes
        the same way every call, :class:`scipy.spatial.cKDTree`) when it lies within the measured
        grid's spacing ``sqrt(H W / n)`` (``n`` measured pixels), 0 there otherwise and everywhere else.

    Examples
    --------
    >>> from qguide.patterns.twopass import first_pass
    >>> m = first_pass((48, 64), 192, 0.5)
    >>> lo = lowres_first_pass(np.where(m, 2.0, 0.0), np.nonzero(m), (12, 16), 192, 0.5)
    >>> int((lo > 0).sum()), int(first_pass((12, 16), 12, 0.5).sum())
    (6, 6)
    """
    from scipy.spatial import cKDTree

    from qguide.patterns.twopass import first_pass

    sp = np.asarray(first_sparse)
    r, c = (np.asarray(v, dtype=np.int64) for v in measured)
    if sp.ndim != 2 or r.shape != c.shape or r.ndim != 1:
        raise DataError(f"first pass depth {sp.shape} must be (H, W) and its pixels two index arrays of one length")
    H, W = sp.shape
    h0, w0 = (int(v) for v in small)
    lr, lc = np.nonzero(first_pass((h0, w0), lowres_budget(budget, (H, W), (h0, w0)), share))
    out = np.zeros((h0, w0), dtype=np.float32)
    if r.size == 0 or lr.size == 0:
        return out
    centres = np.column_stack([(lr + 0.5) * H / h0 - 0.5, (lc + 0.5) * W / w0 - 0.5])
    dist, idx = cKDTree(np.column_stack([r, c]).astype(np.float64)).query(
        centres, distance_upper_bound=math.sqrt(H * W / r.size))
    near = np.isfinite(dist)
    out[lr[near], lc[near]] = sp[r[idx[near]], c[idx[near]]]
    return out
