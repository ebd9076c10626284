"""End to end: a tiny configuration through every stage, resume after SIGKILL, selective reruns."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from qguide.config import load_config
from qguide.pipeline import STAGE_NAMES, run_pipeline

TINY = ["--set", "data.frames=6", "--set", "evaluation.figures=1"]


def _qguide(*args, timeout=300, **kw):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "qguide.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env, **kw)


def _table(rundir):
    return json.loads((Path(rundir) / "table1.json").read_text())["patterns"]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    rundir = tmp_path_factory.mktemp("ref") / "run"
    t = time.time()
    r = _qguide("run", "tiny", "--out", str(rundir), "--quiet", *TINY)
    assert r.returncode == 0, r.stderr[-2000:]
    return rundir, time.time() - t


def test_tiny_pipeline_end_to_end(reference_run):
    rundir, seconds = reference_run
    assert seconds < 60
    table = json.loads((rundir / "table1.json").read_text())
    assert set(table["patterns"]) == {"random", "random_valid", "grid", "superpixel", "edges", "importance", "oracle"}
    for row in table["patterns"].values():
        assert set(row) >= {"rmse", "rel", "mad"} and all(v > 0 for v in row.values())
    assert (rundir / "report.html").is_file()
    assert (rundir / "evaluate" / "per_frame.csv").is_file()
    status = _qguide("status", str(rundir))
    assert status.returncode == 0 and status.stdout.count(" done") == len(STAGE_NAMES)
    # a rerun is a no-op that prints the same table
    r = _qguide("run", "tiny", "--out", str(rundir), "--quiet", *TINY)
    assert r.returncode == 0 and "up to date" in r.stdout


def test_same_seed_same_table(reference_run, tmp_path):
    rundir, _ = reference_run
    other = tmp_path / "again"
    r = _qguide("run", "tiny", "--out", str(other), "--quiet", *TINY)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _table(other) == _table(rundir)


@pytest.mark.parametrize("kill_after", [1.5, 4.0, 7.0])
def test_sigkill_then_resume_gives_same_table(reference_run, tmp_path, kill_after):
    rundir, _ = reference_run
    run = tmp_path / "killed"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.Popen([sys.executable, "-m", "qguide.cli", "run", "tiny", "--out", str(run), "--quiet", *TINY],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    time.sleep(kill_after)
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    # no half-written artifact: every file under its final name is complete
    for f in run.rglob("*"):
        assert not f.name.endswith(".tmp") or f.name.startswith("."), f
    r = _qguide("run", "tiny", "--out", str(run), "--quiet", *TINY)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _table(run) == _table(rundir)


def test_changing_one_parameter_reruns_only_dependent_stages(reference_run, tmp_path):
    rundir, _ = reference_run
    run = tmp_path / "copy"
    shutil.copytree(rundir, run)
    cfg = load_config("tiny", overrides=["data.frames=6", "evaluation.figures=1", "sampling.grid_fraction=0.2"])
    logs = []
    run_pipeline(run, cfg, progress=False, log=logs.append)
    ran = {line.split("]")[0][1:] for line in logs if line.endswith("...")}
    skipped = {line.split("]")[0][1:] for line in logs if "up to date" in line}
    assert ran == {"sigma", "patterns_importance", "recon_edges", "recon_importance", "recon_oracle", "evaluate", "table1",
                   "report"}
    assert skipped == set(STAGE_NAMES) - ran


def test_bad_config_exits_2(tmp_path):
    r = _qguide("run", "tiny", "--out", str(tmp_path / "x"), "--set", "sampling.metric=psnr")
    assert r.returncode == 2 and "unknown metric 'psnr'" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()
    r = _qguide("run", "nosuch.toml")
    assert r.returncode == 2 and "nosuch.toml: configuration file not found" in r.stderr


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


@pytest.mark.skipif(_chromium() is None, reason="needs Debian's chromium (make test installs it)")
def test_report_renders_in_browser(reference_run, tmp_path):
    rundir, _ = reference_run
    url = (rundir / "report.html").resolve().as_uri()
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run([_chromium(), *flags, "--dump-dom", url], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-1000:]
    html = dom.stdout
    assert "<table id=\"table1\">" in html and "Importance (ours, Q-hat)" in html
    assert html.count("data:image/png;base64,") >= 3
    shot = tmp_path / "shot.png"
    r = subprocess.run([_chromium(), *flags, "--window-size=1280,2400", f"--screenshot={shot}", url],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and shot.stat().st_size > 20000


def test_bad_frame_fail_or_skip(tmp_path):
    from qguide.data.synthetic import write_synthetic_dataset

    data = tmp_path / "data"
    write_synthetic_dataset(data, 6, 64, 48, seed=3, workers=1)
    bad = sorted((data / "train" / "GT").iterdir())[1]
    bad.write_bytes(bad.read_bytes()[:50])
    common = ["--set", "data.source=reference", "--set", f"data.root={data}", "--set", "evaluation.figures=1",
              "--set", "predictor.name=linear", "--set", "run.name=<script>alert(1)</script>", "--quiet"]
    r = _qguide("run", "tiny", "--out", str(tmp_path / "fail"), *common)
    assert r.returncode == 2 and bad.name in r.stderr and "truncated" in r.stderr, r.stderr[-1500:]
    r = _qguide("run", "tiny", "--out", str(tmp_path / "skip"), *common, "--set", "data.on_bad_frame=skip")
    assert r.returncode == 0, r.stderr[-1500:]
    skipped = json.loads((tmp_path / "skip" / "check" / "skipped.json").read_text())
    assert list(skipped) == [bad.stem]
    html = (tmp_path / "skip" / "report.html").read_text()
    assert bad.stem in html and "Skipped frames" in html
    assert "<script>" not in html and "&lt;script&gt;" in html  # strings from data and config are escaped
    assert not (tmp_path / "skip" / "qmaps" / "train" / f"{bad.stem}.npz").exists()
