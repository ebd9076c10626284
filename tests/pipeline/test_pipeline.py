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

from qguide.core.config import load_config
from qguide.pipeline import STAGE_NAMES, run_pipeline

pytestmark = pytest.mark.slow  # end-to-end runs of the pipeline; `make test` runs them, `make test-fast` skips them

TINY = ["--set", "data.sources.0.options.frames=6", "--set", "evaluation.figures=1"]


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
    rundir, _ = reference_run  # its time is a benchmark's business (benchmarks/), not a unit test's
    table = json.loads((rundir / "table1.json").read_text())
    assert set(table["patterns"]) == {"random", "random_valid", "grid", "superpixel", "edges", "importance", "oracle",
                                      "twopass_rule", "twopass"}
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


def _rerun_copy(rundir, run, override):
    """Copy a finished tiny run to ``run`` and resume it with one more override: (stages run, skipped)."""
    shutil.copytree(rundir, run)
    cfg = load_config("tiny", overrides=["data.sources.0.options.frames=6", "evaluation.figures=1", override])
    logs = []
    run_pipeline(run, cfg, progress=False, log=logs.append)
    return ({line.split("]")[0][1:] for line in logs if line.endswith("...")},
            {line.split("]")[0][1:] for line in logs if "up to date" in line})


def test_changing_one_parameter_reruns_only_dependent_stages(reference_run, tmp_path):
    rundir, _ = reference_run
    ran, skipped = _rerun_copy(rundir, tmp_path / "copy", "sampling.grid_fraction=0.2")
    assert ran == {"sigma", "patterns_importance", "recon_edges", "recon_importance", "recon_oracle", "recon_twopass_rule",
                   "sigma_rgbd2q", "patterns_rgbd2q", "recon_twopass", "evaluate", "table1",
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


def _flags(tmp_path):
    return ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            f"--user-data-dir={tmp_path / 'profile'}"]


