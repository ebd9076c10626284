"""Gaussian sampling with a coarse grid (paper Step 4, Eqs. 6-7), with optional sensor constraints.

Given an importance map Q (or Q-hat), spend a share ``alpha`` of the budget on a square grid,
zero Q at the grid pixels, then repeat until the budget is spent: pick the global maximum of Q and
multiply Q around it by ``k(x, y) = 1 - exp(-(x^2 + y^2) / (2 sigma^2))`` (Eq. 6) on a window of
side ``2 * round(2.5 sigma) + 1`` (Eq. 7). Ties are broken by the lowest flat (row-major) index,
exactly as ``numpy.argmax`` does.

With :class:`~qguide.patterns.constraints.SensorConstraints` the constraints act *inside* the
greedy loop: a maximum that is not feasible is set to 0 (no attenuation, no sample) and the next
maximum is taken; the grid share keeps its feasible points and the shortfall fill and its repair
respect them too.

:func:`gaussian_sampling_reference` is the plain specification (one ``argmax`` over the whole map
per pick); :func:`gaussian_sampling` is the entry point, a fast kernel that must make exactly the
same picks in the same order, with or without constraints: a Numba loop that keeps the maxima of
8-pixel lines, 16x8 tiles, 16x128 groups and 16-row bands, recomputing only those whose argmax the
attenuation window (or a rejected maximum) touched. Both share :func:`_setup` (checks, the working
map, the grid share) and :func:`_complete` (the fill). :func:`gaussian_sampling_batch` runs the
fast version on several maps in a thread pool (the kernel releases the GIL).
"""

from __future__ import annotations

import functools
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from qguide.core.errors import ConfigError
from qguide.patterns._checks import (
    PatternTypeError,
    check_border,
    check_budget,
    check_count,
    check_grid_fraction,
    check_map,
    check_mask,
    check_shape,
    check_sigma,
    count_invalid,
    raise_invalid,
)
from qguide.patterns.constraints import check_constraints, SensorConstraints, Tracker, _feasible, _take, finish
from qguide.patterns.grid import grid_points

try:  # numba is a declared dependency; without it the plain reference is used
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    njit = None
    HAVE_NUMBA = False

#: Largest window radius :func:`attenuation_kernel` builds without a frame shape (sigma ~ 410).
MAX_FREE_RADIUS = 1024


def window_radius(sigma: float) -> int:
    """``round(2.5 * sigma)``: the half-side of the window of Eq. 7 (Python's round-half-to-even).

    Saturates at ``2**62`` (sigma ~ 1.8e18 and beyond, including a product that overflows to
    infinity) so that the frame cap of :func:`window_radii` always applies.
    """
    x = 2.5 * check_sigma(sigma)
    return int(round(x)) if x < 2.0**62 else 2**62


def window_radii(sigma: float, shape) -> tuple[int, int]:
    """The radii ``(ry, rx)`` of the window of Eq. 7 that an (H, W) frame can use.

    A window centred inside the frame reaches at most ``H - 1`` rows and ``W - 1`` columns from its
    centre, and the window is only ever applied within the frame (clipped at its edges), so
    ``ry = min(round(2.5 sigma), H - 1)`` and ``rx = min(round(2.5 sigma), W - 1)`` give exactly
    the same products as the full window: a window wider than the frame is the same as one
    truncated at the frame. This bounds the kernel's memory by about 4 H W values for any sigma.
    """
    h, w = check_shape(shape)
    r = window_radius(sigma)
    return min(r, h - 1), min(r, w - 1)


def _kernel_into(out: np.ndarray, sigma: float, ry: int, rx: int) -> np.ndarray:
    """Write ``1 - exp(-(dy^2 + dx^2) / (2 sigma^2))`` for ``|dy| <= ry, |dx| <= rx`` into ``out``.

    In place, one (2 ry + 1, 2 rx + 1) array at a time; the same float64 operations in the same
    order as the expression of Eq. 6, so the values are bit-identical to it. The centre is set to
    exactly 0 (what the formula gives, except for a sigma so small that ``2 sigma^2`` underflows
    to 0 and ``0 / 0`` would make it NaN; the window is then that single pixel).
    """
    dy = np.arange(-ry, ry + 1, dtype=np.float64)
    dx = np.arange(-rx, rx + 1, dtype=np.float64)
    np.add(dy[:, None] ** 2, dx[None, :] ** 2, out=out)
    np.negative(out, out=out)
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(out, 2.0 * sigma * sigma, out=out)
    np.exp(out, out=out)
    np.subtract(1.0, out, out=out)
    out[ry, rx] = 0.0
    return out


