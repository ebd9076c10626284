"""SLIC superpixel pattern (Wolff et al. 2020, the paper's "SuperPixels" baseline)."""

from __future__ import annotations

import math

import numpy as np
from skimage.segmentation import slic

from qguide.core.errors import ConfigError
from qguide.patterns._checks import PatternTypeError, _is_real, check_count, check_mask, check_rgb
from qguide.patterns.constraints import check_constraints, SensorConstraints, Tracker, farthest_fill, finish

#: SLIC compactness of the superpixel baseline (Table 1's DepthReconSP): the reference's MATLAB
#: ``superpixels(..., 'Compactness', 20)``; a constant of the method, not a setting
SLIC_COMPACTNESS = 20.0


def _centres(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per superpixel: the flat index of its pixel nearest its centre of mass, and its size.

    The pixel is chosen *inside* the superpixel (a non-convex superpixel's centre of mass may lie
    outside it); ties go to the lowest flat index.
    """
    h, w = labels.shape
    lab = labels.ravel()
    ids, inv, sizes = np.unique(lab, return_inverse=True, return_counts=True)
    yy, xx = np.divmod(np.arange(h * w), w)
    cy = np.bincount(inv, weights=yy) / sizes
    cx = np.bincount(inv, weights=xx) / sizes
    d2 = (yy - cy[inv]) ** 2 + (xx - cx[inv]) ** 2
    order = np.lexsort((np.arange(h * w), d2, inv))  # by segment, then distance, then index
    first = np.ones(order.size, dtype=bool)
    first[1:] = inv[order[1:]] != inv[order[:-1]]
    best = order[first]  # one per segment, in segment order
    return best, sizes, ids


def _slic_centres(rgb, budget: int, compactness: float, allowed: np.ndarray, max_tries: int):
    """Centres and sizes of the SLIC superpixels whose centre is ``allowed``.

    SLIC rarely returns exactly the requested number of segments; it is rerun with a corrected
    request up to ``max_tries`` times, keeping the run closest to the budget (preferring one that
    reaches it).
    """
    request, best = budget, None
    for _ in range(max_tries):
        labels = slic(rgb, n_segments=max(1, request), compactness=compactness, start_label=0, channel_axis=-1)
        centres, sizes, _ = _centres(labels)
        inside = allowed.ravel()[centres]
        centres, sizes = centres[inside], sizes[inside]
        k = centres.size
        if best is None or abs(k - budget) < abs(best[0].size - budget) or k >= budget > best[0].size:
            best = (centres, sizes)
        if k >= budget:
            break
        request = int(np.ceil(request * budget / max(k, 1))) + 1
    return best


def superpixel_pattern(
    rgb: np.ndarray,
    budget: int,
    compactness: float = SLIC_COMPACTNESS,
    region: np.ndarray | None = None,
    max_tries: int = 4,
    constraints: SensorConstraints | None = None,
) -> np.ndarray:
    """One sample per SLIC superpixel, at the superpixel's pixel nearest its centre of mass.

    Parameters
    ----------
    rgb : ndarray, shape (H, W, 3)
        The colour image that SLIC segments (uint8, or finite floats).
    budget : int
        Exact number of samples B.
    compactness : float
        SLIC compactness, a finite number > 0 (the reference used MATLAB's 20).
    region : ndarray of bool, optional
        Samples must lie inside this mask (e.g. pixels with ground truth on semi-dense data).
    max_tries : int
        SLIC rarely returns exactly the requested number of segments; it is rerun with a corrected
        request up to this many times (>= 1).
    constraints : SensorConstraints, optional
        Sensor limits: centres are kept only while feasible, and the top-up is among feasible
        pixels (then repaired over rows and bands, or refused).

    Returns
    -------
    ndarray of bool, shape (H, W)
        Exactly ``budget`` True, inside ``region`` and satisfying ``constraints``.

    Raises
    ------
    PatternTypeError
        (a TypeError) An argument of the wrong type or dtype.
    DataError
        ``rgb`` holds NaN or infinite values.
    ConfigError
        Bad shapes, budget or parameters, or a budget that the region / constraints cannot hold.

    Notes
    -----
    Exactness: the centres are tried largest superpixel first (ties by lowest flat index) and
    kept while the budget is not reached (and, with constraints, while feasible); a shortfall is
    filled one sample at a time at the allowed (feasible) pixel farthest (Euclidean) from all
    samples so far, which keeps the pattern's spacing even. Deterministic for a given image.

    References
    ----------
    Wolff et al., "Super-pixel sampling for efficient depth completion", 2020; Tcenov & Gilboa,
    "How to Guide Adaptive Depth Sampling?", CVPR 2022, Sec. 5 (SuperPixels baseline).
    """
    rgb = check_rgb(rgb)
    h, w = rgb.shape[:2]
    if not _is_real(compactness):
        raise PatternTypeError(f"compactness must be a real number, got {compactness!r}")
    if not math.isfinite(compactness) or compactness <= 0:
        raise ConfigError(f"compactness must be a finite number > 0, got {compactness!r}")
    max_tries = check_count(max_tries, "max_tries")
    check_constraints(constraints)
    if region is not None:
        region = check_mask(region, "region", (h, w))
    c = constraints if constraints is not None else SensorConstraints()
    budget = c.validate((h, w), budget, region=region)
    tr = Tracker(c, (h, w), region=region)
    centres, sizes = _slic_centres(rgb, budget, float(compactness), tr.allowed, max_tries)
    tr.accept_in_order(centres[np.lexsort((centres, -sizes))], budget)
    farthest_fill(tr, budget)
    return finish(tr, budget, None, "superpixel")
