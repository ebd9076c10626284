"""One metric object for guidance, loss and report: a metric registered by the user gets a Table 1
column (JSON, Markdown, HTML), a pipeline branch of its own, a report caption and a column of
``simulate``'s CSV, with no other edit; the built-ins are declared the same way."""

import csv
import json

import numpy as np
import pytest

from qguide.core.config import load_config
from qguide.core.errors import ConfigError, ConfigTypeError
from qguide.evaluate.protocol import combine_tables, summarise, table_markdown
from qguide.metrics import (METRICS, columns_salt, comparison_metrics, depth_metrics, evaluate, get_metric,
                            headline_metrics, register_metric, table_metrics)
from qguide.pipeline import fingerprints, run_pipeline

NAME = "phuber"
CAPTION = "pseudo-Huber error sqrt(1 + e²) − 1 with a 1 m knee, robust to outliers of the completion"
LINEAR = ["predictor.name=linear", "data.sources.0.options.frames=6", "data.sources.0.options.width=64", "data.sources.0.options.height=48", "sampling.J=3",
          "evaluation.figures=1", "evaluation.random_patterns=2", "evaluation.bootstrap=50",
          "sampling.search.sigma=[2.0]", "sampling.search.smoothing=[0.0]", "run.workers=1", "train.rgb2q.epochs=1"]


def _phuber(y, p):
    """A robust absolute error (pseudo-Huber, knee 1 m): operators only, so NumPy and torch."""
    return ((y - p) ** 2 + 1.0) ** 0.5 - 1.0


@pytest.fixture
def phuber():
    """``phuber`` registered for one test, with a header and number format of its own."""
    m = register_metric(NAME, _phuber, header="pHuber", fmt=".3f", q_term="pseudo-Huber error",
                        caption=CAPTION, overwrite=True)
    try:
        yield m
    finally:
        METRICS.pop(NAME, None)


def _cfg(*extra):
    return load_config(preset="tiny", overrides=[*LINEAR, *extra])


def test_builtins_are_declared_through_register_metric():
    assert table_metrics() == ("rmse", "rel", "mad")
    rmse, rel, mad = (get_metric(m) for m in ("rmse", "rel", "mad"))
    assert (rmse.header, rmse.unit, rmse.q_unit, rmse.relative) == ("RMSE", "m", "m²", False)
    assert (rel.header, rel.unit, rel.relative) == ("REL", "", True)
    assert mad.label(0.5) == "MAD 0.5 m" and rel.label() == "REL"
    assert "Eq. 2" in rmse.caption and "Eq. 3" in rel.caption
    assert headline_metrics(table_metrics()) == ["rmse", "rel"]
    assert comparison_metrics(table_metrics(), ["mad"]) == ["rmse", "rel", "mad"]


def test_register_metric_options_are_checked():
    with pytest.raises(ConfigError, match="fmt 'x' is not a number format"):
        register_metric("bad_fmt", _phuber, fmt="x")
    with pytest.raises(ConfigTypeError, match="relative must be True or False"):
        register_metric("bad_rel", _phuber, relative="yes")
    with pytest.raises(ConfigTypeError, match="header must be a string"):
        register_metric("bad_header", _phuber, header=3)
    assert not {"bad_fmt", "bad_rel", "bad_header"} & set(METRICS)
    m = register_metric("rel_only_test", lambda y, p: abs(y - p) / y, relative=True, column=False)
    try:
        assert m.unit == "" and m.header == "REL_ONLY_TEST" and "rel_only_test" not in table_metrics()
        assert "rel_only_test" not in depth_metrics(np.array([2.0]), np.array([1.0]))
    finally:
        METRICS.pop("rel_only_test")


def test_metric_loss_is_the_mean_of_q_over_valid_pixels(phuber):
    torch = pytest.importorskip("torch")
    from qguide.training.tasks import loss_for_metric

    y = torch.tensor([[2.0, 4.0, 0.0]])
    p = torch.tensor([[1.0, 4.0, 9.0]], requires_grad=True)
    valid = y > 0
    loss = loss_for_metric(NAME)(p, y, valid)
    assert loss.item() == pytest.approx((np.sqrt(2.0) - 1.0) / 2)
    loss.backward()
    assert p.grad[0, 2].item() == 0.0  # no gradient outside the valid pixels
    assert loss.item() == pytest.approx(phuber.loss(p, y, valid).item())


