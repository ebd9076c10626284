"""Sensor constraints (the ``constraints=`` argument of every pattern generator), exact budgets,
export and the ``pattern`` CLI."""

import argparse
import csv
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from PIL import Image
from scipy.spatial.distance import pdist

from qguide.core.errors import ConfigError, DataError, QGuideError
from qguide.patterns import (
    gaussian_sampling,
    gaussian_sampling_reference,
    grid_pattern,
    importance_pattern,
    make_pattern,
    random_pattern,
    superpixel_pattern,
)
from qguide.patterns.constraints import SensorConstraints, Tracker, check_pattern
from qguide.patterns.pattern_files import (
    angles_to_pixels,
    pattern_to_pixels,
    pixels_to_angles,
    read_pattern,
    write_pattern_csv,
    write_pattern_json,
)


def _rgb(h, w, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w]
    base = np.stack([(xx * 7) % 256, (yy * 5) % 256, ((xx + yy) * 3) % 256], axis=-1)
    return np.clip(base + rng.integers(0, 30, (h, w, 3)), 0, 255).astype(np.uint8)


def _assert_ok(mask, cons, budget):
    assert mask.dtype == bool and int(mask.sum()) == budget
    h, w = mask.shape
    assert not (mask & ~cons.allowed_mask((h, w))).any()
    if cons.max_per_row is not None:
        assert mask.sum(axis=1).max() <= cons.max_per_row
    if cons.column_bands is not None:
        band = (np.arange(w) * cons.column_bands) // w
        per = np.bincount(band, weights=mask.sum(axis=0), minlength=cons.column_bands)
        assert per.max() <= cons.max_per_band
    if cons.min_distance > 0 and budget > 1:
        assert pdist(np.argwhere(mask).astype(float)).min() >= cons.min_distance
    assert check_pattern(mask, cons) == []


