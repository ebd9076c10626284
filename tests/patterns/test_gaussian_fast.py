"""The fast Gaussian sampling kernel must make exactly the picks of the plain reference.

``gaussian_sampling`` (compiled greedy loop with tile/band max tracking) is compared with
``gaussian_sampling_reference`` (numpy argmax per pick, paper Step 4, Eqs. 6-7) on the pick
order itself, not only on the masks: random maps, heavy ties, zero regions, tiny frames,
exhausted maps, border and allowed masks, sensor constraints, and windows far wider than the
frame (the window cut at the frame, checked against a plain loop with the full window).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from qguide.core.errors import DataError
from qguide.patterns.constraints import SensorConstraints, check_pattern
from qguide.patterns.gaussian import (
    attenuation_kernel,
    gaussian_sampling,
    gaussian_sampling_batch,
    gaussian_sampling_reference,
)


def assert_same(q, budget, sigma, grid_fraction=0.05, border=0, allowed=None, constraints=None):
    m_fast, o_fast = gaussian_sampling(q, budget, sigma, grid_fraction, border, allowed, constraints,
                                       return_order=True)
    m_ref, o_ref = gaussian_sampling_reference(q, budget, sigma, grid_fraction, border, allowed, constraints,
                                               return_order=True)
    assert o_fast.dtype == np.int64
    np.testing.assert_array_equal(o_fast, o_ref)
    np.testing.assert_array_equal(m_fast, m_ref)
    # exact budget, no duplicates, the mask is the set of picks
    assert int(m_fast.sum()) == budget
    assert o_fast.size == budget
    assert np.unique(o_fast).size == budget
    assert m_fast.ravel()[o_fast].all()
    if allowed is not None:
        assert not (m_fast & ~allowed).any()
    assert check_pattern(m_fast, constraints) == []
    return o_fast


def _maps(rng, h, w):
    """A spread of map kinds at one size."""
    yield rng.random((h, w))
    yield rng.integers(0, 4, (h, w)).astype(np.float64)  # many ties, zeros
    yield np.full((h, w), 0.7)  # one big tie
    yield np.zeros((h, w))  # exhausted from the start
    q = rng.random((h, w)) ** 4
    q[: h // 2, : w // 3] = 0.0  # zero region
    yield q
    q = rng.random((h, w))
    q[rng.random((h, w)) < 0.1] = -0.0  # negative zero is a valid 0
    yield q
    yield np.round(rng.random((h, w)) * 2.0) / 2.0  # three levels
    yield rng.random((h, w)).astype(np.float32)
    yield rng.integers(0, 3, (h, w))  # integer dtype


@pytest.mark.parametrize("sigma", [1.0, 2.0, 3.0])
@pytest.mark.parametrize("grid_fraction", [0.0, 0.05, 0.5])
def test_random_maps_match_reference(sigma, grid_fraction):
    rng = np.random.default_rng(int(sigma * 10 + grid_fraction * 100))
    for h, w in [(37, 53), (64, 48), (20, 90)]:
        n = h * w
        for q in _maps(rng, h, w):
            for budget in (1, 7, n // 20, n // 4, n // 2):
                assert_same(q, max(1, budget), sigma, grid_fraction)


def test_nan_inf_and_negative_maps_are_refused_by_both():
    rng = np.random.default_rng(4)
    for bad in (np.nan, np.inf, -np.inf, -1.0, -1e-30):
        for dtype in (np.float64, np.float32):
            q = rng.random((20, 37)).astype(dtype)
            q[3, 5] = bad
            for fn in (gaussian_sampling, gaussian_sampling_reference):
                with pytest.raises(DataError, match="finite and >= 0: 1 value"):
                    fn(q, 10, 2.0)
    with pytest.raises(DataError, match="400 value"):
        gaussian_sampling(np.full((20, 20), np.nan), 5, 1.0)  # used to give a pattern along row 0
    with pytest.raises(DataError):
        gaussian_sampling(-np.ones((4, 4), dtype=np.int64), 5, 1.0)


@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (9, 1), (3, 3), (2, 17), (17, 2), (5, 5)])
@pytest.mark.parametrize("sigma", [1.0, 3.0])
def test_tiny_maps_window_exceeds_frame(shape, sigma):
    rng = np.random.default_rng(shape[0] * 31 + shape[1])
    n = shape[0] * shape[1]
    for q in _maps(rng, *shape):
        for budget in sorted({1, max(1, n // 2), n}):
            for alpha in (0.0, 0.5):
                assert_same(q, budget, sigma, alpha)


def test_full_budget_and_exhaustion():
    rng = np.random.default_rng(5)
    q = rng.random((23, 31))
    q[rng.random(q.shape) < 0.5] = 0.0
    for sigma in (1.0, 2.0, 3.0):
        for budget in (q.size // 3, q.size - 1, q.size):
            assert_same(q, budget, sigma, 0.05)
    # a single positive pixel: one greedy pick, then the fill
    q = np.zeros((16, 16))
    q[9, 3] = 2.0
    o = assert_same(q, 40, 2.0, 0.0)
    assert o[0] == 9 * 16 + 3


def test_border_and_allowed():
    rng = np.random.default_rng(11)
    for h, w in [(40, 40), (33, 70), (6, 6)]:
        q = rng.random((h, w))
        allowed = rng.random((h, w)) < 0.6
        for border in (0, 1, 3, 8):
            for budget in (1, h * w // 10 + 1, h * w // 2):
                assert_same(q, budget, 2.0, 0.05, border=border)
                assert_same(q, budget, 3.0, 0.05, border=border, allowed=allowed)
    ties = rng.integers(0, 2, (30, 41)).astype(float)
    assert_same(ties, 300, 1.0, 0.05, border=2, allowed=rng.random((30, 41)) < 0.5)


def test_larger_frame_with_ties_spanning_tiles():
    """Equal maxima in different tiles of the same band: the lowest flat index must win."""
    rng = np.random.default_rng(3)
    h, w = 70, 150
    for q in (rng.integers(0, 3, (h, w)).astype(float), np.ones((h, w)), np.tile(rng.random(w), (h, 1))):
        for sigma in (1.0, 2.0, 3.0):
            assert_same(q, 2000, sigma, 0.05)
    # identical columns: every row band has equal maxima in many tiles
    q = np.tile(rng.integers(0, 4, (h, 1)).astype(float), (1, w))
    assert_same(q, 1500, 2.0, 0.0)


def test_non_contiguous_input():
    rng = np.random.default_rng(8)
    q = rng.random((50, 60))
    assert_same(q.T, 300, 2.0)
    assert_same(q[::2, ::3], 200, 1.0)
    assert_same(np.asfortranarray(q), 300, 3.0)


@settings(max_examples=40, deadline=None)
@given(
    h=st.integers(1, 24),
    w=st.integers(1, 24),
    levels=st.integers(1, 5),
    sigma=st.sampled_from([0.5, 1.0, 1.7, 2.0, 3.0]),
    alpha=st.sampled_from([0.0, 0.05, 0.5]),
    frac=st.floats(0.0, 1.0),
    border=st.integers(0, 3),
    seed=st.integers(0, 2**31 - 1),
)
def test_hypothesis_quantised_maps(h, w, levels, sigma, alpha, frac, border, seed):
    rng = np.random.default_rng(seed)
    q = np.floor(rng.random((h, w)) * levels) / levels
    budget = max(1, min(h * w, int(round(frac * h * w))))
    assert_same(q, budget, sigma, alpha, border=border)


def test_batch_equals_sequential():
    rng = np.random.default_rng(21)
    qs = [rng.random((40, 64)) ** 2 for _ in range(5)]
    qs[2] = rng.integers(0, 3, (40, 64)).astype(float)
    qs[3][:, :30] = 0.0
    seq = [gaussian_sampling(q, 300, 2.0) for q in qs]
    for workers in (None, 1, 2, 3):
        out = gaussian_sampling_batch(qs, 300, 2.0, workers=workers)
        assert len(out) == len(qs)
        for a, b in zip(out, seq):
            np.testing.assert_array_equal(a, b)
    stacked = gaussian_sampling_batch(np.stack(qs), 300, 2.0, grid_fraction=0.05, workers=2)
    for a, b in zip(stacked, seq):
        np.testing.assert_array_equal(a, b)
    allowed = rng.random((40, 64)) < 0.7
    out = gaussian_sampling_batch(qs, 200, 3.0, border=2, allowed=allowed, workers=2)
    for a, q in zip(out, qs):
        np.testing.assert_array_equal(a, gaussian_sampling_reference(q, 200, 3.0, border=2, allowed=allowed))
    assert gaussian_sampling_batch([], 10, 2.0) == []
    with pytest.raises(ValueError):
        gaussian_sampling_batch(qs, 300, 2.0, workers=0)


def test_wide_windows_groups_and_extreme_values():
    """Windows wider than a line (sigma 5, 7.3), frames spanning several 128-px groups, values
    from subnormal to 1e300: the kernel's float order and its padded kernel table stay exact."""
    rng = np.random.default_rng(17)
    h, w = 45, 300
    q = rng.random((h, w))
    assert_same(q, 400, 5.0, 0.05)
    assert_same(q, 250, 7.3, 0.0, border=4)
    ext = rng.random((h, w)) * np.where(rng.random((h, w)) < 0.5, 1e-310, 1e300)
    for sigma in (1.0, 3.0):
        assert_same(ext, 900, sigma, 0.05)
    # equal maxima in different groups of the same band, and in different bands
    q = np.zeros((40, 260))
    q[3, 250] = q[3, 5] = q[20, 130] = q[35, 0] = 1.0
    o = assert_same(q, 12, 1.0, 0.0)
    assert list(o[:4]) == [3 * 260 + 5, 3 * 260 + 250, 20 * 260 + 130, 35 * 260]


