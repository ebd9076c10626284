"""Two-pass sampling: the first samples of a frame place the rest.

Step 4 of the paper already measures a coarse grid before anything else, and a scanning sensor
(MEMS or OPA LiDAR) measures its points one after another, so the depth of the first samples is
known before the last ones are placed. Two-pass sampling makes that explicit:

1. **First pass** (:func:`first_pass`): the coarse-grid share of Step 4, ``floor(share * B)``
   evenly spaced pixels (:func:`~qguide.patterns.grid.grid_points`), placed before anything is
   known about the frame.
2. The sensor measures them; :func:`first_pass_depth` interpolates the returns (linear
   interpolation on the Delaunay triangulation, in log depth so that a depth edge weighs the same
   near and far).
3. **Second pass** (:func:`second_pass`): Gaussian sampling (Eqs. 6-7) of an importance map that
   may use the first pass, with the same grid share, so the full pattern holds exactly B pixels,
   the first pass included, and never re-measures a first-pass pixel.

:func:`depth_edge_importance` is the hand-made map of the second pass (the ``twopass_rule``
baseline): the blurred gradient magnitude of the interpolated log depth. It needs no training and
no RGB; where the frame has no return at all it falls back to a uniform map.
:func:`learned_map_check` decides, on a run's validation frames, whether a learned map (the
``twopass`` kind's) beats that rule, or the kind keeps the rule's.

References
----------
Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022, Step 4 (the coarse grid and
Gaussian sampling, Eqs. 6-7), extended here to a second pass.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from scipy.ndimage import gaussian_filter

from qguide.core.errors import ConfigError, DataError
from qguide.patterns._checks import (
    check_budget,
    check_grid_fraction,
    check_mask,
    check_shape,
    check_sigma,
)
from qguide.patterns.gaussian import gaussian_sampling
from qguide.patterns.grid import grid_points

__all__ = [
    "depth_edge_importance",
    "first_pass",
    "first_pass_depth",
    "first_pass_size",
    "learned_map_check",
    "previous_frame_importance",
    "second_pass",
    "twopass_rule_pattern",
    "with_previous",
]


def first_pass_size(budget: int, share: float) -> int:
    """Number of first-pass samples: ``floor(share * B)``, Step 4's coarse-grid share.

    Parameters
    ----------
    budget : int
        The frame's whole budget B (>= 1).
    share : float
        Share of B in the first pass, in [0, 1).

    Returns
    -------
    int

    Examples
    --------
    >>> first_pass_size(192, 0.5), first_pass_size(192, 0.05)
    (96, 9)
    """
    if isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or budget < 1:
        raise DataError(f"budget must be a positive integer, got {budget!r}")
    return int(math.floor(check_grid_fraction(share) * int(budget)))


def first_pass(shape, budget: int, share: float) -> np.ndarray:
    """The pixels to measure first: the coarse grid of Step 4 (``floor(share * B)`` points).

    They are exactly the grid pixels that :func:`~qguide.patterns.gaussian.gaussian_sampling`
    with ``grid_fraction=share`` places, so the second pass (:func:`second_pass`) keeps them.

    Parameters
    ----------
    shape : (int, int)
        Frame size (H, W).
    budget : int
        The whole budget B of the frame (both passes); ``B <= H * W``.
    share : float
        Share of B in the first pass, in [0, 1).

    Returns
    -------
    ndarray of bool, shape (H, W)
        Exactly ``first_pass_size(budget, share)`` True.

    Examples
    --------
    >>> int(first_pass((120, 160), 192, 0.5).sum())
    96
    """
    h, w = check_shape(shape)
    check_budget(budget, (h, w))
    n = first_pass_size(budget, share)
    mask = np.zeros((h, w), dtype=bool)
    if n > 0:
        rows, cols = grid_points((h, w), n)
        mask[rows, cols] = True
    return mask


def _check_sparse(sparse, name: str = "first-pass depth") -> np.ndarray:
    sp = np.asarray(sparse)
    if sp.ndim != 2 or sp.shape[0] < 1 or sp.shape[1] < 1:
        raise DataError(f"{name} must be a 2-D (H, W) array, got shape {sp.shape}")
    if not (np.issubdtype(sp.dtype, np.floating) or np.issubdtype(sp.dtype, np.integer)):
        raise DataError(f"{name} must be numeric metres, got dtype {sp.dtype}")
    sp = sp.astype(np.float64)
    if np.isinf(sp).any():
        raise DataError(f"{name} holds infinite values")
    sp = np.nan_to_num(sp, nan=0.0)
    if (sp < 0).any():
        raise DataError(f"{name} holds negative values ({int((sp < 0).sum())} pixels)")
    return sp


def first_pass_depth(sparse: np.ndarray) -> np.ndarray | None:
    """Dense log depth interpolated from the first pass's returns (0 = no sample or no return).

    Parameters
    ----------
    sparse : ndarray, shape (H, W)
        Metres at the measured pixels (> 0), 0 (or NaN) elsewhere and where nothing returned.

    Returns
    -------
    ndarray of float64, shape (H, W), or None
        ``log`` of the linear interpolation of the returns (nearest outside their convex hull,
        :func:`~qguide.predictors.interpolation.linear_interpolate`); None when no sample returned.
    """
    from qguide.predictors.interpolation import linear_interpolate

    sp = _check_sparse(sparse)
    if not (sp > 0).any():
        return None
    logd = np.where(sp > 0, np.log(np.where(sp > 0, sp, 1.0)), 0.0)
    # interpolate log depth: shift to positive values (the interpolator's 0 means "no sample")
    shift = 1.0 - float(logd[sp > 0].min())
    dense = linear_interpolate(np.where(sp > 0, logd + shift, 0.0).astype(np.float64))
    return dense.astype(np.float64) - shift


def depth_edge_importance(sparse: np.ndarray, blur: float = 1.0, logd: np.ndarray | None = None) -> np.ndarray:
    """The hand-made second-pass map: blurred gradient magnitude of the first pass's log depth.

    Where depth changes fast, interpolation of a coarse grid errs most; the log makes a depth
    ratio (an occluding edge) weigh the same at 0.5 m and at 5 m, so the map does not depend on
    the room's scale (multiplying every depth by a constant leaves it unchanged).

    Parameters
    ----------
    sparse : ndarray, shape (H, W)
        The first pass's returns in metres (> 0), 0 or NaN elsewhere.
    blur : float
        Gaussian filter sigma in pixels applied to the gradient magnitude (>= 0; 0: none).
    logd : ndarray (H, W), optional
        :func:`first_pass_depth` of ``sparse`` when the caller has it already (the same map,
        without interpolating twice).

    Returns
    -------
    ndarray of float64, shape (H, W)
        Finite and >= 0, with a small floor (1e-6 of its maximum) so that Gaussian sampling can
        still spread samples over flat regions; all ones when no first-pass sample returned.

    Examples
    --------
    >>> import numpy as np
    >>> d = np.full((40, 60), 2.0); d[:, 30:] = 4.0           # a depth step at column 30
    >>> m = first_pass((40, 60), 48, 0.5)
    >>> q = depth_edge_importance(np.where(m, d, 0.0))
    >>> bool(q[:, 25:35].mean() > 10 * q[:, :15].mean())
    True
    """
    blur = _check_blur(blur)
    if logd is None:
        logd = first_pass_depth(sparse)
    if logd is None:
        return np.ones(np.asarray(sparse).shape, dtype=np.float64)
    return _log_gradient_map(logd, blur)


def _check_blur(blur) -> float:
    blur = float(blur)
    if not math.isfinite(blur) or blur < 0:
        raise DataError(f"blur must be a finite number >= 0, got {blur!r}")
    return blur


def previous_frame_importance(depth: np.ndarray, blur: float = 1.0) -> np.ndarray:
    """The video prior: :func:`depth_edge_importance` of the previous frame's completed depth.

    In a sequence, the dense depth completed for frame ``t - 1`` stands in for the first pass of
    frame ``t``: its log-depth gradient says where interpolation errs, with no sample of frame
    ``t`` measured yet, so all of B can be placed in one pass (the coarse grid share included,
    Step 4). It is only as good as the camera is slow: a depth edge that moved by more than the
    blur is sampled where it was.

    Parameters
    ----------
    depth : ndarray, shape (H, W)
        Metres, > 0 where known (0, NaN or inf: unknown; filled from the nearest known pixel).
    blur : float
        Gaussian filter sigma in pixels applied to the gradient magnitude (>= 0).

    Returns
    -------
    ndarray of float64, shape (H, W)
        As :func:`depth_edge_importance`; all ones when no pixel is known.

    Examples
    --------
    >>> import numpy as np
    >>> d = np.full((40, 60), 2.0); d[:, 30:] = 4.0
    >>> q = previous_frame_importance(d)
    >>> bool(q[:, 25:35].mean() > 10 * q[:, :15].mean()), bool(np.allclose(q, previous_frame_importance(3 * d)))
    (True, True)
    """
    from scipy.ndimage import distance_transform_edt

    blur = _check_blur(blur)
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] < 1 or d.shape[1] < 1:
        raise DataError(f"previous depth must be a 2-D (H, W) array, got shape {d.shape}")
    known = np.isfinite(d) & (d > 0)
    if not known.any():
        return np.ones(d.shape, dtype=np.float64)
    logd = np.log(np.where(known, d, 1.0))
    if not known.all():  # unknown pixels take the nearest known one's depth (no edge where nothing is known)
        idx = distance_transform_edt(~known, return_distances=False, return_indices=True)
        logd = logd[idx[0], idx[1]]
    return _log_gradient_map(logd, blur)


def with_previous(q_first: np.ndarray, previous: np.ndarray | None, blur: float = 1.0) -> np.ndarray:
    """A second-pass map of this frame's first pass and the previous frame's completed depth.

    Both maps are divided by their means and added: the first pass says where this frame's depth
    edges are, coarsely; the previous frame's denser completion says where they were, finely. In
    ``scripts/video_prior_study.py`` this was 1.5 points below the first pass alone (kitchen,
    15 Hz). It was behind at a third or a quarter of that rate (docs/results/video_prior.md).

    Parameters
    ----------
    q_first : ndarray, shape (H, W)
        The first pass's map (:func:`depth_edge_importance`), finite and >= 0.
    previous : ndarray, shape (H, W), or None
        The previous frame's completed depth in metres (:func:`previous_frame_importance`);
        None (the first frame of a sequence) returns ``q_first`` unchanged.
    blur : float
        Blur of the previous frame's map (>= 0).

    Returns
    -------
    ndarray of float64, shape (H, W)
    """
    q = np.asarray(q_first, dtype=np.float64)
    if previous is None:
        return q
    qp = previous_frame_importance(previous, blur)
    if qp.shape != q.shape:
        raise DataError(f"previous depth {qp.shape} and the frame {q.shape} differ in size")
    mq, mp = float(q.mean()), float(qp.mean())
    return (q / mq if mq > 0 else q) + (qp / mp if mp > 0 else qp)


def _log_gradient_map(logd: np.ndarray, blur: float) -> np.ndarray:
    """Blurred gradient magnitude of a dense log-depth map, floored at 1e-6 of its maximum (ones if flat)."""
    gy, gx = np.gradient(logd)
    mag = np.hypot(gy, gx)
    if blur > 0:
        mag = gaussian_filter(mag, blur, mode="nearest")
    top = float(mag.max())
    if not top > 0:
        return np.ones_like(mag)
    return np.maximum(mag, 1e-6 * top)


def second_pass(q2: np.ndarray, budget: int, sigma: float, share: float, border: int = 0,
                first: np.ndarray | None = None) -> np.ndarray:
    """The full two-pass pattern: the first pass plus Gaussian sampling of ``q2`` (Eqs. 6-7).

    Parameters
    ----------
    q2 : ndarray, shape (H, W)
        The second pass's importance map (finite, >= 0): :func:`depth_edge_importance`, or a
        learned map of RGB and the first pass.
    budget : int
        The whole budget B (both passes).
    sigma : float
        Attenuation width of Eq. 6 in pixels.
    share : float
        The first pass's share of B (the one :func:`first_pass` was called with).
    border : int
        Pixels at the frame's edge that the second pass leaves out.
    first : ndarray of bool, optional
        The first pass as measured; when given it must equal ``first_pass(shape, budget, share)``
        (a :class:`~qguide.core.errors.DataError` otherwise), so a pattern cannot silently drop or
        move a measured pixel.

    Returns
    -------
    ndarray of bool, shape (H, W)
        Exactly ``budget`` True, every first-pass pixel among them.
    """
    q2 = np.asarray(q2)
    shape = check_shape(q2.shape)
    check_sigma(sigma)
    expected = first_pass(shape, budget, share)
    if first is not None:
        first = check_mask(first, "first", shape)
        if not np.array_equal(first, expected):
            raise DataError(
                f"first pass holds {int(first.sum())} pixels that are not the coarse grid of B = {budget}, "
                f"share {share} ({int(expected.sum())} pixels): pass the mask that first_pass() returned")
    mask = gaussian_sampling(q2, budget, sigma, grid_fraction=share, border=border)
    assert not (expected & ~mask).any()  # the grid share is placed before the greedy picks
    return mask


def twopass_rule_pattern(depth: np.ndarray, budget: int, sigma: float = 3.0, share: float = 0.5,
                         blur: float = 1.0, depth_threshold: float | None = None, border: int = 0) -> np.ndarray:
    """Simulate the ``twopass_rule`` baseline on a frame with known depth (both passes).

    The first pass is "measured" from ``depth`` (no return where depth is 0, non-finite or beyond
    ``depth_threshold``), :func:`depth_edge_importance` maps it, and :func:`second_pass` places
    the rest.

    Parameters
    ----------
    depth : ndarray, shape (H, W)
        Ground-truth metres (0 or NaN: no return).
    budget, sigma, share, border
        As for :func:`second_pass`.
    blur : float
        As for :func:`depth_edge_importance`.
    depth_threshold : float, optional
        DT: the sensor returns nothing beyond it.

    Returns
    -------
    ndarray of bool, shape (H, W)
        Exactly ``budget`` True.
    """
    d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    first = first_pass(d.shape, budget, share)
    ret = first & (d > 0)
    if depth_threshold is not None:
        ret &= d <= float(depth_threshold)
    q2 = depth_edge_importance(np.where(ret, d, 0.0), blur=blur)
    return second_pass(q2, budget, sigma, share, border=border, first=first)


#: bootstrap resamples of :func:`learned_map_check`, and the one-sided level it keeps a learned map at
MAP_CHECK_RESAMPLES = 2000
MAP_CHECK_LEVEL = 0.95


def learned_map_check(learned: Sequence[float], rule: Sequence[float], rng: np.random.Generator,
                      resamples: int = MAP_CHECK_RESAMPLES, level: float = MAP_CHECK_LEVEL) -> dict:
    """Whether a learned two-pass map (``twopass``) places the second pass better than the rule it
    corrects (``twopass_rule``), from their errors on the same validation frames.

    The learned translator contains the rule (:mod:`qguide.rgb2q.rgbd2q`): it can only be worth its
    cost where it lowers the error. Its correction is fitted to Q maps of a few rooms, and the rule
    holds in rooms it never saw (issue 27's measurements), so the learned map is kept only when the
    validation frames show it is better: the upper end of a one-sided ``level`` paired bootstrap
    bound on the mean per-frame difference (learned minus rule) is below 0. Otherwise the kind
    keeps the rule's map, with the rule's chosen sigma, blur and share.

    Parameters
    ----------
    learned, rule : sequence of float
        Per-frame error (the metric M) of each kind at its chosen sampling, frame for frame; pairs
        with a NaN are dropped.
    rng : numpy.random.Generator
        Draws the resamples (seeded by the caller: the run's seed).
    resamples : int
        Bootstrap resamples of the frames.
    level : float
        The one-sided confidence level of the bound.

    Returns
    -------
    dict
        ``{"map": "learned" | "rule", "frames", "mean_difference", "bound", "learned_better"}``:
        ``bound`` the upper ``level`` bound of the mean difference, ``learned_better`` the share of
        frames where the learned map's error is lower. With no usable pair the rule is kept.
    """
    a = np.asarray(learned, dtype=np.float64)
    b = np.asarray(rule, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ConfigError(f"learned_map_check: {a.shape} learned errors against {b.shape} of the rule")
    ok = np.isfinite(a) & np.isfinite(b)
    d = a[ok] - b[ok]
    if d.size == 0:
        return {"map": "rule", "frames": 0, "mean_difference": float("nan"), "bound": float("nan"),
                "learned_better": float("nan")}
    means = d[rng.integers(0, d.size, size=(int(resamples), d.size))].mean(axis=1)
    bound = float(np.quantile(means, float(level)))
    return {"map": "learned" if bound < 0.0 else "rule", "frames": int(d.size), "mean_difference": float(d.mean()),
            "bound": bound, "learned_better": float(np.mean(d < 0.0))}
