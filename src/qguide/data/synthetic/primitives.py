"""Scene geometry: the analytic primitives and their ray intersections (vectorised over pixels)."""

from __future__ import annotations

import numpy as np

from qguide.data.synthetic.noise import _noise3

#: Focal length as a fraction of the image width (horizontal field of view of 90 degrees).
FOCAL_PER_WIDTH = 0.5
_EPS = 1e-9
_NEAR = 0.01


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


# ---- ray intersections: O the camera centre, D / iD the ray directions / their inverses ---------


def _hit_box(p: _Prim, O, D, iD):
    """Slab test: the entry distance (inf for a miss) and the outward normal of the entry face."""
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


def _hit_hplane(p: _Prim, O, D):
    """A horizontal rectangle at height ``y``; its normal points up."""
    y = p.geom["y"]
    t = (y - O[1]) / D[1]
    x = O[0] + t * D[0]
    z = O[2] + t * D[2]
    hit = (t > _NEAR) & (x >= p.lo[0]) & (x <= p.hi[0]) & (z >= p.lo[2]) & (z <= p.hi[2])
    t = np.where(hit, t, np.inf)
    return t, (0.0, 1.0, 0.0)


def _hit_cylinder(p: _Prim, O, D):
    """An axis-aligned cylinder between ``a0`` and ``a1`` along its axis, with flat caps if ``caps``."""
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


def _hit_sphere(p: _Prim, O, D):
    """A sphere whose silhouette is eroded by 3-D noise (tree crowns)."""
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


def intersect(p: _Prim, O, D, iD):
    """Distance along each ray to primitive ``p`` (inf where it misses) and the surface normal there.

    ``D`` and ``iD`` are the three components of the ray directions (and their inverses) on the
    pixels of ``p``'s screen rectangle; the normal is three arrays or three scalars.
    """
    if p.kind == "box":
        return _hit_box(p, O, D, iD)
    if p.kind == "hplane":
        return _hit_hplane(p, O, D)
    if p.kind == "cyl":
        return _hit_cylinder(p, O, D)
    if p.kind == "sphere":
        return _hit_sphere(p, O, D)
    raise AssertionError(p.kind)
