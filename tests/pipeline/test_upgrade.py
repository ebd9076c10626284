"""A run folder made under an older configuration schema keeps its finished stages when their
settings did not change (qguide.pipeline.upgrade), and redoes the ones whose settings did."""

import json
import shutil

import pytest

from qguide.core.config import load_config, migrate_recorded
from qguide.pipeline import Run, run_pipeline
from qguide.pipeline.engine import stage_config
from qguide.pipeline.upgrade import carry_over, folder_schema

LINEAR = ["data.sources.0.options.frames=6", "data.sources.0.options.width=64", "data.sources.0.options.height=48",
          "sampling.J=3", "evaluation.figures=1", "evaluation.random_patterns=2", "evaluation.bootstrap=50",
          "sampling.search.sigma=[2.0]", "sampling.search.smoothing=[0.0]", "run.workers=1", "train.rgb2q.epochs=1"]


def _cfg():
    return load_config(preset="tiny", overrides=["predictor.name=linear", *LINEAR])


@pytest.fixture(scope="module")
def linear_run(tmp_path_factory):
    rundir = tmp_path_factory.mktemp("upgrade") / "run"
    run_pipeline(rundir, _cfg(), progress=False, log=lambda _m: None)
    return rundir


def _as_schema_3(rundir, options):
    """Make ``rundir`` look as schema 3 left it: its config.toml says ``schema = 3``, the data stage
    recorded the single-source keys (``options`` as its synthetic options), and every stage.json
    holds another fingerprint, as a changed key set gives every stage downstream."""
    cfg_path = rundir / "config.toml"
    cfg_path.write_text(cfg_path.read_text().replace("schema = 4", "schema = 3", 1))
    for man in sorted(rundir.rglob("stage.json")):
        m = json.loads(man.read_text())
        if man.parent.name == "data":
            c = {k: v for k, v in m["config"].items() if k != "data.sources"}
            m["config"] = {**c, "data.source": "synthetic", "data.root": "", "data.depth_scale": 256.0,
                           "data.options": options, "data.max_frames": [], "data.sources": []}
        m["fingerprint"] = "0" * 16
        man.write_text(json.dumps(m))


def test_recorded_keys_upgrade_as_a_whole_configuration():
    old = {"data.sources": [], "data.source": "synthetic", "data.root": "", "data.depth_scale": 256.0,
           "data.options": {"frames": 6}, "data.max_frames": [], "data.resize": None}
    assert migrate_recorded(old, 3, "stage.json") == {
        "data.sources": [{"format": "synthetic", "options": {"frames": 6}}], "data.resize": None}
    assert migrate_recorded({"gofer.K": 3}, 3, "stage.json") is None  # a removed constant at another value


def test_a_schema_3_folder_keeps_its_stages(linear_run, tmp_path):
    rundir = shutil.copytree(linear_run, tmp_path / "run")
    before = {p: p.stat().st_mtime_ns for p in rundir.rglob("*") if p.is_file() and p.name not in ("stage.json", ".lock")
              and p.name != "config.toml"}
    _as_schema_3(rundir, {"frames": 6, "width": 64, "height": 48})
    assert folder_schema(rundir) == 3
    lines = []
    run_pipeline(rundir, _cfg(), progress=False, log=lines.append)
    stages = [s.name for s in Run(rundir, _cfg()).stages]
    upgrade = [ln for ln in lines if ln.startswith("[upgrade]")]
    assert len(upgrade) == 1 and f"{len(stages)} stage(s)" in upgrade[0]
    assert [ln for ln in lines if not ln.startswith("[upgrade]")] == [f"[{s}] up to date, skipped" for s in stages]
    after = {p: p.stat().st_mtime_ns for p in before}
    assert after == before  # nothing recomputed
    assert folder_schema(rundir) == 4  # the folder now says the schema it is recorded under
    assert all(st == "done" for _n, st, _s in Run(rundir, _cfg()).status())


def test_a_changed_setting_is_not_carried(linear_run, tmp_path):
    rundir = shutil.copytree(linear_run, tmp_path / "run")
    _as_schema_3(rundir, {"frames": 5, "width": 64, "height": 48})  # the data stage made 5 frames, not 6
    run = Run(rundir, _cfg())
    assert carry_over(run, stage_config, log=lambda _m: None) == []  # not the data stage, so nothing downstream of it
    assert [st for _n, st, _s in run.status()] == ["stale (configuration changed)"] * len(run.stages)


def test_a_current_folder_is_left_alone(linear_run, tmp_path):
    rundir = shutil.copytree(linear_run, tmp_path / "run")
    stamps = {p: p.read_bytes() for p in rundir.rglob("stage.json")}
    assert folder_schema(rundir) == 4
    assert carry_over(Run(rundir, _cfg()), stage_config, log=lambda _m: None) == []
    assert {p: p.read_bytes() for p in stamps} == stamps
    assert folder_schema(tmp_path / "new") is None
