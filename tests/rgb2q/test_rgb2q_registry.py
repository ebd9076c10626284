"""RGB2Q translators behind a registry: built-ins, errors, and a new translator trained end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from qguide.data.frame import Frame
from qguide.data.synthetic import synthesize_frame
from qguide.core.errors import ConfigError, QGuideError
from qguide.nets import registry
from qguide.rgb2q import (
    TRANSLATORS,
    available_translators,
    create_translator,
    load_rgb2q,
    register_translator,
    translator_spec,
)
from qguide.training import RGB2QConfig, train_rgb2q

torch.set_num_threads(1)
DT = 100.0


def _qmap(f: Frame) -> np.ndarray:
    gy, gx = np.gradient(np.nan_to_num(f.depth, nan=0.0).astype(np.float64))
    return ((np.abs(gx) + np.abs(gy)) ** 2 + 0.01).astype(np.float32)


def _data():
    frames = [synthesize_frame(48, 32, seed=i) for i in range(3)]
    qm = {f.name: _qmap(f) for f in frames}
    return frames[:2], frames[2:], qm.__getitem__


def _cfg(**kw) -> RGB2QConfig:
    return RGB2QConfig(**{"epochs": 1, "batch_size": 2, "progress": False, "seed": 1, "device": "cpu", **kw})


def test_builtin_translators_and_their_flags():
    assert {"pix2pixhd", "regression"} <= set(available_translators()) == set(TRANSLATORS)
    assert "unet" not in TRANSLATORS and TRANSLATORS["regression"].name == "regression"
    assert translator_spec("pix2pixhd").adversarial and translator_spec("pix2pixhd").discriminator is not None
    assert not translator_spec("Regression").adversarial and translator_spec("regression").discriminator is None
    for name in ("pix2pixhd", "regression"):
        g = create_translator(name, size="tiny")
        assert g.model_name == name and g.pad_multiple > 1
        rebuilt = create_translator(name, size=None, **g.init_kwargs)  # what a checkpoint holds is enough
        assert [p.shape for p in rebuilt.parameters()] == [p.shape for p in g.parameters()]
        out = g(torch.full((1, 3, 16, 32), 128.0))
        assert out.shape == (1, 1, 16, 32) and out.abs().max() <= 1


def test_registry_errors_name_the_problem():
    with pytest.raises(ConfigError, match="unknown RGB2Q translator 'nope'; known: .*pix2pixhd"):
        create_translator("nope")
    with pytest.raises(ConfigError, match="unknown size 'huge' for translator 'regression'"):
        create_translator("regression", size="huge")
    with pytest.raises(ConfigError, match="model regression: unknown argument.s. depth"):
        create_translator("regression", size="tiny", depth=3)
    with pytest.raises(ConfigError, match="model regression: levels must be <= 6, got 9"):
        create_translator("regression", size="tiny", levels=9)
    with pytest.raises(ConfigError, match="needs adversarial=True"):
        register_translator("bad", adversarial=False, discriminator=lambda **kw: None)
    with pytest.raises(ConfigError, match="unknown RGB2Q translator 'unet'"):
        train_rgb2q("unet", {}, *_data(), _cfg(), "unused")


def test_regression_translator_trains_without_a_discriminator_and_reloads(tmp_path):
    train, val, qmaps = _data()
    best = train_rgb2q("regression", {"size": "tiny"}, train, val, qmaps, _cfg(epochs=2), tmp_path, depth_threshold=DT)
    meta = json.loads(best.with_name("best.safetensors.json").read_text())
    assert meta["model_name"] == "regression" and meta["extra"]["adversarial"] is False
    assert meta["extra"]["fingerprint"]["l1_weight"] == 1.0 and meta["extra"]["discriminator_kwargs"] is None
    assert not any("discriminator" in k for k in load_file(str(tmp_path / "last.train.safetensors")))
    q = load_rgb2q(best, device="cpu").predict_q(train[0].rgb)
    assert q.shape == train[0].shape and np.isfinite(q).all() and (q >= 0).all()


class _TinyTranslator(nn.Module):
    """One 3x3 convolution and a tanh: the smallest translator."""

    def __init__(self, width: int = 2):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(3, width, 3, padding=1), nn.ReLU(), nn.Conv2d(width, 1, 1), nn.Tanh())

    def forward(self, rgb):
        return self.net(rgb / 127.5 - 1.0)


@pytest.mark.parametrize("adversarial", [False, True])
def test_a_new_translator_trains_through_train_rgb2q_and_reloads(tmp_path, monkeypatch, adversarial):
    monkeypatch.setattr("qguide.nets.registry._REGISTRY", dict(registry._REGISTRY))  # undone after the test
    register_translator("tiny_conv", adversarial=adversarial, presets={"tiny": {"width": 3}})(_TinyTranslator)
    assert "tiny_conv" in available_translators()
    train, val, qmaps = _data()
    best = train_rgb2q("tiny_conv", {"size": "tiny"}, train, val, qmaps, _cfg(), tmp_path, depth_threshold=DT)
    meta = json.loads(best.with_name("best.safetensors.json").read_text())
    assert meta["model_name"] == "tiny_conv" and meta["model_kwargs"] == {"width": 3}
    assert meta["extra"]["adversarial"] is adversarial
    assert len((tmp_path / "log.csv").read_text().splitlines()) == 2
    state = load_file(str(tmp_path / "last.train.safetensors"))
    assert any("discriminator" in k for k in state) is adversarial
    model = load_rgb2q(best, device="cpu")
    assert isinstance(model.model, _TinyTranslator) and model.model.net[0].out_channels == 3
    q = model.predict_q(train[0].rgb)
    assert q.shape == train[0].shape and (q >= 0).all()


def test_load_rgb2q_refuses_other_checkpoints(tmp_path):
    from qguide.core.checkpoint import save_checkpoint
    from qguide.nets import create_model

    m = create_model("unet", size="tiny")
    save_checkpoint(tmp_path / "u.safetensors", m, "unet", m.init_kwargs, extra={"q_scale": 1.0, "q_power": 0.25})
    with pytest.raises(QGuideError, match="not an RGB2Q checkpoint"):
        load_rgb2q(tmp_path / "u.safetensors", device="cpu")
    g = create_translator("regression", size="tiny")
    save_checkpoint(tmp_path / "r.safetensors", g, "regression", g.init_kwargs, extra={"q_scale": 1.0, "q_power": 0.25})
    assert load_rgb2q(tmp_path / "r.safetensors", device="cpu").scale == 1.0
    w = create_translator("regression", size="cpu")  # weights of another width than the sidecar says
    save_checkpoint(tmp_path / "w.safetensors", w, "regression", g.init_kwargs, extra={"q_scale": 1.0, "q_power": 0.25})
    with pytest.raises(QGuideError, match="weights do not match"):
        load_rgb2q(tmp_path / "w.safetensors", device="cpu")


def _members(tmp_path, n=2):
    """Regression translators with random weights and different target scalings."""
    from qguide.core.checkpoint import save_checkpoint

    paths = []
    for k in range(n):
        torch.manual_seed(k)
        g = create_translator("regression", size="tiny")
        with torch.no_grad():
            for p in g.parameters():
                p.add_(0.05 * torch.randn(p.shape))
        paths.append(save_checkpoint(tmp_path / f"m{k}.safetensors", g, "regression", g.init_kwargs,
                                     extra={"q_scale": 1.0 + k, "q_power": 0.25 + 0.25 * k}))
    return paths


def test_ensemble_is_the_mean_of_its_members(tmp_path):
    """rgb2q.ensemble: one checkpoint whose Q-hat equals the mean of its members' Q-hat, each with its own scaling."""
    from qguide.rgb2q import ENSEMBLE_NAME, EnsembleTranslator, save_ensemble

    paths = _members(tmp_path, 3)
    ens = save_ensemble(paths, tmp_path / "ens.safetensors")
    meta = json.loads((tmp_path / "ens.safetensors.json").read_text())
    assert meta["model_name"] == ENSEMBLE_NAME and meta["extra"]["ensemble"] == 3
    assert [m["q_power"] for m in meta["model_kwargs"]["members"]] == [0.25, 0.5, 0.75]
    model = load_rgb2q(ens, device="cpu")
    assert isinstance(model.model, EnsembleTranslator) and model.power == 0.25 and model.scale == 1.0
    rgb = (np.random.default_rng(0).random((2, 37, 50, 3)) * 255).astype(np.uint8)  # not a multiple of 16
    mean = np.mean([load_rgb2q(p, device="cpu").predict_q(rgb) for p in paths], axis=0)
    got = model.predict_q(rgb)
    assert got.shape == (2, 37, 50) and np.allclose(got, mean, rtol=1e-4, atol=1e-6 * mean.max())
    one = save_ensemble(paths[:1], tmp_path / "one.safetensors")  # one member: that member exactly
    assert np.allclose(load_rgb2q(one, device="cpu").predict_q(rgb), load_rgb2q(paths[0], device="cpu").predict_q(rgb),
                       rtol=1e-5, atol=1e-7)
    with pytest.raises(QGuideError, match="is an ensemble already"):
        save_ensemble([ens], tmp_path / "nested.safetensors")
    meta["model_kwargs"]["members"][1]["model_name"] = "nope"
    (tmp_path / "ens.safetensors.json").write_text(json.dumps(meta))
    with pytest.raises(QGuideError, match="cannot rebuild member 1 .*unknown translator 'nope'"):
        load_rgb2q(ens, device="cpu")


