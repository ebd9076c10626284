"""Hardware constraints of a depth sensor, respected by every pattern generator at the exact budget.

A real scanning sensor (a LiDAR with a programmable pattern, a MEMS scanner) cannot fire any set of
B pixels: it has a limited number of returns per scan line, per group of columns, a minimum angular
separation between beams, a field of view, and a maximum range. :class:`SensorConstraints`
describes those limits; the ``constrained_*`` generators build a pattern with **exactly** B pixels
that satisfies all of them, or raise :class:`~qguide.errors.ConfigError` with a one-line message.

Constraints (all optional; a constraint that is ``None`` / 0 is off):

* ``max_per_row`` K: at most K samples in each image row;
* ``column_bands`` N with ``max_per_band`` K: the columns are split into N bands of near-equal width
  (column ``x`` is in band ``floor(x * N / W)``), at most K samples in each band;
* ``min_distance`` d: every pair of samples is at least d pixels apart (Euclidean, pixel centres);
  ``d <= 1`` is no constraint (distinct pixels are always >= 1 apart);
* ``roi``: a boolean (H, W) mask, samples only where it is True (the field of view);
* ``max_range_mask``: a boolean (H, W) mask, True where sampling is allowed, e.g. where Q-hat or
  RGB2Q does not predict depth beyond DT (a sample there would return nothing).

The generators (pixel order = flat row-major index ``y * W + x``):

* :func:`constrained_random` - a uniform random order of the allowed pixels, each accepted if it
  is still feasible;
* :func:`constrained_grid` - the grid pattern's points (:func:`~qguide.patterns.grid.grid_points`)
  that are feasible, topped up by farthest-point sampling among feasible pixels;
* :func:`constrained_superpixel` - SLIC centres, largest superpixels first, topped up likewise;
* :func:`constrained_gaussian_sampling` - paper Step 4 with the constraints *inside* the greedy
  loop: a maximum that violates a constraint is set to 0 in the working map (no attenuation) and
  the next maximum is taken; grid-share points and the shortfall fill respect them too. With no
  constraints its picks are exactly those of
  :func:`~qguide.patterns.gaussian.gaussian_sampling_reference`.
  :func:`constrained_gaussian_sampling_reference` is the plain ``argmax``-per-pick loop;
* :func:`constrained_pattern` - the dispatcher by pattern name (as
  :func:`~qguide.patterns.make_pattern`).

Exactness and feasibility. Every constraint only ever *removes* candidates as samples are added
(it is monotone), so a single pass over an order of candidates gives a maximal feasible set. When
that set is smaller than B and there is no minimum distance, a repair step runs augmenting paths
of the row/band transportation problem (add a pixel, remove one in the same band from another row,
add one in that row, ...), which reaches B whenever B is feasible. :meth:`SensorConstraints.validate`
decides feasibility exactly for rows, bands and masks (a max-flow), and checks necessary bounds for
the minimum distance (per-row and per-column 1-D packing, Oler's packing inequality); a minimum
distance close to its packing limit can still make the greedy placement fail, which raises
:class:`~qguide.errors.ConfigError` naming how many samples could be placed.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections import deque

import numpy as np

from qguide.errors import ConfigError
from qguide.patterns._checks import check_budget, check_grid_fraction, check_shape, check_sigma
from qguide.patterns.gaussian import HAVE_NUMBA, _prepare, attenuation_kernel
from qguide.patterns.grid import grid_points
from qguide.patterns.random import as_generator

if HAVE_NUMBA:
    from numba import njit

    from qguide.patterns._maxtiles import _TILE_H, _TILE_W, _band_argmax, _first_band, _tile_argmax
else:  # pragma: no cover - numba is a declared dependency

    def njit(*args, **kwargs):
        if args and callable(args[0]):
            return args[0]
        return lambda f: f


__all__ = [
    "SensorConstraints",
    "Tracker",
    "constrained_random",
    "constrained_grid",
    "constrained_superpixel",
    "constrained_gaussian_sampling",
    "constrained_gaussian_sampling_reference",
    "constrained_importance",
    "constrained_pattern",
    "check_pattern",
]

_BIG = np.iinfo(np.int64).max // 4


def _opt_int(value, name: str, lo: int = 1):
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < lo:
        raise ConfigError(f"{name} must be an integer >= {lo}, got {value!r}")
    return int(value)


def _opt_mask(value, name: str, shape):
    if value is None:
        return None
    m = np.asarray(value)
    if m.shape != tuple(shape):
        raise ConfigError(f"{name} mask is {m.shape}, frame is {tuple(shape)}")
    if m.dtype != bool:
        if not np.issubdtype(m.dtype, np.number):
            raise ConfigError(f"{name} mask must be boolean, got {m.dtype}")
        m = m != 0
    return m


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
        Region of interest; samples only where True.
    max_range_mask : ndarray of bool (H, W), optional
        True where sampling is allowed (e.g. where Q-hat does not predict beyond DT).

    Examples
    --------
    >>> c = SensorConstraints(max_per_row=2)
    >>> c.validate((4, 8), 8)
    8
    >>> c.validate((4, 8), 9)
    Traceback (most recent call last):
    ...
    qguide.errors.ConfigError: budget 9 is infeasible: at most 2 samples in each of 4 rows allow 8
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
        if isinstance(d, bool) or not isinstance(d, numbers.Real) or not math.isfinite(d) or d < 0:
            raise ConfigError(f"min_distance must be a finite number >= 0, got {d!r}")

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
        return (np.arange(width, dtype=np.int64) * n) // width

    def conflict_offsets(self) -> tuple[np.ndarray, np.ndarray]:
        """Offsets (dy, dx) != (0, 0) with ``dy^2 + dx^2 < d^2``: pixels too close to a sample."""
        d = float(self.min_distance)
        if d <= 1:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        r = int(math.ceil(d))
        dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
        sel = (dy * dy + dx * dx < d * d) & ~((dy == 0) & (dx == 0))
        return dy[sel].astype(np.int64), dx[sel].astype(np.int64)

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
            allowed &= _opt_mask(region, "region", (h, w))
        n_allowed = int(allowed.sum())
        if budget > n_allowed:
            raise ConfigError(f"budget {budget} is infeasible: only {n_allowed} pixels are allowed by the ROI/range masks")
        if self.max_per_row is not None:
            cap = int(np.minimum(allowed.sum(axis=1), self.max_per_row).sum())
            if budget > cap:
                rows = int(allowed.any(axis=1).sum())
                raise ConfigError(f"budget {budget} is infeasible: at most {self.max_per_row} samples in each of "
                                  f"{rows} rows allow {cap}")
        band = self.band_of_column(w)
        if self.column_bands is not None:
            per_band = np.bincount(band, weights=allowed.sum(axis=0), minlength=self.column_bands).astype(np.int64)
            cap = int(np.minimum(per_band, self.max_per_band).sum())
            if budget > cap:
                raise ConfigError(f"budget {budget} is infeasible: {self.column_bands} column bands x at most "
                                  f"{self.max_per_band} samples allow {cap}")
        if self.max_per_row is not None and self.column_bands is not None:
            cap = _row_band_maxflow(allowed, band, self.column_bands, self.max_per_row, self.max_per_band)
            if budget > cap:
                raise ConfigError(f"budget {budget} is infeasible: rows (max {self.max_per_row}) and column bands "
                                  f"(max {self.max_per_band}) together allow {cap} samples")
        d = float(self.min_distance)
        if d > 1:
            step = int(math.ceil(d))  # samples in one row (column) are >= ceil(d) apart
            row_cap = np.array([_packing_1d(allowed[y], step) for y in range(h)])
            if self.max_per_row is not None:
                row_cap = np.minimum(row_cap, self.max_per_row)
            col_cap = sum(_packing_1d(allowed[:, x], step) for x in range(w))
            ys, xs = np.nonzero(allowed)
            a, b = float(ys.max() - ys.min()), float(xs.max() - xs.min())
            oler = int(math.floor(2 / math.sqrt(3) * a * b / (d * d) + (a + b) / d + 1))
            cap = min(int(row_cap.sum()), int(col_cap), oler)
            if budget > cap:
                raise ConfigError(f"budget {budget} is infeasible: a minimum distance of {d:g} px allows at most "
                                  f"{cap} samples in the allowed region")
        return budget


def _packing_1d(line: np.ndarray, step: int) -> int:
    """Most samples at mutual distance >= ``step`` among the True entries of ``line`` (greedy is optimal)."""
    n, last = 0, -_BIG
    for i in np.flatnonzero(line):
        if i - last >= step:
            n += 1
            last = i
    return n


def _row_band_maxflow(allowed, band, n_bands, row_cap, band_cap) -> int:
    """Most samples with at most ``row_cap`` per row and ``band_cap`` per band (max-flow)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import maximum_flow

    h, w = allowed.shape
    cell = np.zeros((h, n_bands), dtype=np.int64)
    np.add.at(cell, (slice(None), band), allowed.astype(np.int64))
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
        h, w = check_shape(shape)
        self.constraints = c
        self.shape = (h, w)
        allowed = c.allowed_mask((h, w))
        if region is not None:
            allowed &= _opt_mask(region, "region", (h, w))
        self.allowed = np.ascontiguousarray(allowed)
        self.occ = np.zeros((h, w), dtype=bool)
        self.row_count = np.zeros(h, dtype=np.int64)
        self.row_cap = int(c.max_per_row) if c.max_per_row is not None else _BIG
        self.band_of_col = c.band_of_column(w)
        self.band_count = np.zeros(int(c.column_bands or 1), dtype=np.int64)
        self.band_cap = int(c.max_per_band) if c.max_per_band is not None else _BIG
        self.offy, self.offx = c.conflict_offsets()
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


