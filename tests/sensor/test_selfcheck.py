"""The self-check (network or interpolation, from the frame's own samples) and completion at the
training density, on the shipped indoor model (no run needed)."""

import math

import numpy as np
import pytest

from qguide.core.errors import ConfigError
from qguide.predictors import create_predictor
from qguide.sensor.sampler import Sampler
from qguide.sensor.density import completion_size, merges
from qguide.sensor.selfcheck import (CHECK_WEIGHTS, SelfCheck, SequenceCheck, blend_errors, check_weights,
                                     choose_completion, choose_weight, held_out_error, sample_folds, self_check)


class _Fake:
    """A stand-in completion network: ``fn(rgb, sparse) -> dense``, recording what reaches it."""

    def __init__(self, fn):
        self.fn = fn
        self.seen = []

    def predict(self, rgb, sparse):
        self.seen.append((rgb.shape, np.asarray(sparse).copy()))
        return np.stack([self.fn(r, s) for r, s in zip(rgb, sparse)]).astype(np.float32)


def _indoor(**kw):
    return Sampler.from_pretrained("indoor", device="cpu", verbose=False, **kw)


def _frame(depth, seed=0):
    rgb = np.random.default_rng(seed).integers(0, 256, depth.shape + (3,), dtype=np.uint8)
    return rgb, depth.astype(np.float32)


# ------------------------------------------------------------------ pure functions
def test_sample_folds_hold_out_every_sample_once(rng):
    s = np.zeros((30, 40), np.float32)
    idx = rng.choice(s.size, 123, replace=False)
    s.ravel()[idx] = rng.uniform(0.5, 4, idx.size)
    f = sample_folds(s, 5, rng=3)
    assert ((f >= 0) == (s > 0)).all()
    counts = np.bincount(f[f >= 0], minlength=5)
    assert counts.sum() == 123 and counts.max() - counts.min() <= 1
    assert np.array_equal(f, sample_folds(s, 5, rng=3)) and not np.array_equal(f, sample_folds(s, 5, rng=4))
    with pytest.raises(ConfigError, match="folds must be an integer >= 2"):
        sample_folds(s, 1)


def test_held_out_error_reads_each_fold_from_the_others():
    s = np.zeros((10, 10), np.float32)
    s[::2, ::2] = 2.0
    folds = sample_folds(s, 5, rng=0)
    seen = []

    def complete(sp):
        seen.append(sp.copy())
        return np.full(sp.shape, 2.5, np.float32)  # 0.5 m off everywhere

    assert held_out_error(complete, s, folds) == pytest.approx(0.5)
    assert len(seen) == 5
    for j, sp in enumerate(seen):  # the fold's own samples were not given to the completion
        assert not (sp[folds == j] > 0).any() and ((sp > 0) == ((s > 0) & (folds != j))).all()


def test_choose_completion_rule():
    assert choose_completion(0.09, 0.10) == "network"
    assert choose_completion(0.10, 0.10) == "linear"  # ties: interpolation
    assert choose_completion(0.095, 0.10, margin=0.1) == "linear"
    assert choose_completion(math.nan, 0.1) == "linear" and choose_completion(0.1, math.nan) == "network"
    with pytest.raises(ConfigError, match="margin"):
        choose_completion(0.1, 0.1, margin=1.0)


def test_sequence_check_schedule_and_running_decision():
    seq = SequenceCheck(every=4, warmup=3, window=2)
    assert [i for i in range(13) if seq.due(i)] == [0, 1, 2, 4, 8, 12]
    assert seq.choice == "network"  # nothing checked yet: as a frame too small to check
    seq.update(0, SelfCheck("network", 0.5, 1.0, 5))  # relative 0.5
    seq.update(1, SelfCheck("linear", 1.4, 1.0, 5))  # relative 1.4: mean 0.95 -> network
    assert seq.choice == "network"
    seq.update(2, SelfCheck("linear", 2.4, 2.0, 5))  # window 2: (1.4 + 1.2) / 2 -> linear
    assert seq.choice == "linear"
    seq.update(4, SelfCheck("network", math.nan, math.nan, 0))  # not checked: the decision stays
    assert seq.choice == "linear" and seq.checked == [0, 1, 2, 4]
    seq.update(8, SelfCheck("network", 0.1, 1.0, 5))  # relative errors, not metres: (1.2 + 0.1) / 2
    assert seq.choice == "network"
    seq.update(12, SelfCheck("linear", math.nan, 1.0, 5))  # a NaN network counts against it
    assert seq.choice == "linear"
    assert SequenceCheck(every=1).due(7) and SequenceCheck(margin=0.5, window=1).choice == "network"
    strict = SequenceCheck(margin=0.2, window=1)
    strict.update(0, SelfCheck("network", 0.85, 1.0, 5))  # 15% better is not the 20% margin
    assert strict.choice == "linear"
    for bad in ({"every": 0}, {"warmup": 0}, {"window": 1.5}, {"margin": 1.0}):
        with pytest.raises(ConfigError):
            SequenceCheck(**bad)


