"""Procedural noise for the synthetic generator: lattice hash, value noise, fBm, filtered stripes."""

from __future__ import annotations

import numpy as np


def _hash(ix: np.ndarray, iy: np.ndarray, iz, seed: int) -> np.ndarray:
    """Integer lattice hash -> float in [0, 1); ``ix``, ``iy``, ``iz`` are int64 arrays (or 0)."""
    h = (ix * 0x8DA6B343) ^ (iy * 0xD8163841) ^ (iz * 0xCB1AB31F) ^ ((seed * 0x165667B1) & 0xFFFFFFFF)
    h = h & 0xFFFFFFFF
    h = h ^ (h >> 13)
    h = (h * 0x5BD1E995) & 0xFFFFFFFF
    h = h ^ (h >> 15)
    return h * (1.0 / 4294967296.0)


def _noise2(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 2-D value noise in [0, 1]."""
    xf = np.floor(x)
    yf = np.floor(y)
    fx = x - xf
    fy = y - yf
    ix = xf.astype(np.int64)
    iy = yf.astype(np.int64)
    ux = fx * fx * (3.0 - 2.0 * fx)
    uy = fy * fy * (3.0 - 2.0 * fy)
    a = _hash(ix, iy, 0, seed)
    b = _hash(ix + 1, iy, 0, seed)
    c = _hash(ix, iy + 1, 0, seed)
    d = _hash(ix + 1, iy + 1, 0, seed)
    ab = a + (b - a) * ux
    cd = c + (d - c) * ux
    return ab + (cd - ab) * uy


def _noise3(x: np.ndarray, y: np.ndarray, z: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 3-D value noise in [0, 1]."""
    xf, yf, zf = np.floor(x), np.floor(y), np.floor(z)
    fx, fy, fz = x - xf, y - yf, z - zf
    ix, iy, iz = xf.astype(np.int64), yf.astype(np.int64), zf.astype(np.int64)
    ux = fx * fx * (3.0 - 2.0 * fx)
    uy = fy * fy * (3.0 - 2.0 * fy)
    uz = fz * fz * (3.0 - 2.0 * fz)
    out = 0.0
    for dz in (0, 1):
        wz = uz if dz else 1.0 - uz
        acc = 0.0
        for dy in (0, 1):
            wy = uy if dy else 1.0 - uy
            a = _hash(ix, iy + dy, iz + dz, seed)
            b = _hash(ix + 1, iy + dy, iz + dz, seed)
            acc = acc + wy * (a + (b - a) * ux)
        out = out + wz * acc
    return out


def _fbm2(x: np.ndarray, y: np.ndarray, seed: int, octaves: int = 3) -> np.ndarray:
    """Fractal sum of 2-D value noise, normalised to [0, 1]."""
    total = 0.0
    amp = 1.0
    norm = 0.0
    for o in range(octaves):
        total = total + amp * _noise2(x, y, seed + 17 * o)
        norm += amp
        amp *= 0.5
        x = x * 2.03 + 1.7
        y = y * 2.03 - 3.1
    return total / norm


def _stripes(s: np.ndarray, fp: np.ndarray, period: float, width: float, phase: float = 0.0) -> np.ndarray:
    """Box-filtered coverage of periodic stripes ``[phase + k*period, phase + k*period + width)``.

    ``fp`` is the pixel footprint along ``s``; the exact integral of the stripe indicator over
    ``[s - fp/2, s + fp/2]`` divided by ``fp`` gives anti-aliased stripes at any distance.
    """
    fp = np.maximum(fp, 1e-6)

    def integral(x):
        x = x - phase
        k = np.floor(x / period)
        return k * width + np.minimum(x - k * period, width)

    return np.clip((integral(s + 0.5 * fp) - integral(s - 0.5 * fp)) / fp, 0.0, 1.0)


def _band(s: np.ndarray, fp: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Box-filtered coverage of the single interval ``[lo, hi]`` along ``s``."""
    fp = np.maximum(fp, 1e-6)
    ov = np.minimum(s + 0.5 * fp, hi) - np.maximum(s - 0.5 * fp, lo)
    return np.clip(ov / fp, 0.0, 1.0)


def _mix(a: np.ndarray, b, w: np.ndarray) -> np.ndarray:
    """Blend colour arrays (n, 3): ``a * (1 - w) + b * w``."""
    w = np.asarray(w)[..., None]
    return a + (np.asarray(b, dtype=np.float64) - a) * w