def _finish(tracker: Tracker, budget: int, priority: np.ndarray | None, what: str) -> np.ndarray:
    """Repair if short, then return the mask or raise ConfigError naming the shortfall."""
    if len(tracker) < budget and priority is not None:
        tracker.repair(budget, priority)
    if len(tracker) < budget:
        raise ConfigError(f"cannot place {budget} {what} samples under the constraints "
                          f"({tracker.constraints.describe()}): only {len(tracker)} fit")
    assert len(tracker) == budget
    return tracker.mask()


def _farthest_fill(tracker: Tracker, budget: int) -> None:
    """Add feasible pixels one by one at the largest distance from all samples (lowest index on ties).

    The same rule as the superpixel pattern's fill (Euclidean distance to the nearest sample,
    +inf when there is none), restricted to the pixels feasible at each step.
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


def _distance_priority(tracker: Tracker) -> np.ndarray:
    """Repair priority for spatial patterns: flat index order (deterministic)."""
    h, w = tracker.shape
    return np.arange(h * w, dtype=np.int64)


# ---- generators ----------------------------------------------------------------------------
def constrained_random(shape, budget: int, rng, constraints: SensorConstraints | None = None,
                       region: np.ndarray | None = None) -> np.ndarray:
    """Uniform random pattern under the constraints, exactly ``budget`` samples.

    The allowed pixels (ROI, range mask, optional ``region``) are visited in a uniformly random
    order (``rng.permutation``) and each is accepted if it is still feasible; deterministic for a
    given seed. A maximal set smaller than the budget is repaired (rows/bands) or refused.
    """
    c = constraints if constraints is not None else SensorConstraints()
    h, w = check_shape(shape)
    rng = as_generator(rng)
    budget = c.validate((h, w), budget, region=region)
    tr = Tracker(c, (h, w), region=region)
    cand = np.flatnonzero(tr.allowed)
    order = cand[rng.permutation(cand.size)]
    tr.accept_in_order(order, budget)
    priority = np.full(h * w, _BIG, dtype=np.int64)
    priority[order] = np.arange(order.size)
    return _finish(tr, budget, priority, "random")


def constrained_grid(shape, budget: int, constraints: SensorConstraints | None = None) -> np.ndarray:
    """The grid pattern under the constraints, exactly ``budget`` samples.

    The points of :func:`~qguide.patterns.grid.grid_points` (row-major) that are feasible are
    kept; the rest of the budget is topped up by farthest-point sampling among feasible pixels.
    Without constraints this is :func:`~qguide.patterns.grid.grid_pattern`.
    """
    c = constraints if constraints is not None else SensorConstraints()
    h, w = check_shape(shape)
    budget = c.validate((h, w), budget)
    tr = Tracker(c, (h, w))
    rr, cc = grid_points((h, w), budget)
    tr.accept_in_order(rr * w + cc, budget)
    _farthest_fill(tr, budget)
    return _finish(tr, budget, _distance_priority(tr), "grid")


def _superpixel_centres(rgb, budget, compactness, allowed, max_tries=4):
    """Centres and sizes of SLIC superpixels inside ``allowed`` (the retry rule of superpixel_pattern)."""
    from skimage.segmentation import slic

    from qguide.patterns.superpixel import _centres

    request, best = budget, None
    for _ in range(max_tries):
        labels = slic(rgb, n_segments=max(1, request), compactness=compactness, start_label=0, channel_axis=-1)
        centres, sizes, _ = _centres(labels)
        inside = allowed.ravel()[centres]
        centres, sizes = centres[inside], sizes[inside]
        k = centres.size
        if best is None or abs(k - budget) < abs(best[0].size - budget) or k >= budget > best[0].size:
            best = (centres, sizes)
        if k >= budget:
            break
        request = int(np.ceil(request * budget / max(k, 1))) + 1
    return best


def constrained_superpixel(rgb: np.ndarray, budget: int, constraints: SensorConstraints | None = None,
                           compactness: float = 20.0) -> np.ndarray:
    """SLIC superpixel centres under the constraints, exactly ``budget`` samples.

    The centres (the pixel of each superpixel nearest its centre of mass, as in
    :func:`~qguide.patterns.superpixel.superpixel_pattern`) are tried largest superpixel first
    (ties by lowest flat index) and kept if feasible; the rest is topped up by farthest-point
    sampling among feasible pixels. Without constraints this is ``superpixel_pattern``.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ConfigError(f"rgb must be (H, W, 3), got {rgb.shape}")
    c = constraints if constraints is not None else SensorConstraints()
    h, w = rgb.shape[:2]
    budget = c.validate((h, w), budget)
    tr = Tracker(c, (h, w))
    centres, sizes = _superpixel_centres(rgb, budget, compactness, tr.allowed)
    order = centres[np.lexsort((centres, -sizes))]
    tr.accept_in_order(order, budget)
    _farthest_fill(tr, budget)
    return _finish(tr, budget, _distance_priority(tr), "superpixel")


