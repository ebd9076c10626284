"""Completion of a model's samples on frames with ground truth: network, interpolation, self-check.

    python scripts/completion_study.py --model indoor --data /tmp/kitchen640 --split test --out /tmp/cs/kitchen640
    python scripts/completion_study.py --model indoor --motorcycle --out /tmp/cs/motorcycle

For every frame and each of the importance pattern (Q-hat, paper Step 4) and the grid, both with
exactly B samples (default: the model's training share of the frame): the sensor returns the ground
truth at the samples (nothing beyond DT), and the samples are completed

* ``network``: by the model's network at the size of the training density
  (:mod:`qguide.sensor.density`, ``completion="network"``);
* ``scaled``: by the same network at the training *scale* (the frame resized to the model's pixel
  count, the samples scattered there), the rule before the density rule; only where the two
  sizes differ;
* ``linear``: by linear interpolation of the same samples at the frame's size;
* ``auto``: by the default, the self-check of :mod:`qguide.sensor.selfcheck` (``completion="auto"``):
  the blend ``w * network + (1 - w) * linear`` with the lowest error at the held-out samples, with
  the weight it chose, its held-out error curve, the ground-truth error of every blend it compared
  (``blends``) and ``binary``, what the rule before the blend (network or linear,
  :func:`~qguide.sensor.selfcheck.choose_completion`) would have given on the same folds.

RMSE up to the model's DT against the frame's ground truth. Rows go to ``<out>/rows.csv`` after
every frame (a rerun skips the frames there: resumable), the summary to ``<out>/summary.json``
and ``<out>/summary.md``, all written atomically with the arguments that made them.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from qguide.core.atomic import write_rows_atomic, write_text_atomic

PATTERNS = ("importance", "grid")


def _frames(args, sampler):
    if args.motorcycle:
        from qguide.data.middlebury import motorcycle_frames

        H0, W0 = sampler.spec.train_shape
        frames = motorcycle_frames((W0, H0))
        return frames[:args.max_frames] if args.max_frames else frames
    from qguide.data import load_reference_split

    frames = load_reference_split(args.data, args.split, depth_scale=args.depth_scale)
    if args.max_frames:
        from qguide.data.resize import evenly

        frames = evenly(frames, min(args.max_frames, len(frames)))
    return frames


def _scaled(sampler, rgb, sparse):
    """The network at the training scale (the old rule: the frame resized by ``sampler.scale``,
    area averaging down, bilinear up, at least 8 px), or None where that is the frame's size."""
    import cv2

    from qguide.sensor.sampler import scatter_sparse

    h, w = sparse.shape
    factor = sampler.scale((h, w))
    size = (h, w) if factor == 1.0 else (max(8, int(round(h * factor))), max(8, int(round(w * factor))))
    if size == (h, w):
        return None
    small = cv2.resize(rgb, size[::-1], interpolation=cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR)
    y = sampler.predictor("importance").predict(small[None], scatter_sparse(sparse, size)[None])[0]
    return np.maximum(cv2.resize(y, (w, h), interpolation=cv2.INTER_LINEAR if factor < 1 else cv2.INTER_AREA), 0.0)


def frame_rows(samplers, f, budget, dt, kinds=PATTERNS) -> list[dict]:
    """The rows of one frame (one per pattern kind)."""
    from qguide.metrics import evaluate

    from qguide.sensor.selfcheck import blend, choose_completion

    net, lin, auto = samplers
    rows = []
    for kind in kinds:
        mask = net.pattern(f.rgb, budget, kind, seed=0)
        sparse = net.sense(f.depth, mask, dt)
        B = int(mask.sum())
        y_net, y_lin = net.complete(f.rgb, sparse, kind, budget=B), lin.complete(f.rgb, sparse, kind)
        e = {"network": evaluate("rmse", f.depth, y_net, dt), "linear": evaluate("rmse", f.depth, y_lin, dt)}
        y_auto = auto.complete(f.rgb, sparse, kind, budget=B)
        e["auto"] = evaluate("rmse", f.depth, y_auto, dt)
        old = _scaled(net, f.rgb, sparse) if kind == "importance" else None
        chk = auto.last_check[0]
        blends = [float(evaluate("rmse", f.depth, blend(y_net, y_lin, w), dt)) for w in auto.check_weights]
        binary = choose_completion(chk.network, chk.linear) if chk and chk.folds else "network"
        rows.append({"frame": f.name, "kind": kind, "samples": B, "returns": int((sparse > 0).sum()),
                     **{k: float(v) for k, v in e.items()},
                     "scaled": float(evaluate("rmse", f.depth, old, dt)) if old is not None else "",
                     "choice": auto.last_choice[0], "weight": auto.last_weight[0],
                     "oracle": "network" if e["network"] < e["linear"] else "linear",
                     "binary": float(e[binary]),
                     "check_network": chk.network if chk else "", "check_linear": chk.linear if chk else "",
                     "check_errors": json.dumps(list(chk.errors)) if chk and chk.errors else "",
                     "blends": json.dumps(blends)})
    return rows


