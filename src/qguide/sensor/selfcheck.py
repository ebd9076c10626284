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
* :func:`blend_errors`: the metric at the held-out samples of the blends ``w * network + (1 - w) *
  interpolation`` for the weights ``w`` of :data:`CHECK_WEIGHTS` (0, 0.1, ..., 1: interpolation,
  nine mixtures, the network). Both completions of every fold are computed once; each weight only
  re-reads them, so the blend costs no network pass beyond the binary check's.
* :func:`choose_weight`: the weight with the lowest held-out error (ties to the lower weight, the
  side of interpolation), kept only when it is below interpolation's error by more than
  ``margin`` (a share of it), else 0. With the weights (0, 1) it is the binary rule of
  :func:`choose_completion`: the network or interpolation. Frames with too few samples to check
  keep the network, as documented at :func:`self_check`.

Why a blend: where the network and interpolation err in different places, a mixture is better than
either. Measured with the shipped ``indoor`` model (``docs/results/completion.md``, section "The
blend"): at 640x480 in the kitchen the network alone loses to interpolation and the binary rule kept
it on 15 of 50 frames (+1.3% against interpolation); the blend, mostly about 0.3 network, is below
interpolation. In rooms the model never saw it is below both the binary rule and interpolation; at
home, where the network wins, the weight stays at or next to 1.

A sequence
----------
The check completes every frame ``2 * k + 1`` times, which a 30 Hz loop cannot afford on a CPU.
In a sequence the room changes slowly, so :class:`SequenceCheck` checks the first ``warmup``
frames and then one frame in ``every``, and completes the frames in between with a running
decision: :func:`choose_weight` of the mean of the last ``window`` checked frames' held-out error
curves, each taken relative to its frame's interpolation error (so that a far room does not outweigh
a near one). A checked frame is completed with its own check's weight. Pooling steadies the weight:
it is what a sequence should use where it can (below the per-frame blend in both rooms the model
never saw, equal at home).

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

__all__ = ["CHECK_FOLDS", "CHECK_MARGIN", "CHECK_WEIGHTS", "SelfCheck", "SequenceCheck", "blend", "blend_errors",
           "check_weights", "choice_name", "choose_completion", "choose_weight", "held_out_error",
           "held_out_predictions", "sample_folds", "self_check"]

#: folds of the default self-check (a fifth of the samples held out at a time)
CHECK_FOLDS = 5
#: the share by which the network must beat interpolation at the held-out samples to be used
CHECK_MARGIN = 0.0
#: fewer samples than this per fold: no check, the frame keeps the network
MIN_PER_FOLD = 4
#: the network's weights in the blends the check compares (0: interpolation, 1: the network)
CHECK_WEIGHTS = tuple(i / 10 for i in range(11))
#: a sequence's frames checked after its warm-up: one in this many (:class:`SequenceCheck`)
SEQUENCE_EVERY = 10


@dataclass(frozen=True)
class SelfCheck:
    """What the self-check of one frame found.

    Attributes
    ----------
    choice : str
        ``"network"``, ``"linear"`` or ``"blend"`` (:func:`choice_name` of ``weight``).
    network, linear : float
        The metric at the held-out samples (NaN when the frame had too few samples to check).
    folds : int
        Folds used (0: not checked).
    weight : float
        The network's weight in the completion the check chose (1: the network, 0: interpolation).
    weights, errors : tuple of float
        The weights compared and the held-out metric of each blend (empty when not checked, or for
        a record made with the two errors only, which counts as the weights (0, 1)).
    """

    choice: str
    network: float
    linear: float
    folds: int
    weight: float | None = None
    weights: tuple = ()
    errors: tuple = ()

    def __post_init__(self):
        if self.weight is None:  # a record of the binary rule: the weight its choice stands for
            object.__setattr__(self, "weight", 0.0 if self.choice == "linear" else 1.0)

    def curve(self) -> tuple[tuple, tuple]:
        """``(weights, errors)`` of the check; the two end points for a record without a curve."""
        if self.errors:
            return tuple(self.weights), tuple(self.errors)
        return (0.0, 1.0), (self.linear, self.network)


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


