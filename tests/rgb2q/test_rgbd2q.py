"""The learned two-pass translator rgbd2q and the twopass kind (issue 27)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from qguide.core.errors import ConfigError
from qguide.data.frame import Frame
from qguide.patterns.kinds import PatternInputs, build_pattern, get_kind
from qguide.patterns.twopass import depth_edge_importance, first_pass
from qguide.pipeline.sampling_stages import first_pass_map
from qguide.qmaps import sparse_from_mask
from qguide.rgb2q import load_rgb2q
from qguide.rgb2q.rgbd2q import RGBD2QPredictor, load_rgbd2q, rgbd2q_inputs, untrained_rgbd2q


def _frame(k: int, shape=(48, 64)) -> Frame:
    rng = np.random.default_rng(k)
    h, w = shape
    d = np.full(shape, 2.0 + k)
    d[:, w // 2 + k:] = 5.0 + k  # a depth step
    d[h // 3:h // 2, : w // 4] = 1.0
    d[:3, :5] = 0.0  # no return there
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return Frame(rgb, d.astype(np.float32), f"f{k}")


def test_untrained_rgbd2q_gives_exactly_the_rules_map():
    pred = untrained_rgbd2q()
    for k in range(3):
        f = _frame(k)
        for budget, share in ((61, 0.5), (61, 0.3), (40, 0.7)):
            sp = sparse_from_mask(f.depth, first_pass(f.shape, budget, share), 100.0)
            assert np.array_equal(pred.predict_map(f.rgb, sp), depth_edge_importance(sp, blur=0.0))
    # no return at all: the rule's uniform map, still exactly
    f = _frame(0)
    assert np.array_equal(pred.predict_map(f.rgb, np.zeros(f.shape)), np.ones(f.shape))


@pytest.mark.parametrize("sigma,blur,share", [(2.0, 0.0, 0.5), (1.0, 1.0, 0.3), (3.0, 2.0, 0.7)])
def test_untrained_twopass_places_exactly_twopass_rules_pattern(sigma, blur, share):
    pred, budget = untrained_rgbd2q(), 61
    params = {"sigma": sigma, "smoothing": blur, "grid_fraction": share}
    for k in range(3):
        f = _frame(k)
        q_learned = first_pass_map("twopass", f, budget, share, 100.0, pred)
        q_rule = first_pass_map("twopass_rule", f, budget, share, 100.0)
        m = build_pattern("twopass", PatternInputs(f.shape, qmap=q_learned), budget, params)
        assert np.array_equal(m, build_pattern("twopass_rule", PatternInputs(f.shape, qmap=q_rule), budget, params))
        assert m.sum() == budget and not (first_pass(f.shape, budget, share) & ~m).any()


def _trained(tmp_path, epochs=2):
    from qguide.training import train_rgb2q
    from qguide.training.data import FirstPass
    from qguide.training.recipes import RGB2QConfig

    frames = [_frame(k) for k in range(4)]
    rng = np.random.default_rng(7)
    qs = {f.name: rng.random(f.shape).astype(np.float32) * (1 + (f.depth > 3)) for f in frames}
    cfg = RGB2QConfig(epochs=epochs, batch_size=2, patience=5, lr=1e-2, adversarial=False, device="cpu",
                      progress=False)
    first = FirstPass(61, (0.3, 0.5, 0.7), 100.0)
    best = train_rgb2q("rgbd2q", {"size": "tiny"}, frames[:3], frames[3:], qs.__getitem__, cfg, tmp_path / "t",
                       depth_threshold=100.0, first=first)
    return best, frames


def test_trained_rgbd2q_round_trips_its_checkpoint_without_pickles(tmp_path):
    best, frames = _trained(tmp_path)
    assert best.suffix == ".safetensors"
    meta = json.loads(best.with_name(best.name + ".json").read_text())
    assert meta["model_name"] == "rgbd2q" and meta["extra"]["first_pass"]["shares"] == [0.3, 0.5, 0.7]
    a, b = load_rgbd2q(best, device="cpu"), load_rgb2q(best, device="cpu")
    assert isinstance(b, RGBD2QPredictor)
    f = frames[0]
    sp = sparse_from_mask(f.depth, first_pass(f.shape, 61, 0.5), 100.0)
    qa = a.predict_map(f.rgb, sp)
    assert np.array_equal(qa, b.predict_map(f.rgb, sp))
    assert np.isfinite(qa).all() and (qa >= 0).all()
    assert not np.array_equal(qa, depth_edge_importance(sp, 0.0))  # training moved it off the rule
    with pytest.raises(ConfigError, match="needs a first pass"):
        a.predict_q(f.rgb)
    # a resumed (finished) run gives the same checkpoint back
    best2, _ = _trained(tmp_path)
    assert best2.read_bytes() == best.read_bytes()


def test_translators_and_first_passes_must_match(tmp_path):
    from qguide.training import train_rgb2q
    from qguide.training.data import FirstPass
    from qguide.training.recipes import RGB2QConfig

    frames = [_frame(k) for k in range(2)]
    q = {f.name: np.ones(f.shape, np.float32) for f in frames}.__getitem__
    cfg = RGB2QConfig(epochs=1, batch_size=1, device="cpu", progress=False, adversarial=False)
    with pytest.raises(ConfigError, match="sees a first pass"):
        train_rgb2q("rgbd2q", {"size": "tiny"}, frames[:1], frames[1:], q, cfg, tmp_path / "a")
    with pytest.raises(ConfigError, match="sees RGB only"):
        train_rgb2q("regression", {"size": "tiny"}, frames[:1], frames[1:], q, cfg, tmp_path / "b",
                    first=FirstPass(61, (0.5,), 100.0))
    reg = tmp_path / "r"
    load = train_rgb2q("regression", {"size": "tiny"}, frames[:1], frames[1:], q, cfg, reg)
    with pytest.raises(ConfigError, match="not a two-pass translator"):
        load_rgbd2q(load, device="cpu")


def test_inputs_do_not_depend_on_the_rooms_scale():
    f = _frame(1)
    sp = sparse_from_mask(f.depth, first_pass(f.shape, 61, 0.5), 100.0)
    x1, r1 = rgbd2q_inputs(f.rgb, sp)
    x3, r3 = rgbd2q_inputs(f.rgb, 3.0 * sp)
    assert x1.shape == f.shape + (6,) and x1.dtype == np.float32
    np.testing.assert_allclose(x1, x3, atol=1e-5)
    assert set(np.unique(x1[..., 4])) == {0.0, 1.0} and x1[..., 4].sum() == (sp > 0).sum()
    assert 0 < x1[..., 5].min() and x1[..., 5].max() == 1.0
    # nothing returned: log depth 0, mask 0, the uniform rule
    x0, _ = rgbd2q_inputs(f.rgb, np.zeros(f.shape))
    assert not x0[..., 3:5].any() and (x0[..., 5] == 1).all()


def test_training_items_take_a_drawn_share_measured_on_the_flipped_frame():
    from qguide.training.data import FirstPass, RGB2QDataset, _flip, first_pass_input

    frames = [_frame(k) for k in range(6)]
    first = FirstPass(61, (0.3, 0.5, 0.7), 100.0)
    q = {f.name: np.ones(f.shape, np.float32) for f in frames}.__getitem__
    ds = RGB2QDataset(frames, q, 0.25, 1.0, 0, True, True, first=first)
    shares = set()
    for epoch in range(3):
        ds.epoch = epoch
        for i, f in enumerate(frames):
            x, _t, _q, depth = (a.numpy() for a in ds[i])
            share = first.share(0, epoch, f.name)
            shares.add(share)
            flipped = _flip(0, epoch, f.name)
            rgb = f.rgb[:, ::-1] if flipped else f.rgb
            np.testing.assert_array_equal(depth, f.depth[:, ::-1] if flipped else f.depth)
            np.testing.assert_array_equal(x, first_pass_input(first, rgb, depth, share, 0.25))
            assert x[..., 4].sum() == first_pass(f.shape, 61, share).sum() - (depth[first_pass(f.shape, 61, share)]
                                                                              <= 0).sum()
    assert shares == {0.3, 0.5, 0.7}
    val = RGB2QDataset(frames, q, 0.25, 1.0, 0, False, False, first=first)
    assert np.array_equal(val[0][0].numpy(), val[0][0].numpy())


def test_twopass_is_a_registered_kind_with_its_own_network_and_shares():
    k = get_kind("twopass")
    assert k.two_pass and k.learned_map and k.trains_own and k.translator == "rgbd2q"
    assert k.shares == get_kind("twopass_rule").shares and not k.ours
    with pytest.raises(ConfigError, match="needs the rgbd2q network"):
        k.map_fn(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4)))


def test_registry_refuses_unknown_inputs():
    from qguide.nets.registry import register_model

    with pytest.raises(ConfigError, match="inputs must be"):
        register_model("x_bad", task="rgb2q", inputs=("rgb", "depth"))
    with pytest.raises(ConfigError, match="inputs must be"):
        register_model("x_bad", task="depth", inputs=("rgb", "first"))


def _guided(guide_model=None, gain: float = 1.0):
    """A tiny guided rgbd2q predictor (its guide a tiny ``regression`` translator)."""
    from qguide.rgb2q.translators import create_translator
    from qguide.training.recipes import Q_POWER

    net = create_translator("rgbd2q", size="tiny", guide="regression", guide_size="tiny")
    if guide_model is not None:
        net.load_guide(guide_model, gain)
    return RGBD2QPredictor(net, Q_POWER, 1.0, "cpu")


def test_an_untrained_guided_rgbd2q_is_still_exactly_the_rule():
    """Both heads start at zero: the gate is shut (a = 0), the correction 0, the map the rule's."""
    import torch

    from qguide.rgb2q.translators import create_translator

    torch.manual_seed(3)
    guide = create_translator("regression", size="tiny")
    for p in guide.parameters():  # a guide that says something
        p.data.normal_(0, 0.3)
    pred = _guided(guide)
    f = _frame(2)
    sp = sparse_from_mask(f.depth, first_pass(f.shape, 61, 0.5), 100.0)
    assert np.array_equal(pred.predict_map(f.rgb, sp), depth_edge_importance(sp, blur=0.0))


