"""Leave-one-room-out: each model on a room it never saw, and at home, from ``completion_study.py``.

    python scripts/leave_one_room_out.py --out /tmp/loro \\
        --row "kitchen -> TUM office=/tmp/models/kitchen@/tmp/tum100" \\
        --row "TUM office -> kitchen=/tmp/models/tum@/tmp/kitchen160" \\
        --row "kitchen + TUM -> Motorcycle=indoor@motorcycle" \\
        --home "kitchen test, 160x120=indoor@/tmp/kitchen160" \\
        --home "kitchen test, 640x480=indoor@/tmp/kitchen640"

Each ``--row`` and ``--home`` is ``LABEL=MODEL@DATA``: a pretrained model (name or folder) and a
dataset in the reference layout (its ``--split``, default test) or ``motorcycle`` (the five
Middlebury Motorcycle frames of ``scripts/transfer_study.py``). For each, the script runs
``scripts/completion_study.py`` into ``<out>/<n>-<slug>/`` (as a subprocess, so that the study stays
one command; it resumes frame by frame) and reads its ``summary.json``. The importance pattern
(Q-hat, paper Step 4) and the grid get exactly the same B samples (the model's training share);
RMSE up to the model's DT against each frame's ground truth.

A room the model never saw (``--row``) gets the four measures of issue 26:

* (a) the default completion (the self-check) of the importance samples against their linear
  interpolation (target: at most 3% worse);
* (b) importance + default completion against grid + interpolation (target: below on at least
  two of three rooms);
* (c) importance against the grid, both completed by interpolation (the pattern alone);
* (d) the network's mean weight in the default completion (the self-check's blend of the network and
  interpolation, 1 = the network alone) and the share of frames on the network alone (importance;
  grid).

At home (``--home``): importance + the model's networks against grid + networks (target: at
least 10% below) and importance + default completion against grid + default completion.

Writes ``<out>/leave_one_room_out.json`` and ``<out>/leave_one_room_out.md`` atomically, with the
commands that made every figure.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

from qguide.core.errors import ConfigError, QGuideError
from qguide.pipeline import write_json_atomic, write_text_atomic

STUDY = Path(__file__).resolve().parent / "completion_study.py"


def parse_case(text: str, where: str) -> dict:
    """``LABEL=MODEL@DATA`` -> ``{"label", "model", "data"}`` (``data`` ``motorcycle`` or a folder)."""
    label, sep, rest = text.partition("=")
    model, at, data = rest.rpartition("@")
    if not sep or not at or not label.strip() or not model.strip() or not data.strip():
        raise ConfigError(f"{where} {text!r}: expected LABEL=MODEL@DATA (DATA a dataset folder or 'motorcycle')")
    return {"label": label.strip(), "model": model.strip(), "data": data.strip()}


def study_args(case: dict, out: Path, split: str, max_frames: int) -> list[str]:
    """The arguments of ``completion_study.py`` for one case."""
    args = ["--model", case["model"], "--out", str(out)]
    args += ["--motorcycle"] if case["data"] == "motorcycle" else ["--data", case["data"], "--split", split]
    return args + (["--max-frames", str(max_frames)] if max_frames else [])


def run_study(args: list[str]) -> dict:
    """Run ``completion_study.py`` with ``args``; its ``summary.json`` (exit status 2 on failure)."""
    r = subprocess.run([sys.executable, str(STUDY), *args], capture_output=True, text=True)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["no message"])[-1]
        raise QGuideError(f"completion_study.py {' '.join(args)}: exit {r.returncode}: {last}")
    out = Path(args[args.index("--out") + 1])
    return json.loads((out / "summary.json").read_text(encoding="utf-8"))


def measures(summary: dict) -> dict:
    """The measures of issue 26 from one ``completion_study.py`` summary (relative differences of means)."""
    imp, grd = summary["importance"], summary["grid"]
    return {"frames": imp["frames"],
            "importance": {k: imp[k] for k in ("network", "linear", "auto")},
            "grid": {k: grd[k] for k in ("network", "linear", "auto")},
            "a_auto_vs_linear": imp["auto"] / imp["linear"] - 1,
            "b_importance_auto_vs_grid_linear": imp["auto"] / grd["linear"] - 1,
            "c_importance_linear_vs_grid_linear": imp["linear"] / grd["linear"] - 1,
            "d_network_share": {"importance": imp["auto_chose_network"], "grid": grd["auto_chose_network"]},
            "d_network_weight": {"importance": imp.get("auto_weight", imp["auto_chose_network"]),
                                 "grid": grd.get("auto_weight", grd["auto_chose_network"])},
            "network_vs_linear": imp["network"] / imp["linear"] - 1,
            "importance_network_vs_grid_network": imp["network"] / grd["network"] - 1,
            "importance_auto_vs_grid_auto": imp["auto"] / grd["auto"] - 1}


def _pct(x: float) -> str:
    return f"{x:+.1%}"


def _row(r: dict, keys: tuple[str, ...]) -> str:
    """One table row: label, frames, the RMSE of both patterns' three completions, ``keys`` as
    relative differences, the network's mean weight and the share on it alone."""
    m = r["measures"]
    i, g, d = m["importance"], m["grid"], m["d_network_share"]
    wt = m.get("d_network_weight", d)
    return (f"| {r['label']} | {m['frames']} | {i['network']:.4f} / {i['linear']:.4f} / {i['auto']:.4f} | "
            f"{g['network']:.4f} / {g['linear']:.4f} / {g['auto']:.4f} | " + " | ".join(_pct(m[k]) for k in keys)
            + f" | {wt['importance']:.2f} ({d['importance']:.0%}); {wt['grid']:.2f} ({d['grid']:.0%}) |")


