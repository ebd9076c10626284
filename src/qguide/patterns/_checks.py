"""Argument checks shared by the pattern generators: one clear one-line error each.

A value of the wrong kind (a string budget, a complex map, an object mask) raises
:class:`PatternTypeError`, which is both a :class:`TypeError` and a
:class:`~qguide.core.errors.ConfigError` (so the CLI still reports it as one line); a value of the
right kind outside its domain raises :class:`~qguide.core.errors.ConfigError` (parameters) or
:class:`~qguide.core.errors.DataError` (the content of a map or image).
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from qguide.core.errors import ConfigError, DataError


class PatternTypeError(ConfigError, TypeError):
    """An argument of a pattern generator has the wrong type or dtype."""


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def check_shape(shape) -> tuple[int, int]:
    """``(H, W)`` as two positive Python ints."""
    try:
        parts = tuple(shape)
    except TypeError:
        raise PatternTypeError(f"shape must be (H, W), got {shape!r}") from None
    if len(parts) != 2 or not all(_is_int(s) for s in parts):
        raise PatternTypeError(f"shape must be two integers (H, W), got {shape!r}")
    h, w = int(parts[0]), int(parts[1])
    if h < 1 or w < 1:
        raise ConfigError(f"shape must be positive, got {shape!r}")
    return h, w


def check_count(value, name: str, lo: int = 1) -> int:
    """An integer (not a bool) >= ``lo``."""
    if not _is_int(value):
        raise PatternTypeError(f"{name} must be an integer, got {value!r}")
    if value < lo:
        raise ConfigError(f"{name} must be at least {lo}, got {value}")
    return int(value)


def check_budget(budget, shape, region_size: int | None = None) -> int:
    """A budget must be an integer in [1, pixels available]."""
    if not _is_int(budget):
        raise PatternTypeError(f"budget must be an integer number of samples, got {budget!r}")
    h, w = check_shape(shape)
    limit = h * w if region_size is None else int(region_size)
    if budget < 1:
        raise ConfigError(f"budget must be at least 1 sample, got {budget}")
    if budget > limit:
        where = f"the frame ({h}x{w} = {h * w} pixels)" if region_size is None else f"the allowed region ({limit} pixels)"
        raise ConfigError(f"budget {budget} is larger than {where}")
    return int(budget)


def check_sigma(sigma) -> float:
    """The attenuation width of Eq. 6: a finite real number > 0."""
    if not _is_real(sigma):
        raise PatternTypeError(f"sigma must be a real number, got {sigma!r}")
    if not math.isfinite(sigma) or sigma <= 0:
        raise ConfigError(f"sigma must be a finite number > 0, got {sigma!r}")
    return float(sigma)


def check_grid_fraction(alpha) -> float:
    """The coarse-grid share alpha of Step 4, in [0, 1)."""
    if not _is_real(alpha):
        raise PatternTypeError(f"grid fraction must be a real number, got {alpha!r}")
    if not math.isfinite(alpha) or not 0 <= alpha < 1:
        raise ConfigError(f"grid fraction must be in [0, 1), got {alpha!r}")
    return float(alpha)


def check_border(border) -> int:
    """The width of the zeroed frame border: an integer >= 0."""
    if not _is_int(border):
        raise PatternTypeError(f"border must be a non-negative integer, got {border!r}")
    if border < 0:
        raise ConfigError(f"border must be a non-negative integer, got {border!r}")
    return int(border)


def check_map(q, name: str = "q") -> np.ndarray:
    """A non-empty 2-D array of real numbers (integer or float dtype); values are not checked."""
    try:
        q = np.asarray(q)
    except (TypeError, ValueError) as e:  # ragged nested sequences
        raise PatternTypeError(f"{name} must be a 2-D numeric array ({e})") from None
    if q.dtype.kind not in "iuf":
        raise PatternTypeError(f"{name} must be a real-valued (integer or float) array, got dtype {q.dtype}")
    if q.ndim != 2:
        raise ConfigError(f"{name} must be a 2-D map, got shape {q.shape}")
    if q.size == 0:
        raise ConfigError(f"{name} is empty (shape {q.shape})")
    return q


def count_invalid(q: np.ndarray) -> int:
    """Number of entries of a real array that are NaN, infinite or negative."""
    if q.dtype.kind == "u":
        return 0
    if q.dtype.kind == "i":
        return int(np.count_nonzero(q < 0))
    ok = np.isfinite(q)
    np.logical_and(ok, q >= 0, out=ok)
    return int(ok.size - np.count_nonzero(ok))


def check_importance(q, name: str = "q") -> np.ndarray:
    """:func:`check_map`, and every value finite and >= 0 (no NaN, no inf, no negatives)."""
    q = check_map(q, name)
    raise_invalid(count_invalid(q), name)
    return q


def raise_invalid(n_bad: int, name: str = "q") -> None:
    """The one-line error for an importance map holding ``n_bad`` NaN / inf / negative values."""
    if n_bad:
        raise DataError(f"{name} must be finite and >= 0: {n_bad} value(s) are NaN, infinite or negative")


def check_mask(mask, name: str, shape) -> np.ndarray:
    """A boolean mask of the frame's shape: bool, integer (nonzero = True) or float 0/1 entries."""
    try:
        m = np.asarray(mask)
    except (TypeError, ValueError) as e:
        raise PatternTypeError(f"{name} must be a boolean (H, W) array ({e})") from None
    if m.dtype.kind not in "biuf":
        raise PatternTypeError(f"{name} mask must be boolean, got dtype {m.dtype}")
    if m.shape != tuple(shape):
        raise ConfigError(f"{name} mask is {m.shape}, frame is {tuple(shape)}")
    if m.dtype.kind == "f":
        if not np.all((m == 0) | (m == 1)):
            raise ConfigError(f"{name} mask holds values other than 0 and 1 (or NaN)")
    return m if m.dtype == bool else m != 0


