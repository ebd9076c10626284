"""Q-hat upsampling and pre-blur in one separable linear operator (paper Step 4's input map).

At a frame larger than the training scale the Sampler predicts Q-hat at the training scale,
resamples it bilinearly to the frame (``cv2.resize``, ``INTER_LINEAR``) and blurs the result
with a Gaussian of ``smoothing`` frame pixels (:func:`~qguide.patterns.importance.smooth_map`,
``scipy.ndimage.gaussian_filter``, ``mode="nearest"``). Both steps are separable and linear, so
together they are ``A @ q @ B.T`` with ``A = G_H U_H`` (H x h) and ``B = G_W U_W`` (W x w): the
bilinear resampling matrices ``U`` (built by ``cv2.resize`` itself, so they hold cv2's own
weights) filtered by scipy's own 1-D Gaussian with nearest padding. The product runs at Q-hat's
resolution on one side, in two matrix products of a few tens of megaflops, instead of a
113-tap filter over every frame pixel (sigma 13.9 px at 1280x720).

The operator is the same as the plain two-step computation in exact arithmetic; only the float
rounding differs (cv2 resamples in float32, scipy filters in float64 in another order), so the
maps agree to about 1e-6 relative and the greedy picks of :func:`gaussian_sampling` on them can
differ where two pixels are that close. :func:`upsample_smooth_reference` is the two-step
specification, tested against :class:`UpsampleSmooth`.

References
----------
Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022, Steps 3-4.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

from qguide.core.errors import ConfigError
from qguide.patterns._checks import check_importance, check_shape

try:  # numba is a declared dependency; without it the operator runs as two dense matrix products
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    njit = None
    HAVE_NUMBA = False

__all__ = ["UpsampleSmooth", "upsample_smooth", "upsample_smooth_reference", "bilinear_matrix"]


def _resize_linear(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    h, w = size
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)


def bilinear_matrix(n_in: int, n_out: int) -> np.ndarray:
    """The (n_out, n_in) float64 matrix of ``cv2.resize(..., INTER_LINEAR)`` along one axis.

    Column ``j`` is cv2's resampling of the unit impulse at input index ``j`` (an identity image
    resized along its rows), so ``U @ x`` is cv2's bilinear resampling of a column ``x`` up to
    its float32 rounding.
    """
    eye = np.eye(n_in, dtype=np.float32)
    return _resize_linear(eye, (n_out, n_in)).astype(np.float64)


def _band(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``m``, the first and one-past-last column holding a nonzero (rows are contiguous bands)."""
    nz = m != 0
    any_ = nz.any(axis=1)
    lo = np.where(any_, nz.argmax(axis=1), 0)
    hi = np.where(any_, m.shape[1] - nz[:, ::-1].argmax(axis=1), 0)
    return lo.astype(np.int64), hi.astype(np.int64)


if HAVE_NUMBA:

    @njit(cache=True, nogil=True)
    def _banded_apply(q, a, alo, ahi, bt, blo, bhi, tmp, out):  # pragma: no cover - compiled
        """``out[:, :W] = a @ q @ bt`` skipping the zeros outside the bands.

        ``a`` (H, h) with per-row bands ``[alo, ahi)``; ``bt`` (w, W) with per-row bands
        ``[blo, bhi)``; ``tmp`` (h, W) float64 scratch; ``out`` (H, >= W). Both products are
        row-by-row multiply-adds over contiguous rows (they vectorise), terms summed in
        increasing index order.
        """
        h, w = q.shape
        W = bt.shape[1]
        for i in range(h):
            t = tmp[i]
            t[:] = 0.0
            for j in range(w):
                c = q[i, j]
                r = bt[j]
                for x in range(blo[j], bhi[j]):
                    t[x] += c * r[x]
        for y in range(a.shape[0]):
            o = out[y]
            o[:W] = 0.0
            for i in range(alo[y], ahi[y]):
                c = a[y, i]
                t = tmp[i]
                for x in range(W):
                    o[x] += c * t[x]


def _axis_operator(n_in: int, n_out: int, smoothing: float) -> np.ndarray:
    from scipy.ndimage import gaussian_filter1d

    u = bilinear_matrix(n_in, n_out)
    if smoothing == 0:
        return u
    return gaussian_filter1d(u, smoothing, axis=0, mode="nearest")


