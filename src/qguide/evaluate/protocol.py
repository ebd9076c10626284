"""The paper's evaluation protocol (Sec. 5) and its tables.

Every test frame gets ``R`` random patterns (default 10) and one pattern of every other kind
(:mod:`qguide.patterns.kinds`: grid, SLIC superpixels, importance (Q-hat), oracle (true Q), ...),
each of exactly B samples, each fed to the network trained on that pattern type; samples beyond
DT return nothing. The functions here take frames, masks, predictors and per-frame rows; the
pipeline's ``evaluate`` stage (:mod:`qguide.pipeline.evaluation_stages`) feeds them. As extra columns every
pattern is also fed to DepthReconRand, and random patterns restricted to the valid region are
reported as a stronger, honest baseline. Table 1 gives the mean of every column metric
(:func:`qguide.metrics.table_metrics`: RMSE, REL, MAD and every metric registered since) per
pattern over test frames with bootstrap 95% confidence intervals, the relative change against
random, and the paired per-frame win rate of the importance pattern over every baseline. Headers,
number formats and the columns that get comparisons come from the metric registry.
"""

from __future__ import annotations

import csv
import io
import math
from typing import Sequence

import numpy as np

from qguide.core.atomic import write_text_atomic
from qguide.metrics import (comparison_metrics, depth_metrics, headline_metrics, in_table_order, metric_or_default,
                            table_metrics)
from qguide.patterns.kinds import KINDS
from qguide.qmaps import sparse_from_mask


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


def table_columns(table: dict) -> list[str]:
    """The metric columns of a Table 1 (:func:`summarise` output or ``table1.json``), in table order."""
    pats = table.get("patterns") or {}
    first = next(iter(pats.values()), {})
    return in_table_order(first)


def table_comparisons(table: dict, metrics: Sequence[str]) -> list[str]:
    """Which of ``metrics`` get the "vs random" and "wins" columns: the headline pair and every
    metric that has a branch of its own in ``table["columns"]``."""
    cols = table.get("columns") or {}
    return comparison_metrics(metrics, [m for m, b in cols.items() if m == b])


