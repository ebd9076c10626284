"""A SYNTHIA-like synthetic urban driving RGB-D generator (the embedded default dataset).

Every frame is a street seen from a car: a pinhole camera at about 1.5 m looks down a straight
street with a road (lane markings, zebra crossings), kerbs, sidewalks, building rows with windows
and painted bands, gaps revealing a second row of buildings, a cross street and a far row of
buildings and towers at the end of the street (up to ~250 m, beyond the usual 100 m depth
threshold), parked and moving cars, street lights, signs and trees, under a sky with clouds.

The image is produced by vectorised ray casting with NumPy: one ray per pixel centre is
intersected with every analytic primitive (horizontal planes, axis-aligned boxes, capped
cylinders, noise-eroded spheres), each restricted to the screen rectangle its bounding box
projects to, and the nearest hit wins (z-buffer). Colour comes from procedural, box-filtered
textures in world coordinates, Lambertian sun light with ray-cast shadows, ambient light with
contact occlusion, and distance haze. Depth is the z distance along the optical axis in metres
(like SYNTHIA and KITTI); sky pixels have no return and hold 0.

The layout depends only on the seed, and the focal length is proportional to the image width,
so a frame at twice the size is the same scene at higher detail.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np

from qguide.data.frame import Frame
from qguide.errors import ConfigError

__all__ = [
    "render_preview",
    "synthesize_frame",
    "synthesize_split_names",
    "write_synthetic_dataset",
]

#: Focal length as a fraction of the image width (horizontal field of view of 90 degrees).
FOCAL_PER_WIDTH = 0.5
#: Seed stride between frames of a dataset: frame ``i`` of dataset seed ``s`` uses ``s * 100003 + i``.
SEED_STRIDE = 100003
_SPLITS = ("train", "validation", "test")
_EPS = 1e-9
_NEAR = 0.01


# --------------------------------------------------------------------------------------------
# procedural noise
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# scene description
# --------------------------------------------------------------------------------------------


class _Prim:
    """One analytic primitive with its material."""

    __slots__ = ("kind", "lo", "hi", "mat", "data", "shadow", "geom", "rect")

    def __init__(self, kind, lo, hi, mat, data=None, shadow=True, geom=None):
        self.kind = kind
        self.lo = np.asarray(lo, dtype=np.float64)
        self.hi = np.asarray(hi, dtype=np.float64)
        self.mat = mat
        self.data = data or {}
        self.shadow = shadow
        self.geom = geom or {}
        self.rect = None


def _box(lo, hi, mat, data=None, shadow=True) -> _Prim:
    return _Prim("box", lo, hi, mat, data, shadow)


def _cyl(axis: int, c1: float, c2: float, r: float, a0: float, a1: float, mat, data=None, caps=True,
         shadow=True) -> _Prim:
    i, j = [k for k in range(3) if k != axis]
    lo = np.zeros(3)
    hi = np.zeros(3)
    lo[axis], hi[axis] = a0, a1
    lo[i], hi[i] = c1 - r, c1 + r
    lo[j], hi[j] = c2 - r, c2 + r
    return _Prim("cyl", lo, hi, mat, data, shadow, geom={"axis": axis, "c": (c1, c2), "r": r, "a": (a0, a1),
                                                         "caps": caps})


def _sphere(cx: float, cy: float, cz: float, r: float, mat, data=None, erosion=0.3, freq=1.6, nseed=0) -> _Prim:
    c = np.array([cx, cy, cz])
    return _Prim("sphere", c - r, c + r, mat, data, True,
                 geom={"c": c, "r": r, "erosion": erosion, "freq": freq, "seed": nseed})


def _hplane(y: float, x0: float, x1: float, z0: float, z1: float, mat, data=None) -> _Prim:
    return _Prim("hplane", (x0, y, z0), (x1, y, z1), mat, data, False, geom={"y": y})


_FACADE_COLOURS = np.array([
    [0.80, 0.74, 0.62], [0.86, 0.82, 0.72], [0.78, 0.62, 0.42], [0.70, 0.42, 0.30],
    [0.62, 0.62, 0.62], [0.50, 0.50, 0.51], [0.88, 0.88, 0.85], [0.85, 0.78, 0.55],
    [0.60, 0.66, 0.70], [0.58, 0.34, 0.26], [0.48, 0.40, 0.34], [0.74, 0.70, 0.66],
    [0.66, 0.56, 0.48], [0.42, 0.44, 0.47],
])
_CAR_COLOURS = np.array([
    [0.88, 0.88, 0.87], [0.66, 0.67, 0.69], [0.46, 0.47, 0.48], [0.07, 0.07, 0.08],
    [0.10, 0.15, 0.34], [0.58, 0.07, 0.06], [0.10, 0.24, 0.15], [0.66, 0.59, 0.46],
    [0.20, 0.34, 0.58], [0.84, 0.68, 0.10], [0.30, 0.30, 0.31],
])
_CAR_WEIGHTS = np.array([3, 3, 2.5, 2.5, 1, 1, 0.6, 0.6, 0.8, 0.3, 1.5])
_BAND_COLOURS = np.array([
    [0.65, 0.12, 0.10], [0.10, 0.25, 0.50], [0.12, 0.40, 0.22], [0.85, 0.70, 0.20],
    [0.20, 0.20, 0.22], [0.90, 0.90, 0.88], [0.55, 0.25, 0.45],
])


class _Scene:
    """A street layout, camera and lighting drawn from one seed."""

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.seed = int(seed)
        self.nseed = int(rng.integers(0, 2**31 - 1))
        self.prims: list[_Prim] = []
        self._road(rng)
        self._camera(rng)
        self._light(rng)
        self._buildings(rng)
        self._street_furniture(rng)
        self._vehicles(rng)
        self._grey_pairing()

    # ---- layout ------------------------------------------------------------------------------

    def _road(self, rng) -> None:
        self.lane_w = float(rng.uniform(3.0, 3.6))
        self.n_lanes = int(rng.choice([1, 1, 2]))
        self.park_w = float(rng.uniform(2.1, 2.5)) if rng.random() < 0.85 else 0.0
        self.rw = self.n_lanes * self.lane_w + self.park_w  # half width of the road, kerb line
        self.kw = 0.22
        self.kh = float(rng.uniform(0.10, 0.17))
        self.sw = float(rng.uniform(2.6, 5.0))
        self.xf = self.rw + self.kw + self.sw  # facade line
        self.zend = float(rng.uniform(150.0, 190.0))
        self.cross_w = float(rng.uniform(11.0, 16.0))
        self.centre_style = str(rng.choice(["solid", "double", "dashed"])) if self.n_lanes > 1 else str(
            rng.choice(["dashed", "dashed", "solid"]))
        self.dash_phase = float(rng.uniform(0, 9))
        self.crossings = sorted(float(z) for z in rng.uniform(14.0, 70.0, size=int(rng.integers(0, 3))))
        self.asphalt = np.array([0.30, 0.30, 0.32]) * rng.uniform(0.85, 1.15)
        self.paving = np.array([0.62, 0.60, 0.57]) * rng.uniform(0.85, 1.1)
        self.court_grass = bool(rng.random() < 0.5)
        z0, z1 = -30.0, self.zend
        rw, kw, kh = self.rw, self.kw, self.kh
        P = self.prims
        P.append(_hplane(0.0, -rw, rw, z0, z1, "road", {"markings": True}))
        P.append(_hplane(0.0, -150.0, 150.0, z1, z1 + self.cross_w + 20.0, "road", {"markings": False}))
        for side in (-1, 1):
            xa, xb = sorted((side * (rw + kw), side * 150.0))
            P.append(_hplane(kh, xa, xb, z0, z1, "sidewalk"))
            ka, kb = sorted((side * rw, side * (rw + kw)))
            P.append(_box((ka, 0.0, z0), (kb, kh, z1), "kerb", shadow=False))

    def _camera(self, rng) -> None:
        lane = int(rng.integers(0, self.n_lanes))
        self.cam = np.array([(lane + 0.5) * self.lane_w + rng.uniform(-0.3, 0.3), rng.uniform(1.4, 1.65), 0.0])
        self.cam_lane = lane
        yaw = math.radians(rng.uniform(-5.0, 5.0))
        pitch = math.radians(rng.uniform(-3.0, 0.5))
        cp, sp = math.cos(pitch), math.sin(pitch)
        cy, sy = math.cos(yaw), math.sin(yaw)
        r_pitch = np.array([[1, 0, 0], [0, cp, sp], [0, -sp, cp]])
        r_yaw = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        self.R = r_yaw @ r_pitch  # world <- camera

    def _light(self, rng) -> None:
        self.overcast = bool(rng.random() < 0.2)
        el = math.radians(rng.uniform(18.0, 62.0))
        az = math.radians(rng.uniform(-180.0, 180.0))
        self.sun = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        warm = float(np.clip((38.0 - math.degrees(el)) / 20.0, 0.0, 1.0))
        sun_col = (1 - warm) * np.array([1.0, 0.97, 0.91]) + warm * np.array([1.0, 0.80, 0.58])
        if self.overcast:
            self.sun_col = sun_col * 0.18
            self.amb_col = np.array([0.78, 0.80, 0.83])
            self.zenith = np.array([0.58, 0.61, 0.66])
            self.horizon = np.array([0.80, 0.81, 0.83])
            self.fog_dist = float(rng.uniform(170.0, 320.0))
            self.cloud = 0.0
        else:
            self.sun_col = sun_col * 0.95
            self.amb_col = np.array([0.40, 0.44, 0.52]) * rng.uniform(0.9, 1.1)
            self.zenith = np.array([0.22, 0.42, 0.78]) * rng.uniform(0.85, 1.1)
            self.horizon = (1 - warm) * np.array([0.74, 0.81, 0.90]) + warm * np.array([0.90, 0.78, 0.64])
            self.fog_dist = float(rng.uniform(280.0, 700.0))
            self.cloud = float(rng.uniform(0.0, 0.65))

    def _facade_params(self, rng, colour=None) -> dict:
        if colour is None:
            colour = _FACADE_COLOURS[rng.integers(len(_FACADE_COLOURS))] * rng.uniform(0.88, 1.08, size=3)
        fh = float(rng.uniform(2.9, 3.6))
        return {
            "colour": np.clip(colour, 0, 1),
            "floor_h": fh,
            "win_pitch": float(rng.uniform(1.8, 3.6)),
            "win_w": float(rng.uniform(0.35, 0.62)),
            "win_h": float(rng.uniform(0.40, 0.62)),
            "shop": bool(rng.random() < 0.55),
            "shop_h": fh * float(rng.uniform(1.1, 1.4)),
            "band": _BAND_COLOURS[rng.integers(len(_BAND_COLOURS))],
            "cornice": bool(rng.random() < 0.6),
            "floor_lines": bool(rng.random() < 0.4),
            "glass": np.array([0.16, 0.20, 0.26]) * rng.uniform(0.7, 1.3),
            "id": int(rng.integers(0, 2**30)),
            "windows": bool(rng.random() < 0.93),
        }

    def _buildings(self, rng) -> None:
        P = self.prims
        zend = self.zend
        self.front_buildings: list[_Prim] = []
        for side in (-1, 1):
            z = float(rng.uniform(-30.0, -12.0))
            while z < zend - 3.0:
                w = float(rng.uniform(8.0, 26.0))
                z1 = min(z + w, zend)
                setback = float(rng.uniform(0.0, 2.0)) if rng.random() < 0.3 else 0.0
                depth = float(rng.uniform(12.0, 22.0))
                h = float(rng.uniform(8.0, 30.0)) if rng.random() < 0.85 else float(rng.uniform(30.0, 45.0))
                xa, xb = sorted((side * (self.xf + setback), side * (self.xf + setback + depth)))
                b = _box((xa, 0.0, z), (xb, h, z1), "facade", self._facade_params(rng))
                P.append(b)
                self.front_buildings.append(b)
                z = z1
                if rng.random() < 0.3:
                    z += float(rng.uniform(5.0, 15.0))
            # second row, seen through the gaps
            back = self.xf + float(rng.uniform(24.0, 40.0))
            z = -30.0
            while z < zend:
                w = float(rng.uniform(10.0, 30.0))
                z1 = min(z + w, zend)
                h = float(rng.uniform(10.0, 40.0))
                xa, xb = sorted((side * back, side * (back + 16.0)))
                P.append(_box((xa, 0.0, z), (xb, h, z1), "facade", self._facade_params(rng)))
                z = z1
        # the far row across the end of the street, and a few towers behind it
        zf = zend + self.cross_w
        x = -130.0
        while x < 130.0:
            w = float(rng.uniform(10.0, 30.0))
            x1 = min(x + w, 130.0)
            h = float(rng.uniform(10.0, 34.0))
            d = float(rng.uniform(0.0, 3.0))
            P.append(_box((x, 0.0, zf + d), (x1, h, zf + d + 14.0), "facade", self._facade_params(rng)))
            x = x1
        for _ in range(int(rng.integers(0, 4))):
            xc = float(rng.uniform(-60.0, 60.0))
            zc = float(rng.uniform(zf + 22.0, 236.0))
            w = float(rng.uniform(12.0, 24.0))
            h = float(rng.uniform(35.0, 70.0))
            P.append(_box((xc - w / 2, 0.0, zc - 6.0), (xc + w / 2, h, zc + 6.0), "facade", self._facade_params(rng)))

    def _street_furniture(self, rng) -> None:
        P = self.prims
        rw, kw, kh = self.rw, self.kw, self.kh
        zmax = self.zend - 4.0
        pole_col = np.array([0.30, 0.32, 0.33]) if rng.random() < 0.6 else np.array([0.16, 0.24, 0.20])
        # street lights
        spacing = float(rng.uniform(18.0, 30.0))
        sides = (-1, 1) if rng.random() < 0.7 else (int(rng.choice([-1, 1])),)
        for side in sides:
            z = float(rng.uniform(4.0, 18.0))
            while z < zmax:
                x = side * (rw + kw + 0.45)
                h = float(rng.uniform(6.5, 8.0))
                arm = float(rng.uniform(1.2, 2.2))
                P.append(_cyl(1, x, z, 0.09, kh, h, "metal", {"colour": pole_col}, caps=False))
                xa, xb = sorted((x, x - side * arm))
                P.append(_box((xa, h - 0.12, z - 0.05), (xb, h, z + 0.05), "metal", {"colour": pole_col}))
                xl = x - side * arm
                P.append(_box((xl - 0.32, h - 0.28, z - 0.16), (xl + 0.32, h - 0.08, z + 0.16), "lamp",
                              {"colour": pole_col}))
                z += spacing
        # signs
        for _ in range(int(rng.integers(1, 5))):
            side = int(rng.choice([-1, 1]))
            z = float(rng.uniform(6.0, 70.0))
            x = side * (rw + kw + 0.35)
            h = float(rng.uniform(2.2, 2.7))
            P.append(_cyl(1, x, z, 0.04, kh, h + 0.3, "metal", {"colour": np.array([0.55, 0.56, 0.57])}, caps=False))
            kind = str(rng.choice(["prohibit", "mandatory", "info", "stop"]))
            r = 0.32
            if kind in ("prohibit", "mandatory"):
                P.append(_cyl(2, x, h, r, z - 0.06, z - 0.03, "sign", {"kind": kind, "c": (x, h), "r": r}))
            else:
                P.append(_box((x - r, h - r, z - 0.06), (x + r, h + r, z - 0.03), "sign",
                              {"kind": kind, "c": (x, h), "r": r}))
        # trees
        self.trees = rng.random() < 0.7
        if self.trees:
            autumn = rng.random() < 0.2
            spacing = float(rng.uniform(8.0, 14.0))
            for side in (-1, 1):
                if rng.random() < 0.25:
                    continue
                z = float(rng.uniform(2.0, 10.0))
                zstop = float(rng.uniform(0.5, 0.9)) * zmax
                while z < zstop:
                    if rng.random() < 0.85:
                        x = side * (rw + kw + self.sw * float(rng.uniform(0.45, 0.6)))
                        th = float(rng.uniform(2.4, 3.6))
                        tr = float(rng.uniform(0.11, 0.2))
                        P.append(_cyl(1, x, z, tr, kh, th + 0.8, "trunk", {}, caps=False))
                        base = np.array([0.16, 0.32, 0.11]) if not autumn else np.array([0.55, 0.38, 0.10])
                        colour = base * rng.uniform(0.75, 1.25, size=3)
                        rad = float(rng.uniform(1.3, 2.3))
                        for _k in range(int(rng.integers(3, 6))):
                            off = rng.normal(0.0, 0.45, size=3) * rad
                            rr = rad * float(rng.uniform(0.6, 0.95))
                            P.append(_sphere(x + off[0] * 0.8, th + rad * 0.9 + off[1] * 0.6, z + off[2] * 0.8, rr,
                                             "canopy", {"colour": colour}, nseed=int(rng.integers(0, 2**30))))
                    z += spacing * float(rng.uniform(0.8, 1.2))

    def _car_colour(self, rng) -> np.ndarray:
        k = rng.choice(len(_CAR_COLOURS), p=_CAR_WEIGHTS / _CAR_WEIGHTS.sum())
        return np.clip(_CAR_COLOURS[k] * rng.uniform(0.92, 1.06), 0, 1)

    def _add_vehicle(self, xc: float, zc: float, facing: int, colour, rng, van: bool = False) -> None:
        P = self.prims
        if van:
            L, w = float(rng.uniform(4.8, 5.6)), float(rng.uniform(1.9, 2.05))
            top = float(rng.uniform(1.9, 2.3))
        else:
            L, w = float(rng.uniform(3.9, 4.8)), float(rng.uniform(1.70, 1.85))
            top = float(rng.uniform(0.88, 1.02))
        data = {"colour": colour, "xc": xc, "zc": zc, "facing": facing, "L": L, "w": w, "top": top, "van": van}
        body = _box((xc - w / 2, 0.28, zc - L / 2), (xc + w / 2, top, zc + L / 2), "car_body", data)
        body.data["footprint"] = (xc - w / 2, xc + w / 2, zc - L / 2, zc + L / 2)
        P.append(body)
        self.cars.append(body)
        if not van:
            ch = float(rng.uniform(0.40, 0.52))
            la, lb = -L / 2 + 0.13 * L, L / 2 - 0.30 * L
            za, zb = sorted((zc + facing * la, zc + facing * lb))
            P.append(_box((xc - w / 2 + 0.12, top, za), (xc + w / 2 - 0.12, top + ch, zb), "car_glass", dict(data)))
        r = 0.32
        for s in (-1, 1):
            zw = zc + s * (L / 2 - 0.78)
            P.append(_cyl(0, 0.32, zw, r, xc - w / 2 - 0.03, xc + w / 2 + 0.03, "wheel", {"c": (0.32, zw), "r": r}))

    def _vehicles(self, rng) -> None:
        self.cars: list[_Prim] = []
        zmax = self.zend - 12.0
        if self.park_w > 0:
            for side in (-1, 1):
                z = float(rng.uniform(1.0, 8.0))
                density = float(rng.uniform(0.45, 0.9))
                while z < min(115.0, zmax):
                    if rng.random() < density:
                        L = 4.9
                        xc = side * (self.rw - self.park_w / 2 - 0.05)
                        self._add_vehicle(xc, z + L / 2, 1 if rng.random() < 0.8 else -1, self._car_colour(rng), rng,
                                          van=rng.random() < 0.1)
                        z += L + float(rng.uniform(0.6, 2.5))
                    else:
                        z += float(rng.uniform(4.0, 12.0))
        placed: list[tuple[int, float]] = []
        for _ in range(int(rng.integers(1, 7))):
            for _try in range(20):
                lane = int(rng.integers(-self.n_lanes, self.n_lanes))  # < 0: opposite direction
                zc = float(rng.uniform(9.0, min(140.0, zmax)))
                if lane == self.cam_lane and zc < 13.0:
                    continue
                if any(pl == lane and abs(pz - zc) < 11.0 for pl, pz in placed):
                    continue
                placed.append((lane, zc))
                xc = (lane + 0.5) * self.lane_w + float(rng.uniform(-0.25, 0.25))
                self._add_vehicle(xc, zc, 1 if lane >= 0 else -1, self._car_colour(rng), rng, van=rng.random() < 0.15)
                break

    def _grey_pairing(self) -> None:
        """Make the nearest right-side parked car grey and the facade behind it grey (weak contrast)."""
        right = [c for c in self.cars if c.data["xc"] > self.n_lanes * self.lane_w]
        if not right:
            return
        car = min(right, key=lambda c: c.data["zc"])
        grey = np.array([0.50, 0.50, 0.51])
        car.data["colour"] = grey
        for p in self.prims:
            if p.mat == "car_glass" and p.data.get("xc") == car.data["xc"] and p.data.get("zc") == car.data["zc"]:
                p.data["colour"] = grey
        for b in self.front_buildings:
            if b.lo[0] > 0 and b.lo[2] <= car.data["zc"] <= b.hi[2]:
                b.data["colour"] = np.array([0.52, 0.52, 0.53])
                b.data["shop"] = False


# --------------------------------------------------------------------------------------------
# ray casting
# --------------------------------------------------------------------------------------------


class _Renderer:
    """Ray-cast one :class:`_Scene` at one resolution."""

    def __init__(self, scene: _Scene, width: int, height: int) -> None:
        self.sc = scene
        self.W, self.H = width, height
        self.f = FOCAL_PER_WIDTH * width
        u = (np.arange(width) + 0.5 - width / 2.0) / self.f
        v = -(np.arange(height) + 0.5 - height / 2.0) / self.f
        xc = np.broadcast_to(u[None, :], (height, width))
        yc = np.broadcast_to(v[:, None], (height, width))
        R = scene.R
        self.D = [R[k, 0] * xc + R[k, 1] * yc + R[k, 2] for k in range(3)]
        for k in range(3):
            d = self.D[k]
            d[np.abs(d) < _EPS] = _EPS
        self.iD = [1.0 / d for d in self.D]
        self.O = scene.cam
        self.zbuf = np.full((height, width), np.inf)
        self.ids = np.full((height, width), -1, dtype=np.int32)
        self.N = [np.zeros((height, width)) for _ in range(3)]

    # ---- screen-space culling ----------------------------------------------------------------

    def rect(self, lo, hi):
        """Pixel rectangle (v0, v1, u0, u1) that the box ``[lo, hi]`` can cover, or None."""
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        cc = (corners - self.O) @ self.sc.R  # camera coordinates
        front = cc[:, 2] > _NEAR
        if not front.any():
            return None
        pts = cc[front]
        if not front.all():
            extra = []
            for a in range(8):
                for b in range(a + 1, 8):
                    if bin(a ^ b).count("1") == 1 and front[a] != front[b]:
                        s = (_NEAR - cc[a, 2]) / (cc[b, 2] - cc[a, 2])
                        extra.append(cc[a] + s * (cc[b] - cc[a]))
            pts = np.vstack([pts] + extra)
        u = self.f * pts[:, 0] / pts[:, 2] + self.W / 2.0
        v = -self.f * pts[:, 1] / pts[:, 2] + self.H / 2.0
        u0 = max(0, int(math.floor(u.min())) - 1)
        u1 = min(self.W, int(math.ceil(u.max())) + 1)
        v0 = max(0, int(math.floor(v.min())) - 1)
        v1 = min(self.H, int(math.ceil(v.max())) + 1)
        if u0 >= u1 or v0 >= v1:
            return None
        return (slice(v0, v1), slice(u0, u1))

    # ---- intersections (on the pixels of one rectangle) -----------------------------------

    def _isect(self, p: _Prim, rs):
        O = self.O
        D = [d[rs] for d in self.D]
        if p.kind == "box":
            iD = [d[rs] for d in self.iD]
            tn = tf = None
            tax = []
            for k in range(3):
                t1 = (p.lo[k] - O[k]) * iD[k]
                t2 = (p.hi[k] - O[k]) * iD[k]
                near = np.minimum(t1, t2)
                far = np.maximum(t1, t2)
                tax.append(near)
                tn = near if tn is None else np.maximum(tn, near)
                tf = far if tf is None else np.minimum(tf, far)
            hit = (tn <= tf) & (tn > _NEAR)
            t = np.where(hit, tn, np.inf)
            ax0 = tn == tax[0]
            ax1 = ~ax0 & (tn == tax[1])
            ax2 = ~ax0 & ~ax1
            N = [np.where(a, -np.sign(D[k]), 0.0) for k, a in enumerate((ax0, ax1, ax2))]
            return t, N
        if p.kind == "hplane":
            y = p.geom["y"]
            t = (y - O[1]) / D[1]
            x = O[0] + t * D[0]
            z = O[2] + t * D[2]
            hit = (t > _NEAR) & (x >= p.lo[0]) & (x <= p.hi[0]) & (z >= p.lo[2]) & (z <= p.hi[2])
            t = np.where(hit, t, np.inf)
            return t, (0.0, 1.0, 0.0)
        if p.kind == "cyl":
            g = p.geom
            ax = g["axis"]
            i, j = [k for k in range(3) if k != ax]
            c1, c2 = g["c"]
            r = g["r"]
            a0, a1 = g["a"]
            oi, oj = O[i] - c1, O[j] - c2
            a = D[i] * D[i] + D[j] * D[j]
            b = D[i] * oi + D[j] * oj
            c = oi * oi + oj * oj - r * r
            disc = b * b - a * c
            with np.errstate(invalid="ignore"):
                t = (-b - np.sqrt(disc)) / a
            pa = O[ax] + t * D[ax]
            hit = (disc >= 0) & (t > _NEAR) & (pa >= a0) & (pa <= a1)
            t = np.where(hit, t, np.inf)
            Ni = np.where(hit, (oi + t * D[i]) / r, 0.0)
            Nj = np.where(hit, (oj + t * D[j]) / r, 0.0)
            Na = np.zeros_like(t)
            if g["caps"]:
                for plane, sgn in ((a0, -1.0), (a1, 1.0)):
                    tc = (plane - O[ax]) / D[ax]
                    qi = oi + tc * D[i]
                    qj = oj + tc * D[j]
                    capm = (tc > _NEAR) & (qi * qi + qj * qj <= r * r) & (tc < t)
                    t = np.where(capm, tc, t)
                    Ni = np.where(capm, 0.0, Ni)
                    Nj = np.where(capm, 0.0, Nj)
                    Na = np.where(capm, sgn, Na)
            N = [None, None, None]
            N[i], N[j], N[ax] = Ni, Nj, Na
            return t, N
        if p.kind == "sphere":
            g = p.geom
            C = g["c"]
            r = g["r"]
            oc = O - C
            a = D[0] * D[0] + D[1] * D[1] + D[2] * D[2]
            b = D[0] * oc[0] + D[1] * oc[1] + D[2] * oc[2]
            cc = float(oc @ oc)
            dist2 = np.maximum(cc - b * b / a, 0.0)
            q = np.sqrt(dist2) / r
            hit = q < 1.0
            t = np.full(q.shape, np.inf)
            if hit.any():
                bh, ah, qh = b[hit], a[hit], q[hit]
                th = (-bh - np.sqrt(np.maximum(bh * bh - ah * (cc - r * r), 0.0))) / ah
                P = [O[k] + th * D[k][hit] for k in range(3)]
                fr = g["freq"]
                nz = _noise3(P[0] * fr, P[1] * fr, P[2] * fr, g["seed"]) * 0.65 + 0.35 * _noise3(
                    P[0] * fr * 3.1, P[1] * fr * 3.1, P[2] * fr * 3.1, g["seed"] + 1)
                keep = (qh < 1.0 - g["erosion"] * nz) & (th > _NEAR)
                tt = np.where(keep, th, np.inf)
                t[hit] = tt
            with np.errstate(invalid="ignore"):
                N = [(O[k] + t * D[k] - C[k]) / r for k in range(3)]
            return t, N
        raise AssertionError(p.kind)

    def cast(self) -> None:
        for k, p in enumerate(self.sc.prims):
            rs = self.rect(p.lo, p.hi)
            p.rect = rs
            if rs is None:
                continue
            t, N = self._isect(p, rs)
            zb = self.zbuf[rs]
            m = t < zb
            if not m.any():
                continue
            zb[m] = t[m]
            self.ids[rs][m] = k
            for a in range(3):
                na = N[a]
                if np.ndim(na) == 0:
                    self.N[a][rs][m] = na
                else:
                    self.N[a][rs][m] = na[m]

    # ---- shading --------------------------------------------------------------------------

    def shade(self) -> tuple[np.ndarray, np.ndarray]:
        H, W = self.H, self.W
        sc = self.sc
        albedo = np.zeros((H, W, 3))
        valid = np.isfinite(self.zbuf)
        t_all = np.where(valid, self.zbuf, 0.0)
        Pw = [self.O[k] + t_all * self.D[k] for k in range(3)]
        self.Pw = Pw
        fp_all = t_all / self.f  # metres per pixel facing the camera
        for k, p in enumerate(sc.prims):
            rs = p.rect
            if rs is None:
                continue
            m = self.ids[rs] == k
            if not m.any():
                continue
            P = [a[rs][m] for a in Pw]
            N = [a[rs][m] for a in self.N]
            D = [a[rs][m] for a in self.D]
            fp = fp_all[rs][m]
            albedo[rs][m] = _SHADERS[p.mat](self, p, P, N, D, fp)
        # lighting
        s = sc.sun
        ndl = self.N[0] * s[0] + self.N[1] * s[1] + self.N[2] * s[2]
        lit = valid & (ndl > 0)
        vis = np.ones((H, W))
        ao = np.ones((H, W))
        self._shadows(lit, vis, ao)
        sky_amb = 0.72 + 0.28 * self.N[1]
        light = (sc.amb_col[None, None, :] * (ao * sky_amb)[..., None]
                 + sc.sun_col[None, None, :] * (np.maximum(ndl, 0.0) * vis)[..., None])
        col = albedo * light
        # haze
        fog = np.exp(-t_all / sc.fog_dist)[..., None]
        col = col * fog + sc.horizon[None, None, :] * (1.0 - fog)
        sky = self._sky()
        col = np.where(valid[..., None], col, sky)
        rgb = (np.clip(col, 0.0, 1.0) ** 0.92 * 255.0 + 0.5).astype(np.uint8)
        depth = np.where(valid, self.zbuf, 0.0).astype(np.float32)
        return rgb, depth

    def _shadows(self, lit: np.ndarray, vis: np.ndarray, ao: np.ndarray) -> None:
        sc = self.sc
        s = sc.sun
        si = [1.0 / (c if abs(c) > _EPS else _EPS) for c in s]
        drop = -s * (1.0 / s[1])  # ground offset per metre of height
        Pw, N = self.Pw, self.N
        for p in sc.prims:
            if not p.shadow:
                continue
            lo, hi = p.lo.copy(), p.hi.copy()
            off = drop * hi[1]
            lo2 = np.minimum(lo, lo + off)
            hi2 = np.maximum(hi, hi + off)
            lo2[1] = 0.0
            rs = self.rect(lo2, hi2)
            if rs is None:
                continue
            m = lit[rs] & (vis[rs] > 0.5)
            if not m.any():
                continue
            P = [Pw[k][rs][m] + 0.03 * N[k][rs][m] for k in range(3)]
            if p.kind == "sphere":
                C, r = p.geom["c"], p.geom["r"]
                oc = [P[k] - C[k] for k in range(3)]
                b = oc[0] * s[0] + oc[1] * s[1] + oc[2] * s[2]
                d2 = oc[0] ** 2 + oc[1] ** 2 + oc[2] ** 2 - b * b
                nz = _noise2(P[0] * 2.3 + P[1], P[2] * 2.3, p.geom["seed"])
                shadow = (b < 0) & (d2 < (r * (0.55 + 0.45 * nz)) ** 2)
            else:
                tn = np.full(P[0].shape, -np.inf)
                tf = np.full(P[0].shape, np.inf)
                for k in range(3):
                    t1 = (p.lo[k] - P[k]) * si[k]
                    t2 = (p.hi[k] - P[k]) * si[k]
                    tn = np.maximum(tn, np.minimum(t1, t2))
                    tf = np.minimum(tf, np.maximum(t1, t2))
                shadow = (tn <= tf) & (tf > 0)
            if shadow.any():
                vv = vis[rs]
                sub = vv[m]
                sub[shadow] = 0.0
                vv[m] = sub
        # contact occlusion below and around vehicles
        for car in sc.cars:
            x0, x1, z0, z1 = car.data["footprint"]
            rs = self.rect((x0 - 0.6, 0.0, z0 - 0.6), (x1 + 0.6, 0.3, z1 + 0.6))
            if rs is None:
                continue
            X, Y, Z = Pw[0][rs], Pw[1][rs], Pw[2][rs]
            dx = np.maximum(np.maximum(x0 - X, X - x1), 0.0)
            dz = np.maximum(np.maximum(z0 - Z, Z - z1), 0.0)
            dist = np.sqrt(dx * dx + dz * dz)
            occ = np.where((Y < 0.05) & np.isfinite(self.zbuf[rs]), 0.45 + 0.55 * np.clip(dist / 0.6, 0, 1), 1.0)
            ao[rs] *= occ

    def _sky(self) -> np.ndarray:
        sc = self.sc
        D = self.D
        n = np.sqrt(D[0] ** 2 + D[1] ** 2 + D[2] ** 2)
        d = [a / n for a in D]
        e = np.clip(d[1], 0.0, 1.0)
        w = np.clip(e * 2.2, 0.0, 1.0) ** 0.6
        col = sc.horizon[None, None, :] * (1 - w[..., None]) + sc.zenith[None, None, :] * w[..., None]
        if sc.cloud > 0:
            yy = np.maximum(d[1], 0.03)
            cx, cz = d[0] / yy * 1.2, d[2] / yy * 1.2
            cn = _fbm2(cx, cz + 0.37, sc.nseed + 5, octaves=4)
            cov = np.clip((cn - (1.0 - sc.cloud)) * 3.5, 0.0, 1.0) * np.clip(d[1] * 12.0, 0.0, 1.0)
            cloud_col = np.array([0.93, 0.93, 0.94]) * (0.85 + 0.15 * cn[..., None])
            col = col * (1 - cov[..., None]) + cloud_col * cov[..., None]
        cosang = d[0] * sc.sun[0] + d[1] * sc.sun[1] + d[2] * sc.sun[2]
        glow = np.clip(cosang, 0.0, 1.0) ** 48 * 0.5 + (cosang > 0.9993) * 1.0
        col = col + sc.sun_col[None, None, :] * glow[..., None]
        return col


# --------------------------------------------------------------------------------------------
# materials: each returns (n, 3) albedo for the pixels of one primitive
# --------------------------------------------------------------------------------------------


def _grain(P, seed, scale, fp):
    """Fine noise in [-0.5, 0.5] that fades out where a pixel covers many noise cells."""
    fade = np.clip(1.5 - fp * scale, 0.0, 1.0)
    return (_noise2(P[0] * scale + P[1] * 0.7 * scale, P[2] * scale, seed) - 0.5) * fade


def _sh_road(r: _Renderer, p: _Prim, P, N, D, fp):
    sc = r.sc
    x, z = P[0], P[2]
    fpx = fp
    fpz = fp * np.clip(np.abs(D[2]) / np.maximum(np.abs(D[1]), 1e-6), 1.0, 200.0)
    base = np.broadcast_to(sc.asphalt, (x.size, 3)).copy()
    patches = _fbm2(x * 0.35, z * 0.2, sc.nseed + 1)
    g = _grain(P, sc.nseed + 2, 6.0, fpz) + 0.6 * _grain(P, sc.nseed + 3, 1.5, fpz)
    shade = 1.0 + 0.16 * (patches - 0.5) + 0.4 * g
    shade = shade * np.where(_noise2(x * 0.07 + 3.0, z * 0.05, sc.nseed + 4) > 0.78, 0.82, 1.0)
    if p.data.get("markings"):
        lw = sc.lane_w
        # darker tyre tracks in the middle of the lanes
        lane_pos = np.mod(x, lw) - lw / 2
        tracks = _band(np.abs(lane_pos), fpx, 0.55, 1.05) * (np.abs(x) < sc.n_lanes * lw)
        shade = shade * (1.0 - 0.12 * tracks)
        base = base * shade[:, None]
        paint = np.zeros(x.size)
        w = 0.12
        dashes = _stripes(z, fpz, 9.0, 3.0, sc.dash_phase)
        if sc.centre_style == "solid":
            paint += _band(x, fpx, -w, w)
        elif sc.centre_style == "double":
            paint += _band(x, fpx, -0.25, -0.1) + _band(x, fpx, 0.1, 0.25)
        else:
            paint += _band(x, fpx, -w / 2 - 0.02, w / 2 + 0.02) * dashes
        for k in range(1, sc.n_lanes):
            for sgn in (-1, 1):
                paint += _band(x, fpx, sgn * k * lw - w / 2, sgn * k * lw + w / 2) * dashes
        edge = sc.n_lanes * lw
        for sgn in (-1, 1):
            paint += _band(x, fpx, sgn * edge - w / 2 - 0.03, sgn * edge + w / 2 - 0.03)
            if sc.park_w > 0:  # parking bay separators
                bay = _stripes(z, fpz, 5.6, 0.12, 0.7)
                inside = _band(sgn * x, fpx, edge, sc.rw - 0.3)
                paint += bay * inside * 0.8
        for zc in sc.crossings:
            span = _band(z, fpz, zc, zc + 3.5) * _band(np.abs(x), fpx, -1.0, edge - 0.3)
            paint += span * _stripes(x, fpx, 1.0, 0.5, 0.25)
            paint += _band(z, fpz, zc - 1.6, zc - 1.25) * _band(x, fpx, 0.0, edge)
        wear = 0.75 + 0.25 * _noise2(x * 3.0, z * 0.6, sc.nseed + 6)
        paint = np.clip(paint, 0.0, 1.0) * wear
        return _mix(base, [0.86, 0.86, 0.82], paint)
    return base * shade[:, None]


def _sh_sidewalk(r: _Renderer, p: _Prim, P, N, D, fp):
    sc = r.sc
    x, z = P[0], P[2]
    fpz = fp * np.clip(np.abs(D[2]) / np.maximum(np.abs(D[1]), 1e-6), 1.0, 200.0)
    n = x.size
    base = np.broadcast_to(sc.paving, (n, 3)).copy()
    joints = np.maximum(_stripes(x, fp, 0.6, 0.03), _stripes(z, fpz, 0.6, 0.03))
    g = _grain(P, sc.nseed + 7, 4.0, fpz)
    tone = 1.0 + 0.25 * g + 0.16 * (_fbm2(x * 0.3, z * 0.3, sc.nseed + 8) - 0.5) - 0.3 * joints
    paved = base * tone[:, None]
    court = np.abs(x) > sc.xf + 0.5
    if court.any():
        if sc.court_grass:
            cc = np.array([0.24, 0.36, 0.14]) * (0.7 + 0.6 * _fbm2(x * 0.8, z * 0.8, sc.nseed + 9))[:, None]
        else:
            cc = np.array([0.40, 0.38, 0.35]) * (0.8 + 0.4 * _fbm2(x * 0.5, z * 0.5, sc.nseed + 9))[:, None]
        paved = np.where(court[:, None], cc, paved)
    return paved


def _sh_kerb(r: _Renderer, p: _Prim, P, N, D, fp):
    g = _grain(P, r.sc.nseed + 10, 5.0, fp)
    joints = _stripes(P[2], fp * 3.0, 1.0, 0.03)
    return np.array([0.66, 0.65, 0.63])[None, :] * (1.0 + 0.2 * g - 0.25 * joints)[:, None]


def _sh_facade(r: _Renderer, p: _Prim, P, N, D, fp):
    d = p.data
    sc = r.sc
    n = P[0].size
    along_x = np.abs(N[0]) > 0.5  # facade facing the street: coordinate along z
    s = np.where(along_x, P[2] - p.lo[2], P[0] - p.lo[0])
    length = np.where(along_x, p.hi[2] - p.lo[2], p.hi[0] - p.lo[0])
    y = P[1]
    height = p.hi[1]
    dn = np.where(along_x, np.abs(D[0]), np.abs(D[2]))
    dt = np.where(along_x, np.abs(D[2]), np.abs(D[0]))
    fps = fp * np.clip(np.sqrt(dn * dn + dt * dt) / np.maximum(dn, 1e-6), 1.0, 60.0)
    fpy = fp
    base = np.broadcast_to(d["colour"], (n, 3)).copy()
    tex = _fbm2(s * 0.35 + d["id"] % 97, y * 0.35, sc.nseed + 11)
    g = _grain([s, y * 1.3, y], sc.nseed + 12, 5.0, fps)
    stain = np.clip(1.0 - y / 3.0, 0.0, 1.0) * 0.12
    col = base * (1.0 + 0.22 * (tex - 0.5) + 0.18 * g - stain)[:, None]
    top = np.ones(n, dtype=bool) & (y > height - 0.7)
    if d["cornice"]:
        cw = _band(y, fpy, height - 0.7, height - 0.35)
        col = _mix(col, np.clip(d["colour"] * 1.18 + 0.05, 0, 1), cw * 0.9)
        col = _mix(col, d["colour"] * 0.6, _band(y, fpy, height - 0.35, height) * 0.7)
    if d["floor_lines"]:
        col = _mix(col, d["colour"] * 0.78, _stripes(y - 0.02, fpy, d["floor_h"], 0.16, 0.0) * (y > d["shop_h"]))
    plinth = _band(y, fpy, -1.0, 0.45)
    col = _mix(col, d["colour"] * 0.55, plinth * 0.8)
    if d["windows"]:
        fh, wp = d["floor_h"], d["win_pitch"]
        start = d["shop_h"] if d["shop"] else fh * 0.9
        margin = 0.6
        ph_s = ((length % wp) / 2.0) + wp * (1 - d["win_w"]) / 2.0
        ph_y = start + fh * 0.28
        cov_s = _stripes(s, fps, wp, wp * d["win_w"], ph_s)
        cov_y = _stripes(y, fpy, fh, fh * d["win_h"], ph_y)
        inside = _band(s, fps, margin, length - margin) * _band(y, fpy, start + 0.2, height - 1.0)
        win = cov_s * cov_y * inside
        ks = np.floor((s - ph_s) / wp).astype(np.int64)
        ky = np.floor((y - ph_y) / fh).astype(np.int64)
        hv = _hash(ks, ky, np.full(n, d["id"] % 1000003, dtype=np.int64), sc.nseed + 13)
        glass = d["glass"][None, :] * (0.65 + 0.8 * hv)[:, None]
        curtains = hv > 0.82
        glass = np.where(curtains[:, None], np.array([0.62, 0.56, 0.46]) * (0.7 + 0.5 * hv[:, None]), glass)
        # sills and lintels: light frame around each window
        frame_s = _stripes(s, fps, wp, wp * d["win_w"] + 0.24, ph_s - 0.12)
        frame_y = _stripes(y, fpy, fh, fh * d["win_h"] + 0.18, ph_y - 0.12)
        frame = np.clip(frame_s * frame_y * inside - win, 0.0, 1.0)
        col = _mix(col, np.clip(d["colour"] * 1.15 + 0.08, 0, 1), frame * 0.8)
        col = _mix(col, glass, win)
    if d["shop"]:
        sh = d["shop_h"]
        band = _band(y, fpy, sh - 0.75, sh - 0.15) * _band(s, fps, 0.3, length - 0.3)
        col = _mix(col, d["band"], band)
        shopwin = _band(y, fpy, 0.45, sh - 1.0) * _stripes(s, fps, 4.5, 3.4, 0.6) * _band(s, fps, 0.5, length - 0.5)
        col = _mix(col, np.array([0.10, 0.12, 0.14]), shopwin * 0.95)
        # the upper part of a shop window reflects the street
        col = _mix(col, np.array([0.35, 0.38, 0.42]), shopwin * _band(y, fpy, sh - 1.6, sh - 1.0) * 0.5)
    del top
    return col


def _sh_car_body(r: _Renderer, p: _Prim, P, N, D, fp):
    d = p.data
    n = P[0].size
    colour = np.asarray(d["colour"])
    col = np.broadcast_to(colour, (n, 3)).copy()
    x, y, z = P
    xc, zc, w, L, f = d["xc"], d["zc"], d["w"], d["L"], d["facing"]
    ends = np.abs(N[2]) > 0.5
    front = ends & (N[2] * f > 0)
    rear = ends & (N[2] * f < 0)
    side = np.abs(N[0]) > 0.5
    topf = N[1] > 0.5
    col = np.where(topf[:, None], np.clip(colour * 1.08 + 0.04, 0, 1), col)
    # sills and bumpers
    low = _band(y, fp, 0.0, 0.42)
    col = _mix(col, np.array([0.08, 0.08, 0.09]), low * (side | ends) * 0.85)
    dx = np.abs(x - xc)
    if d["van"]:
        win = _band(y, fp, d["top"] - 0.75, d["top"] - 0.15)
        col = _mix(col, np.array([0.07, 0.08, 0.10]), win * _band(dx, fp, -1, w / 2 - 0.15) * ends)
        col = _mix(col, np.array([0.07, 0.08, 0.10]),
                   win * side * _band(np.abs(z - zc) * f * np.sign(z - zc), fp, L / 2 - 1.5, L / 2 - 0.2))
    lights_y = _band(y, fp, d["top"] - 0.28 if not d["van"] else 0.75, d["top"] - 0.12 if not d["van"] else 0.95)
    lamp_x = _band(dx, fp, w / 2 - 0.42, w / 2 - 0.08)
    col = _mix(col, np.array([0.75, 0.05, 0.04]), lights_y * lamp_x * rear)
    col = _mix(col, np.array([0.92, 0.92, 0.86]), lights_y * lamp_x * front)
    grille = _band(dx, fp, -1, 0.45) * _band(y, fp, 0.45, 0.7) * front
    col = _mix(col, np.array([0.10, 0.10, 0.11]), grille)
    plate = _band(dx, fp, -1, 0.26) * _band(y, fp, 0.48, 0.6) * rear
    col = _mix(col, np.array([0.90, 0.90, 0.88]), plate)
    # door seams and a handle line on the sides
    seam = _band(np.abs(z - zc), fp * 2.0, 0.0, 0.02) * side
    col = _mix(col, colour * 0.5, seam * 0.8)
    return col


def _sh_car_glass(r: _Renderer, p: _Prim, P, N, D, fp):
    d = p.data
    n = P[0].size
    colour = np.asarray(d["colour"])
    glass = np.array([0.07, 0.08, 0.10]) + 0.1 * np.clip(P[1] - p.lo[1], 0, 1)[:, None] * np.array([0.5, 0.6, 0.8])
    col = np.broadcast_to(glass, (n, 3)).copy()
    roof = N[1] > 0.5
    side = np.abs(N[0]) > 0.5
    zl = (P[2] - p.lo[2]) / max(p.hi[2] - p.lo[2], 1e-6)
    fpz = fp / max(p.hi[2] - p.lo[2], 1e-6)
    pillars = (_band(zl, fpz, -1, 0.07) + _band(zl, fpz, 0.93, 2) + _band(zl, fpz, 0.47, 0.53)) * side
    ends = np.abs(N[2]) > 0.5
    xl = np.abs(P[0] - d["xc"])
    frame = (_band(xl, fp, (p.hi[0] - p.lo[0]) / 2 - 0.08, 9)) * ends
    top_trim = _band(P[1], fp, p.hi[1] - 0.06, p.hi[1] + 1)
    body = np.clip(pillars + frame + top_trim * (side | ends), 0, 1)
    col = _mix(col, colour, body)
    col = np.where(roof[:, None], np.clip(colour * 1.08 + 0.04, 0, 1), col)
    return col


def _sh_wheel(r: _Renderer, p: _Prim, P, N, D, fp):
    c1, c2 = p.data["c"]
    rr = np.sqrt((P[1] - c1) ** 2 + (P[2] - c2) ** 2)
    cap = np.abs(N[0]) > 0.5
    rim = _band(rr, fp, -1, 0.19) * cap
    col = np.broadcast_to(np.array([0.05, 0.05, 0.055]), (P[0].size, 3)).copy()
    return _mix(col, np.array([0.55, 0.56, 0.58]), rim)


def _sh_metal(r: _Renderer, p: _Prim, P, N, D, fp):
    return np.broadcast_to(p.data["colour"], (P[0].size, 3)).copy()


def _sh_lamp(r: _Renderer, p: _Prim, P, N, D, fp):
    col = np.broadcast_to(p.data["colour"], (P[0].size, 3)).copy()
    bottom = N[1] < -0.5
    return np.where(bottom[:, None], np.array([0.95, 0.95, 0.9]), col)


def _sh_sign(r: _Renderer, p: _Prim, P, N, D, fp):
    d = p.data
    n = P[0].size
    cx, cy = d["c"]
    rad = d["r"]
    dx, dy = P[0] - cx, P[1] - cy
    rr = np.sqrt(dx * dx + dy * dy)
    face = N[2] < -0.5
    back = np.broadcast_to(np.array([0.5, 0.5, 0.52]), (n, 3)).copy()
    kind = d["kind"]
    if kind == "prohibit":
        col = np.broadcast_to(np.array([0.92, 0.92, 0.92]), (n, 3)).copy()
        col = _mix(col, np.array([0.78, 0.08, 0.06]), _band(rr, fp, rad * 0.72, rad * 1.1))
    elif kind == "mandatory":
        col = np.broadcast_to(np.array([0.08, 0.25, 0.62]), (n, 3)).copy()
        arrow = _band(np.abs(dx), fp, -1, 0.04) * _band(dy, fp, -0.2, 0.18)
        col = _mix(col, np.array([0.95, 0.95, 0.95]), arrow)
    elif kind == "info":
        col = np.broadcast_to(np.array([0.08, 0.25, 0.62]), (n, 3)).copy()
        inner = _band(np.maximum(np.abs(dx), np.abs(dy)), fp, -1, rad * 0.85)
        col = _mix(np.broadcast_to(np.array([0.95, 0.95, 0.95]), (n, 3)).copy(), col, inner)
        col = _mix(col, np.array([0.95, 0.95, 0.95]), _band(np.abs(dx), fp, -1, 0.08) * _band(dy, fp, -0.18, 0.1))
    else:  # stop
        col = np.broadcast_to(np.array([0.80, 0.07, 0.05]), (n, 3)).copy()
        col = _mix(col, np.array([0.95, 0.95, 0.95]), _band(np.abs(dy), fp, -1, 0.05) * _band(np.abs(dx), fp, -1,
                                                                                              rad * 0.7))
    return np.where(face[:, None], col, back)


def _sh_trunk(r: _Renderer, p: _Prim, P, N, D, fp):
    g = _noise2(P[1] * 4.0, (P[0] + P[2]) * 6.0, r.sc.nseed + 14)
    return np.array([0.26, 0.19, 0.13])[None, :] * (0.75 + 0.5 * g)[:, None]


def _sh_canopy(r: _Renderer, p: _Prim, P, N, D, fp):
    c = p.data["colour"]
    g = _noise3(P[0] * 2.5, P[1] * 2.5, P[2] * 2.5, r.sc.nseed + 15)
    g2 = _noise3(P[0] * 7.0, P[1] * 7.0, P[2] * 7.0, r.sc.nseed + 16)
    fade = np.clip(1.5 - fp * 7.0, 0.0, 1.0)
    tone = 0.55 + 0.7 * g + 0.4 * (g2 - 0.5) * fade
    under = np.clip(0.5 + 0.5 * N[1], 0.35, 1.0)  # the inside and underside of a crown are darker
    return c[None, :] * (tone * under)[:, None]


_SHADERS = {
    "road": _sh_road,
    "sidewalk": _sh_sidewalk,
    "kerb": _sh_kerb,
    "facade": _sh_facade,
    "car_body": _sh_car_body,
    "car_glass": _sh_car_glass,
    "wheel": _sh_wheel,
    "metal": _sh_metal,
    "lamp": _sh_lamp,
    "sign": _sh_sign,
    "trunk": _sh_trunk,
    "canopy": _sh_canopy,
}


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------


def _check_int(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(f"{name}: expected an integer, got {value!r}")
    if value < minimum:
        raise ConfigError(f"{name}: must be at least {minimum}, got {value}")
    return int(value)


def synthesize_frame(width: int = 320, height: int = 192, seed: int = 0, name: str | None = None) -> Frame:
    """Render one synthetic urban street frame.

    Parameters
    ----------
    width, height : int
        Image size in pixels (any size of at least 1x1; the scene does not depend on it, the
        focal length is ``0.5 * width``).
    seed : int
        Non-negative seed of the scene layout, camera and lighting; the same seed gives
        bit-identical arrays.
    name : str, optional
        Frame name; defaults to ``f"synth_{seed:06d}"``.

    Returns
    -------
    Frame
        RGB (H, W, 3) uint8 and depth (H, W) float32 in metres along the optical axis; sky pixels
        have no return and hold 0.

    Raises
    ------
    ConfigError
        A size below 1 or a negative or non-integer seed.
    """
    width = _check_int(width, "width", 1)
    height = _check_int(height, "height", 1)
    seed = _check_int(seed, "seed", 0)
    scene = _Scene(seed)
    r = _Renderer(scene, width, height)
    r.cast()
    rgb, depth = r.shade()
    return Frame(rgb=rgb, depth=depth, name=name if name is not None else f"synth_{seed:06d}")


def synthesize_split_names(n_frames: int) -> dict[str, list[int]]:
    """Split frame indices ``range(n_frames)`` into train / validation / test (70 / 15 / 15 %).

    The split is contiguous and deterministic: the first indices are train, then validation,
    then test; validation and test each get ``max(1, round(0.15 * n_frames))`` frames.

    Parameters
    ----------
    n_frames : int
        Number of frames, at least 3 (one per split).

    Returns
    -------
    dict
        ``{"train": [...], "validation": [...], "test": [...]}`` lists of frame indices.

    Raises
    ------
    ConfigError
        ``n_frames`` is below 3 or not an integer.
    """
    n = _check_int(n_frames, "n_frames", 3)
    n_val = max(1, int(round(0.15 * n)))
    n_test = max(1, int(round(0.15 * n)))
    n_train = n - n_val - n_test
    idx = list(range(n))
    return {
        "train": idx[:n_train],
        "validation": idx[n_train:n_train + n_val],
        "test": idx[n_train + n_val:],
    }


def write_synthetic_dataset(
    out_dir: str | os.PathLike,
    n_frames: int,
    width: int = 320,
    height: int = 192,
    seed: int = 0,
    progress: bool = False,
    workers: int = 0,
) -> dict[str, int]:
    """Write a synthetic dataset in the reference layout ``out_dir/SPLIT/{RGB,GT}/<name>.png``.

    Frame ``i`` is rendered with seed ``seed * 100003 + i`` and named ``synth_{i:06d}``; RGB is
    an 8-bit PNG, GT a uint16 PNG of metres x 256 (0 = sky, no return). Frames whose RGB and GT
    files both exist are skipped, so an interrupted run resumes where it stopped.

    Parameters
    ----------
    out_dir : path-like
        Dataset root (created if missing).
    n_frames : int
        Number of frames, at least 3; split 70 / 15 / 15 % by :func:`synthesize_split_names`.
    width, height : int
        Frame size, at least 16x16.
    seed : int
        Non-negative dataset seed.
    progress : bool
        Show a tqdm progress bar.
    workers : int
        Worker processes (0 = all cores); the files do not depend on it.

    Returns
    -------
    dict
        Number of frames in each split (written now or already present).

    Raises
    ------
    ConfigError
        A bad argument.
    """
    n = _check_int(n_frames, "n_frames", 3)
    width = _check_int(width, "width", 16)
    height = _check_int(height, "height", 16)
    seed = _check_int(seed, "seed", 0)
    root = Path(out_dir)
    if root.exists() and not root.is_dir():
        raise ConfigError(f"{root}: output path exists and is not a folder")
    splits = synthesize_split_names(n)
    jobs = [(str(root), split, i, width, height, seed) for split in _SPLITS for i in splits[split]
            if not ((root / split / "RGB" / f"synth_{i:06d}.png").is_file()
                    and (root / split / "GT" / f"synth_{i:06d}.png").is_file())]
    from qguide.data.encoding import begin_encoding, finish_encoding
    from qguide.data.io import DEFAULT_DEPTH_SCALE
    from qguide.parallel import map_frames

    record = begin_encoding(root, DEFAULT_DEPTH_SCALE, (0,), "synth")  # readers refuse it until finished
    # per-frame seeds: the same files whatever the number of workers
    map_frames(_write_one, jobs, workers=workers if len(jobs) > 4 else 1, desc="synthetic frames", progress=progress)
    finish_encoding(root, record)
    return {split: len(splits[split]) for split in _SPLITS}


def _write_one(job) -> str:
    """Render and write one frame (GT first, RGB last: a frame counts as present only when both are)."""
    from qguide.data.io import write_depth, write_rgb

    root, split, i, width, height, seed = job
    name = f"synth_{i:06d}"
    frame = synthesize_frame(width, height, seed * SEED_STRIDE + i, name=name)
    write_depth(Path(root) / split / "GT" / f"{name}.png", frame.depth)
    write_rgb(Path(root) / split / "RGB" / f"{name}.png", frame.rgb)
    return name


def render_preview(frames: list[Frame], path: str | os.PathLike, depth_max: float = 120.0) -> None:
    """Save a figure with one row per frame: RGB beside colour-mapped depth (no return = black).

    Parameters
    ----------
    frames : list of Frame
        Frames to show (at least one).
    path : path-like
        Output image (PNG); written atomically via a temporary file in the same folder.
    depth_max : float
        Depth in metres at the top of the colour scale; deeper pixels saturate.

    Raises
    ------
    ConfigError
        No frames, or a non-positive ``depth_max``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if not frames:
        raise ConfigError("render_preview: no frames given")
    if not depth_max > 0:
        raise ConfigError(f"depth_max: must be positive, got {depth_max}")
    path = Path(path)
    h, w = frames[0].shape
    aspect = h / w
    fig_w = 9.0
    fig, axes = plt.subplots(len(frames), 2, figsize=(fig_w, fig_w / 2.15 * aspect * len(frames) + 0.3),
                             squeeze=False, gridspec_kw={"wspace": 0.03, "hspace": 0.08})
    cmap = plt.get_cmap("turbo").with_extremes(bad="black")
    im = None
    for row, fr in zip(axes, frames):
        row[0].imshow(fr.rgb, interpolation="nearest")
        dm = np.ma.masked_where(~(fr.depth > 0), fr.depth)
        im = row[1].imshow(dm, cmap=cmap, vmin=0.0, vmax=depth_max, interpolation="nearest")
        row[0].set_ylabel(fr.name, fontsize=8)
        for ax in row:
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0, 0].set_title("RGB", fontsize=9)
    axes[0, 1].set_title(f"depth (m, black = no return, >{depth_max:g} m saturates)", fontsize=9)
    cb = fig.colorbar(im, ax=axes[:, 1].tolist(), fraction=0.04, pad=0.02)
    cb.set_label("depth [m]", fontsize=8)
    cb.ax.tick_params(labelsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", pad_inches=0.05)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)


if __name__ == "__main__":  # pragma: no cover - regenerate docs/synthetic_frames.png
    _out = Path(__file__).resolve().parents[3] / "docs" / "synthetic_frames.png"
    render_preview([synthesize_frame(320, 192, s) for s in range(4)], _out)
    print(_out)
