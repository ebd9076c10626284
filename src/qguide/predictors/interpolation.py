"""Predictors that need no training: linear (Delaunay) and nearest-neighbour interpolation.

The paper builds Q maps for linear interpolation too (Fig. 3); it runs anywhere and makes the
whole method usable without a GPU.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay, QhullError, cKDTree

from qguide.predictors.base import Predictor


def _grid_points(h: int, w: int) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    return np.column_stack([yy.ravel(), xx.ravel()]).astype(np.float64)


def nearest_interpolate(sparse: np.ndarray) -> np.ndarray:
    """Fill every pixel with the depth of the nearest sample (Euclidean; ties by sample order).

    Returns zeros when there is no sample.
    """
    h, w = sparse.shape
    pts = np.argwhere(sparse > 0)
    if pts.shape[0] == 0:
        return np.zeros((h, w), dtype=np.float32)
    vals = sparse[pts[:, 0], pts[:, 1]]
    _, idx = cKDTree(pts).query(_grid_points(h, w), k=1)
    return vals[idx].reshape(h, w).astype(np.float32)


def linear_interpolate(sparse: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation on the Delaunay triangulation of the samples.

    Inside the convex hull of the samples each pixel gets the barycentric blend of its
    triangle's three depths; outside the hull (and for fewer than 3 or collinear samples) the
    nearest sample's depth is used.

    Parameters
    ----------
    sparse : ndarray, shape (H, W)
        Depth at sampled pixels (> 0), 0 elsewhere.

    Returns
    -------
    ndarray, shape (H, W), float32
    """
    h, w = sparse.shape
    pts = np.argwhere(sparse > 0)
    n = pts.shape[0]
    if n < 3:
        return nearest_interpolate(sparse)
    vals = sparse[pts[:, 0], pts[:, 1]].astype(np.float64)
    try:
        tri = Delaunay(pts.astype(np.float64))
    except QhullError:
        return nearest_interpolate(sparse)
    grid = _grid_points(h, w)
    simplex = tri.find_simplex(grid)
    out = np.empty(h * w, dtype=np.float64)
    inside = simplex >= 0
    s = simplex[inside]
    T = tri.transform[s]  # (M, 3, 2): inverse affine map and offset
    delta = grid[inside] - T[:, 2]
    bary2 = np.einsum("mij,mj->mi", T[:, :2], delta)
    bary = np.column_stack([bary2, 1.0 - bary2.sum(axis=1)])
    out[inside] = np.einsum("mi,mi->m", bary, vals[tri.simplices[s]])
    if not inside.all():
        _, idx = cKDTree(pts).query(grid[~inside], k=1)
        out[~inside] = vals[idx]
    return out.reshape(h, w).astype(np.float32)


class LinearInterpolation(Predictor):
    """Delaunay linear interpolation with nearest fill outside the hull (ignores RGB)."""

    name = "linear"

    def predict(self, rgb, sparse):
        _, sparse = self.check_batch(rgb, sparse)
        return np.stack([linear_interpolate(s) for s in sparse])


class NearestInterpolation(Predictor):
    """Nearest-sample interpolation (ignores RGB)."""

    name = "nearest"

    def predict(self, rgb, sparse):
        _, sparse = self.check_batch(rgb, sparse)
        return np.stack([nearest_interpolate(s) for s in sparse])
