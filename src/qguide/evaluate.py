"""The paper's evaluation protocol (Sec. 5) and its tables.

Every test frame gets ``R`` random patterns (default 10) and one pattern of every other kind
(:mod:`qguide.patterns.kinds`: grid, SLIC superpixels, importance (Q-hat), oracle (true Q), ...),
each of exactly B samples, each fed to the network trained on that pattern type; samples beyond
DT return nothing. The functions here take frames, masks, predictors and per-frame rows; the
pipeline's ``evaluate`` stage (:mod:`qguide.pipeline.evaluation`) feeds them. As extra columns every
pattern is also fed to DepthReconRand, and random patterns restricted to the valid region are
reported as a stronger, honest baseline. Table 1 gives mean RMSE, REL and MAD per pattern over
test frames with bootstrap 95% confidence intervals, the relative change against random, and the
paired per-frame win rate of the importance pattern over every baseline.
"""

from __future__ import annotations

import csv
import io
import math
from typing import Sequence

import numpy as np

from qguide._io import write_text_atomic
from qguide.metrics import depth_metrics
from qguide.patterns.kinds import KINDS
from qguide.qmaps import sparse_from_mask

REPORT_METRICS = ("rmse", "rel", "mad", "irmse", "delta1")


def _rows() -> tuple[str, ...]:
    """Table order: the pattern-kind registry's order."""
    return tuple(KINDS)


def _ours() -> str:
    return next((k.name for k in KINDS.values() if k.ours), "importance")


