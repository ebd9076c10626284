"""Objects on the street: lamps, signs, trees, parked and moving cars (a mixin of the street scene)."""

from __future__ import annotations

import numpy as np

from qguide.data.synthetic.primitives import _box, _cyl, _Prim, _sphere

_CAR_COLOURS = np.array([
    [0.88, 0.88, 0.87], [0.66, 0.67, 0.69], [0.46, 0.47, 0.48], [0.07, 0.07, 0.08],
    [0.10, 0.15, 0.34], [0.58, 0.07, 0.06], [0.10, 0.24, 0.15], [0.66, 0.59, 0.46],
    [0.20, 0.34, 0.58], [0.84, 0.68, 0.10], [0.30, 0.30, 0.31],
])
_CAR_WEIGHTS = np.array([3, 3, 2.5, 2.5, 1, 1, 0.6, 0.6, 0.8, 0.3, 1.5])


class _StreetObjects:
    """The object-placing half of :class:`~qguide.data.synthetic.street._Scene` (it owns ``prims``)."""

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
