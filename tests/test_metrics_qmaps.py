import numpy as np
import pytest

from qguide.core.errors import ConfigError, DataError
from qguide.metrics import METRICS, depth_metrics, evaluate, get_metric, register_metric
from qguide.predictors import create_predictor, linear_interpolate, nearest_interpolate
from qguide.predictors.base import Predictor
from qguide.qmaps import compute_qmap, sparse_from_mask


def test_metrics_on_valid_pixels_only():
    y = np.array([[1.0, 2.0], [0.0, 200.0]], np.float32)
    p = np.array([[2.0, 2.0], [5.0, 0.0]], np.float32)
    # valid under DT=100: the first two pixels
    assert evaluate("rmse", y, p, 100) == pytest.approx(np.sqrt(0.5))
    assert evaluate("rel", y, p, 100) == pytest.approx(0.5)
    assert evaluate("mad", y, p, 100) == pytest.approx(0.5)
    assert np.isnan(evaluate("rmse", np.zeros((2, 2)), p))
    d = depth_metrics(y, p, 100)
    assert d["delta1"] == pytest.approx(0.5) and d["mae"] == d["mad"]


def test_unknown_metric():
    with pytest.raises(ConfigError, match="unknown metric 'bogus'"):
        get_metric("bogus")
    with pytest.raises(ConfigError, match="did you mean 'mad'"):
        get_metric("mda")


def test_register_custom_metric():
    register_metric("sq_rel_test", lambda y, p: (y - p) ** 2 / y, overwrite=True)
    try:
        assert evaluate("sq_rel_test", np.array([2.0]), np.array([4.0])) == pytest.approx(2.0)
        with pytest.raises(ConfigError):
            register_metric("sq_rel_test", lambda y, p: y)
    finally:
        METRICS.pop("sq_rel_test")


def test_torch_pointwise():
    torch = pytest.importorskip("torch")
    y, p = torch.tensor([2.0, 4.0]), torch.tensor([1.0, 5.0])
    assert torch.allclose(get_metric("rel").pointwise(y, p), torch.tensor([0.5, 0.25]))


def test_linear_interpolation_exact_on_planes():
    h, w = 30, 40
    yy, xx = np.mgrid[:h, :w]
    plane = (3 + 0.1 * yy + 0.05 * xx).astype(np.float32)
    m = np.zeros((h, w), bool)
    m[::5, ::5] = True
    m[-1, -1] = m[0, -1] = m[-1, 0] = True
    out = linear_interpolate(np.where(m, plane, 0))
    assert np.allclose(out, plane, atol=1e-4)
    # samples are reproduced exactly; outside the hull the nearest sample is used
    m2 = np.zeros((h, w), bool)
    m2[10, 10] = m2[10, 20] = m2[20, 15] = True
    out2 = linear_interpolate(np.where(m2, plane, 0))
    assert np.allclose(out2[m2], plane[m2]) and out2[0, 0] == pytest.approx(plane[10, 10])


def test_degenerate_inputs():
    s = np.zeros((5, 6), np.float32)
    assert np.all(linear_interpolate(s) == 0)
    s[2, 1] = 4.0
    assert np.all(linear_interpolate(s) == 4.0)
    s[2, 4] = 6.0
    s[2, 5] = 7.0  # collinear: nearest fill
    out = linear_interpolate(s)
    assert out[0, 0] == 4.0 and out[4, 5] == 7.0
    assert np.array_equal(out, nearest_interpolate(s))


def test_sparse_drops_beyond_dt():
    y = np.array([[5.0, 150.0, 0.0, np.nan]], np.float32)
    m = np.ones((1, 4), bool)
    assert np.array_equal(sparse_from_mask(y, m, 100.0), np.array([[5.0, 0, 0, 0]], np.float32))


class MeanPredictor(Predictor):
    """Predicts the mean of the samples everywhere: easy to compute by hand."""

    def predict(self, rgb, sparse):
        out = []
        for s in sparse:
            v = s[s > 0]
            out.append(np.full(s.shape, v.mean() if v.size else 0.0, np.float32))
        return np.stack(out)


def test_qmap_equals_hand_computed_mean():
    y = np.array([[1.0, 2.0, 4.0], [8.0, 0.0, 300.0]], np.float32)
    rgb = np.zeros((2, 3, 3), np.uint8)
    J, B, seed = 7, 2, 99
    q = compute_qmap(MeanPredictor(), rgb, y, B, J=J, metric="rmse", depth_threshold=100, rng=seed, batch_size=3)
    # replay the same draws by hand
    rng = np.random.default_rng(seed)
    valid = (y > 0) & (y <= 100)
    cand = np.flatnonzero(valid)
    acc = np.zeros(y.shape)
    for _ in range(J):
        idx = cand[rng.choice(cand.size, size=B, replace=False)]
        pred = y.ravel()[idx].mean()
        acc += np.where(valid, (y - pred) ** 2, 0)
    assert np.allclose(q, acc / J, rtol=1e-6)
    assert q[1, 1] == 0 and q[1, 2] == 0  # no GT, beyond DT
    # deterministic; batch size does not change the result
    q2 = compute_qmap(MeanPredictor(), rgb, y, B, J=J, metric="rmse", depth_threshold=100, rng=seed, batch_size=1)
    assert np.array_equal(q, q2)


def test_qmap_errors():
    rgb = np.zeros((4, 4, 3), np.uint8)
    p = create_predictor("linear")
    with pytest.raises(DataError, match="no valid pixel"):
        compute_qmap(p, rgb, np.zeros((4, 4), np.float32), 2, J=2, rng=0)
    with pytest.raises(ConfigError, match="larger than the allowed region"):
        y = np.zeros((4, 4), np.float32)
        y[0, :3] = 1
        compute_qmap(p, rgb, y, 5, J=2, rng=0)
    with pytest.raises(ConfigError, match="unknown metric"):
        compute_qmap(p, rgb, np.ones((4, 4), np.float32), 2, J=2, metric="nope", rng=0)
    with pytest.raises(ConfigError, match="unknown predictor"):
        create_predictor("magic")


def test_qmap_linear_highlights_depth_edges():
    h, w = 40, 60
    y = np.full((h, w), 10.0, np.float32)
    y[:, 30:] = 30.0  # a depth step
    rgb = np.zeros((h, w, 3), np.uint8)
    q = compute_qmap(create_predictor("linear"), rgb, y, 24, J=20, rng=0)
    edge = q[:, 25:35].mean()
    flat = np.concatenate([q[:, :15], q[:, 45:]], axis=1).mean()
    assert edge > 20 * flat


@pytest.mark.parametrize("seed", range(6))
def test_fast_linear_matches_reference(seed):
    from qguide.predictors import linear_interpolate_reference

    r = np.random.default_rng(seed)
    h, w = r.integers(5, 70, size=2)
    n = int(r.integers(3, max(4, h * w // 8)))
    sp = np.zeros((h, w), np.float32)
    sp.flat[r.choice(h * w, n, replace=False)] = r.random(n) * 50 + 0.5
    assert np.allclose(linear_interpolate(sp), linear_interpolate_reference(sp), atol=1e-4, rtol=1e-5)
