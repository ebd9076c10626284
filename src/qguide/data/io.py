"""Reading and writing images and depth maps, with errors that name the file."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import numpy as np
from PIL import Image

from qguide._io import atomic_path
from qguide.errors import DataError

#: Depth scale of the reference layout (KITTI convention): uint16 PNG value = metres x 256.
DEFAULT_DEPTH_SCALE = 256.0


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read an 8-bit colour image as (H, W, 3) uint8; grey images are expanded to 3 channels."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: RGB file not found")
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode in ("I;16", "I;16B", "I", "F"):
                raise DataError(f"{path}: RGB image is {im.mode} (16-bit or float), expected 8-bit colour")
            arr = np.asarray(im.convert("RGB"), dtype=np.uint8)
    except DataError:
        raise
    except Exception as exc:  # PIL.UnidentifiedImageError, OSError (truncated) ...
        raise DataError(f"{path}: unreadable or truncated image ({exc})") from None
    return np.ascontiguousarray(arr)


def read_depth(
    path: str | os.PathLike,
    scale: float = DEFAULT_DEPTH_SCALE,
    invalid_values: Iterable[int] = (0,),
) -> np.ndarray:
    """Read a 16-bit depth PNG as float32 metres; ``invalid_values`` become 0 (no return).

    Parameters
    ----------
    path : path-like
        A single-channel 16-bit PNG (or a float TIFF, in metres when ``scale`` is 1).
    scale : float
        Stored value per metre (256 for the reference layout, 1000 for Kinect millimetres,
        5000 for TUM RGB-D).
    invalid_values : iterable of int
        Raw codes that mean "no return" (e.g. 0 and 65535 for 7-Scenes).

    Raises
    ------
    DataError
        The file is missing, unreadable, 8-bit or multi-channel, or holds NaN/inf/negative values.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: depth file not found")
    try:
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            raw = np.asarray(im)
    except Exception as exc:
        raise DataError(f"{path}: unreadable or truncated depth image ({exc})") from None
    if raw.ndim != 2:
        raise DataError(f"{path}: depth image has {raw.shape[2]} channels ({mode}), expected one 16-bit channel")
    if raw.dtype == np.uint8:
        raise DataError(f"{path}: depth image is 8-bit ({mode}); expected 16-bit depth (value = metres x scale)")
    raw = raw.astype(np.float64)
    if not np.all(np.isfinite(raw)):
        raise DataError(f"{path}: depth holds NaN or infinite values")
    if np.any(raw < 0):
        raise DataError(f"{path}: depth holds negative values")
    invalid = np.zeros(raw.shape, dtype=bool)
    for code in invalid_values:
        invalid |= raw == code
    depth = (raw / float(scale)).astype(np.float32)
    depth[invalid] = 0.0
    return depth


def write_rgb(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 image as PNG, atomically."""
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8), "RGB").save(tmp, format="PNG")


def write_depth(path: str | os.PathLike, depth: np.ndarray, scale: float = DEFAULT_DEPTH_SCALE) -> None:
    """Write float metres as uint16 PNG (value = round(metres x scale), clipped; 0/NaN = none)."""
    d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0)
    raw = np.clip(np.rint(d * scale), 0, 65535).astype(np.uint16)
    with atomic_path(path) as tmp:
        Image.fromarray(raw).save(tmp, format="PNG")


def check_depth_values(depth: np.ndarray, where: str) -> None:
    """Reject NaN-free depth that is negative or infinite (NaN means 'no ground truth')."""
    with np.errstate(invalid="ignore"):
        if np.any(np.isinf(depth)):
            raise DataError(f"{where}: depth holds infinite values")
        if np.any(depth < 0):
            raise DataError(f"{where}: depth holds negative values")