def attenuation_kernel(sigma: float, shape=None) -> np.ndarray:
    """The window ``1 - exp(-(dx^2 + dy^2) / (2 sigma^2))`` of paper Eq. 6.

    Parameters
    ----------
    sigma : float
        Attenuation width, > 0.
    shape : (int, int), optional
        The frame the window is applied in. Given, the window is cut to the offsets the frame can
        reach (:func:`window_radii`): ``(2 ry + 1, 2 rx + 1)``, exactly equivalent inside the
        frame, never larger than about twice the frame in each direction whatever sigma is.

    Returns
    -------
    ndarray of float64, shape (2 r + 1, 2 r + 1) or (2 ry + 1, 2 rx + 1)
        Side ``2 * round(2.5 * sigma) + 1`` (Eq. 7: 5, 11, 17 for sigma 1, 2, 3; Python's
        round-half-to-even). The centre is exactly 0, so a picked pixel is never picked again.

    Raises
    ------
    ConfigError
        Bad sigma; or, without ``shape``, a radius above :data:`MAX_FREE_RADIUS` (pass the frame's
        shape to get the part of such a window that a frame uses).

    References
    ----------
    Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022, Eqs. 6-7.
    """
    sigma = check_sigma(sigma)
    if shape is None:
        r = window_radius(sigma)
        if r > MAX_FREE_RADIUS:
            raise ConfigError(f"sigma {sigma:g} gives a {2 * r + 1}-px window; pass the frame shape to cut it to the frame")
        ry = rx = r
    else:
        ry, rx = window_radii(sigma, shape)
    return _kernel_into(np.empty((2 * ry + 1, 2 * rx + 1)), sigma, ry, rx)


@functools.lru_cache(maxsize=16)
def _kernel_table(sigma: float, ry: int, rx: int) -> np.ndarray:
    """The window of Eq. 6 padded with 1.0 for the fast kernel's 8-pixel line products.

    Cached per (sigma, radii), i.e. per frame size and sigma of a stream: never write into it
    (it stays writeable only because the compiled kernel's signature takes a plain array).

    ``table[ky, 8 + j] = kern[ky, j]`` for ``0 <= j < 2 rx + 1`` and 1.0 elsewhere, with
    ``nl * 8 + 8`` columns, ``nl = (2 rx + 1 + 14) // 8`` (the most 8-pixel lines a window row
    covers). A line whose first pixel lies ``a`` columns right of the window's first line start
    reads 8 consecutive entries from ``8 * (line - first line) + 8 - a``; entries outside the
    window are 1.0 and ``x * 1.0 == x`` exactly, so only the window's own factors change pixels.
    """
    nx = 2 * rx + 1
    nl = (nx + 14) // 8
    table = np.ones((2 * ry + 1, nl * 8 + 8), dtype=np.float64)
    _kernel_into(table[:, 8 : 8 + nx], sigma, ry, rx)
    return table


def _aligned_float64(shape) -> np.ndarray:
    """An uninitialised C-contiguous float64 array starting on a 64-byte (cache-line) boundary."""
    n = int(shape[0]) * int(shape[1])
    buf = np.empty(n + 8, dtype=np.float64)
    off = (-buf.ctypes.data % 64) // 8
    return buf[off : off + n].reshape(shape)


_scratch = threading.local()


