"""Two-pass sampling (qguide.patterns.twopass): exact budgets, the first pass kept, the rule on real frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from qguide.core.errors import DataError
from qguide.patterns import gaussian_sampling, grid_pattern
from qguide.patterns.twopass import (
    depth_edge_importance,
    first_pass,
    first_pass_depth,
    first_pass_size,
    second_pass,
    twopass_rule_pattern,
)

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data"
if not SHARED.is_dir():  # a worktree beside the checkout
    SHARED = Path("/work/shared/data")


def _scene(h=60, w=80, seed=0):
    """A floor ramp with two boxes in front: depth edges where colour would say nothing."""
    rng = np.random.default_rng(seed)
    d = np.linspace(3.0, 1.5, h)[:, None] * np.ones((1, w))
    d[15:40, 10:30] = 1.0
    d[25:55, 50:70] = 0.8 + 0.01 * rng.random((30, 20))
    return d


@pytest.mark.parametrize("budget,share", [(48, 0.5), (97, 0.3), (200, 0.05), (10, 0.0), (31, 0.9)])
def test_full_pattern_has_exactly_b_and_contains_the_first_pass(budget, share):
    d = _scene()
    first = first_pass(d.shape, budget, share)
    assert first.sum() == first_pass_size(budget, share)
    mask = twopass_rule_pattern(d, budget, sigma=2.0, share=share, blur=1.0, depth_threshold=4.0)
    assert mask.sum() == budget
    assert not (first & ~mask).any()


def test_second_pass_never_remeasures_a_first_pass_pixel():
    d = _scene()
    budget, share = 96, 0.5
    first = first_pass(d.shape, budget, share)
    q2 = depth_edge_importance(np.where(first, d, 0.0))
    q2[first] = 1e6  # the first-pass pixels are the most "important": they must still not be picked again
    mask = second_pass(q2, budget, 2.0, share, first=first)
    assert mask.sum() == budget and (mask & first).sum() == first.sum()
    # the greedy picks are exactly budget - |first| pixels outside the first pass
    assert (mask & ~first).sum() == budget - first.sum()


def test_first_pass_is_the_grid_share_of_gaussian_sampling():
    q = np.random.default_rng(3).random((40, 50))
    for budget, share in ((60, 0.5), (60, 0.05)):
        first = first_pass(q.shape, budget, share)
        assert not (first & ~gaussian_sampling(q, budget, 2.0, grid_fraction=share)).any()
    np.testing.assert_array_equal(first_pass((40, 50), 60, 0.5), grid_pattern((40, 50), 30))


def test_a_moved_first_pass_is_refused():
    d = _scene()
    first = first_pass(d.shape, 48, 0.5)
    moved = np.roll(first, 1, axis=1)
    with pytest.raises(DataError, match="not the coarse grid"):
        second_pass(np.ones(d.shape), 48, 2.0, 0.5, first=moved)


def test_rule_concentrates_on_depth_edges_and_ignores_scale():
    d = _scene()
    first = first_pass(d.shape, 96, 0.5)
    q = depth_edge_importance(np.where(first, d, 0.0), blur=1.0)
    q10 = depth_edge_importance(np.where(first, 10 * d, 0.0), blur=1.0)
    np.testing.assert_allclose(q, q10, rtol=1e-9, atol=1e-12)  # log depth: a room's scale does not matter
    edge = np.zeros(d.shape, bool)
    edge[13:42, 8:12] = edge[13:42, 28:32] = True
    assert q[edge].mean() > 5 * q[5:12, 35:45].mean()  # a box edge against a flat stretch of floor


def test_rule_without_returns_falls_back_to_uniform():
    q = depth_edge_importance(np.zeros((30, 40)))
    assert q.shape == (30, 40) and (q == 1).all()
    assert first_pass_depth(np.zeros((30, 40))) is None
    mask = twopass_rule_pattern(np.zeros((30, 40)), 24, 2.0, 0.5)
    assert mask.sum() == 24


@pytest.mark.parametrize("bad", [np.inf, -1.0])
def test_bad_first_pass_depth_is_one_line_error(bad):
    sp = np.zeros((20, 20))
    sp[3, 3] = bad
    with pytest.raises(DataError, match="first-pass depth"):
        depth_edge_importance(sp)


def test_rule_given_the_interpolated_first_pass_is_the_same_map():
    """rgbd2q's inputs interpolate the first pass once and hand it to the rule: the same map, bit for bit."""
    d = _scene(seed=2)
    for blur in (0.0, 1.5):
        sp = np.where(first_pass(d.shape, 96, 0.5), d, 0.0)
        np.testing.assert_array_equal(depth_edge_importance(sp, blur, logd=first_pass_depth(sp)),
                                      depth_edge_importance(sp, blur))


