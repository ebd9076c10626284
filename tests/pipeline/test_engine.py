"""The stage engine: run-folder lock, output integrity, artifact names, status, plain scripts,
and pattern kinds added through the registry."""

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from qguide.core.config import load_config
from qguide.core.errors import DataError, QGuideError
from qguide.core.naming import artifact_name, check_unique, frame_name
from qguide.pipeline import Run, run_pipeline
from qguide.core.store import RunLock

LINEAR = ["data.sources.0.options.frames=6", "data.sources.0.options.width=64", "data.sources.0.options.height=48", "sampling.J=3",
          "evaluation.figures=1",
          "evaluation.random_patterns=2", "evaluation.bootstrap=50", "sampling.search.sigma=[2.0]",
          "sampling.search.smoothing=[0.0]", "run.workers=1", "train.rgb2q.epochs=1"]


def _cfg(*extra):
    return load_config(preset="tiny", overrides=["predictor.name=linear", *LINEAR, *extra])


def _qguide(*args, timeout=300):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "qguide.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


@pytest.fixture(scope="module")
def linear_run(tmp_path_factory):
    rundir = tmp_path_factory.mktemp("eng") / "run"
    run_pipeline(rundir, _cfg(), progress=False, log=lambda _m: None)
    return rundir


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


# ---------------------------------------------------------------- artifact names
@pytest.mark.parametrize("name", ["frame_001", "帧一", "a b", "../../etc/passwd", ".hidden", "x%41", "", "Ä-é",
                                  "tab\there", "a" * 150])
def test_artifact_names_are_reversible_and_safe(name):
    stem = artifact_name(name)
    assert frame_name(stem) == name
    assert "/" not in stem and not stem.startswith(".") and stem not in ("", ".", "..")


def test_distinct_names_never_share_a_file():
    names = ["帧一", "帧二", "a_b", "a b", "a-b", "a.b", "a%20b", "a/b", "Ä", "A"]
    stems = [artifact_name(n) for n in names]
    assert len(set(stems)) == len(names)
    check_unique(names)  # all distinct even case-insensitively
    with pytest.raises(DataError, match="frames 'Frame1' and 'frame1' would share"):
        check_unique(["Frame1", "x", "frame1"])


def _renamed_dataset(src_run: Path, dst: Path, names: dict[str, str]) -> Path:
    """A copy of a run's synthetic data in the reference layout with frames renamed."""
    for split in ("train", "validation", "test"):
        for sub in ("RGB", "GT"):
            (dst / split / sub).mkdir(parents=True)
            for f in sorted((src_run / "data" / split / sub).glob("*.png")):
                shutil.copy(f, dst / split / sub / f"{names.get(f.stem, f.stem)}.png")
    return dst


def test_non_ascii_frame_names_get_their_own_artifacts(linear_run, tmp_path):
    test_names = sorted(p.stem for p in (linear_run / "data" / "test" / "RGB").glob("*.png"))
    uni = {n: u for n, u in zip(test_names, ["帧一", "帧二", "帧三", "帧四"])}
    data = _renamed_dataset(linear_run, tmp_path / "data", uni)
    run_pipeline(tmp_path / "run", _cfg("data.sources.0.format=reference", f"data.sources.0.root={data}", "data.sources.0.options={}"),
                 progress=False, log=lambda _m: None)
    files = sorted((tmp_path / "run" / "patterns_importance" / "importance" / "test").glob("*.npz"))
    assert sorted(frame_name(f.stem) for f in files) == sorted(uni.values())
    # each frame was evaluated with its own pattern: the same errors as the ASCII-named run,
    # frame by frame (the frame name seeds random streams, so compare the stored-pattern kinds)
    import csv

    def rows(rundir, rename):
        out = {}
        with open(rundir / "evaluate" / "per_frame.csv", encoding="utf-8") as fh:
            for r in csv.DictReader(fh):
                if r["network"] == "own" and r["pattern"] in ("grid", "superpixel"):
                    out[(rename.get(r["frame"], r["frame"]), r["pattern"])] = float(r["rmse"])
        return out

    assert rows(tmp_path / "run", {}) == rows(linear_run, uni)


