"""The scaling study: how the method's gain moves with frame size, training frames and predictor.

    python scripts/scaling_study.py --out runs/scaling                  # every axis (about 40 minutes on 2 cores)
    python scripts/scaling_study.py --out runs/scaling --axes size      # one axis
    python scripts/scaling_study.py --out runs/scaling --report-only    # tables + figure from finished runs

Each point of the study is an ordinary, resumable ``qguide run`` in ``OUT/<point>/`` (rerunning
the script resumes interrupted runs and skips finished ones), on the embedded synthetic street
scenes at a fixed sample density (B = 1% of the frame):

* ``size``: P = linear interpolation, 160x96, 320x192, 640x384 (``--sizes``), ``--size-frames``
  frames each;
* ``frames``: P = linear interpolation at 160x96 with 30, 60, 120 frames (``--frame-counts``);
* ``levers``: at 320x192, what lets Q-hat keep up with the oracle: RGB2Q trained 2x longer, RGB2Q as
  an L1 regression instead of Pix2PixHD's adversarial losses (RGB2Q's validation curve,
  ``rgb2q/log.csv``, of every point is in ``scaling.json``);
* ``predictor``: the quick preset's frames (100 at 160x96, M = RMSE branch only) with P = linear
  interpolation, the learned FusionNet "cpu" on its linear prior (the demo's P) and the same network
  without a prior (``predictor.prior = "none"``).

For every point it records the RMSE of random, grid, superpixel, Q-hat and oracle patterns (each
fed to its own network, or to interpolation), their change against random and grid, and Q-hat's
fidelity: the mean Spearman correlation of Q-hat with Q on the test frames and the share of the
oracle's gain over random that Q-hat keeps. Writes ``OUT/scaling.json``, ``OUT/scaling.md`` and
``OUT/scaling.png`` (copy them to ``docs/`` to publish).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

from qguide.core.config import load_config, to_toml
from qguide.core.errors import QGuideError
from qguide.pipeline import run_pipeline

KINDS = ("random", "grid", "superpixel", "importance", "oracle")


def points(args) -> list[dict]:
    """Every point of the requested axes: ``{"axis", "name", "label", "preset", "sets"}``."""
    out = []
    if "size" in args.axes:
        for s in args.sizes.split(","):
            w, h = (int(v) for v in s.lower().split("x"))
            out.append({"axis": "size", "name": f"size_{w}x{h}", "label": f"{w}x{h}", "x": w * h, "preset": "linear",
                        "sets": [f"data.sources.0.options.width={w}", f"data.sources.0.options.height={h}", f"data.sources.0.options.frames={args.size_frames}"]})
    if "frames" in args.axes:
        for n in (int(v) for v in args.frame_counts.split(",")):
            out.append({"axis": "frames", "name": f"frames_{n}", "label": f"{n} frames", "x": n, "preset": "linear",
                        "sets": [f"data.sources.0.options.frames={n}"]})
    if "levers" in args.axes:
        base = ["data.sources.0.options.width=320", "data.sources.0.options.height=192", f"data.sources.0.options.frames={args.size_frames}"]
        for name, label, extra in (("base", "320x192 as is", []),
                                   ("epochs", "RGB2Q 2x longer", ["train.rgb2q.epochs=30"]),
                                   ("regression", "RGB2Q L1 regression", ["train.rgb2q.adversarial=false",
                                                                           "train.rgb2q.lr=0.001"])):
            out.append({"axis": "levers", "name": f"lever_{name}", "label": label, "x": len(out), "preset": "linear",
                        "sets": base + extra})
    if "predictor" in args.axes:
        common = ["evaluation.metrics=[]", "gofer.enabled=false"]
        for name, label, extra in (("linear", "linear interpolation", ["predictor.name=linear"]),
                                   ("prior", "FusionNet-cpu on the linear prior", []),
                                   ("plain", "FusionNet-cpu without prior", ["predictor.prior=none"])):
            out.append({"axis": "predictor", "name": f"predictor_{name}", "label": label, "x": len(out),
                        "preset": "quick", "sets": common + extra})
    return out


def config_text(p: dict) -> str:
    return to_toml(load_config(p["preset"], p["sets"]))


def run_point(p: dict, out: Path, done: dict) -> float:
    """Run (or resume) one point; returns the wall time of this call in seconds. A point whose
    configuration equals an earlier point's starts from a copy of that run folder (every stage is
    then up to date)."""
    import shutil

    text = config_text(p)
    same = done.setdefault(text, p["name"])
    if same != p["name"] and not (out / p["name"]).exists():
        shutil.copytree(out / same, out / p["name"], ignore=shutil.ignore_patterns(".lock"))
    print(f"qguide run {p['preset']} --out {out / p['name']}" + "".join(f" --set {s}" for s in p["sets"]), flush=True)
    t = time.perf_counter()
    with open(out / f"{p['name']}.log", "a", encoding="utf-8") as log:
        try:
            run_pipeline(out / p["name"], load_config(p["preset"], p["sets"]), progress=False,
                         log=lambda msg: print(msg, file=log, flush=True))
        except QGuideError as exc:
            print(f"error: {exc}", file=log)
            raise SystemExit(f"{p['name']}: qguide run failed ({exc}); see {out / (p['name'] + '.log')}") from None
    return time.perf_counter() - t


def measure(rundir: Path) -> dict:
    """Table 1 rows, changes against random and grid, and Q-hat's fidelity of a finished run."""
    t = json.loads((rundir / "evaluate" / "table1.json").read_text())
    rm = {k: t["patterns"][k]["rmse"] for k in KINDS if k in t["patterns"]}
    fid = json.loads((rundir / "qhat" / "fidelity.json").read_text())["test"]
    sp = [r["spearman"] for r in fid if r.get("spearman") is not None]
    lin = t.get("linear_column") or {}
    gain_o, gain_q = rm["random"] - rm["oracle"], rm["random"] - rm["importance"]
    seconds = sum(json.loads(m.read_text()).get("elapsed", 0.0) for m in rundir.glob("**/stage.json"))
    curve = []  # RGB2Q's validation Spearman with Q per epoch (is training length a lever?)
    log = rundir / "rgb2q" / "log.csv"
    if log.is_file():
        import csv

        curve = [round(float(r["val_spearman"]), 4) for r in csv.DictReader(log.read_text().splitlines())
                 if r.get("val_spearman") not in (None, "", "nan")]
    return {"rmse": rm, "vs_random": {k: rm[k] / rm["random"] - 1 for k in rm},
            "vs_grid": {k: rm[k] / rm["grid"] - 1 for k in rm},
            "qhat_spearman": sum(sp) / len(sp) if sp else None,
            "qhat_share_of_oracle_gain": gain_q / gain_o if gain_o > 0 else None,
            "frame_shape": t["frame_shape"], "frames": t["frames"], "budget": t["budget"], "predictor": t["predictor"],
            "linear_column": {k: v.get("rmse") for k, v in lin.items()} if isinstance(lin, dict) else {},
            "stage_seconds": seconds, "rgb2q_val_spearman": curve}


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:+.1f}%"