def test_an_open_gate_gives_the_guides_map_and_the_guide_stays_frozen():
    """With the gate open (a = 1) and no correction, the map is the guide's (in the rule's units:
    ``max r * g ** (1 / power)``); the guide's weights get no gradient and stay in eval mode."""
    import torch

    from qguide.nets.common import pad_to_multiple
    from qguide.rgb2q.translators import create_translator

    torch.manual_seed(4)
    guide = create_translator("regression", size="tiny").eval()  # batch norm: its running statistics
    for p in guide.parameters():
        p.data.normal_(0, 0.3)
    pred = _guided(guide, gain=0.8)
    net = pred.model
    net.body.head.bias.data[:] = torch.tensor([0.0, 5.0])  # z = 0, z_a = 5 -> a = 1
    f = _frame(1)
    sp = sparse_from_mask(f.depth, first_pass(f.shape, 61, 0.5), 100.0)
    x, r = rgbd2q_inputs(f.rgb, sp)
    xt = pad_to_multiple(torch.from_numpy(x).permute(2, 0, 1)[None], int(net.pad_multiple), "reflect")
    g = net.guide_map(xt)[0, 0, :f.shape[0], :f.shape[1]].numpy()
    with torch.no_grad():
        t = guide(xt[:, :3])[0, 0, :f.shape[0], :f.shape[1]].numpy()
    np.testing.assert_allclose(g, np.clip((t + 1) / 2 * 0.8, 0, 1), atol=1e-6)
    want = r.max() * g.astype(np.float64) ** (1.0 / pred.power)
    np.testing.assert_allclose(pred.predict_map(f.rgb, sp), want, rtol=2e-4, atol=1e-9)
    # training mode leaves the guide in eval mode, and a loss reaches only the body
    net.train()
    assert net.training and not net.guide.training
    net(xt).sum().backward()
    assert all(p.grad is None for p in net.guide.parameters())
    assert net.body.head.weight.grad is not None


