"""Stages ``patterns_fixed``, ``sigma`` and ``patterns_importance`` (paper Step 4).

* ``patterns_fixed``: every kind of :mod:`qguide.patterns.kinds` built from the frame alone
  (grid, superpixels, ...), stored per frame;
* ``sigma``: sigma (and the optional pre-blur) of Gaussian sampling per importance kind, chosen
  on the validation split by the metric M with DepthReconRand (:func:`choose_sampling`);
* ``patterns_importance``: Gaussian sampling with a coarse grid (Eqs. 6-7) of each importance
  kind's map (Q-hat for ``importance``, the true Q for ``oracle``).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from qguide.core.atomic import write_json_atomic
from qguide.data.datasets import SPLITS, load_reference_split
from qguide.patterns.kinds import PatternInputs, build_pattern, get_kind, kind_names, map_kind, rule_kind
from qguide.core.seeding import derive_rng
from qguide.core.store import FrameStore, PatternStore
from qguide.patterns.twopass import MAP_CHECK_LEVEL, learned_map_check


@dataclass(frozen=True)
class FixedJob:
    """One frame's fixed patterns (picklable for worker processes)."""

    root: str
    split: str
    name: str
    depth_scale: float
    budget: int
    kinds: tuple[str, ...]
    params: tuple[tuple[str, float], ...]
    out_root: str
    seed: int


def fixed_job(job: FixedJob) -> str:
    """Build and store every fixed kind of one frame (skipping those already stored)."""
    stores = {k: PatternStore(Path(job.out_root) / k) for k in job.kinds}
    todo = [k for k in job.kinds if not stores[k].has(job.split, job.name)]
    if not todo:
        return job.name
    ds = load_reference_split(job.root, job.split, depth_scale=job.depth_scale)
    f = ds[ds.names.index(job.name)]
    params = dict(job.params)
    for k in todo:
        inputs = PatternInputs(f.shape, rgb=f.rgb, rng=derive_rng(job.seed, "pattern", k, f.name))
        stores[k].save_mask(job.split, job.name, build_pattern(k, inputs, job.budget, params))
    return job.name


def stage_patterns_fixed(ctx) -> dict:
    from qguide.core import distributed as qdist
    from qguide.core.parallel import map_frames

    c = ctx.cfg
    kinds = tuple(kind_names("fixed"))
    from qguide.patterns.superpixel import SLIC_COMPACTNESS

    params = (("compactness", SLIC_COMPACTNESS),)
    run = ctx.run
    jobs = [FixedJob(str(run.data_root()), sp, name, run.depth_scale(), ctx.budget(), kinds, params,
                     str(ctx.out), ctx.seed)
            for sp in SPLITS for name in ctx.split(sp).names]
    t = time.time()
    dist = qdist.get_context()  # frame k to rank k % W (a job skips patterns already written)
    map_frames(fixed_job, qdist.shard(jobs, dist), workers=qdist.workers_per_rank(c.run.workers, dist),
               desc="+".join(kinds), progress=ctx.progress)
    qdist.barrier()
    return {"frames": len(jobs), "kinds": list(kinds), "seconds": time.time() - t}


def sigma_candidates(sigma_grid: Sequence[float], shape: tuple[int, int], budget: int) -> list[float]:
    """Sigmas tried by ``sigma = "auto"``: ``sigma_grid`` (``sampling.search.sigma``), or
    fractions of the mean sample spacing ``sqrt(H*W/B)`` (0.1 to 0.7 of it, at least 0.5 px)."""
    if sigma_grid:
        return [float(s) for s in sigma_grid]
    spacing = math.sqrt(shape[0] * shape[1] / budget)
    return sorted({round(max(0.5, f * spacing), 2) for f in (0.1, 0.2, 0.3, 0.4, 0.55, 0.7)})


def grid_fraction_candidates(grid: Sequence[float]) -> list[float]:
    """Grid shares tried by ``grid_fraction = "auto"``: ``grid`` sorted, duplicates removed (the
    paper's fixed share is 0.05)."""
    from qguide.patterns._checks import check_grid_fraction

    out = sorted({check_grid_fraction(float(a)) for a in grid})
    if not out:
        from qguide.core.errors import ConfigError

        raise ConfigError("sampling.search.grid_fraction is empty: give the shares 'auto' chooses from")
    return out


