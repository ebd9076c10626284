"""Gaussian sampling with a coarse grid (paper Step 4, Eqs. 6-7).

Given an importance map Q (or Q-hat), spend a share ``alpha`` of the budget on a square grid,
zero Q at the grid pixels, then repeat until the budget is spent: pick the global maximum of Q and
multiply Q around it by ``k(x, y) = 1 - exp(-(x^2 + y^2) / (2 sigma^2))`` (Eq. 6) on a window of
side ``2 * round(2.5 sigma) + 1`` (Eq. 7). Ties are broken by the lowest flat (row-major) index,
exactly as ``numpy.argmax`` does.

:func:`gaussian_sampling_reference` is the plain specification; :func:`gaussian_sampling` is the
fast kernel that must produce exactly the same picks in the same order: a Numba loop that keeps
the maxima of 8-pixel lines, 16x8 tiles, 16x128 groups and 16-row bands, recomputing only those
whose argmax the attenuation window covered, instead of an ``argmax`` over the whole map per pick.
:func:`gaussian_sampling_batch` runs it on several maps in a thread pool (the kernel releases
the GIL).
"""

from __future__ import annotations

import math
import os
import threading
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


def _prepare(q, budget, sigma, grid_fraction, border, allowed, padded=False):
    """Checks, then the working copy of Q: float64, NaN / +-inf / negatives -> 0, border and
    disallowed pixels -> 0, coarse grid picked and zeroed (paper Step 4).

    Returns ``(work, mask, picks)``: ``work`` is (H, W) C-contiguous, or with ``padded`` the
    (H, Wp) array of the fast kernel (``Wp`` = W rounded up to a multiple of 8, columns >= W
    set to -1.0, 64-byte aligned, in this thread's workspace); ``mask`` and ``picks`` hold the
    grid samples.
    """
    q = check_map(q, "q")
    shape = q.shape
    check_budget(budget, shape)
    check_sigma(sigma)
    check_grid_fraction(grid_fraction)
    if not isinstance(border, (int, np.integer)) or border < 0:
        raise ValueError(f"border must be a non-negative integer, got {border!r}")
    H, W = shape
    fast_dtype = q.dtype.kind in "iu" or q.dtype in (np.float16, np.float32, np.float64)
    if padded and fast_dtype and HAVE_NUMBA:
        # One compiled pass: cast, clip at 0, NaN/inf -> 0, padding (same values as below).
        full, _ = _workspace(H, -(-W // 8) * 8)
        src = q if q.dtype in (np.float32, np.float64) else np.asarray(q, dtype=np.float64)
        _prepare_lines(src, full, W)
        work = full[:, :W]
    else:
        if fast_dtype:
            # Same values as the general branch, in fewer passes: the cast to float64 is exact
            # (or rounds like it), fmax turns NaN, -inf and negatives into 0, and +inf is zeroed.
            work = _aligned_float64(shape)
            np.copyto(work, q, casting="unsafe")
            np.fmax(work, 0.0, out=work)
            np.copyto(work, 0.0, where=work == np.inf)
        else:
            work = np.ascontiguousarray(np.where(np.isfinite(q), q, 0.0).astype(np.float64))
            np.maximum(work, 0.0, out=work)
        if padded:
            full, _ = _workspace(H, -(-W // 8) * 8)
            full[:, W:] = -1.0
            full[:, :W] = work
            work = full[:, :W]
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
        work[rows, cols] = 0.0
        flat = rows * W + cols
        mask.flat[flat] = True
        picks.extend(flat.tolist())
    return (full if padded else work), mask, picks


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
        """``work[:, :W] = q`` as float64 with NaN, +-inf and negatives set to 0; padding -1."""
        H, Wp = work.shape
        for y in range(H):
            row = work[y]
            src = q[y]
            for x in range(W):
                v = np.float64(src[x])
                row[x] = v if (v > 0.0 and v != np.inf) else 0.0
            for x in range(W, Wp):
                row[x] = -1.0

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
    def _greedy_numba(work, W, ktab, n_steps, lmax):  # pragma: no cover - compiled
        """The greedy loop of :func:`gaussian_sampling_reference` on a prepared, padded map.

        ``work`` is (H, Wp) float64 with ``Wp`` a multiple of 8: columns < W hold the prepared
        map (values >= 0), the rest -1.0. It is modified in place. ``ktab`` is
        :func:`_kernel_table` of the window; ``lmax`` (``ceil(H/16), Wp/8, 16``) receives the
        line maxima (any initial content). At most ``n_steps`` flat indices (of the H x W map)
        are returned in pick order, fewer when the map is exhausted (its max is <= 0).

        Attenuation only lowers values (the kernel lies in [0, 1)), so a line, tile or band
        whose argmax lies outside the window keeps it; only those whose argmax the window
        covers are recomputed. The products are the reference's float64 multiplications of the
        same pixels by the same factors in the same order, so all values, and hence the picks
        and their tie-breaking (lowest flat index), are bit-identical.
        """
        H, Wp = work.shape
        r = ktab.shape[1] // 2
        nl = ktab.shape[2] // 8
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
            ry = yy - ty * 16
            for tx in range(ntx):
                lmax[ty, tx, ry] = _line_max(work, yy, tx * 8)
        for ry in range(H - (nty - 1) * 16, 16):  # rows below the frame in the last tile-row
            for tx in range(ntx):
                lmax[nty - 1, tx, ry] = -1.0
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
        nk = ktab.shape[1]
        nkw = ktab.shape[2]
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
            y0 = max(0, y - r)
            y1 = min(H, y + r + 1)
            x0 = max(0, x - r)
            x1 = min(W, x + r + 1)
            xs = x - r
            l0 = xs // 8  # first line of the unclipped window (floor division)
            a = xs - l0 * 8  # window offset inside that line: selects the kernel table
            la = max(0, l0)
            lb = min(ntx, l0 + nl)
            for yy in range(y0, y1):
                ky = yy - y + r
                ty = yy // 16
                ry = yy - ty * 16
                for ln in range(la, lb):
                    o = np.uint64(yy * Wp + ln * 8)
                    ko = np.uint64((a * nk + ky) * nkw + (ln - l0) * 8)
                    lf[np.uint64((ty * ntx + ln) * 16 + ry)] = _mul_line(wf, o, kf, ko)
            work[y, x] = 0.0  # the reference's explicit zero (the kernel centre already gives 0)
            ty = y // 16
            lmax[ty, x // 8, y - ty * 16] = _line_max(work, y, (x // 8) * 8)
            out[n] = idx
            n += 1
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


def _kernel_table(kern: np.ndarray) -> np.ndarray:
    """The window of Eq. 6 laid out per line alignment, padded with 1.0.

    ``table[a, ky, j] = kern[ky, j - a]`` for ``0 <= j - a < 2r + 1`` and 1.0 elsewhere, for the
    8 offsets ``a`` of the window's first column inside its first 8-pixel line and ``j`` over
    ``nl`` whole lines, ``nl = ceil((2r + 1 + 7) / 8)``.
    """
    n = kern.shape[0]
    nl = (n + 7 + 7) // 8
    table = np.ones((8, n, nl * 8), dtype=np.float64)
    for a in range(8):
        table[a, :, a : a + n] = kern
    return table


_compile_lock = threading.Lock()
_compiled = False


def _greedy_fast(work: np.ndarray, W: int, kern: np.ndarray, n_steps: int) -> np.ndarray:
    """Run :func:`_greedy_numba`, compiling it once with LLVM's SLP vectoriser enabled.

    Numba leaves the superword-level-parallelism pass off by default; the 8-pixel line products
    and maxima of the kernel are straight-line code that only that pass turns into vector
    instructions (without it the variants of this kernel measured 1.1-2.5x slower). The flag is set only while this kernel compiles (its code is
    then cached on disk); it changes instruction selection, never the float64 results.
    """
    global _compiled
    if not _compiled:
        with _compile_lock:
            if not _compiled:
                from numba.core import config as numba_config

                old = numba_config.SLP_VECTORIZE
                numba_config.SLP_VECTORIZE = 1
                try:
                    _greedy_numba.compile(
                        "int64[::1](float64[:, ::1], int64, float64[:, :, ::1], int64, float64[:, :, ::1])"
                    )
                finally:
                    numba_config.SLP_VECTORIZE = old
                _compiled = True
    H, Wp = work.shape
    _, lmax = _workspace(H, Wp)  # the line-maxima buffer beside the map _prepare(padded=True) filled
    return _greedy_numba(work, W, kern, n_steps, lmax)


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
    compiled kernel that keeps line, tile and band maxima (:func:`_greedy_numba`) instead of a full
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
    work, mask, picks = _prepare(q, budget, sigma, grid_fraction, border, allowed, padded=True)
    need = budget - len(picks)
    order = np.asarray(picks, dtype=np.int64)
    if need > 0:
        greedy = _greedy_fast(work, mask.shape[1], _kernel_table(attenuation_kernel(sigma)), need)
        mask.reshape(-1)[greedy] = True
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