def bootstrap_ci(values: Sequence[float], n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of the mean (resampling frames)."""
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return (float("nan"), float("nan"))
    if v.size == 1 or n_boot <= 0:
        return (float(v.mean()), float(v.mean()))
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, v.size, size=(n_boot, v.size))].mean(axis=1)
    a = (1 - level) / 2
    return (float(np.quantile(means, a)), float(np.quantile(means, 1 - a)))


def summarise(per_frame: list[dict], metrics=("rmse", "rel", "mad"), n_boot: int = 2000, seed: int = 0,
              rows: Sequence[str] | None = None, column: str = "own") -> dict:
    """Table 1 from per-frame rows ``{"frame", "pattern", "network", metric: value}``.

    Parameters
    ----------
    per_frame : list of dict
        Rows of :func:`evaluate_frame`.
    metrics : tuple of str
    n_boot : int
        Bootstrap resamples of the 95% confidence intervals (over frames).
    seed : int
        Seed of the bootstrap.
    rows : sequence of str, optional
        Pattern kinds in table order (default: the registry's order).
    column : str
        The network: ``own`` (the one trained on that pattern) or ``rand`` (DepthReconRand).

    Returns
    -------
    dict
        ``patterns``, ``ci95``, ``relative_to_random``, ``win_rate`` (of the method's own kind
        over every other, per frame, paired), ``frames``.
    """
    rows = _rows() if rows is None else tuple(rows)
    ours = _ours()
    out: dict = {"patterns": {}, "win_rate": {}, "relative_to_random": {}, "ci95": {}, "frames": 0}
    by = {}
    for r in per_frame:
        if r["network"] == column:
            by.setdefault(r["pattern"], {})[r["frame"]] = r
    frames = sorted(set().union(*[set(v) for v in by.values()])) if by else []
    out["frames"] = len(frames)
    for p in rows:
        if p not in by:
            continue
        vals = {m: [by[p][f][m] for f in frames if f in by[p]] for m in metrics}
        out["patterns"][p] = {m: float(np.nanmean(vals[m])) for m in metrics}
        out["ci95"][p] = {m: bootstrap_ci(vals[m], n_boot, seed) for m in metrics}
    if "random" in out["patterns"]:
        for p, v in out["patterns"].items():
            out["relative_to_random"][p] = {m: (v[m] / out["patterns"]["random"][m] - 1.0) for m in metrics}
    if ours in by:
        for p in rows:
            if p == ours or p not in by:
                continue
            common = [f for f in frames if f in by[p] and f in by[ours]]
            out["win_rate"][p] = {m: float(np.mean([by[ours][f][m] < by[p][f][m] for f in common]))
                                  for m in metrics} if common else {}
    return out


def table_markdown(table: dict, metrics=("rmse", "rel", "mad")) -> str:
    """Table 1 as Markdown: mean [95% CI] per metric, change vs random, win rate of importance,
    and (when the table has it) linear interpolation from the same samples beside the network.

    Rows follow the pattern-kind registry's order (random, grid, superpixels, ..., importance,
    oracle)."""
    m0 = metrics[0].upper()
    lin = table.get("linear_column", {}).get("patterns", {})
    head = "| pattern | " + " | ".join(f"{m.upper()} [95% CI]" for m in metrics) + f" | vs random ({m0}) | " \
        f"importance wins ({m0}) |" + (f" linear interp., same samples ({m0}) | network vs linear |" if lin else "")
    lines = [head, "|" + "---|" * (len(metrics) + 3 + (2 if lin else 0))]
    for p in ordered(table["patterns"]):
        v = table["patterns"][p]
        cells = []
        for m in metrics:
            lo, hi = table["ci95"][p][m]
            cells.append(f"{v[m]:.4f} [{lo:.4f}, {hi:.4f}]")
        rel = table["relative_to_random"].get(p, {}).get(metrics[0], float("nan"))
        wr = table["win_rate"].get(p, {}).get(metrics[0])
        line = f"| {KINDS[p].label if p in KINDS else p} | " + " | ".join(cells) + f" | {rel * 100:+.1f}% | " \
            + (f"{wr * 100:.0f}%" if wr is not None else "-") + " |"
        if lin:
            lv = lin.get(p, {}).get(metrics[0], float("nan"))
            line += f" {lv:.4f} | {(v[metrics[0]] / lv - 1) * 100:+.1f}% |"
        lines.append(line)
    return "\n".join(lines) + "\n"


def ordered(patterns) -> list[str]:
    """Kinds of ``patterns`` in table order (registered kinds first, in registry order)."""
    rows = _rows()
    return [p for p in rows if p in patterns] + [p for p in patterns if p not in rows]


def evaluate_frame(frame, preds: dict, patterns: dict, dt: float, rand_pred=None,
                   columns: dict | None = None) -> list[dict]:
    """Metrics of one frame for every pattern: ``patterns[kind]`` is a mask or a list of masks.

    Parameters
    ----------
    frame : Frame
    preds : dict
        ``preds[kind]``: the network trained on that pattern kind (column ``own``).
    patterns : dict
        ``patterns[kind]``: a mask, or a list of masks (drawn kinds such as random).
    dt : float
        DT in metres: samples beyond return nothing, pixels beyond are not scored.
    rand_pred : Predictor, optional
        DepthReconRand (column ``rand``: every pattern fed to the network trained on random
        patterns).
    columns : dict, optional
        More columns ``{name: predictor}`` fed every pattern (e.g. ``linear``: interpolation
        from the same samples, so a reader sees what the learning adds on every row).

    Returns
    -------
    list of dict
        Rows ``{"frame", "pattern", "network", "n_patterns", "samples", "returns", metrics...}``;
        for lists of masks the per-pattern metrics are averaged into one row per network. A
        column whose predictor is the row's own network copies the ``own`` row.
    """
    extra = dict(columns or {})
    if rand_pred is not None:
        extra = {"rand": rand_pred, **extra}
    rows = []
    for kind, masks in patterns.items():
        masks = masks if isinstance(masks, list) else [masks]
        nets = [("own", preds[kind])] + [(name, None if p is preds[kind] else p) for name, p in extra.items()]
        sparse = np.stack([sparse_from_mask(frame.depth, m, dt) for m in masks])
        rgb = np.broadcast_to(frame.rgb, (len(masks),) + frame.rgb.shape)
        own_row = None
        for net_name, p in nets:
            if p is None:  # same network as the own column: copy the row
                row = dict(own_row)
                row["network"] = net_name
                rows.append(row)
                continue
            y_hat = p.predict(rgb, sparse)
            ms = [depth_metrics(frame.depth, y_hat[i], dt) for i in range(len(masks))]
            row = {"frame": frame.name, "pattern": kind, "network": net_name, "n_patterns": len(masks),
                   "samples": int(masks[0].sum()),
                   "returns": float(np.mean([(s > 0).sum() for s in sparse]))}
            for key in ms[0]:
                row[key] = float(np.mean([m[key] for m in ms]))
            rows.append(row)
            if net_name == "own":
                own_row = row
    return rows


def write_csv(path, rows: list[dict]) -> None:
    """Per-frame rows as CSV (atomic; floats with 6 significant digits)."""
    keys = []
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) and math.isfinite(v) else v) for k, v in r.items()})
    write_text_atomic(path, buf.getvalue())
