"""Reading and writing images and depth maps, with errors that name the file.

Depth encodings read by :func:`read_depth` (see :func:`read_depth_array` for the raw values):

* **integer codes** (16-bit PNG or TIFF, 32-bit integer TIFF, integer ``.npy``): metres =
  code / ``scale``, with the codes in ``invalid_values`` meaning "no return";
* **floats** (32-bit float TIFF, float ``.npy``): **metres**, whatever ``scale`` says; 0 means
  "no return", NaN, infinite or negative values are errors.

16-bit PNGs with colour channels (SYNTHIA depth) are decoded by OpenCV, since Pillow truncates
them to 8 bit; every other image is read with Pillow.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Iterable

import numpy as np
from PIL import Image

from qguide.core.atomic import atomic_path
from qguide.core.errors import ConfigError, DataError

#: Depth scale of the reference layout (KITTI convention): uint16 PNG value = metres x 256.
DEFAULT_DEPTH_SCALE = 256.0

_PNG_SIG = b"\x89PNG\r\n\x1a\n"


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


# --------------------------------------------------------------------------------------------
# PNG with every channel at full precision
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def _cv2():
    try:
        import cv2
    except ImportError:  # pragma: no cover - a declared dependency
        raise ConfigError("reading 16-bit colour PNGs needs OpenCV: pip install opencv-python-headless") from None
    return cv2


def _decode_png_cv2(data: bytes, path: Path, colour: int) -> np.ndarray:
    """Decode PNG bytes with OpenCV (quietly), channels in the file's order (RGB, RGBA, grey+alpha)."""
    cv2 = _cv2()
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)  # libpng's complaints: ours are better
    try:
        arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error:
        arr = None
    finally:
        cv2.utils.logging.setLogLevel(level)
    if arr is None:
        raise _png_error(path, data[-64:], "its pixel data cannot be decoded")
    if arr.ndim == 3:
        if colour == 4:  # grey + alpha comes back as BGRA with the grey replicated
            arr = arr[..., [0, 3]]
        elif arr.shape[2] == 3:
            arr = arr[..., ::-1]
        elif arr.shape[2] == 4:
            arr = arr[..., [2, 1, 0, 3]]
    return np.ascontiguousarray(arr)


def _png_error(path: Path, tail: bytes, detail: str) -> DataError:
    """A PNG that failed to decode: truncated when it does not end with its IEND chunk."""
    if b"IEND" not in tail:
        return DataError(f"{path}: truncated PNG (the file ends before its IEND chunk; {detail})")
    return DataError(f"{path}: unreadable or corrupt PNG ({detail})")


def _tail(path: Path, n: int = 64) -> bytes:
    try:
        with open(path, "rb") as fh:
            fh.seek(max(0, path.stat().st_size - n))
            return fh.read()
    except OSError:
        return b""


