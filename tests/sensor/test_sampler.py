"""qguide.Sampler on a tiny finished run: patterns, completion, any frame size, CLI, models, simulation."""

import csv
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from qguide.cli import main as qguide_main
from qguide.data import load_reference_split, read_depth
from qguide.core.errors import ConfigError, DataError
from qguide.patterns import SensorConstraints, check_pattern
from qguide.pipeline.layout import RunLayout
from qguide.sensor.sampler import Sampler, scatter_sparse

ROOT = Path(__file__).resolve().parents[2]
TINY = ["--set", "data.sources.0.options.frames=6", "--set", "evaluation.figures=0", "--set", "evaluation.bootstrap=50"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A finished tiny run folder (64x48 frames, tiny networks)."""
    rundir = tmp_path_factory.mktemp("sampler") / "run"
    assert qguide_main(["run", "tiny", "--out", str(rundir), "--quiet", *TINY]) == 0
    return rundir


@pytest.fixture(scope="module")
def sampler(run):
    return Sampler.from_run(run, completion="network")  # the self-check (default "auto"): tests/test_selfcheck.py


@pytest.fixture(scope="module")
def frames(run):
    return {sp: load_reference_split(run / "data", sp) for sp in ("train", "validation", "test")}


@pytest.fixture(scope="module")
def fixture_models(run, tmp_path_factory):
    """A folder of model folders holding one model packaged from the tiny run."""
    from qguide.sensor.models import package_run

    root = tmp_path_factory.mktemp("models")
    package_run(run, root / "tinyfixture", "tinyfixture", description="tiny test model")
    return root


def _cli(*args, env_extra=None):
    env = dict(os.environ, OMP_NUM_THREADS="1", **(env_extra or {}))
    return subprocess.run([sys.executable, "-m", "qguide.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=300, env=env)


def _one_line_error(r, needle):
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.startswith("qguide: error:")]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


# ------------------------------------------------------------------ the run's own results
def test_from_run_reproduces_stored_importance_patterns(run, sampler, frames):
    lay = RunLayout(run)
    store = lay.patterns("importance")
    B = sampler.spec.train_budget
    n = 0
    for sp, ds in frames.items():
        for f in ds:
            mask = sampler.pattern(f.rgb, B)
            assert np.array_equal(mask, store.load_mask(sp, f.name, f.shape)), (sp, f.name)
            n += 1
    assert n == 6
    # the same Q-hat as the run's qhat stage
    f = frames["test"][0]
    assert np.array_equal(sampler.qhat(f.rgb), lay.qhats().load("test", f.name, f.shape))


def test_from_run_reproduces_stored_edges_patterns_and_network(run, sampler, frames):
    """The image-edges baseline from RGB alone: the run's sigma for it, its patterns and its network."""
    lay = RunLayout(run)
    chosen = json.loads(lay.sigma_file.read_text())["edges"]
    assert sampler.spec.kind_sampling["edges"]["sigma"] == chosen["sigma"]
    # the grid share the sigma stage chose (sampling.grid_fraction = "auto") travels with the model
    assert sampler.spec.kind_sampling["edges"]["grid_fraction"] == chosen["grid_fraction"]
    imp = json.loads(lay.sigma_file.read_text())["importance"]
    assert sampler.spec.sampling["grid_fraction"] == imp["grid_fraction"]
    assert sampler.sampling_for(frames["test"][0].shape, sampler.spec.train_budget, "edges")["grid_fraction"] == \
        chosen["grid_fraction"]
    assert "edges" in sampler.kinds and sampler.network_for("edges") == "edges"
    store = lay.patterns("edges")
    B = sampler.spec.train_budget
    for sp, ds in frames.items():
        for f in ds:
            assert np.array_equal(sampler.pattern(f.rgb, B, "edges"), store.load_mask(sp, f.name, f.shape)), (sp, f.name)
    from qguide.predictors import create_predictor

    f = frames["test"][0]
    sparse = sampler.sense(f.depth, store.load_mask("test", f.name, f.shape))
    net = create_predictor(sampler.spec.predictor, checkpoint=lay.checkpoint("edges"))
    assert np.array_equal(sampler.complete(f.rgb, sparse, "edges"), net.predict(f.rgb[None], sparse[None])[0])


def test_complete_equals_the_runs_network(run, sampler, frames):
    from qguide.predictors import create_predictor

    f = frames["test"][0]
    lay = RunLayout(run)
    for kind in ("importance", "grid", "random"):
        mask = lay.patterns("importance").load_mask("test", f.name, f.shape)
        sparse = sampler.sense(f.depth, mask)
        ref = create_predictor("fusionnet", checkpoint=lay.checkpoint(kind)).predict(f.rgb[None], sparse[None])[0]
        got = sampler.complete(f.rgb, sparse, kind)
        assert got.dtype == np.float32 and np.array_equal(got, ref), kind
    assert sampler.network_for("random_valid") == "random"


def test_batches_equal_single_frames(sampler, frames):
    ds = frames["train"]
    rgb = np.stack([ds[i].rgb for i in range(3)])
    depth = np.stack([ds[i].depth for i in range(3)])
    masks = sampler.pattern(rgb, 0.02)
    assert masks.shape == (3, 48, 64)
    for i in range(3):
        assert np.array_equal(masks[i], sampler.pattern(rgb[i], 0.02))
    sparse = sampler.sense(depth, masks)
    dense = sampler.complete(rgb, sparse)
    for i in range(3):
        assert np.array_equal(dense[i], sampler.complete(rgb[i], sparse[i]))


def test_simulate_matches_table1(run, sampler, frames):
    from qguide.core.atomic import read_json
    from qguide.sensor.simulate import simulate

    res = simulate(sampler, frames["test"], sampler.spec.train_budget, "importance")
    table = read_json(run / "table1.json")
    assert res.summary["frames"] == 1 and res.rows[0]["samples"] == sampler.spec.train_budget
    for m in ("rmse", "rel", "mad"):
        assert res.summary[m] == pytest.approx(table["patterns"]["importance"][m], rel=1e-6)
    assert res.summary["fps"] > 0 and res.rows[0]["pattern_ms"] > 0


def test_compare_qhat_scales(run):
    from qguide.sensor.models import comparison_markdown
    from qguide.sensor.simulate import compare_qhat_scales

    cmp = compare_qhat_scales(run, [0.5])
    full, half = cmp["rows"]
    assert full["qhat_scale"] == 1.0 and full["overlap"] == 1.0 and full["identical"] == 1
    assert full["distance_px"] == 0.0 and full["inside"]
    assert full["rmse"] == pytest.approx(cmp["table1_mean"], rel=1e-6)
    assert half["qhat_scale"] == 0.5 and np.isfinite(half["rmse"]) and half["distance_px"] >= 0
    md = comparison_markdown(cmp)
    assert md.count("\n| ") >= 2 and "| 0.5 |" in md


# ------------------------------------------------------------------ patterns: exact budgets
CONSTRAINTS = [{}, {"max_per_row": 4}, {"min_distance": 2.0}, {"column_bands": 4, "max_per_band": 70},
               {"roi": "left"}]


@pytest.mark.parametrize("kind", ["importance", "edges", "random", "random_valid", "grid", "superpixel"])
@pytest.mark.parametrize("cons", CONSTRAINTS, ids=["none", "rows", "distance", "bands", "roi"])
@pytest.mark.parametrize("scale", [1, 2])
def test_exact_budget_every_kind(sampler, frames, kind, cons, scale):
    f = frames["test"][0]
    rgb = np.repeat(np.repeat(f.rgb, scale, 0), scale, 1)
    h, w = rgb.shape[:2]
    cons = dict(cons)
    if cons.get("roi") == "left":
        roi = np.zeros((h, w), bool)
        roi[:, : w // 2] = True
        cons["roi"] = roi
    B = 50 * scale
    valid = np.ones((h, w), bool)
    valid[: h // 3] = False
    opts = {"valid": valid} if kind == "random_valid" else {}
    mask = sampler.pattern(rgb, B, kind, seed=3, **opts, **cons)
    assert mask.shape == (h, w) and mask.dtype == bool and int(mask.sum()) == B
    if cons:
        assert check_pattern(mask, SensorConstraints(**cons)) == []
    if kind == "random_valid":
        assert not (mask & ~valid).any()
    # a fraction budget is the same count
    frac = sampler.pattern(rgb, 0.02, kind, seed=3, **opts, **cons)
    assert int(frac.sum()) == round(0.02 * h * w)


def test_random_is_seeded(sampler, frames):
    rgb = frames["test"][0].rgb
    a = sampler.pattern(rgb, 40, "random", seed=1)
    assert np.array_equal(a, sampler.pattern(rgb, 40, "random", seed=1))
    assert not np.array_equal(a, sampler.pattern(rgb, 40, "random", seed=2))


def test_pattern_refusals(sampler, frames):
    rgb = frames["test"][0].rgb
    with pytest.raises(ConfigError, match="larger than the frame"):
        sampler.pattern(rgb, 48 * 64 + 1)
    with pytest.raises(ConfigError, match="true Q"):
        sampler.pattern(rgb, 10, "oracle")
    with pytest.raises(ConfigError, match="closed-loop"):
        sampler.pattern(rgb, 10, "gofer")
    with pytest.raises(ConfigError, match="unknown pattern kind"):
        sampler.pattern(rgb, 10, "nosuchkind")
    with pytest.raises(ConfigError, match="did you mean 'max_per_row'"):
        sampler.pattern(rgb, 10, max_per_rows=3)
    with pytest.raises(ConfigError, match="needs valid="):
        sampler.pattern(rgb, 10, "random_valid")
    with pytest.raises(ConfigError, match="infeasible"):
        sampler.pattern(rgb, 200, max_per_row=2)
    with pytest.raises(DataError, match="uint8"):
        sampler.pattern(rgb.astype(np.float32), 10)
    with pytest.raises(DataError, match="shape"):
        sampler.pattern(rgb[..., :2], 10)


# ------------------------------------------------------------------ any frame size
def test_resolution_rule(sampler):
    assert sampler.scale((48, 64)) == 1.0
    assert sampler.scale((52, 68)) == 1.0  # within the tolerance: runs at its own size
    assert sampler.scale((96, 128)) == pytest.approx(0.5)
    assert sampler._net_size((96, 128), 0.5) == (48, 64)
    assert sampler._net_size((30, 40), sampler.scale((30, 40))) == (48, 64)
    B0 = sampler.spec.train_budget
    base = sampler.sampling_for((48, 64), B0)
    assert base == sampler.sampling
    # sigma follows the mean sample spacing; blur and border follow the image scale
    assert sampler.sampling_for((48, 64), 4 * B0)["sigma"] == pytest.approx(base["sigma"] / 2)
    assert sampler.sampling_for((96, 128), 4 * B0)["sigma"] == pytest.approx(base["sigma"])


def test_double_size_frames(sampler, frames):
    f = frames["test"][0]
    rgb = np.repeat(np.repeat(f.rgb, 2, 0), 2, 1)
    depth = np.repeat(np.repeat(f.depth, 2, 0), 2, 1)
    q = sampler.qhat(rgb)
    assert q.shape == (96, 128) and q.dtype == np.float32 and (q >= 0).all()
    mask = sampler.pattern(rgb, 0.01)
    assert mask.shape == (96, 128) and int(mask.sum()) == round(0.01 * 96 * 128)
    sparse = sampler.sense(depth, mask)
    dense = sampler.complete(rgb, sparse, budget=int(mask.sum()))
    assert dense.shape == (96, 128) and np.isfinite(dense).all()
    # the documented rule: the network where the samples have the training density (61 on 64x48),
    # here sqrt(123 * 3072 / (61 * 12288)) = 0.71 of the frame, on resized RGB and scattered samples
    import cv2

    from qguide.sensor.density import completion_size

    size = completion_size(sparse, int(mask.sum()), (48, 64), 61, sampler.scale_tolerance)
    assert 68 <= size[0] < 96 and 91 <= size[1] < 128  # 0.71 of the frame, more if samples would merge
    pred = sampler.predictor("importance")
    small = pred.predict(cv2.resize(rgb, size[::-1], interpolation=cv2.INTER_AREA)[None],
                         scatter_sparse(sparse, size)[None])[0]
    assert np.allclose(dense, cv2.resize(small, (128, 96), interpolation=cv2.INTER_LINEAR), atol=1e-5)
    # at the training share of the pixels the network runs on the frame as it is
    mask = sampler.pattern(rgb, 4 * 61)
    sparse = sampler.sense(depth, mask)
    assert np.array_equal(sampler.complete(rgb, sparse, budget=4 * 61), pred.predict(rgb[None], sparse[None])[0])


def test_odd_and_small_frames(sampler, frames):
    f = frames["test"][0]
    for h, w in ((37, 53), (30, 40), (101, 77)):
        rgb = np.ascontiguousarray(np.resize(f.rgb, (h, w, 3)))
        mask = sampler.pattern(rgb, 20)
        assert mask.shape == (h, w) and int(mask.sum()) == 20
        dense = sampler.complete(rgb, sampler.sense(np.full((h, w), 7.0, np.float32), mask))
        assert dense.shape == (h, w)


def test_scatter_sparse_never_mixes_depths(rng):
    s = np.zeros((40, 60), np.float32)
    idx = rng.choice(s.size, 300, replace=False)
    s.ravel()[idx] = rng.uniform(1, 80, idx.size)
    out = scatter_sparse(s, (10, 15))
    vals = set(s[s > 0].tolist())
    assert out.shape == (10, 15) and all(v in vals for v in out[out > 0].tolist())
    assert 0 < (out > 0).sum() <= 150
    assert np.array_equal(scatter_sparse(s, (40, 60)), s)
    up = scatter_sparse(s, (80, 120))
    assert (up > 0).sum() == 300 and sorted(up[up > 0].tolist()) == sorted(s[s > 0].tolist())
    t = np.zeros((6, 6), np.float32)
    t[0, 0], t[1, 1], t[5, 5] = 2.0, 3.0, 5.0  # (1, 1) is the centre of its 3x3 block: it wins over (0, 0)
    assert scatter_sparse(t, (2, 2)).tolist() == [[3.0, 0.0], [0.0, 5.0]]
    t[1, 1] = 0.0
    t[0, 1], t[1, 0] = 4.0, 6.0  # equally near the centre: the first in row-major order wins
    assert scatter_sparse(t, (2, 2))[0, 0] == 4.0


def test_complete_refusals(sampler, frames):
    f = frames["test"][0]
    with pytest.raises(DataError, match="does not match|the RGB frames"):
        sampler.complete(f.rgb, np.zeros((10, 10), np.float32))
    with pytest.raises(DataError, match="negative"):
        sampler.complete(f.rgb, -np.ones((48, 64), np.float32))


def test_fallback_to_random_network_says_so(run, frames):
    lay = RunLayout(run)
    s = Sampler.from_checkpoints(rgb2q=lay.rgb2q_checkpoint, networks={"random": lay.checkpoint("random")},
                                 sampling={"sigma": 2.0}, train_shape=(48, 64), train_budget=61)
    f = frames["test"][0]
    sparse = s.sense(f.depth, s.pattern(f.rgb, 61))
    with pytest.warns(UserWarning, match="no network trained on 'importance'.*'random'"):
        got = s.complete(f.rgb, sparse, "importance")
    assert s.network_for("importance") == "random"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # said once per kind
        assert np.array_equal(got, s.complete(f.rgb, sparse, "importance"))
        assert np.array_equal(got, s.complete(f.rgb, sparse, "random"))
    with pytest.raises(ConfigError, match="did you mean 'sigma'"):
        Sampler.from_checkpoints(rgb2q=lay.rgb2q_checkpoint, sampling={"sgma": 2.0})


def test_interpolation_model_and_missing_rgb2q(run, frames):
    s = Sampler.from_checkpoints(predictor="linear")
    f = frames["test"][0]
    assert s.network_for("grid") is None
    mask = s.pattern(f.rgb, 61, "grid")
    from qguide.predictors import create_predictor

    sparse = s.sense(f.depth, mask)
    assert np.array_equal(s.complete(f.rgb, sparse, "grid"), create_predictor("linear").predict(f.rgb, sparse)[0])
    with pytest.raises(ConfigError, match="no RGB2Q"):
        s.pattern(f.rgb, 61)


def test_from_run_refuses_unfinished_folders(tmp_path, run):
    with pytest.raises(ConfigError, match="not a run folder"):
        Sampler.from_run(tmp_path)
    (tmp_path / "config.toml").write_text((run / "config.toml").read_text())
    with pytest.raises(ConfigError, match="sigma stage has not run"):
        Sampler.from_run(tmp_path)


def test_import_qguide_does_not_import_torch():
    code = ("import sys, qguide; from qguide import Sampler; import qguide.sensor.sampler, qguide.sensor.models; "
            "assert 'torch' not in sys.modules, 'torch imported'; print(Sampler.__name__)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "Sampler", r.stderr


# ------------------------------------------------------------------ models
def test_models_registry_and_listing(fixture_models, monkeypatch, capsys):
    from qguide.sensor.models import available_models, model_dir

    monkeypatch.setenv("QGUIDE_MODEL_PATH", str(fixture_models))
    names = available_models()
    assert "tinyfixture" in names
    assert model_dir("tinyfixture") == fixture_models / "tinyfixture"
    with pytest.raises(ConfigError, match="did you mean 'tinyfixture'"):
        model_dir("tinyfixtur")
    assert qguide_main(["models"]) == 0
    out = capsys.readouterr().out
    head, _, tail = out.partition("\n\n")
    assert head.splitlines() == names
    desc = tail.strip().splitlines()
    assert [d.split(": ", 1)[0] for d in desc] == names
    assert "tinyfixture: tiny test model" in desc


def test_packaged_model_equals_the_run(fixture_models, run, sampler, frames):
    s = Sampler.from_pretrained(fixture_models / "tinyfixture", completion="network")
    f = frames["test"][0]
    m = s.pattern(f.rgb, 61)
    assert np.array_equal(m, sampler.pattern(f.rgb, 61))
    sparse = s.sense(f.depth, m)
    assert np.array_equal(s.complete(f.rgb, sparse), sampler.complete(f.rgb, sparse))
    folder = fixture_models / "tinyfixture"
    for p in folder.iterdir():
        assert p.stat().st_size <= 5 * 1024 * 1024
    card = (folder / "card.md").read_text()
    for needle in ("## Table 1", "Importance (ours, Q-hat)", "qguide run config.toml", "MIT", "## Training data"):
        assert needle in card
    assert (folder / "sigma.json").is_file() and (folder / "config.toml").is_file()


@pytest.fixture(scope="module")
def twopass_model(run, tmp_path_factory):
    """The tiny run packaged with only its two-pass kinds (make_pretrained --kinds twopass,twopass_rule)."""
    from qguide.sensor.models import package_run

    return package_run(run, tmp_path_factory.mktemp("models2") / "tp", "tp", kinds=["twopass", "twopass_rule"])


def test_packaged_twopass_model_places_the_runs_twopass_patterns(twopass_model, run, frames):
    """A model packaged with --kinds twopass carries rgbd2q (weights, sidecar, its sigma stage's
    choice) and recon_twopass: from its first pass, every test frame's full pattern is the one the
    run stored, exactly B pixels, the first pass among them; twopass_rule needs no translator."""
    from qguide.qmaps import sparse_from_mask

    doc = json.loads((twopass_model / "model.json").read_text())
    assert doc["translators"] == {"rgbd2q": "rgbd2q.safetensors"}
    assert set(doc["networks"]) == {"random", "twopass", "twopass_rule"}
    lay = RunLayout(run)
    chosen = json.loads(lay.sigma_file_of("twopass").read_text())["twopass"]
    assert doc["kind_sampling"]["twopass"] == {k: chosen[k] for k in ("sigma", "smoothing", "grid_fraction", "map")
                                               if k in chosen}  # (map: only where its run kept the rule)
    assert (twopass_model / "sigma_rgbd2q.json").read_bytes() == lay.sigma_file_of("twopass").read_bytes()
    assert "two-pass translator `rgbd2q`" in (twopass_model / "card.md").read_text()
    s = Sampler.from_pretrained(twopass_model, completion="network")
    B = s.spec.train_budget
    for kind in ("twopass", "twopass_rule"):
        assert s.network_for(kind) == kind
        for f in frames["test"]:
            first = s.first_pass(f.rgb, B, kind)
            mask = s.pattern(f.rgb, B, kind, first=sparse_from_mask(f.depth, first, s.spec.depth_threshold))
            assert mask.sum() == B and not (first & ~mask).any(), (kind, f.name)
            assert np.array_equal(mask, lay.patterns(kind).load_mask("test", f.name, f.shape)), (kind, f.name)


def test_packaged_translator_is_verified_and_a_model_without_it_says_so(twopass_model, run, frames, tmp_path):
    import shutil

    from qguide.qmaps import sparse_from_mask
    from qguide.sensor.models import _select_kinds, package_run
    from qguide.sensor.spec import spec_from_run

    bad = tmp_path / "bad"
    shutil.copytree(twopass_model, bad)
    data = bytearray((bad / "rgbd2q.safetensors").read_bytes())
    data[-1] ^= 1
    (bad / "rgbd2q.safetensors").write_bytes(bytes(data))
    with pytest.raises(ConfigError, match=r"rgbd2q\.safetensors: content differs"):
        Sampler.from_pretrained(bad)
    plain = Sampler.from_pretrained(package_run(run, tmp_path / "imp", "imp", kinds=["importance"]))
    assert not plain.spec.translators and not (tmp_path / "imp" / "rgbd2q.safetensors").exists()
    f = frames["test"][0]
    B = plain.spec.train_budget
    first = sparse_from_mask(f.depth, plain.first_pass(f.rgb, B, "twopass"), 100.0)
    with pytest.raises(ConfigError, match="model imp: has no rgbd2q network, which the 'twopass' pattern needs"):
        plain.pattern(f.rgb, B, "twopass", first=first)
    import dataclasses

    lacking = dataclasses.replace(spec_from_run(run), translators={})
    with pytest.raises(ConfigError, match="has no rgbd2q network, which the 'twopass' pattern needs") as e:
        _select_kinds(lacking, ["twopass"], run)
    assert "\n" not in str(e.value)


def test_make_pretrained_script(run, tmp_path):
    about = tmp_path / "about.md"
    about.write_text("Frames of the embedded generator, for tests.\n")
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "make_pretrained.py"), str(run), "scripttest",
                        "--card-from", str(about), "--out", str(tmp_path / "m"), "--retrain", "qguide run tiny"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    card = (tmp_path / "m" / "card.md").read_text()
    assert "Frames of the embedded generator" in card and "qguide run tiny" in card
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "make_pretrained.py"), str(run), "scripttest",
                        "--out", str(tmp_path / "m")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "not an empty folder" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_card_validity_section(run, tmp_path):
    """The section on where a model was shown to work: written at packaging, replaced in place later."""
    from qguide.sensor.models import VALIDITY_TITLE, set_card_section

    where = tmp_path / "where.md"
    where.write_text("Beats the grid on frames A; loses on frames B.\n")
    script = [sys.executable, str(ROOT / "scripts" / "make_pretrained.py")]
    r = subprocess.run(script + [str(run), "v", "--out", str(tmp_path / "m"), "--validity", str(where)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    card = (tmp_path / "m" / "card.md").read_text()
    head = f"## {VALIDITY_TITLE}"
    assert card.count(head) == 1 and card.index(head) < card.index("## Retraining")
    assert "loses on frames B" in card
    where.write_text("Now also measured on frames C.\n")
    r = subprocess.run(script + ["--update-card", str(tmp_path / "m"), "--validity", str(where)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    card2 = (tmp_path / "m" / "card.md").read_text()
    assert card2.count(head) == 1 and "frames C" in card2 and "frames B" not in card2
    assert card2.replace("Now also measured on frames C.", "Beats the grid on frames A; loses on frames B.") == card
    with pytest.raises(ConfigError, match="not a model folder"):
        set_card_section(tmp_path, where)
    (tmp_path / "empty.md").write_text("\n")
    with pytest.raises(ConfigError, match="empty"):
        set_card_section(tmp_path / "m", tmp_path / "empty.md")
    r = subprocess.run(script + ["--update-card", str(tmp_path / "m")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "--update-card needs --validity" in r.stderr


def test_package_refuses_large_files_and_names_data_licence(run, tmp_path):
    from qguide.sensor.models import _card, package_run

    with pytest.raises(ConfigError, match="more than .* per file"):
        package_run(run, tmp_path / "big", "big", max_file_bytes=100_000)
    assert not (tmp_path / "big").exists()
    with pytest.raises(ConfigError, match="model name"):
        package_run(run, tmp_path / "x", "bad name")
    doc = {"train_shape": [120, 160], "networks": {"random": "r"}, "predictor": "fusionnet", "train_budget": 192,
           "depth_threshold": 4.0, "metric": "rmse", "sampling": {"sigma": 2.0}, "qhat_scale": 1.0}
    from qguide.core.atomic import read_json

    text = _card("indoor", "d", doc, {"data": {"source": "7scenes"}}, read_json(run / "table1.json"), {}, None, None,
                 None, "trained on 7-Scenes (Microsoft Research licence terms apply to the data)")
    assert "trained on 7-Scenes (Microsoft Research licence terms apply to the data)" in text


# ------------------------------------------------------------------ CLI
def _example_jpeg(path, w=160, h=120):
    from PIL import Image

    from qguide.data.synthetic import synthesize_frame

    f = synthesize_frame(w, h, seed=11)
    Image.fromarray(f.rgb).save(path, quality=90)
    return f


def _model_names(fixture_models):
    """The shipped pretrained models, or the tiny fixture model when none ships yet."""
    from qguide.sensor.models import MODELS_DIR

    shipped = sorted(p.name for p in MODELS_DIR.iterdir() if (p / "model.json").is_file())
    return shipped or ["tinyfixture"]


def test_readme_example_sample_with_a_pretrained_name(fixture_models, tmp_path):
    jpg = tmp_path / "some_frame.jpg"
    _example_jpeg(jpg, 160, 120)
    for name in _model_names(fixture_models):
        out = tmp_path / f"p_{name}"
        r = _cli("sample", "--model", name, "--rgb", jpg, "--budget", "0.01", "--out", out, "--quiet",
                 env_extra={"QGUIDE_MODEL_PATH": str(fixture_models)})
        assert r.returncode == 0, r.stderr
        from PIL import Image

        mask = np.asarray(Image.open(out / "some_frame_mask.png")) > 0
        assert mask.shape == (120, 160) and int(mask.sum()) == 192
        rows = list(csv.DictReader(open(out / "some_frame.csv")))
        assert len(rows) == 192 and {(int(r["row"]), int(r["col"])) for r in rows} == set(map(tuple, np.argwhere(mask)))


def test_sample_with_a_run_folder_and_complete_round_trip(run, frames, tmp_path, sampler):
    from PIL import Image

    from qguide.data import write_rgb

    f = frames["test"][0]
    png = tmp_path / "frame.png"
    write_rgb(png, f.rgb)
    out = tmp_path / "p"
    r = _cli("sample", "--model", run, "--rgb", png, "--budget", "61", "--out", out, "--intrinsics", "50,50,32,24",
             "--max-per-row", "4", "--quiet")
    assert r.returncode == 0, r.stderr
    mask = np.asarray(Image.open(out / "frame_mask.png")) > 0
    assert int(mask.sum()) == 61 and check_pattern(mask, SensorConstraints(max_per_row=4)) == []
    assert np.array_equal(mask, sampler.pattern(f.rgb, 61, max_per_row=4))
    # the sensor appends its readings to the CSV; qguide complete reads them
    rows = list(csv.DictReader(open(out / "frame.csv")))
    assert set(rows[0]) == {"row", "col", "azimuth_deg", "elevation_deg"}
    samples = tmp_path / "samples.csv"
    returned = sampler.sense(f.depth, mask)  # nothing beyond DT
    with open(samples, "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["row", "col", "azimuth_deg", "elevation_deg", "depth_m"])
        for x in rows:
            d = returned[int(x["row"]), int(x["col"])]
            wr.writerow([x["row"], x["col"], x["azimuth_deg"], x["elevation_deg"], repr(float(d)) if d > 0 else ""])
    dense_png = tmp_path / "dense.png"
    r = _cli("complete", "--model", run, "--rgb", png, "--sparse", samples, "--out", dense_png, "--completion",
             "network")
    assert r.returncode == 0, r.stderr
    dense = read_depth(dense_png)
    ref = sampler.complete(f.rgb, sampler.sense(f.depth, mask))
    assert dense.shape == (48, 64) and np.max(np.abs(dense - np.clip(ref, 0, 65535 / 256))) <= 0.5 / 256 + 1e-6
    # the same from a sparse KITTI PNG (metres x 256)
    from qguide.data import write_depth

    sp_png = tmp_path / "sparse.png"
    write_depth(sp_png, sampler.sense(f.depth, mask))
    r = _cli("complete", "--model", run, "--rgb", png, "--sparse", sp_png, "--out", tmp_path / "dense2.png",
             "--completion", "network")
    assert r.returncode == 0, r.stderr
    ref2 = sampler.complete(f.rgb, read_depth(sp_png))
    assert np.max(np.abs(read_depth(tmp_path / "dense2.png") - ref2)) <= 0.5 / 256 + 1e-6


def test_sample_folder_of_frames(run, frames, tmp_path):
    from qguide.data import write_rgb

    src = tmp_path / "frames"
    for f in frames["train"]:
        write_rgb(src / f"{f.name}.png", f.rgb)
    out = tmp_path / "p"
    assert qguide_main(["sample", "--model", str(run), "--rgb", str(src), "--budget", "0.01", "--out", str(out),
                        "--kind", "grid", "--format", "json", "--quiet"]) == 0
    assert sorted(p.name for p in out.glob("*.json")) == sorted(f"{f.name}.json" for f in frames["train"])
    from qguide.patterns.pattern_files import read_pattern

    assert int(read_pattern(out / f"{frames['train'][0].name}.json", (48, 64)).sum()) == 31


def test_simulate_cli(run, tmp_path):
    r = _cli("simulate", "--model", run, "--data", run / "data", "--split", "test", "--out", tmp_path / "rows.csv",
             "--quiet", "--against", "grid")
    assert r.returncode == 0, r.stderr
    assert "RMSE" in r.stdout and "frames/s" in r.stdout
    rows = list(csv.DictReader(open(tmp_path / "rows.csv")))
    grid_rows = list(csv.DictReader(open(tmp_path / "rows_grid.csv")))
    assert len(rows) == 1 and int(rows[0]["samples"]) == 61 and int(grid_rows[0]["samples"]) == 61
    assert rows[0]["completion"] in ("network", "linear", "blend")  # what the default self-check chose
    assert 0.0 <= float(rows[0]["network_weight"]) <= 1.0
    assert f"completed by {rows[0]['completion']} on 1 of 1 frames (the self-check" in r.stdout
    imp, grd = float(rows[0]["rmse"]), float(grid_rows[0]["rmse"])
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("importance vs grid"))
    assert f"{imp / grd - 1:+.1%}" in line and ("better" if imp < grd else "worse") in line
    _one_line_error(_cli("simulate", "--model", run, "--data", run / "data", "--against", "gird"), "gird")
    r = _cli("simulate", "--model", run, "--data", run / "data", "--split", "test", "--quiet", "--check", "sequence")
    assert r.returncode == 0, r.stderr
    assert "(the frames as a sequence: the self-check on 1 of 1" in r.stdout and "background" not in r.stdout
    r = _cli("simulate", "--model", run, "--data", run / "data", "--split", "test", "--quiet", "--check", "background")
    assert r.returncode == 0, r.stderr
    assert "decision between; the checks after the warm-up in the background, each used from 10 frames later)" \
        in r.stdout


def test_linear_completion_option(run, frames):
    """completion="linear": the model's patterns completed by interpolation at the frame's own size."""
    from qguide.predictors import create_predictor

    lin = Sampler.from_run(run, completion="linear")
    assert "completion='linear'" in repr(lin) and lin.network_for("importance") is None
    lp = create_predictor("linear")
    from qguide.data.resize import resize_frame

    for f in (frames["test"][0], resize_frame(frames["test"][0], (96, 72))):  # training size and another
        rgb = f.rgb
        mask = lin.pattern(rgb, 0.02)
        sparse = lin.sense(f.depth, mask)
        want = lp.predict(rgb[None], sparse[None])[0]
        assert np.array_equal(lin.complete(rgb, sparse), want)
        assert np.array_equal(lin.complete(rgb, sparse, kind="grid"), want)
    assert list(lin._nets) == [(None, "linear")]  # no network was loaded, only interpolation
    with pytest.raises(ConfigError, match="completion must be one of auto, network, linear"):
        Sampler.from_run(run, completion="nearest")
    r = _cli("simulate", "--model", run, "--data", run / "data", "--completion", "linear", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "completed by linear interpolation" in r.stdout


def test_compare_results():
    from qguide.sensor.simulate import SimulationResult, compare_results

    def res(kind, errs):
        rows = [{"frame": f"f{i}", "rmse": e} for i, e in enumerate(errs)]
        return SimulationResult(rows, {"kind": kind, "rmse": float(np.mean(errs))})

    c = compare_results(res("importance", [1.0, 2.0, 3.0, 2.0]), res("grid", [2.0, 1.0, 4.0, 3.0]))
    assert c["a"] == "importance" and c["b"] == "grid" and c["frames"] == 4
    assert c["relative"] == pytest.approx(8 / 10 - 1) and c["wins"] == 0.75
    assert c["ties"] == 0.0
    with pytest.raises(ConfigError, match="different frames"):
        compare_results(res("importance", [1.0, 2.0]), res("grid", [1.0]))
    with pytest.raises(ConfigError, match="metric 'rel'"):
        compare_results(res("importance", [1.0]), res("grid", [1.0]), "rel")


def test_simulate_verdict_says_equal_patterns_are_the_same():
    """Two kinds that give one pattern (twopass keeping the rule's map) are reported equal, not "worse"."""
    from qguide.cli.sensor_commands import _verdict
    from qguide.sensor.simulate import SimulationResult, compare_results

    def res(kind, errs):
        return SimulationResult([{"frame": f"f{i}", "rmse": e} for i, e in enumerate(errs)],
                                {"kind": kind, "rmse": float(np.mean(errs))})

    same = _verdict(compare_results(res("twopass", [1.0, 2.0]), res("twopass_rule", [1.0, 2.0])),
                    "twopass", "twopass_rule")
    assert same.startswith("equal on all 2 frames") and "worse" not in same
    part = _verdict(compare_results(res("twopass", [1.0, 2.0, 3.0, 4.0]), res("grid", [1.0, 2.5, 3.5, 3.9])),
                    "twopass", "grid")
    assert part == "lower on 50% of 4 frames, equal on 25%: better than grid on this data"
    assert _verdict(compare_results(res("a", [2.0]), res("b", [1.0])), "a", "b").endswith("worse than b on this data")


def _transfer_study():
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import transfer_study
    finally:
        sys.path.pop(0)
    return transfer_study


def test_transfer_frames():
    """The other scene of the transfer study: Middlebury Motorcycle as metric depth, cut into five frames."""
    ts = _transfer_study()
    z = ts.depth_from_disparity(np.array([[60.0, np.nan, np.inf, 0.0, -5.0]]), focal_px=1000.0, baseline_mm=200.0,
                                doffs_px=40.0)
    assert z[0, 0] == pytest.approx(2.0) and (z[0, 1:] == 0).all()
    boxes = ts.crop_boxes((500, 741), 4 / 3)
    assert [b[0] for b in boxes] == ["full", "top-left", "top-right", "bottom-left", "bottom-right"]
    full = boxes[0]
    assert full[3:] == (500, 667) and full[2] == (741 - 667) // 2
    quads = np.zeros((500, 741), int)
    for _, y0, x0, h, w in boxes[1:]:
        quads[y0:y0 + h, x0:x0 + w] += 1
    assert quads.max() == 1 and quads.sum() == 4 * 250 * 333  # disjoint quadrants inside the full crop
    frames = ts.motorcycle_frames((64, 48))
    assert len(frames) == 5 and len({f.name for f in frames}) == 5
    for f in frames:
        assert f.shape == (48, 64) and f.rgb.dtype == np.uint8
        d = f.depth[f.depth > 0]
        assert 0.3 < d.size / f.depth.size and 1.5 < d.min() and d.max() < 6.0  # the scene lies 2-5 m away


def test_transfer_study_script(fixture_models, tmp_path):
    """transfer_study.py on a model folder: every pattern row, each variant, and a dataset simulate can read."""
    model = fixture_models / "tinyfixture"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "transfer_study.py"), "--model", str(model),
                        "--out", str(tmp_path / "t"), "--J", "3", "--variant", "grid50:grid_fraction=0.5",
                        "--write-frames", str(tmp_path / "moto")], capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "t" / "transfer.json").read_text())
    assert [v["name"] for v in doc["results"]] == ["as shipped", "grid50"]
    assert doc["meta"]["frames"] == 5 and doc["meta"]["budget"] == 61
    for v in doc["results"]:
        for net in ("own", "linear"):
            rm = v[net]["rmse"]
            assert set(rm) == {"random", "grid", "superpixel", "edges", "importance", "oracle"}
            assert v[net]["importance_vs_grid"] == pytest.approx(rm["importance"] / rm["grid"] - 1, abs=1e-3)
    # the grid share changes importance only
    a, b = (v["own"]["rmse"] for v in doc["results"])
    assert a["grid"] == b["grid"] and a["oracle"] == b["oracle"] and a["importance"] != b["importance"]
    assert "| grid50 |" in (tmp_path / "t" / "transfer.md").read_text()
    s = _cli("simulate", "--model", model, "--data", tmp_path / "moto", "--against", "grid", "--quiet")
    assert s.returncode == 0, s.stderr
    assert "simulated 5 frames" in s.stdout and "importance vs grid" in s.stdout
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "transfer_study.py"), "--model", str(model),
                          "--out", str(tmp_path / "u"), "--variant", "x:sigma=3"], capture_output=True, text=True,
                         timeout=300)
    assert bad.returncode == 2 and "expected NAME:rgb2q=PATH" in bad.stderr and not (tmp_path / "u").exists()


def test_cli_bad_inputs(run, fixture_models, tmp_path):
    env = {"QGUIDE_MODEL_PATH": str(fixture_models)}
    png = tmp_path / "f.png"
    _example_jpeg(png, 64, 48)
    bad = tmp_path / "bad.png"
    bad.write_text("not an image")
    _one_line_error(_cli("sample", "--model", "tinyfixtur", "--rgb", png, "--budget", "0.01", "--out", tmp_path / "o",
                         env_extra=env), "did you mean 'tinyfixture'")
    _one_line_error(_cli("sample", "--model", run, "--rgb", bad, "--budget", "0.01", "--out", tmp_path / "o"),
                    "unreadable or truncated image")
    _one_line_error(_cli("sample", "--model", run, "--rgb", tmp_path / "missing.png", "--budget", "0.01", "--out",
                         tmp_path / "o"), "not found")
    _one_line_error(_cli("sample", "--model", run, "--rgb", png, "--budget", "100000", "--out", tmp_path / "o"),
                    "larger than the frame")
    _one_line_error(_cli("sample", "--model", run, "--rgb", png, "--budget", "10", "--kind", "oracle", "--out",
                         tmp_path / "o"), "true Q")
    _one_line_error(_cli("sample", "--model", tmp_path, "--rgb", png, "--budget", "10", "--out", tmp_path / "o"),
                    "neither a run folder")
    nodepth = tmp_path / "s.csv"
    nodepth.write_text("row,col\n1,2\n")
    _one_line_error(_cli("complete", "--model", run, "--rgb", png, "--sparse", nodepth, "--out", tmp_path / "d.png"),
                    "no measured-depth column")
    outside = tmp_path / "o.csv"
    outside.write_text("row,col,depth_m\n100,2,3.0\n")
    _one_line_error(_cli("complete", "--model", run, "--rgb", png, "--sparse", outside, "--out", tmp_path / "d.png"),
                    "outside the 48x64 frame")
    _one_line_error(_cli("complete", "--model", run, "--rgb", png, "--sparse", nodepth, "--out", tmp_path / "d.tif"),
                    "must end in .png")
    assert not (tmp_path / "o").exists() and not (tmp_path / "d.png").exists()


def test_video_needs_a_plugin(tmp_path, monkeypatch):
    import importlib.util

    from qguide.cli.sensor_commands import iter_frames

    video = tmp_path / "clip.mp4"
    video.write_bytes(b"\x00" * 64)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None)
    with pytest.raises(ConfigError, match=r"pip install 'imageio\[ffmpeg\]'"):
        list(iter_frames(video))


def test_video_frames_are_named_and_sampled(tmp_path, monkeypatch, sampler, frames):
    """With a plugin present, every decoded frame becomes one pattern (the decoder is stubbed here)."""
    import importlib.util

    import imageio.v3 as iio

    from qguide.cli.sensor_commands import iter_frames

    video = tmp_path / "clip.mp4"
    video.write_bytes(b"\x00" * 64)
    clip = [frames["train"][i].rgb for i in range(3)]
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: object())
    monkeypatch.setattr(iio, "imiter", lambda path, **kw: iter(clip))
    got = list(iter_frames(video))
    assert [n for n, _ in got] == ["clip_000000", "clip_000001", "clip_000002"]
    assert all(np.array_equal(a, b) for (_, a), b in zip(got, clip))