def test_blend_errors_and_the_weight_rule():
    rng = np.random.default_rng(1)
    t = rng.uniform(1, 4, 200)
    net, lin = t + rng.normal(0, 0.2, 200), t - rng.normal(0, 0.2, 200)
    e = blend_errors(t, net, lin)
    for w, got in zip(CHECK_WEIGHTS, e):  # each blend, read off the same two predictions
        assert got == pytest.approx(np.sqrt(np.mean((w * net + (1 - w) * lin - t) ** 2)), rel=1e-5)
    assert e.argmin() not in (0, len(e) - 1)  # independent errors: a mixture beats both
    assert choose_weight(e) == CHECK_WEIGHTS[int(e.argmin())]
    assert choose_weight([0.1, 0.1, 0.1], (0, 0.5, 1)) == 0.0  # ties: interpolation's side
    assert choose_weight([0.1, 0.09, 0.09], (0, 0.5, 1)) == 0.5  # ... and the lower weight
    assert choose_weight([0.1, 0.095, 0.2], (0, 0.5, 1), margin=0.1) == 0.0
    assert choose_weight([math.nan, math.nan, 0.2], (0, 0.5, 1)) == 1.0  # no interpolation: the network
    assert choose_weight([0.1, math.nan, math.nan], (0, 0.5, 1)) == 0.0  # a NaN network loses
    assert np.isnan(blend_errors(t, np.full(200, np.nan), lin, (0, 0.5, 1))[1:]).all()
    # with the weights (0, 1) the rule is the binary one, on any pair of errors
    for a, b in rng.uniform(0.05, 0.2, (50, 2)):
        want = choose_completion(a, b)
        assert choose_weight([b, a], (0, 1)) == (1.0 if want == "network" else 0.0)
    for bad in ((0.5, 1.0), (0.0, 0.5), (0.0, 0.6, 0.4, 1.0), "ab", (0.0,)):
        with pytest.raises(ConfigError, match="weights"):
            check_weights(bad)
    with pytest.raises(ConfigError, match="2 errors for 3 weights"):
        choose_weight([0.1, 0.2], (0, 0.5, 1))