# ---------------------------------------------------------------- lock
def test_second_process_on_the_same_folder_exits_2(tmp_path):
    rundir = tmp_path / "run"
    with RunLock(rundir):
        r = _qguide("run", "tiny", "--out", str(rundir), "--quiet", "--set", "predictor.name=linear")
    assert r.returncode == 2, r.stderr[-1500:]
    assert "in use by pid" in r.stderr and str(os.getpid()) in r.stderr and "Traceback" not in r.stderr
    assert not (rundir / "data").exists()


def test_lock_of_a_killed_process_is_taken_over(tmp_path):
    rundir = tmp_path / "run"
    code = f"from qguide.core.store import RunLock; import os, signal; RunLock({str(rundir)!r}).acquire(); " \
           "os.kill(os.getpid(), signal.SIGKILL)"
    p = subprocess.run([sys.executable, "-c", code])
    assert p.returncode != 0 and (rundir / ".lock").is_file()
    assert not RunLock.is_held(rundir)
    with RunLock(rundir):
        assert RunLock.is_held(rundir)


def test_lock_held_during_a_run(linear_run, tmp_path):
    run = _copy(linear_run, tmp_path / "run")
    seen = []

    def log(msg):
        seen.append(RunLock.is_held(run))

    run_pipeline(run, _cfg(), progress=False, log=log)
    assert seen and all(seen)
    assert not RunLock.is_held(run)


# ---------------------------------------------------------------- integrity
def test_deleted_pattern_file_is_recomputed(linear_run, tmp_path):
    run = _copy(linear_run, tmp_path / "run")
    victim = sorted((run / "patterns_fixed" / "grid" / "test").glob("*.npz"))[0]
    before = victim.read_bytes()
    victim.unlink()
    st = dict((n, s) for n, s, _ in Run(run, _cfg()).status())
    assert st["patterns_fixed"].startswith("stale (outputs changed:") and "missing" in st["patterns_fixed"]
    logs = []
    run_pipeline(run, _cfg(), progress=False, log=logs.append)
    assert victim.read_bytes() == before
    assert any(line.startswith("[patterns_fixed] outputs changed") for line in logs)
    assert json.loads((run / "table1.json").read_text()) == json.loads((linear_run / "table1.json").read_text())
    assert all(s == "done" for _, s, _ in Run(run, _cfg()).status())


def test_edited_qmap_reruns_downstream(linear_run, tmp_path):
    run = _copy(linear_run, tmp_path / "run")
    victim = sorted((run / "qmaps" / "test").glob("*.npz"))[0]
    good = victim.read_bytes()
    np.savez(victim, q=np.ones((48, 64), np.float32))
    logs = []
    run_pipeline(run, _cfg(), progress=False, log=logs.append)
    assert victim.read_bytes() == good  # recomputed from its seed: the same map
    ran = {line.split("]")[0][1:] for line in logs if line.endswith("...")}
    assert "qmaps" in ran
    assert json.loads((run / "table1.json").read_text()) == json.loads((linear_run / "table1.json").read_text())


def test_status_tells_interrupted_from_running(linear_run, tmp_path):
    run = _copy(linear_run, tmp_path / "run")
    man = json.loads((run / "evaluate" / "stage.json").read_text())
    man["status"] = "running"
    (run / "evaluate" / "stage.json").write_text(json.dumps(man))
    st = dict((n, s) for n, s, _ in Run(run, _cfg()).status())
    assert st["evaluate"] == "interrupted"
    with RunLock(run):
        st = dict((n, s) for n, s, _ in Run(run, _cfg()).status())
        assert st["evaluate"] == "running"
    st = dict((n, s) for n, s, _ in Run(run, _cfg("sampling.grid_fraction=0.2")).status())
    assert st["sigma"] == "stale (configuration changed)" and st["data"] == "done"


# ---------------------------------------------------------------- a plain script
def test_run_pipeline_from_a_script_without_main_guard(tmp_path):
    script = tmp_path / "plain.py"
    script.write_text(textwrap.dedent(f"""
        from qguide.core.config import load_config
        from qguide.pipeline import run_pipeline
        cfg = load_config(preset="tiny", overrides=["predictor.name=linear", "run.workers=2",
                                                    "data.sources.0.options.frames=6", "sampling.J=2", "evaluation.figures=0",
                                                    "sampling.search.sigma=[2.0]", "sampling.search.smoothing=[0.0]",
                                                    "train.rgb2q.epochs=1"])
        run_pipeline({str(tmp_path / 'run')!r}, cfg, progress=False, log=lambda m: None)
        print("finished")
    """))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600, env=env,
                       cwd=tmp_path)
    assert r.returncode == 0 and "finished" in r.stdout, r.stderr[-3000:]
    assert (tmp_path / "run" / "table1.json").is_file()


