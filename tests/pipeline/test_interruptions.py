"""SIGKILL at a write inside every stage of a tiny run, rerun, same Table 1, nothing corrupt left.

The kill points come from the atomic writer's fault hook (``QGUIDE_FAULT_KILL``): an uninterrupted
run logs the target of every atomic write; for each stage folder the test picks the middle write of
that stage (alternately just before and just after the rename). One run folder is killed at the
first stage's point, resumed and killed at the next stage's (the hook names the file, so the
resumed process dies inside that stage whatever it redid first), and so on through every stage;
after each kill nothing is corrupt, and the run that finishes gives the uninterrupted run's Table 1.
A run that survives every stage's kill is also a run that survives one; the chain costs about two
runs instead of one per stage. One kill on a fresh run (at a stage's N-th write, counted from the
start) is kept as its own test.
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


def _check_no_corrupt(run: Path, finished: bool = True):
    """Every JSON and npz file reads; a finished run has no temporary file left (a killed one may
    hold the one it was writing, which the next run clears)."""
    if finished:
        assert not list(run.rglob(".*.tmp")), "temporary files left behind"
    for f in run.rglob("*.json"):
        json.loads(f.read_text())
    for f in run.rglob("*.npz"):
        with np.load(f, allow_pickle=False) as z:
            for k in z.files:
                z[k]


def test_sigkill_in_every_stage_resumes_to_same_table(reference):
    base, writes, table = reference
    points = sorted(_kill_points(writes), key=lambda p: p[1])  # in the order the run reaches them
    out = base / "kill_chain"
    for stage, n, when in points:
        target = writes[n - 1].as_posix()
        r = _run(out, {"QGUIDE_FAULT_KILL": f"{target}:{when}"})
        assert r.returncode == -9, (stage, target, r.returncode, r.stderr[-1000:])  # really killed in it
        _check_no_corrupt(out, finished=False)
    r = _run(out)
    assert r.returncode == 0, r.stderr[-2000:]
    _check_no_corrupt(out)
    assert json.loads((out / "table1.json").read_text())["patterns"] == table


def test_sigkill_of_a_fresh_run_at_its_nth_write_resumes_to_same_table(reference):
    """The count form of the hook on a fresh run: killed at the middle write of the middle stage."""
    base, writes, table = reference
    stage, n, when = _kill_points(writes)[len(_kill_points(writes)) // 2]
    out = base / f"kill_{stage}"
    r = _run(out, {"QGUIDE_FAULT_KILL": f"{n}:{when}"})
    assert r.returncode == -9, (stage, r.returncode, r.stderr[-1000:])
    r = _run(out)
    assert r.returncode == 0, (stage, r.stderr[-2000:])
    _check_no_corrupt(out)
    assert json.loads((out / "table1.json").read_text())["patterns"] == table