def _workspace(H: int, Wp: int):
    """This thread's reusable buffers of the fast kernel: the (H, Wp) map and the line maxima.

    A frame is sampled in a few milliseconds, and allocating ~8 MB of fresh pages per call
    (1280x760) costs a noticeable share of that in page faults; each thread keeps the largest
    buffers it has needed (one frame's worth) and hands out aligned views of them.
    """
    need = H * Wp + 8
    buf = getattr(_scratch, "work", None)
    if buf is None or buf.size < need:
        buf = _scratch.work = np.empty(need, dtype=np.float64)
    off = (-buf.ctypes.data % 64) // 8
    work = buf[off : off + H * Wp].reshape(H, Wp)
    nl = ((H + 15) // 16) * (Wp // 8) * 16
    lbuf = getattr(_scratch, "lmax", None)
    if lbuf is None or lbuf.size < nl:
        lbuf = _scratch.lmax = np.empty(nl, dtype=np.float64)
    return work, lbuf[:nl].reshape((H + 15) // 16, Wp // 8, 16)


@functools.lru_cache(maxsize=16)
def _grid_points(shape: tuple[int, int], n: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~qguide.patterns.grid.grid_points`, cached per frame size and grid share (read-only)."""
    rows, cols = grid_points(shape, n)
    rows.flags.writeable = False
    cols.flags.writeable = False
    return rows, cols


@dataclass
class _Sampling:
    """The state shared by the reference loop and the fast kernel (see :func:`_setup`).

    ``work`` is the (H, W) working map (a view into ``full``, the padded (H, Wp) buffer of the fast
    kernel, when ``padded``). Without constraints the picks so far are ``mask`` and the chunks of
    ``order``; with constraints they live in ``tracker`` (``tracker.picks``, ``tracker.occ``).
    """

    q: np.ndarray
    budget: int
    allowed: np.ndarray | None
    work: np.ndarray
    full: np.ndarray
    tracker: Tracker | None
    mask: np.ndarray | None
    order: list
    rebuild: object = None  # with a ``fill`` map: makes the original map again for the fill order

    def original(self) -> np.ndarray:
        """The prepared map before the greedy loop (``q``, or the ``fill`` map made again)."""
        return self.q if self.rebuild is None else self.rebuild()

    @property
    def n_picked(self) -> int:
        if self.tracker is not None:
            return len(self.tracker)
        return sum(int(c.size) for c in self.order)


def _setup(q, budget, sigma, grid_fraction, border, allowed, constraints, padded: bool, fill=None) -> _Sampling:
    """Checks, the working copy of Q, and the coarse grid share (paper Step 4).

    With ``fill`` (fast kernel only), ``q`` is the frame's (H, W) and ``fill(view)`` writes the
    map (float64, finite, >= 0: the caller guarantees it) straight into the workspace.

    The working map is Q as float64 with the border and the pixels outside ``allowed`` (and
    outside the constraints' ROI / range masks) set to 0, and the grid pixels zeroed after the
    grid share ``floor(alpha * B)`` took them (those that are allowed and, with constraints,
    feasible). With ``padded`` it is the (H, Wp) array of the fast kernel (``Wp`` = W rounded up
    to a multiple of 8, columns >= W set to -1.0, 64-byte aligned, in this thread's workspace).
    """
    if fill is None:
        q = check_map(q, "q")
        shape = q.shape
    else:
        shape = check_shape(q)
    H, W = shape
    check_sigma(sigma)
    alpha = check_grid_fraction(grid_fraction)
    border = check_border(border)
    check_constraints(constraints)
    if allowed is not None:
        allowed = check_mask(allowed, "allowed", shape)
    if constraints is None:
        budget = check_budget(budget, shape, region_size=None if allowed is None else int(np.count_nonzero(allowed)))
        tracker = None
    else:
        budget = constraints.validate(shape, budget, region=allowed)
        tracker = Tracker(constraints, shape, region=allowed)
        allowed = None if tracker.allowed.all() else tracker.allowed
    q, work, full, rebuild = _working_map(q, shape, padded, fill)
    if border:
        work[:border, :] = 0
        work[-border:, :] = 0
        work[:, :border] = 0
        work[:, -border:] = 0
    if allowed is not None:
        work[~allowed] = 0
    n_grid = int(math.floor(alpha * budget))
    mask = None if tracker is not None else np.zeros(shape, dtype=bool)
    order: list = []
    if n_grid > 0:
        rows, cols = _grid_points(shape, n_grid)
        flat = rows * W + cols
        if tracker is not None:
            tracker.accept_in_order(flat, n_grid)
        else:
            if allowed is not None:
                flat = flat[allowed.ravel()[flat]]
            mask.flat[flat] = True
            order.append(flat.astype(np.int64))
        work[rows, cols] = 0.0  # rejected grid points stay out too (constraints are monotone)
    return _Sampling(q, budget, allowed, work, full, tracker, mask, order, rebuild)


def _working_map(q, shape: tuple[int, int], padded: bool, fill):
    """The float64 working copy of Q (checked), or ``fill``'s map: ``(q, work, full, rebuild)`` of :func:`_setup`."""
    H, W = shape
    rebuild = None
    if fill is not None:
        full, _ = _workspace(H, -(-W // 8) * 8)
        full[:, W:] = -1.0
        work = full[:, :W]
        fill(work)

        def rebuild():
            out = np.empty(shape, dtype=np.float64)
            fill(out)
            return out

        q = work
    elif padded and HAVE_NUMBA:
        # One compiled pass: cast, check (no NaN, inf or negative value), padding.
        full, _ = _workspace(H, -(-W // 8) * 8)
        src = q if q.dtype in (np.float32, np.float64) else np.asarray(q, dtype=np.float64)
        raise_invalid(_prepare_lines(src, full, W), "q")
        work = full[:, :W]
    else:
        work = _aligned_float64(shape)
        np.copyto(work, q, casting="unsafe")
        raise_invalid(count_invalid(work), "q")
        full = work
        if padded:
            full, _ = _workspace(H, -(-W // 8) * 8)
            full[:, W:] = -1.0
            full[:, :W] = work
            work = full[:, :W]
    return q, work, full, rebuild


def _fill_order(q: np.ndarray, allowed: np.ndarray | None) -> np.ndarray:
    """All flat indices by decreasing Q (0 outside ``allowed``), ties by the lowest flat index."""
    key = np.asarray(q, dtype=np.float64).ravel()
    if allowed is not None:
        key = np.where(allowed.ravel(), key, 0.0)
    return np.lexsort((np.arange(key.size), -key))


def _complete(s: _Sampling, return_order: bool):
    """Spend what the greedy loop left of the budget (the map is exhausted: its max is 0).

    Deterministic and duplicate-free: the free allowed (with constraints: feasible) pixels are
    taken in decreasing order of the original Q, ties by lowest flat index, so pixels with Q > 0
    come before pixels with Q = 0. With constraints a shortfall after that is repaired over rows
    and bands (:func:`~qguide.patterns.constraints.finish`) or raises ConfigError.
    """
    need = s.budget - s.n_picked
    if s.tracker is not None:
        tr = s.tracker
        priority = None
        if need > 0:
            fill = _fill_order(s.original(), s.allowed)
            tr.accept_in_order(fill, need)
            priority = np.empty(fill.size, dtype=np.int64)
            priority[fill] = np.arange(fill.size)
        mask = finish(tr, s.budget, priority, "importance")
        return (mask, np.asarray(tr.picks, dtype=np.int64)) if return_order else mask
    mask = s.mask
    if need > 0:
        fill = _fill_order(s.original(), s.allowed)
        free = ~mask.ravel()
        if s.allowed is not None:
            free &= s.allowed.ravel()
        chosen = fill[free[fill]][:need]
        mask.flat[chosen] = True
        s.order.append(chosen.astype(np.int64))
    if not return_order:
        return mask
    order = np.concatenate(s.order) if s.order else np.zeros(0, dtype=np.int64)
    return mask, order


_PARAMETERS_DOC = """
    Parameters
    ----------
    q : ndarray, shape (H, W)
        Importance map (Q or Q-hat): integer or float, every value finite and >= 0.
    budget : int
        Exact number of samples B, ``1 <= B <=`` the number of pixels allowed.
    sigma : float
        Width of the attenuation kernel (Eq. 6), > 0. Any finite value is accepted: the window
        (Eq. 7, side ``2 round(2.5 sigma) + 1``) is cut to the offsets the frame can reach
        (:func:`window_radii`), which changes no product, so memory stays within about 4 H W
        values however large sigma is.
    grid_fraction : float
        Share alpha of the budget spent on a coarse square grid first, in [0, 1):
        ``floor(alpha * B)`` grid points (those inside ``allowed`` and, with constraints,
        feasible are kept; the greedy loop spends the rest).
    border : int
        Width of a frame border where Q is zeroed first (the reference uses 8 for generated maps).
    allowed : ndarray of bool, shape (H, W), optional
        The only pixels that may be sampled (by the grid, the greedy loop and the fill); must hold
        at least ``budget`` pixels.
    constraints : SensorConstraints, optional
        Sensor limits, enforced inside the greedy loop (see the module docstring).
    return_order : bool
        Also return the flat indices in the order they were picked.

    Returns
    -------
    mask : ndarray of bool, shape (H, W)
        Exactly ``budget`` True pixels, all inside ``allowed`` and satisfying ``constraints``.
    order : ndarray of int64, optional
        Flat indices in pick order (grid first, then greedy, then the fill and any repair).

    Raises
    ------
    PatternTypeError
        (a TypeError and ConfigError) An argument of the wrong type or dtype.
    DataError
        ``q`` holds NaN, infinite or negative values.
    ConfigError
        A bad budget, sigma, grid fraction, border or mask, or constraints that make the budget
        infeasible.

    References
    ----------
    Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022, Step 4, Eqs. 6-7.
"""


def gaussian_sampling_reference(
    q: np.ndarray,
    budget: int,
    sigma: float,
    grid_fraction: float = 0.05,
    border: int = 0,
    allowed: np.ndarray | None = None,
    constraints: SensorConstraints | None = None,
    return_order: bool = False,
):
    """Plain greedy Gaussian sampling: the specification of :func:`gaussian_sampling`.
    {params}
    Notes
    -----
    Each greedy step takes ``argmax`` over the whole map (lowest flat index on ties) and stops
    early when the maximum is 0: the map is exhausted and the remaining budget is filled by
    decreasing original Q, never duplicating a pixel (the reference code's argmax wrapped into
    padding and made duplicates here). With constraints a maximum that is not feasible is set
    to 0 (no attenuation, no sample) and the next one is taken.
    """
    s = _setup(q, budget, sigma, grid_fraction, border, allowed, constraints, padded=False)
    work, tr = s.work, s.tracker
    H, W = work.shape
    kern = attenuation_kernel(sigma, (H, W))
    ry, rx = kern.shape[0] // 2, kern.shape[1] // 2
    picks: list[int] = []
    while s.n_picked + len(picks) < s.budget:
        idx = int(np.argmax(work))
        if work.flat[idx] <= 0.0:
            break
        y, x = divmod(idx, W)
        if tr is not None and not tr.feasible(y, x):
            work[y, x] = 0.0
            continue
        y0, y1 = max(0, y - ry), min(H, y + ry + 1)
        x0, x1 = max(0, x - rx), min(W, x + rx + 1)
        work[y0:y1, x0:x1] *= kern[y0 - y + ry : y1 - y + ry, x0 - x + rx : x1 - x + rx]
        work[y, x] = 0.0
        if tr is not None:
            tr.add(y, x)
        else:
            picks.append(idx)
    if tr is None and picks:
        got = np.asarray(picks, dtype=np.int64)
        s.mask.flat[got] = True
        s.order.append(got)
    return _complete(s, return_order)


if gaussian_sampling_reference.__doc__:  # not under python -OO
    gaussian_sampling_reference.__doc__ = gaussian_sampling_reference.__doc__.replace("{params}", _PARAMETERS_DOC)


if HAVE_NUMBA:
    # The fast kernel keeps a four-level max hierarchy of the attenuated map:
    #   line  = 8 consecutive pixels of one row (one 64-byte cache line of the padded map),
    #   tile  = 16 lines stacked vertically (16 x 8 pixels),
    #   group = 16 tiles side by side (16 x 128 pixels),
    #   band  = the groups of one tile-row (16 whole rows),
    # and the global argmax is in the first band holding the maximum (bands are row ranges in
    # order). Window products (Eq. 6) are applied line by line with a kernel table padded with
    # 1.0 (x * 1.0 == x exactly in IEEE arithmetic), so every touched line is multiplied as one
    # vector and its max comes out of the same pass; a tile whose argmax the window covered is
    # then rescanned from its 16 line maxima, not from its 128 pixels. The map holds only values
    # >= 0 (and -1.0 in padding columns), so the float order is a total order here and equality
    # is bit equality for every positive value; ``fastmath`` is limited to no-NaN / no-inf /
    # no-signed-zero, which lets LLVM vectorise the max reductions and changes no product.
    _FM = {"nnan", "ninf", "nsz"}
    _BIG = np.iinfo(np.int64).max

    @njit(cache=True, nogil=True)
    def _prepare_lines(q, work, W):  # pragma: no cover - compiled
        """``work[:, :W] = q`` as float64, padding -1; returns how many values are NaN, inf or < 0.

        Those are written as 0 (the caller refuses the map when the count is not 0); -0.0 is
        written as +0.0.
        """
        H, Wp = work.shape
        bad = 0
        for y in range(H):
            row = work[y]
            src = q[y]
            b = 0
            for x in range(W):  # non-short-circuit selects and a per-row count: the loop vectorises
                v = np.float64(src[x])
                row[x] = v if (v > 0.0) & (v != np.inf) else 0.0
                b += np.int64(not ((v >= 0.0) & (v != np.inf)))
            bad += b
            for x in range(W, Wp):
                row[x] = -1.0
        return bad

    @njit(cache=True, nogil=True, inline="always", fastmath=_FM)
    def _line_max(work, yy, c0):  # pragma: no cover - compiled
        w = work[yy, c0 : c0 + 8]
        m0 = max(w[0], w[1])
        m1 = max(w[2], w[3])
        m2 = max(w[4], w[5])
        m3 = max(w[6], w[7])
        return max(max(m0, m1), max(m2, m3))

    @njit(cache=True, nogil=True, inline="always", fastmath=_FM)
    def _mul_line(wf, o, kf, ko):  # pragma: no cover - compiled
        """Multiply the 8 pixels ``wf[o:o+8]`` by ``kf[ko:ko+8]`` (Eq. 6); return their new max.

        Flat arrays and unsigned offsets: Numba then emits plain loads and stores (no negative-
        index wrap-around), which the SLP pass packs into one vector multiply.
        """
        p0 = wf[o] * kf[ko]
        p1 = wf[o + np.uint64(1)] * kf[ko + np.uint64(1)]
        p2 = wf[o + np.uint64(2)] * kf[ko + np.uint64(2)]
        p3 = wf[o + np.uint64(3)] * kf[ko + np.uint64(3)]
        p4 = wf[o + np.uint64(4)] * kf[ko + np.uint64(4)]
        p5 = wf[o + np.uint64(5)] * kf[ko + np.uint64(5)]
        p6 = wf[o + np.uint64(6)] * kf[ko + np.uint64(6)]
        p7 = wf[o + np.uint64(7)] * kf[ko + np.uint64(7)]
        wf[o] = p0
        wf[o + np.uint64(1)] = p1
        wf[o + np.uint64(2)] = p2
        wf[o + np.uint64(3)] = p3
        wf[o + np.uint64(4)] = p4
        wf[o + np.uint64(5)] = p5
        wf[o + np.uint64(6)] = p6
        wf[o + np.uint64(7)] = p7
        m0 = max(p0, p1)
        m1 = max(p2, p3)
        m2 = max(p4, p5)
        m3 = max(p6, p7)
        return max(max(m0, m1), max(m2, m3))

    @njit(cache=True, nogil=True, inline="always", fastmath=_FM)
    def _tile_best(lmax, work, ty, tx):  # pragma: no cover - compiled
        """Max of tile (ty, tx) from its 16 line maxima, and the row/column of its lowest flat index."""
        s = lmax[ty, tx]
        best = s[0]
        for k in range(1, 16):
            best = max(best, s[k])
        ry = 16
        for k in range(16):
            c = k if s[k] == best else 16
            ry = min(ry, c)
        y = ty * 16 + ry
        c0 = tx * 8
        w = work[y, c0 : c0 + 8]
        col = 8
        for k in range(8):
            c = k if w[k] == best else 8
            col = min(col, c)
        return best, y, c0 + col

    @njit(cache=True, nogil=True, inline="always", fastmath=_FM)
    def _segment_best(vmax, vidx, ty, i0, i1):  # pragma: no cover - compiled
        """Max of ``vmax[ty, i0:i1]``; ties go to the lowest flat pixel index ``vidx``."""
        t = vmax[ty, i0:i1]
        ti = vidx[ty, i0:i1]
        best = t[0]
        for i in range(1, t.shape[0]):
            best = max(best, t[i])
        bi = _BIG
        for i in range(t.shape[0]):
            c = ti[i] if t[i] == best else _BIG
            bi = min(bi, c)
        return best, bi

    @njit(cache=True, nogil=True, fastmath=_FM)
    def _greedy_numba(work, W, ktab, rx, n_steps, lmax, check, allowed, occ, row_count, row_cap, band_of_col,
                      band_count, band_cap, offy, offx):  # pragma: no cover - compiled
        """The greedy loop of :func:`gaussian_sampling_reference` on a prepared, padded map.

        ``work`` is (H, Wp) float64 with ``Wp`` a multiple of 8: columns < W hold the prepared
        map (values >= 0), the rest -1.0. It is modified in place. ``ktab`` is
        :func:`_kernel_table` of the window (radii ``ktab.shape[0] // 2`` and ``rx``); ``lmax``
        (``ceil(H/16), Wp/8, 16``) receives the line maxima (any initial content). At most
        ``n_steps`` flat indices (of the H x W map) are returned in pick order, fewer when the
        map is exhausted (its max is <= 0).

        With ``check`` each maximum is first tested by the constraints' feasibility check on the
        tracker state that follows (:class:`~qguide.patterns.constraints.Tracker`, updated in
        place for every pick); an infeasible one is set to 0 and its line, tile, group and band
        are updated as for a one-pixel window. Without ``check`` those arrays are not read.

        Attenuation only lowers values (the kernel lies in [0, 1)), so a line, tile or band
        whose argmax lies outside the window keeps it; only those whose argmax the window
        covers are recomputed. The products are the reference's float64 multiplications of the
        same pixels by the same factors in the same order, so all values, and hence the picks
        and their tie-breaking (lowest flat index), are bit-identical.
        """
        H, Wp = work.shape
        ry = ktab.shape[0] // 2
        nkw = ktab.shape[1]
        nl = (nkw - 8) // 8
        nty = (H + 15) // 16
        ntx = Wp // 8
        ngx = (ntx + 15) // 16
        tmax = np.full((nty, ngx * 16), -1.0)  # tiles past ntx: padding, never a max
        tidx = np.full((nty, ngx * 16), _BIG, dtype=np.int64)
        trow = np.empty((nty, ntx), dtype=np.int64)
        tcol = np.empty((nty, ntx), dtype=np.int64)
        gmax = np.empty((nty, ngx))
        gidx = np.empty((nty, ngx), dtype=np.int64)
        grow = np.empty((nty, ngx), dtype=np.int64)
        gcol = np.empty((nty, ngx), dtype=np.int64)
        bmax = np.empty(nty)
        bidx = np.empty(nty, dtype=np.int64)
        brow = np.empty(nty, dtype=np.int64)
        bcol = np.empty(nty, dtype=np.int64)
        for yy in range(H):
            ty = yy // 16
            r16 = yy - ty * 16
            for tx in range(ntx):
                lmax[ty, tx, r16] = _line_max(work, yy, tx * 8)
        for r16 in range(H - (nty - 1) * 16, 16):  # rows below the frame in the last tile-row
            for tx in range(ntx):
                lmax[nty - 1, tx, r16] = -1.0
        for ty in range(nty):
            for tx in range(ntx):
                m, ay, ax = _tile_best(lmax, work, ty, tx)
                tmax[ty, tx] = m
                tidx[ty, tx] = ay * W + ax
                trow[ty, tx] = ay
                tcol[ty, tx] = ax
            for gx in range(ngx):
                m, i = _segment_best(tmax, tidx, ty, gx * 16, gx * 16 + 16)
                gmax[ty, gx] = m
                gidx[ty, gx] = i
                grow[ty, gx] = i // W
                gcol[ty, gx] = i - (i // W) * W
            m, i = _segment_best(gmax, gidx, ty, 0, ngx)
            bmax[ty] = m
            bidx[ty] = i
            brow[ty] = i // W
            bcol[ty] = i - (i // W) * W
        out = np.empty(n_steps, dtype=np.int64)
        wf = work.reshape(-1)  # flat views for the window products
        kf = ktab.reshape(-1)
        lf = lmax.reshape(-1)
        n = 0
        while n < n_steps:
            best = bmax[0]
            for ty in range(1, nty):
                best = max(best, bmax[ty])
            if best <= 0.0:  # exhausted
                break
            tb = nty
            for ty in range(nty):
                c = ty if bmax[ty] == best else nty
                tb = min(tb, c)
            idx = bidx[tb]
            y = idx // W
            x = idx - y * W
            if check and not _feasible(y, x, allowed, occ, row_count, row_cap, band_of_col, band_count, band_cap,
                                       offy, offx):
                y0 = y  # rejected: only the pixel itself is zeroed below
                y1 = y + 1
                x0 = x
                x1 = x + 1
            else:
                y0 = max(0, y - ry)
                y1 = min(H, y + ry + 1)
                x0 = max(0, x - rx)
                x1 = min(W, x + rx + 1)
                xs = x - rx
                l0 = xs // 8  # first line of the unclipped window (floor division)
                a = xs - l0 * 8  # window offset inside that line: where its row starts in the table
                la = max(0, l0)
                lb = min(ntx, l0 + nl)
                for yy in range(y0, y1):
                    ky = yy - y + ry
                    ty = yy // 16
                    r16 = yy - ty * 16
                    for ln in range(la, lb):
                        o = np.uint64(yy * Wp + ln * 8)
                        ko = np.uint64(ky * nkw + (ln - l0) * 8 + 8 - a)
                        lf[np.uint64((ty * ntx + ln) * 16 + r16)] = _mul_line(wf, o, kf, ko)
                if check:
                    _take(y, x, occ, row_count, band_of_col, band_count)
                out[n] = idx
                n += 1
            work[y, x] = 0.0  # the reference's explicit zero (the kernel centre already gives 0)
            ty = y // 16
            lmax[ty, x // 8, y - ty * 16] = _line_max(work, y, (x // 8) * 8)
            tx0 = x0 // 8
            tx1 = (x1 - 1) // 8
            for ty in range(y0 // 16, (y1 - 1) // 16 + 1):
                for tx in range(tx0, tx1 + 1):
                    ay = trow[ty, tx]
                    ax = tcol[ty, tx]
                    if y0 <= ay < y1 and x0 <= ax < x1:
                        m, ay, ax = _tile_best(lmax, work, ty, tx)
                        tmax[ty, tx] = m
                        tidx[ty, tx] = ay * W + ax
                        trow[ty, tx] = ay
                        tcol[ty, tx] = ax
                for gx in range(tx0 // 16, tx1 // 16 + 1):
                    gy = grow[ty, gx]
                    gc = gcol[ty, gx]
                    if y0 <= gy < y1 and x0 <= gc < x1:
                        m, i = _segment_best(tmax, tidx, ty, gx * 16, gx * 16 + 16)
                        gmax[ty, gx] = m
                        gidx[ty, gx] = i
                        gy = i // W
                        grow[ty, gx] = gy
                        gcol[ty, gx] = i - gy * W
                if y0 <= brow[ty] < y1 and x0 <= bcol[ty] < x1:
                    m, i = _segment_best(gmax, gidx, ty, 0, ngx)
                    bmax[ty] = m
                    bidx[ty] = i
                    brow[ty] = i // W
                    bcol[ty] = i - (i // W) * W
        return out[:n]


_compile_lock = threading.Lock()
_compiled = False
_SIGNATURE = ("int64[::1](float64[:, ::1], int64, float64[:, ::1], int64, int64, float64[:, :, ::1], boolean, "
              "boolean[:, ::1], boolean[:, ::1], int64[::1], int64, int64[::1], int64[::1], int64, int64[::1], int64[::1])")
# The tracker state the kernel is given without constraints (never read: ``check`` is False).
_NO_BOOL = np.zeros((1, 1), dtype=bool)
_NO_INT = np.zeros(1, dtype=np.int64)


def _greedy_fast(work: np.ndarray, W: int, ktab: np.ndarray, rx: int, n_steps: int,
                 tracker: Tracker | None) -> np.ndarray:
    """Run :func:`_greedy_numba`, compiling it once with LLVM's SLP vectoriser enabled.

    Numba leaves the superword-level-parallelism pass off by default; the 8-pixel line products
    and maxima of the kernel are straight-line code that only that pass turns into vector
    instructions (without it the variants of this kernel measured 1.1-2.5x slower). The flag is
    set only while this kernel compiles (its code is then cached on disk); it changes instruction
    selection, never the float64 results.
    """
    global _compiled
    if not _compiled:
        with _compile_lock:
            if not _compiled:
                from numba.core import config as numba_config

                old = numba_config.SLP_VECTORIZE
                numba_config.SLP_VECTORIZE = 1
                try:
                    _greedy_numba.compile(_SIGNATURE)
                finally:
                    numba_config.SLP_VECTORIZE = old
                _compiled = True
    H, Wp = work.shape
    _, lmax = _workspace(H, Wp)  # the line-maxima buffer beside the map _setup(padded=True) filled
    if tracker is None:
        state = (False, _NO_BOOL, _NO_BOOL, _NO_INT, 0, _NO_INT, _NO_INT, 0, _NO_INT, _NO_INT)
    else:
        state = (True, *tracker._state())
    return _greedy_numba(work, W, ktab, rx, n_steps, lmax, *state)


def gaussian_sampling(
    q: np.ndarray,
    budget: int,
    sigma: float,
    grid_fraction: float = 0.05,
    border: int = 0,
    allowed: np.ndarray | None = None,
    constraints: SensorConstraints | None = None,
    return_order: bool = False,
):
    """Gaussian sampling with a coarse grid (paper Step 4), optionally under sensor constraints.

    The entry point the rest of qguide uses; it makes exactly the picks, in the same order, of
    :func:`gaussian_sampling_reference` (which documents the rule), with or without constraints.
    With numba (a declared dependency) the greedy loop runs in a compiled kernel that keeps
    line, tile and band maxima (:func:`_greedy_numba`) instead of a full ``argmax`` per pick;
    the window products are the same float64 multiplications in the same order, so the values,
    and hence the picks, are bit-identical.
    {params}
    Examples
    --------
    >>> import numpy as np
    >>> q = np.random.default_rng(0).random((40, 60))
    >>> int(gaussian_sampling(q, 50, sigma=2.0).sum())
    50
    >>> from qguide.patterns.constraints import SensorConstraints
    >>> m = gaussian_sampling(q, 50, 2.0, constraints=SensorConstraints(max_per_row=2))
    >>> int(m.sum()), int(m.sum(axis=1).max())
    (50, 2)
    """
    if not HAVE_NUMBA:  # pragma: no cover - numba is a declared dependency
        return gaussian_sampling_reference(q, budget, sigma, grid_fraction, border, allowed, constraints,
                                           return_order)
    return _sample_fast(q, budget, sigma, grid_fraction, border, allowed, constraints, return_order, None)


def _sample_fast(q, budget, sigma, grid_fraction, border, allowed, constraints, return_order, fill):
    s = _setup(q, budget, sigma, grid_fraction, border, allowed, constraints, padded=True, fill=fill)
    need = s.budget - s.n_picked
    if need > 0:
        H, W = s.work.shape
        ry, rx = window_radii(sigma, (H, W))
        got = _greedy_fast(s.full, W, _kernel_table(float(sigma), ry, rx), rx, need, s.tracker)
        if s.tracker is not None:
            s.tracker.picks.extend(got.tolist())  # the kernel updated its occupancy and counts
        else:
            s.mask.reshape(-1)[got] = True
            s.order.append(got)
    return _complete(s, return_order)


def gaussian_sampling_of(fill, shape, budget: int, sigma: float, grid_fraction: float = 0.05, border: int = 0,
                         allowed: np.ndarray | None = None, constraints: SensorConstraints | None = None,
                         return_order: bool = False):
    """:func:`gaussian_sampling` of the map that ``fill(out)`` writes into an (H, W) float64 array.

    The map is written straight into the fast kernel's workspace, so the full-frame cast-and-copy
    of :func:`gaussian_sampling` is saved (the Sampler's fused Q-hat map,
    :mod:`qguide.patterns.resample`). ``fill`` must write every pixel of the (possibly strided)
    view it is given, with finite values >= 0: they are not checked. It is called once, and
    again for the fill order in the rare case where the greedy loop exhausts the map. The picks
    are those of :func:`gaussian_sampling` of the same map.

    Parameters
    ----------
    fill : callable ``(out) -> None``
    shape : (int, int)
        The map's (H, W).
    budget, sigma, grid_fraction, border, allowed, constraints, return_order
        As for :func:`gaussian_sampling` (paper Step 4, Eqs. 6-7).
    """
    if not HAVE_NUMBA:  # pragma: no cover - numba is a declared dependency
        q = np.empty(check_shape(shape), dtype=np.float64)
        fill(q)
        return gaussian_sampling_reference(q, budget, sigma, grid_fraction, border, allowed, constraints,
                                           return_order)
    return _sample_fast(tuple(shape), budget, sigma, grid_fraction, border, allowed, constraints, return_order, fill)


if gaussian_sampling.__doc__:  # not under python -OO
    gaussian_sampling.__doc__ = gaussian_sampling.__doc__.replace("{params}", _PARAMETERS_DOC)


def gaussian_sampling_batch(
    qs,
    budget: int,
    sigma: float,
    grid_fraction: float = 0.05,
    border: int = 0,
    allowed: np.ndarray | None = None,
    constraints: SensorConstraints | None = None,
    workers: int | None = None,
) -> list[np.ndarray]:
    """:func:`gaussian_sampling` of several maps in a thread pool; masks in input order.

    Parameters
    ----------
    qs : sequence of (H, W) arrays, or ndarray of shape (N, H, W)
        Importance maps; they need not share a shape (unless ``allowed`` or masks in
        ``constraints`` are given).
    budget, sigma, grid_fraction, border, allowed, constraints
        As for :func:`gaussian_sampling` (Eqs. 6-7), the same for every map.
    workers : int, optional
        Number of threads, default ``os.cpu_count()``. The compiled kernel releases the GIL, so
        the maps are processed in parallel; the result equals the sequential calls.

    Returns
    -------
    list of ndarray of bool
        One mask with exactly ``budget`` samples per map.

    Raises
    ------
    ConfigError
        A bad ``workers``, or any error of :func:`gaussian_sampling` on one of the maps.
    """
    check_count(budget, "budget")  # the frame size is checked per map
    check_sigma(sigma)
    check_grid_fraction(grid_fraction)
    check_border(border)
    check_constraints(constraints)
    if isinstance(qs, np.ndarray) and qs.ndim != 3:
        raise ConfigError(f"qs must be a sequence of 2-D maps or an (N, H, W) array, got shape {qs.shape}")
    try:
        maps = list(qs)
    except TypeError:
        raise PatternTypeError(f"qs must be a sequence of 2-D maps, got {type(qs).__name__}") from None
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, (bool, np.bool_)) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ConfigError(f"workers must be a positive integer, got {workers!r}")
    workers = min(int(workers), max(1, len(maps)))

    def one(q):
        return gaussian_sampling(q, budget, sigma, grid_fraction, border, allowed, constraints)

    if workers == 1 or len(maps) <= 1:
        return [one(q) for q in maps]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(one, maps))
