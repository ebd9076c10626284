"""Export a sampling pattern for a sensor: pixel lists, beam angles, CSV and JSON files.

Conventions
-----------
* Pixels are ``(row, col)`` integer pairs, listed in **row-major** order (by row, then column:
  the order of ``numpy.argwhere``). Pixel centres lie at integer coordinates: pixel (row, col)
  is the image point ``x = col``, ``y = row``.
* Angles are of a pinhole camera with focal lengths ``fx, fy`` (pixels) and principal point
  ``cx, cy``. With the normalised ray ``u = (x - cx) / fx``, ``v = (y - cy) / fy`` (the ray is
  ``(u, v, 1)`` in camera coordinates, y pointing down):

  - azimuth ``= atan2(x - cx, fx)`` in degrees, **positive to the right**;
  - elevation ``= atan2(-v, sqrt(1 + u^2))`` in degrees, **positive up**; for ``fx == fy`` this is
    ``atan2(-(y - cy), sqrt(fx^2 + (x - cx)^2))``.

  The inverse is ``x = cx + fx tan(az)``, ``y = cy - fy tan(el) / cos(az)``;
  :func:`angles_to_pixels` rounds it to the nearest pixel, so angles written with full precision
  give back the same pixels.
* Files: CSV with the header ``row,col`` or ``row,col,azimuth_deg,elevation_deg``; JSON with
  ``{"format": "qguide-pattern", "version": 1, "shape": [H, W], "count": N, "order": "row-major",
  "pixels": [[row, col], ...], "intrinsics": {...}, "azimuth_deg": [...], "elevation_deg": [...],
  "meta": {...}}``. Both are written atomically; :func:`read_pattern` reads either back.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path

import numpy as np

from qguide.core.atomic import _json_default, read_text, write_text_atomic
from qguide.core.errors import ConfigError, DataError

__all__ = [
    "pattern_to_pixels",
    "pixels_to_mask",
    "parse_intrinsics",
    "pixels_to_angles",
    "angles_to_pixels",
    "write_pattern_csv",
    "write_pattern_json",
    "write_pattern",
    "read_pattern",
]

FORMAT = "qguide-pattern"
VERSION = 1


def pattern_to_pixels(mask: np.ndarray) -> np.ndarray:
    """The samples of a boolean (H, W) mask as an (N, 2) int64 array of (row, col), row-major."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ConfigError(f"pattern mask must be 2-D, got shape {mask.shape}")
    return np.argwhere(mask.astype(bool)).astype(np.int64)


def pixels_to_mask(pixels: np.ndarray, shape, source: str = "pattern") -> np.ndarray:
    """Boolean (H, W) mask of (row, col) pixels; refuses pixels outside the frame and duplicates."""
    h, w = (int(s) for s in shape)
    px = np.asarray(pixels, dtype=np.int64).reshape(-1, 2)
    if px.size and ((px[:, 0] < 0).any() or (px[:, 0] >= h).any() or (px[:, 1] < 0).any() or (px[:, 1] >= w).any()):
        bad = px[(px[:, 0] < 0) | (px[:, 0] >= h) | (px[:, 1] < 0) | (px[:, 1] >= w)][0]
        raise DataError(f"{source}: pixel ({bad[0]}, {bad[1]}) is outside the {h}x{w} frame (rows x cols)")
    mask = np.zeros((h, w), dtype=bool)
    mask[px[:, 0], px[:, 1]] = True
    if int(mask.sum()) != px.shape[0]:
        raise DataError(f"{source}: {px.shape[0] - int(mask.sum())} duplicate pixels")
    return mask


