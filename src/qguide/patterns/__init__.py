"""Sampling patterns: boolean masks with exactly B samples, optionally under sensor constraints.

* :func:`random_pattern` - uniform random (the neutral pattern of Eq. 4);
* :func:`grid_pattern` - evenly spaced square lattice;
* :func:`superpixel_pattern` - SLIC superpixel centres (Wolff et al. 2020);
* :func:`gaussian_sampling` - the paper's importance sampling (Step 4, Eqs. 6-7);
* :func:`importance_pattern` - the same, of an optionally pre-smoothed map.

Each takes ``constraints=`` (a :class:`~qguide.patterns.constraints.SensorConstraints`: samples
per row / column band, minimum distance, ROI and range masks) and then returns a pattern that
satisfies them at the exact budget or raises a one-line :class:`~qguide.core.errors.ConfigError`.
:func:`make_pattern` builds any of them by name; :func:`check_pattern` lists what a mask violates.
"""

from __future__ import annotations

import numpy as np

from qguide.core.errors import ConfigError
from qguide.patterns._checks import PatternTypeError, check_shape, resolve_budget
from qguide.patterns.constraints import SensorConstraints, check_pattern
from qguide.patterns.gaussian import attenuation_kernel, gaussian_sampling, gaussian_sampling_reference
from qguide.patterns.grid import grid_pattern, grid_points
from qguide.patterns.importance import importance_pattern, smooth_map
from qguide.patterns.random import as_generator, random_pattern
from qguide.patterns.superpixel import superpixel_pattern

#: the built-in pattern kinds (the registry, :mod:`qguide.patterns.kinds`, may hold more)
PATTERNS = ("random", "random_valid", "grid", "superpixel", "importance", "oracle")

__all__ = [
    "PATTERNS",
    "PatternTypeError",
    "SensorConstraints",
    "as_generator",
    "attenuation_kernel",
    "check_pattern",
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
    smoothing: float = 0.0,
    grid_fraction: float = 0.05,
    border: int = 0,
    compactness: float = 20.0,
    constraints: SensorConstraints | None = None,
) -> np.ndarray:
    """Build a pattern by name.

    Parameters
    ----------
    kind : str
        ``random``, ``random_valid`` (inside ``valid``), ``grid``, ``superpixel`` (of ``rgb``),
        ``importance`` / ``oracle`` (:func:`importance_pattern` of ``q``: Q-hat or true Q, with
        ``smoothing``).
    shape : (int, int)
        Frame size (H, W); ``rgb``, ``q`` and ``valid`` must match it.
    budget : int
        Exact number of samples B.
    rng, rgb, q, valid, sigma, smoothing, grid_fraction, border, compactness, constraints
        Passed to the builder of ``kind`` in the pattern-kind registry
        (:mod:`qguide.patterns.kinds`), which the pipeline uses too.

    Returns
    -------
    ndarray of bool, shape (H, W)
        Exactly ``budget`` True, satisfying ``constraints``.

    Raises
    ------
    ConfigError
        Unknown kind, a missing or mismatched input, or any error of the generator.
    """
    from qguide.patterns.kinds import PatternInputs, build_pattern, get_kind

    h, w = check_shape(shape)
    k = get_kind(kind)  # unknown kinds: a one-line error listing the registered ones
    if rgb is not None and tuple(np.shape(rgb))[:2] != (h, w):
        raise ConfigError(f"RGB image is {np.shape(rgb)}, frame is {(h, w)}")
    if q is not None and tuple(np.shape(q)) != (h, w):
        raise ConfigError(f"importance map is {np.shape(q)}, frame is {(h, w)}")
    if k.when == "importance" and q is None:
        raise ConfigError(f"the {kind} pattern needs an importance map")
    if k.region == "valid" and valid is None:
        raise ConfigError(f"the {kind} pattern needs the valid mask")
    params = {"sigma": sigma, "smoothing": smoothing, "grid_fraction": grid_fraction, "border": border,
              "compactness": compactness, "constraints": constraints}
    return build_pattern(kind, PatternInputs((h, w), rgb=rgb, valid=valid, qmap=q, rng=rng), budget, params)