def read_png_array(path: str | os.PathLike, force: bool = False) -> np.ndarray:
    """Read a PNG (or any image Pillow reads) with all its channels and full precision.

    Returns an (H, W) or (H, W, C) array as stored (uint8, uint16, or Pillow's dtype for other
    images), channels in the file's order. Pillow reads 16-bit colour PNGs as 8-bit, so those
    (SYNTHIA depth) are decoded with OpenCV; ``force=True`` uses OpenCV for every 8- or 16-bit
    grey, grey+alpha, RGB or RGBA PNG (for testing). All other images are read with Pillow.

    Raises
    ------
    DataError
        Missing, unreadable, truncated or corrupt (the message names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: depth file not found")
    try:
        with open(path, "rb") as fh:
            head = fh.read(33)
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if head[:8] != _PNG_SIG:
        return _pillow_array(path)
    if len(head) < 33 or head[12:16] != b"IHDR":
        raise DataError(f"{path}: unreadable or truncated PNG (no complete IHDR header)")
    bit_depth, colour = head[24], head[25]
    decodable = bit_depth in (8, 16) and colour in (0, 2, 4, 6)
    if not (decodable and (force or (bit_depth == 16 and colour != 0))):
        try:  # Pillow keeps full precision for everything but 16-bit colour
            return _pillow_array(path)
        except DataError as exc:
            raise _png_error(path, _tail(path), str(exc).split(" (", 1)[-1].rstrip(")")) from None
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or exc})") from None
    return _decode_png_cv2(data, path, colour)


def _pillow_array(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as im:
            im.load()
            return np.asarray(im)
    except Exception as exc:
        raise DataError(f"{path}: unreadable or truncated image ({exc})") from None


# --------------------------------------------------------------------------------------------
# Depth
# --------------------------------------------------------------------------------------------


def read_depth_array(path: str | os.PathLike) -> np.ndarray:
    """The values stored in a depth file, undecoded: integer codes or float metres.

    Parameters
    ----------
    path : path-like
        A PNG or TIFF (any bit depth Pillow or OpenCV reads; 16-bit colour PNGs keep 16 bits),
        or a ``.npy`` array (loaded without pickle).

    Returns
    -------
    ndarray, (H, W) or (H, W, C)
        As stored: uint8/uint16/int32 codes, or float32/float64 metres.

    Raises
    ------
    DataError
        Missing, unreadable, truncated, an OpenEXR file, or a ``.npy`` that is not a numeric
        array.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".exr":
        raise DataError(f"{path}: OpenEXR depth is not supported; convert it to a 32-bit float TIFF or a .npy "
                        "file of metres")
    if suffix != ".npy":
        return read_png_array(path)
    if not path.is_file():
        raise DataError(f"{path}: depth file not found")
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as exc:  # ValueError (pickled objects), OSError, truncated
        raise DataError(f"{path}: unreadable .npy depth file ({exc})") from None
    if not isinstance(arr, np.ndarray) or not (np.issubdtype(arr.dtype, np.integer)
                                               or np.issubdtype(arr.dtype, np.floating) or arr.dtype == np.bool_):
        raise DataError(f"{path}: a .npy depth file must hold a numeric array, got {getattr(arr, 'dtype', type(arr))}")
    return arr


def is_float_depth(raw: np.ndarray) -> bool:
    """Whether stored depth values are float metres (else integer codes to divide by the scale)."""
    return bool(np.issubdtype(raw.dtype, np.floating))


def read_depth(
    path: str | os.PathLike,
    scale: float = DEFAULT_DEPTH_SCALE,
    invalid_values: Iterable[int] = (0,),
) -> np.ndarray:
    """Read a depth file as float32 metres; 0 means "no return".

    Parameters
    ----------
    path : path-like
        A single-channel depth image: a 16-bit PNG/TIFF or 32-bit integer TIFF of codes, a
        32-bit float TIFF of metres, or a ``.npy`` array of either.
    scale : float
        Stored value per metre of **integer** codes (256 for the reference layout, 1000 for
        Kinect millimetres, 5000 for TUM RGB-D). Float files hold metres and are not scaled.
    invalid_values : iterable of int
        Raw integer codes that mean "no return" (e.g. 0 and 65535 for 7-Scenes); they become 0.

    Returns
    -------
    ndarray, (H, W), float32
        Metres, 0 where there is no return.

    Raises
    ------
    DataError
        The file is missing, unreadable, 8-bit or multi-channel, or holds NaN/inf/negative values.
    """
    path = Path(path)
    raw = read_depth_array(path)
    if raw.ndim != 2:
        extra = f"{raw.shape[2]} channels" if raw.ndim == 3 else f"shape {raw.shape}"
        raise DataError(f"{path}: depth image has {extra}, expected one 16-bit channel")
    if raw.dtype == np.uint8 or raw.dtype == np.bool_:
        raise DataError(f"{path}: depth image is 8-bit; expected 16-bit depth (value = metres x scale)")
    if is_float_depth(raw):
        if not np.all(np.isfinite(raw)):
            raise DataError(f"{path}: depth holds NaN or infinite values")
        if np.any(raw < 0):
            raise DataError(f"{path}: depth holds negative values")
        depth = raw.astype(np.float32)
        depth[depth == 0] = 0.0  # -0.0 too
        return depth
    raw = raw.astype(np.float64)
    if np.any(raw < 0):
        raise DataError(f"{path}: depth holds negative values")
    return decode_codes(raw, scale, invalid_values)


def decode_codes(raw: np.ndarray, scale: float, invalid_values: Iterable[int] = (0,)) -> np.ndarray:
    """Integer depth codes -> float32 metres: ``code / scale``, 0 where the code is in ``invalid_values``.

    The one decoding rule every integer depth encoding shares (:func:`read_depth`, SYNTHIA's
    first-channel PNGs); ``raw`` is float64 or integer, ``scale`` the stored value per metre.
    """
    raw = np.asarray(raw, dtype=np.float64)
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