def _cases():
    """Seeded (shape, budget, constraints) cases, each feasible with room to spare."""
    rng = np.random.default_rng(7)
    out = []
    for i in range(14):
        h, w = int(rng.integers(12, 40)), int(rng.integers(12, 48))
        kw = {}
        k = i % 7
        if k in (0, 5, 6):
            kw["max_per_row"] = int(rng.integers(1, 4))
        if k in (1, 5, 6):
            nb = int(rng.integers(2, 7))
            kw.update(column_bands=nb, max_per_band=int(rng.integers(2, 12)))
        if k in (2, 6):
            kw["min_distance"] = float(rng.choice([1.5, 2.0, 2.9, 3.0]))
        if k in (3, 6):
            roi = np.zeros((h, w), bool)
            roi[h // 6 :, w // 8 : w - w // 8] = True
            kw["roi"] = roi
        if k in (4, 5):
            kw["max_range_mask"] = rng.random((h, w)) > 0.3
        cons = SensorConstraints(**kw)
        cap = int(cons.allowed_mask((h, w)).sum())
        if cons.max_per_row is not None:
            cap = min(cap, h * cons.max_per_row)
        if cons.column_bands is not None:
            cap = min(cap, cons.column_bands * cons.max_per_band)
        if cons.min_distance > 0:
            cap = min(cap, int(h * w / (2 * cons.min_distance**2)))
        budget = int(rng.integers(1, max(2, cap // 2)))
        out.append(((h, w), budget, cons))
    return out


CASES = _cases()


@pytest.mark.parametrize("case", range(len(CASES)))
def test_every_generator_respects_constraints_at_exact_budget(case):
    shape, budget, cons = CASES[case]
    h, w = shape
    q = np.random.default_rng(case).random(shape) ** 3
    rgb = _rgb(h, w, case)
    masks = {
        "random": random_pattern(shape, budget, case, constraints=cons),
        "grid": grid_pattern(shape, budget, constraints=cons),
        "superpixel": superpixel_pattern(rgb, budget, constraints=cons),
        "gaussian": gaussian_sampling(q, budget, 1.5, constraints=cons),
        "importance": importance_pattern(q, budget, 2.0, smoothing=1.0, constraints=cons),
    }
    for name, m in masks.items():
        _assert_ok(m, cons, budget)
    # the readable loop and the compiled kernel pick the same pixels in the same order
    m1, o1 = gaussian_sampling(q, budget, 1.5, constraints=cons, return_order=True)
    m2, o2 = gaussian_sampling_reference(q, budget, 1.5, constraints=cons, return_order=True)
    assert np.array_equal(o1, o2) and np.array_equal(m1, m2)


@settings(max_examples=40, deadline=None)
@given(h=st.integers(1, 30), w=st.integers(1, 30), seed=st.integers(0, 2**31), data=st.data())
def test_row_band_caps_random_and_gaussian_hypothesis(h, w, seed, data):
    k = data.draw(st.integers(1, 4))
    nb = data.draw(st.integers(1, w))
    kb = data.draw(st.integers(1, 10))
    cons = SensorConstraints(max_per_row=k, column_bands=nb, max_per_band=kb)
    cap = min(h * min(k, w), nb * kb)  # exact with full masks (every row meets every band)
    b = data.draw(st.integers(1, max(1, cap)))
    if b > cap:
        with pytest.raises(ConfigError):
            cons.validate((h, w), b)
        return
    q = np.random.default_rng(seed).random((h, w))
    _assert_ok(random_pattern((h, w), b, seed, constraints=cons), cons, b)
    _assert_ok(gaussian_sampling(q, b, 2.0, constraints=cons), cons, b)
    _assert_ok(grid_pattern((h, w), b, constraints=cons), cons, b)


@settings(max_examples=60, deadline=None)
@given(h=st.integers(1, 30), w=st.integers(1, 30), seed=st.integers(0, 2**31), data=st.data())
def test_unconstrained_gaussian_equals_reference(h, w, seed, data):
    b = data.draw(st.integers(1, h * w))
    sigma = data.draw(st.sampled_from([0.7, 1.0, 2.0, 3.3]))
    alpha = data.draw(st.sampled_from([0.0, 0.05, 0.3]))
    border = data.draw(st.integers(0, 2))
    rng = np.random.default_rng(seed)
    q = rng.random((h, w)) * (rng.random((h, w)) > 0.4)  # zeros exhaust the map: the fill runs too
    ref_m, ref_o = gaussian_sampling_reference(q, b, sigma, alpha, border, return_order=True)
    for fn in (gaussian_sampling, gaussian_sampling_reference):
        m, o = fn(q, b, sigma, alpha, border, return_order=True)
        assert np.array_equal(o, ref_o) and np.array_equal(m, ref_m)
        # constraints with none active take the constrained path and still make the same picks
        m, o = fn(q, b, sigma, alpha, border, constraints=SensorConstraints(), return_order=True)
        assert np.array_equal(o, ref_o) and np.array_equal(m, ref_m)


def test_no_active_constraint_changes_nothing():
    none = SensorConstraints()
    assert np.array_equal(grid_pattern((37, 53), 61, constraints=none), grid_pattern((37, 53), 61))
    rgb = _rgb(40, 56)
    assert np.array_equal(superpixel_pattern(rgb, 45, constraints=none), superpixel_pattern(rgb, 45))
    q = np.random.default_rng(2).random((40, 56))
    assert np.array_equal(importance_pattern(q, 70, 2.0, 1.0, constraints=none), importance_pattern(q, 70, 2.0, 1.0))


def test_gaussian_skips_inside_the_loop_not_pruned_afterwards():
    # one very bright row: without a row cap all picks go there; with max 1 per row the greedy
    # loop must move on to the next maxima (still exactly B, highest remaining q first)
    q = np.full((20, 30), 0.01)
    q[5, :] = 1.0
    q[12, 3] = 0.5
    cons = SensorConstraints(max_per_row=1)
    m, order = gaussian_sampling(q, 10, 1.0, constraints=cons, grid_fraction=0.0, return_order=True)
    _assert_ok(m, cons, 10)
    assert order[0] == 5 * 30 and order[1] == 12 * 30 + 3


def test_shortfall_fill_respects_constraints():
    q = np.zeros((10, 10))
    q[2, 2] = 1.0  # the map is exhausted after one pick
    cons = SensorConstraints(max_per_row=1, min_distance=2.0)
    m = gaussian_sampling(q, 5, 1.0, constraints=cons, grid_fraction=0.0)
    _assert_ok(m, cons, 5)
    assert m[2, 2]


def test_repair_reaches_a_feasible_budget_that_greedy_misses():
    # rows and bands capped at 1; row 1 may only use band 0. A greedy that puts row 0 into band 0
    # blocks row 1; the augmenting path moves row 0 to band 1.
    allowed = np.array([[1, 1], [1, 0]], bool)
    cons = SensorConstraints(max_per_row=1, column_bands=2, max_per_band=1, roi=allowed)
    assert cons.validate((2, 2), 2) == 2
    q = np.array([[1.0, 0.1], [0.5, 0.0]])
    for m in (gaussian_sampling(q, 2, 0.5, constraints=cons, grid_fraction=0.0), grid_pattern((2, 2), 2, constraints=cons),
              random_pattern((2, 2), 2, 3, constraints=cons)):
        assert np.array_equal(m, np.array([[0, 1], [1, 0]], bool))
    t = Tracker(cons, (2, 2))
    assert t.try_add(0, 0) and not t.try_add(1, 0) and not t.try_add(0, 1)


@pytest.mark.parametrize(
    "kw, shape, budget, match",
    [
        (dict(max_per_row=2), (10, 20), 21, "at most 2 samples in each of 10 rows"),
        (dict(column_bands=4, max_per_band=3), (10, 20), 13, "4 column bands"),
        (dict(max_per_row=1, column_bands=2, max_per_band=1, roi=np.array([[1, 1], [1, 0], [1, 0]], bool)), (3, 2),
         3, "allow 2"),
        (dict(min_distance=5.0), (10, 10), 20, "minimum distance"),
        (dict(roi=np.eye(8, dtype=bool)), (8, 8), 9, "only 8 pixels"),
        (dict(max_range_mask=np.zeros((4, 4), bool)), (4, 4), 1, "only 0 pixels"),
        (dict(column_bands=30, max_per_band=1), (5, 20), 3, "more than the 20 columns"),
    ],
)
def test_infeasible_constraints_raise(kw, shape, budget, match):
    cons = SensorConstraints(**kw)
    with pytest.raises(ConfigError, match=match):
        cons.validate(shape, budget)
    q = np.ones(shape)
    for fn in (lambda: random_pattern(shape, budget, 0, constraints=cons), lambda: grid_pattern(shape, budget, constraints=cons),
               lambda: gaussian_sampling(q, budget, 1.0, constraints=cons)):
        with pytest.raises(ConfigError):
            fn()


def test_tight_min_distance_raises_or_places_exactly():
    cons = SensorConstraints(min_distance=3.0)
    q = np.random.default_rng(0).random((10, 10))
    # random sequential placement jams at about 60% of the densest packing: stay below that
    for m in (grid_pattern((10, 10), 8, constraints=cons), random_pattern((10, 10), 8, 0, constraints=cons),
              gaussian_sampling(q, 8, 1.0, constraints=cons)):
        _assert_ok(m, cons, 8)
    with pytest.raises(ConfigError, match="minimum distance of 3 px allows at most 17"):
        random_pattern((10, 10), 30, 0, constraints=cons)  # refused up front by the packing bound
    with pytest.raises(ConfigError, match="only .* fit"):
        random_pattern((10, 10), 17, 0, constraints=cons)  # within the bound, but the greedy placement stops short


@pytest.mark.parametrize("kw", [dict(max_per_row=0), dict(column_bands=3), dict(max_per_band=2),
                                dict(min_distance=-1.0), dict(min_distance=float("nan"))])
def test_bad_constraint_values(kw):
    with pytest.raises(ConfigError):
        SensorConstraints(**kw)
    with pytest.raises(ConfigError, match="mask is"):
        SensorConstraints(roi=np.ones((3, 3), bool)).allowed_mask((4, 4))


def test_dispatcher_kinds():
    shape, b = (24, 32), 30
    cons = SensorConstraints(max_per_row=2, min_distance=2.0)
    valid = np.zeros(shape, bool)
    valid[4:, :] = True
    q = np.random.default_rng(0).random(shape)
    for kind in ("random", "random_valid", "grid", "superpixel", "importance", "oracle"):
        m = make_pattern(kind, shape, b, rng=1, rgb=_rgb(*shape), q=q, valid=valid, smoothing=1.0, constraints=cons)
        _assert_ok(m, cons, b)
        if kind == "random_valid":
            assert not (m & ~valid).any()
    with pytest.raises(ConfigError, match="unknown pattern"):
        make_pattern("nope", shape, b, constraints=cons)
    with pytest.raises(ConfigError, match="importance map"):
        make_pattern("importance", shape, b, constraints=cons)
    with pytest.raises(ConfigError, match="valid mask"):
        make_pattern("random_valid", shape, b, rng=1, constraints=cons)
    with pytest.raises(ConfigError, match="frame is"):
        make_pattern("oracle", shape, b, q=q[:, :-1])


def test_make_pattern_is_the_generators_with_or_without_constraints():
    """One dispatcher: the kinds are the generators' calls (importance / oracle smooth alike)."""
    shape, b = (30, 44), 40
    q = np.random.default_rng(3).random(shape) ** 2
    rgb = _rgb(*shape, 3)
    valid = np.random.default_rng(4).random(shape) > 0.3
    for cons in (None, SensorConstraints(max_per_row=2, min_distance=2.0)):
        expect = {
            "random": random_pattern(shape, b, 5, constraints=cons),
            "random_valid": random_pattern(shape, b, 5, region=valid, constraints=cons),
            "grid": grid_pattern(shape, b, constraints=cons),
            "superpixel": superpixel_pattern(rgb, b, constraints=cons),
            "importance": importance_pattern(q, b, 2.0, 1.5, constraints=cons),
            "oracle": importance_pattern(q, b, 2.0, 1.5, constraints=cons),
        }
        for kind, m in expect.items():
            got = make_pattern(kind, shape, b, rng=5, rgb=rgb, q=q, valid=valid, smoothing=1.5, constraints=cons)
            assert np.array_equal(got, m), kind
    # the blur is applied: with smoothing the pattern differs from plain Gaussian sampling of q
    assert not np.array_equal(make_pattern("importance", shape, b, q=q, smoothing=1.5), gaussian_sampling(q, b, 2.0))
    assert np.array_equal(make_pattern("importance", shape, b, q=q), gaussian_sampling(q, b, 2.0))


def test_fast_enough_on_a_full_frame():
    import time

    q = np.random.default_rng(0).random((192, 320)) ** 2
    cons = SensorConstraints(max_per_row=4, column_bands=8, max_per_band=100, min_distance=3.0)
    gaussian_sampling(q[:20, :20], 5, 2.0, constraints=cons)  # compile
    t = time.perf_counter()
    m = gaussian_sampling(q, 614, 2.0, constraints=cons)
    assert time.perf_counter() - t < 1.0
    _assert_ok(m, cons, 614)


# ---- export ---------------------------------------------------------------------------------
@pytest.mark.parametrize("intr, shape", [((585.0, 585.0, 320.0, 240.0), (480, 640)),
                                         ((123.4567, 98.7654, 17.3, 41.9), (61, 37)),
                                         ((2000.0, 1000.0, -5.5, 300.25), (200, 300))])
def test_angles_round_trip(intr, shape):
    h, w = shape
    yy, xx = np.mgrid[:h, :w]
    px = np.c_[yy.ravel(), xx.ravel()]
    az, el = pixels_to_angles(px, *intr)
    assert np.array_equal(angles_to_pixels(az, el, *intr), px)


def test_angle_conventions():
    fx, fy, cx, cy = 585.0, 585.0, 320.0, 240.0
    az, el = pixels_to_angles(np.array([[240, 320], [240, 400], [100, 320], [300, 100]]), fx, fy, cx, cy)
    assert az[0] == 0 and el[0] == 0
    assert az[1] > 0 and abs(el[1]) < 1e-12  # right of centre: positive azimuth
    assert el[2] > 0 and az[2] == 0  # above centre (smaller row): positive elevation
    assert math.isclose(el[3], math.degrees(math.atan2(-(300 - cy), math.hypot(fx, 100 - cx))))
    with pytest.raises(ConfigError):
        angles_to_pixels([90.0], [0.0], fx, fy, cx, cy)


def test_pattern_to_pixels_is_row_major():
    m = np.zeros((3, 4), bool)
    m[2, 0] = m[0, 3] = m[0, 1] = True
    assert pattern_to_pixels(m).tolist() == [[0, 1], [0, 3], [2, 0]]


def test_csv_json_round_trip(tmp_path):
    m = random_pattern((48, 64), 77, 5, constraints=SensorConstraints(max_per_row=3))
    intr = (585.0, 585.0, 32.0, 24.0)
    for name, fn in [("a.csv", lambda p: write_pattern_csv(p, m)), ("b.csv", lambda p: write_pattern_csv(p, m, intr)),
                     ("c.json", lambda p: write_pattern_json(p, m)),
                     ("d.json", lambda p: write_pattern_json(p, m, intr, meta={"kind": "random", "b": np.int64(77)}))]:
        path = tmp_path / name
        fn(path)
        assert np.array_equal(read_pattern(path, m.shape), m)
    with open(tmp_path / "b.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 77 and set(rows[0]) == {"row", "col", "azimuth_deg", "elevation_deg"}
    px = np.array([[int(r["row"]), int(r["col"])] for r in rows])
    back = angles_to_pixels([float(r["azimuth_deg"]) for r in rows], [float(r["elevation_deg"]) for r in rows], *intr)
    assert np.array_equal(back, px)
    doc = json.loads((tmp_path / "d.json").read_text())
    assert doc["count"] == 77 and doc["shape"] == [48, 64] and doc["meta"]["b"] == 77
    with pytest.raises(DataError, match="expected 10x10"):
        read_pattern(tmp_path / "d.json", (10, 10))
    with pytest.raises(DataError, match="outside"):
        read_pattern(tmp_path / "a.csv", (10, 10))
    (tmp_path / "bad.csv").write_text("row,col\n1,2\n1,2\n")
    with pytest.raises(DataError, match="duplicate"):
        read_pattern(tmp_path / "bad.csv", (5, 5))
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temporaries


# ---- CLI ------------------------------------------------------------------------------------
def _parser():
    from qguide.cli.pattern_commands import register

    p = argparse.ArgumentParser(prog="qguide")
    register(p.add_subparsers(dest="command"))
    return p


def _run(argv):
    args = _parser().parse_args(["pattern", *argv])
    return args.func(args)


@pytest.fixture
def frame(tmp_path):
    h, w = 48, 80
    Image.fromarray(_rgb(h, w)).save(tmp_path / "rgb.png")
    q = np.random.default_rng(0).random((h, w)).astype(np.float32)
    np.savez(tmp_path / "q.npz", qhat=q)
    roi = np.zeros((h, w), np.uint8)
    roi[8:, :] = 255
    Image.fromarray(roi).save(tmp_path / "roi.png")
    return tmp_path, (h, w)


@pytest.mark.parametrize("kind", ["random", "grid", "superpixel", "importance"])
def test_cli_writes_exactly_b_rows(frame, kind, capsys):
    d, shape = frame
    out = d / f"{kind}.csv"
    argv = ["--kind", kind, "--rgb", str(d / "rgb.png"), "--budget", "0.01", "--max-per-row", "2",
            "--column-bands", "4", "--max-per-band", "12", "--min-distance", "2.5", "--roi", str(d / "roi.png"),
            "--intrinsics", "60,60,40,24", "--out", str(out)]
    if kind == "importance":
        argv += ["--q", str(d / "q.npz"), "--sigma", "2", "--smoothing", "1"]
    assert _run(argv) == 0
    b = round(0.01 * shape[0] * shape[1])
    with open(out) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == b
    m = read_pattern(out, shape)
    roi = np.zeros(shape, bool)
    roi[8:, :] = True
    _assert_ok(m, SensorConstraints(max_per_row=2, column_bands=4, max_per_band=12, min_distance=2.5, roi=roi), b)
    assert "wrote" in capsys.readouterr().out


def test_cli_json_and_errors(frame):
    d, shape = frame
    out = d / "p.json"
    assert _run(["--kind", "importance", "--rgb", str(d / "rgb.png"), "--q", str(d / "q.npz"), "--budget", "25",
                 "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["count"] == 25 and doc["meta"]["kind"] == "importance"
    bad = [
        ["--kind", "importance", "--rgb", str(d / "rgb.png"), "--budget", "25", "--out", str(out)],  # no --q
        ["--kind", "grid", "--rgb", str(d / "rgb.png"), "--budget", "25", "--out", str(d / "p.txt")],
        ["--kind", "grid", "--rgb", str(d / "rgb.png"), "--budget", "200", "--max-per-row", "2", "--out", str(out)],
        ["--kind", "grid", "--rgb", str(d / "missing.png"), "--budget", "5", "--out", str(out)],
        ["--kind", "grid", "--rgb", str(d / "rgb.png"), "--budget", "5", "--column-bands", "3", "--out", str(out)],
        ["--kind", "grid", "--rgb", str(d / "rgb.png"), "--budget", "5", "--intrinsics", "1,2", "--out", str(out)],
    ]
    for argv in bad:
        with pytest.raises(QGuideError):
            _run(argv)