def _at(row: dict, weight: float) -> float:
    """The ground-truth RMSE of the blend of ``weight`` on a row (``network`` / ``linear`` for a row
    without the blends' column, which knows only those two)."""
    from qguide.sensor.selfcheck import CHECK_WEIGHTS

    if row.get("blends"):
        return float(json.loads(row["blends"])[CHECK_WEIGHTS.index(weight)])
    return float(row["network"] if weight == 1.0 else row["linear"])


def _record(row: dict, folds: int):
    """The row's self-check as a :class:`~qguide.sensor.selfcheck.SelfCheck` (None: not checked)."""
    from qguide.sensor.selfcheck import CHECK_WEIGHTS, SelfCheck

    if row["check_network"] == "":
        return None
    errors = tuple(json.loads(row["check_errors"])) if row.get("check_errors") else ()
    weight = float(row["weight"]) if row.get("weight") not in (None, "") else None
    return SelfCheck(row["choice"], float(row["check_network"]), float(row["check_linear"]), folds, weight,
                     CHECK_WEIGHTS if errors else (), errors)


MARGINS = (0.0, 0.05, 0.1, 0.2)


def margin_table(rows: list[dict], folds: int = 5) -> dict:
    """What other margins of :func:`qguide.sensor.selfcheck.choose_weight` would have given, from the rows'
    held-out errors (same folds): mean RMSE of the chosen blend and the share on the network alone."""
    from qguide.sensor.selfcheck import choose_weight

    out = {}
    for mg in MARGINS:
        picks = []
        for r in rows:
            rec = _record(r, folds)
            picks.append(1.0 if rec is None else choose_weight(rec.curve()[1], rec.curve()[0], mg))
        out[f"{mg:g}"] = {"rmse": float(np.mean([_at(r, w) for r, w in zip(rows, picks)])),
                          "network_share": float(np.mean([w == 1.0 for w in picks]))}
    return out


def sequence_table(rows: list[dict], folds: int = 5) -> dict:
    """What ``Sampler.stream``'s sequence check (:class:`qguide.sensor.selfcheck.SequenceCheck`,
    default schedule) would have given on these rows taken as a sequence in their order: the
    checked frames keep their own check's choice, the others the running decision of the checks
    before them (the same held-out errors, so exact, not a re-run). ``passes``: network or
    interpolation completions per frame, against ``2 * folds + 1`` for a check on every frame."""
    from qguide.sensor.selfcheck import SequenceCheck

    seq, picks = SequenceCheck(), []
    for i, r in enumerate(rows):
        if seq.due(i):
            rec = _record(r, folds)
            picks.append(rec.weight if rec is not None else 1.0)
            if rec is not None:
                seq.update(i, rec)
        else:
            picks.append(seq.weight)
    n, checked = len(rows), len(seq.checked)
    return {"rmse": float(np.mean([_at(r, w) for r, w in zip(rows, picks)])),
            "network_share": float(np.mean([w == 1.0 for w in picks])), "weight": float(np.mean(picks)),
            "checked": checked, "passes": (checked * (2 * folds + 1) + (n - checked)) / n}


def summarize(rows: list[dict], folds: int = 5) -> dict:
    """Means per pattern kind and completion, the relative differences the issue asks for, choices."""
    out = {}
    for kind in PATTERNS:
        rs = [r for r in rows if r["kind"] == kind]
        if not rs:
            continue
        m = {c: float(np.mean([float(r[c]) for r in rs])) for c in ("network", "linear", "auto")}
        if all(r.get("binary") not in (None, "") for r in rs):
            m["binary"] = float(np.mean([float(r["binary"]) for r in rs]))
        sc = [float(r["scaled"]) for r in rs if r["scaled"] != ""]
        if sc:
            m["scaled"] = float(np.mean(sc))
        m["frames"] = len(rs)
        m["auto_chose_network"] = float(np.mean([r["choice"] == "network" for r in rs]))
        m["auto_chose_blend"] = float(np.mean([r["choice"] == "blend" for r in rs]))
        m["auto_weight"] = float(np.mean([float(r["weight"]) if r.get("weight") not in (None, "") else
                                          float(r["choice"] == "network") for r in rs]))
        # auto no worse than the better of network and interpolation on the frame
        m["auto_chose_oracle"] = float(np.mean([float(r["auto"]) <= min(float(r["network"]), float(r["linear"])) + 1e-9
                                                for r in rs]))
        m["auto_vs_linear"] = m["auto"] / m["linear"] - 1
        m["auto_vs_better"] = m["auto"] / float(np.mean([min(float(r["network"]), float(r["linear"])) for r in rs])) - 1
        m["margins"] = margin_table(rs, folds)
        m["sequence"] = sequence_table(rs, folds)
        out[kind] = m
    if "importance" in out and "grid" in out:
        imp, grd = out["importance"], out["grid"]
        out["importance_auto_vs_grid_auto"] = imp["auto"] / grd["auto"] - 1
        out["importance_auto_vs_grid_linear"] = imp["auto"] / grd["linear"] - 1
        out["importance_network_vs_grid_network"] = imp["network"] / grd["network"] - 1
    return out