ROOM_KEYS = ("a_auto_vs_linear", "b_importance_auto_vs_grid_linear", "c_importance_linear_vs_grid_linear")
HOME_KEYS = ("importance_network_vs_grid_network", "importance_auto_vs_grid_auto")


def markdown(rows: list[dict], homes: list[dict]) -> str:
    """The two tables (rooms never seen; at home), the verdicts against the issue's targets, the commands."""
    out = []
    if rows:
        out += ["## Rooms the model never saw", "",
                "| train -> test | frames | importance: network / linear / default | grid: network / linear / default "
                "| (a) default vs linear | (b) importance + default vs grid + linear | (c) importance vs grid, linear "
                "| (d) network's mean weight (network alone) (importance; grid) |", "|---|---|---|---|---|---|---|---|"]
        out += [_row(r, ROOM_KEYS) for r in rows]
        a_ok = sum(r["measures"]["a_auto_vs_linear"] <= 0.03 for r in rows)
        b_ok = sum(r["measures"]["b_importance_auto_vs_grid_linear"] < 0 for r in rows)
        out += ["", f"- (a) default completion at most 3% worse than interpolation: {a_ok} of {len(rows)} rooms.",
                f"- (b) importance + default completion below grid + interpolation: {b_ok} of {len(rows)} rooms "
                "(target: at least 2 of 3)."]
    if homes:
        out += ["", "## At home", "",
                "| test | frames | importance: network / linear / default | grid: network / linear / default "
                "| importance + networks vs grid + networks | importance + default vs grid + default "
                "| network's mean weight (network alone) (importance; grid) |", "|---|---|---|---|---|---|---|"]
        out += [_row(r, HOME_KEYS) for r in homes]
    out += ["", "Commands (each row's `completion_study.py` run):", "", "```bash"]
    out += [f"python scripts/completion_study.py {shlex.join(r['args'])}" for r in rows + homes] + ["```"]
    return "\n".join(out) + "\n"


def _slug(i: int, label: str) -> str:
    return f"{i}-" + (re.sub(r"[^A-Za-z0-9]+", "-", label).strip("-").lower() or "case")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--row", action="append", default=[], metavar="LABEL=MODEL@DATA",
                    help="a model on a room it never saw (repeatable)")
    ap.add_argument("--home", action="append", default=[], metavar="LABEL=MODEL@DATA",
                    help="a model on its own room's test split (repeatable)")
    ap.add_argument("--split", default="test", help="the split of every DATA folder (default test)")
    ap.add_argument("--max-frames", type=int, default=0, help="at most this many frames per case (0: all)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    out = Path(args.out)
    try:
        if not args.row and not args.home:
            raise ConfigError("give at least one --row or --home")
        cases = [("row", parse_case(t, "--row")) for t in args.row] + [("home", parse_case(t, "--home"))
                                                                        for t in args.home]
        done = {"row": [], "home": []}
        for i, (kind, case) in enumerate(cases):
            a = study_args(case, out / _slug(i, case["label"]), args.split, args.max_frames)
            done[kind].append({**case, "args": a, "measures": measures(run_study(a)["summary"])})
            print(f"{case['label']}: done", flush=True)
    except QGuideError as exc:
        print(f"leave_one_room_out: error: {exc}", file=sys.stderr)
        return 2
    command = "python scripts/leave_one_room_out.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    write_json_atomic(out / "leave_one_room_out.json", {"command": command, "rows": done["row"], "home": done["home"]})
    text = markdown(done["row"], done["home"])
    write_text_atomic(out / "leave_one_room_out.md", text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