def choose_sampling(frames: Sequence, maps: Mapping[str, Sequence[np.ndarray] | Callable], predict: Callable,
                    evaluate_metric: Callable, budget: int, sigmas: Sequence[float], blurs: Sequence[float],
                    grid_fraction: float | Sequence[float], border: int,
                    log: Callable[[str], None] = lambda _m: None, metric_name: str = "M",
                    kind_fractions: Mapping[str, Sequence[float]] | None = None) -> dict:
    """Sweep (blur, sigma, grid share) for each importance map and keep the triple with the lowest
    mean error.

    Parameters
    ----------
    frames : sequence of Frame
        Validation frames.
    maps : mapping kind -> list of maps, or kind -> callable
        One importance map per frame for each kind (``importance``: Q-hat, ``oracle``: true Q);
        for a two-pass kind, ``maps[kind](share)`` gives them (the map depends on the first
        pass, which is the grid share).
    predict : callable
        ``predict(frames, masks) -> dense depths``, one per frame (DepthReconRand on a batch).
    evaluate_metric : callable
        ``evaluate_metric(frame, y_hat) -> float`` (the metric M).
    budget : int
        B.
    sigmas, blurs : sequence of float
        Candidate sigmas of Eq. 6 and pre-blurs of the map.
    grid_fraction : float or sequence of float
        The coarse grid's share alpha of B (Step 4), or the candidate shares.
    kind_fractions : mapping kind -> sequence of float, optional
        Kinds that choose among shares of their own (two-pass kinds: the first pass's share);
        their rows go to ``"sweep_shares"`` and the lowest error wins.

    Returns
    -------
    dict
        ``{"sweep": [{"sigma", "smoothing", "grid_fraction", kind: mean error, ...}],
        kind: {"sigma", "smoothing", "grid_fraction"}}`` (and ``"sweep_shares"`` with
        ``kind_fractions``); a tie goes to the first triple in sweep order (share, then blur,
        then sigma, each in the order given).
    """
    fractions = [float(grid_fraction)] if np.isscalar(grid_fraction) else [float(a) for a in grid_fraction]
    own = {k: [float(a) for a in v] for k, v in (kind_fractions or {}).items() if k in maps}
    sweep_args = (frames, predict, evaluate_metric, budget, sigmas, blurs, border, log, metric_name)
    common = {k: v for k, v in maps.items() if k not in own}
    res: dict = {"sweep": _sweep(common, fractions, *sweep_args) if common else []}
    if own:
        res["sweep_shares"] = [row for k in own for row in _sweep({k: maps[k]}, own[k], *sweep_args)]
    for kind in maps:
        rows = [r for r in res["sweep"] + res.get("sweep_shares", []) if kind in r]
        best = min(rows, key=lambda r: r[kind])
        if kind not in own:
            first = min((r for r in rows if r["grid_fraction"] == fractions[0]), key=lambda r: r[kind])
            if not best[kind] < first[kind]:  # a tie (or an undefined error) keeps the first share
                best = first
        res[kind] = {"sigma": best["sigma"], "smoothing": best["smoothing"], "grid_fraction": best["grid_fraction"]}
    return res


def _sweep(maps, fractions, frames, predict, evaluate_metric, budget, sigmas, blurs, border, log, metric_name) -> list:
    """The rows of :func:`choose_sampling`'s sweep for ``maps`` over ``fractions`` x blurs x sigmas."""
    from qguide.patterns import importance_pattern

    rows = []
    for alpha in fractions:
        at = {k: (v(alpha) if callable(v) else v) for k, v in maps.items()}
        for blur in blurs:
            for s in sigmas:
                row = {"sigma": s, "smoothing": blur, "grid_fraction": alpha}
                for kind, qs in at.items():
                    masks = [importance_pattern(q, budget, s, smoothing=blur, grid_fraction=alpha, border=border)
                             for q in qs]
                    errs = [evaluate_metric(f, y) for f, y in zip(frames, predict(frames, masks))]
                    row[kind] = float(np.nanmean(errs))
                rows.append(row)
                log(f"  sigma {s:g}, blur {blur:g}, grid share {alpha:g}: {metric_name} "
                    + ", ".join(f"{k} {row[k]:.4f}" for k in at))
    return rows