def test_rule_is_deterministic():
    d = _scene(seed=1)
    a = twopass_rule_pattern(d, 120, 3.0, 0.5, 1.0)
    b = twopass_rule_pattern(d.copy(), 120, 3.0, 0.5, 1.0)
    np.testing.assert_array_equal(a, b)


@pytest.mark.skipif(not (SHARED / "7scenes-redkitchen").is_dir(), reason="the shared 7-Scenes frames are not here")
def test_rule_beats_the_grid_on_kitchen_test_frames():
    """The measured claim of the rule: on real frames, interpolation of its samples beats the grid's."""
    from qguide.data.formats import open_dataset
    from qguide.data.resize import resize_frame
    from qguide.predictors.interpolation import linear_interpolate
    from qguide.qmaps import sparse_from_mask

    test = open_dataset("7scenes", SHARED / "7scenes-redkitchen", split="test")["test"]
    dt, budget, wins, ratios = 4.0, 192, 0, []
    idx = np.linspace(0, len(test) - 1, 10).astype(int)
    for i in idx:
        f = resize_frame(test[int(i)], (160, 120))
        d = f.depth.astype(np.float64)
        gt = (d > 0) & (d <= dt)
        err = []
        for mask in (grid_pattern(d.shape, budget), twopass_rule_pattern(d, budget, 2.0, 0.5, 2.0, depth_threshold=dt)):
            pred = linear_interpolate(sparse_from_mask(d, mask, depth_threshold=dt))
            err.append(np.sqrt(np.mean((pred[gt] - d[gt]) ** 2)))
        wins += err[1] < err[0]
        ratios.append(err[1] / err[0])
    assert wins >= 7 and np.mean(ratios) < 0.97