def check_weights(weights) -> tuple[float, ...]:
    """Validate the weights of the blends the check compares: increasing numbers in [0, 1] that
    include 0 (interpolation, the reference of the margin) and 1 (the network)."""
    try:
        w = tuple(float(v) for v in weights)
    except (TypeError, ValueError):
        raise ConfigError(f"self-check weights must be numbers in [0, 1], got {weights!r}") from None
    if (len(w) < 2 or w[0] != 0.0 or w[-1] != 1.0 or any(b <= a for a, b in zip(w, w[1:]))):
        raise ConfigError(f"self-check weights must increase from 0 (interpolation) to 1 (the network), got {weights!r}")
    return w


def blend(network: np.ndarray, linear: np.ndarray, weight: float) -> np.ndarray:
    """``weight * network + (1 - weight) * linear`` in float32 (mixed in float64): the completion of
    the self-check's weight, for held-out samples and for a frame alike.

    Examples
    --------
    >>> blend(np.array([2.0]), np.array([1.0]), 0.3).tolist(), blend(np.array([2.0]), np.array([1.0]), 1.0).tolist()
    ([1.2999999523162842], [2.0])
    """
    if weight >= 1.0:
        return np.asarray(network, dtype=np.float32)
    if weight <= 0.0:
        return np.asarray(linear, dtype=np.float32)
    w = float(weight)
    return (np.asarray(network, np.float64) * w + np.asarray(linear, np.float64) * (1.0 - w)).astype(np.float32)


def choice_name(weight: float) -> str:
    """``"network"`` for weight 1, ``"linear"`` for 0, ``"blend"`` in between."""
    return "network" if weight >= 1.0 else "linear" if weight <= 0.0 else "blend"


