"""Adaptive sampling by ensemble variance (Gofer et al. 2021), a baseline of the paper's Table 1.

Gofer, Praisler and Gilboa, "Adaptive LiDAR Sampling and Depth Completion using Ensemble
Variance", IEEE Transactions on Image Processing 30, 2021. The budget B is spent in K phases
(default 4) of about B/K samples each. An ensemble of M depth-completion networks (default 5),
each trained on a disjoint subset of the training split, predicts dense depth from the RGB
image and the samples measured so far (none in phase 1); the per-pixel variance of their
predictions marks where they disagree, and the next phase samples there. The method is closed
loop: every phase needs the depths measured in the earlier phases, so :func:`gofer_pattern`
reads the ground truth only at the pixels it has chosen, through
:func:`qguide.qmaps.sparse_from_mask` (a sample beyond DT returns nothing, as on a real sensor).

* :func:`phase_budgets` - the samples of each phase (exactly B in all);
* :func:`gofer_pattern` - the pattern of one frame from an ensemble of :class:`Predictor`;
* :func:`gofer_patterns` - the same for a sequence of frames, with per-frame seeds;
* :func:`train_gofer_ensemble` - train the M members (``pattern="random_phases"``: each member
  sees every phase's input density 0, B/K, ..., (K-1)B/K during training);
* :func:`load_ensemble` - the members as predictors.

The final predictor trained on the resulting patterns is the pipeline's business.
"""

from __future__ import annotations

import dataclasses
import numbers
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from qguide.core.atomic import write_json_atomic
from qguide.core.errors import ConfigError, DataError
from qguide.patterns._checks import check_budget
from qguide.patterns.random import as_generator
from qguide.predictors.base import Predictor
from qguide.qmaps import sparse_from_mask
from qguide.core.seeding import derive_rng, derive_seed

SELECTIONS = ("greedy", "proportional")