@pytest.mark.skipif(not (SHARED / "7scenes-redkitchen").is_dir(), reason="the shared 7-Scenes frames are not here")
def test_study_script_smoke(tmp_path):
    import importlib.util
    import json

    path = Path(__file__).resolve().parents[2] / "scripts" / "twopass_rule_study.py"
    spec = importlib.util.spec_from_file_location("twopass_rule_study", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    src = f"7scenes:{SHARED / '7scenes-redkitchen'}"
    assert mod.main(["--out", str(tmp_path), "--source", src, "--max-frames", "2", "--size", "80x60"]) == 0
    res = json.loads((tmp_path / "twopass_rule.json").read_text())
    assert res["meta"]["budget"] == 48 and res["results"][src]["frames"] == 2
    assert (tmp_path / "twopass_rule.md").read_text().startswith("twopass_rule (sigma")
    assert mod.main(["--out", str(tmp_path / "x"), "--source", "nonsense"]) == 2


def test_choose_sampling_sweeps_a_two_pass_kinds_own_shares():
    """The sigma stage's chooser: a two-pass kind's map depends on the share, which it picks from its own list."""
    from qguide.data.frame import Frame
    from qguide.pipeline.sampling_stages import choose_sampling, first_pass_map
    from qguide.predictors.interpolation import linear_interpolate
    from qguide.qmaps import sparse_from_mask

    frames = [Frame(rgb=np.zeros((60, 80, 3), np.uint8), depth=_scene(seed=s).astype(np.float32), name=f"f{s}")
              for s in range(3)]
    budget, dt = 96, 4.0
    calls = []

    def maps_at(share):
        calls.append(share)
        return [first_pass_map("twopass_rule", f, budget, share, dt) for f in frames]

    def predict(fs, masks):
        return [linear_interpolate(sparse_from_mask(f.depth, m, dt)) for f, m in zip(fs, masks)]

    def error(f, y):
        return float(np.sqrt(np.mean((y - f.depth) ** 2)))

    grid_maps = [np.ones((60, 80)) for _ in frames]
    res = choose_sampling(frames, {"importance": grid_maps, "twopass_rule": maps_at}, predict, error, budget,
                          [2.0, 3.0], [0.0], [0.05], 0, kind_fractions={"twopass_rule": (0.5, 0.3)})
    assert calls == [0.5, 0.3]  # maps built once per share
    assert {r["grid_fraction"] for r in res["sweep"]} == {0.05} and all("twopass_rule" not in r for r in res["sweep"])
    assert {r["grid_fraction"] for r in res["sweep_shares"]} == {0.5, 0.3}
    assert all("importance" not in r for r in res["sweep_shares"])
    best = min(res["sweep_shares"], key=lambda r: r["twopass_rule"])
    assert res["twopass_rule"] == {k: best[k] for k in ("sigma", "smoothing", "grid_fraction")}
    assert res["importance"]["grid_fraction"] == 0.05


def _linear_sampler():
    from qguide import Sampler

    return Sampler.from_checkpoints(predictor="linear", sampling={"sigma": 2.0, "smoothing": 1.0, "grid_fraction": 0.05})


def test_sampler_two_pass_gives_exactly_b_with_the_first_pass():
    s = _linear_sampler()
    d = _scene()
    rgb = np.zeros(d.shape + (3,), np.uint8)
    first = s.first_pass(rgb, 96, "twopass_rule")
    assert first.sum() == 48  # the rule's default share, 0.5, where the model chose none
    np.testing.assert_array_equal(first, first_pass(d.shape, 96, 0.5))
    measured = np.where(first, d, 0.0)
    mask = s.pattern(rgb, 96, "twopass_rule", first=measured)
    assert mask.sum() == 96 and not (first & ~mask).any()
    want = twopass_rule_pattern(d, 96, sigma=2.0, share=0.5, blur=1.0)  # the same rule, the same parameters
    np.testing.assert_array_equal(mask, want)
    batch = s.pattern(np.stack([rgb, rgb]), 96, "twopass_rule", first=np.stack([measured, measured]))
    assert batch.shape == (2,) + d.shape and (batch.sum(axis=(1, 2)) == 96).all()


def test_sampler_two_pass_refuses_what_it_cannot_use():
    from qguide.core.errors import ConfigError

    s = _linear_sampler()
    d = _scene()
    rgb = np.zeros(d.shape + (3,), np.uint8)
    with pytest.raises(ConfigError, match="needs first="):
        s.pattern(rgb, 96, "twopass_rule")
    with pytest.raises(ConfigError, match="first= is for two-pass kinds"):
        s.pattern(rgb, 96, "grid", first=np.zeros(d.shape))
    with pytest.raises(ConfigError, match="not a two-pass kind"):
        s.first_pass(rgb, 96, "grid")
    stray = np.where(first_pass(d.shape, 96, 0.5), d, 0.0)
    stray[0, 0] = 1.0  # not a first-pass pixel
    with pytest.raises(DataError, match="outside the first pass"):
        s.pattern(rgb, 96, "twopass_rule", first=stray)
    with pytest.raises(DataError):
        s.pattern(rgb, 96, "twopass_rule", first=np.zeros((10, 10)))


def _cli(*args):
    import os
    import subprocess
    import sys

    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "qguide.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=300, env=env)


@pytest.mark.skipif(not (SHARED / "7scenes-redkitchen").is_dir(), reason="the shared 7-Scenes frames are not here")
def test_cli_two_pass_round_trip(tmp_path):
    """qguide sample --kind twopass_rule writes the first pass; with --first the measured depths give the full B."""
    import csv

    from PIL import Image

    from qguide.data.formats import open_dataset
    from qguide.data.resize import resize_frame

    f = resize_frame(open_dataset("7scenes", SHARED / "7scenes-redkitchen", split="test")["test"][0], (160, 120))
    rgb = tmp_path / "frame.png"
    Image.fromarray(f.rgb).save(rgb)
    r = _cli("sample", "--model", "indoor", "--rgb", rgb, "--budget", 192, "--kind", "twopass_rule", "--out",
             tmp_path / "p1", "--quiet")
    assert r.returncode == 0, r.stderr
    from qguide import Sampler

    n_first = int(Sampler.from_pretrained("indoor", verbose=False).first_pass((120, 160), 192).sum())
    assert 0 < n_first < 192  # the model's chosen first-pass share of B
    assert f"first-pass pattern of {n_first} samples" in r.stdout and "--first" in r.stdout
    with open(tmp_path / "p1" / "frame.csv") as fh:
        pix = [(int(row["row"]), int(row["col"])) for row in csv.DictReader(fh)]
    assert len(pix) == n_first
    measured = tmp_path / "measured.csv"
    with open(measured, "w") as fh:  # what the sensor returned there (0: no return)
        fh.write("row,col,depth_m\n" + "".join(f"{y},{x},{float(f.depth[y, x]):.4f}\n" for y, x in pix))
    r = _cli("sample", "--model", "indoor", "--rgb", rgb, "--budget", 192, "--kind", "twopass_rule", "--out",
             tmp_path / "p2", "--first", measured, "--quiet")
    assert r.returncode == 0, r.stderr
    full = np.asarray(Image.open(tmp_path / "p2" / "frame_mask.png")) > 0
    assert full.sum() == 192 and all(full[y, x] for y, x in pix)
    with open(measured, "a") as fh:
        fh.write("0,0,1.5\n")  # a pixel outside the first pass
    r = _cli("sample", "--model", "indoor", "--rgb", rgb, "--budget", 192, "--kind", "twopass_rule", "--out",
             tmp_path / "p3", "--first", measured, "--quiet")
    assert r.returncode == 2 and "outside the first pass" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "p3" / "frame.csv").exists()
    r = _cli("sample", "--model", "indoor", "--rgb", rgb, "--budget", 192, "--kind", "grid", "--out",
             tmp_path / "p4", "--first", measured, "--quiet")
    assert r.returncode == 2 and "two-pass kinds" in r.stderr