def first_pass_map(kind: str, frame, budget: int, share: float, depth_threshold: float,
                   translator=None) -> np.ndarray:
    """A two-pass kind's map for one frame: its first pass (``floor(share * B)`` grid pixels)
    measured from the frame's depth (nothing beyond DT), then ``map_fn(rgb, returns)`` (with the
    loaded ``translator`` for a kind whose map is learned)."""
    from qguide.patterns.twopass import first_pass
    from qguide.qmaps import sparse_from_mask

    k = get_kind(kind)
    first = first_pass(frame.shape, budget, share)
    returns = sparse_from_mask(frame.depth, first, depth_threshold)
    return k.map_fn(frame.rgb, returns, translator) if k.learned_map else k.map_fn(frame.rgb, returns)


def importance_kinds(translator: str | None = None) -> list[str]:
    """The importance kinds whose map needs ``translator`` (None: those that need none, the
    kinds of the ``sigma`` and ``patterns_importance`` stages)."""
    return [k for k in kind_names("importance") if get_kind(k).translator == translator]


def translator_stages() -> list[str]:
    """The translators some importance kind's map needs (``rgbd2q``), in registration order."""
    return list(dict.fromkeys(get_kind(k).translator for k in kind_names("importance") if get_kind(k).learned_map))


def stage_sigma(ctx) -> dict:
    """Choose sigma (and the pre-blur) of Gaussian sampling on the validation split, for Q-hat
    (importance) and true Q (oracle) separately, by the mean metric M of DepthReconRand."""
    return _choose_sigma(ctx, importance_kinds(), ctx.layout.sigma_file)


def stage_sigma_learned(ctx, translator: str) -> dict:
    """Stage ``sigma_<translator>``: :func:`stage_sigma` for the kinds whose map needs the
    translator trained by stage ``translator`` (``twopass``: its sigma, blur and first-pass share),
    then the check of each learned map against its rule at the rule's chosen sampling (stage
    ``sigma``) on the same validation frames (:func:`~qguide.patterns.twopass.learned_map_check`):
    a kind whose learned map does not beat the rule keeps the rule's map and sampling
    (``"map": "rule"``), which ``patterns_<translator>`` and the Sampler then use."""
    from qguide.rgb2q.rgbd2q import load_rgbd2q

    model = load_rgbd2q(ctx.layout.stage_dir(translator) / "best.safetensors", device=ctx.cfg.run.device)
    return _choose_sigma(ctx, importance_kinds(translator), ctx.out / "sigma.json", model)


def _choose_sigma(ctx, kinds: list[str], out_file, translator=None) -> dict:
    """The body of the sigma stages: choose and write ``out_file`` for ``kinds``."""
    from qguide.metrics import evaluate as evaluate_metric
    from qguide.qmaps import sparse_from_mask

    c = ctx.cfg.sampling
    val = ctx.split("validation")
    budget = ctx.budget()
    sig_auto, sm_auto, gf_auto = c.sigma == "auto", c.smoothing == "auto", c.grid_fraction == "auto"
    search = c.search
    sigmas = sigma_candidates(search["sigma"], ctx.frame_shape(), budget) if sig_auto else [float(c.sigma)]
    blurs = [float(b) for b in search["smoothing"]] if sm_auto else [float(c.smoothing)]
    fractions = grid_fraction_candidates(search["grid_fraction"]) if gf_auto else [float(c.grid_fraction)]
    head = {"auto": sig_auto or sm_auto or gf_auto, "metric": c.metric, "kinds": kinds,
            "spacing": math.sqrt(np.prod(ctx.frame_shape()) / budget)}
    if len(sigmas) == 1 and len(blurs) == 1 and len(fractions) == 1:
        res = {**head, "sweep": [], **{k: {"sigma": sigmas[0], "smoothing": blurs[0],
                                           "grid_fraction": get_kind(k).shares[0] if get_kind(k).two_pass
                                           else fractions[0]} for k in kinds}}
        write_json_atomic(out_file, res)
        return {k: res[k] for k in kinds}
    pred = ctx.predictor_for("random")
    dt = ctx.dt
    frames = [val[i] for i in range(len(val))]
    maps = {k: (_two_pass_maps(k, frames, budget, dt, translator) if get_kind(k).two_pass
                else [_frame_map(ctx.layout, k, "validation", f) for f in frames]) for k in kinds}
    own = {k: get_kind(k).shares for k in kinds if get_kind(k).two_pass}

    def predict(fs, masks, chunk=16):  # batched, a few frames at a time (bounded host memory)
        out = []
        for i in range(0, len(fs), chunk):
            part = list(zip(fs[i:i + chunk], masks[i:i + chunk]))
            out.extend(pred.predict(np.stack([f.rgb for f, _ in part]),
                                    np.stack([sparse_from_mask(f.depth, m, dt) for f, m in part])))
        return out

    def error(f, y_hat):
        return evaluate_metric(c.metric, f.depth, y_hat, dt)

    res = {**head, **choose_sampling(frames, maps, predict, error, budget, sigmas, blurs, fractions, c.border,
                                     ctx.log, c.metric, kind_fractions=own)}
    for k in kinds:
        if get_kind(k).learned_map:
            _check_learned_map(ctx, res, k, frames, predict, error, budget, translator)
    from qguide.patterns import random_pattern

    rnd_masks = [random_pattern(f.shape, budget, derive_rng(ctx.seed, "sigma-random", f.name)) for f in frames]
    rnd = [error(f, y) for f, y in zip(frames, predict(frames, rnd_masks))]
    res["random"] = float(np.nanmean(rnd))
    write_json_atomic(out_file, res)
    return {k: res[k] for k in kinds}