def test_export_cli_on_a_run(run, tmp_path):
    pytest.importorskip("onnxruntime")
    r = _cli("export", "--model", run, "--out", tmp_path / "onnx")
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (tmp_path / "onnx").iterdir())
    assert names == ["onnx.json", "recon_edges.onnx", "recon_grid.onnx", "recon_importance.onnx",
                     "recon_random.onnx", "recon_superpixel.onnx", "recon_twopass.onnx", "recon_twopass_rule.onnx",
                     "rgb2q.onnx", "rgbd2q.onnx"]
    s = Sampler.from_run(run, backend="onnxruntime", onnx_dir=tmp_path / "onnx")
    t = Sampler.from_run(run)
    rgb = np.repeat(np.repeat(load_reference_split(run / "data", "test")[0].rgb, 2, 0), 2, 1)
    assert np.allclose(s.qhat(rgb), t.qhat(rgb), atol=1e-4 * max(1.0, float(t.qhat(rgb).max())))
    from qguide.qmaps import sparse_from_mask

    f = load_reference_split(run / "data", "test")[0]  # rgbd2q.onnx: the run's twopass pattern of a test frame
    B = t.spec.train_budget
    first = sparse_from_mask(f.depth, t.first_pass(f.rgb, B, "twopass"), 100.0)
    stored = RunLayout(run).patterns("twopass").load_mask("test", f.name, f.shape)
    got = s.pattern(f.rgb, B, "twopass", first=first)
    assert got.sum() == B and (got & stored).sum() >= 0.9 * B  # near-equality: see test_onnx.py (rgbd2q)


