"""Argument checks shared by the pattern generators (one clear ``ValueError`` each)."""

from __future__ import annotations

import math
import numbers

import numpy as np

from qguide.errors import ConfigError


def check_shape(shape) -> tuple[int, int]:
    try:
        h, w = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise ConfigError(f"shape must be (H, W), got {shape!r}") from None
    if h < 1 or w < 1:
        raise ConfigError(f"shape must be positive, got {shape!r}")
    return h, w


def check_budget(budget, shape, region_size: int | None = None) -> int:
    """A budget must be an integer in [1, pixels available]."""
    if isinstance(budget, bool) or not isinstance(budget, numbers.Integral):
        raise ConfigError(f"budget must be an integer number of samples, got {budget!r}")
    h, w = check_shape(shape)
    limit = h * w if region_size is None else int(region_size)
    if budget < 1:
        raise ConfigError(f"budget must be at least 1 sample, got {budget}")
    if budget > limit:
        where = f"the frame ({h}x{w} = {h * w} pixels)" if region_size is None else f"the allowed region ({limit} pixels)"
        raise ConfigError(f"budget {budget} is larger than {where}")
    return int(budget)


def check_sigma(sigma) -> float:
    if isinstance(sigma, bool) or not isinstance(sigma, numbers.Real) or not math.isfinite(sigma) or sigma <= 0:
        raise ConfigError(f"sigma must be a finite number > 0, got {sigma!r}")
    return float(sigma)


def check_grid_fraction(alpha) -> float:
    if isinstance(alpha, bool) or not isinstance(alpha, numbers.Real) or not math.isfinite(alpha) or not 0 <= alpha < 1:
        raise ConfigError(f"grid fraction must be in [0, 1), got {alpha!r}")
    return float(alpha)


def check_map(q, name: str = "q") -> np.ndarray:
    q = np.asarray(q)
    if q.ndim != 2:
        raise ConfigError(f"{name} must be a 2-D map, got shape {q.shape}")
    if q.size == 0:
        raise ConfigError(f"{name} is empty")
    if not np.issubdtype(q.dtype, np.number):
        raise ConfigError(f"{name} must be numeric, got {q.dtype}")
    return q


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

    Range checks happen in :func:`resolve_budget`, which names the problem.
    """
    import argparse

    text = str(text).strip()
    try:
        return int(text)
    except ValueError:
        pass
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"budget must be a count or a fraction, got {text!r}") from None
    return int(v) if v >= 1 and v.is_integer() else v
