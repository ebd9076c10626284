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


def _triangulate(sparse: np.ndarray):
    """Delaunay triangulation of the samples: (tri, points, values), or (None, ...) when the
    samples are fewer than 3 or collinear (then nearest interpolation is used)."""
    pts = np.argwhere(sparse > 0)
    vals = sparse[pts[:, 0], pts[:, 1]].astype(np.float64)
    if pts.shape[0] < 3:
        return None, pts, vals
    try:
        return Delaunay(pts.astype(np.float64)), pts, vals
    except QhullError:
        return None, pts, vals


def linear_interpolate_reference(sparse: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation on the Delaunay triangulation of the samples (plain version).

    The specification of :func:`linear_interpolate`, which rasterises the triangles with a
    compiled kernel instead of locating every pixel with ``Delaunay.find_simplex``.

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
    tri, pts, vals = _triangulate(sparse)
    if tri is None:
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


try:
    from numba import njit
except ImportError:  # pragma: no cover
    njit = None

if njit is not None:

    @njit(cache=True, nogil=True)
    def _raster(pts, vals, simplices, h, w, out):  # pragma: no cover - compiled
        eps = 1e-9
        for t in range(simplices.shape[0]):
            a, b, c = simplices[t, 0], simplices[t, 1], simplices[t, 2]
            ya, xa, yb, xb, yc, xc = pts[a, 0], pts[a, 1], pts[b, 0], pts[b, 1], pts[c, 0], pts[c, 1]
            det = (yb - yc) * (xa - xc) + (xc - xb) * (ya - yc)
            if det == 0.0:
                continue
            r0 = int(max(0.0, np.ceil(min(ya, yb, yc))))
            r1 = int(min(h - 1.0, np.floor(max(ya, yb, yc))))
            c0 = int(max(0.0, np.ceil(min(xa, xb, xc))))
            c1 = int(min(w - 1.0, np.floor(max(xa, xb, xc))))
            va, vb, vc = vals[a], vals[b], vals[c]
            for r in range(r0, r1 + 1):
                for col in range(c0, c1 + 1):
                    l1 = ((yb - yc) * (col - xc) + (xc - xb) * (r - yc)) / det
                    l2 = ((yc - ya) * (col - xc) + (xa - xc) * (r - yc)) / det
                    l3 = 1.0 - l1 - l2
                    if l1 >= -eps and l2 >= -eps and l3 >= -eps:
                        out[r * w + col] = l1 * va + l2 * vb + l3 * vc


def linear_interpolate(sparse: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation on the Delaunay triangulation of the samples.

    Inside the convex hull each pixel gets the barycentric blend of its triangle's three
    depths, outside it (and for fewer than 3 or collinear samples) the nearest sample's depth.
    The triangles are rasterised by a compiled kernel (each pixel visited by the triangles whose
    bounding box holds it); the result equals :func:`linear_interpolate_reference` up to
    floating-point rounding (pixels on a shared edge take either triangle's identical value).

    Parameters
    ----------
    sparse : ndarray, shape (H, W)
        Depth at sampled pixels (> 0), 0 elsewhere.

    Returns
    -------
    ndarray, shape (H, W), float32
    """
    if njit is None:
        return linear_interpolate_reference(sparse)
    h, w = sparse.shape
    tri, pts, vals = _triangulate(sparse)
    if tri is None:
        return nearest_interpolate(sparse)
    out = np.full(h * w, np.nan)
    _raster(tri.points, vals, tri.simplices.astype(np.int64), h, w, out)
    outside = np.isnan(out)
    if outside.any():
        grid = np.argwhere(outside.reshape(h, w)).astype(np.float64)
        _, idx = cKDTree(pts).query(grid, k=1)
        out[outside] = vals[idx]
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
