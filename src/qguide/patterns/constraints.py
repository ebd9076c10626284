"""Hardware constraints of a depth sensor: the data class, its feasibility rules and the tracker.

A real scanning sensor (a LiDAR with a programmable pattern, a MEMS scanner) cannot fire any set of
B pixels: it has a limited number of returns per scan line, per group of columns, a minimum angular
separation between beams, a field of view, and a maximum range. :class:`SensorConstraints`
describes those limits. Every pattern generator takes one as its ``constraints`` argument
(:func:`~qguide.patterns.random.random_pattern`, :func:`~qguide.patterns.grid.grid_pattern`,
:func:`~qguide.patterns.superpixel.superpixel_pattern`,
:func:`~qguide.patterns.gaussian.gaussian_sampling`,
:func:`~qguide.patterns.importance.importance_pattern`) and then returns **exactly** B pixels
that satisfy all of them, or raises :class:`~qguide.core.errors.ConfigError` with a one-line message.
This module holds what they share: the constraints, the incremental feasibility check
(:class:`Tracker`, also called from inside the compiled Gaussian kernel), the top-up and repair
steps, and :func:`check_pattern`.

Constraints (all optional; a constraint that is ``None`` / 0 is off):

* ``max_per_row`` K: at most K samples in each image row;
* ``column_bands`` N with ``max_per_band`` K: the columns are split into N bands of near-equal width
  (column ``x`` is in band ``floor(x * N / W)``), at most K samples in each band;
* ``min_distance`` d: every pair of samples is at least d pixels apart (Euclidean, pixel centres);
  ``d <= 1`` is no constraint (distinct pixels are always >= 1 apart);
* ``roi``: a boolean (H, W) mask, samples only where it is True (the field of view);
* ``max_range_mask``: a boolean (H, W) mask, True where sampling is allowed, e.g. where Q-hat or
  RGB2Q does not predict depth beyond DT (a sample there would return nothing).

Exactness and feasibility. Every constraint only ever *removes* candidates as samples are added
(it is monotone), so a single pass over an order of candidates gives a maximal feasible set. When
that set is smaller than B and there is no minimum distance, a repair step runs augmenting paths
of the row/band transportation problem (add a pixel, remove one in the same band from another row,
add one in that row, ...), which reaches B whenever B is feasible. :meth:`SensorConstraints.validate`
decides feasibility exactly for rows, bands and masks (a max-flow), and checks necessary bounds for
the minimum distance (per-row and per-column 1-D packing, Oler's packing inequality); a minimum
distance close to its packing limit can still make the greedy placement fail, which raises
:class:`~qguide.core.errors.ConfigError` naming how many samples could be placed.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections import deque

import numpy as np

from qguide.core.errors import ConfigError
from qguide.patterns._checks import PatternTypeError, check_budget, check_mask, check_shape

try:  # numba is a declared dependency; without it the helpers run as plain Python
    from numba import njit
except ImportError:  # pragma: no cover - exercised only without numba

    def njit(*args, **kwargs):
        if args and callable(args[0]):
            return args[0]
        return lambda f: f


__all__ = ["SensorConstraints", "Tracker", "check_pattern", "farthest_fill", "finish"]

_BIG = np.iinfo(np.int64).max // 4


def _opt_int(value, name: str, lo: int = 1):
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise PatternTypeError(f"{name} must be an integer >= {lo}, got {value!r}")
    if value < lo:
        raise ConfigError(f"{name} must be an integer >= {lo}, got {value!r}")
    return int(value)


def _opt_mask(value, name: str, shape):
    return None if value is None else check_mask(value, name, shape)


@dataclasses.dataclass(frozen=True, eq=False)
class SensorConstraints:
    """Limits of a sensor's sampling pattern; see the module docstring for each field.

    Parameters
    ----------
    max_per_row : int, optional
        At most this many samples per image row.
    column_bands : int, optional
        Number N of column bands (``1 <= N <= W``); needs ``max_per_band``.
    max_per_band : int, optional
        At most this many samples per column band; needs ``column_bands``.
    min_distance : float
        Minimum Euclidean distance in pixels between any two samples (0: none).
    roi : ndarray of bool (H, W), optional
        Region of interest; samples only where True (bool, integer nonzero = True, or 0/1 floats;
        the shape is checked against each frame).
    max_range_mask : ndarray of bool (H, W), optional
        True where sampling is allowed (e.g. where Q-hat does not predict beyond DT).

    Raises
    ------
    PatternTypeError
        (a TypeError and ConfigError) A field of the wrong type.
    ConfigError
        A field out of its range, or ``column_bands`` without ``max_per_band`` (or vice versa).

    Examples
    --------
    >>> c = SensorConstraints(max_per_row=2)
    >>> c.validate((4, 8), 8)
    8
    >>> c.validate((4, 8), 9)
    Traceback (most recent call last):
    ...
    qguide.core.errors.ConfigError: budget 9 is infeasible: at most 2 samples in each of 4 rows allow 8
    """

    max_per_row: int | None = None
    column_bands: int | None = None
    max_per_band: int | None = None
    min_distance: float = 0.0
    roi: np.ndarray | None = None
    max_range_mask: np.ndarray | None = None

    def __post_init__(self):
        _opt_int(self.max_per_row, "max_per_row")
        _opt_int(self.column_bands, "column_bands")
        _opt_int(self.max_per_band, "max_per_band")
        if (self.column_bands is None) != (self.max_per_band is None):
            raise ConfigError("column_bands and max_per_band must be given together")
        d = self.min_distance
        if isinstance(d, (bool, np.bool_)) or not isinstance(d, numbers.Real):
            raise PatternTypeError(f"min_distance must be a real number, got {d!r}")
        if not math.isfinite(d) or d < 0:
            raise ConfigError(f"min_distance must be a finite number >= 0, got {d!r}")
        for name in ("roi", "max_range_mask"):
            m = getattr(self, name)
            if m is not None:  # the dtype now, the shape against the frame where it is used
                shape = np.shape(m)
                if len(shape) != 2:
                    raise ConfigError(f"{name} must be a 2-D mask, got shape {shape}")
                check_mask(m, name, shape)

    # -- description -------------------------------------------------------------------------
    @property
    def active(self) -> bool:
        """Whether any constraint is set."""
        return (self.max_per_row is not None or self.column_bands is not None or self.min_distance > 1
                or self.roi is not None or self.max_range_mask is not None)

    def describe(self) -> str:
        parts = []
        if self.max_per_row is not None:
            parts.append(f"max {self.max_per_row} per row")
        if self.column_bands is not None:
            parts.append(f"{self.column_bands} column bands x max {self.max_per_band}")
        if self.min_distance > 0:
            parts.append(f"min distance {self.min_distance:g} px")
        if self.roi is not None:
            parts.append("ROI")
        if self.max_range_mask is not None:
            parts.append("max-range mask")
        return ", ".join(parts) or "none"

    # -- geometry ---------------------------------------------------------------------------
    def allowed_mask(self, shape) -> np.ndarray:
        """``roi & max_range_mask`` as a boolean (H, W) array (all True when neither is set)."""
        h, w = check_shape(shape)
        out = np.ones((h, w), dtype=bool)
        for name in ("roi", "max_range_mask"):
            m = _opt_mask(getattr(self, name), name, (h, w))
            if m is not None:
                out &= m
        return out

    def band_of_column(self, width: int) -> np.ndarray:
        """Band index of each column, ``floor(x * N / W)`` (all 0 without bands)."""
        n = self.column_bands or 1
        if n > width:
            raise ConfigError(f"column_bands {n} is more than the {width} columns of the frame")
        return (np.arange(width, dtype=np.int64) * n) // width

    def conflict_offsets(self, shape=None) -> tuple[np.ndarray, np.ndarray]:
        """Offsets (dy, dx) != (0, 0) with ``dy^2 + dx^2 < d^2``: pixels too close to a sample.

        With the frame's ``shape`` (H, W), only offsets with ``|dy| < H`` and ``|dx| < W`` are
        listed: larger ones never join two pixels of the frame, so the check is unchanged and
        the table stays within ``(2H - 1) x (2W - 1)`` whatever ``min_distance`` is.
        """
        d = float(self.min_distance)
        if d <= 1:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        r = int(math.ceil(d))
        ry, rx = (r, r) if shape is None else (min(r, shape[0] - 1), min(r, shape[1] - 1))
        dy = np.arange(-ry, ry + 1, dtype=np.int64)[:, None]
        dx = np.arange(-rx, rx + 1, dtype=np.int64)[None, :]
        sel = dy * dy + dx * dx < d * d
        sel[ry, rx] = False
        iy, ix = np.nonzero(sel)  # row-major, as the disc was always listed
        return iy - ry, ix - rx

    # -- feasibility ------------------------------------------------------------------------
    def validate(self, shape, budget, region: np.ndarray | None = None) -> int:
        """Raise :class:`ConfigError` (one line) when the budget cannot be met; return it.

        Exact for rows, bands and masks together (a max-flow over rows and bands with the
        allowed pixels as edges); for ``min_distance`` necessary bounds only (1-D packing along
        each row and column, Oler's inequality for the allowed bounding box).
        """
        h, w = check_shape(shape)
        budget = check_budget(budget, (h, w))
        if self.column_bands is not None and self.column_bands > w:
            raise ConfigError(f"column_bands {self.column_bands} is more than the {w} columns of the frame")
        allowed = self.allowed_mask((h, w))
        if region is not None:
            allowed &= check_mask(region, "region", (h, w))
        n_allowed = int(allowed.sum())
        # caps above the frame's pixel count are no cap (and stay within int64 below)
        k_row = None if self.max_per_row is None else min(self.max_per_row, h * w)
        k_band = None if self.max_per_band is None else min(self.max_per_band, h * w)
        if budget > n_allowed:
            where = "ROI/range masks" if region is None else "ROI/range masks and the region"
            raise ConfigError(f"budget {budget} is infeasible: only {n_allowed} pixels are allowed by the {where}")
        if self.max_per_row is not None:
            cap = int(np.minimum(allowed.sum(axis=1), k_row).sum())
            if budget > cap:
                rows = int(allowed.any(axis=1).sum())
                raise ConfigError(f"budget {budget} is infeasible: at most {self.max_per_row} samples in each of "
                                  f"{rows} rows allow {cap}")
        band = self.band_of_column(w)
        if self.column_bands is not None:
            per_band = np.bincount(band, weights=allowed.sum(axis=0), minlength=self.column_bands).astype(np.int64)
            cap = int(np.minimum(per_band, k_band).sum())
            if budget > cap:
                raise ConfigError(f"budget {budget} is infeasible: {self.column_bands} column bands x at most "
                                  f"{self.max_per_band} samples allow {cap}")
        if self.max_per_row is not None and self.column_bands is not None:
            cap = _row_band_maxflow(allowed, band, self.column_bands, k_row, k_band)
            if budget > cap:
                raise ConfigError(f"budget {budget} is infeasible: rows (max {self.max_per_row}) and column bands "
                                  f"(max {self.max_per_band}) together allow {cap} samples")
        d = float(self.min_distance)
        if d > 1:
            # samples in one row (column) are >= ceil(d) apart; beyond the frame's side a larger
            # step packs the same (one per line)
            step = min(int(math.ceil(d)), max(h, w) + 1)
            row_cap = _packing_lines(allowed, step)
            if self.max_per_row is not None:
                row_cap = np.minimum(row_cap, k_row)
            col_cap = _packing_lines(np.ascontiguousarray(allowed.T), step).sum()
            ys, xs = np.nonzero(allowed)
            a, b = float(ys.max() - ys.min()), float(xs.max() - xs.min())
            oler = int(math.floor(2 / math.sqrt(3) * a * b / (d * d) + (a + b) / d + 1))
            cap = min(int(row_cap.sum()), int(col_cap), oler)
            if budget > cap:
                raise ConfigError(f"budget {budget} is infeasible: a minimum distance of {d:g} px allows at most "
                                  f"{cap} samples in the allowed region")
        return budget


@njit(cache=True, nogil=True)
def _packing_lines(mask, step):  # pragma: no cover - compiled
    """Per row of ``mask``: most samples at mutual distance >= ``step`` among its True entries.

    Greedy from the left is optimal in 1-D.
    """
    h, w = mask.shape
    out = np.zeros(h, dtype=np.int64)
    for i in range(h):
        n = 0
        last = -step
        for j in range(w):
            if mask[i, j] and j - last >= step:
                n += 1
                last = j
        out[i] = n
    return out


def _row_band_maxflow(allowed, band, n_bands, row_cap, band_cap) -> int:
    """Most samples with at most ``row_cap`` per row and ``band_cap`` per band (max-flow)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import maximum_flow

    h, w = allowed.shape
    # allowed pixels per (row, band); bands are runs of columns, none empty (n_bands <= w)
    starts = np.flatnonzero(np.r_[True, band[1:] != band[:-1]])
    cell = np.add.reduceat(allowed.astype(np.int64), starts, axis=1)
    row_cap, band_cap = min(int(row_cap), h * w), min(int(band_cap), h * w)  # int32 capacities
    # nodes: 0 source, 1..h rows, h+1..h+n bands, h+n+1 sink
    src, sink = 0, h + n_bands + 1
    rr, bb = np.nonzero(cell)
    tails = np.concatenate([np.zeros(h, np.int64), 1 + rr, h + 1 + np.arange(n_bands)])
    heads = np.concatenate([1 + np.arange(h), h + 1 + bb, np.full(n_bands, sink)])
    caps = np.concatenate([np.full(h, row_cap), cell[rr, bb], np.full(n_bands, band_cap)]).astype(np.int32)
    g = csr_matrix((caps, (tails, heads)), shape=(sink + 1, sink + 1))
    return int(maximum_flow(g, src, sink).flow_value)


# ---- incremental feasibility ---------------------------------------------------------------
@njit(cache=True, nogil=True)
def _feasible(y, x, allowed, occ, row_count, row_cap, band_of_col, band_count, band_cap, offy, offx):  # pragma: no cover
    if not allowed[y, x] or occ[y, x]:
        return False
    if row_count[y] >= row_cap:
        return False
    if band_count[band_of_col[x]] >= band_cap:
        return False
    H, W = occ.shape
    for k in range(offy.shape[0]):
        yy = y + offy[k]
        xx = x + offx[k]
        if 0 <= yy < H and 0 <= xx < W and occ[yy, xx]:
            return False
    return True


@njit(cache=True, nogil=True)
def _take(y, x, occ, row_count, band_of_col, band_count):  # pragma: no cover
    occ[y, x] = True
    row_count[y] += 1
    band_count[band_of_col[x]] += 1


@njit(cache=True, nogil=True)
def _accept_in_order(cands, need, allowed, occ, row_count, row_cap, band_of_col, band_count, band_cap, offy, offx):  # pragma: no cover
    """Accept the flat indices of ``cands`` in order while feasible, until ``need`` are taken."""
    W = occ.shape[1]
    out = np.empty(min(need, cands.shape[0]), dtype=np.int64)
    n = 0
    for i in range(cands.shape[0]):
        if n >= need:
            break
        idx = cands[i]
        y = idx // W
        x = idx - y * W
        if _feasible(y, x, allowed, occ, row_count, row_cap, band_of_col, band_count, band_cap, offy, offx):
            _take(y, x, occ, row_count, band_of_col, band_count)
            out[n] = idx
            n += 1
    return out[:n]


class Tracker:
    """Incremental accept/reject of candidate pixels under :class:`SensorConstraints`.

    Keeps the samples so far as a boolean occupancy image and per-row / per-band counts; a
    candidate is feasible when it is allowed (ROI, range mask, optional ``region``), not taken,
    its row and band are below their caps, and no sample lies within ``min_distance`` (a window
    check of the occupancy image over the precomputed disc of conflicting offsets).

    Examples
    --------
    >>> t = Tracker(SensorConstraints(max_per_row=1), (3, 4))
    >>> t.try_add(0, 0), t.try_add(0, 3), t.try_add(1, 3)
    (True, False, True)
    >>> len(t)
    2
    """

    def __init__(self, constraints: SensorConstraints | None, shape, region: np.ndarray | None = None):
        c = constraints if constraints is not None else SensorConstraints()
        if not isinstance(c, SensorConstraints):
            raise PatternTypeError(f"constraints must be a SensorConstraints or None, got {type(c).__name__}")
        h, w = check_shape(shape)
        self.constraints = c
        self.shape = (h, w)
        allowed = c.allowed_mask((h, w))
        if region is not None:
            allowed &= check_mask(region, "region", (h, w))
        self.allowed = np.ascontiguousarray(allowed)
        self.occ = np.zeros((h, w), dtype=bool)
        self.row_count = np.zeros(h, dtype=np.int64)
        self.row_cap = min(int(c.max_per_row), _BIG) if c.max_per_row is not None else _BIG
        self.band_of_col = c.band_of_column(w)
        self.band_count = np.zeros(int(c.column_bands or 1), dtype=np.int64)
        self.band_cap = min(int(c.max_per_band), _BIG) if c.max_per_band is not None else _BIG
        self.offy, self.offx = c.conflict_offsets((h, w))
        self.picks: list[int] = []

    def __len__(self) -> int:
        return len(self.picks)

    def _state(self):
        return (self.allowed, self.occ, self.row_count, self.row_cap, self.band_of_col, self.band_count,
                self.band_cap, self.offy, self.offx)

    def feasible(self, y: int, x: int) -> bool:
        """Whether pixel (y, x) can be added now."""
        return bool(_feasible(int(y), int(x), *self._state()))

    def add(self, y: int, x: int) -> None:
        """Add pixel (y, x) (no check; use :meth:`try_add` to check first)."""
        _take(int(y), int(x), self.occ, self.row_count, self.band_of_col, self.band_count)
        self.picks.append(int(y) * self.shape[1] + int(x))

    def try_add(self, y: int, x: int) -> bool:
        """Add pixel (y, x) if it is feasible; return whether it was added."""
        if self.feasible(y, x):
            self.add(y, x)
            return True
        return False

    def accept_in_order(self, flat: np.ndarray, need: int) -> np.ndarray:
        """Try the flat indices of ``flat`` in order, keeping feasible ones, until ``need`` are added."""
        flat = np.ascontiguousarray(flat, dtype=np.int64)
        if need <= 0 or flat.size == 0:
            return np.zeros(0, np.int64)
        got = _accept_in_order(flat, int(need), *self._state())
        self.picks.extend(int(i) for i in got)
        return got

    def feasible_map(self) -> np.ndarray:
        """Boolean (H, W) map of the pixels that can be added now (vectorised)."""
        h, w = self.shape
        ok = self.allowed & ~self.occ
        ok &= (self.row_count < self.row_cap)[:, None]
        ok &= (self.band_count < self.band_cap)[self.band_of_col][None, :]
        if self.offy.size and self.occ.any():
            r = int(max(np.abs(self.offy).max(), np.abs(self.offx).max()))
            pad = np.pad(self.occ, r)
            near = np.zeros((h, w), dtype=bool)
            for dy, dx in zip(self.offy, self.offx):
                near |= pad[r + dy : r + dy + h, r + dx : r + dx + w]
            ok &= ~near
        return ok

    def mask(self) -> np.ndarray:
        return self.occ.copy()

    # -- repair -----------------------------------------------------------------------------
    def repair(self, budget: int, priority: np.ndarray) -> None:
        """Reach ``budget`` by augmenting paths over rows and bands (no minimum distance).

        ``priority`` (flat, lower = preferred) chooses which free pixel of a (row, band) cell is
        added and which sample of a cell is removed (the least preferred). Each path adds one
        sample net: add in (r0, b0), remove from (r1, b0), add in (r1, b1), ..., add in (rk, bk),
        where row r0 and band bk have spare capacity.
        """
        if self.offy.size:
            return
        h, w = self.shape
        nb = self.band_count.size
        band = self.band_of_col
        while len(self.picks) < budget:
            free = self.allowed & ~self.occ
            # cells (r, b) with a free pixel / with a sample
            has_free = np.zeros((h, nb), dtype=bool)
            has_taken = np.zeros((h, nb), dtype=bool)
            fr, fc = np.nonzero(free)
            has_free[fr, band[fc]] = True
            tr, tc = np.nonzero(self.occ)
            has_taken[tr, band[tc]] = True
            # BFS from rows with spare capacity; row -> band via a free pixel, band -> row via a sample
            prev_band = np.full(nb, -1, np.int64)  # row that reached the band
            prev_row = np.full(h, -2, np.int64)  # band that reached the row (-1: start)
            queue = deque()
            for r in np.flatnonzero(self.row_count < self.row_cap):
                prev_row[r] = -1
                queue.append(int(r))
            end = -1
            while queue and end < 0:
                r = queue.popleft()
                for b in np.flatnonzero(has_free[r]):
                    if prev_band[b] >= 0:
                        continue
                    prev_band[b] = r
                    if self.band_count[b] < self.band_cap:
                        end = int(b)
                        break
                    for r2 in np.flatnonzero(has_taken[:, b]):
                        if prev_row[r2] == -2:
                            prev_row[r2] = b
                            queue.append(int(r2))
            if end < 0:
                return
            b = end
            while True:
                r = int(prev_band[b])
                cols = np.flatnonzero(free[r] & (band == b))
                flat = r * w + cols
                x = int(cols[np.argmin(priority[flat])])
                self.occ[r, x] = True
                self.row_count[r] += 1
                self.band_count[b] += 1
                self.picks.append(r * w + x)
                pb = int(prev_row[r])
                if pb == -1:
                    break
                # row r got one more: remove its least preferred sample in band pb
                cols = np.flatnonzero(self.occ[r] & (band == pb))
                flat = r * w + cols
                x = int(cols[np.argmax(priority[flat])])
                self.occ[r, x] = False
                self.row_count[r] -= 1
                self.band_count[pb] -= 1
                self.picks.remove(r * w + x)
                b = pb


def finish(tracker: Tracker, budget: int, priority: np.ndarray | None, what: str) -> np.ndarray:
    """Repair if short (:meth:`Tracker.repair`), then return the mask or raise ConfigError naming the shortfall.

    ``priority`` (flat, lower = preferred, ``None``: flat index order) steers the repair.
    """
    if len(tracker) < budget:
        if priority is None:
            priority = np.arange(tracker.shape[0] * tracker.shape[1], dtype=np.int64)
        tracker.repair(budget, priority)
    if len(tracker) < budget:
        raise ConfigError(f"cannot place {budget} {what} samples under the constraints "
                          f"({tracker.constraints.describe()}): only {len(tracker)} fit")
    assert len(tracker) == budget
    return tracker.mask()


def farthest_fill(tracker: Tracker, budget: int) -> None:
    """Add feasible pixels one by one at the largest distance from all samples (lowest index on ties).

    The top-up of the grid and superpixel patterns: Euclidean distance to the nearest sample
    (+inf when there is none), among the pixels feasible at each step (without constraints: the
    free pixels of the region). Stops early when no pixel is feasible.
    """
    need = budget - len(tracker)
    if need <= 0:
        return
    from scipy import ndimage

    h, w = tracker.shape
    if tracker.occ.any():
        dist2 = ndimage.distance_transform_edt(~tracker.occ) ** 2
    else:
        dist2 = np.full((h, w), np.inf)
    yy, xx = np.mgrid[:h, :w]
    ok = tracker.feasible_map()
    for _ in range(need):
        cand = np.where(ok, dist2, -1.0)
        idx = int(np.argmax(cand))
        if cand.flat[idx] < 0:
            return
        y, x = divmod(idx, w)
        tracker.add(y, x)
        np.minimum(dist2, (yy - y) ** 2 + (xx - x) ** 2, out=dist2)
        # update feasibility around the new sample only
        ok[y, x] = False
        if tracker.row_count[y] >= tracker.row_cap:
            ok[y, :] = False
        b = tracker.band_of_col[x]
        if tracker.band_count[b] >= tracker.band_cap:
            ok[:, tracker.band_of_col == b] = False
        if tracker.offy.size:
            yy2, xx2 = y + tracker.offy, x + tracker.offx
            inside = (yy2 >= 0) & (yy2 < h) & (xx2 >= 0) & (xx2 < w)
            ok[yy2[inside], xx2[inside]] = False



def check_pattern(mask: np.ndarray, constraints: SensorConstraints | None) -> list[str]:
    """The constraints that ``mask`` violates, as one-line descriptions (empty: all satisfied).

    Parameters
    ----------
    mask : ndarray of bool, shape (H, W)
        A sampling pattern.
    constraints : SensorConstraints or None
        ``None`` checks nothing (an empty list).

    Returns
    -------
    list of str

    Raises
    ------
    PatternTypeError
        (a TypeError) ``mask`` is not a boolean-like array, or ``constraints`` is not a
        SensorConstraints.
    ConfigError
        ``mask`` is not 2-D, or a constraint mask does not match its shape.
    """
    if constraints is not None and not isinstance(constraints, SensorConstraints):
        raise PatternTypeError(f"constraints must be a SensorConstraints or None, got {type(constraints).__name__}")
    c = constraints if constraints is not None else SensorConstraints()
    shape = np.shape(mask)
    if len(shape) != 2:
        raise ConfigError(f"pattern mask must be 2-D, got shape {shape}")
    mask = check_mask(mask, "pattern", shape)
    h, w = mask.shape
    out = []
    if (mask & ~c.allowed_mask((h, w))).any():
        out.append("samples outside the ROI / range mask")
    if c.max_per_row is not None and mask.sum(axis=1).max(initial=0) > c.max_per_row:
        out.append(f"a row has {int(mask.sum(axis=1).max())} > {c.max_per_row} samples")
    if c.column_bands is not None:
        per = np.bincount(c.band_of_column(w), weights=mask.sum(axis=0), minlength=c.column_bands)
        if per.max() > c.max_per_band:
            out.append(f"a column band has {int(per.max())} > {c.max_per_band} samples")
    if c.min_distance > 1:
        ys, xs = np.nonzero(mask)
        if ys.size > 1:
            from scipy.spatial import cKDTree

            pairs = cKDTree(np.c_[ys, xs]).query_pairs(np.nextafter(c.min_distance, 0))
            if pairs:
                out.append(f"{len(pairs)} pairs closer than {c.min_distance:g} px")
    return out


def check_constraints(constraints):
    """``None`` or a :class:`~qguide.patterns.constraints.SensorConstraints`."""
    if constraints is not None and not isinstance(constraints, SensorConstraints):
        raise PatternTypeError(f"constraints must be a SensorConstraints or None, got {type(constraints).__name__}")
    return constraints
