"""Error measures: pointwise terms q and their aggregate M (paper Eqs. 2-3).

The paper restricts M to a function of a sum of a pointwise term q over the N valid pixels
(``0 < y <= DT``):

* ``rmse``: q = (y - y_hat)^2,         M = sqrt(mean q)             (Eq. 2)
* ``rel``:  q = ``|y - y_hat| / y``,   M = mean q                   (Eq. 3)
* ``mad``:  q = ``|y - y_hat|``,       M = mean q

A Q map (Eq. 5) is the expected q under random sampling, so choosing a metric chooses what Q
measures. Users register their own measure with :func:`register_metric`::

    import numpy as np
    from qguide.metrics import register_metric

    register_metric("log_rmse",
                    q=lambda y, y_hat: (np.log(y) - np.log(np.maximum(y_hat, 1e-3))) ** 2,
                    aggregate=lambda mean_q: np.sqrt(mean_q))

``q`` must work on NumPy arrays and on torch tensors (it is used inside Algorithm 1 on the
predictor's device and as the training loss) — write it with operators and functions that both
support, or give a separate ``torch_q``.
"""

from __future__ import annotations

import difflib
import math
import numbers
import re
from dataclasses import dataclass
from typing import Callable

import numpy as np

from qguide.data.frame import valid_mask
from qguide.errors import ConfigError, ConfigTypeError, DataError


@dataclass(frozen=True)
class Metric:
    """A pointwise error term q and its aggregate M.

    Attributes
    ----------
    name : str
    q : callable (y, y_hat) -> q
        Pointwise term; works on NumPy arrays (and torch tensors unless ``torch_q`` is given).
    aggregate : callable (mean of q over valid pixels) -> M
    torch_q : callable, optional
        A torch version of ``q`` when ``q`` itself does not work on tensors.
    description : str
    """

    name: str
    q: Callable
    aggregate: Callable[[float], float]
    torch_q: Callable | None = None
    description: str = ""

    def pointwise(self, y, y_hat):
        """The term q of Eqs. 2-3 at every pixel (NumPy or torch, matching the input)."""
        if self.torch_q is not None and not isinstance(y, np.ndarray):
            return self.torch_q(y, y_hat)
        return self.q(y, y_hat)

    def __call__(self, y: np.ndarray, y_hat: np.ndarray, depth_threshold: float = np.inf) -> float:
        """M over the pixels with ``0 < y <= DT``; NaN when there are none."""
        return evaluate(self, y, y_hat, depth_threshold)


def _abs(x):
    return x.abs() if hasattr(x, "abs") and not isinstance(x, np.ndarray) else np.abs(x)


METRICS: dict[str, Metric] = {}


#: what a metric name may look like: a letter, then letters, digits, ``_``, ``-`` or ``.``
_NAME = re.compile(r"^[a-z][a-z0-9_.-]{0,63}$")


def register_metric(name: str, q: Callable, aggregate: Callable[[float], float] = lambda m: m,
                    torch_q: Callable | None = None, description: str = "",
                    overwrite: bool = False) -> Metric:
    """Register a user error measure under ``name`` so every stage (Q maps, loss, tables) can use it.

    Parameters
    ----------
    name : str
        Name used in configurations (``metric = "name"``) and on the command line: a letter
        followed by up to 63 letters, digits, ``_``, ``-`` or ``.``; case-insensitive (stored
        lower-case).
    q : callable
        Pointwise term ``q(y, y_hat)`` (NumPy; and torch unless ``torch_q`` is given).
    aggregate : callable
        Turns the mean of q over valid pixels into M (identity for REL/MAD, sqrt for RMSE).
    torch_q : callable, optional
        Torch version of q for Algorithm 1 on the device and the training loss.
    description : str
        One line shown in listings.
    overwrite : bool
        Replace an existing entry.

    Returns
    -------
    Metric
        The registered entry.

    Raises
    ------
    ConfigTypeError
        ``name`` or ``description`` is not a string, ``q``, ``aggregate`` or ``torch_q`` is not
        callable, ``overwrite`` is not a bool.
    ConfigError
        ``name`` is malformed, or already registered and ``overwrite`` is False.
    """
    if not isinstance(name, str):
        raise ConfigTypeError(f"register_metric: name must be a string, got {type(name).__name__}")
    key = name.strip().lower()
    if not _NAME.match(key):
        raise ConfigError(f"register_metric: name {name!r} must be a letter followed by up to 63 letters, "
                          "digits, '_', '-' or '.'")
    for what, fn in (("q", q), ("aggregate", aggregate)):
        if not callable(fn):
            raise ConfigTypeError(f"register_metric {key!r}: {what} must be callable, got {type(fn).__name__}")
    if torch_q is not None and not callable(torch_q):
        raise ConfigTypeError(f"register_metric {key!r}: torch_q must be callable or None, got {type(torch_q).__name__}")
    if not isinstance(description, str):
        raise ConfigTypeError(f"register_metric {key!r}: description must be a string, got {type(description).__name__}")
    if not isinstance(overwrite, (bool, np.bool_)):
        raise ConfigTypeError(f"register_metric {key!r}: overwrite must be True or False, got {overwrite!r}")
    if key in METRICS and not overwrite:
        raise ConfigError(f"metric {name!r} is already registered")
    METRICS[key] = Metric(key, q, aggregate, torch_q, description)
    return METRICS[key]


register_metric("rmse", lambda y, p: (y - p) ** 2, lambda m: math.sqrt(m) if m == m else m,
                description="root mean squared error [m]; q = (y - y_hat)^2 (Eq. 2)")
