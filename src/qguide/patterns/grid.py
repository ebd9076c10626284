"""Evenly spaced square grid pattern (paper Sec. 5, "grid")."""

from __future__ import annotations

import math

import numpy as np

from qguide.patterns._checks import check_budget, check_shape
from qguide.patterns.constraints import check_constraints, SensorConstraints, Tracker, farthest_fill, finish


def _lattice_dims(h: int, w: int, budget: int) -> tuple[int, int]:
    """Rows x cols of a near-square lattice with at least ``budget`` points."""
    spacing = math.sqrt(h * w / budget)
    nr = min(h, max(1, int(round(h / spacing))))
    nc = min(w, max(1, int(math.ceil(budget / nr))))
    while nr * nc < budget:
        if nr < h and (nc >= w or h / nr >= w / nc):
            nr += 1
        else:
            nc += 1
        nc = min(nc, w)
        nr = min(nr, h)
    return nr, nc


def grid_points(shape, budget: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of exactly ``budget`` evenly spaced grid points, row-major.

    A lattice of ``nr x nc >= budget`` cell centres (cells of equal size, spacing about
    ``sqrt(H*W/B)`` in both directions) is laid over the frame; when it has more points than the
    budget, the surplus is removed at evenly spread positions of the row-major order, so the
    pattern stays uniform and exactly ``budget`` points remain.
    """
    h, w = check_shape(shape)
    budget = check_budget(budget, (h, w))
    nr, nc = _lattice_dims(h, w, budget)
    rows = np.floor((np.arange(nr) + 0.5) * h / nr).astype(np.int64)
    cols = np.floor((np.arange(nc) + 0.5) * w / nc).astype(np.int64)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    rr, cc = rr.ravel(), cc.ravel()
    n = rr.size
    if n > budget:
        keep = np.floor((np.arange(budget) + 0.5) * n / budget).astype(np.int64)
        rr, cc = rr[keep], cc[keep]
    return rr, cc


def grid_pattern(shape, budget: int, constraints: SensorConstraints | None = None) -> np.ndarray:
    """Boolean mask with exactly ``budget`` samples on an evenly spaced square lattice.

    Parameters
    ----------
    shape : (int, int)
        Frame size (H, W).
    budget : int
        Number of samples B, ``1 <= B <= H*W``.
    constraints : SensorConstraints, optional
        Sensor limits: the points of :func:`grid_points` (row-major) that are feasible are kept,
        and the rest of the budget is topped up by farthest-point sampling among feasible pixels
        (then repaired over rows and bands, or refused).

    Returns
    -------
    ndarray of bool, shape (H, W)
        Exactly ``budget`` True, satisfying ``constraints``.

    Raises
    ------
    ConfigError
        Bad shape or budget (a PatternTypeError, also a TypeError, for wrong types), or
        constraints that make the budget infeasible.

    References
    ----------
    Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022, Sec. 5 (grid baseline).

    Examples
    --------
    >>> int(grid_pattern((10, 20), 7).sum())
    7
    """
    h, w = check_shape(shape)
    check_constraints(constraints)
    if constraints is None:
        rr, cc = grid_points((h, w), budget)
        mask = np.zeros((h, w), dtype=bool)
        mask[rr, cc] = True
        return mask
    budget = constraints.validate((h, w), budget)
    tr = Tracker(constraints, (h, w))
    rr, cc = grid_points((h, w), budget)
    tr.accept_in_order(rr * w + cc, budget)
    farthest_fill(tr, budget)
    return finish(tr, budget, None, "grid")
