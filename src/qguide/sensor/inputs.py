"""Checks of what a :class:`~qguide.sensor.sampler.Sampler` is given: images, sparse depth, masks, seeds.

Each function returns the input normalised (a batch axis added, the dtype fixed) or raises one
line of :class:`~qguide.core.errors.DataError` (arrays) / :class:`~qguide.core.errors.ConfigError`
(parameters) naming the argument, the problem and the accepted range. They are the same rules
as the pipeline's own data checks: depth is finite metres, ``0`` (or NaN) means "no sample", and
a completion needs at least one sample per frame (paper Step 5 completes *measured* depth; with
none there is nothing to complete, and a network would invent depth).
"""

from __future__ import annotations

import numbers

import numpy as np

from qguide.core.errors import ConfigError, ConfigTypeError, DataError

__all__ = ["MAX_SPARSE_DEPTH", "MAX_SEED", "as_batch_rgb", "as_batch_sparse", "as_valid_mask", "check_seed"]

#: the largest sparse depth (metres) a Sampler accepts: beyond any range sensor, and beyond what
#: any depth encoding of qguide's datasets holds (uint16 at 100 per metre: 655 m)
MAX_SPARSE_DEPTH = 1000.0
#: seeds are those numpy's generators take, up to 2**63 - 1 so that ``seed + k`` stays an int64
MAX_SEED = 2**63 - 1


def as_batch_rgb(rgb) -> tuple[np.ndarray, bool]:
    """(N, H, W, 3) uint8 and whether a single frame was given."""
    if not isinstance(rgb, np.ndarray):
        rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        raise DataError(f"rgb must be uint8 (H, W, 3) or (N, H, W, 3), got dtype {rgb.dtype}")
    single = rgb.ndim == 3
    if single:
        rgb = rgb[None]
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise DataError(f"rgb must be (H, W, 3) or (N, H, W, 3) uint8, got shape {rgb.shape}")
    if rgb.shape[0] == 0 or rgb.shape[1] < 1 or rgb.shape[2] < 1:
        raise DataError(f"rgb holds no frame or an empty frame (shape {rgb.shape})")
    return rgb, single


def as_batch_sparse(sparse, shape: tuple[int, ...], max_depth: float = MAX_SPARSE_DEPTH,
                    require_samples: bool = True, what: str = "sparse depth") -> np.ndarray:
    """(N, H, W) float32 metres (0 = no sample) matching ``shape`` (N, H, W).

    NaN means no sample; every other value must be finite metres in ``[0, max_depth]`` (checked
    on the values as given, before any cast), and every frame must hold at least one sample
    (unless ``require_samples`` is False: a two-pass kind's first pass may return nothing).
    """
    sp = np.asarray(sparse)
    if sp.dtype == bool or not (np.issubdtype(sp.dtype, np.floating) or np.issubdtype(sp.dtype, np.integer)):
        raise DataError(f"{what} must be numeric metres, got dtype {sp.dtype}")
    if sp.ndim == 2:
        sp = sp[None]
    if sp.shape != tuple(shape):
        raise DataError(f"{what} is {sp.shape}, the RGB frames are {tuple(shape)} (N, H, W)")
    with np.errstate(invalid="ignore"):
        x = sp.astype(np.float64) if np.issubdtype(sp.dtype, np.floating) else sp
        given = ~np.isnan(x) if np.issubdtype(sp.dtype, np.floating) else np.ones(sp.shape, bool)
        if np.isinf(x).any():
            raise DataError(f"{what} holds {int(np.isinf(x).sum())} infinite value(s); metres must be finite "
                            f"in [0, {max_depth:g}] (NaN or 0 = no sample)")
        neg, far = given & (x < 0), given & (x > max_depth)
    for bad, problem in ((neg, "negative"), (far, f"beyond {max_depth:g} m")):
        if bad.any():
            raise DataError(f"{what} holds {int(bad.sum())} {problem} value(s) (e.g. {float(x[bad].flat[0]):g}); "
                            f"metres must be finite in [0, {max_depth:g}] (NaN or 0 = no sample)")
    out = np.where(given, x, 0).astype(np.float32)
    empty = [i for i in range(out.shape[0]) if not (out[i] > 0).any()]
    if empty and require_samples:
        raise DataError(f"{what} of frame {empty[0]} holds no sample (all 0 or NaN): nothing to complete "
                        f"({len(empty)} such frame{'s' if len(empty) != 1 else ''})")
    return out


def as_valid_mask(valid, shape: tuple[int, int, int]) -> np.ndarray:
    """A boolean (N, H, W) mask from ``valid=``: bool, or numbers that are exactly 0 or 1.

    NaN, other values, other shapes and a frame without a valid pixel are refused.
    """
    v = np.asarray(valid)
    if v.dtype != bool:
        if not (np.issubdtype(v.dtype, np.integer) or np.issubdtype(v.dtype, np.floating)):
            raise DataError(f"valid mask must be boolean, got dtype {v.dtype}")
        with np.errstate(invalid="ignore"):
            ok = (v == 0) | (v == 1)
        if not ok.all():
            raise DataError(f"valid mask must be boolean (or 0/1), got {int((~ok).sum())} other value(s) "
                            f"such as {v[~ok].flat[0]!r}")
        v = v == 1
    n, h, w = shape
    if v.ndim == 2 and v.shape == (h, w):
        v = np.broadcast_to(v, (n, h, w))
    if v.shape != (n, h, w):
        raise DataError(f"valid mask is {v.shape}, the frames are {(n, h, w)}")
    empty = [i for i in range(n) if not v[i].any()]
    if empty:
        raise DataError(f"valid mask of frame {empty[0]} has no valid pixel: nowhere to sample")
    return v


def check_seed(seed, what: str = "seed"):
    """``seed``: None or an integer in [0, 2**63 - 1] (what numpy's generators accept)."""
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, numbers.Integral):
        raise ConfigTypeError(f"{what} must be an integer in [0, 2**63 - 1], got {seed!r}")
    if not 0 <= int(seed) <= MAX_SEED:
        raise ConfigError(f"{what} must be an integer in [0, 2**63 - 1], got {seed!r}")
    return int(seed)