register_metric("rel", lambda y, p: _abs(y - p) / y, description="mean relative error; q = |y - y_hat| / y (Eq. 3)")
register_metric("mad", lambda y, p: _abs(y - p), description="mean absolute difference [m]; q = |y - y_hat|")


def get_metric(name: str | Metric) -> Metric:
    """Look up a registered metric by name (case-insensitive).

    Raises
    ------
    ConfigTypeError
        ``name`` is neither a string nor a :class:`Metric`.
    ConfigError
        No metric of that name; the message suggests the closest names and lists the known ones.
    """
    if isinstance(name, Metric):
        return name
    if not isinstance(name, str):
        raise ConfigTypeError(f"metric must be a name (str) or a Metric, got {type(name).__name__}")
    key = name.strip().lower()
    if key in METRICS:
        return METRICS[key]
    close = difflib.get_close_matches(key, sorted(METRICS), n=3, cutoff=0.6)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    raise ConfigError(f"unknown metric {name!r}{hint} (known: {', '.join(sorted(METRICS))})")


def _threshold(depth_threshold) -> float:
    if isinstance(depth_threshold, (bool, np.bool_)) or not isinstance(depth_threshold, numbers.Real):
        raise ConfigTypeError(f"depth_threshold must be a number of metres, got {type(depth_threshold).__name__}")
    dt = float(depth_threshold)
    if not dt > 0:  # also NaN
        raise ConfigError(f"depth_threshold must be > 0 metres, got {depth_threshold!r}")
    return dt


def _pair(y, y_hat) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth and prediction as float64 arrays of one shape; bad values raise."""
    arrays = []
    for what, a in (("ground truth", y), ("prediction", y_hat)):
        a = np.asarray(a)
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)
                or a.dtype == np.bool_):
            raise ConfigTypeError(f"{what} must be a real numeric array, got dtype {a.dtype}")
        arrays.append(a.astype(np.float64, copy=False))
    y, y_hat = arrays
    if y.shape != y_hat.shape:
        raise ConfigError(f"prediction is {y_hat.shape} but ground truth is {y.shape}")
    with np.errstate(invalid="ignore"):
        if np.any(y < 0):
            raise DataError(f"ground truth holds {int(np.sum(y < 0))} negative depths (0 or NaN mean no ground truth)")
    if np.any(np.isposinf(y)):
        raise DataError(f"ground truth holds {int(np.sum(np.isposinf(y)))} infinite depths")
    return y, y_hat


def evaluate(metric: str | Metric, y: np.ndarray, y_hat: np.ndarray, depth_threshold: float = np.inf) -> float:
    """Aggregate M of ``metric`` over the pixels with ``0 < y <= DT`` (paper Eqs. 2-3).

    Parameters
    ----------
    metric : str or Metric
        A registered metric (:func:`get_metric`).
    y : array_like
        Ground-truth depth in metres; 0 or NaN = no ground truth.
    y_hat : array_like, same shape as ``y``
        Predicted depth in metres.
    depth_threshold : float
        DT in metres (> 0; ``inf`` = no limit).

    Returns
    -------
    float
        M; NaN when no pixel is valid. A NaN or infinite prediction at a valid pixel makes M
        NaN or infinite (it is never skipped).

    Raises
    ------
    ConfigError
        Unknown metric, shapes differ, DT not > 0.
    ConfigTypeError
        Non-numeric arrays or DT.
    DataError
        Negative or infinite ground truth.

    Examples
    --------
    >>> evaluate("mad", [[1.0, 2.0]], [[1.5, 2.0]])
    0.25
    """
    m = get_metric(metric)
    dt = _threshold(depth_threshold)
    y, y_hat = _pair(y, y_hat)
    valid = valid_mask(y, dt)
    if not valid.any():
        return float("nan")
    return float(m.aggregate(float(np.mean(m.pointwise(y[valid], y_hat[valid])))))


def depth_metrics(y: np.ndarray, y_hat: np.ndarray, depth_threshold: float = np.inf) -> dict[str, float]:
    """The usual depth-completion report metrics over ``0 < y <= DT``.

    RMSE, REL, MAD (= MAE) in metres, iRMSE in 1/km, and the threshold accuracies
    ``delta < 1.25^k`` for k = 1, 2, 3 (share of pixels with ``max(y/y_hat, y_hat/y) < 1.25^k``).

    Parameters
    ----------
    y, y_hat, depth_threshold
        As for :func:`evaluate`.

    Returns
    -------
    dict
        ``rmse, rel, mad, mae, irmse, delta1, delta2, delta3``; every value NaN when no pixel
        is valid.

    Raises
    ------
    ConfigError, ConfigTypeError, DataError
        As for :func:`evaluate`.
    """
    dt = _threshold(depth_threshold)
    y, y_hat = _pair(y, y_hat)
    valid = valid_mask(y, dt)
    if not valid.any():
        nan = float("nan")
        return {k: nan for k in ("rmse", "rel", "mad", "mae", "irmse", "delta1", "delta2", "delta3")}
    yv, pv = y[valid], y_hat[valid]
    err = yv - pv
    eps = 1e-6
    inv = 1000.0 / np.maximum(yv, eps) - 1000.0 / np.maximum(pv, eps)
    ratio = np.maximum(yv / np.maximum(pv, eps), np.maximum(pv, eps) / yv)
    mad = float(np.mean(np.abs(err)))
    return {
        "rmse": float(np.sqrt(np.mean(err**2))),
        "rel": float(np.mean(np.abs(err) / yv)),
        "mad": mad,
        "mae": mad,
        "irmse": float(np.sqrt(np.mean(inv**2))),
        "delta1": float(np.mean(ratio < 1.25)),
        "delta2": float(np.mean(ratio < 1.25**2)),
        "delta3": float(np.mean(ratio < 1.25**3)),
    }
