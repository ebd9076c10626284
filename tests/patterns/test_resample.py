"""The fused Q-hat upsampling + pre-blur operator (qguide.patterns.resample) and the Sampler's use of it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from qguide.core.errors import ConfigError, DataError
from qguide.patterns import gaussian_sampling_reference, make_pattern
from qguide.patterns.gaussian import gaussian_sampling
from qguide.patterns.resample import (
    UpsampleSmooth,
    bilinear_matrix,
    upsample_smooth,
    upsample_smooth_reference,
)

GEOMETRIES = [((12, 16), (48, 64), 4.0), ((30, 40), (61, 83), 2.5), ((17, 9), (17, 40), 0.0), ((8, 8), (64, 64), 30.0)]


def _qhat(shape, seed=0, zeros=True):
    rng = np.random.default_rng(seed)
    q = (rng.random(shape) ** 3).astype(np.float32)
    if zeros:
        q[: shape[0] // 3, : shape[1] // 2] = 0.0  # a region beyond DT: stays 0 after the blur
    return q


@pytest.mark.parametrize("small,size,smoothing", GEOMETRIES)
def test_operator_matches_the_two_steps(small, size, smoothing):
    q = _qhat(small)
    ref = upsample_smooth_reference(q, size, smoothing)
    got = upsample_smooth(q, size, smoothing)
    assert got.shape == size and got.dtype == np.float64
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6 * ref.max())  # cv2 resamples in float32
    assert np.array_equal(got > 0, ref > 0)  # the zero region is exact
    assert (got >= 0).all()


def test_bilinear_matrix_is_cv2s_resize():
    x = np.random.default_rng(1).random((13, 1)).astype(np.float32)
    u = bilinear_matrix(13, 50)
    np.testing.assert_allclose(u @ x[:, 0], cv2.resize(x, (1, 50), interpolation=cv2.INTER_LINEAR)[:, 0], atol=1e-6)
    assert np.allclose(u.sum(axis=1), 1.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fused_map_gives_the_reference_picks(seed):
    """On maps without near-ties (random Q-hat) the greedy picks are those of the two-step map."""
    q = _qhat((30, 40), seed)
    ref_map = upsample_smooth_reference(q, (120, 160), 4.0)
    fused = upsample_smooth(q, (120, 160), 4.0)
    _, o_ref = gaussian_sampling_reference(ref_map, 192, 3.0, 0.05, return_order=True)
    m, o = gaussian_sampling(fused, 192, 3.0, 0.05, return_order=True)
    assert int(m.sum()) == 192
    assert np.array_equal(o, o_ref)


def test_operator_is_cached_and_deterministic():
    from qguide.patterns import resample

    q = _qhat((12, 16))
    a = upsample_smooth(q, (48, 64), 3.0)
    op = resample._cache[((12, 16), (48, 64), 3.0)]
    b = upsample_smooth(q, (48, 64), 3.0)
    assert resample._cache[((12, 16), (48, 64), 3.0)] is op
    assert np.array_equal(a, b)
    out = np.full((48, 64), np.nan)
    assert upsample_smooth(q, (48, 64), 3.0, out=out) is not None and np.array_equal(out, a)


def test_bad_input():
    q = _qhat((12, 16))
    q[0, 0] = np.nan
    with pytest.raises(DataError, match="NaN"):
        upsample_smooth(q, (48, 64), 2.0)
    with pytest.raises(ConfigError, match="resamples"):
        UpsampleSmooth((12, 16), (48, 64), 2.0)(np.ones((10, 10)))
    with pytest.raises(ConfigError, match="enlarges"):
        UpsampleSmooth((12, 16), (6, 64), 2.0)
    with pytest.raises(ConfigError, match="smoothing"):
        UpsampleSmooth((12, 16), (48, 64), -1.0)
    for out in (np.empty((40, 64)), np.empty((48, 64), np.float32), np.empty((48, 128))[:, ::2]):
        with pytest.raises(ConfigError, match="out must be"):
            upsample_smooth(_qhat((12, 16)), (48, 64), 2.0, out=out)


@pytest.fixture(scope="module")
def indoor():
    from qguide.sensor.sampler import Sampler

    return Sampler.from_pretrained("indoor", device="cpu", verbose=False)


def test_sampler_pattern_equals_the_plain_two_steps(indoor):
    """Above the training scale the Sampler's fused path gives the plain steps' patterns (Q-hat at
    RGB2Q's resolution blurred there, resampled, sampled), exactly B."""
    from qguide.data.synthetic import synthesize_frame

    h, w = 240, 320  # twice the indoor model's 160x120 per side: Q-hat is resampled and blurred 4 px
    rgb = synthesize_frame(w, h, seed=3).rgb
    assert indoor.scale((h, w)) != 1.0
    B = int(0.01 * h * w)
    mask = indoor.pattern(rgb, B)
    assert int(mask.sum()) == B and set(indoor.timings) == {"rgb2q", "upsample", "sampling"}
    p = indoor.sampling_for((h, w), B)
    small = indoor.qhat(rgb, at="rgb2q")
    assert small.shape == (120, 160)
    plain = upsample_smooth_reference(small, (h, w), p["smoothing"])
    ref = make_pattern("importance", (h, w), B, q=plain, sigma=p["sigma"], smoothing=0.0,
                       grid_fraction=p["grid_fraction"], border=int(p["border"]))
    assert np.array_equal(mask, ref)
    batch = indoor.pattern(np.stack([rgb, rgb[::-1].copy()]), B)
    assert np.array_equal(batch[0], mask) and int(batch[1].sum()) == B
    m4 = indoor.pattern(rgb, B, max_per_row=4)  # constraints go through the fused path too
    assert int(m4.sum()) == B and int(m4.sum(axis=1).max()) <= 4


@pytest.mark.parametrize("case", ["plain", "exhausted", "constrained", "allowed"])
def test_sampling_of_a_filled_map_equals_gaussian_sampling(case):
    """gaussian_sampling_of writes the map into the kernel's workspace: the picks do not change."""
    from qguide.patterns import SensorConstraints
    from qguide.patterns.gaussian import gaussian_sampling_of

    rng = np.random.default_rng(5)
    q = rng.random((37, 53)) ** 2  # 53 columns: the workspace has padding columns
    kw = {"border": 2}
    budget = 60
    if case == "exhausted":  # fewer positive pixels than the budget: the fill order needs the map again
        q[:, 5:] = 0.0
        budget = 250
    if case == "constrained":
        kw["constraints"] = SensorConstraints(max_per_row=3, min_distance=1.5)
    if case == "allowed":
        kw["allowed"] = rng.random((37, 53)) > 0.3
    calls = []

    def fill(out):
        calls.append(out.shape)
        out[...] = q

    m, o = gaussian_sampling_of(fill, (37, 53), budget, 2.0, 0.1, return_order=True, **kw)
    m_ref, o_ref = gaussian_sampling(q, budget, 2.0, 0.1, return_order=True, **kw)
    assert np.array_equal(o, o_ref) and np.array_equal(m, m_ref) and int(m.sum()) == budget
    assert calls[0] == (37, 53) and len(calls) == (2 if case == "exhausted" else 1)
    if case == "plain":
        _, o_plain = gaussian_sampling_reference(q, budget, 2.0, 0.1, return_order=True, **kw)
        assert np.array_equal(o, o_plain)
