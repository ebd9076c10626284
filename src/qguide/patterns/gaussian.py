"""Gaussian sampling with a coarse grid (paper Step 4, Eqs. 6-7).

Given an importance map Q (or Q-hat), spend a share ``alpha`` of the budget on a square grid,
zero Q at the grid pixels, then repeat until the budget is spent: pick the global maximum of Q and
multiply Q around it by ``k(x, y) = 1 - exp(-(x^2 + y^2) / (2 sigma^2))`` (Eq. 6) on a window of
side ``2 * round(2.5 sigma) + 1`` (Eq. 7). Ties are broken by the lowest flat (row-major) index,
exactly as ``numpy.argmax`` does.

:func:`gaussian_sampling_reference` is the plain specification; :func:`gaussian_sampling` is the
fast kernel that must produce exactly the same picks in the same order: a Numba loop that keeps
the maxima of 16x8 tiles and of tile-row bands, rescanning only the tiles whose argmax the
attenuation window covered, instead of an ``argmax`` over the whole map per pick.
:func:`gaussian_sampling_batch` runs it on several maps in a thread pool (the kernel releases
the GIL).
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from qguide.patterns._checks import check_budget, check_map, check_sigma, check_grid_fraction
from qguide.patterns.grid import grid_points

try:  # numba is a declared dependency; without it the plain reference is used
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    njit = None
    HAVE_NUMBA = False

# Tile size of the max hierarchy of the fast kernel (pixels -> 2-D tiles -> tile-row bands);
# 8 int64 columns are one 64-byte line of the aligned map. Compile-time constants for Numba.
_TILE_H = 16
_TILE_W = 8


def attenuation_kernel(sigma: float) -> np.ndarray:
    """The window ``1 - exp(-(dx^2 + dy^2) / (2 sigma^2))`` of paper Eq. 6.

    Its side is ``2 * round(2.5 * sigma) + 1`` (5, 11, 17 for sigma 1, 2, 3; Python's
    round-half-to-even). The centre is exactly 0, so a picked pixel is never picked again.
    """
    r = int(round(2.5 * sigma))
    d = np.arange(-r, r + 1, dtype=np.float64)
    d2 = d[:, None] ** 2 + d[None, :] ** 2
    return (1.0 - np.exp(-d2 / (2.0 * sigma * sigma))).astype(np.float64)


def _aligned_float64(shape) -> np.ndarray:
    """An uninitialised C-contiguous float64 array starting on a 64-byte (cache-line) boundary."""
    n = int(shape[0]) * int(shape[1])
    buf = np.empty(n + 8, dtype=np.float64)
    off = (-buf.ctypes.data % 64) // 8
    return buf[off : off + n].reshape(shape)


def _prepare(q, budget, sigma, grid_fraction, border, allowed):
    q = check_map(q, "q")
    shape = q.shape
    check_budget(budget, shape)
    check_sigma(sigma)
    check_grid_fraction(grid_fraction)
    if not isinstance(border, (int, np.integer)) or border < 0:
        raise ValueError(f"border must be a non-negative integer, got {border!r}")
    if q.dtype.kind in "iu" or q.dtype in (np.float16, np.float32, np.float64):
        # Same values as the general branch, in fewer passes: the cast to float64 is exact
        # (or rounds like it), fmax turns NaN, -inf and negatives into 0, and +inf is zeroed.
        work = _aligned_float64(shape)
        np.copyto(work, q, casting="unsafe")
        np.fmax(work, 0.0, out=work)
        np.copyto(work, 0.0, where=work == np.inf)
    else:
        work = np.ascontiguousarray(np.where(np.isfinite(q), q, 0.0).astype(np.float64))
        np.maximum(work, 0.0, out=work)
    if border:
        work[:border, :] = 0
        work[-border:, :] = 0
        work[:, :border] = 0
        work[:, -border:] = 0
    if allowed is not None:
        allowed = np.asarray(allowed, dtype=bool)
        if allowed.shape != shape:
            raise ValueError(f"allowed mask is {allowed.shape}, map is {shape}")
        work[~allowed] = 0
    n_grid = int(math.floor(grid_fraction * budget))
    mask = np.zeros(shape, dtype=bool)
    picks: list[int] = []
    if n_grid > 0:
        rows, cols = grid_points(shape, n_grid)
        flat = rows * shape[1] + cols
        mask.flat[flat] = True
        work.flat[flat] = 0.0
        picks.extend(int(i) for i in flat)
    return work, mask, picks


def _fill_shortfall(mask: np.ndarray, picks: list[int], budget: int, original_q: np.ndarray) -> None:
    """Spend the rest of the budget when the attenuated map is exhausted (all zero).

    Deterministic and duplicate-free: the unpicked pixels are taken in decreasing order of the
    original Q (ties by lowest flat index), so pixels with Q > 0 come before pixels with Q = 0.
    """
    need = budget - len(picks)
    if need <= 0:
        return
    q = np.where(np.isfinite(original_q), original_q, 0.0).ravel()
    free = np.flatnonzero(~mask.ravel())
    order = np.lexsort((free, -q[free]))  # primary: -q, secondary: index
    chosen = free[order[:need]]
    mask.flat[chosen] = True
    picks.extend(int(i) for i in chosen)


if HAVE_NUMBA:
    # The max searches below run on the bits of the float64 map read as int64. The map holds
    # only +0.0, -0.0 and positive finite values (_prepare clips at 0 and removes NaN/inf;
    # the kernel of Eq. 6 lies in [0, 1)), and for non-negative IEEE doubles the int64 order
    # and equality are exactly the float order and equality; -0.0 reads as the most negative
    # int64, below every positive value. So among positive values the argmax and its ties are
    # those of numpy.argmax, and "max <= 0" reads as "max int <= 0". Integer max reductions
    # vectorise (float ones do not, in Numba), which makes tile rescans several times faster.

    @njit(cache=True, nogil=True)
    def _tile_argmax(bits, y0, y1, x0, x1):  # pragma: no cover - compiled
        """Max of ``bits[y0:y1, x0:x1]`` and the row and column of its lowest flat index.

        Row maxima are vectorised reductions; the first row reaching the overall max (strict
        ``>`` over the rows in order) is scanned for its first column equal to it.
        """
        W = bits.shape[1]
        best = np.iinfo(np.int64).min
        brow = y0
        if x1 - x0 == _TILE_W:  # full-width tile: a fixed trip count that LLVM vectorises
            for yy in range(y0, y1):
                row = bits[yy, x0 : x0 + _TILE_W]
                m = row[0]
                for k in range(1, _TILE_W):
                    v = row[k]
                    m = v if v > m else m
                if m > best:
                    best = m
                    brow = yy
        else:
            for yy in range(y0, y1):
                m = bits[yy, x0]
                for xx in range(x0 + 1, x1):
                    v = bits[yy, xx]
                    m = v if v > m else m
                if m > best:
                    best = m
                    brow = yy
        col = x0
        for xx in range(x0, x1):
            if bits[brow, xx] == best:
                col = xx
                break
        return best, brow, col

    @njit(cache=True, nogil=True)
    def _band_argmax(tmax, tidx, ty):  # pragma: no cover - compiled
        """Max over the tiles of tile-row ``ty``; ties go to the lowest flat pixel index."""
        ntx = tmax.shape[1]
        best = tmax[ty, 0]
        for tx in range(1, ntx):
            v = tmax[ty, tx]
            best = v if v > best else best
        big = np.iinfo(np.int64).max
        bi = big
        for tx in range(ntx):
            c = tidx[ty, tx] if tmax[ty, tx] == best else big
            bi = c if c < bi else bi
        return best, bi

    @njit(cache=True, nogil=True)
    def _first_band(bmax):  # pragma: no cover - compiled
        """Index of the first band holding the overall max (bands are row ranges, in order)."""
        best = bmax[0]
        for ty in range(1, bmax.shape[0]):
            v = bmax[ty]
            best = v if v > best else best
        for ty in range(bmax.shape[0]):
            if bmax[ty] == best:
                return ty
        return 0

    @njit(cache=True, nogil=True)
    def _greedy_numba(work, kern, n_steps):  # pragma: no cover - compiled
        """The greedy loop of :func:`gaussian_sampling_reference` on a prepared ``work`` map.

        ``work`` (C-contiguous float64, values >= 0) is modified in place; at most ``n_steps``
        flat indices are returned, in pick order (fewer when the map is exhausted, i.e. its max
        is <= 0). Instead of a full ``argmax`` per pick it keeps a two-level max hierarchy:

        * level 1: 2-D tiles of ``th x tw`` pixels keep their max and its lowest flat index;
        * level 2: each tile-row (a band of whole rows) keeps the max over its tiles, ties by
          lowest flat index.

        The global argmax is in the first band holding the max (bands are row ranges, in
        order). Attenuation (Eq. 6) only lowers values (the kernel lies in [0, 1)), so a tile
        or band whose argmax pixel lies outside the window keeps it; only those whose argmax
        the window covers are recomputed. The window products are the reference's float64
        multiplications, then the pick is set to 0, so every value is bit-identical.
        """
        th = _TILE_H
        tw = _TILE_W
        H, W = work.shape
        bits = work.view(np.int64)
        r = kern.shape[0] // 2
        nty = (H + th - 1) // th
        ntx = (W + tw - 1) // tw
        tmax = np.empty((nty, ntx), dtype=np.int64)
        tidx = np.empty((nty, ntx), dtype=np.int64)
        trow = np.empty((nty, ntx), dtype=np.int64)  # row and column of tidx (no divisions)
        tcol = np.empty((nty, ntx), dtype=np.int64)
        bmax = np.empty(nty, dtype=np.int64)
        bidx = np.empty(nty, dtype=np.int64)
        for ty in range(nty):
            for tx in range(ntx):
                m, ay, ax = _tile_argmax(bits, ty * th, min(H, ty * th + th), tx * tw, min(W, tx * tw + tw))
                tmax[ty, tx] = m
                tidx[ty, tx] = ay * W + ax
                trow[ty, tx] = ay
                tcol[ty, tx] = ax
            m, i = _band_argmax(tmax, tidx, ty)
            bmax[ty] = m
            bidx[ty] = i
        out = np.empty(n_steps, dtype=np.int64)
        n = 0
        while n < n_steps:
            tb = _first_band(bmax)
            if bmax[tb] <= 0:  # the float max is <= 0: the map is exhausted
                break
            idx = bidx[tb]
            y = idx // W
            x = idx - y * W
            y0 = max(0, y - r)
            y1 = min(H, y + r + 1)
            x0 = max(0, x - r)
            x1 = min(W, x + r + 1)
            nx = x1 - x0
            kx0 = x0 - x + r
            for yy in range(y0, y1):
                wrow = work[yy, x0:x1]
                krow = kern[yy - y + r, kx0 : kx0 + nx]
                k = 0
                while k + 4 <= nx:  # element-wise products, in chunks the SLP pass vectorises
                    wrow[k] *= krow[k]
                    wrow[k + 1] *= krow[k + 1]
                    wrow[k + 2] *= krow[k + 2]
                    wrow[k + 3] *= krow[k + 3]
                    k += 4
                while k < nx:
                    wrow[k] *= krow[k]
                    k += 1
            work[y, x] = 0.0
            out[n] = idx
            n += 1
            for ty in range(y0 // th, (y1 - 1) // th + 1):
                by = bidx[ty] // W
                bx = bidx[ty] - by * W
                band_hit = y0 <= by < y1 and x0 <= bx < x1
                for tx in range(x0 // tw, (x1 - 1) // tw + 1):
                    ay = trow[ty, tx]
                    ax = tcol[ty, tx]
                    if y0 <= ay < y1 and x0 <= ax < x1:
                        m, ay, ax = _tile_argmax(bits, ty * th, min(H, ty * th + th), tx * tw, min(W, tx * tw + tw))
                        tmax[ty, tx] = m
                        tidx[ty, tx] = ay * W + ax
                        trow[ty, tx] = ay
                        tcol[ty, tx] = ax
                if band_hit:
                    m, i = _band_argmax(tmax, tidx, ty)
                    bmax[ty] = m
                    bidx[ty] = i
        return out[:n]


def gaussian_sampling_reference(
    q: np.ndarray,
    budget: int,
    sigma: float,
    grid_fraction: float = 0.05,
    border: int = 0,
    allowed: np.ndarray | None = None,
    return_order: bool = False,
):
    """Plain greedy Gaussian sampling: the specification of :func:`gaussian_sampling`.

    Parameters
    ----------
    q : ndarray, shape (H, W)
        Importance map (Q or Q-hat), non-negative; NaN counts as 0.
    budget : int
        Exact number of samples B, ``1 <= B <= H*W``.
    sigma : float
        Width of the attenuation kernel (Eq. 6), > 0.
    grid_fraction : float
        Share alpha of the budget spent on a coarse square grid first, in [0, 1).
        ``floor(alpha * B)`` grid samples.
    border : int
        Width of a frame border where Q is zeroed first (the reference uses 8 for generated maps).
    allowed : ndarray of bool, optional
        Pixels that may be picked by the greedy loop (Q is zeroed elsewhere).
    return_order : bool
        Also return the flat indices in the order they were picked.

    Returns
    -------
    mask : ndarray of bool, shape (H, W)
        Exactly ``budget`` True pixels.
    order : ndarray of int64, optional
        Flat indices in pick order (grid first, then greedy, then any deterministic fill).

    Notes
    -----
    Each greedy step takes ``argmax`` over the whole map (lowest flat index on ties) and stops
    early when the maximum is 0: the map is exhausted and the remaining budget is filled by
    decreasing original Q, never duplicating a pixel (the reference code's argmax wrapped into
    padding and made duplicates here).
    """
    work, mask, picks = _prepare(q, budget, sigma, grid_fraction, border, allowed)
    H, W = work.shape
    kern = attenuation_kernel(sigma)
    r = kern.shape[0] // 2
    while len(picks) < budget:
        idx = int(np.argmax(work))
        if work.flat[idx] <= 0.0:
            break
        y, x = divmod(idx, W)
        y0, y1 = max(0, y - r), min(H, y + r + 1)
        x0, x1 = max(0, x - r), min(W, x + r + 1)
        work[y0:y1, x0:x1] *= kern[y0 - y + r : y1 - y + r, x0 - x + r : x1 - x + r]
        work[y, x] = 0.0
        mask[y, x] = True
        picks.append(idx)
    _fill_shortfall(mask, picks, budget, q if allowed is None else np.where(allowed, q, 0.0))
    order = np.asarray(picks, dtype=np.int64)
    return (mask, order) if return_order else mask


def gaussian_sampling(
    q: np.ndarray,
    budget: int,
    sigma: float,
    grid_fraction: float = 0.05,
    border: int = 0,
    allowed: np.ndarray | None = None,
    return_order: bool = False,
):
    """Gaussian sampling with a coarse grid (paper Step 4); same picks as the reference.

    See :func:`gaussian_sampling_reference` for parameters and semantics. This is the entry
    point the rest of qguide uses; a fast kernel may replace the body as long as the picks and
    their order are identical. With numba (a declared dependency) the greedy loop runs in a
    compiled kernel that keeps tile and band maxima (:func:`_greedy_numba`) instead of a full
    ``argmax`` per pick; the window products are the same float64 multiplications in the same
    order, so the values, and hence the picks, are bit-identical.

    Examples
    --------
    >>> import numpy as np
    >>> q = np.random.default_rng(0).random((40, 60))
    >>> int(gaussian_sampling(q, 50, sigma=2.0).sum())
    50
    """
    if not HAVE_NUMBA:  # pragma: no cover - numba is a declared dependency
        return gaussian_sampling_reference(q, budget, sigma, grid_fraction, border, allowed, return_order)
    work, mask, picks = _prepare(q, budget, sigma, grid_fraction, border, allowed)
    need = budget - len(picks)
    order = np.asarray(picks, dtype=np.int64)
    if need > 0:
        greedy = _greedy_numba(work, attenuation_kernel(sigma), need)
        mask.flat[greedy] = True
        order = np.concatenate((order, greedy))
        if greedy.size < need:  # exhausted map: the shared deterministic fill
            picks = order.tolist()
            _fill_shortfall(mask, picks, budget, q if allowed is None else np.where(allowed, q, 0.0))
            order = np.asarray(picks, dtype=np.int64)
    return (mask, order) if return_order else mask


def gaussian_sampling_batch(
    qs,
    budget: int,
    sigma: float,
    grid_fraction: float = 0.05,
    border: int = 0,
    allowed: np.ndarray | None = None,
    workers: int | None = None,
) -> list[np.ndarray]:
    """:func:`gaussian_sampling` of several maps in a thread pool; masks in input order.

    Parameters
    ----------
    qs : sequence of (H, W) arrays, or ndarray of shape (N, H, W)
        Importance maps; they need not share a shape (unless ``allowed`` is given).
    budget, sigma, grid_fraction, border, allowed
        As for :func:`gaussian_sampling` (Eqs. 6-7), the same for every map.
    workers : int, optional
        Number of threads, default ``os.cpu_count()``. The compiled kernel releases the GIL, so
        the maps are processed in parallel; the result equals the sequential calls.

    Returns
    -------
    list of ndarray of bool
        One mask with exactly ``budget`` samples per map.
    """
    maps = list(qs)
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    workers = min(int(workers), max(1, len(maps)))

    def one(q):
        return gaussian_sampling(q, budget, sigma, grid_fraction, border, allowed)

    if workers == 1 or len(maps) <= 1:
        return [one(q) for q in maps]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(one, maps))