def test_registered_metric_is_a_column_of_every_table(phuber):
    y = np.array([[1.0, 2.0, 4.0]])
    p = np.array([[1.5, 2.0, 1.0]])
    d = depth_metrics(y, p, 100.0)
    assert list(d)[:4] == ["rmse", "rel", "mad", NAME] and d[NAME] == pytest.approx(evaluate(NAME, y, p, 100.0))
    rows = [{"frame": f"f{i}", "pattern": k, "network": "own", **{m: v * (1 + i) for m, v in d.items()}}
            for i in range(3) for k in ("random", "grid", "importance")]
    table = summarise(rows, n_boot=10)
    assert set(table["patterns"]["grid"]) == {"rmse", "rel", "mad", NAME}
    md = table_markdown(table)
    assert "| pHuber [95% CI] |" in md and f"{table['patterns']['grid'][NAME]:.3f} [" in md
    assert "vs random (pHuber)" not in md  # compared only with a branch of its own (or as the headline)
    both = combine_tables({"rmse": table, NAME: table}, "rmse")
    assert both["columns"][NAME] == NAME and "vs random (pHuber)" in table_markdown(both)


def test_registering_a_metric_reruns_only_the_evaluation():
    cfg = _cfg()
    before = fingerprints(cfg)
    register_metric(NAME, _phuber, overwrite=True)
    try:
        assert columns_salt()[-1] == (NAME,)
        after = fingerprints(cfg)
    finally:
        METRICS.pop(NAME)
    changed = {s for s in before if before[s] != after[s]}
    assert changed == {"evaluate", "table1", "report"}


@pytest.fixture(scope="module")
def phuber_run(tmp_path_factory):
    """A linear-interpolation tiny run with ``evaluation.metrics = ["phuber"]``, the metric registered
    only in this process."""
    register_metric(NAME, _phuber, header="pHuber", fmt=".3f", q_term="pseudo-Huber error", caption=CAPTION,
                    overwrite=True)
    rundir = tmp_path_factory.mktemp("phuber") / "run"
    try:
        run_pipeline(rundir, _cfg(f'evaluation.metrics=["{NAME}"]'), progress=False, log=lambda _m: None)
    finally:
        METRICS.pop(NAME, None)
    return rundir


def test_registered_metric_gets_column_branch_and_caption(phuber_run):
    t = json.loads((phuber_run / "table1.json").read_text())
    assert t["columns"] == {"rmse": "rmse", "rel": "rmse", "mad": "rmse", NAME: NAME}
    first = json.loads((phuber_run / "evaluate" / "table1.json").read_text())
    branch = json.loads((phuber_run / f"M_{NAME}" / "evaluate" / "table1.json").read_text())
    assert branch["metric"] == NAME
    for k in t["patterns"]:
        assert t["patterns"][k][NAME] == branch["patterns"][k][NAME]
        assert t["patterns"][k]["rmse"] == first["patterns"][k]["rmse"]
    # the branch's Q maps are Algorithm 1 with the metric's own q
    qa = sorted((phuber_run / "qmaps" / "test").glob("*.npz"))[0]
    qb = phuber_run / f"M_{NAME}" / "qmaps" / "test" / qa.name
    assert not np.allclose(np.load(qa)["q"], np.load(qb)["q"])
    with open(phuber_run / "evaluate" / "per_frame.csv", newline="") as fh:
        assert NAME in next(csv.reader(fh))
    md = (phuber_run / "table1" / "table1.md").read_text()
    assert md.startswith("Columns: RMSE from the M = RMSE pipeline, REL from the M = RMSE pipeline, "
                         "MAD from the M = RMSE pipeline, pHuber from the M = pHuber pipeline.")
    assert "| pHuber [95% CI] |" in md and "vs random (pHuber)" in md
    html = (phuber_run / "report.html").read_text()
    assert "<th>pHuber</th>" in html and "<th>pHuber vs random</th>" in html
    assert f"pHuber: {CAPTION}" in html.replace("&#x27;", "'")
    qinfo = json.loads((phuber_run / "evaluate" / "qmaps_bpm.json").read_text())
    assert qinfo["metrics"] == ["rmse", "rel", "mad", NAME]


def test_registered_metric_is_a_column_of_simulate(phuber_run, phuber, tmp_path):
    from qguide.data import load_reference_split
    from qguide.sensor.sampler import Sampler
    from qguide.sensor.simulate import simulate

    frames = load_reference_split(phuber_run / "data", "test")
    sampler = Sampler.from_checkpoints(predictor="linear")
    res = simulate(sampler, frames, 0.05, "grid", depth_threshold=100.0)
    res.to_csv(tmp_path / "sim.csv")
    with open(tmp_path / "sim.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert float(rows[0][NAME]) == pytest.approx(res.rows[0][NAME]) and res.rows[0][NAME] > 0
    assert res.summary["metrics"] == ["rmse", "rel", "mad", NAME] and "pHuber " in res.describe()