def _gaussian_setup(q, budget, sigma, constraints, grid_fraction, border):
    c = constraints if constraints is not None else SensorConstraints()
    q = np.asarray(q)
    if q.ndim != 2:
        raise ConfigError(f"q must be a 2-D map, got shape {q.shape}")
    check_sigma(sigma)
    check_grid_fraction(grid_fraction)
    budget = c.validate(q.shape, budget)
    tr = Tracker(c, q.shape)
    allowed = None if tr.allowed.all() else tr.allowed
    work, _, _ = _prepare(q, budget, sigma, 0.0, border, allowed)  # the grid share is done here
    n_grid = int(math.floor(grid_fraction * budget))
    if n_grid > 0:
        rr, cc = grid_points(q.shape, n_grid)
        flat = rr * q.shape[1] + cc
        tr.accept_in_order(flat, n_grid)
        work.flat[flat] = 0.0  # rejected grid points stay infeasible (constraints are monotone)
    return c, q, budget, tr, allowed, work


def _gaussian_finish(q, budget, tr, allowed):
    """Shortfall fill: feasible pixels in decreasing original q (ties by lowest flat index)."""
    h, w = tr.shape
    fill_q = q if allowed is None else np.where(allowed, q, 0.0)
    qq = np.where(np.isfinite(fill_q), fill_q, 0.0).ravel()
    everything = np.arange(h * w)
    order = np.lexsort((everything, -qq))
    if len(tr) < budget:
        tr.accept_in_order(order, budget - len(tr))
    priority = np.empty(h * w, dtype=np.int64)
    priority[order] = np.arange(order.size)
    return _finish(tr, budget, priority, "importance")


