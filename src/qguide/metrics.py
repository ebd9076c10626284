"""Error measures: pointwise terms q and their aggregate M (paper Eqs. 2-3).

The paper restricts M to a function of a sum of a pointwise term q over the N valid pixels
(``0 < y <= DT``):

* ``rmse``: q = (y - y_hat)^2,         M = sqrt(mean q)             (Eq. 2)
* ``rel``:  q = |y - y_hat| / y,       M = mean q                   (Eq. 3)
* ``mad``:  q = |y - y_hat|,           M = mean q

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

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from qguide.data.frame import valid_mask
from qguide.errors import ConfigError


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


def register_metric(name: str, q: Callable, aggregate: Callable[[float], float] = lambda m: m,
                    torch_q: Callable | None = None, description: str = "",
                    overwrite: bool = False) -> Metric:
    """Register a user error measure under ``name`` so every stage (Q maps, loss, tables) can use it.

    Parameters
    ----------
    name : str
        Name used in configurations (``metric = "name"``) and on the command line.
    q : callable
        Pointwise term ``q(y, y_hat)`` (NumPy; and torch unless ``torch_q`` is given).
    aggregate : callable
        Turns the mean of q over valid pixels into M (identity for REL/MAD, sqrt for RMSE).
    torch_q : callable, optional
        Torch version of q for Algorithm 1 on the device and the training loss.
    overwrite : bool
        Replace an existing entry.
    """
    key = name.lower()
    if key in METRICS and not overwrite:
        raise ConfigError(f"metric {name!r} is already registered")
    METRICS[key] = Metric(key, q, aggregate, torch_q, description)
    return METRICS[key]


register_metric("rmse", lambda y, p: (y - p) ** 2, lambda m: math.sqrt(m) if m == m else m,
                description="root mean squared error [m]; q = (y - y_hat)^2 (Eq. 2)")
register_metric("rel", lambda y, p: _abs(y - p) / y, description="mean relative error; q = |y - y_hat| / y (Eq. 3)")
register_metric("mad", lambda y, p: _abs(y - p), description="mean absolute difference [m]; q = |y - y_hat|")


def get_metric(name: str | Metric) -> Metric:
    """Look up a registered metric by name (case-insensitive)."""
    if isinstance(name, Metric):
        return name
    try:
        return METRICS[str(name).lower()]
    except KeyError:
        raise ConfigError(f"unknown metric {name!r}; known: {', '.join(sorted(METRICS))}") from None


def evaluate(metric: str | Metric, y: np.ndarray, y_hat: np.ndarray, depth_threshold: float = np.inf) -> float:
    """Aggregate M of ``metric`` over the pixels with ``0 < y <= DT``.

    Returns NaN when no pixel is valid.
    """
    m = get_metric(metric)
    y = np.asarray(y, dtype=np.float64)
    y_hat = np.asarray(y_hat, dtype=np.float64)
    if y.shape != y_hat.shape:
        raise ConfigError(f"prediction is {y_hat.shape} but ground truth is {y.shape}")
    valid = valid_mask(y, depth_threshold)
    if not valid.any():
        return float("nan")
    return float(m.aggregate(float(np.mean(m.pointwise(y[valid], y_hat[valid])))))


def depth_metrics(y: np.ndarray, y_hat: np.ndarray, depth_threshold: float = np.inf) -> dict[str, float]:
    """The usual depth-completion report metrics over ``0 < y <= DT``.

    RMSE, REL, MAD (= MAE) in metres, iRMSE in 1/km, and the threshold accuracies
    ``delta < 1.25^k`` for k = 1, 2, 3 (share of pixels with ``max(y/y_hat, y_hat/y) < 1.25^k``).
    """
    y = np.asarray(y, dtype=np.float64)
    y_hat = np.asarray(y_hat, dtype=np.float64)
    valid = valid_mask(y, depth_threshold)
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
