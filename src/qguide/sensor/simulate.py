"""Closed-loop simulation of an adaptive depth sensor, and the Q-hat resolution check.

:func:`simulate` plays the online loop on frames with ground truth: RGB -> pattern (the
:class:`~qguide.sensor.sampler.Sampler`) -> the "sensor" returns the ground-truth depth at exactly
those pixels (nothing beyond DT, nothing where the ground truth has no value) -> completion ->
error against the ground truth, with the time each frame took.

:func:`compare_results` sets two such runs side by side (the same frames, two pattern kinds): how
much one kind's mean error differs from the other's and on how many frames it is lower, which is
how a user checks whether a model's importance patterns beat the grid on a scene of their own
before trusting it there (``qguide simulate --against grid``).

:func:`compare_qhat_scales` checks, on a finished run folder, what predicting Q-hat at a
reduced resolution (``qhat_scale < 1``) costs: the importance patterns and the reconstruction
error over the run's test frames against the full-resolution ones and against Table 1's 95%
interval of the importance row.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from qguide.core.errors import ConfigError, DataError
from qguide.data.frame import valid_mask
from qguide.patterns.kinds import get_kind
from qguide.sensor.patterncheck import as_pattern_check

__all__ = ["SimulationResult", "compare_qhat_scales", "compare_results", "frames_line", "simulate"]


def __getattr__(name):
    if name == "METRICS":  # the old constant: now the registry's Table 1 columns
        import warnings

        from qguide.metrics import table_metrics

        warnings.warn("qguide.sensor.simulate.METRICS is deprecated; use qguide.metrics.table_metrics()",
                      DeprecationWarning, stacklevel=2)
        return table_metrics()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass
class SimulationResult:
    """Per-frame rows and their summary.

    Attributes
    ----------
    rows : list of dict
        ``frame``, ``samples``, ``returns`` (samples with a return), ``completion`` (what
        completed the frame: ``network``, ``linear`` or ``blend``, :attr:`Sampler.last_choice`),
        ``network_weight`` (the network's weight in it, :attr:`Sampler.last_weight`), ``network``
        (which network: ``native``, a kind's, or empty for none, :attr:`Sampler.last_network`), one entry
        per metric, ``pattern_ms``, ``complete_ms``, ``fps``, ``checked`` (whether the self-check
        ran on the frame).
    summary : dict
        ``frames``, ``metrics`` (their names), the mean of each metric, mean ``pattern_ms`` / ``complete_ms``, ``fps``
        (frames over the total time), ``kind``, ``budget``, ``completions`` (frames per
        completion used), ``network_weight`` (its mean over the frames), ``checked`` (frames the
        self-check ran on).
    """

    rows: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)

    def to_csv(self, path) -> None:
        """Write the rows as CSV, atomically."""
        from qguide.core.atomic import write_rows_atomic

        write_rows_atomic(path, self.rows)

    def describe(self) -> str:
        """One line: the mean errors, latencies and frame rate."""
        s = self.summary
        from qguide.metrics import metric_or_default, table_metrics

        errs = "  ".join(f"{metric_or_default(m).header} {metric_or_default(m).format(s[m])}"
                         for m in s.get("metrics", table_metrics()) if m in s)
        return (f"{errs}   pattern {s['pattern_ms']:.1f} ms  completion {s['complete_ms']:.1f} ms  "
                f"{s['fps']:.1f} frames/s")

    def describe_completions(self) -> str:
        """One line: how many frames each completion (network, linear interpolation, a blend of
        both) completed, and the network's mean weight where a frame was blended."""
        s = self.summary
        parts = [f"{c} on {k} of {s['frames']} frames" for c, k in s.get("completions", {}).items()]
        line = "completed by " + ", ".join(parts)
        if "blend" in s.get("completions", {}) and "network_weight" in s:
            line += f" (the network's mean weight {s['network_weight']:.2f})"
        if s.get("native"):
            line += f"; the network was the model's native-resolution one on {s['native']} of {s['frames']} frames"
        return line


def compare_results(a: SimulationResult, b: SimulationResult, metric: str = "rmse") -> dict:
    """``a`` against ``b``, simulated on the same frames: relative difference of the mean error and wins.

    Parameters
    ----------
    a, b : SimulationResult
        Two :func:`simulate` results over the same frames (in any order).
    metric : str
        A metric both results hold.

    Returns
    -------
    dict
        ``metric``, ``a`` and ``b`` (the kinds), ``mean_a``, ``mean_b``, ``relative`` (``mean_a /
        mean_b - 1``: negative when ``a`` is better), ``wins`` (share of frames where ``a``'s error
        is lower), ``ties`` (share of frames where the two errors are equal, as when two kinds give
        the same pattern), ``frames``.

    Raises
    ------
    ConfigError
        The results cover different frames (two simulations of the same frames may each skip
        some: then the frames both used are compared, ``frames``), or do not hold ``metric``.
    """
    fa = {r["frame"]: r for r in a.rows}
    fb = {r["frame"]: r for r in b.rows}
    given = a.summary.get("frames_given"), b.summary.get("frames_given")
    if set(fa) != set(fb) and (given[0] is None or given[0] != given[1]):  # not two runs over one set, some skipped
        raise ConfigError("compare_results: the two simulations cover different frames")
    common = set(fa) & set(fb)
    if not common:
        raise ConfigError("compare_results: the two simulations share no frame")
    fa = {n: fa[n] for n in common}
    if metric not in a.summary or metric not in b.summary:
        raise ConfigError(f"compare_results: metric {metric!r} is not in both results")
    ea = np.array([fa[n][metric] for n in sorted(fa)], dtype=np.float64)
    eb = np.array([fb[n][metric] for n in sorted(fa)], dtype=np.float64)
    ok = np.isfinite(ea) & np.isfinite(eb)
    if not ok.any():
        raise ConfigError(f"compare_results: no frame has a finite {metric} in both simulations")
    mean_a, mean_b = float(ea[ok].mean()), float(eb[ok].mean())
    return {"metric": metric, "a": a.summary.get("kind"), "b": b.summary.get("kind"), "mean_a": mean_a,
            "mean_b": mean_b, "relative": mean_a / mean_b - 1.0 if mean_b > 0 else float("nan"),
            "wins": float((ea[ok] < eb[ok]).mean()), "ties": float((ea[ok] == eb[ok]).mean()),
            "frames": int(ok.sum())}


def simulate(sampler, frames: Sequence, budget, kind: str = "importance", depth_threshold: float | None = None,
             metrics: Sequence[str] | None = None, progress: bool = False, seed: int = 0, check="frame",
             previous: bool = False, pattern_check="auto", **pattern_options) -> SimulationResult:
    """Run RGB -> pattern -> sensor -> completion -> error on every frame.

    Parameters
    ----------
    sampler : Sampler
    frames : sequence of Frame
        Frames with ground truth (``rgb``, ``depth`` in metres, ``name``), e.g. a
        :class:`~qguide.data.FrameDataset`.
    budget : int or float
        Samples per frame: a count or a fraction of the frame.
    kind : str
        Pattern kind (:meth:`Sampler.pattern`); completed by the network trained on it.
    depth_threshold : float, optional
        DT in metres: the sensor returns nothing beyond it, and errors are measured up to it
        (default the model's DT; no limit when it has none).
    metrics : sequence of str, optional
        Registered metrics to report (default every Table 1 column,
        :func:`qguide.metrics.table_metrics`: a metric registered by the user gets a column of
        the rows and of :meth:`SimulationResult.to_csv`).
    progress : bool
        Show a progress bar.
    seed : int
        Seed of random patterns (one generator over all frames).
    check : str or SequenceCheck
        With ``completion="auto"``: ``"frame"`` (default) checks every frame on its own samples;
        ``"sequence"`` takes the frames as a sequence in their order and checks some of them,
        as :meth:`Sampler.stream` does (:class:`~qguide.sensor.selfcheck.SequenceCheck`): what a
        streaming sensor gets; ``"background"``: the stream's background check (each check's result
        used from ten frames on), replayed here without a thread. Each row says whether its frame
        was ``checked``.
    previous : bool
        For a two-pass kind, with the frames as a sequence: the second pass of each frame also
        uses the depth completed for the frame before it (:meth:`Sampler.pattern`'s ``previous``).
    pattern_check : None, str or PatternCheck
        The frames as a sequence: ``"sequence"`` (a :class:`~qguide.sensor.patterncheck.PatternCheck`) grows
        the grid share of the next frames where Q-hat disagrees with the samples (rows get ``grid_share``,
        ``qhat_agreement``); ``"auto"`` (default): that for kinds Q-hat places; None / ``"off"``: never.
    **pattern_options
        Sensor constraints for :meth:`Sampler.pattern` (``max_per_row=...``).

    Returns
    -------
    SimulationResult

    Raises
    ------
    ConfigError
        No frames, an unknown metric, or any error of the sampler.
    DataError
        No frame is usable: frames without ground truth within DT, and frames where no sample
        returned a depth, are skipped and counted in ``summary["skipped"]`` (reason -> count;
        ``summary["frames"]`` is the frames used, ``frames_given`` all of them).
    """
    from tqdm.auto import tqdm

    metrics = _checked_metrics(metrics)
    if len(frames) == 0:
        raise ConfigError("simulate: no frames")
    dt = sampler.spec.depth_threshold if depth_threshold is None else float(depth_threshold)
    dt = float("inf") if dt is None else float(dt)
    rng = np.random.default_rng(seed)
    if previous and not get_kind(kind).two_pass:
        raise ConfigError(f"simulate: previous= is for two-pass kinds (twopass_rule), not {kind!r}")
    loop = _Sequence.of(sampler, check, bool(previous), as_pattern_check(pattern_check, kind, "simulate"))
    rows, skipped, total = [], {}, 0.0
    for i in tqdm(range(len(frames)), desc="simulate", disable=not progress, leave=False):
        loop.index = len(rows)
        done = _simulate_frame(sampler, frames[i], budget, kind, dt, metrics, rng, skipped, pattern_options, loop)
        if done is None:
            continue
        row, elapsed = done
        total += elapsed
        rows.append(row)
    if not rows:
        raise DataError(f"simulate: none of the {len(frames)} frames is usable ({_why(skipped)}); nothing to average")
    return SimulationResult(rows, _simulation_summary(rows, len(frames), skipped, kind, metrics, dt, total))


@dataclass
class _Sequence:
    """What a frame of :func:`simulate` takes from the frames before it: the running self-check
    (a SequenceCheck, or None for a check of every frame), the frame's position among the frames
    used, and with ``chain`` the last frame's completed depth for a two-pass kind's ``previous``."""

    check: object = None
    chain: bool = False
    index: int = 0
    previous: np.ndarray | None = None
    pattern: object = None
    background: object = None  # BackgroundChecks (computed at once) of a check with lag >= 1

    @classmethod
    def of(cls, sampler, check, chain: bool, pattern) -> "_Sequence":
        """The loop's state before the first frame, ``check`` as :meth:`Sampler.stream` takes it."""
        from qguide.sensor.online import BackgroundChecks
        from qguide.sensor.sampler import _sequence_check

        seq = _sequence_check(check, sampler.check_margin, sampler.check_weights)
        lagged = seq is not None and seq.lag > 0
        return cls(check=seq, chain=chain, pattern=pattern, background=BackgroundChecks(threaded=False) if lagged else None)


def _simulate_frame(sampler, f, budget, kind: str, dt: float, metrics: tuple[str, ...], rng, skipped: dict[str, int],
                    pattern_options: dict, loop: _Sequence) -> tuple[dict, float] | None:
    """One frame of the loop: its row and its time without sensing, or None (counted in ``skipped``);
    ``loop`` is updated with the frame's completion."""
    from qguide.metrics import evaluate
    from qguide.sensor.online import complete_in_sequence

    if not valid_mask(f.depth, dt).any():
        _skip(skipped, f"no ground truth within DT {dt:g} m")
        return None
    t0 = time.perf_counter()
    if get_kind(kind).two_pass:  # both passes: the first pass is measured before the rest is placed
        first = sampler.sense(f.depth, sampler.first_pass(f.rgb, budget, kind), dt)
        mask = sampler.pattern(f.rgb, budget, kind, first=first, previous=loop.previous, **pattern_options)
    else:
        share, base = (loop.pattern.shares_for(sampler, loop.index, f.depth.shape, budget, kind)
                       if loop.pattern is not None else (None, None))
        mask = sampler.pattern(f.rgb, budget, kind, rng=rng, grid_fraction=share, **_valid_option(kind, f, dt),
                               **pattern_options)
    t1 = time.perf_counter()
    sparse = sampler.sense(f.depth, mask, dt)
    t2 = time.perf_counter()
    if not (sparse > 0).any():
        _skip(skipped, "no sample returned a depth")
        return None
    y, checked = complete_in_sequence(sampler, f.rgb, sparse, kind, loop.index, loop.check, budget=int(mask.sum()),
                                      background=loop.background)
    if loop.chain:
        loop.previous = y
    extra = {}
    if loop.pattern is not None:
        agreement = loop.pattern.measure(sampler, f.rgb, mask, sparse, share) if share == base else float("nan")
        extra = {"grid_share": share, "qhat_agreement": agreement}
    t3 = time.perf_counter()
    row = {"frame": f.name, "samples": int(mask.sum()), "returns": int((sparse > 0).sum()),
           "completion": sampler.last_choice[0], "network_weight": sampler.last_weight[0],
           "network": sampler.last_network[0] or "", **extra}
    for m in metrics:
        row[m] = float(evaluate(m, f.depth, y, dt))
    row.update(pattern_ms=(t1 - t0) * 1e3, complete_ms=(t3 - t2) * 1e3, fps=1.0 / max(t3 - t0 - (t2 - t1), 1e-9),
               checked=bool(checked))
    return row, t3 - t0 - (t2 - t1)


def _simulation_summary(rows: list[dict], given: int, skipped: dict[str, int], kind: str, metrics: tuple[str, ...],
                        dt: float, total: float) -> dict:
    """The summary of :func:`simulate`: frame counts, the mean of each metric and the timings."""
    summary = {"frames": len(rows), "frames_given": given, "skipped": skipped, "kind": kind,
               "metrics": list(metrics),
               "budget": rows[0]["samples"], "depth_threshold": dt,
               "completions": {c: sum(r["completion"] == c for r in rows) for c in sorted({r["completion"] for r in rows})},
               "network_weight": float(np.mean([r["network_weight"] for r in rows])),
               "native": sum(r.get("network") == "native" for r in rows),
               "checked": sum(bool(r.get("checked")) for r in rows)}
    if "grid_share" in rows[0]:  # the pattern check: how much of the sequence kept the model's share
        shares = np.array([r["grid_share"] for r in rows], dtype=np.float64)
        summary["pattern_check"] = {"at_model_share": int((shares == shares.min()).sum()),
                                    "mean_grid_share": float(shares.mean()),
                                    "agreement": float(np.nanmean([r["qhat_agreement"] for r in rows]))
                                    if np.isfinite([r["qhat_agreement"] for r in rows]).any() else float("nan")}
    for m in metrics:
        summary[m] = float(np.nanmean([r[m] for r in rows]))
    summary["pattern_ms"] = float(np.mean([r["pattern_ms"] for r in rows]))
    summary["complete_ms"] = float(np.mean([r["complete_ms"] for r in rows]))
    summary["fps"] = len(rows) / max(total, 1e-9)
    return summary


def _checked_metrics(metrics: Sequence[str] | None) -> tuple[str, ...]:
    """The metrics to report: every Table 1 column by default; an unknown name raises ConfigError."""
    from qguide.metrics import get_metric, table_metrics

    names = table_metrics() if metrics is None else tuple(metrics)
    for m in names:
        get_metric(m)
    return names


def _valid_option(kind: str, frame, dt: float) -> dict:
    """``valid=`` for kinds that sample only where the sensor returns (``random_valid``): the
    pixels with ground truth within DT, which the simulated sensor knows."""
    return {"valid": valid_mask(frame.depth, dt)} if get_kind(kind).region == "valid" else {}


def _skip(skipped: dict[str, int], why: str) -> None:
    skipped[why] = skipped.get(why, 0) + 1


def _why(skipped: dict[str, int]) -> str:
    return ", ".join(f"{n}: {why}" for why, n in skipped.items())


def frames_line(summary: dict) -> str:
    """``"8 of 10 frames (2 skipped: no ground truth within DT 4 m)"`` (``"10 frames"`` when none was
    skipped) of a :func:`simulate` summary."""
    sk = summary.get("skipped") or {}
    n, given = summary["frames"], summary.get("frames_given", summary["frames"])
    why = next(iter(sk)) if len(sk) == 1 else _why(sk)
    return f"{n} of {given} frames ({sum(sk.values())} skipped: {why})" if sk else f"{n} frames"


def compare_qhat_scales(rundir, scales: Sequence[float] = (1.0, 0.5), split: str = "test", backend: str = "torch",
                        progress: bool = False) -> dict:
    """Importance patterns and errors from Q-hat predicted at reduced resolutions, on a finished run.

    For every ``qhat_scale`` the run's own Sampler (:meth:`Sampler.from_run`) builds the
    importance pattern of every frame of ``split`` at the run's budget, the sensor returns the
    ground truth there, the run's importance network completes it, and the run's metrics are
    averaged. At scale 1 the patterns are the run's stored ones and the mean of M is Table 1's.

    Parameters
    ----------
    rundir : path
        A finished (evaluated) run folder.
    scales : sequence of float
        ``qhat_scale`` values in (0, 1]; 1 is always included first.
    split : str
        The split to use (Table 1 is over ``test``).
    backend : str
        ``torch`` or ``onnxruntime``.

    Returns
    -------
    dict
        ``run``, ``split``, ``frames``, ``metric`` (M), ``metrics`` (every metric of the rows:
        the Table 1 columns and M), ``table1_mean`` and ``table1_ci95`` (of
        the importance row), and ``rows``: per scale ``qhat_scale``, the mean of each metric,
        ``overlap`` (mean share of samples shared with the run's stored pattern),
        ``distance_px`` (mean distance of a sample to the nearest sample of the stored pattern),
        ``identical`` (frames whose pattern equals the stored one), ``rgb2q_ms`` (mean time of
        RGB2Q and resampling per frame), ``inside`` (the mean of M lies in Table 1's interval).
    """
    from qguide.core.atomic import read_json
    from qguide.core.config import load_config
    from qguide.metrics import table_metrics
    from qguide.pipeline.layout import RunLayout
    from qguide.pipeline.run import Run
    from qguide.sensor.sampler import Sampler, _check_qhat_scale

    rundir = Path(rundir)
    lay = RunLayout(rundir)
    sampler = Sampler.from_run(rundir, backend=backend, verbose=False, completion="network")  # Table 1's networks
    metric = sampler.spec.metric or "rmse"
    frames = Run(rundir, load_config(lay.config_file), progress=False, log=lambda _m: None).split(split)
    budget = sampler.spec.train_budget
    stored = lay.patterns("importance")
    table = read_json(lay.table1_json) if lay.table1_json.is_file() else {}
    mean = table.get("patterns", {}).get("importance", {}).get(metric)
    ci = table.get("ci95", {}).get("importance", {}).get(metric)
    todo = [1.0] + [_check_qhat_scale(s) for s in scales if float(s) != 1.0]
    names = tuple(dict.fromkeys([*table_metrics(), metric]))
    rows = []
    for s in todo:
        sampler.qhat_scale = s
        row = _qhat_scale_row(sampler, s, frames, split, stored, names, progress)
        row["inside"] = bool(ci is not None and ci[0] - 1e-9 <= row[metric] <= ci[1] + 1e-9)
        rows.append(row)
    h, w = frames[0].shape
    return {"run": str(rundir), "split": split, "frames": len(frames), "budget": budget, "metric": metric,
            "metrics": list(names),
            "spacing_px": float(np.sqrt(h * w / budget)),
            "table1_mean": mean, "table1_ci95": ci, "rows": rows}


def _qhat_scale_row(sampler, s: float, frames, split: str, stored, names: tuple[str, ...], progress: bool) -> dict:
    """One row of :func:`compare_qhat_scales`: every frame at ``qhat_scale`` s, against the stored patterns."""
    from scipy.ndimage import distance_transform_edt
    from tqdm.auto import tqdm

    from qguide.metrics import evaluate

    budget, dt = sampler.spec.train_budget, sampler.spec.depth_threshold
    vals = {m: [] for m in names}
    overlap, near, same, t_q = [], [], 0, []
    for i in tqdm(range(len(frames)), desc=f"qhat_scale {s:g}", disable=not progress, leave=False):
        f = frames[i]
        mask = sampler.pattern(f.rgb, budget)
        t_q.append(sampler.timings["rgb2q"] + sampler.timings["upsample"])
        if stored.has(split, f.name):
            ref = stored.load_mask(split, f.name, f.shape)
            overlap.append(float((mask & ref).sum()) / budget)
            near.append(float(distance_transform_edt(~ref)[mask].mean()))
            same += bool(np.array_equal(mask, ref))
        y = sampler.complete(f.rgb, sampler.sense(f.depth, mask, dt), "importance")
        for m in names:
            vals[m].append(float(evaluate(m, f.depth, y, dt)))
    return {"qhat_scale": s, **{m: float(np.nanmean(v)) for m, v in vals.items()},
            "overlap": float(np.mean(overlap)) if overlap else float("nan"),
            "distance_px": float(np.mean(near)) if near else float("nan"), "identical": same,
            "rgb2q_ms": float(np.mean(t_q)) * 1e3}