def test_training_a_guided_rgbd2q_loads_the_guide_and_keeps_it(tmp_path):
    """``FirstPass(guide=checkpoint)``: the trained RGB-only translator's weights ride inside,
    unchanged by training, in the checkpoint (a self-contained network); a guide of another
    architecture, or a guided translator without a guide, is refused in one line."""
    import torch

    from qguide.training import train_rgb2q
    from qguide.training.data import FirstPass
    from qguide.training.recipes import RGB2QConfig

    frames = [_frame(k) for k in range(4)]
    rng = np.random.default_rng(7)
    qs = {f.name: rng.random(f.shape).astype(np.float32) * (1 + (f.depth > 3)) for f in frames}
    cfg = RGB2QConfig(epochs=2, batch_size=2, patience=5, lr=1e-2, adversarial=False, device="cpu", progress=False)
    g_ck = train_rgb2q("regression", {"size": "tiny"}, frames[:3], frames[3:], qs.__getitem__, cfg, tmp_path / "g",
                       depth_threshold=100.0)
    kw = {"size": "tiny", "guide": "regression", "guide_size": "tiny"}
    best = train_rgb2q("rgbd2q", kw, frames[:3], frames[3:], qs.__getitem__, cfg, tmp_path / "t",
                       depth_threshold=100.0, first=FirstPass(61, (0.5,), 100.0, guide=str(g_ck)))
    pred, guide = load_rgbd2q(best, device="cpu"), load_rgb2q(g_ck, device="cpu")
    for k, v in guide.model.state_dict().items():
        assert torch.equal(pred.model.guide.state_dict()[k], v), k
    assert float(pred.model.guide_gain) == pytest.approx(1.0)  # the same training maps: the same scale
    meta = json.loads(best.with_name(best.name + ".json").read_text())
    assert len(meta["extra"]["first_pass"]["guide_sha256"]) == 64
    with pytest.raises(ConfigError, match="built without one"):
        train_rgb2q("rgbd2q", {"size": "tiny"}, frames[:3], frames[3:], qs.__getitem__, cfg, tmp_path / "u",
                    depth_threshold=100.0, first=FirstPass(61, (0.5,), 100.0, guide=str(g_ck)))
    with pytest.raises(ConfigError, match="not the"):
        train_rgb2q("rgbd2q", {**kw, "guide": "pix2pixhd"}, frames[:3], frames[3:], qs.__getitem__, cfg,
                    tmp_path / "v", depth_threshold=100.0, first=FirstPass(61, (0.5,), 100.0, guide=str(g_ck)))
