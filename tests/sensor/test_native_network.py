"""A model's native-resolution completion network (issues 26 and 30): packaged with
``add_native_network``, used by ``Sampler.complete`` exactly on frames of its training size and
density, for every kind, seeing every sample at the frame's own size."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from qguide import Sampler
from qguide.core.checkpoint import save_checkpoint
from qguide.core.errors import ConfigError
from qguide.nets import create_model
from qguide.predictors.interpolation import linear_interpolate
from qguide.sensor.models import NATIVE_FILE, add_native_network, model_dir
from qguide.sensor.spec import native_matches
from qguide.sensor.verify import write_model_hashes

SHAPE, BUDGET = (64, 96), 61  # about 1% of the "camera's" pixels; the indoor model is trained at 160x120


def _native_checkpoint(path, trained: bool = True, name: str = "unet"):
    torch.manual_seed(0)
    kwargs = {"width": 4, "levels": 2, "prior": "linear", "unshuffle": 4} if name == "unet" else {"size": "tiny"}
    net = create_model(name, **kwargs)
    if trained and name == "unet":  # a last layer that moves the interpolation (zero: returns it exactly)
        torch.nn.init.normal_(net.out.weight, std=0.5)
    return save_checkpoint(path, net, name, kwargs, extra={"budget": BUDGET})


@pytest.fixture
def native_model(tmp_path):
    folder = tmp_path / "indoor_native"
    shutil.copytree(model_dir("indoor"), folder)
    add_native_network(folder, _native_checkpoint(tmp_path / "net.safetensors"), SHAPE)
    return folder


def _frame(shape, budget, seed=0):
    rng = np.random.default_rng(seed)
    h, w = shape
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    sparse = np.zeros((h, w), np.float32)
    sparse.flat[rng.choice(h * w, budget, replace=False)] = rng.uniform(0.5, 4.0, budget)
    return rgb, sparse


def test_native_matches_size_and_density():
    nat = {"file": None, "shape": (480, 640), "budget": 3072}
    assert native_matches(nat, (480, 640), 3072, 0.25) and native_matches(nat, (500, 660), 3300, 0.25)
    assert not native_matches(nat, (120, 160), 192, 0.25)  # the training density, not the size
    assert not native_matches(nat, (480, 640), 768, 0.25)  # the size, not the density
    assert not native_matches({}, (480, 640), 3072, 0.25)


def test_complete_uses_the_native_network_where_it_matches(native_model):
    s = Sampler.from_pretrained(native_model, device="cpu")
    assert s.spec.native["shape"] == SHAPE and s.spec.native["budget"] == BUDGET
    rgb, sparse = _frame(SHAPE, BUDGET)
    seen = []
    net = s.native_predictor().model
    hook = net.inc.register_forward_pre_hook(lambda m, args: seen.append(args[0].detach().clone()))
    y = s.complete(rgb, sparse, kind="grid", budget=BUDGET, completion="network")
    hook.remove()
    assert s.last_network == ["native"] and s.last_choice == ["network"]
    # the frame at its own size, folded by 4: every sample reaches the first convolution, none merged
    x = seen[0]
    assert x.shape == (1, 6 * 16, SHAPE[0] // 4, SHAPE[1] // 4)
    assert int(x[0, 4 * 16:5 * 16].sum()) == BUDGET
    assert y.shape == SHAPE and np.isfinite(y).all() and (y >= 0).all()
    assert not np.allclose(y, linear_interpolate(sparse), atol=1e-4)  # the network moved it
    # the default (self-checked) completion checks the native network too
    s.complete(rgb, sparse, budget=BUDGET)
    assert s.last_network == ["native"] and s.last_check[0] is not None
    assert s.check(rgb, sparse, budget=BUDGET) is not None


def test_other_sizes_and_densities_keep_the_kinds_networks(native_model):
    s = Sampler.from_pretrained(native_model, device="cpu")
    rgb, sparse = _frame((120, 160), 192)
    plain = Sampler.from_pretrained("indoor", device="cpu")
    y = s.complete(rgb, sparse, kind="importance", completion="network")
    assert s.last_network == ["importance"]
    np.testing.assert_array_equal(y, plain.complete(rgb, sparse, kind="importance", completion="network"))
    rgb, sparse = _frame(SHAPE, BUDGET // 4)  # the native size at a quarter of the density
    s.complete(rgb, sparse, kind="grid", completion="network")
    assert s.last_network == ["grid"]
    s.complete(rgb, sparse, completion="linear")
    assert s.last_network == [None] and s.last_choice == ["linear"]


def test_an_untrained_native_network_returns_the_interpolation(tmp_path):
    folder = tmp_path / "m"
    shutil.copytree(model_dir("indoor"), folder)
    add_native_network(folder, _native_checkpoint(tmp_path / "zero.safetensors", trained=False), SHAPE)
    s = Sampler.from_pretrained(folder, device="cpu")
    rgb, sparse = _frame(SHAPE, BUDGET, seed=3)
    y = s.complete(rgb, sparse, completion="network")
    np.testing.assert_allclose(y, linear_interpolate(sparse), rtol=1e-5, atol=1e-5)


def test_bad_native_entries_and_checkpoints_are_one_line_errors(tmp_path, native_model):
    with pytest.raises(ConfigError, match="network, the model's predictor is 'unet'"):
        add_native_network(native_model, _native_checkpoint(tmp_path / "f.safetensors", name="fusionnet"), SHAPE)
    with pytest.raises(ConfigError, match="train_shape must be"):
        add_native_network(native_model, _native_checkpoint(tmp_path / "g.safetensors"), (64,))
    doc_path = native_model / "model.json"
    for entry, message in (({"file": "nothing.safetensors", "shape": [64, 96], "budget": 61}, "is missing"),
                           ({"file": NATIVE_FILE, "shape": [64, 96], "budget": 10**6}, "train_budget must be"),
                           ({"file": NATIVE_FILE}, "must be an object with file, shape and budget")):
        doc = json.loads(doc_path.read_text())
        doc["native_network"] = entry
        doc_path.write_text(json.dumps(doc))
        write_model_hashes(native_model)
        with pytest.raises(ConfigError, match=message):
            Sampler.from_pretrained(native_model, device="cpu")