@pytest.mark.parametrize("name", ["indoor", "street"])
def test_shipped_models_load_by_name_without_a_run(name):
    """The pretrained models in the package: every file at most 5 MB, a card with its training data,
    Table 1, where it was shown to work and where not, retraining command and licence, and a Sampler that samples and completes from RGB alone."""
    from qguide.data.synthetic import synthesize_frame
    from qguide.sensor.models import MAX_FILE_BYTES, available_models, model_dir

    assert name in available_models()
    folder = model_dir(name)
    assert all(p.stat().st_size <= MAX_FILE_BYTES for p in folder.rglob("*") if p.is_file())
    card = (folder / "card.md").read_text(encoding="utf-8")
    from qguide.sensor.models import VALIDITY_TITLE

    for section in ("## Training data", "## Table 1", f"## {VALIDITY_TITLE}", "## Retraining", "## Licence"):
        assert section in card, section
    s = Sampler.from_pretrained(name)
    f = synthesize_frame(200, 150, seed=11)
    mask = s.pattern(f.rgb, 0.01)
    assert mask.shape == (150, 200) and int(mask.sum()) == 300
    dense = s.complete(f.rgb, s.sense(f.depth, mask))
    assert dense.shape == (150, 200) and np.isfinite(dense).all() and (dense >= 0).all()


