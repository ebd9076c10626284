"""SIGKILL at a write inside every stage of a tiny run, rerun, same Table 1, nothing corrupt left.

The kill points come from the atomic writer's fault hook (``QGUIDE_FAULT_KILL``): an uninterrupted
run logs the target of every atomic write; for each stage folder the test kills a fresh run at
the middle write of that stage (alternately just before and just after the rename), reruns it
without the hook, and compares the final Table 1 with the uninterrupted run's.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from qguide.pipeline import STAGE_NAMES

pytestmark = pytest.mark.slow  # end-to-end runs of the pipeline; `make test` runs them, `make test-fast` skips them

ARGS = ["run", "tiny", "--quiet", "--set", "data.sources.0.options.frames=6", "--set", "evaluation.figures=1", "--set", "run.workers=1"]


def _run(out, env_extra=None):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("QGUIDE_FAULT_KILL", None)
    env.update(env_extra or {})
    return subprocess.run([sys.executable, "-m", "qguide.cli", *ARGS, "--out", str(out)], capture_output=True,
                          text=True, env=env, timeout=600)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    base = tmp_path_factory.mktemp("faults")
    log = base / "writes.log"
    r = _run(base / "ref", {"QGUIDE_FAULT_LOG": str(log)})
    assert r.returncode == 0, r.stderr[-2000:]
    writes = [Path(p).relative_to(base / "ref") for p in log.read_text().splitlines()]
    table = json.loads((base / "ref" / "table1.json").read_text())["patterns"]
    return base, writes, table


def _kill_points(writes):
    by_stage = {}
    for i, w in enumerate(writes, start=1):
        by_stage.setdefault(w.parts[0], []).append(i)
    points = []
    for k, stage in enumerate(s for s in STAGE_NAMES if s in by_stage):
        idx = by_stage[stage]
        points.append((stage, idx[len(idx) // 2], "before" if k % 2 == 0 else "after"))
    return points


def test_every_stage_has_a_kill_point(reference):
    _, writes, _ = reference
    stages = {p[0] for p in _kill_points(writes)}
    assert stages == set(STAGE_NAMES)  # every stage writes at least its manifest


def _check_no_corrupt(run: Path):
    assert not list(run.rglob(".*.tmp")), "temporary files left behind"
    for f in run.rglob("*.json"):
        json.loads(f.read_text())
    for f in run.rglob("*.npz"):
        with np.load(f, allow_pickle=False) as z:
            for k in z.files:
                z[k]


def test_sigkill_in_every_stage_resumes_to_same_table(reference):
    base, writes, table = reference
    points = _kill_points(writes)
    results = []
    for stage, n, when in points:
        out = base / f"kill_{stage}"
        r = _run(out, {"QGUIDE_FAULT_KILL": f"{n}:{when}"})
        assert r.returncode == -9, (stage, r.returncode, r.stderr[-1000:])  # really killed
        r = _run(out)
        assert r.returncode == 0, (stage, r.stderr[-2000:])
        _check_no_corrupt(out)
        same = json.loads((out / "table1.json").read_text())["patterns"] == table
        results.append((stage, n, when, same))
    print("\n".join(f"kill in {s} at write {n} ({w} rename): {'same table' if ok else 'DIFFERENT'}"
                    for s, n, w, ok in results))
    assert all(ok for *_, ok in results), results
