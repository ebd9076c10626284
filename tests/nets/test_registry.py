"""The one model registry: a network added in one file is built, trained, checkpointed and reloaded by name."""

from __future__ import annotations

import importlib
import json
import sys
import textwrap

import numpy as np
import pytest
import torch

from qguide.data.frame import Frame
from qguide.core.errors import ConfigError, ConfigTypeError, QGuideError
from qguide.nets import registry
from qguide.nets.registry import (
    available_networks,
    check_model_kwargs,
    create_model,
    model_kwargs,
    model_spec,
    register_model,
)

torch.set_num_threads(1)
DT = 100.0

#: a whole new depth network in one file: its keywords declared with setting(), registered by name
NEW_NETWORK = '''
from dataclasses import dataclass

import torch
from torch import nn

from qguide.core.settings import setting
from qguide.nets.registry import register_model


@dataclass(frozen=True)
class TwoConvParams:
    width: int = setting(8, "hidden channels", ge=1, le=64)
    depth_scale: float = setting(10.0, "metres that map to 1.0", gt=0)


@register_model("twoconv", task="depth", params=TwoConvParams, sizes={"tiny": {"width": 3}, "cpu": {"width": 8}})
class TwoConv(nn.Module):
    """Two 3x3 convolutions on (RGB, sparse, validity), a residual on the sparse input."""

    pad_multiple = 1

    def __init__(self, width: int = 8, depth_scale: float = 10.0):
        super().__init__()
        self.depth_scale = float(depth_scale)
        self.net = nn.Sequential(nn.Conv2d(5, width, 3, padding=1), nn.ReLU(), nn.Conv2d(width, 1, 3, padding=1))

    def forward(self, rgb, sparse, prior=None):
        valid = (sparse > 0).float()
        x = torch.cat([rgb / 255.0 - 0.5, sparse / self.depth_scale, valid], 1)
        return {"depth": (self.net(x) + 0.5) * self.depth_scale}
'''


@pytest.fixture
def new_network(tmp_path, monkeypatch):
    """The module of :data:`NEW_NETWORK` written to ``tmp_path`` and imported; the registry restored after."""
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    (tmp_path / "mods").mkdir()
    (tmp_path / "mods" / "twoconv_net.py").write_text(textwrap.dedent(NEW_NETWORK))
    monkeypatch.syspath_prepend(str(tmp_path / "mods"))
    monkeypatch.delitem(sys.modules, "twoconv_net", raising=False)
    return importlib.import_module("twoconv_net")


def _frames(n=3, h=24, w=32):
    out = []
    for i in range(n):
        yy, xx = np.mgrid[:h, :w].astype(np.float32)
        d = 3.0 + 0.1 * yy + 0.05 * (1 + i) * xx
        rgb = np.stack([np.clip(d * 20, 0, 255), 6 * yy, 5 * xx], -1).astype(np.uint8)
        out.append(Frame(rgb, d.astype(np.float32), f"f{i}"))
    return out