def test_transfer_mix_and_correction_bound_scripts(run, tmp_path):
    """The two training studies of docs/results/transfer.md run on a finished run and write what they print."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "transfer_mix.py"), "--run", str(run), "--out",
                        str(tmp_path / "mix"), "--variants", "kitchen"], capture_output=True, text=True, timeout=600,
                       env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    (row,) = json.loads((tmp_path / "mix" / "transfer_mix.json").read_text())
    assert row["variant"] == "kitchen" and row["motorcycle"]["frames"] == 5
    for scene in ("kitchen", "motorcycle"):
        rm = row[scene]["rmse"]
        assert set(rm) == {"importance", "oracle", "grid", "random"}
        assert row[scene]["importance_vs_grid"] == pytest.approx(rm["importance"] / rm["grid"] - 1, abs=1e-3)
    assert "| kitchen | 0 |" in (tmp_path / "mix" / "transfer_mix.md").read_text()
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "transfer_mix.py"), "--run", str(run), "--out",
                          str(tmp_path / "x"), "--variants", "kitchn"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "unknown variant 'kitchn'" in bad.stderr
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "correction_bound_study.py"), "--run", str(run),
                        "--bound", "0.25", "--out", str(tmp_path / "b"), "--room", f"own={run / 'data'}"],
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((tmp_path / "b" / "bound0.25.json").read_text())
    assert res["room own"] == res["test"]  # the run's own test split read as a room: the same frames, scores
    for scene in ("test", "motorcycle"):
        assert set(res[scene]) == {"run", "bound 0.25", "linear"} and res[scene]["linear"]["vs_linear"] == 0
    meta = json.loads((tmp_path / "b" / "bound0.25" / "best.safetensors.json").read_text())
    assert meta["model_kwargs"]["correction_bound"] == 0.25
