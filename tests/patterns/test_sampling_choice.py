"""Choosing Gaussian sampling's parameters on validation (the sigma stage's sweep)."""

import numpy as np
import pytest

from qguide.data.frame import Frame
from qguide.core.errors import ConfigError
from qguide.metrics import evaluate as evaluate_metric
from qguide.pipeline.sampling_stages import choose_sampling, grid_fraction_candidates
from qguide.predictors import linear_interpolate
from qguide.qmaps import sparse_from_mask


def _frames(n=3, h=48, w=64):
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    out = []
    for i in range(n):
        d = 5.0 + 0.2 * yy + 0.1 * (1 + i) * xx + 2.0 * np.sin(xx / 7.0 + i) * np.cos(yy / 9.0)
        rgb = np.stack([np.clip(d * 8, 0, 255)] * 3, -1).astype(np.uint8)
        out.append(Frame(rgb, d.astype(np.float32), f"f{i}"))
    return out


def _corner_maps(frames):
    """Importance maps that put everything in one corner of each frame."""
    qs = []
    for f in frames:
        q = np.full(f.shape, 1e-6, np.float32)
        q[:8, :8] = 1.0
        qs.append(q)
    return qs


def _interpolate(fs, masks):
    return [linear_interpolate(sparse_from_mask(f.depth, m, 100.0)) for f, m in zip(fs, masks)]


def _rmse(f, y):
    return evaluate_metric("rmse", f.depth, y, 100.0)


def test_a_misleading_map_makes_the_sweep_spend_more_on_the_grid():
    """An importance map that puts everything in one corner of a frame whose depth varies
    everywhere: with interpolation as P, the sweep must pick the largest grid share."""
    frames = _frames()
    qs, predict, error = _corner_maps(frames), _interpolate, _rmse

    res = choose_sampling(frames, {"importance": qs}, predict, error, 60, [1.0, 2.0], [0.0], [0.05, 0.3, 0.6], 0)
    assert len(res["sweep"]) == 6 and {r["grid_fraction"] for r in res["sweep"]} == {0.05, 0.3, 0.6}
    assert res["importance"]["grid_fraction"] == 0.6
    by_share = {a: min(r["importance"] for r in res["sweep"] if r["grid_fraction"] == a) for a in (0.05, 0.3, 0.6)}
    assert by_share[0.6] < by_share[0.3] < by_share[0.05]
    # a single share is the paper's fixed alpha: every row carries it
    one = choose_sampling(frames, {"importance": qs}, predict, error, 60, [1.0], [0.0], 0.05, 0)
    assert one["importance"] == {"sigma": 1.0, "smoothing": 0.0, "grid_fraction": 0.05}


def test_grid_fraction_candidates():
    assert grid_fraction_candidates([0.5, 0.05, 0.5]) == [0.05, 0.5]
    with pytest.raises(ConfigError, match="sampling.search.grid_fraction is empty"):
        grid_fraction_candidates([])
    with pytest.raises(ConfigError):
        grid_fraction_candidates([1.0])


def test_the_lowest_error_wins_over_shares():
    """Several shares: the triple with the lowest mean error wins, whichever share it has."""
    frames = _frames()
    qs, predict, error = _corner_maps(frames), _interpolate, _rmse

    args = (frames, {"importance": qs}, predict, error, 60, [1.0, 2.0], [0.0], [0.05, 0.6], 0)
    free = choose_sampling(*args)
    best = min(free["sweep"], key=lambda r: r["importance"])
    assert free["importance"] == {k: best[k] for k in ("sigma", "smoothing", "grid_fraction")}
    assert free["importance"]["grid_fraction"] == 0.6


def test_the_learned_two_pass_map_is_kept_only_where_validation_shows_it_beats_the_rule():
    """learned_map_check: a learned map lower on nearly every frame is kept; one that is as good on
    average (noise), or worse, gives way to the rule; pairs with a NaN are dropped; the same seed
    gives the same decision and bound."""
    import numpy as np

    from qguide.patterns.twopass import learned_map_check

    rng = np.random.default_rng(0)
    rule = 0.12 + 0.02 * rng.random(60)
    better = learned_map_check(rule - 0.004 + 0.002 * rng.standard_normal(60), rule, np.random.default_rng(1))
    assert better["map"] == "learned" and better["bound"] < 0 and better["frames"] == 60
    assert better["learned_better"] > 0.9
    noise = rule + 0.004 * rng.standard_normal(60)
    noise -= noise.mean() - rule.mean() + 0.0002  # 0.0002 lower on average, within the frames' noise
    even = learned_map_check(noise, rule, np.random.default_rng(1))
    assert even["map"] == "rule" and even["mean_difference"] < 0 < even["bound"]
    assert learned_map_check(rule + 0.003, rule, np.random.default_rng(1))["map"] == "rule"
    with_nan = np.where(np.arange(60) < 5, np.nan, rule - 0.01)
    assert learned_map_check(with_nan, rule, np.random.default_rng(1))["frames"] == 55
    assert learned_map_check(noise, rule, np.random.default_rng(3)) == learned_map_check(noise, rule,
                                                                                         np.random.default_rng(3))
    assert learned_map_check([np.nan], [0.1], np.random.default_rng(0))["map"] == "rule"


def test_rule_kind_is_the_rule_a_learned_two_pass_kind_corrects():
    import pytest

    from qguide.core.errors import ConfigError
    from qguide.patterns.kinds import rule_kind

    assert rule_kind("twopass") == "twopass_rule"
    with pytest.raises(ConfigError, match="'importance' is not a learned two-pass kind"):
        rule_kind("importance")
