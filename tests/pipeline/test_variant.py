"""Run.variant: a study's resumable variant of a finished run takes over, by the engine's
fingerprints, every stage its overrides leave unchanged, computes the rest, resumes when killed,
gives the Table 1 of a fresh run with the same settings, and never writes into its parent."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from qguide.core.errors import ConfigError, QGuideError
from qguide.pipeline import Run, fingerprints

SETS = ["data.sources.0.options.frames=6", "evaluation.figures=1", "run.workers=1"]
SIGMA = {"sampling.search.sigma": [1.0, 3.0]}  # changes sigma and what follows it, not the networks before


def _manifests(rundir: Path) -> dict[str, bytes]:
    return {str(p.relative_to(rundir)): p.read_bytes() for p in sorted(rundir.rglob("stage.json"))
            if "variants" not in p.relative_to(rundir).parts}


def _env(extra: dict | None = None) -> dict:
    env = dict(os.environ)  # every run of this file is a subprocess with the same threads: the same float sums
    env.pop("QGUIDE_FAULT_KILL", None)
    env.update(extra or {})
    return env


def _run_tiny(rundir: Path, sets: list[str]) -> None:
    """A fresh ``qguide run tiny`` in a subprocess (not in this process, whose torch threads other tests change)."""
    args = [sys.executable, "-m", "qguide", "run", "tiny", "--out", str(rundir), "--quiet"]
    for s in sets:
        args += ["--set", s]
    r = subprocess.run(args, capture_output=True, text=True, env=_env(), timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]


@pytest.fixture(scope="module")
def parent(tmp_path_factory):
    rundir = tmp_path_factory.mktemp("variant") / "parent"
    _run_tiny(rundir, SETS)
    before = _manifests(rundir)
    yield rundir
    assert _manifests(rundir) == before, "a variant wrote into its parent"


def test_open_and_results(parent):
    run = Run.open(parent)
    assert all(state == "done" for _, state, _ in run.status())
    table = run.table()
    assert table == json.loads((parent / "table1.json").read_text())
    assert set(run.stage_result("data")["counts"]) == {"train", "validation", "test"}
    assert run.path("checkpoint", "random").is_file() and run.path("sigma").is_file()
    with pytest.raises(ConfigError, match="unknown stage"):
        run.stage_result("nope")
    with pytest.raises(ConfigError, match="not a run folder"):
        Run.open(parent / "nowhere")


def test_variant_without_overrides_takes_over_everything(parent):
    log = []
    v = Run.open(parent, log=log.append).variant({}, name="same")
    assert v.rundir == parent / "variants" / "same"
    v.execute()
    assert all(state == "done" for _, state, _ in v.status())
    assert v.table() == Run.open(parent).table()
    assert (v.rundir / "table1.json").read_bytes() == (parent / "table1.json").read_bytes()
    a, b = v.path("checkpoint", "random"), parent / "recon_random" / "best.safetensors"
    assert os.stat(a).st_ino == os.stat(b).st_ino  # a hard link, not a copy
    assert any("took over" in m for m in log) and not any("] done in" in m for m in log)  # nothing computed
    assert json.loads((v.rundir / "variant.json").read_text())["overrides"] == {}


def test_variant_computes_only_the_stages_its_overrides_change(parent):
    log = []
    run = Run.open(parent, log=log.append)
    v = run.variant({"evaluation.bootstrap": 50}, name="boot")
    v.execute()
    before, after = fingerprints(run.cfg), fingerprints(v.cfg)
    same = [s for s in after if after[s] == before[s]]
    computed = [m.split("]")[0][1:] for m in log if m.endswith("s") and "] done in" in m]
    assert "evaluate" in computed and "rgb2q" in same and "evaluate" not in same
    assert sorted(computed) == sorted(s for s in after if s not in same)
    assert v.table()["patterns"].keys() == run.table()["patterns"].keys()
    assert json.loads((v.rundir / "variant.json").read_text())["overrides"] == {"evaluation.bootstrap": 50}
    log.clear()
    v.execute()  # a second call: everything up to date, nothing taken over again
    assert not any("took over" in m or "] done in" in m for m in log)


def test_variant_refuses_bad_overrides(parent):
    run = Run.open(parent)
    with pytest.raises(ConfigError, match="unknown key"):
        run.variant({"sampling.nope": 1})
    with pytest.raises(ConfigError, match="budget"):
        run.variant({"sampling.budget": -1})
    with pytest.raises(ConfigError, match="variant name"):
        run.variant({}, name="..")
    assert run.variant({"sampling.budget": 0.05}).rundir.name == "budget-0.05"


def test_stage_result_of_a_stage_not_done(parent, tmp_path):
    v = Run.open(parent).variant(SIGMA, name="notyet")
    with pytest.raises(QGuideError, match="not done"):
        v.table()


def _execute(parent: Path, name: str, env_extra: dict) -> subprocess.CompletedProcess:
    code = ("import sys; from qguide.pipeline import Run; "
            f"Run.open(sys.argv[1]).variant({SIGMA!r}, name=sys.argv[2]).execute()")
    return subprocess.run([sys.executable, "-c", code, str(parent), name], capture_output=True, text=True,
                          env=_env(env_extra), timeout=600)


@pytest.mark.slow
def test_variant_killed_resumes_and_equals_a_fresh_run(parent, tmp_path):
    log = tmp_path / "writes.log"
    r = _execute(parent, "ref", {"QGUIDE_FAULT_LOG": str(log)})
    assert r.returncode == 0, r.stderr[-2000:]
    ref = parent / "variants" / "ref"
    writes = [Path(p).resolve() for p in log.read_text().splitlines()]
    inside = [i for i, p in enumerate(writes, start=1) if (ref / "patterns_importance").resolve() in p.parents]
    assert inside, "the variant computed no importance patterns"
    r = _execute(parent, "killed", {"QGUIDE_FAULT_KILL": f"{inside[len(inside) // 2]}:after"})
    assert r.returncode == -9, r.stderr[-1000:]
    killed = Run.open(parent / "variants" / "killed")
    assert dict((s, st) for s, st, _ in killed.status())["patterns_importance"] == "interrupted"
    r = _execute(parent, "killed", {})
    assert r.returncode == 0, r.stderr[-2000:]
    table = Run.open(ref).table()
    assert Run.open(parent / "variants" / "killed").table() == table
    _run_tiny(tmp_path / "fresh", SETS + [f"{k}={v}" for k, v in SIGMA.items()])
    # the same numbers, exactly, as a fresh run with the variant's settings (all runs here are subprocesses alike)
    assert Run.open(tmp_path / "fresh").table()["patterns"] == table["patterns"]
    assert table["patterns"] != Run.open(parent).table()["patterns"] or \
        Run.open(ref).stage_result("sigma") != Run.open(parent).stage_result("sigma")
