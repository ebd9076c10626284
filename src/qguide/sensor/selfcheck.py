"""The self-check: which completion to trust on a frame, decided from the frame's own samples.

A model's completion networks are trained on some rooms; on a room they never saw they can lose
to plain interpolation of the same samples, and ground truth is not there to tell. The sensor's
own samples are: hold out a share of them, complete from the rest with the network and with
interpolation, and compare both at the held-out samples. :class:`~qguide.sensor.sampler.Sampler`
(``completion="auto"``, the default) does this on every frame and completes with what the check
prefers.

Folds and rule
--------------
* :func:`sample_folds`: the samples with a depth are dealt at random (seeded) into ``k`` folds of
  (almost) equal size; every sample is held out exactly once.
* :func:`held_out_error`: for each fold, complete from the samples of the other folds and read
  the completion at the fold's samples; the metric (RMSE by default) is pooled over all held-out
  samples of all folds (the same aggregate M the model was trained for, paper Eqs. 2-3, measured
  at the samples instead of the dense ground truth).
* :func:`choose_completion`: the network when its held-out error is below interpolation's by more
  than ``margin`` (a share of interpolation's error), else interpolation. Ties and frames with too
  few samples to check (< ``min_samples``) are decided as documented there.

A sequence
----------
The check completes every frame ``2 * k + 1`` times, which a 30 Hz loop cannot afford on a CPU.
In a sequence the room changes slowly, so :class:`SequenceCheck` checks the first ``warmup``
frames and then one frame in ``every``, and completes the frames in between with a running
decision: :func:`choose_completion` of the held-out errors of the last ``window`` checked
frames, each frame's error taken relative to its interpolation's (so that a far room does not
outweigh a near one). A checked frame is completed with its own check's choice.

References
----------
Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022 (Eqs. 2-3 for M; Step 5 for
the completion network the check guards).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from qguide.core.errors import ConfigError

__all__ = ["CHECK_FOLDS", "CHECK_MARGIN", "SelfCheck", "SequenceCheck", "choose_completion", "held_out_error",
           "sample_folds", "self_check"]

#: folds of the default self-check (a fifth of the samples held out at a time)
CHECK_FOLDS = 5
#: the share by which the network must beat interpolation at the held-out samples to be used
CHECK_MARGIN = 0.0
#: fewer samples than this per fold: no check, the frame keeps the network
MIN_PER_FOLD = 4


@dataclass(frozen=True)
class SelfCheck:
    """What the self-check of one frame found.

    Attributes
    ----------
    choice : str
        ``"network"`` or ``"linear"``.
    network, linear : float
        The metric at the held-out samples (NaN when the frame had too few samples to check).
    folds : int
        Folds used (0: not checked).
    """

    choice: str
    network: float
    linear: float
    folds: int


def _check_folds(k) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or int(k) < 2:
        raise ConfigError(f"self-check folds must be an integer >= 2, got {k!r}")
    return int(k)


def sample_folds(sparse: np.ndarray, k: int = CHECK_FOLDS, rng=0) -> np.ndarray:
    """Deal the samples of a sparse depth map into ``k`` folds at random.

    Parameters
    ----------
    sparse : ndarray (H, W)
        Metres at the samples, 0 elsewhere.
    k : int
        Number of folds (>= 2).
    rng : int or numpy.random.Generator
        Seed or generator of the deal.

    Returns
    -------
    ndarray (H, W) int16
        The fold (0 .. k-1) of every sample, -1 where there is none. Fold sizes differ by at
        most one.

    Examples
    --------
    >>> s = np.zeros((4, 4), np.float32); s[0, :] = 1.0; s[2, :] = 2.0
    >>> f = sample_folds(s, 4, rng=0)
    >>> sorted(np.bincount(f[f >= 0]).tolist())
    [2, 2, 2, 2]
    """
    k = _check_folds(k)
    sparse = np.asarray(sparse)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    idx = np.flatnonzero(sparse > 0)
    out = np.full(sparse.shape, -1, dtype=np.int16)
    out.ravel()[idx[gen.permutation(idx.size)]] = np.arange(idx.size) % k
    return out


def held_out_error(complete: Callable[[np.ndarray], np.ndarray], sparse: np.ndarray, folds: np.ndarray,
                   metric: str = "rmse", depth_threshold: float = math.inf) -> float:
    """The metric of a completion at held-out samples, pooled over the folds (k-fold cross-check).

    Parameters
    ----------
    complete : callable
        Maps an (H, W) sparse map (metres, 0 = none) to an (H, W) dense prediction.
    sparse : ndarray (H, W)
        All the frame's samples.
    folds : ndarray (H, W) int
        :func:`sample_folds` of ``sparse``.
    metric : str
        A registered metric (M of paper Eqs. 2-3) evaluated at the held-out samples.
    depth_threshold : float
        DT in metres.

    Returns
    -------
    float
        M over every sample, each predicted from the folds it is not in.
    """
    from qguide.metrics import evaluate

    sparse = np.asarray(sparse, dtype=np.float32)
    k = int(folds.max()) + 1
    truth, pred = [], []
    for j in range(k):
        held = folds == j
        y = complete(np.where(held, 0.0, sparse).astype(np.float32))
        truth.append(sparse[held])
        pred.append(np.asarray(y, dtype=np.float32)[held])
    return float(evaluate(metric, np.concatenate(truth), np.concatenate(pred), depth_threshold))


def choose_completion(network_error: float, linear_error: float, margin: float = CHECK_MARGIN) -> str:
    """The rule of the self-check: ``"network"`` when ``network_error < (1 - margin) * linear_error``.

    Ties go to interpolation (it needs no training, so it is the safer of two equals); a NaN error
    of the network (no valid held-out sample, or a network that returns NaN) picks interpolation,
    a NaN of interpolation alone keeps the network.

    Examples
    --------
    >>> choose_completion(0.09, 0.10), choose_completion(0.10, 0.10), choose_completion(0.095, 0.10, 0.1)
    ('network', 'linear', 'linear')
    """
    if not 0 <= margin < 1:
        raise ConfigError(f"self-check margin must be in [0, 1), got {margin!r}")
    if math.isnan(network_error):
        return "linear"
    if math.isnan(linear_error):
        return "network"
    return "network" if network_error < (1.0 - margin) * linear_error else "linear"


def self_check(complete_network: Callable[[np.ndarray], np.ndarray], complete_linear: Callable[[np.ndarray], np.ndarray],
               sparse: np.ndarray, k: int = CHECK_FOLDS, seed: int = 0, metric: str = "rmse",
               depth_threshold: float = math.inf, margin: float = CHECK_MARGIN) -> SelfCheck:
    """Check one frame: network or interpolation, from its own samples (see the module docstring).

    Parameters
    ----------
    complete_network, complete_linear : callable
        (H, W) sparse -> (H, W) dense, the two completions compared.
    sparse : ndarray (H, W)
        The frame's samples (metres, 0 = none).
    k, seed : int
        Folds and the seed of their deal (:func:`sample_folds`).
    metric, depth_threshold
        The measure compared (:func:`held_out_error`).
    margin : float
        :func:`choose_completion`.

    Returns
    -------
    SelfCheck
        With fewer than ``k * 4`` samples the frame is not checked: ``choice="network"``, NaN errors,
        ``folds=0``.
    """
    k = _check_folds(k)
    n = int((np.asarray(sparse) > 0).sum())
    if n < k * MIN_PER_FOLD:
        return SelfCheck("network", math.nan, math.nan, 0)
    folds = sample_folds(sparse, k, seed)
    e_net = held_out_error(complete_network, sparse, folds, metric, depth_threshold)
    e_lin = held_out_error(complete_linear, sparse, folds, metric, depth_threshold)
    return SelfCheck(choose_completion(e_net, e_lin, margin), e_net, e_lin, k)


def _count(value, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < low:
        raise ConfigError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


class SequenceCheck:
    """The self-check of a sequence: a running decision, checked on some frames only.

    Parameters
    ----------
    every : int
        After the warm-up, the frames whose index is a multiple of ``every`` are checked (>= 1; 1
        checks every frame, as :meth:`~qguide.sensor.sampler.Sampler.complete` does).
    warmup : int
        The first ``warmup`` frames are all checked (>= 1).
    window : int
        The decision pools the last ``window`` checked frames (>= 1), so that it follows a
        sequence that moves into another room.
    margin : float
        :func:`choose_completion`'s margin.

    Attributes
    ----------
    checked : list of int
        Indices of the frames checked so far.

    Examples
    --------
    >>> seq = SequenceCheck(every=10, warmup=2, window=3)
    >>> [i for i in range(25) if seq.due(i)]
    [0, 1, 10, 20]
    >>> seq.update(0, SelfCheck("network", 0.08, 0.10, 5)); seq.update(1, SelfCheck("linear", 0.11, 0.10, 5))
    >>> seq.choice      # mean relative error (0.8 + 1.1) / 2 = 0.95 < 1: the network
    'network'
    """

    def __init__(self, every: int = 10, warmup: int = 3, window: int = 5, margin: float = CHECK_MARGIN):
        self.every = _count(every, "sequence check every", 1)
        self.warmup = _count(warmup, "sequence check warmup", 1)
        self.window = _count(window, "sequence check window", 1)
        choose_completion(0.0, 0.0, float(margin))  # a margin outside [0, 1): one line
        self.margin = float(margin)
        self.checked: list[int] = []
        self._ratios: list[float] = []

    def due(self, index: int) -> bool:
        """Whether frame ``index`` (0-based position in the sequence) is checked."""
        return index < self.warmup or index % self.every == 0

    def update(self, index: int, check: SelfCheck) -> None:
        """Record frame ``index``'s check; frames not checked (``folds == 0``) or without a finite
        interpolation error leave the decision as it is; a NaN network error counts against it."""
        self.checked.append(int(index))
        if check.folds == 0 or not (math.isfinite(check.linear) and check.linear > 0):
            return
        r = check.network / check.linear if math.isfinite(check.network) else math.inf
        self._ratios = (self._ratios + [r])[-self.window:]

    @property
    def choice(self) -> str:
        """``"network"`` or ``"linear"`` for the frames between checks: :func:`choose_completion`
        of the mean held-out error relative to interpolation's over the window (the network
        until a frame has been checked, as :func:`self_check` does for a frame it cannot check)."""
        if not self._ratios:
            return "network"
        return choose_completion(float(np.mean(self._ratios)), 1.0, self.margin)