def constrained_gaussian_sampling_reference(q, budget: int, sigma: float, constraints: SensorConstraints | None = None,
                                            grid_fraction: float = 0.05, border: int = 0, return_order: bool = False):
    """Plain greedy Gaussian sampling (Eqs. 6-7) with the constraints inside the loop.

    Each step takes ``argmax`` of the working map (lowest flat index on ties) and stops when the
    maximum is <= 0. A maximum that is not feasible is set to 0 (no attenuation, no sample) and the
    next maximum is taken; a feasible one is sampled, the window around it is multiplied by
    :func:`~qguide.patterns.gaussian.attenuation_kernel` and the pick is set to 0. The grid share
    ``floor(alpha B)`` keeps its feasible points; the shortfall (exhausted map) is filled with
    feasible pixels by decreasing original q. Without constraints the picks equal
    :func:`~qguide.patterns.gaussian.gaussian_sampling_reference`.
    """
    c, q, budget, tr, allowed, work = _gaussian_setup(q, budget, sigma, constraints, grid_fraction, border)
    H, W = work.shape
    kern = attenuation_kernel(sigma)
    r = kern.shape[0] // 2
    while len(tr) < budget:
        idx = int(np.argmax(work))
        if work.flat[idx] <= 0.0:
            break
        y, x = divmod(idx, W)
        if not tr.feasible(y, x):
            work[y, x] = 0.0
            continue
        y0, y1 = max(0, y - r), min(H, y + r + 1)
        x0, x1 = max(0, x - r), min(W, x + r + 1)
        work[y0:y1, x0:x1] *= kern[y0 - y + r : y1 - y + r, x0 - x + r : x1 - x + r]
        work[y, x] = 0.0
        tr.add(y, x)
    mask = _gaussian_finish(q, budget, tr, allowed)
    return (mask, np.asarray(tr.picks, dtype=np.int64)) if return_order else mask