def _check_learned_map(ctx, res: dict, kind: str, frames, predict, error, budget: int, translator) -> None:
    """Keep ``kind``'s learned map only where the validation frames show it beats its rule
    (:func:`learned_map_check`); else ``res[kind]`` becomes the rule's chosen sampling with
    ``"map": "rule"``. The check's figures go to ``res[kind + "_map_check"]``."""
    from qguide.patterns import importance_pattern

    rule = rule_kind(kind)
    border = int(ctx.cfg.sampling.border)

    def errors(k, p, tr):
        qs = [first_pass_map(k, f, budget, p["grid_fraction"], ctx.dt, tr) for f in frames]
        masks = [importance_pattern(q, budget, p["sigma"], smoothing=p["smoothing"], grid_fraction=p["grid_fraction"],
                                    border=border) for q in qs]
        return [error(f, y) for f, y in zip(frames, predict(frames, masks))]

    mine = dict(res[kind])
    theirs = {key: float(ctx.sampling_params(rule)[key]) for key in ("sigma", "smoothing", "grid_fraction")}
    check = learned_map_check(errors(kind, mine, translator), errors(rule, theirs, None),
                              derive_rng(ctx.seed, "learned-map-check", kind))
    check.update({"rule": rule, "learned_sampling": mine, "rule_sampling": theirs})
    res[f"{kind}_map_check"] = check
    if check["map"] == "rule":
        res[kind] = {**theirs, "map": "rule"}
    ctx.log(f"  {kind}: the learned map against {rule} on {check['frames']} validation frames: mean difference "
            f"{check['mean_difference']:+.4g} (upper {MAP_CHECK_LEVEL:.0%} bound {check['bound']:+.4g}), lower on "
            f"{check['learned_better']:.0%} of them: {'keeps the learned map' if check['map'] == 'learned' else 'keeps the rule'}")


def _two_pass_maps(kind: str, frames, budget: int, dt: float, translator=None) -> Callable:
    """``share -> [map per frame]`` of a two-pass kind (the first pass depends on the share)."""
    return lambda share: [first_pass_map(kind, f, budget, share, dt, translator) for f in frames]


def _frame_map(layout, kind: str, split: str, frame) -> np.ndarray:
    """The importance map a kind samples for one frame: a stored Q-hat / Q, or ``map_fn(rgb)``."""
    k = get_kind(kind)
    if k.map_source == "rgb":
        return k.map_fn(frame.rgb)
    return layout.importance_map(k.map_source).load(split, frame.name, frame.shape)