def test_a_network_in_one_file_is_built_trained_checkpointed_and_reloaded_by_name(new_network, tmp_path):
    from qguide.core.checkpoint import load_checkpoint
    from qguide.predictors import available_predictors, create_predictor, is_learned
    from qguide.training import TrainConfig, train_recon

    assert "twoconv" in available_networks("depth") and "twoconv" in available_predictors() and is_learned("twoconv")
    m = create_model("twoconv", "tiny")
    assert isinstance(m, new_network.TwoConv) and m.net[0].out_channels == 3 and m.init_kwargs == {"width": 3}
    frames = _frames()
    cfg = TrainConfig(epochs=2, batch_size=2, progress=False, seed=1)
    best = train_recon("twoconv", {"size": "tiny"}, frames[:2], frames[2:], "random", 60, "rmse", DT, cfg,
                       tmp_path / "run")
    meta = json.loads(best.with_name(best.name + ".json").read_text())
    assert meta["model_name"] == "twoconv" and meta["model_kwargs"] == {"width": 3}
    assert len((tmp_path / "run" / "log.csv").read_text().splitlines()) == 3  # header + 2 epochs
    model, _ = load_checkpoint(best)
    assert isinstance(model, new_network.TwoConv) and model.net[0].out_channels == 3
    from safetensors.torch import load_file

    stored = load_file(str(best))
    assert all(torch.equal(stored[k], v) for k, v in model.state_dict().items())
    pred = create_predictor("twoconv", checkpoint=best, device="cpu")
    assert pred.trained and pred.name == "twoconv"
    sparse = np.zeros(frames[0].shape, np.float32)
    sparse[::4, ::4] = frames[0].depth[::4, ::4]
    out = pred.predict(frames[0].rgb, sparse)
    with torch.no_grad():
        ref = model(torch.from_numpy(frames[0].rgb).permute(2, 0, 1)[None].float(),
                    torch.from_numpy(sparse)[None, None])["depth"][0, 0].clamp_min(0).numpy()
    assert out.shape == (1, *frames[0].shape) and np.allclose(out[0], ref, atol=1e-5)
    # the declarations document the new network and check its overrides and sidecars like the built-ins'
    rows = {r["name"]: r for r in registry.describe_model("twoconv")}
    assert rows["width"]["default"] == 8 and rows["width"]["range"] == "[1, 64]" and rows["width"]["doc"] == "hidden channels"
    with pytest.raises(ConfigError, match="^model twoconv: width must be <= 64, got 100$"):
        create_model("twoconv", "tiny", width=100)


def test_a_new_translator_in_one_file_is_a_view_of_the_same_registry(monkeypatch):
    from dataclasses import dataclass

    from torch import nn

    from qguide.core.settings import setting
    from qguide.rgb2q import available_translators, create_translator, translator_spec

    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))

    @dataclass(frozen=True)
    class P:
        width: int = setting(2, "hidden channels", ge=1, le=8)

    @register_model("oneconv", task="rgb2q", params=P, sizes={"tiny": {"width": 3}})
    class OneConv(nn.Module):
        def __init__(self, width: int = 2):
            super().__init__()
            self.net = nn.Sequential(nn.Conv2d(3, width, 3, padding=1), nn.Conv2d(width, 1, 1), nn.Tanh())

        def forward(self, rgb):
            return self.net(rgb / 127.5 - 1)

    assert "oneconv" in available_translators() and "oneconv" not in available_networks("depth")
    assert not translator_spec("oneconv").adversarial and translator_spec("oneconv").discriminator is None
    g = create_translator("oneconv", "tiny")
    assert g.pad_multiple == 1 and g.init_kwargs == {"width": 3}
    with pytest.raises(ConfigError, match="^model oneconv: width must be <= 8, got 9$"):
        create_translator("oneconv", "tiny", width=9)


@pytest.mark.parametrize("call,needle", [
    (lambda: create_model("fusionet"), "unknown model 'fusionet'; known: .*unet.* \\(did you mean 'fusionnet'\\?\\)"),
    (lambda: model_spec("unet", task="rgb2q", what="RGB2Q translator"), "unknown RGB2Q translator 'unet'"),
    (lambda: model_kwargs("unet", "huge"), "unknown size 'huge' for model 'unet'; known: tiny, cpu, paper"),
    (lambda: create_model("penet", "tiny", levels=0), "^model penet: levels must be >= 1, got 0$"),
    (lambda: create_model("fusionnet", "tiny", dropout=1.0), "^model fusionnet: dropout must be < 1, got 1.0$"),
    (lambda: check_model_kwargs("unet", {"correction_bound": 50}), "^model unet: correction_bound must be <= 20"),
    (lambda: check_model_kwargs("unet", {"widht": 4}), "^model unet: unknown argument.s. widht; accepted: .*width"),
])
def test_unknown_names_and_out_of_range_parameters_are_one_line_errors(call, needle):
    with pytest.raises(ConfigError, match=needle) as e:
        call()
    assert "\n" not in str(e.value)


def test_unknown_predictor_and_translator_names():
    from qguide.predictors import create_predictor
    from qguide.rgb2q import create_translator

    with pytest.raises(ConfigError, match="unknown predictor 'unett'; known: fusionnet, linear, .* \\(did you mean 'unet'"):
        create_predictor("unett")
    with pytest.raises(ConfigError, match="^unknown RGB2Q translator 'regresion'; known: pix2pixhd, regression"):
        create_translator("regresion")