def test_simulate_runs_both_passes():
    """simulate with a two-pass kind measures the first pass, then places the rest: exactly B per frame."""
    from qguide.data.frame import Frame
    from qguide.sensor.simulate import simulate

    s = _linear_sampler()
    frames = [Frame(rgb=np.zeros((60, 80, 3), np.uint8), depth=_scene(seed=k).astype(np.float32), name=f"f{k}")
              for k in range(2)]
    res = simulate(s, frames, 96, "twopass_rule", depth_threshold=4.0, progress=False)
    assert res.summary["frames"] == 2 and all(r["samples"] == 96 for r in res.rows)
    grid = simulate(s, frames, 96, "grid", depth_threshold=4.0, progress=False)
    assert np.mean([r["rmse"] for r in res.rows]) < np.mean([r["rmse"] for r in grid.rows])


# ------------------------------------------------------------------ the video prior
def test_previous_frame_importance_is_the_rule_of_a_dense_map():
    from qguide.patterns.twopass import previous_frame_importance

    d = _scene()
    q = previous_frame_importance(d, blur=1.0)
    assert q.shape == d.shape and np.isfinite(q).all() and (q > 0).all()
    assert q[15:40, 8:12].mean() > 10 * q[45:, 35:45].mean()  # the box's edge against the floor's slope
    np.testing.assert_allclose(q, previous_frame_importance(2.5 * d, blur=1.0))  # no room scale
    holes = d.copy()
    holes[:, :20] = 0.0  # unknown: each row takes its nearest known depth (column 20), no edge along the row
    qh = previous_frame_importance(holes, blur=0.0)
    assert np.isfinite(qh).all() and np.allclose(qh[:, :18], qh[:, :1])
    assert (previous_frame_importance(np.zeros_like(d)) == 1).all()
    with pytest.raises(DataError, match="blur"):
        previous_frame_importance(d, blur=-1)
    with pytest.raises(DataError, match="2-D"):
        previous_frame_importance(d[None])


def test_with_previous_adds_the_normalised_maps():
    from qguide.patterns.twopass import previous_frame_importance, with_previous

    d = _scene()
    q1 = depth_edge_importance(np.where(first_pass(d.shape, 96, 0.5), d, 0.0), blur=1.0)
    assert with_previous(q1, None) is not None and np.array_equal(with_previous(q1, None), q1)
    qp = previous_frame_importance(np.roll(d, 3, axis=1), 1.0)
    np.testing.assert_allclose(with_previous(q1, np.roll(d, 3, axis=1)), q1 / q1.mean() + qp / qp.mean())
    with pytest.raises(DataError, match="differ in size"):
        with_previous(q1, d[:30])