@dataclass(frozen=True)
class ImportanceJob:
    """One frame's importance patterns (Gaussian sampling of its maps)."""

    split: str
    name: str
    shape: tuple[int, int]
    budget: int
    kinds: tuple[str, ...]
    maps: tuple[tuple[str, str] | None, ...]  # (store root, array key) of each kind's map; None: from RGB
    params: tuple[tuple[str, float, float, float], ...]  # (kind, sigma, smoothing, grid share)
    border: int
    out_root: str
    data_root: str = ""
    depth_scale: float = 256.0
    depth_threshold: float = 0.0  # DT: what a two-pass kind's first pass returns
    translator: str = ""  # the checkpoint of the translator a learned map needs ("": none)
    device: str = "cpu"
    map_kinds: tuple[str, ...] = ()  # whose map each kind samples (a learned kind that kept its rule's); (): its own


@functools.lru_cache(maxsize=2)
def _translator(path: str, device: str):
    from qguide.rgb2q.rgbd2q import load_rgbd2q

    return load_rgbd2q(path, device=device)


def importance_job(job: ImportanceJob) -> str:
    """Gaussian sampling with a coarse grid (Eqs. 6-7) of one frame's map for each kind."""
    frame = None
    translator = _translator(job.translator, job.device) if job.translator else None
    for kind, source_kind, src, (_, sigma, smoothing, alpha) in zip(job.kinds, job.map_kinds or job.kinds, job.maps,
                                                                  job.params):
        out = PatternStore(Path(job.out_root) / kind)
        if out.has(job.split, job.name):
            continue
        if src is None:  # a map made from the frame (its RGB image, or a first pass of its depth)
            if frame is None:
                ds = load_reference_split(job.data_root, job.split, depth_scale=job.depth_scale)
                frame = ds[ds.names.index(job.name)]
            k = get_kind(source_kind)
            q = (first_pass_map(source_kind, frame, job.budget, alpha, job.depth_threshold,
                                translator if k.learned_map else None) if k.two_pass else k.map_fn(frame.rgb))
        else:
            q = FrameStore(src[0], src[1]).load(job.split, job.name, job.shape)
        params = {"sigma": sigma, "smoothing": smoothing, "grid_fraction": alpha, "border": job.border}
        out.save_mask(job.split, job.name, build_pattern(kind, PatternInputs(job.shape, qmap=q), job.budget, params))
    return job.name


def stage_patterns_importance(ctx) -> dict:
    return _importance_patterns(ctx, tuple(importance_kinds()))


def stage_patterns_learned(ctx, translator: str) -> dict:
    """Stage ``patterns_<translator>``: :func:`stage_patterns_importance` for the kinds whose
    map needs the translator trained by stage ``translator`` (``twopass``)."""
    ckpt = ctx.layout.stage_dir(translator) / "best.safetensors"
    return _importance_patterns(ctx, tuple(importance_kinds(translator)), str(ckpt))


def _importance_patterns(ctx, kinds: tuple[str, ...], translator: str = "") -> dict:
    from qguide.core import distributed as qdist
    from qguide.core.parallel import map_frames

    c = ctx.cfg.sampling
    chosen = {k: ctx.sampling_params(k) for k in kinds}
    stores = [None if get_kind(k).map_source in ("rgb", "first") else ctx.layout.importance_map(get_kind(k).map_source)
              for k in kinds]
    roots = tuple(None if st is None else (str(st.root), st.key) for st in stores)
    params = tuple((k, float(chosen[k]["sigma"]), float(chosen[k]["smoothing"]), float(chosen[k]["grid_fraction"]))
                   for k in kinds)
    shape = ctx.frame_shape()
    map_kinds = tuple(map_kind(k, chosen[k]) for k in kinds)
    jobs = [ImportanceJob(sp, name, shape, ctx.budget(), kinds, roots, params, int(c.border),
                          str(ctx.out), str(ctx.run.data_root()), ctx.run.depth_scale(), float(ctx.dt),
                          translator, str(ctx.cfg.run.device) if translator else "cpu", map_kinds)
            for sp in SPLITS for name in ctx.split(sp).names]
    t = time.time()
    # frame k to rank k % W (a job skips patterns already written); in-process on each rank
    map_frames(importance_job, qdist.shard(jobs), workers=1, desc="Gaussian sampling", progress=ctx.progress)
    qdist.barrier()
    return {"frames": len(jobs), "params": chosen, "seconds": time.time() - t}
