"""Tile/band max bookkeeping on the bits of a float64 map, for the constrained greedy kernel.

:func:`qguide.patterns.constraints.constrained_gaussian_sampling` keeps the maxima of 16x8 tiles
and of tile-row bands of the attenuated map, rescanning a tile only when the attenuation window
(paper Eq. 6) covered its argmax. These are its compiled helpers.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Tile size of the max hierarchy (pixels -> 2-D tiles -> tile-row bands); 8 int64 columns are
# one 64-byte line of an aligned map. Compile-time constants for Numba.
_TILE_H = 16
_TILE_W = 8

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
