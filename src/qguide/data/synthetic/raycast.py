"""Vectorised ray casting of a street scene: culling, z-buffer, lighting, shadows, haze and sky."""

from __future__ import annotations

import math

import numpy as np

from qguide.data.synthetic.materials import _SHADERS
from qguide.data.synthetic.noise import _fbm2, _noise2
from qguide.data.synthetic.primitives import _EPS, _NEAR, FOCAL_PER_WIDTH, _Prim, intersect
from qguide.data.synthetic.street import _Scene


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
        return intersect(p, self.O, [d[rs] for d in self.D], [d[rs] for d in self.iD])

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