def test_workspace_reuse_between_sizes():
    """The per-thread buffers are reused across calls: their old content must never leak in."""
    rng = np.random.default_rng(23)
    big, small = rng.random((70, 133)), rng.random((19, 21))
    first = gaussian_sampling(big, 700, 2.0, return_order=True)[1]
    gaussian_sampling(small, 40, 1.0)
    gaussian_sampling(np.full((70, 133), 9.0), 700, 3.0)
    np.testing.assert_array_equal(gaussian_sampling(big, 700, 2.0, return_order=True)[1], first)
    assert_same(small, 40, 1.0)


def _naive_full_window(q, budget, sigma, grid_fraction=0.0):
    """Eqs. 6-7 with the *uncut* window (side 2 round(2.5 sigma) + 1), no grid, no fill."""
    work = np.asarray(q, dtype=np.float64).copy()
    h, w = work.shape
    r = int(round(2.5 * sigma))
    d = np.arange(-r, r + 1, dtype=np.float64)
    kern = 1.0 - np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / (2.0 * sigma * sigma))
    order = []
    while len(order) < budget:
        idx = int(np.argmax(work))
        if work.flat[idx] <= 0:
            break
        y, x = divmod(idx, w)
        y0, y1, x0, x1 = max(0, y - r), min(h, y + r + 1), max(0, x - r), min(w, x + r + 1)
        work[y0:y1, x0:x1] *= kern[y0 - y + r : y1 - y + r, x0 - x + r : x1 - x + r]
        work[y, x] = 0.0
        order.append(idx)
    return np.asarray(order, dtype=np.int64)


