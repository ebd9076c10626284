"""The sensor path of the learned two-pass kind: Sampler.first_pass / pattern(kind="twopass") (issue 27)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from qguide.core.errors import ConfigError
from qguide.patterns.twopass import first_pass


def _scene(shape=(60, 80), seed=0):
    rng = np.random.default_rng(seed)
    d = np.full(shape, 2.0)
    d[:, 35 + seed:] = 3.5
    d[20:35, 10:25] = 1.2
    return d + 0.01 * rng.random(shape)


def _samplers(tmp_path):
    from qguide import Sampler
    from qguide.core.checkpoint import save_checkpoint
    from qguide.rgb2q.translators import create_translator

    model = create_translator("rgbd2q", size="tiny")  # untrained: the rule's map exactly
    ckpt = save_checkpoint(tmp_path / "rgbd2q.safetensors", model, "rgbd2q", model.init_kwargs,
                           extra={"q_power": 0.25, "q_scale": 1.0})
    plain = Sampler.from_checkpoints(predictor="linear", sampling={"sigma": 2.0, "smoothing": 1.0,
                                                                   "grid_fraction": 0.05})
    chosen = {"sigma": 2.0, "smoothing": 1.0, "grid_fraction": 0.3}
    spec = dataclasses.replace(plain.spec, translators={"rgbd2q": ckpt},
                               kind_sampling={"twopass": chosen, "twopass_rule": chosen})
    return Sampler(spec, device="cpu"), plain


def test_sampler_twopass_has_exactly_b_with_its_first_pass_and_an_untrained_one_is_the_rule(tmp_path):
    s, _ = _samplers(tmp_path)
    d = _scene()
    rgb = np.random.default_rng(1).integers(0, 256, d.shape + (3,), dtype=np.uint8)
    first = s.first_pass(rgb, 96, "twopass")
    np.testing.assert_array_equal(first, first_pass(d.shape, 96, 0.3))  # the chosen share
    measured = np.where(first, d, 0.0)
    mask = s.pattern(rgb, 96, "twopass", first=measured)
    assert mask.sum() == 96 and not (first & ~mask).any() and (mask & ~first).sum() == 96 - first.sum()
    np.testing.assert_array_equal(mask, s.pattern(rgb, 96, "twopass_rule", first=measured))


def test_a_model_without_the_translator_says_so_in_one_line(tmp_path):
    _, plain = _samplers(tmp_path)
    d = _scene()
    rgb = np.zeros(d.shape + (3,), np.uint8)
    measured = np.where(plain.first_pass(rgb, 96, "twopass"), d, 0.0)
    with pytest.raises(ConfigError, match="has no rgbd2q network, which the 'twopass' pattern needs") as e:
        plain.pattern(rgb, 96, "twopass", first=measured)
    assert "\n" not in str(e.value)


def test_simulate_runs_both_passes_of_twopass(tmp_path):
    from qguide.data.frame import Frame
    from qguide.sensor.simulate import simulate

    s, _ = _samplers(tmp_path)
    frames = [Frame(rgb=np.zeros((60, 80, 3), np.uint8), depth=_scene(seed=k).astype(np.float32), name=f"f{k}")
              for k in range(2)]
    res = simulate(s, frames, 96, "twopass", depth_threshold=4.0, progress=False)
    rule = simulate(s, frames, 96, "twopass_rule", depth_threshold=4.0, progress=False)
    assert res.summary["frames"] == 2 and all(r["samples"] == 96 for r in res.rows)
    assert [r["rmse"] for r in res.rows] == [r["rmse"] for r in rule.rows]


# ---------------------------------------------------------------- the map at the training scale (issues 27, 30)
TRAIN_SHAPE, TRAIN_B, SHARE = (60, 80), 48, 0.3


def _scaled_samplers(tmp_path, **options):
    """A Sampler trained at 60x80 with B0 = 48 (untrained tiny rgbd2q), twopass and twopass_rule at share 0.3."""
    from qguide import Sampler
    from qguide.core.checkpoint import save_checkpoint
    from qguide.rgb2q.translators import create_translator

    model = create_translator("rgbd2q", size="tiny")
    ckpt = save_checkpoint(tmp_path / "rgbd2q.safetensors", model, "rgbd2q", model.init_kwargs,
                           extra={"q_power": 0.25, "q_scale": 1.0})
    plain = Sampler.from_checkpoints(predictor="linear", sampling={"sigma": 2.0, "smoothing": 1.0, "grid_fraction": 0.05},
                                     train_shape=TRAIN_SHAPE, train_budget=TRAIN_B)
    chosen = {"sigma": 2.0, "smoothing": 1.0, "grid_fraction": SHARE}
    spec = dataclasses.replace(plain.spec, translators={"rgbd2q": ckpt},
                               kind_sampling={"twopass": chosen, "twopass_rule": chosen})
    return Sampler(spec, device="cpu", **options)


class _Recording:
    """Wraps a two-pass translator and keeps what reaches it."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []

    def predict_map(self, rgb, first_sparse):
        self.calls.append((np.array(rgb), np.array(first_sparse)))
        return self.inner.predict_map(rgb, first_sparse)


