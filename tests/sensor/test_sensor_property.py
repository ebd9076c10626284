"""Property tests of the Sampler's public methods and of the complete/sample file round trips (issue 29).

Every call with random shapes, dtypes, budgets, kinds, seeds, scales and values (NaN, inf,
negative, huge, empty) either returns a result that keeps the contract (a finite, correctly shaped
result; a pattern with exactly B samples; depth within what its encoding holds) or raises one of
qguide's errors (:class:`~qguide.core.errors.QGuideError`, a ``ValueError``; also a ``TypeError`` for
wrong types) with a one-line message: never another exception, never a silently wrong result.

Strategies
----------
* frames: H, W in [1, 48] (and the model's 120x160 training size), dtype uint8 or, fuzzed,
  float32 / int16 / bool, 2-D or with 1 or 4 channels;
* budgets: counts in [-2, H*W + 2], fractions in [-0.5, 1.5], NaN, inf, strings, bools;
* kinds: every registered kind plus an unknown one; seeds: None, [-5, 2**64], bools;
* sparse depth: float16/32/64 and int16/uint16 arrays of the frame's shape (or another), values
  from 0, NaN, +-inf, negative, [0.01, 1000] m and up to 1e39, at densities from none to all;
* valid masks: bool, 0/1 numbers, NaN, other shapes; depth thresholds: positive, 0, negative, NaN;
* files: a pattern written to CSV and JSON and read back; measured depth written to a samples
  CSV (optionally with a UTF-8 BOM) and the sampler's JSON and read back; dense depth written to
  a uint16 PNG at scales in [1, 1e5] and read back.
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from qguide.core.errors import QGuideError

SETTINGS = dict(deadline=None, max_examples=40,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
KINDS = ["importance", "random", "random_valid", "grid", "superpixel", "edges", "oracle", "gofer", "nope"]


@pytest.fixture(scope="module")
def sampler():
    from qguide.sensor.sampler import Sampler

    return Sampler.from_pretrained("indoor", device="cpu", verbose=False)


def _one_line(exc: BaseException) -> None:
    assert isinstance(exc, QGuideError), f"{type(exc).__name__}: {exc}"
    assert str(exc) and "\n" not in str(exc), repr(str(exc))


shapes = st.one_of(st.tuples(st.integers(1, 48), st.integers(1, 48)), st.just((120, 160)))
budgets = st.one_of(st.integers(-2, 50), st.floats(-0.5, 1.5), st.sampled_from([math.nan, math.inf, "10", True]))
seeds = st.one_of(st.none(), st.integers(-5, 2**64), st.just(True))
depth_values = st.one_of(st.just(0.0), st.just(math.nan), st.just(math.inf), st.just(-math.inf),
                         st.floats(-10, -1e-3), st.floats(0.01, 1000.0), st.floats(1000.0, 1e39))


@st.composite
def rgb_images(draw, shape):
    h, w = shape
    if draw(st.integers(0, 9)) == 0:  # fuzzed
        dtype = draw(st.sampled_from([np.float32, np.int16, np.bool_]))
        chans = draw(st.sampled_from([None, 1, 3, 4]))
        return draw(hnp.arrays(dtype, (h, w) if chans is None else (h, w, chans)))
    return draw(hnp.arrays(np.uint8, (h, w, 3)))


@st.composite
def sparse_maps(draw, shape):
    h, w = shape
    if draw(st.integers(0, 9)) == 0:
        shape = (h + 1, w)
    dtype = draw(st.sampled_from([np.float16, np.float32, np.float64, np.int16, np.uint16]))
    out = np.zeros(shape, np.float64)
    n = draw(st.integers(0, min(30, out.size)))
    flat = draw(st.lists(st.integers(0, out.size - 1), min_size=n, max_size=n))
    for i in flat:
        out.flat[i] = draw(depth_values)
    with np.errstate(invalid="ignore", over="ignore"):
        return out.astype(dtype)


@given(data=st.data(), shape=shapes, budget=budgets, kind=st.sampled_from(KINDS), seed=seeds)
@settings(**SETTINGS)
def test_pattern_keeps_its_contract_or_says_why(sampler, data, shape, budget, kind, seed):
    from qguide.patterns import resolve_budget

    rgb = data.draw(rgb_images(shape))
    valid = None
    if kind == "random_valid":
        valid = data.draw(st.one_of(hnp.arrays(np.bool_, shape), hnp.arrays(np.float32, shape),
                                    hnp.arrays(np.bool_, (shape[0] + 1, shape[1]))))
    try:
        mask = sampler.pattern(rgb, budget, kind, seed=seed, valid=valid)
    except (ValueError, TypeError) as exc:
        _one_line(exc)
        return
    assert mask.dtype == bool and mask.shape == shape
    assert int(mask.sum()) == resolve_budget(budget, shape)
    if valid is not None:
        assert not (mask & ~np.asarray(valid, bool)).any()


@given(data=st.data(), shape=shapes, kind=st.sampled_from(KINDS))
@settings(**SETTINGS)
def test_complete_is_finite_and_shaped_or_says_why(sampler, data, shape, kind):
    rgb = data.draw(rgb_images(shape))
    sparse = data.draw(sparse_maps(shape))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the fallback-network note
            dense = sampler.complete(rgb, sparse, kind)
    except (ValueError, TypeError) as exc:
        _one_line(exc)
        return
    sp = np.asarray(sparse, np.float64)
    assert dense.shape == shape and dense.dtype == np.float32
    assert np.isfinite(dense).all() and (dense >= 0).all()
    assert (np.nan_to_num(sp) > 0).any() and np.isfinite(sp[~np.isnan(sp)]).all()  # it had samples


@given(data=st.data(), shape=shapes, dt=st.one_of(st.floats(-1, 200), st.just(math.nan), st.none()))
@settings(**SETTINGS)
def test_sense_qhat_scale_and_sampling_for(sampler, data, shape, dt):
    depth = data.draw(hnp.arrays(np.float32, shape, elements=st.floats(0, 300, width=32)))
    mask = data.draw(hnp.arrays(np.bool_, data.draw(st.sampled_from([shape, (shape[0], shape[1] + 1)]))))
    try:
        got = sampler.sense(depth, mask, dt)
    except (ValueError, TypeError) as exc:
        _one_line(exc)
    else:
        limit = sampler.spec.depth_threshold if dt is None else dt
        assert got.shape == shape and np.isfinite(got).all()
        assert not got[~mask].any() and (got <= limit).all()
    rgb = data.draw(rgb_images(shape))
    try:
        q = sampler.qhat(rgb)
    except (ValueError, TypeError) as exc:
        _one_line(exc)
    else:
        assert q.shape == shape and np.isfinite(q).all() and (q >= 0).all()
    b = data.draw(st.one_of(st.integers(-1, shape[0] * shape[1]), st.just(2.5)))
    try:
        p = sampler.sampling_for(shape, b)
    except (ValueError, TypeError) as exc:
        _one_line(exc)
    else:
        assert all(math.isfinite(float(v)) for v in p.values()) and p["sigma"] > 0
    assert sampler.scale(shape) > 0


# ------------------------------------------------------------------ file round trips
@given(shape=st.tuples(st.integers(1, 30), st.integers(1, 30)), data=st.data(), bom=st.booleans(),
       fmt=st.sampled_from(["csv", "json"]))
@settings(**SETTINGS)
def test_samples_files_round_trip(tmp_path_factory, shape, data, bom, fmt):
    from qguide.patterns.pattern_files import read_pattern, write_pattern
    from qguide.sensor.files import read_sparse

    d = tmp_path_factory.mktemp("rt")
    mask = data.draw(hnp.arrays(np.bool_, shape))
    path = d / f"p.{fmt}"
    px = write_pattern(path, mask, None, {"kind": "test"})
    assert np.array_equal(read_pattern(path, shape), mask)
    depth = [data.draw(st.one_of(st.floats(0.001, 250.0), st.just(math.nan), st.floats(256.0, 1e39)))
             for _ in range(len(px))]
    if fmt == "csv":
        lines = ["row,col,depth_m"] + [f"{r},{c},{'' if math.isnan(v) else repr(v)}" for (r, c), v in zip(px, depth)]
        path.write_bytes(("\ufeff" if bom else "").encode() + ("\r\n".join(lines) + "\r\n").encode())
    else:
        doc = json.loads(path.read_text())
        doc["depth_m"] = [None if math.isnan(v) else v for v in depth]
        path.write_text(json.dumps(doc))
    want = np.zeros(shape, np.float64)
    for (r, c), v in zip(px, depth):
        want[r, c] = 0.0 if math.isnan(v) else v
    want = want.astype(np.float32) if (want <= 65535 / 256).all() else want
    try:
        got = read_sparse(path, shape, 256.0)
    except (ValueError, TypeError) as exc:
        _one_line(exc)
        assert any(v > 65535 / 256 for v in depth) or not (want > 0).any()
        return
    np.testing.assert_array_equal(got, want)


@given(shape=st.tuples(st.integers(1, 20), st.integers(1, 20)), data=st.data(),
       scale=st.one_of(st.sampled_from([256.0, 1000.0, 5000.0]), st.floats(1.0, 1e5)))
@settings(**SETTINGS)
def test_dense_png_round_trip_and_clip_warning(tmp_path_factory, shape, data, scale, capsys):
    from qguide.data import read_depth
    from qguide.sensor.files import max_depth_for, write_dense

    d = tmp_path_factory.mktemp("png")
    dense = data.draw(hnp.arrays(np.float64, shape, elements=st.floats(0, 2 * max_depth_for(scale)))).astype(np.float32)
    capsys.readouterr()
    clipped = write_dense(d / "x.png", dense, scale)
    got = read_depth(d / "x.png", scale=scale)
    limit = max_depth_for(scale)
    over = np.rint(dense.astype(np.float64) * scale) > 65535
    assert clipped == int(over.sum())
    err = capsys.readouterr().err
    assert (f"{clipped} pixel(s) of dense depth beyond {limit:g} m" in err) == (clipped > 0)
    kept = ~over & (np.rint(dense.astype(np.float64) * scale) > 0)
    assert np.all(np.abs(got[kept] - dense[kept]) <= 0.5 / scale + 1e-5 * dense[kept])  # one code of rounding
    assert np.all(got[over] == pytest.approx(limit))


def test_a_valid_mask_of_another_size_is_one_line():
    """Found by the property test above: a 2-D ``valid=`` of another size than the frame raised numpy's
    broadcasting ValueError instead of naming the two sizes."""
    from qguide.core.errors import DataError
    from qguide.sensor.sampler import Sampler

    s = Sampler.from_checkpoints(predictor="linear")
    rgb = np.zeros((12, 16, 3), np.uint8)
    with pytest.raises(DataError, match=r"valid mask is \(13, 16\), the frames are \(1, 12, 16\)"):
        s.pattern(rgb, 10, "random_valid", valid=np.ones((13, 16), bool))
    assert s.pattern(rgb, 10, "random_valid", valid=np.ones((12, 16), bool)).sum() == 10
