"""The paper's evaluation protocol (Sec. 5) and its tables.

Every test frame gets ``R`` random patterns (default 10), one grid, one SLIC-superpixel, one
importance (Q-hat) and one oracle (true Q) pattern, each of exactly B samples, each fed to the
network trained on that pattern type; samples beyond DT return nothing. As extra columns every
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

from qguide._io import write_json_atomic, write_text_atomic
from qguide.metrics import depth_metrics
from qguide.patterns import random_pattern
from qguide.qmaps import sparse_from_mask
from qguide.seeding import derive_rng

ROWS = ("random", "random_valid", "grid", "superpixel", "gofer", "importance", "oracle")
LABELS = {"random": "Random", "random_valid": "Random (valid region only)", "grid": "Grid",
          "superpixel": "SuperPixels", "gofer": "Gofer et al. 2021 (ensemble variance)",
          "importance": "Importance (ours, Q-hat)",
          "oracle": "Importance oracle (true Q)"}
REPORT_METRICS = ("rmse", "rel", "mad", "irmse", "delta1")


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
              rows: Sequence[str] = ROWS, column: str = "own") -> dict:
    """Table 1 from per-frame rows ``{"frame", "pattern", "network", metric: value}``.

    ``column`` selects the network: ``own`` (the one trained on that pattern) or ``rand``.
    """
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
    if "importance" in by:
        for p in rows:
            if p == "importance" or p not in by:
                continue
            common = [f for f in frames if f in by[p] and f in by["importance"]]
            out["win_rate"][p] = {m: float(np.mean([by["importance"][f][m] < by[p][f][m] for f in common]))
                                  for m in metrics} if common else {}
    return out


def table_markdown(table: dict, metrics=("rmse", "rel", "mad")) -> str:
    """Table 1 as Markdown: mean [95% CI] per metric, change vs random, win rate of importance.

    Rows follow the paper's order (random, grid, superpixels, importance, oracle)."""
    head = "| pattern | " + " | ".join(f"{m.upper()} [95% CI]" for m in metrics) + " | vs random (" + \
        metrics[0].upper() + ") | importance wins (" + metrics[0].upper() + ") |"
    lines = [head, "|" + "---|" * (len(metrics) + 3)]
    for p in _ordered(table["patterns"]):
        v = table["patterns"][p]
        cells = []
        for m in metrics:
            lo, hi = table["ci95"][p][m]
            cells.append(f"{v[m]:.4f} [{lo:.4f}, {hi:.4f}]")
        rel = table["relative_to_random"].get(p, {}).get(metrics[0], float("nan"))
        wr = table["win_rate"].get(p, {}).get(metrics[0])
        lines.append(f"| {LABELS.get(p, p)} | " + " | ".join(cells) + f" | {rel * 100:+.1f}% | "
                     + (f"{wr * 100:.0f}%" if wr is not None else "-") + " |")
    return "\n".join(lines) + "\n"


def _ordered(patterns: dict) -> list[str]:
    return [p for p in ROWS if p in patterns] + [p for p in patterns if p not in ROWS]


def evaluate_frame(frame, preds: dict, patterns: dict, dt: float, rand_pred=None) -> list[dict]:
    """Metrics of one frame for every pattern: ``patterns[kind]`` is a mask or a list of masks.

    ``preds[kind]`` is the network for that pattern type; ``rand_pred`` adds the DepthReconRand
    column. Returns rows ``{"frame", "pattern", "network", "k", metrics...}``; for lists of masks
    (random) the per-pattern metrics are averaged into one row per network.
    """
    rows = []
    for kind, masks in patterns.items():
        masks = masks if isinstance(masks, list) else [masks]
        nets = [("own", preds[kind])]
        if rand_pred is not None and preds[kind] is not rand_pred:
            nets.append(("rand", rand_pred))
        elif rand_pred is not None:
            nets.append(("rand", None))  # same network: copy the row
        sparse = np.stack([sparse_from_mask(frame.depth, m, dt) for m in masks])
        rgb = np.broadcast_to(frame.rgb, (len(masks),) + frame.rgb.shape)
        own_row = None
        for net_name, p in nets:
            if p is None:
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


def evaluate_run(run) -> dict:
    """The ``evaluate`` stage: every test frame, every pattern, Table 1, CSV, figures."""
    from tqdm.auto import tqdm

    c = run.cfg
    test = run.split("test")
    budget = run.budget()
    kinds = ("random", "random_valid", "grid", "superpixel", "importance", "oracle") + (
        ("gofer",) if run.gofer_enabled else ())
    preds = {}
    for k in kinds:
        preds[k] = run.predictor_for(k)
    if not run.learned:  # one shared predictor object
        base = preds["random"]
        preds = {k: base for k in kinds}
    rand_pred = preds["random"]
    rows = []
    R = c["evaluation.random_patterns"]
    for i in tqdm(range(len(test)), desc="evaluate", disable=not run.progress, leave=False):
        f = test[i]
        valid = f.valid_mask(run.dt)
        pats = {
            "random": [random_pattern(f.shape, budget, derive_rng(run.seed, "eval-random", f.name, k)) for k in range(R)],
            "random_valid": [random_pattern(f.shape, min(budget, int(valid.sum())),
                                            derive_rng(run.seed, "eval-random-valid", f.name, k), region=valid)
                             for k in range(R)],
            "grid": run.patterns("grid").load_mask("test", f.name, f.shape),
            "superpixel": run.patterns("superpixel").load_mask("test", f.name, f.shape),
            "importance": run.patterns("importance").load_mask("test", f.name, f.shape),
            "oracle": run.patterns("oracle").load_mask("test", f.name, f.shape),
        }
        if run.gofer_enabled:
            pats["gofer"] = run.patterns("gofer").load_mask("test", f.name, f.shape)
        rows.extend(evaluate_frame(f, preds, pats, run.dt, rand_pred=rand_pred))
    out = run.dir("evaluate")
    _write_csv(out / "per_frame.csv", rows)
    nb, seed = c["evaluation.bootstrap"], run.seed
    table = summarise(rows, n_boot=nb, seed=seed)
    table_rand = summarise(rows, n_boot=nb, seed=seed, column="rand")
    table["depthreconrand_column"] = {"patterns": table_rand["patterns"], "ci95": table_rand["ci95"],
                                      "relative_to_random": table_rand["relative_to_random"]}
    table["budget"] = budget
    table["frame_shape"] = list(test[0].shape)
    table["metric"] = c["sampling.metric"]
    table["depth_threshold"] = run.dt
    table["predictor"] = c["predictor.name"]
    table["sampling"] = {k: run.sampling_params(k) for k in ("importance", "oracle")}
    write_json_atomic(out / "table1.json", table)
    md = table_markdown(table)
    md_rand = table_markdown({**table_rand, "win_rate": {}})
    write_text_atomic(out / "table1.md", md + "\nAll patterns fed to DepthReconRand:\n\n" + md_rand)
    from qguide.figures import make_figures

    make_figures(run, rows)
    return {"frames": len(test), "table": table["patterns"]}


def _write_csv(path, rows: list[dict]) -> None:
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