def parse_intrinsics(intrinsics) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` from a 4-sequence, a dict with those keys, or a string ``"fx,fy,cx,cy"``."""
    if isinstance(intrinsics, str):
        parts = [p for p in intrinsics.replace(" ", "").split(",") if p]
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise ConfigError(f"intrinsics must be fx,fy,cx,cy numbers, got {intrinsics!r}") from None
    elif isinstance(intrinsics, dict):
        try:
            vals = [float(intrinsics[k]) for k in ("fx", "fy", "cx", "cy")]
        except (KeyError, TypeError, ValueError):
            raise ConfigError(f"intrinsics must have numeric fx, fy, cx, cy, got {intrinsics!r}") from None
    else:
        try:
            vals = [float(v) for v in intrinsics]
        except (TypeError, ValueError):
            raise ConfigError(f"intrinsics must be (fx, fy, cx, cy), got {intrinsics!r}") from None
    if len(vals) != 4:
        raise ConfigError(f"intrinsics must be 4 numbers fx,fy,cx,cy, got {len(vals)}")
    fx, fy, cx, cy = vals
    if not all(math.isfinite(v) for v in vals) or fx <= 0 or fy <= 0:
        raise ConfigError(f"intrinsics need finite values and fx, fy > 0, got {vals}")
    return fx, fy, cx, cy


def pixels_to_angles(pixels: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth and elevation in degrees of (row, col) pixels for a pinhole camera (module docstring).

    >>> az, el = pixels_to_angles(np.array([[240, 905]]), 585.0, 585.0, 320.0, 240.0)
    >>> round(float(az[0]), 6), round(float(el[0]), 6)
    (45.0, 0.0)
    """
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    u = (px[:, 1] - cx) / fx
    up = (cy - px[:, 0]) / fy  # -v: positive above the principal point (and +0.0 on it)
    az = np.degrees(np.arctan2(px[:, 1] - cx, fx))
    el = np.degrees(np.arctan2(up, np.sqrt(1.0 + u * u)))
    return az, el


def angles_to_pixels(azimuth_deg, elevation_deg, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The inverse of :func:`pixels_to_angles`, rounded to the nearest pixel: (N, 2) int64 (row, col).

    Azimuths must lie in (-90, 90) degrees (in front of the camera).
    """
    az = np.radians(np.asarray(azimuth_deg, dtype=np.float64).ravel())
    el = np.radians(np.asarray(elevation_deg, dtype=np.float64).ravel())
    if az.shape != el.shape:
        raise ConfigError(f"{az.size} azimuths but {el.size} elevations")
    if az.size and (np.abs(az) >= np.pi / 2).any():
        raise ConfigError("azimuths must lie in (-90, 90) degrees for a pinhole camera")
    u = np.tan(az)
    x = cx + fx * u
    y = cy - fy * np.tan(el) * np.sqrt(1.0 + u * u)
    return np.stack([np.rint(y), np.rint(x)], axis=1).astype(np.int64)


def _intrinsics_dict(intr):
    fx, fy, cx, cy = intr
    return {"fx": fx, "fy": fy, "cx": cx, "cy": cy}


def write_pattern_csv(path: str | os.PathLike, mask: np.ndarray, intrinsics=None) -> np.ndarray:
    """Write the pattern as CSV ``row,col[,azimuth_deg,elevation_deg]`` (row-major); return the pixels."""
    px = pattern_to_pixels(mask)
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    if intrinsics is None:
        wr.writerow(["row", "col"])
        wr.writerows(px.tolist())
    else:
        intr = parse_intrinsics(intrinsics)
        az, el = pixels_to_angles(px, *intr)
        wr.writerow(["row", "col", "azimuth_deg", "elevation_deg"])
        for (r, c), a, e in zip(px.tolist(), az.tolist(), el.tolist()):
            wr.writerow([r, c, repr(a), repr(e)])
    write_text_atomic(path, buf.getvalue())
    return px


def write_pattern_json(path: str | os.PathLike, mask: np.ndarray, intrinsics=None, meta: dict | None = None) -> np.ndarray:
    """Write the pattern as JSON (module docstring) atomically; return the pixels."""
    mask = np.asarray(mask)
    px = pattern_to_pixels(mask)
    doc = {"format": FORMAT, "version": VERSION, "shape": [int(mask.shape[0]), int(mask.shape[1])],
           "count": int(px.shape[0]), "order": "row-major", "pixels": px.tolist()}
    if intrinsics is not None:
        intr = parse_intrinsics(intrinsics)
        az, el = pixels_to_angles(px, *intr)
        doc["intrinsics"] = _intrinsics_dict(intr)
        doc["azimuth_deg"] = az.tolist()
        doc["elevation_deg"] = el.tolist()
    if meta is not None:
        doc["meta"] = meta
    try:
        text = json.dumps(doc, indent=1, sort_keys=True, default=_json_default)
    except TypeError as exc:
        raise ConfigError(f"pattern meta is not JSON serialisable ({exc})") from None
    write_text_atomic(path, text + "\n")
    return px


def write_pattern(path: str | os.PathLike, mask: np.ndarray, intrinsics=None, meta: dict | None = None) -> np.ndarray:
    """Write ``.csv`` or ``.json`` by the file's suffix."""
    suffix = Path(path).suffix.lower()
    if suffix == ".csv":
        return write_pattern_csv(path, mask, intrinsics)
    if suffix == ".json":
        return write_pattern_json(path, mask, intrinsics, meta)
    raise ConfigError(f"{path}: pattern file must end in .csv or .json")


def _int_cell(value: str, path, line: int, name: str) -> int:
    try:
        f = float(value)
    except ValueError:
        raise DataError(f"{path}: line {line}: {name} {value!r} is not a number") from None
    if not f.is_integer():
        raise DataError(f"{path}: line {line}: {name} {value!r} is not an integer pixel index")
    return int(f)


def read_pattern(path: str | os.PathLike, shape) -> np.ndarray:
    """Read a pattern written by :func:`write_pattern_csv` or :func:`write_pattern_json` as a mask.

    ``shape`` (H, W) is the frame size; a JSON file's own shape must match it.
    """
    path = Path(path)
    h, w = (int(s) for s in shape)
    text = read_text(path, "pattern file", DataError).removeprefix("\ufeff")  # Excel writes a BOM
    if path.suffix.lower() == ".json" or text.lstrip().startswith("{"):
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DataError(f"{path}: not readable JSON ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT or "pixels" not in doc:
            raise DataError(f"{path}: not a qguide pattern file (format {FORMAT!r} with 'pixels')")
        if "shape" in doc and [int(v) for v in doc["shape"]] != [h, w]:
            raise DataError(f"{path}: pattern is for a {doc['shape'][0]}x{doc['shape'][1]} frame, expected {h}x{w}")
        try:
            px = np.asarray(doc["pixels"], dtype=np.float64).reshape(-1, 2)
        except (TypeError, ValueError):
            raise DataError(f"{path}: 'pixels' must be a list of [row, col] pairs") from None
        if px.size and not np.all(px == np.round(px)):
            raise DataError(f"{path}: 'pixels' holds non-integer indices")
        mask = pixels_to_mask(px.astype(np.int64), (h, w), str(path))
        if "count" in doc and int(doc["count"]) != int(mask.sum()):
            raise DataError(f"{path}: count {doc['count']} does not match the {int(mask.sum())} pixels")
        return mask
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise DataError(f"{path}: empty pattern file")
    header = [c.strip().lower() for c in rows[0]]
    if "row" not in header or "col" not in header:
        raise DataError(f"{path}: CSV header must name the columns row and col, got {','.join(rows[0])}")
    ir, ic = header.index("row"), header.index("col")
    px = []
    for n, rec in enumerate(rows[1:], start=2):
        if not rec or all(not c.strip() for c in rec):
            continue
        if len(rec) < len(header):
            raise DataError(f"{path}: line {n}: {len(rec)} fields, expected {len(header)}")
        px.append((_int_cell(rec[ir], path, n, "row"), _int_cell(rec[ic], path, n, "col")))
    return pixels_to_mask(np.asarray(px, dtype=np.int64).reshape(-1, 2), (h, w), str(path))
