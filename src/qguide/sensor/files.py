"""The files of ``qguide complete``: measured samples in (CSV, JSON, depth image), dense depth out.

Sparse depth is accepted in the forms the sensor path writes or a user makes of them:

* the sampler's CSV (``qguide sample``) with a ``depth_m`` column
  (:func:`read_samples_csv`; a UTF-8 byte-order mark, as Excel writes, is fine);
* the sampler's own JSON (``qguide sample --format json``) with a ``depth_m`` list beside
  ``pixels`` (:func:`read_samples_json`);
* a uint16 depth image, metres x ``depth_scale``.

Every value must be finite metres that the output encoding can hold, ``[0, 65535 /
depth_scale]`` (the range is in the message); dense depth beyond it is clipped on output with a
warning naming the count and the limit (:func:`write_dense`).
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
from pathlib import Path

import numpy as np

from qguide.core.atomic import read_text
from qguide.core.errors import DataError

__all__ = ["max_depth_for", "read_samples_csv", "read_samples_json", "read_sparse", "write_dense"]


def max_depth_for(depth_scale: float) -> float:
    """The largest depth (metres) a uint16 PNG at ``depth_scale`` holds."""
    return 65535.0 / float(depth_scale)


def read_samples_csv(path, shape, max_depth: float = math.inf) -> np.ndarray:
    """Sparse depth (H, W) metres from a sampler CSV with a measured-depth column.

    The CSV has the header of :func:`qguide.patterns.pattern_files.write_pattern_csv` (``row,col``,
    optionally angles) plus a column ``depth_m`` (or ``depth``) in metres; an empty cell, 0 or
    NaN means the sample returned nothing. A UTF-8 byte-order mark (Excel's default) is ignored.

    Raises
    ------
    DataError
        Unreadable file, no depth column, a non-integer or out-of-frame pixel, a duplicate,
        negative or infinite depth, or depth beyond ``max_depth`` metres.
    """
    path = Path(path)
    h, w = shape
    text = read_text(path, "samples file", DataError).removeprefix("\ufeff")
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise DataError(f"{path}: empty samples file")
    header = [c.strip().lower() for c in rows[0]]
    if "row" not in header or "col" not in header:
        raise DataError(f"{path}: CSV header must name the columns row and col, got {','.join(rows[0])}")
    dcol = next((header.index(c) for c in ("depth_m", "depth") if c in header), None)
    if dcol is None:
        raise DataError(f"{path}: no measured-depth column (depth_m or depth, metres) beside row,col")
    ir, ic = header.index("row"), header.index("col")
    sparse = np.zeros((h, w), np.float32)
    seen = np.zeros((h, w), bool)
    for n, rec in enumerate(rows[1:], start=2):
        if not rec or all(not c.strip() for c in rec):
            continue
        if len(rec) < len(header):
            raise DataError(f"{path}: line {n}: {len(rec)} fields, expected {len(header)}")
        try:
            r, c = float(rec[ir]), float(rec[ic])
        except ValueError:
            raise DataError(f"{path}: line {n}: row/col {rec[ir]!r}, {rec[ic]!r} are not numbers") from None
        if not (r.is_integer() and c.is_integer()):
            raise DataError(f"{path}: line {n}: row/col must be integer pixel indices")
        r, c = int(r), int(c)
        if not (0 <= r < h and 0 <= c < w):
            raise DataError(f"{path}: line {n}: pixel ({r}, {c}) is outside the {h}x{w} frame (rows x cols)")
        if seen[r, c]:
            raise DataError(f"{path}: line {n}: pixel ({r}, {c}) is listed twice")
        seen[r, c] = True
        cell = rec[dcol].strip()
        if not cell:
            continue
        try:
            d = float(cell)
        except ValueError:
            raise DataError(f"{path}: line {n}: depth {cell!r} is not a number") from None
        if math.isnan(d):
            continue
        if math.isinf(d) or d < 0 or d > max_depth:
            raise DataError(f"{path}: line {n}: depth {cell!r} must be finite metres in [0, {max_depth:g}]")
        sparse[r, c] = d
    return sparse


def read_samples_json(path, shape, max_depth: float = math.inf) -> np.ndarray:
    """Sparse depth (H, W) metres from the sampler's JSON with a ``depth_m`` list beside ``pixels``.

    ``null`` or NaN in ``depth_m`` means no return.

    Raises
    ------
    DataError
        Not the sampler's JSON, no ``depth_m`` list or one of another length than ``pixels``, a
        pixel outside the frame or listed twice, depth that is not finite metres in
        ``[0, max_depth]``.
    """
    from qguide.patterns.pattern_files import read_pattern

    path = Path(path)
    h, w = shape
    mask = read_pattern(path, (h, w))  # the format, the shape and every pixel checked
    doc = json.loads(read_text(path, "samples file", DataError).removeprefix("\ufeff"))
    px = np.asarray(doc["pixels"], dtype=np.int64).reshape(-1, 2)
    depth = doc.get("depth_m")
    if not isinstance(depth, list):
        raise DataError(f"{path}: holds the pattern but no measured depth: add a list depth_m (metres, null = no "
                        f"return) beside pixels")
    if len(depth) != len(px):
        raise DataError(f"{path}: depth_m has {len(depth)} values, pixels has {len(px)}")
    if int(mask.sum()) != len(px):
        raise DataError(f"{path}: a pixel is listed twice")
    sparse = np.zeros((h, w), np.float32)
    for i, (d, (r, c)) in enumerate(zip(depth, px)):
        if d is None:
            continue
        if isinstance(d, bool) or not isinstance(d, (int, float)):
            raise DataError(f"{path}: depth_m[{i}] = {d!r} is not a number")
        if math.isnan(d):
            continue
        if not (0 <= d <= max_depth):
            raise DataError(f"{path}: depth_m[{i}] = {d!r} must be finite metres in [0, {max_depth:g}]")
        sparse[r, c] = d
    return sparse


def read_sparse(path, shape, depth_scale: float, require_samples: bool = True) -> np.ndarray:
    """Sparse depth (H, W) metres from a samples CSV, the sampler's JSON or a depth image.

    Raises
    ------
    DataError
        Any problem of the file (named), depth beyond what ``depth_scale`` encodes, a size
        other than ``shape``, or no sample with a depth (unless ``require_samples`` is False: a
        two-pass kind's first pass may return nothing).
    """
    from qguide.data import read_depth

    path = Path(path)
    limit = max_depth_for(depth_scale)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        sparse = read_samples_csv(path, shape, limit)
    elif suffix == ".json":
        sparse = read_samples_json(path, shape, limit)
    else:
        sparse = read_depth(path, scale=depth_scale)
        if sparse.shape != tuple(shape):
            raise DataError(f"{path}: sparse depth is {sparse.shape[1]}x{sparse.shape[0]}, the RGB image is "
                            f"{shape[1]}x{shape[0]} (WxH)")
        if not np.isfinite(np.nan_to_num(sparse, nan=0.0)).all() or (np.nan_to_num(sparse) > limit).any():
            raise DataError(f"{path}: sparse depth must be finite metres in [0, {limit:g}]")
    if require_samples and not (np.nan_to_num(sparse) > 0).any():
        raise DataError(f"{path}: holds no sample with a depth")
    return sparse


def write_dense(path, dense: np.ndarray, depth_scale: float, flag: str = "--depth-scale") -> int:
    """Write dense metres as a uint16 PNG at ``depth_scale``; warn (stderr) about clipped pixels.

    Returns the number of pixels clipped to the largest depth the encoding holds.
    """
    from qguide.data import write_depth

    limit = max_depth_for(depth_scale)
    clipped = int((np.rint(np.nan_to_num(np.asarray(dense, np.float64)) * depth_scale) > 65535).sum())
    write_depth(path, dense, scale=depth_scale)
    if clipped:
        print(f"qguide: warning: {clipped} pixel(s) of dense depth beyond {limit:g} m, the most a uint16 PNG at "
              f"{flag} {depth_scale:g} holds, were written as {limit:g} m (lower {flag} to keep them)",
              file=sys.stderr)
    return clipped
