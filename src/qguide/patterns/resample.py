"""Q-hat upsampling and pre-blur for a frame larger than RGB2Q's (paper Step 4's input map).

At a frame larger than the training scale the Sampler predicts Q-hat at the training scale
(h, w) and Gaussian sampling needs a map at the frame's (H, W), blurred by the model's pre-blur
``smoothing`` (given in frame pixels). The blur is done where it is cheapest, at Q-hat's own
resolution, with the sigma scaled to it per axis (``smoothing * h / H`` and ``smoothing * w /
W``, scipy's Gaussian with nearest padding, as :func:`~qguide.patterns.importance.smooth_map`);
the blurred map is then resampled bilinearly to the frame (``cv2.resize``, ``INTER_LINEAR``)
and set to exactly 0 where the resampled Q-hat itself is 0 (beyond DT, as ``smooth_map`` keeps
it). Every step is separable and linear, so :class:`UpsampleSmooth` holds, once per geometry,
the 1-D operators as banded matrices (scipy's own Gaussian weights, cv2's own bilinear weights)
and applies them with a banded Numba kernel straight into the sampling kernel's workspace: the
blur costs ``h w`` times its taps instead of ``H W`` times (16x fewer at 640x480 from 160x120),
and the resampling two taps per frame pixel.

Until issue 30 the blur ran after the resampling, at the frame's resolution (a 113-tap filter
over every pixel at 1280x720). Both orders give nearly the same map (largest difference 5% of
its maximum on the kitchen's test frames) and the same quality of pattern: on the 50 test
frames of the 7-Scenes kitchen at their native 640x480 (B = 3072, shipped ``indoor`` model)
the blur at Q-hat's resolution gives RMSE -0.6% (interpolation) and -0.3% (the model's network)
against the blur at the frame's, lower on 26 and 23 of the 50 frames (``docs/results/online.md``).

:func:`upsample_smooth_reference` is the plain specification (scipy blur, cv2 resize, re-zero),
tested against :class:`UpsampleSmooth`.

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


def _blur_operator(n: int, sigma: float) -> np.ndarray | None:
    """The (n, n) matrix of scipy's 1-D Gaussian (nearest padding) along one axis; None for sigma 0."""
    from scipy.ndimage import gaussian_filter1d

    if sigma == 0:
        return None
    return gaussian_filter1d(np.eye(n), sigma, axis=0, mode="nearest")


class UpsampleSmooth:
    """Q-hat blurred at its own resolution, resampled bilinearly to the frame, for one geometry.

    ``resize(gaussian_filter(q, (smoothing h/H, smoothing w/W)), size)``, exactly 0 where
    ``resize(q, size)`` is 0, as the banded products ``U_H (G_h q G_w^T) U_W^T``.

    Parameters
    ----------
    small : (int, int)
        Q-hat's (h, w).
    size : (int, int)
        The frame's (H, W), with ``H >= h`` and ``W >= w`` (bilinear enlargement on both axes).
    smoothing : float
        Blur sigma in frame pixels (0: resampling only); it is applied at Q-hat's resolution.

    Notes
    -----
    Build once per frame geometry (:func:`upsample_smooth` keeps the last few); the operator
    matrices take ``(H h + W w + h^2 + w^2) * 8`` bytes (1.6 MB at 1280x720 from 213x120).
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
        self.sigmas = (smoothing * h / H, smoothing * w / W)  # the blur at Q-hat's resolution, per axis
        self._uy = bilinear_matrix(h, H)  # (H, h)
        self._uxt = np.ascontiguousarray(bilinear_matrix(w, W).T)  # (w, W)
        self._uylo, self._uyhi = _band(self._uy)
        self._uxlo, self._uxhi = _band(self._uxt)
        gy, gx = _blur_operator(h, self.sigmas[0]), _blur_operator(w, self.sigmas[1])
        self._blur = None
        if gy is not None:
            gxt = np.ascontiguousarray(gx.T)
            self._blur = (gy, *_band(gy), gxt, *_band(gxt))
        self._tmp = threading.local()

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
        small = q
        if self._blur is not None:
            small = self._scratch("small", self.small)
            self._apply(q, *self._blur, small)
        res = self._apply(small, self._uy, self._uylo, self._uyhi, self._uxt, self._uxlo, self._uxhi, out)
        if not (q > 0).all():  # the resampled map is 0 where every neighbour it mixes is 0
            reach = self._scratch("reach", (H, W))
            ind = (q > 0).astype(np.float64)
            self._apply(ind, self._uy, self._uylo, self._uyhi, self._uxt, self._uxlo, self._uxhi, reach)
            res[reach <= 0] = 0.0
        return res

    def _scratch(self, name: str, shape) -> np.ndarray:
        """This thread's float64 buffer ``name`` of ``shape`` (made on first use)."""
        buf = getattr(self._tmp, name, None)
        if buf is None or buf.shape != tuple(shape):
            buf = np.empty(shape, dtype=np.float64)
            setattr(self._tmp, name, buf)
        return buf

    def _apply(self, q, a, alo, ahi, bt, blo, bhi, out):
        """``out = a @ q @ bt`` (banded with Numba; this thread's scratch row buffer)."""
        if not HAVE_NUMBA:  # pragma: no cover - numba is a declared dependency
            return np.matmul(a, q @ bt, out=out)
        tmp = self._scratch(f"buf{q.shape[0]}x{bt.shape[1]}", (q.shape[0], bt.shape[1]))
        _banded_apply(q, a, alo, ahi, bt, blo, bhi, tmp, out)
        return out


_cache: OrderedDict = OrderedDict()
_cache_lock = threading.Lock()
#: operators :func:`upsample_smooth` keeps (one per frame geometry and blur)
CACHE_SIZE = 8


def upsample_smooth(q: np.ndarray, size, smoothing: float, out: np.ndarray | None = None) -> np.ndarray:
    """The pre-blur at Q-hat's resolution and bilinear resampling to ``size`` (cached operator).

    Parameters
    ----------
    q : ndarray (h, w)
        Q-hat at RGB2Q's resolution, finite and >= 0.
    size : (int, int)
        The frame's (H, W), not smaller than ``q`` on either axis.
    smoothing : float
        Blur sigma in frame pixels (applied at Q-hat's resolution, scaled to it).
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
    """The plain steps: ``gaussian_filter`` at Q-hat's resolution (sigma ``smoothing`` scaled to it
    per axis, nearest padding), ``cv2`` bilinear resize (float32), clip at 0, 0 where the resized
    Q-hat is 0. The specification :class:`UpsampleSmooth` is tested against."""
    from scipy.ndimage import gaussian_filter

    q = check_importance(q, "q")
    h, w = q.shape
    H, W = (int(v) for v in size)
    qs = np.asarray(q, dtype=np.float64)
    if float(smoothing) > 0:
        qs = gaussian_filter(qs, (float(smoothing) * h / H, float(smoothing) * w / W), mode="nearest")
    out = np.maximum(_resize_linear(qs.astype(np.float32), (H, W)), 0.0).astype(np.float64)
    out[~(_resize_linear(np.asarray(q, dtype=np.float32), (H, W)) > 0)] = 0.0
    return out