def test_sampler_two_pass_with_the_previous_frame():
    from qguide.core.errors import ConfigError

    s = _linear_sampler()
    d = _scene()
    rgb = np.zeros(d.shape + (3,), np.uint8)
    first = s.first_pass(rgb, 96, "twopass_rule")
    measured = np.where(first, d, 0.0)
    alone = s.pattern(rgb, 96, "twopass_rule", first=measured)
    prev = np.roll(d, 2, axis=1)  # the camera moved two pixels
    both = s.pattern(rgb, 96, "twopass_rule", first=measured, previous=prev)
    assert both.sum() == 96 and not (first & ~both).any() and not np.array_equal(both, alone)
    batch = s.pattern(np.stack([rgb, rgb]), 96, "twopass_rule", first=np.stack([measured] * 2),
                      previous=np.stack([prev] * 2))
    assert np.array_equal(batch[1], both)
    with pytest.raises(ConfigError, match="previous= is for two-pass kinds"):
        s.pattern(rgb, 96, "grid", previous=prev)
    bad = prev.copy()
    bad[0, 0] = -1.0
    with pytest.raises(DataError, match="previous depth holds 1 negative"):
        s.pattern(rgb, 96, "twopass_rule", first=measured, previous=bad)


def test_simulate_with_the_previous_frame_chains_the_completions():
    from qguide.core.errors import ConfigError
    from qguide.data.frame import Frame
    from qguide.sensor.simulate import simulate

    s = _linear_sampler()
    frames = [Frame(rgb=np.zeros((60, 80, 3), np.uint8), depth=np.roll(_scene(), k, axis=1).astype(np.float32),
                    name=f"f{k}") for k in range(3)]  # a camera panning one pixel a frame
    alone = simulate(s, frames, 96, "twopass_rule", depth_threshold=4.0)
    chained = simulate(s, frames, 96, "twopass_rule", depth_threshold=4.0, previous=True)
    assert all(r["samples"] == 96 for r in chained.rows)
    assert chained.rows[0]["rmse"] == alone.rows[0]["rmse"]  # the first frame has no previous one
    assert [r["rmse"] for r in chained.rows[1:]] != [r["rmse"] for r in alone.rows[1:]]
    with pytest.raises(ConfigError, match="previous= is for two-pass kinds"):
        simulate(s, frames, 96, "grid", previous=True)


def test_video_prior_study_smoke(tmp_path):
    import importlib.util
    import json

    from qguide.data import write_depth, write_rgb

    for k in range(5):  # a camera panning two pixels a frame, in the reference layout
        write_rgb(tmp_path / "seq" / "test" / "RGB" / f"{k:04d}.png", np.zeros((60, 80, 3), np.uint8))
        write_depth(tmp_path / "seq" / "test" / "GT" / f"{k:04d}.png", np.roll(_scene(), 2 * k, axis=1))
    path = Path(__file__).resolve().parents[2] / "scripts" / "video_prior_study.py"
    spec = importlib.util.spec_from_file_location("video_prior_study", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--data", str(tmp_path / "seq"), "--gaps", "1", "2", "--budget", "0.02",
                     "--out", str(tmp_path / "out")]) == 0
    doc = json.loads((tmp_path / "out" / "summary.json").read_text())
    g1, g2 = doc["summary"]["1"], doc["summary"]["2"]
    assert set(g1) == {"grid", "rule", "previous@0.05", "previous@0.5", "rule+previous"}
    assert g1["grid"]["frames"] == 5 and g2["rule"]["frames"] == 3 and doc["meta"]["budget"] == 96
    assert g1["grid"]["vs_grid"] == 0 and (tmp_path / "out" / "rows.csv").is_file()


def test_simulate_cli_previous(tmp_path):
    """qguide simulate --kind twopass_rule --previous chains the frames; --previous with another kind: one line."""
    from qguide.data import write_depth, write_rgb

    for k in range(3):
        write_rgb(tmp_path / "seq" / "test" / "RGB" / f"{k:04d}.png", np.zeros((60, 80, 3), np.uint8))
        write_depth(tmp_path / "seq" / "test" / "GT" / f"{k:04d}.png", np.roll(_scene(), 2 * k, axis=1))
    r = _cli("simulate", "--model", "indoor", "--data", tmp_path / "seq", "--kind", "twopass_rule", "--previous",
             "--budget", 96, "--completion", "linear", "--quiet", "--out", tmp_path / "rows.csv")
    assert r.returncode == 0, r.stderr
    assert "simulated 3 frames" in r.stdout and "also with the previous frame's completed depth" in r.stdout
    r = _cli("simulate", "--model", "indoor", "--data", tmp_path / "seq", "--kind", "grid", "--previous", "--quiet")
    assert r.returncode == 2 and "--previous is for two-pass kinds" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
