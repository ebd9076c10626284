"""Property tests of every public pattern function: a result that keeps the contract, or a one-line error.

Random shapes, budgets, dtypes and values (NaN, inf, negative, zero-size, wrong types, huge
sigma / smoothing / constraint values) go into :func:`random_pattern`, :func:`grid_pattern`,
:func:`superpixel_pattern`, :func:`gaussian_sampling` (and its reference and batch forms),
:func:`importance_pattern`, :func:`smooth_map`, :func:`make_pattern`, :func:`attenuation_kernel` and
:func:`check_pattern`. Each call must either return a pattern that satisfies the contract (a bool
mask of the frame's shape with exactly B samples, inside ``allowed`` / ``region``, satisfying the
constraints by :func:`check_pattern`) or raise ``ValueError`` / ``TypeError`` (qguide's errors are
subclasses): never another exception, never a silent violation.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from qguide.patterns import (
    attenuation_kernel,
    check_pattern,
    gaussian_sampling,
    gaussian_sampling_reference,
    grid_pattern,
    importance_pattern,
    make_pattern,
    random_pattern,
    smooth_map,
    superpixel_pattern,
)
from qguide.patterns.constraints import SensorConstraints
from qguide.patterns.gaussian import gaussian_sampling_batch

SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
ERRORS = (ValueError, TypeError)

# ---- strategies ------------------------------------------------------------------------------
# Each example is either "clean" (every argument valid, values anywhere in their domain, including
# the extremes: huge sigma, budgets of 1 or H*W, sparse masks, tight constraints) or "fuzzed" (each
# argument has a 1 in 3 chance of being replaced by something wrong: type, dtype, shape or value).
GARBAGE = st.sampled_from([None, "3", b"x", [], (), 1j, object(), {"a": 1}, np.array([1, 2]), np.array(2.0)])
REALS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-5, 60),
    st.sampled_from([0, 0.0, -0.0, 5e-324, 1e-300, 0.3, 1.0, 2.0, 3.7, 1e4, 1e6, 1e12, 1e300, 1.7e308,
                     2**63, 10**30, np.float32(2.0), np.float16(1.5), np.int64(3), np.uint8(2), True]),
)
VALID_SHAPES = st.tuples(st.integers(1, 12), st.integers(1, 14))
ODD_SHAPES = st.one_of(
    st.tuples(st.integers(-2, 3), st.integers(-2, 3)),
    st.sampled_from([(3,), (2, 3, 4), (2.0, 3.0), ("2", "3"), None, 5, (np.int64(3), np.int32(4)), (True, 3),
                     (2.5, 4)]),
)
DTYPES = st.sampled_from([np.float64, np.float32, np.float16, np.int64, np.int16, np.uint8, np.uint64, bool,
                          np.complex128, object, "U3", "datetime64[s]"])
GOOD_SIGMAS = st.one_of(st.floats(0.05, 50.0), st.sampled_from([0.5, 1.0, 2.0, 3.0, 7.3, 40.0, 1e6, 1e300, 1e-300]))


class Draw:
    """Draws arguments for one example: valid ones, or (when fuzzing) sometimes wrong ones."""

    def __init__(self, data):
        self.data = data
        self.fuzz = data.draw(st.booleans(), label="fuzz")

    def __call__(self, good, bad=None):
        if bad is not None and self.fuzz and self.data.draw(st.integers(0, 2)) == 0:
            return self.data.draw(bad)
        return self.data.draw(good)


def _hw(shape, default=(3, 3)):
    try:
        h, w = (int(s) for s in shape)
    except Exception:
        return default
    return (h, w) if h > 0 and w > 0 else default


def budgets(n):
    good = st.one_of(st.integers(1, max(1, n // 4)), st.integers(1, max(1, n)), st.sampled_from([1, n, np.int64(1)]))
    bad = st.one_of(st.integers(-2, 0), st.integers(n + 1, n + 3),
                    st.sampled_from([2.5, "3", True, None, 10**30, np.float64(2.0)]), GARBAGE)
    return good, bad


@st.composite
def good_maps(draw, shape):
    h, w = _hw(shape)
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    style = draw(st.sampled_from(["rand", "ties", "zeros", "sparse", "int", "f32", "negzero", "huge"]))
    return {"rand": lambda: rng.random((h, w)), "ties": lambda: rng.integers(0, 3, (h, w)).astype(float),
            "zeros": lambda: np.zeros((h, w)), "sparse": lambda: rng.random((h, w)) * (rng.random((h, w)) > 0.8),
            "int": lambda: rng.integers(0, 5, (h, w)), "f32": lambda: rng.random((h, w)).astype(np.float32),
            "negzero": lambda: -np.zeros((h, w)), "huge": lambda: rng.random((h, w)) * 1e300}[style]()


@st.composite
def bad_maps(draw, shape):
    """NaN / inf / negative spikes, wrong shapes (incl. zero-size), wrong dtypes, non-arrays."""
    kind = draw(st.sampled_from(["spiked", "any", "odd_shape", "garbage"]))
    h, w = _hw(shape)
    if kind == "spiked":
        q = draw(good_maps(shape)).astype(np.float64)
        q.flat[draw(st.integers(0, h * w - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf, -1.0, -1e-30]))
        return q
    if kind == "garbage":
        return draw(GARBAGE)
    shp = (h, w) if kind == "any" else draw(hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5))
    dtype = draw(DTYPES)
    if dtype in (object, "U3", "datetime64[s]"):
        return np.zeros(shp, dtype=dtype)
    return draw(hnp.arrays(dtype, shp))


@st.composite
def good_masks(draw, shape, allow_none=True):
    """None, or a mask of ``shape``: bool, 0/255 integers or 0/1 floats, mostly dense."""
    h, w = _hw(shape)
    if allow_none and draw(st.booleans()):
        return None
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    m = rng.random((h, w)) < draw(st.sampled_from([0.5, 0.8, 0.95, 1.0, 0.1]))
    return draw(st.sampled_from([m, m, m.astype(np.uint8) * 255, m.astype(np.float32)]))


@st.composite
def bad_masks(draw, shape):
    h, w = _hw(shape)
    kind = draw(st.sampled_from(["empty", "wrong_shape", "float_bad", "garbage"]))
    if kind == "empty":
        return np.zeros((h, w), dtype=bool)
    if kind == "wrong_shape":
        return np.ones((h + 1, w), dtype=bool)
    if kind == "float_bad":
        f = np.ones((h, w))
        f.flat[0] = draw(st.sampled_from([np.nan, 0.5, 2.0]))
        return f
    return draw(GARBAGE)


@st.composite
def good_constraints(draw, shape):
    h, w = _hw(shape)
    if draw(st.booleans()):
        return None
    kw = {}
    if draw(st.booleans()):
        kw["max_per_row"] = draw(st.one_of(st.integers(1, 6), st.just(10**30)))
    if draw(st.booleans()):
        kw["column_bands"] = draw(st.integers(1, w))
        kw["max_per_band"] = draw(st.one_of(st.integers(1, 40), st.just(10**30)))
    if draw(st.booleans()):
        kw["min_distance"] = draw(st.one_of(st.sampled_from([0.0, 1.0, 1.5, 2.0, 3.2, 1e9, 1e300]), st.floats(0, 4)))
    if draw(st.integers(0, 3)) == 0:
        kw["roi"] = draw(good_masks(shape, allow_none=False))
    if draw(st.integers(0, 3)) == 0:
        kw["max_range_mask"] = draw(good_masks(shape, allow_none=False))
    return SensorConstraints(**kw)


@st.composite
def bad_constraints(draw, shape):
    """Wrong settings (SensorConstraints must refuse them at construction) or a wrong object."""
    kw = draw(st.sampled_from([dict(max_per_row=0), dict(max_per_row=2.0), dict(max_per_row="2"),
                               dict(column_bands=3), dict(column_bands=10**6, max_per_band=1),
                               dict(column_bands=1.5, max_per_band=2), dict(min_distance=-1.0),
                               dict(min_distance=np.nan), dict(min_distance=np.inf), dict(min_distance="2"),
                               dict(roi=np.ones(3)), dict(roi=np.ones((2, 2), dtype=complex)), "not constraints"]))
    if isinstance(kw, str):
        return kw
    try:
        c = SensorConstraints(**kw)
    except ERRORS:
        return None  # refused, as it must be (except a band count only the frame can refuse)
    assert kw.get("column_bands") == 10**6, kw
    return c


@st.composite
def good_rgbs(draw, shape):
    h, w = _hw(shape)
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    if draw(st.booleans()):
        return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return rng.random((h, w, 3))


@st.composite
def bad_rgbs(draw, shape):
    h, w = _hw(shape)
    kind = draw(st.sampled_from(["nan", "gray", "empty", "garbage", "complex"]))
    if kind == "nan":
        a = np.random.default_rng(0).random((h, w, 3))
        a[0, 0, 0] = np.nan
        return a
    if kind == "gray":
        return np.zeros((h, w), dtype=np.uint8)
    if kind == "empty":
        return np.zeros((0, w, 3), dtype=np.uint8)
    if kind == "complex":
        return np.zeros((h, w, 3), dtype=complex)
    return draw(GARBAGE)


# ---- the contract ------------------------------------------------------------------------------
def _truth(m):
    return None if m is None else np.asarray(m) != 0


def check_contract(call, shape, budget, allowed=None, cons=None):
    """Run ``call``; a ValueError / TypeError is an accepted refusal, a result must keep the contract."""
    try:
        out = call()
    except ERRORS:
        return None
    mask, order = out if isinstance(out, tuple) else (out, None)
    h, w = (int(s) for s in shape)
    assert isinstance(mask, np.ndarray) and mask.dtype == bool
    assert mask.shape == (h, w)
    assert int(mask.sum()) == int(budget)
    if allowed is not None:
        assert not (mask & ~_truth(allowed)).any(), "a sample outside the allowed region"
    if isinstance(cons, SensorConstraints):
        assert check_pattern(mask, cons) == []
    if order is not None:
        assert order.dtype == np.int64 and order.size == int(budget)
        assert np.unique(order).size == order.size and mask.ravel()[order].all()
    return mask


# ---- one property per public function ---------------------------------------------------------
def _common(d):
    shape = d(VALID_SHAPES, st.one_of(ODD_SHAPES, VALID_SHAPES))
    n = _hw(shape)[0] * _hw(shape)[1]
    budget = d(*budgets(n))
    cons = d(good_constraints(shape), bad_constraints(shape))
    return shape, budget, cons


@settings(max_examples=250, **SETTINGS)
@given(data=st.data())
def test_random_pattern(data):
    d = Draw(data)
    shape, budget, cons = _common(d)
    region = d(good_masks(shape), bad_masks(shape))
    rng = d(st.one_of(st.integers(0, 2**32), st.just(np.random.default_rng(0))), st.sampled_from([None, -1, "s", 1.5]))
    check_contract(lambda: random_pattern(shape, budget, rng, region=region, constraints=cons), shape, budget,
                   allowed=region, cons=cons)


@settings(max_examples=250, **SETTINGS)
@given(data=st.data())
def test_grid_pattern(data):
    d = Draw(data)
    shape, budget, cons = _common(d)
    check_contract(lambda: grid_pattern(shape, budget, constraints=cons), shape, budget, cons=cons)


@settings(max_examples=60, **SETTINGS)
@given(data=st.data())
def test_superpixel_pattern(data):
    d = Draw(data)
    shape = data.draw(VALID_SHAPES)
    n = shape[0] * shape[1]
    budget = d(*budgets(n))
    cons = d(good_constraints(shape), bad_constraints(shape))
    rgb = d(good_rgbs(shape), bad_rgbs(shape))
    region = d(good_masks(shape), bad_masks(shape))
    compactness = d(st.sampled_from([20.0, 1.0, 0.01, 1e6]), REALS)
    check_contract(lambda: superpixel_pattern(rgb, budget, compactness=compactness, region=region, constraints=cons),
                   shape, budget, allowed=region, cons=cons)


def _gaussian_args(d):
    shape, budget, cons = _common(d)
    q = d(good_maps(shape), bad_maps(shape))
    sigma = d(GOOD_SIGMAS, st.one_of(REALS, GARBAGE))
    alpha = d(st.sampled_from([0.0, 0.05, 0.3, 0.9]), st.one_of(REALS, GARBAGE))
    border = d(st.integers(0, 3), st.one_of(st.integers(-2, 30), REALS, GARBAGE))
    allowed = d(good_masks(shape), bad_masks(shape))
    return shape, q, budget, sigma, alpha, border, allowed, cons


def _frame(q, shape):
    return np.shape(q) if np.ndim(q) == 2 else shape


@settings(max_examples=300, **SETTINGS)
@given(data=st.data())
def test_gaussian_sampling(data):
    shape, q, budget, sigma, alpha, border, allowed, cons = _gaussian_args(Draw(data))
    fast = check_contract(lambda: gaussian_sampling(q, budget, sigma, alpha, border, allowed, cons, return_order=True),
                          _frame(q, shape), budget, allowed=allowed, cons=cons)
    # the reference agrees: the same result, or a refusal too
    try:
        ref = gaussian_sampling_reference(q, budget, sigma, alpha, border, allowed, cons)
    except ERRORS:
        assert fast is None
        return
    assert fast is not None and np.array_equal(fast, ref)


@settings(max_examples=60, **SETTINGS)
@given(data=st.data())
def test_gaussian_sampling_batch(data):
    d = Draw(data)
    shape, q, budget, sigma, alpha, border, allowed, cons = _gaussian_args(d)
    workers = d(st.sampled_from([None, 1, 2]), st.sampled_from([0, -1, 1.5, "2"]))
    form = d(st.sampled_from(["list", "stack"]), st.just("garbage"))
    qs = {"list": [q, q], "stack": np.stack([np.asarray(q)] * 2) if np.ndim(q) == 2 else q, "garbage": q}[form]
    try:
        out = gaussian_sampling_batch(qs, budget, sigma, alpha, border, allowed, cons, workers=workers)
    except ERRORS:
        return
    assert isinstance(out, list) and len(out) == len(qs)
    for m in out:
        check_contract(lambda: m, m.shape, budget, allowed=allowed, cons=cons)


@settings(max_examples=200, **SETTINGS)
@given(data=st.data())
def test_importance_pattern_and_smooth_map(data):
    d = Draw(data)
    shape, q, budget, sigma, alpha, border, _, cons = _gaussian_args(d)
    smoothing = d(st.one_of(st.sampled_from([0.0, 1.0, 2.5, 64.0]), st.floats(0, 14)), st.one_of(REALS, GARBAGE))
    check_contract(lambda: importance_pattern(q, budget, sigma, smoothing, alpha, border, constraints=cons),
                   _frame(q, shape), budget, cons=cons)
    try:
        s = smooth_map(q, smoothing)
    except ERRORS:
        return
    assert s.dtype == np.float64 and s.shape == np.shape(q) and np.isfinite(s).all() and (s >= 0).all()


@settings(max_examples=200, **SETTINGS)
@given(data=st.data())
def test_make_pattern(data):
    d = Draw(data)
    kind = d(st.sampled_from(["random", "random_valid", "grid", "superpixel", "importance", "oracle"]),
             st.sampled_from(["nope", None, 3]))
    shape, budget, cons = _common(d)
    q = d(good_maps(shape), bad_maps(shape))
    valid = d(good_masks(shape), bad_masks(shape))
    rgb = d(good_rgbs(shape), bad_rgbs(shape)) if kind == "superpixel" else None
    smoothing = d(st.sampled_from([0.0, 1.0]), st.sampled_from([-1.0, 1e9, np.nan]))
    region = valid if kind == "random_valid" else None
    check_contract(lambda: make_pattern(kind, shape, budget, rng=3, rgb=rgb, q=q, valid=valid, smoothing=smoothing,
                                        constraints=cons), shape, budget, allowed=region, cons=cons)


@settings(max_examples=200, **SETTINGS)
@given(sigma=st.one_of(GOOD_SIGMAS, REALS, GARBAGE), shape=st.one_of(st.none(), VALID_SHAPES, ODD_SHAPES))
def test_attenuation_kernel(sigma, shape):
    try:
        k = attenuation_kernel(sigma, shape)
    except ERRORS:
        return
    assert k.dtype == np.float64 and k.ndim == 2 and k.shape[0] % 2 == 1 and k.shape[1] % 2 == 1
    assert k[k.shape[0] // 2, k.shape[1] // 2] == 0 and (k >= 0).all() and (k < 1).all()
    if shape is not None:
        h, w = (int(s) for s in shape)
        assert k.shape[0] <= 2 * h - 1 and k.shape[1] <= 2 * w - 1


@settings(max_examples=150, **SETTINGS)
@given(data=st.data())
def test_check_pattern(data):
    d = Draw(data)
    shape = data.draw(VALID_SHAPES)
    mask = d(good_masks(shape, allow_none=False),
             st.one_of(bad_masks(shape), hnp.arrays(bool, hnp.array_shapes(min_dims=0, max_dims=3, max_side=4))))
    cons = d(good_constraints(shape), bad_constraints(shape))
    try:
        out = check_pattern(mask, cons)
    except ERRORS:
        return
    assert isinstance(out, list) and all(isinstance(s, str) for s in out)


def test_the_reported_failures_are_clear_errors():
    """The cases of issue 14: each is a one-line ValueError now, not a wrong pattern or a crash."""
    from qguide.core.errors import ConfigError, DataError

    with pytest.raises(DataError, match="NaN"):
        gaussian_sampling(np.full((30, 40), np.nan), 10, 2.0)  # was: a pattern along the first row
    with pytest.raises(ConfigError, match="allowed region"):
        gaussian_sampling(np.ones((30, 40)), 10, 2.0, allowed=np.zeros((30, 40), bool))  # was: all outside
    small = np.zeros((30, 40), bool)
    small[:2, :2] = True
    with pytest.raises(ConfigError, match="allowed region"):
        gaussian_sampling(np.ones((30, 40)), 10, 2.0, allowed=small)  # was: 6 of 10 outside
    with pytest.raises(ConfigError, match="smoothing"):
        importance_pattern(np.ones((30, 40)), 10, 2.0, smoothing=1e9)  # was: 60 GiB
    for sigma in (1e4, 1e6):  # was: the process killed, a 182 TiB allocation
        m = gaussian_sampling(np.random.default_rng(0).random((30, 40)), 10, sigma)
        assert m.sum() == 10
