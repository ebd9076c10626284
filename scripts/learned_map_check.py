"""Does a model's learned two-pass map beat the rule it corrects? Frame by frame, on its own splits.

    python scripts/learned_map_check.py --model indoor --data runs/indoor/data --out /tmp/lmc
    python scripts/learned_map_check.py --model indoor --data /tmp/ind/data --splits validation,test --out /tmp/lmc

``--data`` is a folder in the reference layout with the model's validation (and test) split, such as
the ``data`` folder of the run that made the model (``qguide run PRESET --stage data`` remakes it).
For every frame, with B and DT of the model:

* ``grid``: the evenly spaced grid of B pixels;
* ``twopass_rule``: a first pass on the coarse grid at the rule's chosen share, then Gaussian sampling
  of the rule's map (its chosen sigma and blur);
* ``twopass``: the same with the learned translator's map, at the learned kind's own chosen sampling
  (``learned_sampling`` of the run's check where the model kept the rule).

Each is completed by DepthReconRand (what a run's ``sigma_rgbd2q`` stage compares with), by linear
interpolation, and by the kind's own network. Per split: the mean error (the model's metric) of every
pattern and completion, and :func:`qguide.patterns.twopass.learned_map_check` of the learned map against
the rule under each completion, the check a run now makes on its validation split (DepthReconRand
column). ``<out>/learned_map_check.json`` and ``.md``, written atomically.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from qguide import Sampler
from qguide.core.atomic import read_json, write_json_atomic
from qguide.core.errors import QGuideError
from qguide.core.seeding import derive_rng
from qguide.data.datasets import load_reference_split
from qguide.metrics import evaluate
from qguide.patterns import grid_pattern
from qguide.patterns.twopass import learned_map_check
from qguide.pipeline import write_text_atomic
from qguide.qmaps import sparse_from_mask
from qguide.sensor.models import model_dir

PATTERNS = ("grid", "twopass_rule", "twopass")
COMPLETIONS = ("rand", "linear", "own")


def _samplers(model: str) -> tuple[Sampler, Sampler]:
    """The model as it ships, and the same model mapping ``twopass`` with its learned map."""
    s = Sampler.from_pretrained(model, device="cpu")
    learned = dict(s.spec.kind_sampling.get("twopass", {}))
    if not learned:
        raise QGuideError(f"model {model}: has no twopass kind (a run with stage rgbd2q)")
    if learned.get("map") == "rule":  # the run's check kept the rule: its record holds the learned sampling
        folder = Path(model) if (Path(model) / "model.json").is_file() else model_dir(model)
        rec = read_json(folder / "sigma_rgbd2q.json").get("twopass_map_check", {})
        learned = {k: float(v) for k, v in rec.get("learned_sampling", {}).items()}
        if not learned:
            raise QGuideError(f"model {model}: twopass keeps the rule and no learned sampling is recorded")
    ks = {**s.spec.kind_sampling, "twopass": learned}
    return s, Sampler(dataclasses.replace(s.spec, kind_sampling=ks), device="cpu")


def frame_errors(shipped: Sampler, learned: Sampler, frame, budget: int) -> dict[str, float]:
    """``"<pattern>/<completion>" -> error`` of one frame."""
    dt, metric = shipped.spec.depth_threshold, shipped.spec.metric
    masks = {"grid": grid_pattern(frame.shape, budget)}
    for kind, s in (("twopass_rule", shipped), ("twopass", learned)):
        first = s.first_pass(frame.shape, budget, kind)
        masks[kind] = s.pattern(frame.rgb, budget, kind, first=sparse_from_mask(frame.depth, first, dt))
    out = {}
    for kind, mask in masks.items():
        sparse = sparse_from_mask(frame.depth, mask, dt)[None]
        for name, completion in (("rand", ("random", None)), ("linear", (kind, "linear")), ("own", (kind, None))):
            y = shipped.predictor(*completion).predict(frame.rgb[None], sparse)[0]
            out[f"{kind}/{name}"] = float(evaluate(metric, frame.depth, y, dt))
    return out


def split_summary(rows: list[dict], seed: int) -> dict:
    """Means of every column, and the paired check of the learned map against the rule per completion."""
    means = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0] if k != "name"}
    checks = {c: learned_map_check([r[f"twopass/{c}"] for r in rows], [r[f"twopass_rule/{c}"] for r in rows],
                                   derive_rng(seed, "learned-map-check", "twopass")) for c in COMPLETIONS}
    return {"frames": len(rows), "mean": means, "check": checks}


def markdown(model: str, summary: dict) -> str:
    lines = [f"# Learned two-pass map against the rule: model `{model}`", "",
             "| split | frames | " + " | ".join(f"{p} ({c})" for p in PATTERNS for c in COMPLETIONS) + " |",
             "|---|---|" + "---|" * (len(PATTERNS) * len(COMPLETIONS))]
    for split, s in summary.items():
        lines.append(f"| {split} | {s['frames']} | "
                     + " | ".join(f"{s['mean'][f'{p}/{c}']:.4f}" for p in PATTERNS for c in COMPLETIONS) + " |")
    lines += ["", "| split | completion | learned - rule (mean) | upper 95% bound | learned lower on | keeps |",
              "|---|---|---|---|---|---|"]
    for split, s in summary.items():
        for c, ch in s["check"].items():
            lines.append(f"| {split} | {c} | {ch['mean_difference']:+.4f} | {ch['bound']:+.4f} | "
                         f"{ch['learned_better']:.0%} | {ch['map']} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="a model name (qguide models) or folder with a twopass kind")
    ap.add_argument("--data", required=True, help="a reference-layout folder holding the model's splits")
    ap.add_argument("--splits", default="validation,test", help="comma-separated splits of --data")
    ap.add_argument("--seed", type=int, default=0, help="the bootstrap's seed (a run uses its run.seed)")
    ap.add_argument("--out", required=True, help="output folder")
    args = ap.parse_args(argv)
    try:
        shipped, learned = _samplers(args.model)
        budget = int(shipped.spec.train_budget)
        summary, per_frame = {}, {}
        for split in [s.strip() for s in args.splits.split(",") if s.strip()]:
            ds = load_reference_split(args.data, split)
            rows = [{"name": ds[i].name, **frame_errors(shipped, learned, ds[i], budget)} for i in range(len(ds))]
            if not rows:
                raise QGuideError(f"{args.data}: split {split} has no frame")
            per_frame[split], summary[split] = rows, split_summary(rows, args.seed)
    except QGuideError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "learned_map_check.json", {"model": args.model, "summary": summary, "frames": per_frame})
    md = markdown(args.model, summary)
    write_text_atomic(out / "learned_map_check.md", md)
    print(md, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