def held_out_predictions(complete: Callable[[np.ndarray], np.ndarray], sparse: np.ndarray,
                         folds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(truth, prediction)`` at every sample, each predicted from the folds it is not in.

    Parameters
    ----------
    complete : callable
        Maps an (H, W) sparse map (metres, 0 = none) to an (H, W) dense prediction.
    sparse : ndarray (H, W)
        All the frame's samples.
    folds : ndarray (H, W) int
        :func:`sample_folds` of ``sparse``.

    Returns
    -------
    truth, prediction : ndarray (n,) float32
        Fold by fold, in the same order for any ``complete``.
    """
    sparse = np.asarray(sparse, dtype=np.float32)
    k = int(folds.max()) + 1
    truth, pred = [], []
    for j in range(k):
        held = folds == j
        y = complete(np.where(held, 0.0, sparse).astype(np.float32))
        truth.append(sparse[held])
        pred.append(np.asarray(y, dtype=np.float32)[held])
    return np.concatenate(truth), np.concatenate(pred)


def held_out_error(complete: Callable[[np.ndarray], np.ndarray], sparse: np.ndarray, folds: np.ndarray,
                   metric: str = "rmse", depth_threshold: float = math.inf) -> float:
    """The metric of a completion at held-out samples, pooled over the folds (k-fold cross-check).

    Parameters
    ----------
    complete, sparse, folds
        As :func:`held_out_predictions`: the completion, the frame's samples and their folds.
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

    truth, pred = held_out_predictions(complete, sparse, folds)
    return float(evaluate(metric, truth, pred, depth_threshold))


def blend_errors(truth: np.ndarray, network: np.ndarray, linear: np.ndarray, weights=CHECK_WEIGHTS,
                 metric: str = "rmse", depth_threshold: float = math.inf) -> np.ndarray:
    """The metric of each blend ``w * network + (1 - w) * linear`` at the held-out samples.

    Parameters
    ----------
    truth, network, linear : ndarray (n,)
        :func:`held_out_predictions` of the two completions (the same folds).
    weights : sequence of float
        The network's weights (:func:`check_weights`).
    metric, depth_threshold
        M of paper Eqs. 2-3 at the samples, as :func:`held_out_error`.

    Returns
    -------
    ndarray (len(weights),) float64
        NaN where the blend is not finite (a network or an interpolation that returned NaN).

    Examples
    --------
    >>> t = np.array([1.0, 2.0, 3.0]); net = t + 0.2; lin = t - 0.2
    >>> blend_errors(t, net, lin, (0.0, 0.5, 1.0)).round(3).tolist()
    [0.2, 0.0, 0.2]
    """
    from qguide.metrics import evaluate

    out = []
    for w in check_weights(weights):
        y = blend(network, linear, w)
        out.append(float(evaluate(metric, truth, y, depth_threshold)) if np.isfinite(y).all() else math.nan)
    return np.asarray(out, dtype=np.float64)


def choose_weight(errors, weights=CHECK_WEIGHTS, margin: float = CHECK_MARGIN) -> float:
    """The rule of the self-check: the weight of the lowest error, if it beats interpolation.

    ``errors[i]`` is the held-out error of weight ``weights[i]`` (:func:`blend_errors`). The lowest
    error wins (ties: the lower weight, interpolation's side); it is kept only when it is below
    ``(1 - margin)`` times interpolation's error (weight 0), else the weight is 0. A NaN error counts
    as losing, except that with interpolation's error NaN (and so every blend) the network is kept
    when its own error is finite. With ``weights = (0, 1)`` this is :func:`choose_completion`.

    Examples
    --------
    >>> choose_weight([0.10, 0.08, 0.09], (0.0, 0.5, 1.0)), choose_weight([0.10, 0.10, 0.11], (0.0, 0.5, 1.0))
    (0.5, 0.0)
    >>> choose_weight([0.10, 0.095, 0.099], (0.0, 0.5, 1.0), margin=0.1)
    0.0
    """
    w = check_weights(weights)
    e = np.asarray(errors, dtype=np.float64)
    if e.shape != (len(w),):
        raise ConfigError(f"self-check: {e.size} errors for {len(w)} weights")
    if not 0 <= margin < 1:
        raise ConfigError(f"self-check margin must be in [0, 1), got {margin!r}")
    if math.isnan(e[0]):
        return 1.0 if math.isfinite(e[-1]) else 0.0
    finite = np.where(np.isnan(e), np.inf, e)
    best = int(np.argmin(finite))  # the first minimum: the lowest weight among ties
    return float(w[best]) if finite[best] < (1.0 - margin) * e[0] else 0.0


def choose_completion(network_error: float, linear_error: float, margin: float = CHECK_MARGIN) -> str:
    """The rule of the self-check: ``"network"`` when ``network_error < (1 - margin) * linear_error``.

    Ties go to interpolation (it needs no training, so it is the safer of two equals); a NaN error
    of the network (no valid held-out sample, or a network that returns NaN) picks interpolation,
    a NaN of interpolation alone keeps the network: :func:`choose_weight` with the weights (0, 1).

    Examples
    --------
    >>> choose_completion(0.09, 0.10), choose_completion(0.10, 0.10), choose_completion(0.095, 0.10, 0.1)
    ('network', 'linear', 'linear')
    """
    return choice_name(choose_weight([linear_error, network_error], (0.0, 1.0), margin))


def self_check(complete_network: Callable[[np.ndarray], np.ndarray], complete_linear: Callable[[np.ndarray], np.ndarray],
               sparse: np.ndarray, k: int = CHECK_FOLDS, seed: int = 0, metric: str = "rmse",
               depth_threshold: float = math.inf, margin: float = CHECK_MARGIN, weights=CHECK_WEIGHTS) -> SelfCheck:
    """Check one frame: the network's weight in its completion, from its own samples (module docstring).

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
        :func:`choose_weight`.
    weights : sequence of float
        The network's weights compared (:func:`check_weights`; ``(0, 1)``: the network or
        interpolation, no blend).

    Returns
    -------
    SelfCheck
        With fewer than ``k * 4`` samples the frame is not checked: ``choice="network"``, NaN errors,
        ``folds=0``.
    """
    k = _check_folds(k)
    w = check_weights(weights)
    n = int((np.asarray(sparse) > 0).sum())
    if n < k * MIN_PER_FOLD:
        return SelfCheck("network", math.nan, math.nan, 0)
    folds = sample_folds(sparse, k, seed)
    truth, y_net = held_out_predictions(complete_network, sparse, folds)
    _, y_lin = held_out_predictions(complete_linear, sparse, folds)
    errors = blend_errors(truth, y_net, y_lin, w, metric, depth_threshold)
    chosen = choose_weight(errors, w, margin)
    return SelfCheck(choice_name(chosen), float(errors[-1]), float(errors[0]), k, chosen, w,
                     tuple(float(e) for e in errors))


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
        :func:`choose_weight`'s margin.
    weights : sequence of float
        The network's weights the running decision chooses from (:func:`check_weights`). A checked
        frame's curve at other weights is read off it by linear interpolation in the weight (a
        record of the binary rule has only its two end points).
    lag : int
        0 (default): each check is made before its frame is completed, and the frame completed
        with its result. ``lag >= 1``: the checks after the warm-up run in the background
        (:meth:`~qguide.sensor.sampler.Sampler.stream` gives them a worker thread) while the
        sequence goes on; a checked frame is completed with the running decision like the others,
        and its check is recorded just before frame ``index + lag`` is completed (the stream waits
        for it there if it has not finished). Frame ``j`` then depends only on the warm-up and on
        the checks of frames ``<= j - lag``: the results do not depend on timing. With
        ``lag = every`` a check has until the next one to finish.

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
    >>> seq.update(2, SelfCheck("blend", 0.12, 0.10, 5, 0.5, (0.0, 0.5, 1.0), (0.10, 0.07, 0.12)))
    >>> seq.weight, seq.choice  # the mean curve is lowest at w = 0.5
    (0.5, 'blend')
    """

    def __init__(self, every: int = SEQUENCE_EVERY, warmup: int = 3, window: int = 5, margin: float = CHECK_MARGIN,
                 weights=CHECK_WEIGHTS, lag: int = 0):
        self.every = _count(every, "sequence check every", 1)
        self.warmup = _count(warmup, "sequence check warmup", 1)
        self.window = _count(window, "sequence check window", 1)
        self.lag = _count(lag, "sequence check lag", 0)
        choose_completion(0.0, 0.0, float(margin))  # a margin outside [0, 1): one line
        self.margin = float(margin)
        self.weights = check_weights(weights)
        self.checked: list[int] = []
        self._curves: list[np.ndarray] = []

    def due(self, index: int) -> bool:
        """Whether frame ``index`` (0-based position in the sequence) is checked."""
        return index < self.warmup or index % self.every == 0

    def in_background(self, index: int) -> bool:
        """Whether frame ``index``'s check runs in the background (due, after the warm-up, ``lag >= 1``)."""
        return self.lag > 0 and index >= self.warmup and self.due(index)

    def update(self, index: int, check: SelfCheck) -> None:
        """Record frame ``index``'s check; frames not checked (``folds == 0``) or without a finite
        interpolation error leave the decision as it is; a NaN error of a blend counts against it."""
        self.checked.append(int(index))
        if check.folds == 0 or not (math.isfinite(check.linear) and check.linear > 0):
            return
        w, e = (np.asarray(v, dtype=np.float64) for v in check.curve())
        # a NaN error as a huge finite one (np.interp of inf gives NaN next to it), then back to inf
        curve = np.interp(self.weights, w, np.where(np.isfinite(e), e / check.linear, 1e300))
        self._curves = (self._curves + [np.where(curve >= 1e300, np.inf, curve)])[-self.window:]

    @property
    def weight(self) -> float:
        """The network's weight for the frames between checks: :func:`choose_weight` of the mean
        held-out error curve relative to interpolation's over the window (the network until a frame
        has been checked, as :func:`self_check` does for a frame it cannot check)."""
        if not self._curves:
            return 1.0
        return choose_weight(np.mean(self._curves, axis=0), self.weights, self.margin)

    @property
    def choice(self) -> str:
        """:func:`choice_name` of :attr:`weight`: ``"network"``, ``"linear"`` or ``"blend"``."""
        return choice_name(self.weight)