def test_wrong_types_are_type_errors_naming_the_parameter():
    with pytest.raises(ConfigTypeError, match="^model unet: width must be an integer, got 2.5$"):
        create_model("unet", "tiny", width=2.5)
    with pytest.raises(ConfigTypeError, match="^model penet: refine must be true/false"):
        create_model("penet", "tiny", refine=1)
    with pytest.raises(ConfigTypeError, match="model name must be a string"):
        create_model(3)
    assert check_model_kwargs("unet", {"depth_scale": 80})["depth_scale"] == 80.0  # a JSON int is a real


def test_registration_refuses_a_default_that_disagrees_with_its_declaration(monkeypatch):
    from dataclasses import dataclass

    from qguide.core.settings import setting

    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))

    @dataclass(frozen=True)
    class P:
        width: int = setting(4, "hidden channels", ge=1)

    with pytest.raises(ConfigError, match="constructor default width=8 differs from its declaration in P"):
        register_model("drift", task="depth", params=P)(lambda width=8: None)
    with pytest.raises(ConfigError, match="constructor keyword 'levels' is not declared in P"):
        register_model("drift", task="depth", params=P)(lambda width=4, levels=2: None)
    with pytest.raises(ConfigError, match="task must be one of depth, rgb2q, discriminator"):
        register_model("drift", task="segmentation")
    with pytest.raises(ConfigError, match="only an rgb2q translator trains against a discriminator"):
        register_model("drift", task="depth", adversarial=True)
    assert "drift" not in available_networks()


def test_the_builtins_are_listed_without_importing_their_modules_and_match_their_registrations():
    import subprocess

    code = ("import sys; from qguide.nets import available_networks, DEPTH_MODELS; "
            "from qguide.predictors import available_predictors, is_learned; "
            "assert available_networks('depth') == ['fusionnet', 'penet', 'unet'] == list(DEPTH_MODELS); "
            "assert is_learned('penet') and not is_learned('linear') and 'unet' in available_predictors(); "
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
    for name in available_networks():  # what the source scan says is what registering says
        spec = model_spec(name)
        assert (spec.name, spec.task) == (name, registry._index()[name][1])
        for kw in spec.size_table().values():
            check_model_kwargs(name, kw)


def test_checkpoints_record_name_and_kwargs_and_refuse_unknown_names(tmp_path):
    from qguide.core.checkpoint import load_checkpoint, save_checkpoint

    m = create_model("unet", "tiny", width=5)
    path = save_checkpoint(tmp_path / "u.safetensors", m, m.model_name, m.init_kwargs)
    side = json.loads((tmp_path / "u.safetensors.json").read_text())
    assert side["model_name"] == "unet" and side["model_kwargs"] == {"width": 5, "levels": 2, "prior": "linear"}
    again, _ = load_checkpoint(path)
    assert all(torch.equal(a, b) for a, b in zip(m.state_dict().values(), again.state_dict().values()))
    side["model_name"] = "unet2"
    (tmp_path / "u.safetensors.json").write_text(json.dumps(side))
    with pytest.raises(QGuideError, match="unknown model 'unet2' in the checkpoint sidecar"):
        load_checkpoint(path)


def test_the_shipped_checkpoints_rebuild_through_the_registry_with_their_exact_weights():
    from pathlib import Path

    from safetensors.torch import load_file

    from qguide.core.checkpoint import load_checkpoint, read_checkpoint_meta
    from qguide.rgb2q import load_rgb2q

    files = sorted((Path(registry.__file__).parents[1] / "sensor" / "models").glob("*/*.safetensors"))
    assert len(files) >= 7
    for path in files:
        meta = read_checkpoint_meta(path)
        name = meta["model_name"]
        assert check_model_kwargs(name, meta["model_kwargs"]) is not None  # every stored keyword is declared
        if model_spec(name).task == "rgb2q":
            model = load_rgb2q(path, device="cpu").model
        else:
            model, _ = load_checkpoint(path)
        assert isinstance(model, model_spec(name).builder), path
        stored = load_file(str(path))
        state = model.state_dict()
        assert set(stored) == set(state) and all(torch.equal(stored[k], state[k]) for k in stored), path