def _check_int(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < minimum:
        raise ConfigError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def phase_budgets(budget: int, K: int = 4) -> list[int]:
    """The samples of each of the K phases: ``budget // K`` each, the remainder to the first phases.

    Parameters
    ----------
    budget : int
        B >= 0.
    K : int
        Number of phases, >= 1.

    Returns
    -------
    list of int, length K, summing to exactly ``budget`` (trailing zeros when B < K).

    Examples
    --------
    >>> phase_budgets(154, 4)
    [39, 39, 38, 38]
    """
    budget = _check_int(budget, "budget", 0)
    K = _check_int(K, "K", 1)
    q, r = divmod(budget, K)
    return [q + (1 if k < r else 0) for k in range(K)]


def ensemble_variance(rgb: np.ndarray, sparse: np.ndarray, ensemble: Sequence[Predictor]) -> np.ndarray:
    """Per-pixel variance (float64 HxW) of the ensemble's predictions for one frame.

    Non-finite predictions count as variance 0 where they make the variance non-finite.
    """
    preds = np.stack([np.asarray(p.predict(rgb[None], sparse[None]), dtype=np.float64).reshape(sparse.shape)
                      for p in ensemble])
    var = preds.var(axis=0)
    return np.nan_to_num(var, nan=0.0, posinf=0.0, neginf=0.0)


def _disk(radius: int) -> tuple[np.ndarray, np.ndarray]:
    r = int(radius)
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    keep = dy * dy + dx * dx <= r * r
    return dy[keep], dx[keep]


def _select_greedy(score: np.ndarray, cand: np.ndarray, n: int, nms_radius: int, taken: np.ndarray) -> np.ndarray:
    """Flat indices of ``n`` candidates by decreasing score, lowest flat index on ties.

    With ``nms_radius > 0`` a pick suppresses every pixel within that Euclidean distance
    (including those around the samples of earlier phases, ``taken``); if suppression leaves
    fewer than ``n`` picks, the rest are the best suppressed candidates (so the budget stays exact).
    """
    idx = np.flatnonzero(cand)
    order = idx[np.argsort(-score.ravel()[idx], kind="stable")]  # idx is ascending: stable = lowest index first
    if nms_radius <= 0:
        return order[:n]
    h, w = score.shape
    dy, dx = _disk(nms_radius)
    blocked = np.zeros((h, w), dtype=bool)

    def stamp(flat):
        ys, xs = np.divmod(np.asarray(flat), w)
        yy, xx = (ys[:, None] + dy[None]).ravel(), (xs[:, None] + dx[None]).ravel()
        ok = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
        blocked[yy[ok], xx[ok]] = True

    if taken.any():
        stamp(np.flatnonzero(taken))
    flat_blocked = blocked.ravel()
    picks: list[int] = []
    for i in order:
        if not flat_blocked[i]:
            picks.append(int(i))
            if len(picks) == n:
                break
            stamp([i])
    if len(picks) < n:  # NMS too strict for this budget: fill with the best remaining pixels
        chosen = set(picks)
        picks.extend(int(i) for i in order if int(i) not in chosen)
        picks = picks[:n]
    return np.asarray(picks, dtype=np.int64)


def _select_proportional(score: np.ndarray, cand: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` candidates without replacement, with probability proportional to ``score``.

    When fewer than ``n`` candidates have a positive score, all of them are taken and the rest
    is drawn uniformly among the zero-score candidates.
    """
    idx = np.flatnonzero(cand)
    s = np.maximum(score.ravel()[idx], 0.0)
    pos = s > 0
    n_pos = int(pos.sum())
    if n_pos <= n:
        rest = idx[~pos]
        extra = rest[rng.choice(rest.size, size=n - n_pos, replace=False)] if n > n_pos else rest[:0]
        return np.concatenate([idx[pos], extra])
    return idx[rng.choice(idx.size, size=n, replace=False, p=s / s.sum())]


def _check_frame(rgb, depth) -> tuple[np.ndarray, np.ndarray]:
    """``rgb`` and ``depth`` as arrays, checked to be (H, W, 3) and (H, W)."""
    rgb = np.asarray(rgb)
    depth = np.asarray(depth)
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise ConfigError(f"rgb must be (H, W, 3), got {rgb.shape}")
    if depth.shape != rgb.shape[:2]:
        raise ConfigError(f"depth {depth.shape} does not match rgb {rgb.shape}")
    return rgb, depth


def _check_allowed(allowed, budget, shape: tuple) -> tuple:
    """The ``allowed`` mask as bool (or None) and the budget checked against the pixels it allows."""
    if allowed is None:
        return None, check_budget(budget, shape)
    allowed = np.asarray(allowed, dtype=bool)
    if allowed.shape != shape:
        raise ConfigError(f"allowed mask is {allowed.shape}, the frame is {shape}")
    return allowed, check_budget(budget, shape, region_size=int(allowed.sum()))


def _phase_picks(rgb: np.ndarray, sparse: np.ndarray, ensemble: list, mask: np.ndarray, allowed, n: int,
                 selection: str, nms_radius: int, rng) -> np.ndarray:
    """One phase's ``n`` new flat pixel indices where the ensemble variance is high (not in ``mask``)."""
    var = ensemble_variance(rgb, sparse, ensemble)
    cand = ~mask if allowed is None else (~mask & allowed)
    var = np.where(cand, var, 0.0)
    if selection == "greedy":
        picks = _select_greedy(var, cand, n, nms_radius, mask)
    else:
        picks = _select_proportional(var, cand, n, rng)
    if mask.ravel()[picks].any() or np.unique(picks).size != n:  # pragma: no cover - internal invariant
        raise AssertionError("gofer_pattern: a phase picked a pixel twice")
    return picks


def gofer_pattern(rgb: np.ndarray, depth: np.ndarray, budget: int, ensemble: Sequence[Predictor], K: int = 4,
                  depth_threshold: float = 100.0, selection: str = "greedy", rng=None,
                  allowed: np.ndarray | None = None, nms_radius: int = 0, return_phases: bool = False):
    """The adaptive pattern of Gofer et al. 2021 for one frame (closed loop, K phases).

    Phase k (1..K) runs every ensemble member on the RGB image and the sparse depth measured in
    phases 1..k-1 (an empty input in phase 1), takes the per-pixel variance of the predictions,
    zeroes it where a sample already is (and outside ``allowed``) and adds the next
    :func:`phase_budgets` ``[k-1]`` samples where the variance is high. The new samples are then
    measured: ``sparse = sparse_from_mask(depth, mask, DT)`` - the only place ``depth`` is read,
    so the pattern depends on the ground truth at the sampled pixels only. Where the frame has
    no valid depth is not known to the method (such samples return 0, like samples beyond DT).

    Parameters
    ----------
    rgb : ndarray (H, W, 3) uint8
    depth : ndarray (H, W) float
        Ground truth in metres (0/NaN = none), read only at sampled pixels.
    budget : int
        B, exactly this many samples in the result (1 <= B <= allowed pixels).
    ensemble : sequence of Predictor
        The M members (e.g. :func:`load_ensemble`); any :class:`Predictor` works. At least 2
        members give a meaningful variance (with 1 the variance is 0 everywhere and the
        selection is by flat index / uniform).
    K : int
        Number of phases.
    depth_threshold : float
        DT: samples beyond it return nothing.
    selection : {"greedy", "proportional"}
        ``greedy``: the highest-variance pixels (lowest flat index on ties), optionally spaced by
        ``nms_radius``. ``proportional``: drawn without replacement with probability
        proportional to the variance (needs ``rng``).
    rng : numpy Generator or int, optional
        For ``proportional`` (required there); unused by ``greedy``.
    allowed : ndarray (H, W) bool, optional
        Sample only here.
    nms_radius : int
        Greedy only: a pick suppresses all pixels within this Euclidean distance in px (also
        around the samples of earlier phases), so picks are more than ``nms_radius`` apart; if
        that leaves too few pixels, the best suppressed ones fill the phase. 0: no suppression.
    return_phases : bool
        Also return the phase of every sample.

    Returns
    -------
    mask : ndarray (H, W) bool with exactly ``budget`` True
    phases : ndarray (H, W) uint8, only if ``return_phases``
        0 where not sampled, k (1..K) where sampled in phase k.
    """
    rgb, depth = _check_frame(rgb, depth)
    shape = depth.shape
    ensemble = list(ensemble)
    if not ensemble:
        raise ConfigError("the ensemble needs at least one predictor")
    if selection not in SELECTIONS:
        raise ConfigError(f"selection must be one of {', '.join(SELECTIONS)}, got {selection!r}")
    nms_radius = _check_int(nms_radius, "nms_radius", 0)
    allowed, budget = _check_allowed(allowed, budget, shape)
    budgets = phase_budgets(budget, K)
    if selection == "proportional":
        rng = as_generator(rng)
    dt = float(depth_threshold)
    rgb = np.array(rgb, dtype=np.uint8, order="C")

    mask = np.zeros(shape, dtype=bool)
    phase_map = np.zeros(shape, dtype=np.uint8)
    sparse = np.zeros(shape, dtype=np.float32)  # phase 1: RGB only
    for k, n in enumerate(budgets, start=1):
        if n == 0:
            continue
        picks = _phase_picks(rgb, sparse, ensemble, mask, allowed, n, selection, nms_radius, rng)
        mask.ravel()[picks] = True
        phase_map.ravel()[picks] = k
        sparse = sparse_from_mask(depth, mask, dt)  # measure: ground truth at the samples only
    if int(mask.sum()) != budget:  # pragma: no cover - internal invariant
        raise AssertionError(f"gofer_pattern: {int(mask.sum())} samples instead of {budget}")
    return (mask, phase_map) if return_phases else mask


def gofer_patterns(frames, budget: int, ensemble: Sequence[Predictor], K: int = 4, depth_threshold: float = 100.0,
                   selection: str = "greedy", seed: int = 0, nms_radius: int = 0) -> Iterator[tuple[str, np.ndarray]]:
    """``(name, mask)`` for each frame; ``proportional`` draws with ``derive_rng(seed, "gofer-pattern", name)``."""
    for f in frames:
        rng = derive_rng(seed, "gofer-pattern", f.name) if selection == "proportional" else None
        yield f.name, gofer_pattern(f.rgb, f.depth, budget, ensemble, K=K, depth_threshold=depth_threshold,
                                    selection=selection, rng=rng, nms_radius=nms_radius)


class _Subset(Sequence):
    """Frames ``start::step`` of a sequence, read lazily (keeps ``names`` when the parent has them)."""

    def __init__(self, frames, start: int, step: int):
        self._frames, self._idx = frames, list(range(start, len(frames), step))

    def __len__(self):
        return len(self._idx)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self._frames[j] for j in self._idx[i]]
        return self._frames[self._idx[i]]

    @property
    def names(self) -> list[str]:
        parent = getattr(self._frames, "names", None)
        if parent is None:
            return [self._frames[j].name for j in self._idx]
        return [parent[j] for j in self._idx]


def member_seed(seed: int, m: int) -> int:
    """The training seed of ensemble member ``m`` (different inits and data streams per member)."""
    return derive_seed(seed, "gofer-member", m) % (2 ** 31)


def train_gofer_ensemble(model_name: str, model_kwargs: dict, train_frames, val_frames, budget: int, K: int, M: int,
                         metric: str, depth_threshold: float, cfg, out_dir) -> list[Path]:
    """Train the M ensemble members of Gofer et al. 2021; returns their best checkpoints.

    Member m (0..M-1) trains on ``train_frames[m::M]`` (disjoint subsets of the training
    split) with :func:`qguide.training.train_recon` in ``out_dir/member_{m}`` (resumable, as
    usual), seed :func:`member_seed` ``(cfg.seed, m)``, and ``pattern="random_phases"``: each
    frame gets, per epoch, a uniform random pattern of a size drawn from the phase counts
    ``{0, B/K, ..., (K-1)B/K}``, the input densities it meets in :func:`gofer_pattern`.
    Validation (best checkpoint, early stopping) is on all ``val_frames`` with the same kind of
    patterns. ``out_dir/ensemble.json`` lists the members.

    Parameters
    ----------
    model_name, model_kwargs :
        As for :func:`qguide.training.train_recon` (``fusionnet`` / ``unet``).
    budget, K, M : int
        B, phases, members (``len(train_frames) >= M``).
    metric, depth_threshold :
        The error measure M of the loss / validation, and DT.
    cfg : TrainConfig
    out_dir : path
    """
    from qguide.training import train_recon

    budget = _check_int(budget, "budget", 1)
    K = _check_int(K, "K", 1)
    M = _check_int(M, "M", 1)
    if len(train_frames) < M:
        raise DataError(f"{M} ensemble members need at least {M} training frames, got {len(train_frames)}")
    out_dir = Path(out_dir)
    paths = []
    for m in range(M):
        cfg_m = dataclasses.replace(cfg, seed=member_seed(cfg.seed, m))
        paths.append(Path(train_recon(model_name, model_kwargs, _Subset(train_frames, m, M), val_frames,
                                      "random_phases", budget, metric, depth_threshold, cfg_m, out_dir / f"member_{m}",
                                      phases=K)))
    write_json_atomic(out_dir / "ensemble.json", {"method": "gofer2021", "model_name": str(model_name).lower(),
                                                  "budget": budget, "K": K, "M": M, "metric": str(metric),
                                                  "depth_threshold": float(depth_threshold),
                                                  "members": [str(p.relative_to(out_dir)) for p in paths]})
    return paths


def load_ensemble(paths, device="auto", batch_size: int = 8) -> list[Predictor]:
    """The ensemble members as :class:`~qguide.predictors.learned.NetworkPredictor` from their checkpoints.

    ``paths`` is a sequence of checkpoint paths (as returned by :func:`train_gofer_ensemble`)
    or the ensemble folder itself (its ``ensemble.json`` names the members).
    """
    from qguide.core.atomic import read_json
    from qguide.predictors.learned import load_network_predictor

    if isinstance(paths, (str, Path)):
        root = Path(paths)
        manifest = root / "ensemble.json"
        if not manifest.is_file():
            raise DataError(f"{root}: no ensemble.json (pass the member checkpoints instead)")
        paths = [root / p for p in read_json(manifest)["members"]]
    paths = list(paths)
    if not paths:
        raise ConfigError("the ensemble needs at least one checkpoint")
    return [load_network_predictor(p, device=device, batch_size=batch_size) for p in paths]


__all__ = ["SELECTIONS", "ensemble_variance", "gofer_pattern", "gofer_patterns", "load_ensemble", "member_seed",
           "phase_budgets", "train_gofer_ensemble"]