@pytest.mark.parametrize("shape", [(1, 30), (9, 1), (7, 11), (20, 45)])
@pytest.mark.parametrize("sigma", [4.0, 9.7, 40.0, 1e3])
def test_window_cut_at_the_frame_changes_no_pick(shape, sigma):
    """A window wider than the frame is cut to the offsets the frame can reach: same picks."""
    rng = np.random.default_rng(int(sigma) + shape[0])
    q = rng.random(shape) + 0.5
    budget = max(1, q.size // 3)
    expect = _naive_full_window(q, budget, sigma)
    o = assert_same(q, budget, sigma, 0.0)
    np.testing.assert_array_equal(o[: expect.size], expect)
    kern = attenuation_kernel(sigma, shape)
    assert kern.shape == (2 * min(int(round(2.5 * sigma)), shape[0] - 1) + 1,
                          2 * min(int(round(2.5 * sigma)), shape[1] - 1) + 1)
    if sigma < 100:
        full = attenuation_kernel(sigma)
        r, ry, rx = full.shape[0] // 2, kern.shape[0] // 2, kern.shape[1] // 2
        np.testing.assert_array_equal(kern, full[r - ry : r + ry + 1, r - rx : r + rx + 1])


@pytest.mark.parametrize("sigma", [1e6, 1e12, 1e200, 1.7e308])
def test_huge_sigma_is_exact_and_small(sigma):
    rng = np.random.default_rng(1)
    q = rng.random((30, 41))
    o = assert_same(q, 60, sigma, 0.05)
    assert o.size == 60
    assert attenuation_kernel(sigma, q.shape).shape == (59, 81)


def test_attenuation_kernel_without_a_frame_is_bounded():
    from qguide.core.errors import ConfigError

    assert attenuation_kernel(400.0).shape == (2001, 2001)
    with pytest.raises(ConfigError, match="pass the frame shape"):
        attenuation_kernel(1e4)


_CONSTRAINTS = [
    SensorConstraints(),
    SensorConstraints(max_per_row=2),
    SensorConstraints(column_bands=5, max_per_band=40),
    SensorConstraints(min_distance=2.5),
    SensorConstraints(max_per_row=3, column_bands=4, max_per_band=60, min_distance=1.5),
]


@pytest.mark.parametrize("ci", range(len(_CONSTRAINTS)))
@pytest.mark.parametrize("sigma", [1.0, 3.0, 7.3])
def test_constrained_kernel_matches_reference(ci, sigma):
    """The same compiled loop with the feasibility check on: same picks as the plain loop."""
    cons = _CONSTRAINTS[ci]
    rng = np.random.default_rng(ci * 10 + int(sigma))
    for h, w in [(37, 53), (40, 150), (9, 260)]:
        roi = rng.random((h, w)) < 0.8
        for q in (rng.random((h, w)) ** 3, rng.integers(0, 3, (h, w)).astype(float),
                  rng.random((h, w)) * (rng.random((h, w)) < 0.05)):
            for budget in (1, 17, 60):
                if cons.max_per_row and budget > cons.max_per_row * h:
                    continue
                for alpha in (0.0, 0.05, 0.5):
                    assert_same(q, budget, sigma, alpha, border=1, constraints=cons)
                assert_same(q, budget, sigma, 0.05, allowed=roi, constraints=cons)


@settings(max_examples=40, deadline=None)
@given(h=st.integers(1, 24), w=st.integers(1, 40), k=st.integers(1, 4), d=st.sampled_from([0.0, 1.5, 2.2, 3.0]),
       sigma=st.sampled_from([0.5, 1.0, 2.0, 3.0, 50.0]), alpha=st.sampled_from([0.0, 0.05, 0.5]),
       frac=st.floats(0.0, 1.0), seed=st.integers(0, 2**31 - 1))
def test_hypothesis_constrained_kernel(h, w, k, d, sigma, alpha, frac, seed):
    from qguide.core.errors import ConfigError

    rng = np.random.default_rng(seed)
    q = np.floor(rng.random((h, w)) * 3) / 3
    cons = SensorConstraints(max_per_row=k, min_distance=d)
    budget = max(1, int(round(frac * min(h * k, h * w) / (1 + d * d))))
    try:
        cons.validate((h, w), budget)
    except ConfigError:
        return
    try:
        assert_same(q, budget, sigma, alpha, constraints=cons)
    except ConfigError as e:  # a tight minimum distance may jam: both must refuse alike
        assert "only" in str(e)
        with pytest.raises(ConfigError):
            gaussian_sampling_reference(q, budget, sigma, alpha, constraints=cons)
