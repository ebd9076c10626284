"""How well Q-hat follows Q: Pearson and Spearman correlation over valid pixels."""

from __future__ import annotations

import math

import numpy as np
from scipy import stats


def qfidelity(q_hat: np.ndarray, q: np.ndarray, valid: np.ndarray | None = None) -> dict[str, float]:
    """Pearson and Spearman correlation of ``q_hat`` and ``q`` over ``valid`` pixels.

    Returns ``{"pearson": r, "spearman": rho}``; NaN when fewer than 2 valid pixels or either
    map is constant there.
    """
    q_hat = np.asarray(q_hat, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if q_hat.shape != q.shape:
        raise ValueError(f"q_hat is {q_hat.shape} but q is {q.shape}")
    m = np.isfinite(q_hat) & np.isfinite(q)
    if valid is not None:
        m &= np.asarray(valid, dtype=bool)
    a, b = q_hat[m], q[m]
    nan = float("nan")
    if a.size < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return {"pearson": nan, "spearman": nan}
    p = float(stats.pearsonr(a, b)[0])
    s = float(stats.spearmanr(a, b)[0])
    return {"pearson": p if math.isfinite(p) else nan, "spearman": s if math.isfinite(s) else nan}
