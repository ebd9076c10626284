"""SLIC superpixel pattern (Wolff et al. 2020, the paper's "SuperPixels" baseline)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from skimage.segmentation import slic

from qguide.patterns._checks import check_budget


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


def superpixel_pattern(
    rgb: np.ndarray,
    budget: int,
    compactness: float = 20.0,
    region: np.ndarray | None = None,
    max_tries: int = 4,
) -> np.ndarray:
    """One sample per SLIC superpixel, at the superpixel's pixel nearest its centre of mass.

    Parameters
    ----------
    rgb : ndarray, shape (H, W, 3), uint8
        The colour image that SLIC segments.
    budget : int
        Exact number of samples B.
    compactness : float
        SLIC compactness (the reference used MATLAB's 20).
    region : ndarray of bool, optional
        Samples must lie inside this mask (e.g. pixels with ground truth on semi-dense data).
    max_tries : int
        SLIC rarely returns exactly the requested number of segments; it is rerun with a corrected
        request up to this many times.

    Returns
    -------
    ndarray of bool, shape (H, W), exactly ``budget`` True.

    Notes
    -----
    Exactness: if SLIC gives more superpixels than B, the B largest keep their sample; if fewer,
    the shortfall is filled one sample at a time at the pixel farthest (Euclidean) from all
    samples so far, which keeps the pattern's spacing even. Deterministic for a given image.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3), got {rgb.shape}")
    h, w = rgb.shape[:2]
    allowed = np.ones((h, w), dtype=bool) if region is None else np.asarray(region, dtype=bool)
    budget = check_budget(budget, (h, w), region_size=int(allowed.sum()) if region is not None else None)

    request = budget
    best_pick = None
    for _ in range(max_tries):
        labels = slic(rgb, n_segments=max(1, request), compactness=compactness, start_label=0,
                      channel_axis=-1)
        centres, sizes, _ = _centres(labels)
        inside = allowed.ravel()[centres]
        centres, sizes = centres[inside], sizes[inside]
        k = centres.size
        if best_pick is None or abs(k - budget) < abs(best_pick[0].size - budget) or (
            k >= budget > best_pick[0].size
        ):
            best_pick = (centres, sizes)
        if k >= budget:
            break
        request = int(np.ceil(request * budget / max(k, 1))) + 1
    centres, sizes = best_pick
    if centres.size > budget:
        keep = np.lexsort((centres, -sizes))[:budget]
        centres = centres[keep]
    mask = np.zeros(h * w, dtype=bool)
    mask[centres] = True
    mask = mask.reshape(h, w)
    _fill_farthest(mask, budget, allowed)
    return mask


def _fill_farthest(mask: np.ndarray, budget: int, allowed: np.ndarray) -> None:
    """Add samples one by one at the allowed pixel farthest from all samples (lowest index on ties)."""
    need = budget - int(mask.sum())
    if need <= 0:
        return
    h, w = mask.shape
    if mask.any():
        dist2 = ndimage.distance_transform_edt(~mask) ** 2
    else:
        dist2 = np.full((h, w), np.inf)
    yy, xx = np.mgrid[:h, :w]
    for _ in range(need):
        cand = np.where(allowed & ~mask, dist2, -1.0)
        idx = int(np.argmax(cand))
        if cand.flat[idx] < 0:
            raise ValueError("no free pixel left for the superpixel pattern")
        mask.flat[idx] = True
        y, x = divmod(idx, w)
        np.minimum(dist2, (yy - y) ** 2 + (xx - x) ** 2, out=dist2)