class UpsampleSmooth:
    """``smooth_map(max(resize(q, size), 0), smoothing)`` as ``A @ q @ B.T`` for one geometry.

    Parameters
    ----------
    small : (int, int)
        Q-hat's (h, w).
    size : (int, int)
        The frame's (H, W), with ``H >= h`` and ``W >= w`` (bilinear enlargement on both axes).
    smoothing : float
        Blur sigma in frame pixels (0: resampling only).

    Notes
    -----
    Build once per frame geometry (:func:`upsample_smooth` keeps the last few); the operator
    matrices take ``(H h + W w) * 8`` bytes (1.2 MB at 1280x720 from 185x104).
    """

    def __init__(self, small, size, smoothing: float):
        h, w = check_shape(small)
        H, W = check_shape(size)
        if H < h or W < w:
            raise ConfigError(f"UpsampleSmooth enlarges: frame {(H, W)} is smaller than Q-hat {(h, w)} on an axis")
        smoothing = float(smoothing)
        if not np.isfinite(smoothing) or smoothing < 0:
            raise ConfigError(f"smoothing must be a finite number >= 0, got {smoothing!r}")
        self.small, self.size, self.smoothing = (h, w), (H, W), smoothing
        self.a = _axis_operator(h, H, smoothing)  # (H, h)
        self.b = _axis_operator(w, W, smoothing)  # (W, w)
        self.bt = np.ascontiguousarray(self.b.T)  # (w, W)
        self._alo, self._ahi = _band(self.a)
        self._blo, self._bhi = _band(self.bt)
        self._tmp = threading.local()
        self._uy = bilinear_matrix(h, H) if smoothing else self.a
        self._uxt = np.ascontiguousarray(bilinear_matrix(w, W).T) if smoothing else self.bt
        self._uylo, self._uyhi = _band(self._uy)
        self._uxlo, self._uxhi = _band(self._uxt)

    def __call__(self, q: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The (H, W) float64 map: blurred where the resampled Q-hat is > 0, exactly 0 elsewhere.

        ``q`` must be (h, w), finite and >= 0 (DataError otherwise). ``out``: an (H, W) float64
        C-contiguous array to write into.
        """
        q = check_importance(q, "q")
        if q.shape != self.small:
            raise ConfigError(f"q is {q.shape}, this operator resamples {self.small} maps")
        q = np.ascontiguousarray(q, dtype=np.float64)
        H, W = self.size
        if out is None:
            out = np.empty((H, W), dtype=np.float64)
        elif not isinstance(out, np.ndarray) or out.shape != (H, W) or out.dtype != np.float64 or out.strides[1] != 8:
            raise ConfigError(f"out must be an ({H}, {W}) float64 array with contiguous rows, got "
                              f"{getattr(out, 'shape', type(out).__name__)} {getattr(out, 'dtype', '')}")
        res = self._apply(q, self.a, self._alo, self._ahi, self.bt, self._blo, self._bhi, out)
        if not (q > 0).all():  # the resampled map is 0 where every neighbour it mixes is 0
            reach = getattr(self._tmp, "reach", None)
            if reach is None:
                reach = self._tmp.reach = np.empty((H, W), dtype=np.float64)
            ind = (q > 0).astype(np.float64)
            self._apply(ind, self._uy, self._uylo, self._uyhi, self._uxt, self._uxlo, self._uxhi, reach)
            res[reach <= 0] = 0.0
        return res

    def _apply(self, q, a, alo, ahi, bt, blo, bhi, out):
        """``out = a @ q @ bt`` (banded with Numba; this thread's scratch row buffer)."""
        if not HAVE_NUMBA:  # pragma: no cover - numba is a declared dependency
            return np.matmul(a, q @ bt, out=out)
        tmp = getattr(self._tmp, "buf", None)
        if tmp is None:
            tmp = self._tmp.buf = np.empty((self.small[0], self.size[1]), dtype=np.float64)
        _banded_apply(q, a, alo, ahi, bt, blo, bhi, tmp, out)
        return out


_cache: OrderedDict = OrderedDict()
_cache_lock = threading.Lock()
#: operators :func:`upsample_smooth` keeps (one per frame geometry and blur)
CACHE_SIZE = 8


def upsample_smooth(q: np.ndarray, size, smoothing: float, out: np.ndarray | None = None) -> np.ndarray:
    """Bilinear resampling of Q-hat to ``size`` and the pre-blur in one step (cached operator).

    Parameters
    ----------
    q : ndarray (h, w)
        Q-hat at RGB2Q's resolution, finite and >= 0.
    size : (int, int)
        The frame's (H, W), not smaller than ``q`` on either axis.
    smoothing : float
        Blur sigma in frame pixels.
    out : ndarray (H, W) float64, optional

    Returns
    -------
    ndarray (H, W) float64
        :func:`upsample_smooth_reference` up to float rounding (about 1e-6 relative).

    Examples
    --------
    >>> q = np.random.default_rng(0).random((12, 16))
    >>> m = upsample_smooth(q, (48, 64), 4.0)
    >>> bool(np.allclose(m, upsample_smooth_reference(q, (48, 64), 4.0), rtol=1e-5, atol=1e-7))
    True
    """
    q = np.asarray(q)
    key = (tuple(q.shape), tuple(int(v) for v in size), float(smoothing))
    with _cache_lock:
        op = _cache.get(key)
        if op is not None:
            _cache.move_to_end(key)
    if op is None:
        op = UpsampleSmooth(q.shape, size, smoothing)
        with _cache_lock:
            _cache[key] = op
            while len(_cache) > CACHE_SIZE:
                _cache.popitem(last=False)
    return op(q, out=out)


def upsample_smooth_reference(q: np.ndarray, size, smoothing: float) -> np.ndarray:
    """The plain two steps: ``cv2`` bilinear resize (float32), clip at 0, ``smooth_map``, re-zero.

    What the Sampler computed before the fused operator: the specification it is tested against.
    """
    from qguide.patterns.importance import smooth_map

    q = check_importance(q, "q")
    up = np.maximum(_resize_linear(np.asarray(q, dtype=np.float32), tuple(int(v) for v in size)), 0.0)
    qs = smooth_map(up, smoothing)
    qs[~(up > 0)] = 0.0
    return qs