if HAVE_NUMBA:

    @njit(cache=True, nogil=True)
    def _greedy_constrained_numba(work, kern, n_steps, allowed, occ, row_count, row_cap, band_of_col,
                                  band_count, band_cap, offy, offx):  # pragma: no cover - compiled
        """:func:`constrained_gaussian_sampling_reference`'s loop with the tile/band max hierarchy
        of :func:`qguide.patterns.gaussian._greedy_numba` (same values, same picks)."""
        th = _TILE_H
        tw = _TILE_W
        H, W = work.shape
        bits = work.view(np.int64)
        r = kern.shape[0] // 2
        nty = (H + th - 1) // th
        ntx = (W + tw - 1) // tw
        tmax = np.empty((nty, ntx), dtype=np.int64)
        tidx = np.empty((nty, ntx), dtype=np.int64)
        trow = np.empty((nty, ntx), dtype=np.int64)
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
            if bmax[tb] <= 0:
                break
            idx = bidx[tb]
            y = idx // W
            x = idx - y * W
            if _feasible(y, x, allowed, occ, row_count, row_cap, band_of_col, band_count, band_cap, offy, offx):
                y0 = max(0, y - r)
                y1 = min(H, y + r + 1)
                x0 = max(0, x - r)
                x1 = min(W, x + r + 1)
                kx0 = x0 - x + r
                for yy in range(y0, y1):
                    ky = yy - y + r
                    for xx in range(x0, x1):
                        work[yy, xx] *= kern[ky, kx0 + xx - x0]
                work[y, x] = 0.0
                _take(y, x, occ, row_count, band_of_col, band_count)
                out[n] = idx
                n += 1
            else:  # skipped: zeroed, no attenuation
                work[y, x] = 0.0
                y0 = y
                y1 = y + 1
                x0 = x
                x1 = x + 1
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