def summarise(per_frame: list[dict], metrics: Sequence[str] | None = None, n_boot: int = 2000, seed: int = 0,
              rows: Sequence[str] | None = None, column: str = "own") -> dict:
    """Table 1 from per-frame rows ``{"frame", "pattern", "network", metric: value}``.

    Parameters
    ----------
    per_frame : list of dict
        Rows of :func:`evaluate_frame`.
    metrics : sequence of str, optional
        The columns (default every Table 1 metric, :func:`qguide.metrics.table_metrics`, that
        the rows hold).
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
    if metrics is None:
        metrics = [m for m in table_metrics() if all(m in r for r in per_frame)]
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


def table_markdown(table: dict, metrics: Sequence[str] | None = None) -> str:
    """Table 1 as Markdown: mean [95% CI] per metric, change against random and the method's
    paired win rate for the compared metrics (:func:`table_comparisons`: RMSE and REL, and every
    metric with a branch of its own), and (when the table has it) linear interpolation from the
    same samples beside the network. A first line names the branch of each column.

    Columns default to the table's metrics in registry order; headers and number formats are
    the metrics' own (:class:`qguide.metrics.Metric`). Rows follow the pattern-kind registry's
    order (random, grid, superpixels, ..., importance, oracle)."""
    metrics = table_columns(table) if metrics is None else list(metrics)
    spec = {m: metric_or_default(m) for m in metrics}
    shown = table_comparisons(table, metrics)
    ours = _ours()
    lin = table.get("linear_column", {}).get("patterns", {})
    m0 = metrics[0]
    head = "| pattern | " + " | ".join(f"{spec[m].header} [95% CI]" for m in metrics) + " | " \
        + " | ".join(f"vs random ({spec[m].header})" for m in shown) + " | " \
        + " | ".join(f"{ours} wins ({spec[m].header})" for m in shown) + " |" \
        + (f" linear interp., same samples ({spec[m0].header}) | network vs linear |" if lin else "")
    lines = [columns_note(table), "", head, "|" + "---|" * (len(metrics) + 1 + 2 * len(shown) + (2 if lin else 0))]
    for p in ordered(table["patterns"]):
        v = table["patterns"][p]
        cells = []
        for m in metrics:
            lo, hi = table["ci95"][p][m]
            f = spec[m].format
            cells.append(f"{f(v[m])} [{f(lo)}, {f(hi)}]")
        for m in shown:
            cells.append(f"{table['relative_to_random'].get(p, {}).get(m, float('nan')) * 100:+.1f}%")
        for m in shown:
            wr = table["win_rate"].get(p, {}).get(m)
            cells.append(f"{wr * 100:.0f}%" if wr is not None else "-")
        line = f"| {KINDS[p].label if p in KINDS else p} | " + " | ".join(cells) + " |"
        if lin:
            lv = lin.get(p, {}).get(m0, float("nan"))
            line += f" {spec[m0].format(lv)} | {(v[m0] / lv - 1) * 100:+.1f}% |"
        lines.append(line)
    return "\n".join(lines) + "\n"


def combine_tables(tables: dict[str, dict], primary: str, metrics: Sequence[str] | None = None) -> dict:
    """Table 1 as the paper made it: each column from the pipeline branch of its metric.

    Parameters
    ----------
    tables : dict
        ``{metric M: Table 1 of the pipeline run with that M}`` (:func:`summarise` output plus the
        extra columns the evaluate stage adds).
    primary : str
        The first branch (``sampling.metric``): columns without a branch of their own come from it.
    metrics : sequence of str, optional
        The columns (default those of the primary table, :func:`table_columns`).

    Returns
    -------
    dict
        The primary table with every column ``m`` (means, intervals, change against random, win
        rates, the DepthReconRand and linear-interpolation columns) replaced by branch ``m``'s,
        where that branch exists, and ``columns = {m: branch}`` naming where each came from.

    References
    ----------
    Tcenov & Gilboa, CVPR 2022, Table 1: RMSE from pipelines run with M = RMSE, REL from
    pipelines run with M = REL.
    """
    import copy

    out = copy.deepcopy(tables[primary])
    metrics = table_columns(out) if metrics is None else metrics
    columns = {m: (m if m in tables else primary) for m in metrics}
    for m, b in columns.items():
        if b == primary:
            continue
        src = tables[b]
        for key in ("patterns", "ci95", "relative_to_random", "win_rate"):
            for kind, vals in src.get(key, {}).items():
                if m in vals:
                    out.setdefault(key, {}).setdefault(kind, {})[m] = vals[m]
        for col in ("depthreconrand_column", "linear_column"):
            if col in src and col in out:
                for key in ("patterns", "ci95", "relative_to_random"):
                    for kind, vals in src[col].get(key, {}).items():
                        if m in vals:
                            out[col].setdefault(key, {}).setdefault(kind, {})[m] = vals[m]
    out["columns"] = columns
    out["branches"] = {b: {"sampling": t.get("sampling", {}), "frames": t.get("frames")} for b, t in tables.items()}
    return out


def aggregate_tables(tables: dict[str, dict], metrics: Sequence[str] | None = None) -> dict:
    """Mean and spread of Table 1 over several runs (seeds, or a small grid of configurations).

    Parameters
    ----------
    tables : dict
        ``{run label: Table 1}`` (``table1.json`` of each run).
    metrics : sequence of str, optional
        Default the headline pair (:func:`qguide.metrics.headline_metrics`: RMSE and REL) of the
        first table's columns.

    Returns
    -------
    dict
        ``{"runs": [labels], "patterns": {kind: {m: {"mean", "std", "min", "max", "values"}}},
        "relative_to_random": {kind: {m: {...}}}}``: for every row and metric the mean, the
        sample standard deviation (ddof 1; 0 for one run), the range, and the per-run values
        of the error and of its change against random.
    """
    def stats(vals):
        v = np.asarray(vals, dtype=np.float64)
        return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
                "min": float(v.min()), "max": float(v.max()), "values": [float(x) for x in v]}

    labels = list(tables)
    if metrics is None:
        metrics = headline_metrics(table_columns(next(iter(tables.values()))))
    kinds = [k for k in ordered(set().union(*[t["patterns"] for t in tables.values()]))
             if all(k in t["patterns"] for t in tables.values())]
    out: dict = {"runs": labels, "patterns": {}, "relative_to_random": {}}
    for k in kinds:
        out["patterns"][k] = {m: stats([tables[r]["patterns"][k][m] for r in labels]) for m in metrics}
        out["relative_to_random"][k] = {m: stats([tables[r]["relative_to_random"][k][m] for r in labels])
                                        for m in metrics}
    return out


def aggregate_markdown(agg: dict, metrics: Sequence[str] | None = None) -> str:
    """The aggregate of :func:`aggregate_tables` as Markdown: mean ± std (ddof 1) over runs (the
    metrics default to those of ``agg``)."""
    n = len(agg["runs"])
    if metrics is None:
        metrics = in_table_order(next(iter(agg["patterns"].values()), {}))
    head = "| pattern | " + " | ".join(f"{metric_or_default(m).header} (mean ± std)" for m in metrics) + " | " \
        + " | ".join(f"{metric_or_default(m).header} vs random (mean ± std, range)" for m in metrics) + " |"
    lines = [f"Over {n} runs: {', '.join(agg['runs'])}.", "", head, "|" + "---|" * (1 + 2 * len(metrics))]
    for k in agg["patterns"]:
        cells = [f"{metric_or_default(m).format(agg['patterns'][k][m]['mean'])} ± "
                 f"{metric_or_default(m).format(agg['patterns'][k][m]['std'])}" for m in metrics]
        for m in metrics:
            r = agg["relative_to_random"][k][m]
            cells.append(f"{r['mean'] * 100:+.1f}% ± {r['std'] * 100:.1f} [{r['min'] * 100:+.1f}, {r['max'] * 100:+.1f}]")
        lines.append(f"| {KINDS[k].label if k in KINDS else k} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def columns_note(table: dict) -> str:
    """One sentence saying which pipeline branch each column of ``table`` comes from."""
    cols = table.get("columns")
    if not cols:
        return f"Every column from the pipeline run with M = {metric_or_default(table.get('metric', '?')).header}."
    return "Columns: " + ", ".join(f"{metric_or_default(m).header} from the M = {metric_or_default(cols[m]).header} "
                                   "pipeline" for m in in_table_order(cols)) + "."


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
