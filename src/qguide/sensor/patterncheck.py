"""The pattern check: whether Q-hat helps on this sequence, decided from the sensor's own samples.

The importance pattern (Step 4) spends ``1 - alpha`` of the budget where Q-hat, the RGB image's
prediction of the completion error (Step 3), is high. In a room its RGB2Q never saw, Q-hat can be
no better than chance, and then the pattern loses to the plain grid (the shipped ``indoor`` model:
+18% on a TUM office, +12% on Middlebury's Motorcycle, both completed by interpolation). The
samples say so without ground truth: hold out each fold of a frame's samples in turn, interpolate
the rest, and rank the held-out errors against Q-hat at the same pixels. Where Q-hat knows where
interpolation fails, the two agree (a mean Spearman rho of 0.14 on the shipped model's kitchen test frames);
where it does not, rho is about 0 (-0.01 on the TUM office, -0.04 on Motorcycle;
``docs/results/pattern_check.md``).

Rule
----
* :func:`qhat_agreement`: Spearman's rho between Q-hat and the absolute held-out error of
  interpolated log depth, at the samples Q-hat placed (the coarse grid's own samples left out:
  their places do not depend on Q-hat). Folds as the completion self-check deals them
  (:func:`~qguide.sensor.selfcheck.sample_folds`).
* :func:`grid_share_for`: the coarse grid's share alpha of the next frames grows as the agreement
  falls: the model's own share at ``rho >= threshold``, :data:`MAX_SHARE` (the grid, but for a
  handful of samples) at ``rho <= 0``, linearly in between.
* :class:`PatternCheck`: the running decision of a sequence, after ``warmup`` frames at the model's
  share, from the mean agreement of the last ``window`` measured frames. Only frames sampled at the model's own
  share are measured (the statistic shrinks as fewer, more selective samples are left to Q-hat, so a
  frame at a larger share would feed back on the decision); after the room has taken the share up,
  one frame in ``probe_every`` is sampled at the model's share again, so a sequence that moves into
  a room where Q-hat helps gets the importance pattern back.

A frame's pattern depends on the frames before it, so this is a sequence's option
(:meth:`~qguide.sensor.sampler.Sampler.stream`, :func:`~qguide.sensor.simulate.simulate`,
``qguide simulate --pattern-check``), not one of :meth:`~qguide.sensor.sampler.Sampler.pattern`,
which stays a function of its frame. It is on by default there (``"auto"``: for the kinds Q-hat
places, and in a stream only with ``sense``): with the shipped ``indoor`` model it kept the model's
share on all 50 kitchen test frames (nothing lost at home), and in a room the model never saw it
took importance + default completion from 0.161 to 0.141 m (a TUM-only model in the kitchen; the
grid + interpolation 0.137) and from 0.196 to 0.161 m (a kitchen-only model in the TUM office; 0.157).

References
----------
Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022: Step 3 (Q-hat), Step 4 (the
coarse grid share alpha and Gaussian sampling, Eqs. 6-7).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from qguide.core.errors import ConfigError
from qguide.sensor.selfcheck import _count

__all__ = ["AGREEMENT_THRESHOLD", "MAX_SHARE", "PatternCheck", "as_pattern_check", "grid_share_for",
           "held_out_log_error", "qhat_agreement"]

#: the agreement (Spearman rho) at and above which the model's own grid share is kept
AGREEMENT_THRESHOLD = 0.05
#: the largest grid share the check gives (Gaussian sampling needs alpha < 1): all but 1% on the grid
MAX_SHARE = 0.99
#: fewer Q-hat-placed samples with a return than this: the frame gives no agreement (NaN)
MIN_PLACED = 20


def held_out_log_error(complete: Callable[[np.ndarray], np.ndarray], sparse: np.ndarray,
                       folds: np.ndarray) -> np.ndarray:
    """The absolute error of log depth at every sample, each predicted from the other folds.

    Parameters
    ----------
    complete : callable
        (H, W) sparse (metres, 0 = none) -> (H, W) dense metres: the completion checked
        (interpolation, for :func:`qhat_agreement`).
    sparse : ndarray (H, W)
        The frame's samples.
    folds : ndarray (H, W) int
        :func:`~qguide.sensor.selfcheck.sample_folds` of ``sparse`` (-1: no sample).

    Returns
    -------
    ndarray (H, W) float32
        ``|log(pred) - log(depth)|`` at the samples, NaN elsewhere (and where the prediction is not
        positive).

    Examples
    --------
    >>> s = np.zeros((3, 3), np.float32); s[0, 0] = 1.0; s[2, 2] = 4.0
    >>> f = np.full((3, 3), -1, np.int16); f[0, 0] = 0; f[2, 2] = 1
    >>> e = held_out_log_error(lambda sp: np.full((3, 3), 2.0, np.float32), s, f)
    >>> [round(float(e[0, 0]), 3), round(float(e[2, 2]), 3), bool(np.isnan(e[1, 1]))]
    [0.693, 0.693, True]
    """
    sparse = np.asarray(sparse, dtype=np.float32)
    out = np.full(sparse.shape, np.nan, dtype=np.float32)
    for j in range(int(folds.max()) + 1):
        held = folds == j
        y = np.asarray(complete(np.where(held, 0.0, sparse).astype(np.float32)), dtype=np.float32)[held]
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.abs(np.log(y) - np.log(sparse[held]))
        out[held] = np.where(y > 0, e, np.nan)
    return out


def qhat_agreement(qhat: np.ndarray, sparse: np.ndarray, placed: np.ndarray,
                   complete: Callable[[np.ndarray], np.ndarray], k: int = 5, seed: int = 0) -> float:
    """Spearman's rho between Q-hat and the held-out interpolation error at the samples Q-hat placed.

    Parameters
    ----------
    qhat : ndarray (H, W)
        Q-hat of the frame (Step 3) at the frame's size.
    sparse : ndarray (H, W)
        The frame's samples, metres (0 = none or no return).
    placed : ndarray (H, W) bool
        The samples Q-hat placed (the pattern without its coarse grid).
    complete : callable
        The completion whose held-out error is ranked (interpolation: it needs no training, so
        its errors say where the frame is hard, not where a network is wrong).
    k, seed : int
        Folds and the seed of their deal.

    Returns
    -------
    float
        Rho in [-1, 1]; NaN when fewer than :data:`MIN_PLACED` placed samples returned a depth or
        either side is constant.
    """
    from scipy.stats import spearmanr

    from qguide.sensor.selfcheck import sample_folds

    sparse = np.asarray(sparse, dtype=np.float32)
    if int((sparse > 0).sum()) < 2 * k:
        return math.nan
    err = held_out_log_error(complete, sparse, sample_folds(sparse, k, seed))
    sel = np.asarray(placed, dtype=bool) & (sparse > 0) & np.isfinite(err)
    if int(sel.sum()) < MIN_PLACED:
        return math.nan
    q, e = np.asarray(qhat, dtype=np.float64)[sel], err[sel].astype(np.float64)
    if np.ptp(q) == 0 or np.ptp(e) == 0:
        return math.nan
    return float(spearmanr(q, e).statistic)


def grid_share_for(agreement: float, base: float, threshold: float = AGREEMENT_THRESHOLD) -> float:
    """The coarse grid's share for an agreement of Q-hat with the held-out error.

    ``base`` (the model's share) at ``agreement >= threshold``, :data:`MAX_SHARE` at ``agreement <= 0``,
    linear in between; NaN (no evidence) keeps ``base``.

    Examples
    --------
    >>> grid_share_for(0.2, 0.05), grid_share_for(-0.1, 0.05), round(grid_share_for(0.025, 0.05), 3)
    (0.05, 0.99, 0.52)
    """
    if not threshold > 0:
        raise ConfigError(f"pattern check threshold must be > 0, got {threshold!r}")
    if math.isnan(agreement) or agreement >= threshold:
        return float(base)
    top = max(float(base), MAX_SHARE)
    return float(base + (top - base) * min(1.0, 1.0 - agreement / threshold))


class PatternCheck:
    """The pattern check of a sequence: the grid share of each next frame (see the module docstring).

    Parameters
    ----------
    threshold : float
        :func:`grid_share_for`'s threshold (> 0).
    window : int
        The decision takes the mean agreement of the last ``window`` measured frames (>= 1).
    warmup : int
        The first ``warmup`` measured frames are all sampled at the model's share (>= 1): one frame's
        agreement is too noisy to act on (its spread over a room's frames: 0.10-0.14).
    probe_every : int
        Once the share has grown, the frames whose index is a multiple of ``probe_every`` are sampled
        at the model's share again and measured (>= 1).

    Attributes
    ----------
    agreements : list of float
        The agreement of every measured frame, in order.

    Examples
    --------
    >>> pc = PatternCheck(window=3, warmup=2, probe_every=5)
    >>> pc.update(0.0); pc.share(1, 0.05)    # one frame: not enough to act on
    0.05
    >>> pc.update(-0.02)                     # Q-hat ranks the held-out errors no better than chance
    >>> pc.share(2, 0.05), pc.share(5, 0.05)  # the grid, but a probe at the model's share
    (0.99, 0.05)
    """

    def __init__(self, threshold: float = AGREEMENT_THRESHOLD, window: int = 10, warmup: int = 3,
                 probe_every: int = 10):
        grid_share_for(math.nan, 0.0, threshold)  # a bad threshold: one line
        self.threshold = float(threshold)
        self.window = _count(window, "pattern check window", 1)
        self.warmup = _count(warmup, "pattern check warmup", 1)
        self.probe_every = _count(probe_every, "pattern check probe_every", 1)
        self.agreements: list[float] = []

    @property
    def agreement(self) -> float:
        """The mean agreement of the last ``window`` measured frames (NaN before ``warmup`` of them)."""
        finite = [a for a in self.agreements if math.isfinite(a)]
        return float(np.mean(finite[-self.window:])) if len(finite) >= self.warmup else math.nan

    def share(self, index: int, base: float) -> float:
        """The grid share of frame ``index`` (0-based position in the sequence); ``base``: the model's."""
        s = grid_share_for(self.agreement, base, self.threshold)
        return float(base) if s > base and index % self.probe_every == 0 else s

    def update(self, agreement: float) -> None:
        """Record a frame sampled at the model's share (:func:`qhat_agreement`; NaN: no evidence)."""
        self.agreements.append(float(agreement))

    def shares_for(self, sampler, index: int, shape, budget, kind: str = "importance") -> tuple[float, float]:
        """``(share, base)``: the grid share of frame ``index`` and the model's own, for a frame of
        ``shape`` (H, W) with ``budget`` samples, under ``sampler``'s sampling parameters."""
        from qguide.patterns import resolve_budget

        base = float(sampler.sampling_for(tuple(shape), resolve_budget(budget, tuple(shape)), kind)["grid_fraction"])
        return self.share(index, base), base

    def measure(self, sampler, rgb: np.ndarray, mask: np.ndarray, sparse: np.ndarray, share: float,
                qhat: np.ndarray | None = None) -> float:
        """Record the agreement of a frame sampled at the model's share ``share`` and return it.

        ``rgb`` (H, W, 3), its pattern ``mask``, the sensor's returns ``sparse``; ``qhat`` at the
        frame's size, or None to ask ``sampler``. The coarse grid of ``share`` is left out (its
        places do not depend on Q-hat); the held-out errors are interpolation's."""
        from qguide.patterns.twopass import first_pass

        placed = mask & ~first_pass(mask.shape, int(mask.sum()), share)
        lin = sampler._linear()
        q = sampler.qhat(rgb) if qhat is None else qhat
        a = qhat_agreement(q, sparse, placed, lambda s: lin.predict(rgb[None], s[None])[0], sampler.check_folds)
        self.update(a)
        return a


def as_pattern_check(value, kind: str, where: str) -> PatternCheck | None:
    """The :class:`PatternCheck` of a ``pattern_check=`` argument: None or ``"off"`` (None),
    ``"sequence"`` (a default one), ``"auto"`` (a default one for a kind that Q-hat places,
    :attr:`~qguide.patterns.kinds.PatternKind.from_qhat`; None for the others) or a PatternCheck;
    ``where`` names the caller in errors.

    Raises
    ------
    ConfigError
        Another value, or ``"sequence"`` / a PatternCheck with a ``kind`` that Q-hat does not place
        (the check ranks Q-hat).
    """
    from qguide.patterns.kinds import get_kind

    if value is None or (isinstance(value, str) and value == "off"):
        return None
    if isinstance(value, str) and value == "auto":
        return PatternCheck() if get_kind(kind).from_qhat else None
    if isinstance(value, str) and value == "sequence":
        value = PatternCheck()
    if not isinstance(value, PatternCheck):
        raise ConfigError(f"{where}: pattern_check must be 'auto', 'off', 'sequence' or a PatternCheck, got {value!r}")
    if not get_kind(kind).from_qhat:
        raise ConfigError(f"{where}: the pattern check is for kinds placed by Q-hat (importance), not {kind!r}")
    return value