def check_rgb(rgb) -> np.ndarray:
    """An (H, W, 3) colour image of integers or finite floats, H, W >= 1."""
    try:
        rgb = np.asarray(rgb)
    except (TypeError, ValueError) as e:
        raise PatternTypeError(f"rgb must be an (H, W, 3) array ({e})") from None
    if rgb.dtype.kind not in "iuf":
        raise PatternTypeError(f"rgb must be an integer or float image, got dtype {rgb.dtype}")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ConfigError(f"rgb must be (H, W, 3), got {rgb.shape}")
    if rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise ConfigError(f"rgb is empty (shape {rgb.shape})")
    if rgb.dtype.kind == "f" and not np.isfinite(rgb).all():
        raise DataError("rgb holds NaN or infinite values")
    return rgb


def resolve_budget(budget, shape) -> int:
    """Turn a budget given as a count (int >= 1) or a fraction of the frame (0 < float < 1) into a count."""
    h, w = check_shape(shape)
    if isinstance(budget, numbers.Real) and not isinstance(budget, (bool, numbers.Integral)):
        if not math.isfinite(budget) or not 0 < budget < 1:
            if float(budget).is_integer() and budget >= 1:
                return check_budget(int(budget), shape)
            raise ConfigError(f"budget fraction must be in (0, 1), got {budget!r}")
        return check_budget(max(1, int(round(budget * h * w))), shape)
    return check_budget(budget, shape)


def parse_budget(text: str):
    """Parse a budget from the command line: ``"154"`` -> 154 samples, ``"0.01"`` -> 1% of the frame.

    A count must be >= 1 and a fraction in (0, 1) (checked here, at parse time); whether a count
    fits the frame is checked by :func:`resolve_budget`, which names the problem.
    """
    import argparse

    text = str(text).strip()
    try:
        v = int(text)
    except ValueError:
        try:
            v = float(text)
        except ValueError:
            v = float("nan")
        if math.isfinite(v) and v >= 1 and v.is_integer():
            v = int(v)
    if not (isinstance(v, int) and v >= 1) and not (isinstance(v, float) and 0 < v < 1):
        raise argparse.ArgumentTypeError(f"must be a sample count of at least 1 or a fraction in (0, 1), got {text!r}")
    return v


parse_budget.range = "count >= 1, or fraction in (0, 1)"  # type: ignore[attr-defined]
