"""Uniform random pattern (paper Sec. 3, the neutral pattern s_r of Eq. 4)."""

from __future__ import annotations

import numpy as np

from qguide.core.errors import ConfigError
from qguide.patterns._checks import PatternTypeError, check_budget, check_mask, check_shape
from qguide.patterns.constraints import check_constraints, _BIG, SensorConstraints, Tracker, finish


def as_generator(rng) -> np.random.Generator:
    """Accept a Generator or an integer seed; refuse ``None`` so every draw has an explicit seed.

    Raises
    ------
    PatternTypeError
        (a TypeError) ``rng`` is None or not something ``numpy.random.default_rng`` accepts.
    """
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None:
        raise PatternTypeError("an explicit rng (numpy Generator or integer seed) is required")
    try:
        return np.random.default_rng(rng)
    except (TypeError, ValueError) as e:
        raise PatternTypeError(f"rng must be a numpy Generator or a non-negative integer seed, got {rng!r} ({e})") from None


def random_pattern(shape, budget: int, rng, region: np.ndarray | None = None,
                   constraints: SensorConstraints | None = None) -> np.ndarray:
    """Boolean mask of ``budget`` pixels drawn uniformly without replacement.

    Parameters
    ----------
    shape : (int, int)
        Frame size (H, W).
    budget : int
        Number of samples B, ``1 <= B <=`` the pixels available.
    rng : numpy.random.Generator or int
        Source of randomness (explicit, for reproducibility).
    region : ndarray of bool, shape (H, W), optional
        Draw only inside this mask (the reference draws Q-map patterns inside the valid region).
    constraints : SensorConstraints, optional
        Sensor limits. The allowed pixels are then visited in a uniformly random order
        (``rng.permutation``) and each is kept if it is still feasible; a maximal set smaller
        than the budget is repaired over rows and bands or refused.

    Returns
    -------
    ndarray of bool, shape (H, W)
        Exactly ``budget`` True, inside ``region`` and satisfying ``constraints``.

    Raises
    ------
    PatternTypeError
        (a TypeError) ``rng`` missing, or an argument of the wrong type.
    ConfigError
        Bad shape or budget, a region of the wrong shape or with fewer than ``budget`` pixels,
        or constraints that make the budget infeasible.

    Notes
    -----
    Without constraints the draw is ``rng.choice(n, B, replace=False)``; with constraints
    (even ``SensorConstraints()`` with none active) it is a feasibility-filtered
    ``rng.permutation``, so the two use the random stream differently and give different
    (equally uniform) patterns for the same seed.

    References
    ----------
    Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022, Sec. 3 (Eq. 4).

    Examples
    --------
    >>> int(random_pattern((10, 20), 7, rng=0).sum())
    7
    """
    h, w = check_shape(shape)
    rng = as_generator(rng)
    check_constraints(constraints)
    if region is not None:
        region = check_mask(region, "region", (h, w))
    if constraints is not None:
        budget = constraints.validate((h, w), budget, region=region)
        tr = Tracker(constraints, (h, w), region=region)
        cand = np.flatnonzero(tr.allowed)
        order = cand[rng.permutation(cand.size)]
        tr.accept_in_order(order, budget)
        priority = np.full(h * w, _BIG, dtype=np.int64)
        priority[order] = np.arange(order.size)
        return finish(tr, budget, priority, "random")
    if region is None:
        budget = check_budget(budget, (h, w))
        idx = rng.choice(h * w, size=budget, replace=False)
    else:
        cand = np.flatnonzero(region)
        if cand.size == 0:
            raise ConfigError("the sampling region is empty (no valid pixel)")
        budget = check_budget(budget, (h, w), region_size=cand.size)
        idx = cand[rng.choice(cand.size, size=budget, replace=False)]
    mask = np.zeros(h * w, dtype=bool)
    mask[idx] = True
    return mask.reshape(h, w)
