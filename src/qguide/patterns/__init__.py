"""Sampling patterns: boolean masks with exactly B samples.

* :func:`random_pattern` - uniform random (the neutral pattern of Eq. 4);
* :func:`grid_pattern` - evenly spaced square lattice;
* :func:`superpixel_pattern` - SLIC superpixel centres (Wolff et al. 2020);
* :func:`gaussian_sampling` - the paper's importance sampling (Step 4, Eqs. 6-7).

:func:`make_pattern` builds any of them by name.
"""

from __future__ import annotations

import numpy as np

from qguide.errors import ConfigError
from qguide.patterns._checks import resolve_budget
from qguide.patterns.gaussian import attenuation_kernel, gaussian_sampling, gaussian_sampling_reference
from qguide.patterns.grid import grid_pattern, grid_points
from qguide.patterns.importance import importance_pattern, smooth_map
from qguide.patterns.random import as_generator, random_pattern
from qguide.patterns.superpixel import superpixel_pattern

PATTERNS = ("random", "random_valid", "grid", "superpixel", "importance", "oracle")

__all__ = [
    "PATTERNS",
    "as_generator",
    "attenuation_kernel",
    "gaussian_sampling",
    "gaussian_sampling_reference",
    "grid_pattern",
    "grid_points",
    "importance_pattern",
    "smooth_map",
    "make_pattern",
    "random_pattern",
    "resolve_budget",
    "superpixel_pattern",
]


def make_pattern(
    kind: str,
    shape,
    budget: int,
    *,
    rng=None,
    rgb: np.ndarray | None = None,
    q: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    sigma: float = 2.0,
    grid_fraction: float = 0.05,
    border: int = 0,
    compactness: float = 20.0,
) -> np.ndarray:
    """Build a pattern by name: ``random``, ``random_valid``, ``grid``, ``superpixel``,
    ``importance`` / ``oracle`` (Gaussian sampling of ``q``: Q-hat or true Q)."""
    if kind == "random":
        return random_pattern(shape, budget, rng)
    if kind == "random_valid":
        return random_pattern(shape, budget, rng, region=valid)
    if kind == "grid":
        return grid_pattern(shape, budget)
    if kind == "superpixel":
        if rgb is None:
            raise ConfigError("the superpixel pattern needs the RGB image")
        return superpixel_pattern(rgb, budget, compactness=compactness)
    if kind in ("importance", "oracle"):
        if q is None:
            raise ConfigError(f"the {kind} pattern needs an importance map")
        return gaussian_sampling(q, budget, sigma, grid_fraction=grid_fraction, border=border)
    raise ConfigError(f"unknown pattern {kind!r}; expected one of {', '.join(PATTERNS)}")
