import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from qguide.core.errors import ConfigError
from qguide.patterns import (
    attenuation_kernel,
    gaussian_sampling,
    gaussian_sampling_reference,
    grid_pattern,
    make_pattern,
    random_pattern,
    resolve_budget,
    superpixel_pattern,
)

shapes = st.tuples(st.integers(1, 40), st.integers(1, 40))


@settings(max_examples=150, deadline=None)
@given(shape=shapes, data=st.data())
def test_grid_exact_budget(shape, data):
    b = data.draw(st.integers(1, shape[0] * shape[1]))
    m = grid_pattern(shape, b)
    assert m.shape == shape and m.dtype == bool and int(m.sum()) == b


@settings(max_examples=150, deadline=None)
@given(shape=shapes, seed=st.integers(0, 2**31), data=st.data())
def test_random_exact_budget_and_deterministic(shape, seed, data):
    b = data.draw(st.integers(1, shape[0] * shape[1]))
    m1 = random_pattern(shape, b, np.random.default_rng(seed))
    m2 = random_pattern(shape, b, seed)
    assert int(m1.sum()) == b
    assert np.array_equal(m1, m2)


def test_random_region_only(rng):
    region = np.zeros((20, 30), bool)
    region[5:10, 3:20] = True
    m = random_pattern(region.shape, 40, rng, region=region)
    assert m.sum() == 40 and not (m & ~region).any()
    with pytest.raises(ValueError, match="allowed region"):
        random_pattern(region.shape, int(region.sum()) + 1, rng, region=region)


def test_random_needs_explicit_rng():
    with pytest.raises(TypeError):
        random_pattern((4, 4), 2, None)


def test_grid_is_even():
    m = grid_pattern((96, 160), 154)
    rows, cols = np.nonzero(m)
    # spacing about sqrt(96*160/154) ~ 10 px in both directions
    assert 8 <= np.median(np.diff(np.unique(rows))) <= 12
    assert 8 <= np.median(np.diff(np.unique(cols))) <= 12


@settings(max_examples=80, deadline=None)
@given(shape=st.tuples(st.integers(1, 25), st.integers(1, 25)), seed=st.integers(0, 1000),
       sigma=st.sampled_from([0.5, 1.0, 2.0, 3.0]), alpha=st.sampled_from([0.0, 0.05, 0.3]),
       kind=st.sampled_from(["uniform", "ties", "zeros", "sparse"]), data=st.data())
def test_gaussian_exact_budget_no_duplicates(shape, seed, sigma, alpha, kind, data):
    r = np.random.default_rng(seed)
    q = {"uniform": r.random(shape), "ties": r.integers(0, 3, shape).astype(float),
         "zeros": np.zeros(shape), "sparse": (r.random(shape) > 0.9) * r.random(shape)}[kind]
    b = data.draw(st.integers(1, shape[0] * shape[1]))
    mask, order = gaussian_sampling_reference(q, b, sigma, grid_fraction=alpha, return_order=True)
    assert int(mask.sum()) == b
    assert len(order) == b and len(np.unique(order)) == b
    assert np.array_equal(np.flatnonzero(mask), np.sort(order))


def test_gaussian_never_samples_zero_q_unless_forced(rng):
    q = np.zeros((30, 30))
    q[5:25, 5:25] = rng.random((20, 20)) + 0.1
    m = gaussian_sampling(q, 50, 1.0, grid_fraction=0.0)
    assert not (m & (q == 0)).any()
    # budget larger than the support: the rest is filled, still exact, no duplicates
    m = gaussian_sampling(q, 500, 1.0, grid_fraction=0.0)
    assert m.sum() == 500 and (m & (q > 0)).sum() == 400


def test_gaussian_attenuates_and_spreads():
    q = np.ones((1, 50))
    _, order = gaussian_sampling_reference(q, 5, 2.0, grid_fraction=0.0, return_order=True)
    # first pick is the lowest index on ties; the next ones avoid its 11-px window
    assert order[0] == 0
    assert np.all(np.diff(np.sort(order)) >= 5)


def test_kernel_sizes():
    assert [attenuation_kernel(s).shape[0] for s in (1, 2, 3)] == [5, 11, 17]
    k = attenuation_kernel(2)
    assert k[5, 5] == 0 and k.max() < 1 and np.allclose(k, k.T)


def test_gaussian_deterministic_and_grid_share(rng):
    q = rng.random((48, 64))
    a = gaussian_sampling(q, 100, 2.0, grid_fraction=0.1)
    b = gaussian_sampling(q.copy(), 100, 2.0, grid_fraction=0.1)
    assert np.array_equal(a, b)
    g = grid_pattern((48, 64), 10)
    assert (a & g).sum() == 10  # the coarse grid share is part of the pattern


def test_superpixel_exact_and_inside(rng):
    rgb = (rng.random((48, 64, 3)) * 255).astype(np.uint8)
    rgb[:, :32] = [200, 30, 30]
    for b in (1, 7, 31, 100, 300):
        m = superpixel_pattern(rgb, b)
        assert int(m.sum()) == b
    assert np.array_equal(superpixel_pattern(rgb, 31), superpixel_pattern(rgb, 31))
    region = np.zeros((48, 64), bool)
    region[10:40, 10:50] = True
    m = superpixel_pattern(rgb, 40, region=region)
    assert m.sum() == 40 and not (m & ~region).any()