def write_markdown(res: list[dict], path: Path, machine: str) -> None:
    lines = [f"Made by `python scripts/scaling_study.py` on {machine}. RMSE [m] on the test frames of each run; "
             "changes against random and grid; Q-hat fidelity: mean Spearman correlation of Q-hat with Q on the "
             "test frames, and the share of the oracle's gain over random that Q-hat keeps.", ""]
    for axis in dict.fromkeys(r["axis"] for r in res):
        rows = [r for r in res if r["axis"] == axis]
        lines += [f"### {axis}", "",
                  "| point | test frames | B | random | grid | superpixels | Q-hat | oracle | Q-hat vs random | "
                  "oracle vs random | Q-hat vs grid | oracle vs grid | Q-hat Spearman | Q-hat share of oracle gain |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            m = r["m"]
            rm = m["rmse"]
            lines.append(
                f"| {r['label']} | {m['frames']} | {m['budget']} | {rm['random']:.3f} | {rm['grid']:.3f} | "
                f"{rm.get('superpixel', float('nan')):.3f} | {rm['importance']:.3f} | {rm['oracle']:.3f} | "
                f"{_pct(m['vs_random']['importance'])} | {_pct(m['vs_random']['oracle'])} | "
                f"{_pct(m['vs_grid']['importance'])} | {_pct(m['vs_grid']['oracle'])} | "
                f"{m['qhat_spearman']:.3f} | {_pct(m['qhat_share_of_oracle_gain']).lstrip('+')} |")
        lines.append("")
    path.write_text("\n".join(lines), encoding="utf-8")


def write_figure(res: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = list(dict.fromkeys(r["axis"] for r in res))
    fig, axs = plt.subplots(1, len(axes), figsize=(5.2 * len(axes), 5.0), layout="constrained", squeeze=False)
    for ax, axis in zip(axs[0], axes):
        rows = [r for r in res if r["axis"] == axis]
        xs = list(range(len(rows)))
        for key, kind, style, lab in (("vs_random", "oracle", "s--", "oracle vs random"),
                                      ("vs_random", "importance", "o-", "Q-hat vs random"),
                                      ("vs_grid", "oracle", "s:", "oracle vs grid"),
                                      ("vs_grid", "importance", "o:", "Q-hat vs grid")):
            ax.plot(xs, [100 * r["m"][key][kind] for r in rows], style, color="black" if kind == "oracle" else "tab:red",
                    alpha=1.0 if key == "vs_random" else 0.55, label=lab, markersize=7)
        ax.axhline(0, color="grey", lw=0.8)
        ax.set_xticks(xs, [r["label"] for r in rows], rotation=15 if axis in ("levers", "predictor") else 0,
                       fontsize=10)
        ax.set_ylabel("RMSE change [%]", fontsize=11)
        ax.set_title({"size": "frame size (B = 1%, P = linear)", "frames": "training frames (160x96, P = linear)",
                      "levers": "Q-hat fidelity levers (320x192)", "predictor": "predictor P (160x96, 100 frames)"}
                     .get(axis, axis), fontsize=12)
        ax.tick_params(labelsize=10)
        ax.grid(alpha=0.3)
    handles, labels = axs[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=10, loc="outside lower center", ncol=4)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder of the study's run folders and results")
    ap.add_argument("--axes", default="size,frames,levers,predictor", help="comma-separated axes (default: all)")
    ap.add_argument("--sizes", default="160x96,320x192,640x384", help="frame sizes of the size axis")
    ap.add_argument("--size-frames", type=int, default=60, help="frames per run of the size and levers axes")
    ap.add_argument("--frame-counts", default="30,60,120", help="frame counts of the frames axis")
    ap.add_argument("--report-only", action="store_true", help="only aggregate the runs that are finished")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="an override added to every point (repeatable; e.g. a quick check: --set train.rgb2q.epochs=1)")
    args = ap.parse_args(argv)
    args.axes = [a.strip() for a in args.axes.split(",") if a.strip()]
    unknown = set(args.axes) - {"size", "frames", "levers", "predictor"}
    if unknown:
        ap.error(f"unknown axes: {', '.join(sorted(unknown))}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res, done = [], {}
    for p in points(args):
        p["sets"] = p["sets"] + args.set
        if not args.report_only:
            run_point(p, out, done)
        if (out / p["name"] / "evaluate" / "table1.json").is_file():
            res.append({**{k: p[k] for k in ("axis", "name", "label", "sets", "preset")}, "m": measure(out / p["name"])})
    import torch

    cpu = platform.processor() or platform.machine()
    try:  # the CPU's model name where the OS says it
        cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                   if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    machine = f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}" + \
        (f", {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ", no GPU")
    (out / "scaling.json").write_text(json.dumps({"machine": machine, "points": res}, indent=1), encoding="utf-8")
    if res:
        write_markdown(res, out / "scaling.md", machine)
        write_figure(res, out / "scaling.png")
    print(f"{len(res)} points -> {out / 'scaling.md'}, {out / 'scaling.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
