"""The Sampler's fast RGB -> pattern path and its sensor-loop stream (issue #30).

:meth:`Sampler.pattern <qguide.sampler.Sampler.pattern>` of the ``importance`` kind on a frame
larger than the training scale predicts Q-hat at the training scale, resamples it to the frame
and pre-blurs it before Gaussian sampling (paper Steps 3-4). Here the resampling and the blur are
one separable operator applied at Q-hat's resolution on one side
(:func:`qguide.patterns.resample.upsample_smooth`, cached per frame geometry); the
full-resolution Q-hat is never formed.

References
----------
Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022, Steps 3-4.
"""

from __future__ import annotations

import time

import numpy as np


def fused_size(small: tuple[int, int], frame: tuple[int, int]) -> bool:
    """Whether Q-hat of shape ``small`` reaches ``frame`` by enlarging on both axes (the fused path)."""
    return small != frame and small[0] <= frame[0] and small[1] <= frame[1]


def importance_masks(q_small: np.ndarray, frame: tuple[int, int], budget: int, params: dict, constraints=None,
                     timings: dict | None = None) -> tuple[np.ndarray, dict]:
    """Importance patterns (Step 4 of the paper) from Q-hat at RGB2Q's resolution, (N, h, w).

    The same rule as :func:`~qguide.patterns.importance.importance_pattern` of the bilinearly
    resampled Q-hat (blur ``params["smoothing"]`` px, zero where the resampled Q-hat is 0, then
    :func:`~qguide.patterns.gaussian.gaussian_sampling` with ``sigma``, ``grid_fraction``,
    ``border``), with the resampling and the blur fused.

    Returns
    -------
    masks : ndarray (N, H, W) bool
        Exactly ``budget`` True each.
    timings : dict
        ``timings`` (RGB2Q's steps) with ``upsample`` grown by the fused map's seconds and
        ``sampling`` the kernel's.
    """
    from qguide.patterns.gaussian import gaussian_sampling
    from qguide.patterns.importance import check_smoothing
    from qguide.patterns.resample import upsample_smooth

    tm = dict(timings or {})
    smoothing = check_smoothing(float(params["smoothing"]), frame)
    out = np.empty((q_small.shape[0], *frame), dtype=bool)
    t_map = t_smp = 0.0
    for i, q in enumerate(q_small):
        t0 = time.perf_counter()
        qs = upsample_smooth(q, frame, smoothing)
        t1 = time.perf_counter()
        out[i] = gaussian_sampling(qs, budget, float(params["sigma"]), grid_fraction=float(params["grid_fraction"]),
                                   border=int(params["border"]), constraints=constraints)
        t_map += t1 - t0
        t_smp += time.perf_counter() - t1
    tm["upsample"] = tm.get("upsample", 0.0) + t_map
    tm["sampling"] = t_smp
    return out, tm
