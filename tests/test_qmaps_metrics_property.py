"""Property tests: random arrays, shapes and values (NaN, inf, negative, mismatched shapes, zero
size) fed to Algorithm 1, ``sparse_from_mask`` and the metrics. Each call either returns a
result that satisfies the contract or raises one of qguide's clean errors (a ValueError, and a
TypeError for a wrong type); never any other exception."""

from __future__ import annotations

import math

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from qguide.core.errors import QGuideError  # noqa: E402
from qguide.metrics import depth_metrics, evaluate  # noqa: E402
from qguide.predictors import create_predictor  # noqa: E402
from qguide.qmaps import compute_qmap, sparse_from_mask  # noqa: E402

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow],
                    derandomize=True)


def F32(x: float) -> float:
    """``x`` rounded to the nearest float32, as a Python float (exactly representable in float32)."""
    return float(np.float32(x))


#: depths: mostly plausible metres, with NaN, +-inf, negatives, zeros and extremes mixed in
DEPTH_VALUES = st.one_of(
    st.floats(0.125, 50.0, width=32),
    # the extremes as float32 values: newer Hypothesis refuses a float64 element that float32 rounds
    st.sampled_from([0.0, -0.0, np.nan, np.inf, -np.inf, -1.0, F32(1e-30), F32(3e38), 150.0]),
)
SMALL = st.integers(0, 5)


def depth_arrays(shape):
    return hnp.arrays(np.float32, shape, elements=DEPTH_VALUES)


def _clean(exc: BaseException) -> None:
    """The error is one of ours: a ValueError (or TypeError) with a one-line message."""
    assert isinstance(exc, QGuideError) and isinstance(exc, (ValueError, TypeError)), repr(exc)
    assert str(exc) and "\n" not in str(exc)


@pytest.fixture(scope="module")
def linear():
    return create_predictor("linear")


def _check_qmap(q, depth, dt, h, w):
    assert q.shape == (h, w) and q.dtype == np.float32
    assert np.isfinite(q).all() and (q >= 0).all()
    with np.errstate(invalid="ignore"):
        invalid = ~((depth > 0) & (depth <= dt))
    assert (q[invalid] == 0).all()


OK_RUNS = []


@SETTINGS
@given(
    data=st.data(),
    h=st.integers(1, 6), w=st.integers(1, 6),
    budget=st.integers(1, 12),
    J=st.integers(1, 3),
    batch=st.integers(1, 3),
    dt=st.one_of(st.floats(0.5, 200.0), st.just(np.inf)),
    rng=st.integers(0, 2**32),
    region=st.sampled_from(["valid", "frame"]),
    metric=st.sampled_from(["rmse", "rel", "mad"]),
)
def _qmap_on_random_depths(linear, data, h, w, budget, J, batch, dt, rng, region, metric):
    """Valid parameters, random frame contents: a finite map >= 0, or a clean error."""
    depth = data.draw(depth_arrays((h, w)))
    rgb = data.draw(hnp.arrays(np.uint8, (h, w, 3)))
    try:
        q = compute_qmap(linear, rgb, depth, budget, J=J, metric=metric, depth_threshold=dt, rng=rng,
                         batch_size=batch, region=region)
    except Exception as exc:  # noqa: BLE001 - the property is about which exceptions
        _clean(exc)
        return
    OK_RUNS.append(1)
    _check_qmap(q, depth, dt, h, w)


def test_compute_qmap_contract_on_random_depths(linear):
    OK_RUNS.clear()
    _qmap_on_random_depths(linear)
    assert len(OK_RUNS) >= 10, len(OK_RUNS)  # the success path was exercised, not only the errors


@SETTINGS
@given(
    data=st.data(),
    h=SMALL, w=SMALL,
    budget=st.one_of(st.integers(-2, 30), st.sampled_from([2.5, None, True])),
    J=st.one_of(st.integers(-1, 3), st.sampled_from([1.0, None])),
    batch=st.one_of(st.integers(-1, 3), st.sampled_from([0.5, None])),
    dt=st.one_of(st.floats(0.5, 200.0), st.sampled_from([0.0, -1.0, np.nan, np.inf])),
    rng=st.one_of(st.integers(0, 5), st.sampled_from([None, -1, "x"])),
    region=st.sampled_from(["valid", "frame", "nowhere"]),
    metric=st.sampled_from(["rmse", "rel", "mad", "rmes"]),
    rgb_mismatch=st.booleans(),
)
def test_compute_qmap_contract(linear, data, h, w, budget, J, batch, dt, rng, region, metric, rgb_mismatch):
    depth = data.draw(depth_arrays((h, w)))
    rh, rw = (h + 1, w) if rgb_mismatch else (h, w)
    rgb = np.zeros((rh, rw, 3), np.uint8)
    try:
        q = compute_qmap(linear, rgb, depth, budget, J=J, metric=metric, depth_threshold=dt, rng=rng,
                         batch_size=batch, region=region)
    except Exception as exc:  # noqa: BLE001 - the property is about which exceptions
        _clean(exc)
        return
    _check_qmap(q, depth, dt, h, w)


@SETTINGS
@given(data=st.data(), shape=hnp.array_shapes(min_dims=1, max_dims=3, min_side=0, max_side=4),
       mask_shape=hnp.array_shapes(min_dims=1, max_dims=3, min_side=0, max_side=4),
       mask_dtype=st.sampled_from([np.bool_, np.bool_, np.uint8]),
       dt=st.one_of(st.floats(0.5, 200.0), st.sampled_from([0.0, np.nan, np.inf, -5.0])))
def test_sparse_from_mask_contract(data, shape, mask_shape, mask_dtype, dt):
    depth = data.draw(depth_arrays(shape))
    mask = data.draw(hnp.arrays(mask_dtype, mask_shape))
    try:
        out = sparse_from_mask(depth, mask, dt)
    except Exception as exc:  # noqa: BLE001
        _clean(exc)
        return
    assert out.dtype == np.float32 and out.shape == np.broadcast_shapes(depth.shape, mask.shape)
    assert np.isfinite(out).all() and (out >= 0).all()
    assert (out[~np.broadcast_to(mask, out.shape)] == 0).all()


PRED_VALUES = st.one_of(st.floats(-10.0, 60.0, width=32), st.sampled_from([0.0, np.nan, np.inf, -np.inf, F32(3e38)]))


@SETTINGS
@given(data=st.data(), shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5),
       other=st.one_of(st.none(), hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5)),
       dt=st.one_of(st.floats(0.5, 200.0), st.sampled_from([0.0, np.nan, np.inf, -1.0, "10"])),
       metric=st.sampled_from(["rmse", "rel", "mad", "nope"]))
def test_metrics_contract(data, shape, other, dt, metric):
    y = data.draw(depth_arrays(shape))
    y_hat = data.draw(hnp.arrays(np.float32, shape if other is None else other, elements=PRED_VALUES))
    for fn in (lambda: {"m": evaluate(metric, y, y_hat, dt)}, lambda: depth_metrics(y, y_hat, dt)):
        try:
            out = fn()
        except Exception as exc:  # noqa: BLE001
            _clean(exc)
            continue
        assert y.shape == y_hat.shape
        with np.errstate(invalid="ignore"):
            valid = (y > 0) & (y <= float(dt))
        finite_pred = bool(np.isfinite(y_hat[valid]).all())
        for v in out.values():
            assert isinstance(v, float)
            if not valid.any():
                assert math.isnan(v)
            elif finite_pred:
                assert math.isfinite(v) and v >= 0