@pytest.mark.skipif(_chromium() is None, reason="needs Debian's chromium (make test installs it)")
def test_report_renders_in_browser(reference_run, tmp_path):
    rundir, _ = reference_run
    url = (rundir / "report.html").resolve().as_uri()
    flags = _flags(tmp_path)
    dom = subprocess.run([_chromium(), *flags, "--dump-dom", url], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-1000:]
    html = dom.stdout
    assert "<table id=\"table1\">" in html and "Importance (ours, Q-hat)" in html
    assert html.count("data:image/png;base64,") >= 3
    shot = tmp_path / "shot.png"
    r = subprocess.run([_chromium(), *flags, "--window-size=1280,2400", f"--screenshot={shot}", url],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and shot.stat().st_size > 20000


def _run_tiny(tmp_path_factory, name, *sets):
    rundir = tmp_path_factory.mktemp(name) / "run"
    r = _qguide("run", "tiny", "--out", str(rundir), "--quiet", *TINY, *[a for x in sets for a in ("--set", x)])
    assert r.returncode == 0, r.stderr[-2000:]
    return rundir


@pytest.fixture(scope="module")
def linear_run(tmp_path_factory):
    """P = linear interpolation: nothing but RGB2Q trains."""
    return _run_tiny(tmp_path_factory, "lin", "predictor.name=linear")


@pytest.fixture(scope="module")
def rel_run(tmp_path_factory):
    """M = REL for the whole pipeline (Q maps, networks, sigma)."""
    return _run_tiny(tmp_path_factory, "rel", "sampling.metric=rel")


#: appended to a copy of a report (the report itself holds no script): once the page has loaded,
#: what a reader sees, and every element that reaches past the viewport without a scrolling box
#: of its own to hold it (a cut-off table column or figure)
_PROBE = """<script>
window.addEventListener('load', function () {
  const cw = document.documentElement.clientWidth, cut = [];
  for (const el of document.body.querySelectorAll('*')) {
    const r = el.getBoundingClientRect();
    if ((r.width === 0 && r.height === 0) || (r.right <= cw + 1 && r.left >= -1)) continue;
    let a = el.parentElement, held = false;
    while (a && a !== document.body) {
      const o = getComputedStyle(a).overflowX;
      if ((o === 'auto' || o === 'scroll') && a.getBoundingClientRect().right <= cw + 1) { held = true; break; }
      a = a.parentElement;
    }
    if (!held) cut.push(el.tagName + ' right=' + Math.round(r.right));
  }
  const probe = {cw: cw, sw: document.documentElement.scrollWidth, cut: cut.slice(0, 20),
    captions: Array.from(document.querySelectorAll('figcaption'), e => e.textContent),
    headers: Array.from(document.querySelectorAll('#table1 th'), e => e.textContent),
    images: Array.from(document.images, i => [i.naturalWidth, i.clientWidth]),
    text: document.body.innerText};
  document.body.setAttribute('data-probe', JSON.stringify(probe));
});
</script>"""


def _render(report: Path, tmp_path, width: int) -> dict:
    """The probe's findings for ``report`` in a ``width`` px wide headless Chromium window."""
    import html as _html
    import re

    page = tmp_path / f"probe_{report.parent.parent.name}_{width}.html"
    page.write_text(report.read_text(encoding="utf-8").replace("</body>", _PROBE + "</body>"), encoding="utf-8")
    dom = subprocess.run([_chromium(), *_flags(tmp_path), f"--window-size={width},3000", "--dump-dom",
                          page.resolve().as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-1000:]
    m = re.search(r'data-probe="([^"]*)"', dom.stdout)
    assert m, "the probe did not run"
    return json.loads(_html.unescape(m.group(1)))


def _caption(probe: dict, start: str) -> str:
    [c] = [c for c in probe["captions"] if c.startswith(start)]
    return c


@pytest.mark.skipif(_chromium() is None, reason="needs Debian's chromium (make test installs it)")
@pytest.mark.parametrize("which", ["linear", "rel"])
def test_report_at_800px_nothing_cut_off_and_captions_fit_the_run(which, linear_run, rel_run, tmp_path):
    from PIL import Image

    rundir = linear_run if which == "linear" else rel_run
    report = rundir / "report.html"
    narrow = _render(report, tmp_path, 800)
    assert narrow["cw"] <= 800 and narrow["sw"] <= narrow["cw"], narrow["sw"]  # no horizontal page scroll
    assert narrow["cut"] == [], narrow["cut"]
    assert len(narrow["images"]) >= 6 and all(0 < shown <= narrow["cw"] for _, shown in narrow["images"])
    # at a desktop width every figure is shown at its natural size, where its >= 10 pt text is 10 pt
    wide = _render(report, tmp_path, 1280)
    assert all(shown == natural for natural, shown in wide["images"]), wide["images"]
    shot = tmp_path / f"shot_{which}.png"
    r = subprocess.run([_chromium(), *_flags(tmp_path), "--window-size=800,3000", f"--screenshot={shot}",
                        report.resolve().as_uri()], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and Image.open(shot).size == (800, 3000)

    text, heads = narrow["text"], narrow["headers"]
    assert "RMSE" in heads and "REL" in heads and "importance wins (REL)" in heads
    qcap = _caption(narrow, "True Q (Algorithm 1")
    bpm = _caption(narrow, "Q maps for different B, P and M")
    assert "B = 61 (2%)" in bpm and "B = 6 (0.2%)" in bpm and "J = 4 random patterns" in bpm
    assert all(f"{m} (q = " in bpm for m in ("RMSE", "REL", "MAD"))
    if which == "linear":
        assert "predictor P = linear" in text and "linear (no training)" in _caption(narrow, "Patterns on RGB")
        for phrase in ("DepthRecon", "network trained", "trained network", "networks trained", "trained on that"):
            assert phrase not in text, phrase
        assert "network vs linear" not in heads
        assert "P = linear" in qcap and "predictors linear interpolation;" in bpm
        train = _caption(narrow, "Training curves")
        assert "RGB2Q translator" in train and "depth-completion" not in train
    else:
        assert "metric M = REL" in text and "from the M = REL pipeline" in text
        assert "M = RMSE" not in text and "from the M = RMSE" not in text
        assert "M = REL" in qcap and "relative error" in qcap and "squared error" not in qcap
        assert "frame's REL" in _caption(narrow, "Patterns on RGB")
        assert "validation REL" in _caption(narrow, "Sigma sweep")
        assert "DepthReconRand (fusionnet) (this run's trained network) and linear interpolation" in bpm
        assert "network vs linear" in heads


def test_qmap_comparison_cell_of_the_run_is_its_stored_q_map(linear_run, rel_run):
    """The Q-map comparison recomputes the run's own (P, B, M) cell exactly as stage qmaps did, so
    the figure's maps are the pipeline's Q maps, with a trained P as with interpolation."""
    import numpy as np

    from qguide.pipeline import Run
    from qguide.pipeline.evaluation_stages import qmap_of
    from qguide.pipeline.qmap_stage import QMAP_REGION

    for rundir, metric in ((linear_run, "rmse"), (rel_run, "rel")):
        info = json.loads((rundir / "evaluate" / "qmaps_bpm.json").read_text())
        cfg = load_config(rundir / "config.toml")
        run = Run(rundir, cfg, progress=False, log=lambda _m: None)
        test = run.split("test")
        f = test[test.names.index(info["frames"][0])]
        stored = run.layout.qmaps().load("test", f.name, f.shape)
        q = qmap_of(run.predictor_for("random"), f, info["budgets"][0], cfg.sampling.J, metric, run.dt, run.seed,
                    QMAP_REGION)
        assert np.array_equal(q, stored)
        assert info["run_metric"] == metric and info["metrics"] == ["rmse", "rel", "mad"]
        other = qmap_of(run.predictor_for("random"), f, info["budgets"][1], cfg.sampling.J, metric, run.dt,
                        run.seed, QMAP_REGION)
        assert not np.array_equal(other, stored)  # B/10 is another map
        assert (rundir / "evaluate" / "fig_qmaps_bpm.png").is_file()
        assert (rundir / "report" / "fig_training.png").is_file()
        # the two passes of the two-pass rule, drawn by the report and embedded in it
        assert (rundir / "report" / "fig_twopass.png").is_file()
        html = (rundir / "report.html").read_text(encoding="utf-8")
        assert "The two passes of Two-pass rule (depth edges of a first pass) and Two-pass (ours, RGB-D Q-hat)" in html


def test_bad_frame_fail_or_skip(tmp_path):
    from qguide.data.synthetic import write_synthetic_dataset

    data = tmp_path / "data"
    write_synthetic_dataset(data, 6, 64, 48, seed=3, workers=1)
    bad = sorted((data / "train" / "GT").iterdir())[1]
    bad.write_bytes(bad.read_bytes()[:50])
    common = ["--set", "data.sources.0.format=reference", "--set", f"data.sources.0.root={data}", "--set", "data.sources.0.options={}",
              "--set", "evaluation.figures=1",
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


def test_two_pass_rule_patterns_hold_their_first_pass(reference_run):
    """Every stored twopass_rule pattern has exactly B pixels and the coarse grid of its chosen share."""
    import numpy as np

    from qguide.patterns.twopass import first_pass
    from qguide.pipeline.layout import RunLayout

    rundir, _ = reference_run
    table = json.loads((rundir / "table1.json").read_text())
    share = table["sampling"]["twopass_rule"]["grid_fraction"]
    assert share in (0.5, 0.3, 0.7)
    store = RunLayout(rundir).patterns("twopass_rule")
    files = sorted((rundir / "patterns_importance" / "twopass_rule").rglob("*.npz"))
    assert len(files) == 6
    shape, budget = tuple(table["frame_shape"]), table["budget"]
    for f in files:
        mask = store.load_mask(f.parent.name, f.stem, shape)
        assert mask.sum() == budget
        assert not (first_pass(shape, budget, share) & ~mask).any()


def test_two_pass_learned_patterns_hold_their_first_pass(reference_run):
    """Every stored twopass pattern has exactly B pixels, the coarse grid of its chosen share among
    them (so the second pass re-measures none of them)."""
    import numpy as np

    from qguide.patterns.twopass import first_pass
    from qguide.pipeline.layout import RunLayout

    rundir, _ = reference_run
    table = json.loads((rundir / "table1.json").read_text())
    chosen = json.loads((rundir / "sigma_rgbd2q" / "sigma.json").read_text())["twopass"]
    assert chosen["grid_fraction"] in (0.5, 0.3, 0.7)
    store = RunLayout(rundir).patterns("twopass")
    files = sorted((rundir / "patterns_rgbd2q" / "twopass").rglob("*.npz"))
    assert len(files) == 6
    shape, budget = tuple(table["frame_shape"]), table["budget"]
    for f in files:
        mask = store.load_mask(f.parent.name, f.stem, shape)
        first = first_pass(shape, budget, chosen["grid_fraction"])
        assert mask.sum() == budget and not (first & ~mask).any()
        assert (mask & ~first).sum() == budget - first.sum()


def test_the_report_names_the_two_pass_kinds_chosen_sampling(reference_run):
    """The report's "chosen" line gives every two-pass kind's sigma, blur and first-pass share:
    twopass_rule's from the sigma stage, twopass's from its own (sigma_rgbd2q)."""
    from qguide.patterns.kinds import KINDS
    from qguide.pipeline.layout import RunLayout

    rundir, _ = reference_run
    html = (rundir / "report.html").read_text(encoding="utf-8")
    line = next(ln for ln in html.splitlines() if "Chosen on the validation split" in ln)
    for kind in ("twopass_rule", "twopass"):
        c = json.loads(RunLayout(rundir).sigma_file_of(kind).read_text())[kind]
        rule = ", the rule's map (the learned one did not beat it on validation)" if c.get("map") == "rule" else ""
        assert (f"{KINDS[kind].short}: <b>sigma {c['sigma']:g} px, blur {c['smoothing']:g} px, "
                f"first-pass share {c['grid_fraction']:g}{rule}</b>") in line, kind
    assert "Importance (Q-hat): <b>sigma" in line and "px, grid share" in line  # the one-pass kinds as before


def test_the_learned_map_is_checked_against_the_rule_on_validation(reference_run):
    """sigma_rgbd2q records the paired check of the learned map against twopass_rule's at the rule's
    chosen sampling; where it keeps the rule, twopass takes the rule's sampling and its stored
    patterns are twopass_rule's; where it keeps the learned map, the sampling is the sweep's best."""
    import numpy as np

    from qguide.pipeline.layout import RunLayout

    rundir, _ = reference_run
    res = json.loads((rundir / "sigma_rgbd2q" / "sigma.json").read_text())
    check, chosen = res["twopass_map_check"], res["twopass"]
    rule = json.loads((rundir / "sigma" / "sigma.json").read_text())["twopass_rule"]
    assert check["rule"] == "twopass_rule" and check["frames"] == 1 and check["map"] in ("learned", "rule")
    assert check["rule_sampling"] == {k: rule[k] for k in ("sigma", "smoothing", "grid_fraction")}
    assert (check["map"] == "learned") == (check["bound"] < 0)
    lay = RunLayout(rundir)
    if check["map"] == "rule":
        assert chosen == {**check["rule_sampling"], "map": "rule"}
        for f in sorted((rundir / "patterns_rgbd2q" / "twopass").rglob("*.npz")):
            shape = tuple(json.loads((rundir / "table1.json").read_text())["frame_shape"])
            np.testing.assert_array_equal(lay.patterns("twopass").load_mask(f.parent.name, f.stem, shape),
                                          lay.patterns("twopass_rule").load_mask(f.parent.name, f.stem, shape))
    else:
        assert chosen == check["learned_sampling"]


def test_a_twopass_that_kept_its_rule_stores_the_rules_patterns_and_the_sensor_agrees(reference_run, tmp_path,
                                                                                     monkeypatch):
    """The rule's side of the check, whichever side the tiny run took: where the check keeps the
    rule, sigma_rgbd2q gives twopass the rule's sampling, patterns_rgbd2q stores twopass_rule's
    patterns, and the run as a sensor places the same pattern without its translator's map."""
    import numpy as np

    from qguide import Sampler
    from qguide.data.datasets import load_reference_split
    from qguide.pipeline import sampling_stages
    from qguide.pipeline.layout import RunLayout
    from qguide.qmaps import sparse_from_mask

    check = sampling_stages.learned_map_check
    monkeypatch.setattr(sampling_stages, "learned_map_check", lambda *a, **k: {**check(*a, **k), "map": "rule"})
    rundir, _ = reference_run
    run = tmp_path / "rule"
    shutil.copytree(rundir, run)
    cfg = load_config("tiny", overrides=["data.sources.0.options.frames=6", "evaluation.figures=1"])
    run_pipeline(run, cfg, stages=["sigma_rgbd2q", "patterns_rgbd2q"], progress=False, log=lambda _m: None, force=True)
    rule = json.loads((run / "sigma" / "sigma.json").read_text())["twopass_rule"]
    chosen = json.loads((run / "sigma_rgbd2q" / "sigma.json").read_text())["twopass"]
    assert chosen == {**{k: rule[k] for k in ("sigma", "smoothing", "grid_fraction")}, "map": "rule"}
    lay = RunLayout(run)
    shape = tuple(json.loads((run / "table1.json").read_text())["frame_shape"])
    files = sorted((run / "patterns_rgbd2q" / "twopass").rglob("*.npz"))
    assert len(files) == 6
    for f in files:
        np.testing.assert_array_equal(lay.patterns("twopass").load_mask(f.parent.name, f.stem, shape),
                                      lay.patterns("twopass_rule").load_mask(f.parent.name, f.stem, shape))
    s = Sampler.from_run(run, device="cpu")
    assert s.spec.kind_sampling["twopass"]["map"] == "rule" and s.map_kind("twopass").name == "twopass_rule"
    f = load_reference_split(run / "data", "test")[0]
    budget = json.loads((run / "table1.json").read_text())["budget"]
    first = s.first_pass(f.rgb, budget, "twopass")
    mask = s.pattern(f.rgb, budget, "twopass", first=sparse_from_mask(f.depth, first, 100.0))
    np.testing.assert_array_equal(mask, lay.patterns("twopass").load_mask("test", f.name, f.shape))


def test_the_twopass_kind_changes_nothing_else_in_the_run(reference_run, tmp_path):
    """Without the twopass kind, a copy of the run reruns only the evaluation (no other stage's
    fingerprint depends on it) and every other row of Table 1 is the same, number for number."""
    from qguide.patterns.kinds import KINDS, register_kind, unregister_kind

    rundir, _ = reference_run
    kind = KINDS["twopass"]
    unregister_kind("twopass")
    try:
        ran, _ = _rerun_copy(rundir, tmp_path / "without", "evaluation.figures=1")
    finally:
        register_kind(kind)
    assert ran == {"evaluate", "table1", "report"}
    with_it, without = _table(rundir), _table(tmp_path / "without")
    assert set(with_it) - set(without) == {"twopass"}
    assert {k: v for k, v in with_it.items() if k != "twopass"} == without


def test_the_run_as_a_sensor_places_its_twopass_patterns(reference_run):
    """Sampler.from_run finds the run's rgbd2q network and chosen share: the first pass, then the
    full pattern of a test frame from its returns, is the pattern the run stored for it."""
    import numpy as np

    from qguide import Sampler
    from qguide.data.datasets import load_reference_split
    from qguide.pipeline.layout import RunLayout
    from qguide.qmaps import sparse_from_mask

    rundir, _ = reference_run
    table = json.loads((rundir / "table1.json").read_text())
    s = Sampler.from_run(rundir, device="cpu")
    assert set(s.spec.translators) == {"rgbd2q"}
    f = load_reference_split(rundir / "data", "test")[0]
    budget = table["budget"]
    first = s.first_pass(f.rgb, budget, "twopass")
    mask = s.pattern(f.rgb, budget, "twopass", first=sparse_from_mask(f.depth, first, 100.0))
    assert mask.sum() == budget and not (first & ~mask).any()
    np.testing.assert_array_equal(mask, RunLayout(rundir).patterns("twopass").load_mask("test", f.name, f.shape))