def _frame(shape, seed=1):
    d = _scene(shape)
    d[: shape[0] // 2, : shape[1] // 4] = 0.0  # no return there
    rgb = np.random.default_rng(seed).integers(0, 256, shape + (3,), dtype=np.uint8)
    return rgb, d


@pytest.mark.parametrize("kind", ["twopass", "twopass_rule"])
def test_at_four_times_the_training_scale_the_pattern_is_exactly_b_keeps_its_first_pass_and_is_deterministic(
        tmp_path, kind):
    s = _scaled_samplers(tmp_path)
    rgb, d = _frame((240, 320))
    B = 768  # the training density: 48 / (60 * 80)
    assert s.two_pass_size((240, 320)) == TRAIN_SHAPE
    first = s.first_pass(rgb, B, kind)
    measured = np.where(first, d, 0.0)
    mask = s.pattern(rgb, B, kind, first=measured)
    assert mask.shape == (240, 320) and int(mask.sum()) == B
    assert not (first & ~mask).any() and int((mask & ~first).sum()) == B - int(first.sum())
    np.testing.assert_array_equal(mask, s.pattern(rgb, B, kind, first=measured))
    full = _scaled_samplers(tmp_path, twopass_at="frame").pattern(rgb, B, kind, first=measured)
    assert int(full.sum()) == B and not np.array_equal(full, mask)  # the map was made elsewhere


def test_the_translator_sees_the_first_pass_at_the_training_scale_and_density(tmp_path):
    from qguide.patterns.twopass import first_pass_size

    s = _scaled_samplers(tmp_path)
    rgb, d = _frame((240, 320))
    B = 768
    first = s.first_pass(rgb, B, "twopass")
    rec = _Recording(s._translator("twopass"))
    s._translators["rgbd2q"] = rec
    s.pattern(rgb, B, "twopass", first=np.where(first, d, 0.0))
    (x, fp), = rec.calls
    assert x.shape == TRAIN_SHAPE + (3,) and fp.shape == TRAIN_SHAPE
    lo = first_pass(TRAIN_SHAPE, TRAIN_B, SHARE)  # the training scale's first pass of B0 = 48
    assert int(lo.sum()) == first_pass_size(TRAIN_B, SHARE) and not ((fp > 0) & ~lo).any()
    # every first-pass pixel that returned took a measured depth; where nothing returned it stays 0
    assert set(np.unique(fp[lo & (fp > 0)]).tolist()) <= set(np.unique(d[first].astype(np.float32)).tolist())
    assert (fp[lo] == 0).any() and (fp[lo] > 0).sum() > lo.sum() // 2


@pytest.mark.parametrize("shape", [TRAIN_SHAPE, (64, 84)])  # the training size, and one within the tolerance
@pytest.mark.parametrize("kind", ["twopass", "twopass_rule"])
def test_at_the_training_scale_the_picks_are_the_frame_size_maps_bit_for_bit(tmp_path, kind, shape):
    from qguide.patterns import make_pattern
    from qguide.patterns.twopass import depth_edge_importance

    s = _scaled_samplers(tmp_path)
    rgb, d = _frame(shape)
    B = 48
    assert s.two_pass_size(shape) == shape
    measured = np.where(s.first_pass(rgb, B, kind), d, 0.0).astype(np.float32)  # the sensor's float32 metres
    mask = s.pattern(rgb, B, kind, first=measured)
    p = s.sampling_for(shape, B, kind)
    q = s._translator(kind).predict_map(rgb, measured) if kind == "twopass" else depth_edge_importance(measured, 0.0)
    plain = make_pattern(kind, shape, B, q=q.astype(np.float32),
                         sigma=p["sigma"], smoothing=p["smoothing"], grid_fraction=p["grid_fraction"],
                         border=int(p["border"]))
    np.testing.assert_array_equal(mask, plain)
    np.testing.assert_array_equal(mask, _scaled_samplers(tmp_path, twopass_at="frame").pattern(rgb, B, kind,
                                                                                              first=measured))


def test_a_frame_below_the_training_scale_keeps_exactly_b_and_its_first_pass(tmp_path):
    s = _scaled_samplers(tmp_path)
    rgb, d = _frame((30, 40))
    first = s.first_pass(rgb, 12, "twopass_rule")
    mask = s.pattern(rgb, 12, "twopass_rule", first=np.where(first, d, 0.0))
    assert s.two_pass_size((30, 40)) == TRAIN_SHAPE and int(mask.sum()) == 12 and not (first & ~mask).any()


def test_twopass_at_must_be_known(tmp_path):
    with pytest.raises(ConfigError, match="twopass_at must be one of training, frame, got 'low'") as e:
        _scaled_samplers(tmp_path, twopass_at="low")
    assert "\n" not in str(e.value)


def test_lowres_first_pass_takes_the_nearest_return_and_zero_where_none_is_near():
    from qguide.sensor.twopass_scale import lowres_budget, lowres_first_pass

    m = first_pass((48, 64), 192, 0.5)
    depth = np.where(m, np.arange(48 * 64, dtype=float).reshape(48, 64) + 1.0, 0.0)
    lo = lowres_first_pass(depth, np.nonzero(m), (12, 16), 192, 0.5)
    lo_mask = first_pass((12, 16), lowres_budget(192, (48, 64), (12, 16)), 0.5)
    r, c = np.nonzero(m)
    for i, j in zip(*np.nonzero(lo_mask)):
        y, x = (i + 0.5) * 4 - 0.5, (j + 0.5) * 4 - 0.5
        k = np.argmin((r - y) ** 2 + (c - x) ** 2)
        assert lo[i, j] == depth[r[k], c[k]]
    assert int((lo > 0).sum()) == int(lo_mask.sum())
    one = np.zeros_like(m)
    one[0, 0] = True  # a single measured pixel: only the low-res pixels within its spacing take it
    lo1 = lowres_first_pass(np.where(one, 2.0, 0.0), np.nonzero(one), (12, 16), 192, 0.5)
    assert 0 < int((lo1 > 0).sum()) < int(lo_mask.sum())
    assert not lowres_first_pass(np.zeros((48, 64)), np.nonzero(m), (12, 16), 192, 0.5).any()


def test_the_rule_maps_every_return_at_the_training_scale(tmp_path, monkeypatch):
    import qguide.patterns.twopass as tp
    from qguide.sensor.sampler import scatter_sparse

    seen, rule = [], tp.depth_edge_importance
    monkeypatch.setattr(tp, "depth_edge_importance", lambda sp, *a, **k: seen.append(np.array(sp)) or rule(sp, *a, **k))
    s = _scaled_samplers(tmp_path)
    rgb, d = _frame((240, 320))
    first = s.first_pass(rgb, 768, "twopass_rule")
    measured = np.where(first, d, 0.0).astype(np.float32)
    s.pattern(rgb, 768, "twopass_rule", first=measured)
    (sp,) = seen
    assert sp.shape == TRAIN_SHAPE and int((sp > 0).sum()) == int((measured > 0).sum())  # no return lost or mixed
    np.testing.assert_array_equal(sp, scatter_sparse(measured, TRAIN_SHAPE))


# ---------------------------------------------------------------- the guide started by first_pass (issue 27)
def _guided_sampler(tmp_path, **options):
    """A Sampler trained at 60x80 whose rgbd2q has a guide and random heads (its guide matters)."""
    import torch

    from qguide import Sampler
    from qguide.core.checkpoint import save_checkpoint
    from qguide.rgb2q.translators import create_translator

    torch.manual_seed(5)
    model = create_translator("rgbd2q", size="tiny", guide="regression", guide_size="tiny").eval()
    for p in model.parameters():
        p.data.normal_(0, 0.3)
    ckpt = save_checkpoint(tmp_path / "rgbd2q_guided.safetensors", model, "rgbd2q", model.init_kwargs,
                           extra={"q_power": 0.25, "q_scale": 1.0})
    base = _scaled_samplers(tmp_path)
    return Sampler(dataclasses.replace(base.spec, translators={"rgbd2q": ckpt}), device="cpu", **options)


@pytest.mark.parametrize("shape", [TRAIN_SHAPE, (240, 320)])
def test_the_guide_started_by_first_pass_gives_the_same_pattern_and_is_used_once(tmp_path, shape):
    s = _guided_sampler(tmp_path)
    assert s._translator("twopass").guided
    rgb, d = _frame(shape)
    B = TRAIN_B * (shape[0] * shape[1]) // (TRAIN_SHAPE[0] * TRAIN_SHAPE[1])
    want = s.pattern(rgb, B, "twopass", first=np.where(s.first_pass(rgb, B, "twopass", ahead=False), d, 0.0))
    assert not s._guide_ahead.pending and "guide wait" not in s.timings  # ahead=False starts nothing
    first = s.first_pass(rgb, B, "twopass")
    assert s._guide_ahead.pending
    mask = s.pattern(rgb, B, "twopass", first=np.where(first, d, 0.0))
    np.testing.assert_array_equal(mask, want)
    assert not s._guide_ahead.pending and s.timings["guide wait"] >= 0.0  # taken: it served this pass
    # the same untrained-guide translator gives another map without a guide: the guide is in the map
    rule = s.pattern(rgb, B, "twopass_rule", first=np.where(first, d, 0.0))
    assert int(rule.sum()) == B and not np.array_equal(rule, want)


def test_a_guide_started_for_one_frame_is_not_used_for_another_or_a_refilled_buffer(tmp_path):
    s = _guided_sampler(tmp_path)
    a, d = _frame(TRAIN_SHAPE, seed=1)
    b, _ = _frame(TRAIN_SHAPE, seed=2)
    B = TRAIN_B
    first = s.first_pass(a, B, "twopass", ahead=False)
    measured = np.where(first, d, 0.0)
    want_b = s.pattern(b, B, "twopass", first=measured)
    s.first_pass(a, B, "twopass")  # the guide of frame a ...
    np.testing.assert_array_equal(s.pattern(b, B, "twopass", first=measured), want_b)  # ... not taken for b
    assert "guide wait" not in s.timings and not s._guide_ahead.pending
    buf = a.copy()
    s.first_pass(buf, B, "twopass")
    buf[:] = b  # a camera refilled its buffer before the second pass
    np.testing.assert_array_equal(s.pattern(buf, B, "twopass", first=measured), want_b)
    s.first_pass(a, B, "twopass")
    assert int(s.pattern(a, B, "twopass_rule", first=measured).sum()) == B  # another kind drops it too
    assert not s._guide_ahead.pending


def test_first_pass_starts_nothing_without_a_guide_or_a_frame(tmp_path):
    s = _scaled_samplers(tmp_path)  # an rgbd2q without a guide
    rgb, _ = _frame(TRAIN_SHAPE)
    s.first_pass(rgb, TRAIN_B, "twopass")
    assert not s._translator("twopass").guided and not s._guide_ahead.pending
    g = _guided_sampler(tmp_path)
    g.first_pass(TRAIN_SHAPE, TRAIN_B, "twopass")  # a shape: no frame to guide
    g.first_pass(rgb, TRAIN_B, "twopass_rule")  # the rule has no translator
    assert not g._guide_ahead.pending
    with pytest.raises(Exception, match="uint8"):
        g.first_pass(rgb.astype(np.float32), TRAIN_B, "twopass")  # a frame is checked as pattern() checks it


def test_predict_map_with_the_guide_computed_ahead_is_the_same_bit_for_bit(tmp_path):
    import torch

    s = _guided_sampler(tmp_path)
    tr = s._translator("twopass")
    rgb, d = _frame(TRAIN_SHAPE)
    sp = np.where(first_pass(TRAIN_SHAPE, TRAIN_B, SHARE), d, 0.0)
    g = tr.guide_map(rgb)
    m = int(tr.model.pad_multiple)
    assert tuple(g.shape) == (1, 1, -(-60 // m) * m, -(-80 // m) * m)  # the frame padded as predict_map pads it
    g2 = _guided_sampler(tmp_path)._translator("twopass").guide_map(rgb[:58, :78])
    assert tuple(g2.shape) == (1, 1, -(-58 // m) * m, -(-78 // m) * m) and m > 1
    np.testing.assert_array_equal(tr.predict_map(rgb, sp, guide=g), tr.predict_map(rgb, sp))
    with pytest.raises(ConfigError, match="guide map of shape") as e:
        tr.predict_map(rgb, sp, guide=torch.zeros(1, 1, 8, 8))
    assert "\n" not in str(e.value)


def test_a_model_that_kept_the_rule_maps_twopass_with_it_and_never_loads_the_translator(tmp_path):
    """kind_sampling.twopass.map = "rule" (a run whose validation frames did not show the learned map
    beating the rule's): the twopass pattern is twopass_rule's at the same sampling, and the
    translator, here one whose map differs from the rule's, is not even read."""
    import torch

    from qguide import Sampler
    from qguide.core.checkpoint import save_checkpoint
    from qguide.rgb2q.translators import create_translator

    model = create_translator("rgbd2q", size="tiny")
    with torch.no_grad():  # a correction that is not 0: the learned map differs from the rule's
        model.body.head.bias.fill_(0.4)
        model.body.head.weight.normal_(0.0, 0.5, generator=torch.Generator().manual_seed(0))
    ckpt = save_checkpoint(tmp_path / "rgbd2q.safetensors", model, "rgbd2q", model.init_kwargs,
                           extra={"q_power": 0.25, "q_scale": 1.0})
    plain = Sampler.from_checkpoints(predictor="linear", sampling={"sigma": 2.0, "smoothing": 1.0,
                                                                   "grid_fraction": 0.05})
    chosen = {"sigma": 2.0, "smoothing": 1.0, "grid_fraction": 0.3}
    learned = Sampler(dataclasses.replace(plain.spec, translators={"rgbd2q": ckpt},
                                          kind_sampling={"twopass": chosen, "twopass_rule": chosen}), device="cpu")
    missing = tmp_path / "nothing-here.safetensors"  # the rule's model: its translator is never opened
    rule = Sampler(dataclasses.replace(plain.spec, translators={"rgbd2q": missing},
                                       kind_sampling={"twopass": {**chosen, "map": "rule"}, "twopass_rule": chosen}),
                   device="cpu")
    assert rule.map_kind("twopass").name == "twopass_rule" and learned.map_kind("twopass").name == "twopass"
    assert rule.sampling_for((60, 80), 96, "twopass") == learned.sampling_for((60, 80), 96, "twopass")
    d = _scene()
    rgb = np.random.default_rng(1).integers(0, 256, d.shape + (3,), dtype=np.uint8)
    first = rule.first_pass(rgb, 96, "twopass")
    np.testing.assert_array_equal(first, first_pass(d.shape, 96, 0.3))
    measured = np.where(first, d, 0.0)
    mask = rule.pattern(rgb, 96, "twopass", first=measured)
    assert mask.sum() == 96 and not (first & ~mask).any()
    np.testing.assert_array_equal(mask, rule.pattern(rgb, 96, "twopass_rule", first=measured))
    assert not (learned.pattern(rgb, 96, "twopass", first=measured) == mask).all()  # the learned map places others


def test_kind_sampling_map_must_be_learned_or_rule():
    from qguide.sensor.spec import check_kind_sampling

    assert check_kind_sampling({"twopass": {"sigma": 2.0, "map": "learned"}}) == {"twopass": {"sigma": 2.0,
                                                                                           "smoothing": 0.0}}
    assert check_kind_sampling({"twopass": {"sigma": 2.0, "map": "rule"}})["twopass"]["map"] == "rule"
    with pytest.raises(ConfigError, match="kind_sampling.twopass.map must be one of learned, rule, got 'both'"):
        check_kind_sampling({"twopass": {"sigma": 2.0, "map": "both"}})