def test_self_check_blends_where_network_and_interpolation_err_apart():
    """A network whose error mirrors interpolation's: the half-half blend is exact, and the check
    finds it from the held-out samples alone; with the weights (0, 1) it picks one of the two."""
    s = _indoor()
    yy, xx = np.mgrid[:120, :160]
    rgb, depth = _frame(np.where((xx // 3 + yy // 3) % 2 == 0, 1.0, 3.0))
    lin = create_predictor("linear")
    s._nets["importance"] = _Fake(lambda r, sp: 2 * depth - lin.predict(r[None], sp[None])[0])
    sparse = s.sense(depth, s.pattern(rgb, 192))
    dense = s.complete(rgb, sparse)
    chk = s.last_check[0]
    assert s.last_choice == ["blend"] and s.last_weight == [0.5] and chk.weight == 0.5
    assert min(chk.errors) == chk.errors[CHECK_WEIGHTS.index(0.5)] < 0.01 * min(chk.network, chk.linear)
    np.testing.assert_allclose(dense, depth, atol=1e-4)
    binary = _indoor(check_weights=(0, 1))
    binary._nets["importance"] = s._nets["importance"]
    binary.complete(rgb, sparse)
    c = binary.last_check[0]
    assert binary.last_choice == [choose_completion(c.network, c.linear)] and c.weights == (0.0, 1.0)
    assert c.network == pytest.approx(chk.network) and c.linear == pytest.approx(chk.linear)
    with pytest.raises(ConfigError, match="weights"):
        _indoor(check_weights=(0.2, 1.0))


def test_sequence_check_pools_the_blend_curves():
    w = (0.0, 0.5, 1.0)
    seq = SequenceCheck(window=2, weights=w)
    seq.update(0, SelfCheck("blend", 0.12, 0.10, 5, 0.5, w, (0.10, 0.08, 0.12)))   # relative 1, 0.8, 1.2
    assert seq.weight == 0.5 and seq.choice == "blend"
    seq.update(1, SelfCheck("network", 0.05, 0.20, 5, 1.0, w, (0.20, 0.18, 0.05)))  # 1, 0.9, 0.25
    assert seq.weight == 1.0  # mean (1, 0.85, 0.725)
    seq.update(2, SelfCheck("linear", 0.30, 0.10, 5))  # a binary record: its end points, 1 and 3
    assert seq.weight == 0.0  # mean of the last two: (1, 1.45, 1.625), lowest at interpolation
    fine = SequenceCheck(window=1)  # the default weights: a record of three read off by interpolation
    fine.update(0, SelfCheck("blend", 0.12, 0.10, 5, 0.5, w, (0.10, 0.08, 0.12)))
    assert fine.weight == 0.5


def test_self_check_too_few_samples_keeps_the_network():
    s = np.zeros((10, 10), np.float32)
    s[0, :5] = 1.0
    got = self_check(lambda x: x, lambda x: x, s, k=5)
    assert got.choice == "network" and got.folds == 0 and math.isnan(got.network)


def test_completion_size_keeps_the_training_density():
    z = np.zeros((480, 640), np.float32)
    assert completion_size(z, 3072, (120, 160), 192, 0.25) == (480, 640)  # 1% at 1%: as it is
    assert completion_size(z, 192, (120, 160), 192, 0.25) == (120, 160)  # back to 160x120
    assert completion_size(z, 3072, None, None, 0.25) == (480, 640)
    # 192 samples in a 20x20 block would merge at 160x120: the size grows until none do
    c = np.zeros((480, 640), np.float32)
    idx = np.random.default_rng(0).choice(400, 192, replace=False)
    c[idx // 20, idx % 20] = 1.0
    n = int((c > 0).sum())
    size = completion_size(c, n, (120, 160), n, 0.25)
    assert merges(c, (120, 160)) and not merges(c, size) and 120 < size[0] <= 480


# ------------------------------------------------------------------ the Sampler
@pytest.mark.parametrize("native", [True, False], ids=["native network", "160x120 network"])
def test_network_at_640x480_and_1pc_sees_the_training_density(native):
    """What reaches the network: the frame's own 640x480 grid with its 3072 samples (1%, as at
    160x120 with 192), not 3072 samples squeezed onto 160x120. The shipped model completes it with
    its native network (trained at 640x480); a model without one, with the kind's network run at
    the frame's size."""
    import dataclasses

    s = _indoor(completion="network")
    H0, W0 = s.spec.train_shape
    B0 = s.spec.train_budget
    assert s.spec.native["shape"] == (480, 640) and s.spec.native["budget"] == 3072
    if not native:
        s.spec = dataclasses.replace(s.spec, native={})
    key = "__native__" if native else "importance"
    real = s.native_predictor() if native else s.predictor("importance")
    spy = _Fake(lambda r, sp: real.predict(r[None], sp[None])[0])
    s._nets[key] = spy
    rgb, depth = _frame(np.full((480, 640), 2.0))
    mask = s.pattern(rgb, 0.01, "grid")
    assert int(mask.sum()) == 3072
    dense = s.complete(rgb, s.sense(depth, mask), "importance", budget=3072)
    (shape, sparse), = spy.seen
    assert shape == (1, 480, 640, 3) and sparse.shape == (1, 480, 640)
    assert (sparse > 0).sum() / sparse[0].size == pytest.approx(B0 / (H0 * W0))
    assert dense.shape == (480, 640) and s.last_choice == ["network"]
    assert s.last_network == ["native" if native else "importance"]
    if native:
        return
    # 192 samples on 640x480: the network sees them at 160x120, all of them
    spy.seen.clear()
    mask = s.pattern(rgb, B0, "grid")
    s.complete(rgb, s.sense(depth, mask), "importance", budget=B0)
    (shape, sparse), = spy.seen
    assert shape == (1, H0, W0, 3) and int((sparse > 0).sum()) == B0


def test_self_check_picks_interpolation_where_the_network_is_wrong():
    s = _indoor()  # completion="auto", the default
    yy, xx = np.mgrid[:120, :160]
    rgb, depth = _frame(1.0 + 0.01 * xx + 0.005 * yy)  # a plane: interpolation is exact
    s._nets["importance"] = _Fake(lambda r, sp: np.full(sp.shape, 3.0))  # the network is 1-2 m off
    sparse = s.sense(depth, s.pattern(rgb, 192, "grid"))
    dense = s.complete(rgb, sparse)
    assert s.last_choice == ["linear"]
    chk = s.last_check[0]
    assert chk.folds == 5 and chk.linear < 0.05 * chk.network  # (nearest fill outside the hull: not 0)
    assert np.array_equal(dense, create_predictor("linear").predict(rgb[None], sparse[None])[0])
    # forced: completion="network" still uses the network
    f = _indoor(completion="network")
    f._nets["importance"] = s._nets["importance"]
    assert np.all(f.complete(rgb, sparse) == 3.0) and f.last_choice == ["network"]


def test_self_check_picks_the_network_where_interpolation_is_wrong():
    s = _indoor()
    yy, xx = np.mgrid[:120, :160]
    depth = np.where((xx // 3 + yy // 3) % 2 == 0, 1.0, 3.0).astype(np.float32)  # a fine checkerboard
    rgb, depth = _frame(depth)
    s._nets["importance"] = _Fake(lambda r, sp: depth)  # the network knows the scene
    sparse = s.sense(depth, s.pattern(rgb, 192))
    dense = s.complete(rgb, sparse)
    assert s.last_choice == ["network"]
    assert s.last_check[0].network == 0.0 < s.last_check[0].linear
    assert np.array_equal(dense, depth)
    # per frame in a batch: the plane goes to interpolation, the checkerboard to the network
    plane = (1.0 + 0.01 * xx).astype(np.float32)
    s._nets["importance"] = _Fake(lambda r, sp: depth)
    both = s.complete(np.stack([rgb, rgb]), np.stack([sparse, s.sense(plane, s.pattern(rgb, 192, "grid"))]))
    assert s.last_choice == ["network", "linear"] and both.shape == (2, 120, 160)


def test_linear_forced_and_bad_options():
    s = _indoor(completion="linear")
    rgb, depth = _frame(np.full((120, 160), 2.0))
    s.complete(rgb, s.sense(depth, s.pattern(rgb, 192, "grid")))
    assert s.last_choice == ["linear"] and s.last_check == [None]
    with pytest.raises(ConfigError, match="completion must be one of auto, network, linear"):
        _indoor(completion="best")
    with pytest.raises(ConfigError, match="folds"):
        _indoor(check_folds=1)
    with pytest.raises(ConfigError, match="margin"):
        _indoor(check_margin=-0.1)


def test_completion_study_sequence_table_replays_the_stream_decision():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "scripts" / "completion_study.py"
    spec = importlib.util.spec_from_file_location("completion_study", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    def row(choice, cn, cl, net, lin):
        return {"choice": choice, "check_network": cn, "check_linear": cl, "network": net, "linear": lin}

    # frames 0-2 (checked): the network clearly better at the held-out samples; 3-9 follow it;
    # frame 10 (checked): interpolation much better, so the window's mean turns and 11 follows it
    rows = [row("network", 0.5, 1.0, 1.0, 2.0)] * 3 + [row("", "", "", 1.0, 2.0)] * 7 + \
        [row("linear", 9.0, 1.0, 5.0, 3.0), row("", "", "", 7.0, 4.0)]
    got = mod.sequence_table(rows, folds=5)
    picks = ["network"] * 10 + ["linear", "linear"]  # mean relative error of the window: (3 * 0.5 + 9) / 4 > 1
    want = np.mean([r[p] for r, p in zip(rows, picks)])
    assert got["rmse"] == pytest.approx(want) and got["checked"] == 4
    assert got["network_share"] == pytest.approx(10 / 12) and got["passes"] == pytest.approx((4 * 11 + 8) / 12)


def test_completion_study_script_smoke(tmp_path):
    """scripts/completion_study.py on one Motorcycle frame: rows, summary, a rerun that resumes."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    pytest.importorskip("skimage")
    script = Path(__file__).resolve().parents[2] / "scripts" / "completion_study.py"
    cmd = [sys.executable, str(script), "--model", "indoor", "--motorcycle", "--max-frames", "1", "--out", str(tmp_path)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "summary.json").read_text())
    imp = doc["summary"]["importance"]
    import csv

    from qguide.sensor.selfcheck import CHECK_WEIGHTS

    assert imp["frames"] == 1
    rows = list(csv.DictReader(open(tmp_path / "rows.csv")))
    assert len(rows) == 2 and {r["kind"] for r in rows} == {"importance", "grid"}
    for r in rows:  # the default completion is the blend of the weight the check chose
        blends = json.loads(r["blends"])
        assert float(r["auto"]) == pytest.approx(blends[CHECK_WEIGHTS.index(float(r["weight"]))], rel=1e-5)
        assert blends[0] == pytest.approx(float(r["linear"]), rel=1e-5)
        assert blends[-1] == pytest.approx(float(r["network"]), rel=1e-5)
    assert imp["sequence"]["checked"] == 1 and imp["sequence"]["rmse"] == imp["auto"]  # one frame: checked itself
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0 and "1/1" not in r.stdout  # resumed: the frame was not recomputed


def test_complete_cli_says_what_the_self_check_chose(tmp_path, capsys):
    from qguide.cli import main as qguide_main
    from qguide.data import read_depth, write_depth, write_rgb

    yy, xx = np.mgrid[:120, :160]
    rgb, depth = _frame(1.0 + 0.01 * xx + 0.005 * yy)
    s = _indoor()
    sparse = s.sense(depth, s.pattern(rgb, 192, "grid"))
    write_rgb(tmp_path / "f.png", rgb)
    write_depth(tmp_path / "s.png", sparse)
    args = ["complete", "--model", "indoor", "--rgb", str(tmp_path / "f.png"), "--sparse", str(tmp_path / "s.png"),
            "--out", str(tmp_path / "d.png"), "--kind", "grid"]
    assert qguide_main(args) == 0
    out = capsys.readouterr().out
    assert "self-check on 5 folds of the samples: network" in out
    ref = _indoor()  # the same default check on the same (written and read back) samples
    want = ref.complete(rgb, read_depth(tmp_path / "s.png"), "grid")
    said = {"linear": "(linear interpolation;", "network": "network; self-check",
            "blend": f"({ref.last_weight[0]:.1f} x "}[ref.last_choice[0]]
    assert said in out
    assert np.max(np.abs(read_depth(tmp_path / "d.png") - want)) <= 0.5 / 256 + 1e-6


def test_bench_selfcheck_smoke():
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_selfcheck.py"
    r = subprocess.run([sys.executable, str(script), "--quick"], capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr
    assert "auto / network" in r.stdout and "network / reference" in r.stdout


def test_the_self_check_triangulates_each_sample_set_once_and_completes_as_before(monkeypatch):
    """With the self-check a frame's samples and each fold's are interpolated once (5 folds and the frame: 6
    triangulations, shared by the network's linear prior and the blend, not 12), and the dense depth is the
    network's (with its own prior) and the interpolation's, computed apart and blended with the chosen weight."""
    import qguide.predictors.interpolation as interpolation
    from qguide.sensor.selfcheck import blend

    s = _indoor()
    pred = s.predictor("importance")
    assert pred.linear_prior
    yy, xx = np.mgrid[:120, :160]
    rgb, depth = _frame(1.5 + 0.01 * xx + 0.3 * ((xx // 20 + yy // 20) % 2))
    sparse = s.sense(depth, s.pattern(rgb, 192))
    real = interpolation.linear_interpolate
    calls = []
    monkeypatch.setattr(interpolation, "linear_interpolate", lambda sp: calls.append(1) or real(sp))
    dense = s.complete(rgb, sparse)
    assert len(calls) == s.check_folds + 1
    monkeypatch.setattr(interpolation, "linear_interpolate", real)
    w = s.last_weight[0]
    y_net = pred.predict(rgb[None], sparse[None])[0]
    expected = y_net if w >= 1.0 else blend(y_net, real(sparse), w)
    assert np.array_equal(dense, expected)
