"""The pattern check: Q-hat's agreement with the held-out interpolation error of the frame's own
samples, and the grid share it gives the next frames of a sequence (qguide.sensor.patterncheck)."""

import csv
import math
import subprocess
import sys

import numpy as np
import pytest

from qguide.core.errors import ConfigError
from qguide.data.frame import Frame
from qguide.patterns.twopass import first_pass
from qguide.predictors import create_predictor
from qguide.sensor.patterncheck import (AGREEMENT_THRESHOLD, MAX_SHARE, PatternCheck, grid_share_for,
                                        held_out_log_error, qhat_agreement)
from qguide.sensor.sampler import Sampler
from qguide.sensor.selfcheck import sample_folds
from qguide.sensor.simulate import simulate


def _step_scene(h=60, w=80, seed=0):
    """Two planes (1 m and 3 m) split by a wavy boundary, and the distance of every pixel to it."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w]
    edge = w / 2 + 8 * np.sin(yy / (6 + 4 * rng.random()))
    depth = np.where(xx < edge, 1.0, 3.0).astype(np.float32)
    return depth, np.abs(xx - edge)


def _samples(depth, n, seed=0):
    s = np.zeros_like(depth)
    idx = np.random.default_rng(seed).choice(depth.size, n, replace=False)
    s.ravel()[idx] = depth.ravel()[idx]
    return s


def _linear(rgb):
    lin = create_predictor("linear")
    return lambda s: lin.predict(rgb[None], s[None])[0]


def test_held_out_log_error_reads_each_fold_from_the_others():
    depth, _ = _step_scene()
    s = _samples(depth, 200)
    folds = sample_folds(s, 5, rng=0)
    seen = []

    def complete(sp):
        seen.append(sp.copy())
        return np.full(sp.shape, 2.0, np.float32)

    e = held_out_log_error(complete, s, folds)
    assert len(seen) == 5
    for j, sp in enumerate(seen):  # fold j is held out of the j-th completion, the others are kept
        assert not (sp[folds == j] > 0).any() and np.array_equal(sp[(folds >= 0) & (folds != j)],
                                                                  s[(folds >= 0) & (folds != j)])
    want = np.abs(np.log(2.0) - np.log(s[s > 0]))
    assert np.allclose(e[s > 0], want) and np.isnan(e[s == 0]).all()


def test_agreement_is_high_for_a_map_of_the_hard_places_and_near_zero_for_noise():
    depth, dist = _step_scene()
    s = _samples(depth, 300)
    rgb = np.zeros(depth.shape + (3,), np.uint8)
    placed = s > 0
    good = qhat_agreement(np.exp(-dist / 3.0), s, placed, _linear(rgb))
    noise = [qhat_agreement(np.random.default_rng(k).random(depth.shape), s, placed, _linear(rgb)) for k in range(5)]
    assert good > 0.3 > AGREEMENT_THRESHOLD
    assert abs(float(np.mean(noise))) < 0.1
    assert good == qhat_agreement(np.exp(-dist / 3.0), s, placed, _linear(rgb))  # seeded folds: deterministic
    # too few samples placed by Q-hat, or a constant map: no evidence
    few = np.zeros_like(placed)
    few.ravel()[np.flatnonzero(placed)[:10]] = True
    assert math.isnan(qhat_agreement(np.exp(-dist / 3.0), s, few, _linear(rgb)))
    assert math.isnan(qhat_agreement(np.ones(depth.shape), s, placed, _linear(rgb)))


def test_grid_share_rule():
    assert grid_share_for(AGREEMENT_THRESHOLD, 0.05) == 0.05 and grid_share_for(0.3, 0.05) == 0.05
    assert grid_share_for(0.0, 0.05) == MAX_SHARE == grid_share_for(-0.4, 0.05)
    assert grid_share_for(math.nan, 0.2) == 0.2  # no evidence: the model's share
    mid = grid_share_for(AGREEMENT_THRESHOLD / 2, 0.05)
    assert 0.05 < mid < MAX_SHARE and math.isclose(mid, 0.05 + (MAX_SHARE - 0.05) / 2)
    with pytest.raises(ConfigError, match="threshold must be > 0"):
        grid_share_for(0.1, 0.05, threshold=0.0)


def test_pattern_check_warms_up_probes_and_comes_back():
    pc = PatternCheck(window=2, warmup=2, probe_every=4)
    pc.update(-0.1)
    assert pc.share(1, 0.05) == 0.05 and math.isnan(pc.agreement)  # one frame is not enough
    pc.update(0.0)
    assert [pc.share(i, 0.05) for i in range(2, 9)] == [MAX_SHARE, MAX_SHARE, 0.05, MAX_SHARE, MAX_SHARE,
                                                         MAX_SHARE, 0.05]
    pc.update(0.3)  # a probe: Q-hat helps again, and the window forgets the old room
    pc.update(0.2)
    assert pc.share(9, 0.05) == 0.05
    pc.update(math.nan)  # a frame without evidence leaves the decision as it is
    assert pc.share(10, 0.05) == 0.05 and len(pc.agreements) == 5
    for bad in (dict(window=0), dict(warmup=0), dict(probe_every=0), dict(threshold=-1.0)):
        with pytest.raises(ConfigError):
            PatternCheck(**bad)


@pytest.fixture(scope="module")
def indoor():
    return Sampler.from_pretrained("indoor", device="cpu", verbose=False)


def test_sampler_pattern_takes_a_grid_share(indoor):
    rgb = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    for share in (0.05, 0.5, MAX_SHARE):
        m = indoor.pattern(rgb, 192, grid_fraction=share)
        assert m.sum() == 192
        assert (m & first_pass((120, 160), 192, share)).sum() == first_pass((120, 160), 192, share).sum()
    assert np.array_equal(indoor.pattern(rgb, 192), indoor.pattern(rgb, 192, grid_fraction=indoor.sampling["grid_fraction"]))
    with pytest.raises(ConfigError, match="grid fraction must be in"):
        indoor.pattern(rgb, 192, grid_fraction=1.0)
    with pytest.raises(ConfigError, match="grid_fraction= is for one-pass importance kinds"):
        indoor.pattern(rgb, 192, kind="grid", grid_fraction=0.5)


def _noise_frames(n=6):
    """Frames whose RGB is noise: RGB2Q cannot say where their depth edges are."""
    out = []
    for k in range(n):
        depth, _ = _step_scene(120, 160, seed=k)
        rgb = np.random.default_rng(100 + k).integers(0, 256, (120, 160, 3), dtype=np.uint8)
        out.append(Frame(rgb=rgb, depth=depth, name=f"f{k}"))
    return out


def test_simulate_replays_the_rule_and_keeps_the_budget(indoor):
    frames = _noise_frames()
    res = simulate(indoor, frames, 192, "importance", pattern_check="sequence")
    base = indoor.sampling["grid_fraction"]
    replay = PatternCheck()
    for i, row in enumerate(res.rows):
        assert row["samples"] == 192
        assert row["grid_share"] == replay.share(i, base)
        if row["grid_share"] == base:
            assert math.isfinite(row["qhat_agreement"])
            replay.update(row["qhat_agreement"])
        else:
            assert math.isnan(row["qhat_agreement"])
    assert [r["grid_share"] for r in res.rows[:3]] == [base] * 3  # the warm-up
    assert [r["grid_share"] for r in res.rows[3:]] == [MAX_SHARE] * 3  # noise RGB: Q-hat does not help, the grid
    pc = res.summary["pattern_check"]
    assert pc["at_model_share"] == sum(r["grid_share"] == base for r in res.rows)
    off = simulate(indoor, frames, 192, "importance", pattern_check="off")
    assert "grid_share" not in off.rows[0] and "pattern_check" not in off.summary
    default = simulate(indoor, frames, 192, "importance")  # "auto": on for importance ...
    assert [r["grid_share"] for r in default.rows] == [r["grid_share"] for r in res.rows]
    grid = simulate(indoor, frames, 192, "grid")  # ... and nothing for a kind Q-hat does not place
    assert "grid_share" not in grid.rows[0] and "pattern_check" not in grid.summary
    with pytest.raises(ConfigError, match="pattern check is for kinds placed by Q-hat"):
        simulate(indoor, frames, 192, "grid", pattern_check="sequence")
    with pytest.raises(ConfigError, match="pattern_check must be"):
        simulate(indoor, frames, 192, "importance", pattern_check="always")


def test_simulate_cli_says_what_the_pattern_check_did(tmp_path):
    from qguide.data.convert import convert_dataset

    convert_dataset({"test": _noise_frames(4)}, tmp_path / "data")
    out = tmp_path / "rows.csv"
    cmd = [sys.executable, "-m", "qguide", "simulate", "--model", "indoor", "--data", str(tmp_path / "data"),
           "--pattern-check", "sequence", "--completion", "linear", "--quiet", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "pattern check: " in r.stdout and "frames at the model's grid share" in r.stdout
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 4 and "grid_share" in rows[0] and "qhat_agreement" in rows[0]
    r = subprocess.run(cmd[:-2] + ["--kind", "grid"], capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "--pattern-check is for --kind importance" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    default = [a for a in cmd if a not in ("--pattern-check", "sequence")]  # auto: on for importance only
    r = subprocess.run(default[:-2] + ["--against", "grid"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "pattern check: " in r.stdout
    r = subprocess.run(default[:-2] + ["--kind", "grid"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "pattern check" not in r.stdout


def test_pattern_check_study_script(tmp_path, capsys):
    import importlib.util
    import json
    from pathlib import Path

    from qguide.data.convert import convert_dataset

    path = Path(__file__).resolve().parents[2] / "scripts" / "pattern_check_study.py"
    spec = importlib.util.spec_from_file_location("pattern_check_study", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    convert_dataset({"test": _noise_frames(3)}, tmp_path / "data")
    assert mod.main(["--model", "indoor", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "out")]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    rows = list(csv.DictReader((tmp_path / "out" / "rows.csv").open()))
    assert summary["frames"] == len(rows) == 3 and all(int(r["samples"]) == 192 for r in rows)
    assert math.isclose(summary["agreement_mean"], float(np.mean([float(r["agreement"]) for r in rows])), rel_tol=1e-6)
    assert "Q-hat agreement" in capsys.readouterr().out


def test_stream_takes_the_pattern_check_as_simulate_does(indoor):
    """Sampler.stream with pattern_check: the same grid shares, frame by frame, as simulate over the
    same frames (both sense the ground truth), exact budgets, and one line without sense=."""
    frames = _noise_frames()
    dt = indoor.spec.depth_threshold
    ref = simulate(indoor, frames, 192, "importance", pattern_check="sequence")
    got = list(indoor.stream([f.rgb for f in frames], 192, sense=lambda i, m: indoor.sense(frames[i].depth, m, dt),
                             pattern_check="sequence", overlap=False))
    assert [r.grid_share for r in got] == [r["grid_share"] for r in ref.rows]
    assert all(r.mask.sum() == 192 for r in got)
    assert indoor.stream_pattern_check.agreements == pytest.approx(
        [r["qhat_agreement"] for r in ref.rows if r["grid_share"] == got[0].grid_share], nan_ok=True)
    assert [r.grid_share for r in indoor.stream([f.rgb for f in frames[:2]], 192, overlap=False)] == [None, None]
    auto = list(indoor.stream([f.rgb for f in frames], 192, sense=lambda i, m: indoor.sense(frames[i].depth, m, dt),
                              overlap=False))  # the default, "auto": on with sense= ...
    assert [r.grid_share for r in auto] == [r.grid_share for r in got]
    assert [r.grid_share for r in indoor.stream([f.rgb for f in frames[:2]], 192, "grid", overlap=False,
                                                sense=lambda i, m: indoor.sense(frames[i].depth, m, dt))] == [None, None]
    with pytest.raises(ConfigError, match="pattern_check needs sense="):
        indoor.stream([f.rgb for f in frames], 192, pattern_check="sequence")