def constrained_gaussian_sampling(q, budget: int, sigma: float, constraints: SensorConstraints | None = None,
                                  grid_fraction: float = 0.05, border: int = 0, return_order: bool = False):
    """Gaussian sampling (paper Step 4) honouring sensor constraints; exactly ``budget`` samples.

    The same picks, in the same order, as :func:`constrained_gaussian_sampling_reference` (which
    documents the rule), computed by a compiled kernel that keeps tile and band maxima instead of
    an ``argmax`` over the whole map per pick. Without constraints the picks are those of
    :func:`~qguide.patterns.gaussian.gaussian_sampling_reference`.

    Parameters
    ----------
    q : ndarray (H, W)
        Importance map (Q or Q-hat), non-negative; NaN counts as 0.
    budget : int
        Exact number of samples B.
    sigma : float
        Attenuation kernel width (Eq. 6).
    constraints : SensorConstraints, optional
    grid_fraction, border
        As for :func:`~qguide.patterns.gaussian.gaussian_sampling`.
    return_order : bool
        Also return the flat indices in pick order (grid, greedy, fill, then any repair).

    Raises
    ------
    ConfigError
        The constraints make the budget infeasible.
    """
    if not HAVE_NUMBA:  # pragma: no cover
        return constrained_gaussian_sampling_reference(q, budget, sigma, constraints, grid_fraction, border, return_order)
    c, q, budget, tr, allowed, work = _gaussian_setup(q, budget, sigma, constraints, grid_fraction, border)
    need = budget - len(tr)
    if need > 0:
        got = _greedy_constrained_numba(work, attenuation_kernel(sigma), need, *tr._state())
        tr.picks.extend(int(i) for i in got)
    mask = _gaussian_finish(q, budget, tr, allowed)
    return (mask, np.asarray(tr.picks, dtype=np.int64)) if return_order else mask


def constrained_importance(q, budget: int, sigma: float, constraints: SensorConstraints | None = None,
                           smoothing: float = 0.0, grid_fraction: float = 0.05, border: int = 0) -> np.ndarray:
    """:func:`~qguide.patterns.importance.importance_pattern` (optional blur + Gaussian sampling) under constraints."""
    from qguide.patterns.importance import smooth_map

    qs = smooth_map(q, smoothing)
    qs[~(np.asarray(q) > 0)] = 0.0
    return constrained_gaussian_sampling(qs, budget, sigma, constraints, grid_fraction=grid_fraction, border=border)


KINDS = ("random", "random_valid", "grid", "superpixel", "importance", "oracle")


def constrained_pattern(kind: str, shape, budget: int, constraints: SensorConstraints | None = None, *, rng=None,
                        rgb: np.ndarray | None = None, q: np.ndarray | None = None, valid: np.ndarray | None = None,
                        sigma: float = 2.0, smoothing: float = 0.0, grid_fraction: float = 0.05, border: int = 0,
                        compactness: float = 20.0) -> np.ndarray:
    """Build a constrained pattern by name (the kinds of :func:`~qguide.patterns.make_pattern`).

    ``random_valid`` draws inside ``valid`` (pixels with ground truth); ``importance`` / ``oracle``
    run :func:`constrained_importance` on ``q`` (Q-hat or true Q) with ``smoothing``.
    """
    if kind == "random":
        return constrained_random(shape, budget, rng, constraints)
    if kind == "random_valid":
        if valid is None:
            raise ConfigError("the random_valid pattern needs the valid mask")
        return constrained_random(shape, budget, rng, constraints, region=valid)
    if kind == "grid":
        return constrained_grid(shape, budget, constraints)
    if kind == "superpixel":
        if rgb is None:
            raise ConfigError("the superpixel pattern needs the RGB image")
        return constrained_superpixel(rgb, budget, constraints, compactness=compactness)
    if kind in ("importance", "oracle"):
        if q is None:
            raise ConfigError(f"the {kind} pattern needs an importance map")
        if tuple(np.shape(q)) != tuple(check_shape(shape)):
            raise ConfigError(f"importance map is {np.shape(q)}, frame is {tuple(shape)}")
        return constrained_importance(q, budget, sigma, constraints, smoothing=smoothing,
                                      grid_fraction=grid_fraction, border=border)
    raise ConfigError(f"unknown pattern {kind!r}; expected one of {', '.join(KINDS)}")


def check_pattern(mask: np.ndarray, constraints: SensorConstraints | None) -> list[str]:
    """The constraints that ``mask`` violates, as one-line descriptions (empty: all satisfied)."""
    c = constraints if constraints is not None else SensorConstraints()
    mask = np.asarray(mask, dtype=bool)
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