# ---------------------------------------------------------------- a new pattern kind
def test_a_kind_added_in_one_call_gets_patterns_a_row_and_figures(tmp_path):
    """Adding a pattern kind is one register_kind call: the pipeline builds, evaluates and
    reports it (with a learned P it would train recon_<kind> too)."""
    from qguide.patterns import gaussian_sampling
    from qguide.patterns.kinds import PatternKind, register_kind, unregister_kind

    def edges(inputs, budget, params):
        g = np.asarray(inputs.rgb, dtype=np.float64).mean(axis=2)
        mag = np.hypot(*np.gradient(g)) + 1e-6
        return gaussian_sampling(mag, budget, 2.0)

    register_kind(PatternKind("sobel", "Sobel edges (a kind added by a test)", "Sobel", "tab:olive", "fixed", edges))
    try:
        run_pipeline(tmp_path / "run", _cfg(), progress=False, log=lambda _m: None)
        table = json.loads((tmp_path / "run" / "table1.json").read_text())
        assert "sobel" in table["patterns"] and "sobel" in table["win_rate"]
        assert len(list((tmp_path / "run" / "patterns_fixed" / "sobel").rglob("*.npz"))) == 6
        assert "Sobel edges (a kind added by a test)" in (tmp_path / "run" / "report.html").read_text()
        from qguide.pipeline import stage_table

        assert "recon_sobel" in [s.name for s in stage_table()]
    finally:
        unregister_kind("sobel")


# ---------------------------------------------------------------- bad outputs and inputs at the CLI
@pytest.mark.parametrize("argv", [
    ["synth", "--frames", "3", "--size", "32x24", "--quiet", "--out", "{f}/sub"],
    ["run", "tiny", "--set", "predictor.name=linear", "--quiet", "--out", "{f}/run"],
    ["pattern", "--kind", "grid", "--rgb", "{rgb}", "--budget", "10", "--out", "{f}/p.csv"],
])
def test_output_under_a_file_is_one_line(tmp_path, argv):
    from PIL import Image

    f = tmp_path / "afile"
    f.write_text("x")
    rgb = tmp_path / "rgb.png"
    Image.fromarray(np.zeros((24, 32, 3), np.uint8)).save(rgb)
    r = _qguide(*[a.format(f=f, rgb=rgb) for a in argv])
    assert r.returncode == 2, (r.stdout[-800:], r.stderr[-1500:])
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and str(f) in err[0] and "Traceback" not in r.stderr, r.stderr
    assert f.read_text() == "x"


def test_frames_of_different_sizes_fail_the_check_stage(linear_run, tmp_path):
    from PIL import Image

    data = _renamed_dataset(linear_run, tmp_path / "data", {})
    victim = sorted((data / "test" / "RGB").glob("*.png"))[0]
    Image.open(victim).resize((60, 40)).save(victim)
    gt = data / "test" / "GT" / victim.name
    Image.open(gt).resize((60, 40), Image.NEAREST).save(gt)
    with pytest.raises(DataError, match=r"frame is 60x40 but .* is 64x48; every frame of a run must have one size"):
        run_pipeline(tmp_path / "run", _cfg("data.sources.0.format=reference", f"data.sources.0.root={data}", "data.sources.0.options={}"),
                     progress=False, log=lambda _m: None)
    assert not (tmp_path / "run" / "qmaps").exists()


def test_undeclared_read_is_caught():
    from qguide.pipeline.engine import ConfigView, UndeclaredRead

    view = ConfigView(_cfg(), {"sampling.budget"}, "demo")
    assert view.sampling.budget == 0.02
    with pytest.raises(UndeclaredRead, match="stage demo reads sampling.J"):
        view.sampling.J
    with pytest.raises(UndeclaredRead):
        view["run.seed"]