def markdown(summary: dict, meta: dict) -> str:
    lines = [f"# Completion study: {meta['model']} on {meta['data']}", "", f"`{meta['command']}`", "",
             "| pattern | frames | network | scaled (old rule) | linear | binary check (network or linear) "
             "| auto (self-check, blend) | auto: network alone / a blend | network's mean weight "
             "| auto <= better of two | auto vs linear |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for kind in PATTERNS:
        m = summary.get(kind)
        if m:
            lines.append(f"| {kind} | {m['frames']} | {m['network']:.4f} | {m.get('scaled', float('nan')):.4f} | "
                         f"{m['linear']:.4f} | {m.get('binary', float('nan')):.4f} | {m['auto']:.4f} | "
                         f"{m['auto_chose_network']:.0%} / {m['auto_chose_blend']:.0%} | {m['auto_weight']:.2f} | "
                         f"{m['auto_chose_oracle']:.0%} | {m['auto_vs_linear']:+.1%} |")
    lines += ["", "Other margins of the rule (mean RMSE of the chosen blend, share on the network alone):", ""]
    for kind in PATTERNS:
        if kind in summary:
            lines.append(f"- {kind}: " + ", ".join(f"margin {k}: {v['rmse']:.4f} ({v['network_share']:.0%})"
                                                  for k, v in summary[kind]["margins"].items()))
    lines += ["", "The sequence check of `Sampler.stream` (frames in this order; the first 3, then one in 10, "
              "deciding by the last 5 checks): mean RMSE, share on the network, frames checked, completions per "
              "frame:", ""]
    for kind in PATTERNS:
        if kind in summary:
            q = summary[kind]["sequence"]
            lines.append(f"- {kind}: {q['rmse']:.4f} (per-frame check {summary[kind]['auto']:.4f}), network alone on "
                         f"{q['network_share']:.0%}, mean weight {q.get('weight', float('nan')):.2f}, "
                         f"{q['checked']} of {summary[kind]['frames']} frames checked, "
                         f"{q['passes']:.1f} completions per frame")
    for k in ("importance_auto_vs_grid_auto", "importance_auto_vs_grid_linear", "importance_network_vs_grid_network"):
        if k in summary:
            lines.append(f"\n{k.replace('_', ' ')}: {summary[k]:+.1%}")
    return "\n".join(lines) + "\n"



def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="indoor")
    ap.add_argument("--data", default=None, help="a dataset in the reference layout")
    ap.add_argument("--split", default="test")
    ap.add_argument("--depth-scale", type=float, default=256.0)
    ap.add_argument("--motorcycle", action="store_true", help="the five Middlebury Motorcycle frames instead")
    ap.add_argument("--budget", type=float, default=None, help="a count or a fraction (default: the model's share)")
    ap.add_argument("--max-frames", type=int, default=0)
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--margin", type=float, default=0.0)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if not args.motorcycle and not args.data:
        ap.error("give --data DIR or --motorcycle")
    from qguide.sensor.sampler import load_sampler

    opts = {"device": "cpu", "verbose": False}
    samplers = (load_sampler(args.model, completion="network", **opts), load_sampler(args.model, completion="linear", **opts),
                load_sampler(args.model, check_folds=args.folds, check_margin=args.margin, **opts))
    spec = samplers[0].spec
    frames = _frames(args, samplers[0])
    h, w = frames[0].shape
    budget = args.budget or spec.train_budget / (spec.train_shape[0] * spec.train_shape[1])
    budget = int(budget) if budget >= 1 else budget
    dt = float(spec.depth_threshold or np.inf)
    out = Path(args.out)
    rows_path = out / "rows.csv"
    rows = list(csv.DictReader(open(rows_path))) if rows_path.is_file() else []
    rows = [r for r in rows if r.get("blends")]  # rows of the binary check (before the blend): recomputed
    done = {r["frame"] for r in rows}
    for i in range(len(frames)):
        f = frames[i]
        if f.name in done:
            continue
        rows += frame_rows(samplers, f, budget, dt)
        write_rows_atomic(rows_path, rows)
        print(f"{i + 1}/{len(frames)} {f.name}", flush=True)
    summary = summarize(rows, args.folds)
    meta = {"model": args.model, "data": "Middlebury Motorcycle (5 frames)" if args.motorcycle else f"{args.data} {args.split}",
            "frame_size": [h, w], "budget": budget, "folds": args.folds, "margin": args.margin, "dt": dt,
            "command": "python scripts/completion_study.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    write_text_atomic(out / "summary.json", json.dumps({"meta": meta, "summary": summary}, indent=2))
    write_text_atomic(out / "summary.md", markdown(summary, meta))
    print(markdown(summary, meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
