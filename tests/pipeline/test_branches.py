"""Table 1 as the paper made it (a pipeline branch per metric), seed sweeps, the edges baseline."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from qguide.core.config import load_config
from qguide.core.errors import ConfigError
from qguide.evaluate.protocol import aggregate_tables, combine_tables
from qguide.pipeline import fingerprints, run_pipeline, stage_table

pytestmark = pytest.mark.slow  # end-to-end runs of the pipeline; `make test` runs them, `make test-fast` skips them

LINEAR = ["predictor.name=linear", "data.sources.0.options.frames=6", "data.sources.0.options.width=64", "data.sources.0.options.height=48", "sampling.J=3",
          "evaluation.figures=1", "evaluation.random_patterns=2", "evaluation.bootstrap=50",
          "sampling.search.sigma=[1.0, 2.0]", "sampling.search.smoothing=[0.0]", "run.workers=1", "train.rgb2q.epochs=1"]


def _cfg(*extra):
    return load_config(preset="tiny", overrides=[*LINEAR, *extra])


def test_branch_stages_share_what_does_not_depend_on_m():
    names = [s.name for s in stage_table(_cfg('evaluation.metrics=["rel"]'))]
    for st in ("qmaps", "rgb2q", "qhat", "sigma", "patterns_importance", "recon_random", "recon_importance",
               "evaluate"):
        assert st in names and f"{st}@rel" in names
    for shared in ("data", "check", "patterns_fixed", "gofer", "table1", "report"):
        assert shared in names and f"{shared}@rel" not in names
    a = fingerprints(_cfg())
    b = fingerprints(_cfg('evaluation.metrics=["rel"]'))
    assert all(a[s] == b[s] for s in a if s not in ("table1", "report"))  # the first branch is untouched
    with pytest.raises(ConfigError, match="evaluation.metrics: unknown metric"):
        _cfg('evaluation.metrics=["psnr"]')
    with pytest.raises(ConfigError, match="listed twice"):
        _cfg('evaluation.metrics=["rel", "rel"]')


def test_combine_tables_takes_each_column_from_its_branch():
    def table(v):
        pats = {"random": {"rmse": v, "rel": v / 10, "mad": v / 2}, "importance": {"rmse": v / 2, "rel": v / 20,
                                                                                   "mad": v / 4}}
        return {"patterns": pats, "ci95": {k: {m: [x * 0.9, x * 1.1] for m, x in r.items()} for k, r in pats.items()},
                "relative_to_random": {k: {m: x / pats["random"][m] - 1 for m, x in r.items()} for k, r in pats.items()},
                "win_rate": {"random": {"rmse": 0.9, "rel": 0.8, "mad": 0.7}}, "metric": "?"}

    t = combine_tables({"rmse": table(1.0), "rel": table(3.0)}, "rmse")
    assert t["columns"] == {"rmse": "rmse", "rel": "rel", "mad": "rmse"}
    assert t["patterns"]["random"] == {"rmse": 1.0, "rel": 0.3, "mad": 0.5}
    assert t["ci95"]["importance"]["rel"] == pytest.approx([0.135, 0.165])


@pytest.fixture(scope="module")
def matched_run(tmp_path_factory):
    rundir = tmp_path_factory.mktemp("br") / "run"
    run_pipeline(rundir, _cfg('evaluation.metrics=["rel"]'), progress=False, log=lambda _m: None)
    return rundir


def test_m_matched_table1(matched_run):
    t = json.loads((matched_run / "table1.json").read_text())
    assert t["columns"] == {"rmse": "rmse", "rel": "rel", "mad": "rmse"}
    rmse = json.loads((matched_run / "evaluate" / "table1.json").read_text())
    rel = json.loads((matched_run / "M_rel" / "evaluate" / "table1.json").read_text())
    for k in t["patterns"]:
        assert t["patterns"][k]["rmse"] == rmse["patterns"][k]["rmse"]
        assert t["patterns"][k]["rel"] == rel["patterns"][k]["rel"]
    # the REL branch has its own Q maps (Algorithm 1 with q = |y - y_hat| / y)
    qa = sorted((matched_run / "qmaps" / "test").glob("*.npz"))[0]
    qb = matched_run / "M_rel" / "qmaps" / "test" / qa.name
    assert not np.allclose(np.load(qa)["q"], np.load(qb)["q"])
    html = (matched_run / "report.html").read_text()
    assert "REL from the M = REL pipeline" in html
    md = (matched_run / "table1" / "table1.md").read_text()
    assert md.startswith("Columns: RMSE from the M = RMSE pipeline, REL from the M = REL pipeline")


def test_edges_baseline_row(matched_run):
    t = json.loads((matched_run / "table1.json").read_text())
    assert "edges" in t["patterns"] and "edges" in t["win_rate"]
    assert len(list((matched_run / "patterns_importance" / "edges").rglob("*.npz"))) == 6
    sig = json.loads((matched_run / "sigma" / "sigma.json").read_text())
    assert "edges" in sig and all("edges" in r for r in sig["sweep"])


def test_grid_share_chosen_on_validation_and_used(matched_run):
    """sampling.grid_fraction = 'auto' (the default): every (share, blur, sigma) is tried, each kind
    keeps its best triple, and the stored patterns are Gaussian sampling with exactly that triple."""
    from qguide.core.config import load_config as _lc
    from qguide.data.datasets import load_reference_split
    from qguide.patterns import importance_pattern
    from qguide.pipeline.layout import RunLayout
    from qguide.core.store import PatternStore

    assert _lc(preset="tiny").sampling.grid_fraction == "auto"
    sig = json.loads((matched_run / "sigma" / "sigma.json").read_text())
    shares = _lc(preset="tiny").sampling.search["grid_fraction"]
    assert sorted({r["grid_fraction"] for r in sig["sweep"]}) == sorted(shares)
    assert len(sig["sweep"]) == len(shares) * 2  # x sigmas {1, 2} x blur {0}
    for k in sig["kinds"]:  # a two-pass kind sweeps first-pass shares of its own ("sweep_shares")
        best = min((r for r in sig["sweep"] + sig.get("sweep_shares", []) if k in r), key=lambda r: r[k])
        assert sig[k] == {key: best[key] for key in ("sigma", "smoothing", "grid_fraction")}
    ds = load_reference_split(matched_run / "data", "test")
    f = ds[0]
    lay = RunLayout(matched_run)
    qhat = lay.qhats().load("test", f.name, f.shape)
    want = importance_pattern(qhat, int(json.loads((matched_run / "table1.json").read_text())["budget"]),
                              sig["importance"]["sigma"], smoothing=sig["importance"]["smoothing"],
                              grid_fraction=sig["importance"]["grid_fraction"])
    got = PatternStore(matched_run / "patterns_importance" / "importance").load_mask("test", f.name, f.shape)
    assert np.array_equal(got, want)


def test_report_compares_q_hat_and_patterns_across_branches(matched_run):
    import html as _html
    import re

    page = _html.unescape((matched_run / "report.html").read_text())
    assert (matched_run / "report" / "fig_metrics.png").stat().st_size > 5000
    cap = re.search(r"Q-hat and the importance pattern for (.*?)</figcaption>", page).group(1)
    sig = {m: json.loads((matched_run / d / "sigma" / "sigma.json").read_text())["importance"]
           for m, d in (("rmse", "."), ("rel", "M_rel"))}
    assert cap.startswith("M = RMSE and M = REL side by side")
    for m in ("rmse", "rel"):
        assert (f"M = {m.upper()} (sigma {sig[m]['sigma']:g} px, blur {sig[m]['smoothing']:g} px, "
                f"grid share {sig[m]['grid_fraction']:g})") in cap
    # a linear-P run trains only its translators: the curves say so, for both branches
    train = re.search(r"Training curves from each training folder(.*?)</figcaption>", page).group(1)
    assert "RGB2Q translator (Step 3): rgb2q and rgb2q@rel" in train and "depth-completion" not in train
    # the Q-map comparison over B, P and M is drawn once, by the first branch
    assert (matched_run / "evaluate" / "fig_qmaps_bpm.png").is_file()
    assert not (matched_run / "M_rel" / "evaluate" / "fig_qmaps_bpm.png").exists()


def test_aggregate_tables_mean_and_spread():
    def t(x):
        return {"patterns": {"random": {"rmse": x, "rel": 1.0}, "importance": {"rmse": x / 2, "rel": 0.5}},
                "relative_to_random": {"random": {"rmse": 0.0, "rel": 0.0},
                                       "importance": {"rmse": -0.5, "rel": -0.5 + x / 100}}}

    agg = aggregate_tables({"a": t(2.0), "b": t(4.0), "c": t(6.0)})
    assert agg["patterns"]["random"]["rmse"]["mean"] == 4.0
    assert agg["patterns"]["random"]["rmse"]["std"] == pytest.approx(2.0)
    assert agg["relative_to_random"]["importance"]["rel"]["values"] == pytest.approx([-0.48, -0.46, -0.44])


def test_sweep_cli_runs_each_seed_and_aggregates(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    args = [sys.executable, "-m", "qguide.cli", "sweep", "tiny", "--seeds", "0,1", "--out", str(tmp_path / "sw"),
            "--quiet", "--set", "data.sources.0.options.seed=0"] + [a for x in LINEAR for a in ("--set", x)]
    r = subprocess.run(args, capture_output=True, text=True, timeout=900, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    agg = json.loads((tmp_path / "sw" / "sweep.json").read_text())["all"]
    assert agg["runs"] == ["seed0", "seed1"]
    assert len(agg["patterns"]["importance"]["rmse"]["values"]) == 2
    # the data seed is fixed, so both runs saw the same frames
    a = sorted((tmp_path / "sw" / "seed0" / "data" / "test" / "RGB").iterdir())
    b = sorted((tmp_path / "sw" / "seed1" / "data" / "test" / "RGB").iterdir())
    assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]
    assert "mean ± std" in (tmp_path / "sw" / "sweep.md").read_text()


def test_further_branch_networks_start_from_the_first_branch(tmp_path):
    """train.recon_branch.warm_start: recon_<kind>@rel starts from recon_<kind>'s weights, trains
    train.recon_branch.epochs with M = REL, and depends on it; off keeps the branches independent."""
    from qguide.pipeline.stages import build_stages
    from qguide.core.store import file_digest

    net = ["predictor.name=unet", "predictor.size=tiny", "train.recon.epochs=2", "train.recon_finetune.epochs=1",
           'evaluation.metrics=["rel"]', "train.recon_branch.epochs=1"]
    off = {s.name: s for s in build_stages(_cfg(*net))}
    on_cfg = _cfg(*net, "train.recon_branch.warm_start=true")
    on = {s.name: s for s in build_stages(on_cfg)}
    assert "recon_grid" not in off["recon_grid@rel"].deps and "recon_grid" in on["recon_grid@rel"].deps
    assert "recon_random" in on["recon_random@rel"].deps
    a, b = fingerprints(_cfg(*net)), fingerprints(on_cfg)
    assert a["recon_grid"] == b["recon_grid"] and a["recon_grid@rel"] != b["recon_grid@rel"]
    wanted = ["data", "check", "patterns_fixed", "recon_random", "recon_grid", "recon_random@rel", "recon_grid@rel"]
    run = run_pipeline(tmp_path / "run", on_cfg, stages=wanted, progress=False, log=lambda _m: None)
    first = run.layout_for(None).checkpoint("grid")
    branch = run.layout_for("rel").checkpoint("grid")
    done = json.loads((branch.parent / "done.json").read_text())
    assert done["epochs_run"] == 1  # train.recon_branch.epochs (it equals recon_finetune's here)
    assert done["fingerprint"]["metric"] == "rel"
    # started from the first branch's grid network, not from DepthReconRand@rel
    assert done["fingerprint"]["init_from"] == file_digest(first)
    assert file_digest(first) != file_digest(run.layout_for("rel").checkpoint("random"))
    rand = json.loads((run.layout_for("rel").checkpoint("random").parent / "done.json").read_text())
    assert rand["fingerprint"]["init_from"] == file_digest(run.layout_for(None).checkpoint("random"))
    # an importance network samples its branch's own map: it starts from that branch's DepthReconRand
    assert "recon_importance" not in on["recon_importance@rel"].deps
    assert "recon_random@rel" in on["recon_importance@rel"].deps


def test_further_branch_translators_start_from_the_first_branch(tmp_path):
    """With train.rgb2q_branch.warm_start, rgb2q@rel and rgbd2q@rel start from the first branch's
    translators (recipes train.rgb2q_branch / train.rgbd2q_branch, the branch's own Q maps) and
    depend on them; the first branch is untouched; off (and the depth networks' switch alone)
    keeps the branches apart."""
    from qguide.core.store import file_digest
    from qguide.pipeline.stages import build_stages

    common = ['evaluation.metrics=["rel"]', "train.rgb2q_branch.epochs=1", "train.rgbd2q.epochs=2",
              "train.rgbd2q_branch.epochs=1"]
    switches = ("train.rgb2q_branch.warm_start=true",)
    off_cfg, on_cfg = _cfg(*common, "train.recon_branch.warm_start=true"), _cfg(*common, *switches)
    off = {s.name: s for s in build_stages(off_cfg)}
    on = {s.name: s for s in build_stages(on_cfg)}
    for t in ("rgb2q", "rgbd2q"):
        assert t not in off[f"{t}@rel"].deps and t in on[f"{t}@rel"].deps
        assert f"train.{t}_branch" in on[f"{t}@rel"].reads and f"train.{t}_branch" not in off[f"{t}@rel"].reads
    a, b = fingerprints(off_cfg), fingerprints(on_cfg)
    assert all(a[s] == b[s] for s in ("rgb2q", "rgbd2q", "qmaps")) and a["rgb2q@rel"] != b["rgb2q@rel"]
    paper_protocol = {s.name: s for s in build_stages(load_config(preset="7scenes"))}  # it sets no translator switch
    assert "rgb2q" not in paper_protocol["rgb2q@rel"].deps and "rgbd2q" not in paper_protocol["rgbd2q@rel"].deps
    more = fingerprints(_cfg(*common, *switches, "train.rgbd2q_branch.epochs=3"))
    changed = {k for k in b if b[k] != more[k]}
    assert "rgbd2q@rel" in changed and not changed & {"rgb2q", "rgbd2q", "rgb2q@rel", "qmaps@rel", "sigma@rel"}
    wanted = ["data", "check", "recon_random", "qmaps", "rgb2q", "rgbd2q", "recon_random@rel", "qmaps@rel",
              "rgb2q@rel", "rgbd2q@rel"]
    run = run_pipeline(tmp_path / "run", on_cfg, stages=wanted, progress=False, log=lambda _m: None)
    for t in ("rgb2q", "rgbd2q"):
        first = run.layout_for(None).stage_dir(t) / "best.safetensors"
        done = json.loads((run.layout_for("rel").stage_dir(t) / "done.json").read_text())
        assert done["fingerprint"]["init_from"] == file_digest(first)  # the first branch's weights
        assert done["epochs_run"] == 1  # train.<t>_branch.epochs
        first_done = json.loads((first.parent / "done.json").read_text())
        assert "init_from" not in first_done["fingerprint"]


def test_branch_importance_recipe_reaches_only_the_branch_own_pattern_networks():
    """train.recon_branch_importance: the recipe of a further branch's importance networks (started
    from the branch's DepthReconRand); what it does not set is train.recon_branch's. Only those
    stages read it."""
    from qguide.pipeline.recon_stages import recon_role, train_config

    net = ["predictor.name=unet", "predictor.size=tiny", "train.recon.epochs=5", "train.recon_finetune.epochs=3",
           'evaluation.metrics=["rel"]', "train.recon_branch.warm_start=true", "train.recon_branch.epochs=1"]
    base, more = _cfg(*net), _cfg(*net, "train.recon_branch_importance.epochs=4")
    a, b = fingerprints(base), fingerprints(more)
    changed = {k for k in a if a[k] != b[k]}
    assert {"recon_importance@rel", "recon_edges@rel"} <= changed
    assert not changed & {"recon_grid@rel", "recon_superpixel@rel", "recon_random@rel", "recon_importance",
                          "recon_grid", "sigma@rel", "qmaps@rel"}

    def epochs(cfg, kind, branch):
        return train_config(cfg, recon_role(cfg, kind, branch), 0, "cpu", False).epochs

    assert epochs(more, "importance", "rel") == 4
    assert epochs(more, "grid", "rel") == 1
    assert epochs(base, "importance", "rel") == 1  # not set: train.recon_branch's
    assert epochs(more, "importance", None) == 3  # the first branch: train.recon_finetune
    assert epochs(more, "random", None) == 5