def _with_norm_statistics(net, seed: int):
    """Random running statistics and affine parameters in every BatchNorm2d: a trained net's, not the identity."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.copy_(0.3 * torch.randn(m.running_mean.shape, generator=g))
                m.running_var.copy_(0.5 + torch.rand(m.running_var.shape, generator=g))
                m.weight.copy_(0.5 + torch.rand(m.weight.shape, generator=g))
                m.bias.copy_(0.1 * torch.randn(m.bias.shape, generator=g))
    return net


def test_a_translator_runs_folded_and_channels_last_and_keeps_the_checkpoint_network(tmp_path):
    """RGB2QPredictor: its forward passes run a copy with batch norms folded into the convolutions, in
    channels-last; the maps are the checkpoint network's up to rounding, ``model`` keeps the checkpoint's
    architecture (ensembles and exports are made of it), and a replaced ``model`` is what runs next."""
    import copy

    from qguide.core.checkpoint import save_checkpoint
    from qguide.nets.common import pad_to_multiple
    from qguide.rgb2q.model import target_to_q

    torch.manual_seed(0)
    g = _with_norm_statistics(create_translator("regression", size="tiny"), 1).eval()
    path = save_checkpoint(tmp_path / "t.safetensors", g, "regression", g.init_kwargs,
                           extra={"q_scale": 2.0, "q_power": 0.25})
    pred = load_rgb2q(path, device="cpu")
    assert any(isinstance(m, nn.BatchNorm2d) for m in pred.model.modules())
    assert not any(isinstance(m, nn.BatchNorm2d) for m in pred.net.modules())
    assert set(pred.model.state_dict()) == set(g.state_dict())
    convs = [p for p in pred.net.parameters() if p.dim() == 4]
    assert convs and all(p.is_contiguous(memory_format=torch.channels_last) for p in convs)
    rgb = (np.random.default_rng(0).random((2, 37, 50, 3)) * 255).astype(np.uint8)  # not a multiple of 16
    x = pad_to_multiple(torch.from_numpy(rgb).permute(0, 3, 1, 2).float().contiguous(), g.pad_multiple, "reflect")

    def plain(net):
        with torch.inference_mode():
            return target_to_q(copy.deepcopy(net).eval()(x)[:, 0, :37, :50], 0.25, 2.0).numpy()

    ref = plain(g)
    got = pred.predict_q(rgb)
    assert got.shape == ref.shape and np.allclose(got, ref, rtol=1e-4, atol=1e-6 * ref.max())
    assert not np.allclose(got, plain(_with_norm_statistics(copy.deepcopy(g), 5)), rtol=1e-3)  # the norms matter
    other = _with_norm_statistics(create_translator("regression", size="tiny"), 2).eval()
    pred.model = other
    ref2 = plain(other)
    assert np.allclose(pred.predict_q(rgb), ref2, rtol=1e-4, atol=1e-6 * ref2.max())
