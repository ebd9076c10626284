"""The street layout drawn from one seed: road, camera, sun and sky, building rows (the scene container)."""

from __future__ import annotations

import math

import numpy as np

from qguide.data.synthetic.primitives import _box, _hplane, _Prim
from qguide.data.synthetic.street_objects import _StreetObjects

_FACADE_COLOURS = np.array([
    [0.80, 0.74, 0.62], [0.86, 0.82, 0.72], [0.78, 0.62, 0.42], [0.70, 0.42, 0.30],
    [0.62, 0.62, 0.62], [0.50, 0.50, 0.51], [0.88, 0.88, 0.85], [0.85, 0.78, 0.55],
    [0.60, 0.66, 0.70], [0.58, 0.34, 0.26], [0.48, 0.40, 0.34], [0.74, 0.70, 0.66],
    [0.66, 0.56, 0.48], [0.42, 0.44, 0.47],
])
_BAND_COLOURS = np.array([
    [0.65, 0.12, 0.10], [0.10, 0.25, 0.50], [0.12, 0.40, 0.22], [0.85, 0.70, 0.20],
    [0.20, 0.20, 0.22], [0.90, 0.90, 0.88], [0.55, 0.25, 0.45],
])


class _Scene(_StreetObjects):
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
