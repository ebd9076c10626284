"""Uniform random pattern (paper Sec. 3, the neutral pattern s_r of Eq. 4)."""

from __future__ import annotations

import numpy as np

from qguide.patterns._checks import check_budget, check_shape


def as_generator(rng) -> np.random.Generator:
    """Accept a Generator or an integer seed; refuse ``None`` so every draw has an explicit seed."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None:
        raise TypeError("an explicit rng (numpy Generator or integer seed) is required")
    return np.random.default_rng(rng)


def random_pattern(shape, budget: int, rng, region: np.ndarray | None = None) -> np.ndarray:
    """Boolean mask of ``budget`` pixels drawn uniformly without replacement.

    Parameters
    ----------
    shape : (int, int)
        Frame size (H, W).
    budget : int
        Number of samples B.
    rng : numpy.random.Generator or int
        Source of randomness (explicit, for reproducibility).
    region : ndarray of bool, optional
        Draw only inside this mask (the reference draws Q-map patterns inside the valid region).

    Returns
    -------
    ndarray of bool, shape (H, W), exactly ``budget`` True.
    """
    h, w = check_shape(shape)
    rng = as_generator(rng)
    if region is None:
        budget = check_budget(budget, (h, w))
        idx = rng.choice(h * w, size=budget, replace=False)
    else:
        region = np.asarray(region, dtype=bool)
        if region.shape != (h, w):
            raise ValueError(f"region mask is {region.shape}, frame is {(h, w)}")
        cand = np.flatnonzero(region)
        if cand.size == 0:
            raise ValueError("the sampling region is empty (no valid pixel)")
        budget = check_budget(budget, (h, w), region_size=cand.size)
        idx = cand[rng.choice(cand.size, size=budget, replace=False)]
    mask = np.zeros(h * w, dtype=bool)
    mask[idx] = True
    return mask.reshape(h, w)