@pytest.mark.parametrize("bad", [0, -3, 10**9, 2.5, "ten", True])
def test_bad_budgets(bad, rng):
    with pytest.raises(ConfigError):
        grid_pattern((10, 10), bad)
    with pytest.raises(ConfigError):
        random_pattern((10, 10), bad, rng)
    with pytest.raises(ConfigError):
        gaussian_sampling(np.ones((10, 10)), bad, 1.0)


@pytest.mark.parametrize("sigma", [0, -1, float("nan"), float("inf")])
def test_bad_sigma(sigma):
    with pytest.raises(ConfigError, match="sigma"):
        gaussian_sampling(np.ones((10, 10)), 5, sigma)


@pytest.mark.parametrize("alpha", [-0.1, 1.0, 1.5, float("nan")])
def test_bad_grid_fraction(alpha):
    with pytest.raises(ConfigError, match="grid fraction"):
        gaussian_sampling(np.ones((10, 10)), 5, 1.0, grid_fraction=alpha)


def test_resolve_budget():
    assert resolve_budget(0.01, (760, 1280)) == 9728
    assert resolve_budget(50, (10, 10)) == 50
    with pytest.raises(ConfigError):
        resolve_budget(1.5, (10, 10))
    with pytest.raises(ConfigError):
        resolve_budget(101, (10, 10))


def test_make_pattern_unknown():
    with pytest.raises(ConfigError, match="unknown pattern"):
        make_pattern("spiral", (4, 4), 2)


# ---- input checks: one clear ValueError / TypeError at the top ---------------------------------
def test_type_errors_are_both_type_and_config_errors():
    from qguide.patterns import PatternTypeError

    for call in (lambda: grid_pattern((10, 10), "ten"), lambda: random_pattern((10, 2.5), 3, 0),
                 lambda: gaussian_sampling(np.ones((4, 4), dtype=complex), 3, 1.0),
                 lambda: gaussian_sampling(np.ones((4, 4), dtype=bool), 3, 1.0),
                 lambda: gaussian_sampling(np.ones((4, 4)), 3, "2"),
                 lambda: gaussian_sampling(np.ones((4, 4)), 3, 1.0, allowed=np.full((4, 4), "x")),
                 lambda: gaussian_sampling(np.ones((4, 4)), 3, 1.0, constraints="rows"),
                 lambda: superpixel_pattern(np.zeros((8, 8, 3), dtype=object), 3)):
        with pytest.raises(PatternTypeError) as e:
            call()
        assert isinstance(e.value, TypeError) and isinstance(e.value, ConfigError)


def test_maps_must_be_finite_and_non_negative():
    from qguide.core.errors import DataError
    from qguide.patterns import importance_pattern, smooth_map

    for bad in (np.nan, np.inf, -1.0):
        q = np.ones((10, 12))
        q[2, 3] = bad
        for call in (lambda: gaussian_sampling(q, 5, 1.0), lambda: gaussian_sampling_reference(q, 5, 1.0),
                     lambda: importance_pattern(q, 5, 1.0, 1.0), lambda: smooth_map(q, 1.0),
                     lambda: make_pattern("oracle", (10, 12), 5, q=q)):
            with pytest.raises(DataError, match="finite and >= 0"):
                call()
    with pytest.raises(ConfigError, match="empty"):
        gaussian_sampling(np.ones((0, 5)), 1, 1.0)
    with pytest.raises(ConfigError, match="2-D"):
        gaussian_sampling(np.ones(5), 1, 1.0)


def test_allowed_masks_hold_every_sample_or_refuse():
    rng = np.random.default_rng(0)
    q = rng.random((20, 30))
    allowed = np.zeros((20, 30), bool)
    allowed[5:9, 10:14] = True  # 16 pixels
    for fn in (gaussian_sampling, gaussian_sampling_reference):
        m = fn(q, 16, 2.0, grid_fraction=0.5, allowed=allowed)  # grid share, greedy and fill all inside
        assert m.sum() == 16 and not (m & ~allowed).any()
        with pytest.raises(ConfigError, match="allowed region \\(16 pixels\\)"):
            fn(q, 17, 2.0, allowed=allowed)
        with pytest.raises(ConfigError, match="allowed region \\(0 pixels\\)"):
            fn(q, 1, 2.0, allowed=np.zeros((20, 30), bool))
        with pytest.raises(ConfigError, match="mask is"):
            fn(q, 1, 2.0, allowed=np.ones((20, 31), bool))
    with pytest.raises(ConfigError, match="other than 0 and 1"):
        random_pattern((4, 4), 2, 0, region=np.full((4, 4), 0.5))
    m = random_pattern((4, 4), 2, 0, region=np.eye(4, dtype=np.uint8) * 255)  # nonzero integers are True
    assert not (m & ~np.eye(4, dtype=bool)).any()


@pytest.mark.parametrize("bad", [-1, 2.0, True, "1"])
def test_bad_border(bad):
    with pytest.raises(ConfigError, match="border"):
        gaussian_sampling(np.ones((10, 10)), 5, 1.0, border=bad)


def test_smoothing_bound():
    from qguide.patterns import importance_pattern, smooth_map
    from qguide.patterns.importance import smoothing_limit

    q = np.random.default_rng(1).random((30, 100))
    assert smoothing_limit(q.shape) == 100 and smoothing_limit((3, 4)) == 64
    assert smooth_map(q, 100.0).shape == q.shape
    for bad in (100.5, 1e9, -0.5, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="smoothing"):
            importance_pattern(q, 10, 2.0, smoothing=bad)
