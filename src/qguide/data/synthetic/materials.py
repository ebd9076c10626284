"""Materials: procedural textures and colours, each returning the (n, 3) albedo of one primitive's pixels."""

from __future__ import annotations

import numpy as np

from qguide.data.synthetic.noise import _band, _fbm2, _hash, _mix, _noise2, _noise3, _stripes
from qguide.data.synthetic.primitives import _Prim


def _grain(P, seed, scale, fp):
    """Fine noise in [-0.5, 0.5] that fades out where a pixel covers many noise cells."""
    fade = np.clip(1.5 - fp * scale, 0.0, 1.0)
    return (_noise2(P[0] * scale + P[1] * 0.7 * scale, P[2] * scale, seed) - 0.5) * fade


def _sh_road(r, p: _Prim, P, N, D, fp):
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


def _sh_sidewalk(r, p: _Prim, P, N, D, fp):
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


def _sh_kerb(r, p: _Prim, P, N, D, fp):
    g = _grain(P, r.sc.nseed + 10, 5.0, fp)
    joints = _stripes(P[2], fp * 3.0, 1.0, 0.03)
    return np.array([0.66, 0.65, 0.63])[None, :] * (1.0 + 0.2 * g - 0.25 * joints)[:, None]


def _sh_facade(r, p: _Prim, P, N, D, fp):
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


def _sh_car_body(r, p: _Prim, P, N, D, fp):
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


def _sh_car_glass(r, p: _Prim, P, N, D, fp):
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


def _sh_wheel(r, p: _Prim, P, N, D, fp):
    c1, c2 = p.data["c"]
    rr = np.sqrt((P[1] - c1) ** 2 + (P[2] - c2) ** 2)
    cap = np.abs(N[0]) > 0.5
    rim = _band(rr, fp, -1, 0.19) * cap
    col = np.broadcast_to(np.array([0.05, 0.05, 0.055]), (P[0].size, 3)).copy()
    return _mix(col, np.array([0.55, 0.56, 0.58]), rim)


def _sh_metal(r, p: _Prim, P, N, D, fp):
    return np.broadcast_to(p.data["colour"], (P[0].size, 3)).copy()


def _sh_lamp(r, p: _Prim, P, N, D, fp):
    col = np.broadcast_to(p.data["colour"], (P[0].size, 3)).copy()
    bottom = N[1] < -0.5
    return np.where(bottom[:, None], np.array([0.95, 0.95, 0.9]), col)


def _sh_sign(r, p: _Prim, P, N, D, fp):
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


def _sh_trunk(r, p: _Prim, P, N, D, fp):
    g = _noise2(P[1] * 4.0, (P[0] + P[2]) * 6.0, r.sc.nseed + 14)
    return np.array([0.26, 0.19, 0.13])[None, :] * (0.75 + 0.5 * g)[:, None]


def _sh_canopy(r, p: _Prim, P, N, D, fp):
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
