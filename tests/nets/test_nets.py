"""Networks, checkpoints and the learned predictors."""

from __future__ import annotations

import json
import pickle
import struct

import numpy as np
import pytest
import torch

from qguide.core.checkpoint import (
    load_checkpoint,
    load_train_state,
    resolve_device,
    save_checkpoint,
    sidecar_path,
    train_state_path,
)
from qguide.core.errors import QGuideError
from qguide.nets import MODEL_PRESETS, count_parameters, create_model, forward_padded, pad_to_multiple
from qguide.training import loss_for_metric

torch.set_num_threads(1)


def _inputs(n=2, h=37, w=53, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(n, 3, h, w, generator=g) * 255
    sparse = torch.zeros(n, 1, h, w)
    idx = torch.randperm(h * w, generator=g)[:40]
    sparse.view(n, -1)[:, idx] = 5 + 10 * torch.rand(n, 40, generator=g)
    return rgb, sparse


@pytest.mark.parametrize("name", ["fusionnet", "unet"])
@pytest.mark.parametrize("size", ["tiny", "cpu"])
def test_depth_models_any_size(name, size):
    torch.manual_seed(0)
    m = create_model(name, size).eval()
    rgb, sparse = _inputs()
    with torch.no_grad():
        out = forward_padded(m, rgb, sparse)
    assert out["depth"].shape == (2, 1, 37, 53)
    if name == "fusionnet":
        assert set(out) == {"depth", "local", "global", "guidance"}
        assert all(v.shape == (2, 1, 37, 53) for v in out.values())
    json.dumps(m.init_kwargs)


def test_pix2pixhd_shapes_and_discriminator():
    g = create_model("pix2pixhd", "tiny").eval()
    x = torch.rand(1, 3, 37, 53) * 255
    with torch.no_grad():
        y = g(pad_to_multiple(x, g.pad_multiple, "reflect"))[..., :37, :53]
    assert y.shape == (1, 1, 37, 53) and float(y.abs().max()) <= 1
    le = create_model("pix2pixhd", "tiny", n_local_enhancers=1).eval()
    assert le.pad_multiple == 8
    with torch.no_grad():
        assert le(pad_to_multiple(x, 8))[..., :37, :53].shape == (1, 1, 37, 53)
    d = create_model("multiscale_discriminator", "tiny", input_nc=4)
    feats = d(torch.rand(1, 4, 32, 48))
    assert len(feats) == 2 and len(feats[0]) == MODEL_PRESETS["multiscale_discriminator"]["tiny"]["n_layers"] + 2


def test_parameter_counts():
    n = count_parameters(create_model("fusionnet", "paper"))
    print(f"FusionNet paper size: {n} parameters")
    assert 2_000_000 <= n <= 3_000_000
    assert count_parameters(create_model("fusionnet", "cpu")) < n / 4
    assert count_parameters(create_model("fusionnet", "tiny")) < count_parameters(create_model("fusionnet", "cpu"))


def test_loss_ignores_invalid_pixels():
    y = torch.tensor([[0.0, 5.0, 150.0, 10.0]])
    valid = (y > 0) & (y <= 100)
    for metric in ("rmse", "rel", "mad"):
        loss = loss_for_metric(metric)
        p1 = torch.tensor([[3.0, 4.0, 7.0, 12.0]], requires_grad=True)
        p2 = torch.tensor([[-99.0, 4.0, 1e4, 12.0]])
        l1 = loss(p1, y, valid)
        assert float(l1.detach()) == pytest.approx(float(loss(p2, y, valid)))
        l1.backward()
        assert p1.grad[0, 0] == 0 and p1.grad[0, 2] == 0
    expect = {"rmse": (1 + 4) / 2, "rel": (1 / 5 + 2 / 10) / 2, "mad": 1.5}
    p = torch.tensor([[3.0, 4.0, 7.0, 12.0]])
    for metric, v in expect.items():
        assert float(loss_for_metric(metric)(p, y, valid)) == pytest.approx(v)
    none = torch.zeros_like(valid)
    z = loss_for_metric("rel")(p, y, none)
    assert float(z) == 0 and torch.isfinite(z)


def _is_safetensors(path) -> bool:
    raw = path.read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    json.loads(raw[8:8 + n])
    return True


@pytest.mark.parametrize("name", ["fusionnet", "unet", "pix2pixhd"])
def test_checkpoint_round_trip_without_pickle(tmp_path, monkeypatch, name):
    torch.manual_seed(1)
    m = create_model(name, "tiny").eval()
    p = tmp_path / "m.safetensors"
    save_checkpoint(p, m, name, m.init_kwargs, extra={"epoch": 3})
    assert _is_safetensors(p)
    meta = json.loads(sidecar_path(p).read_text())
    assert meta["model_name"] == name and meta["extra"]["epoch"] == 3

    def no_pickle(*a, **k):
        raise AssertionError("pickle used")

    monkeypatch.setattr(torch, "load", no_pickle)
    monkeypatch.setattr(pickle, "load", no_pickle)
    monkeypatch.setattr(pickle, "loads", no_pickle)
    m2, meta2 = load_checkpoint(p)
    assert meta2["extra"]["epoch"] == 3
    with torch.no_grad():
        if name == "pix2pixhd":
            x = torch.rand(1, 3, 32, 48) * 255
            assert torch.equal(m(x), m2(x))
        else:
            rgb, sparse = _inputs(1, 32, 48)
            assert torch.equal(m(rgb, sparse)["depth"], m2(rgb, sparse)["depth"])


def test_train_state_round_trip(tmp_path):
    m = create_model("unet", "tiny")
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=1)
    rgb, sparse = _inputs(1, 32, 48)
    m(rgb, sparse)["depth"].mean().backward()
    opt.step()
    sched.step(1.0)
    p = tmp_path / "last.safetensors"
    save_checkpoint(p, m, "unet", m.init_kwargs, optimizer=opt, scheduler=sched,
                    state={"epoch": 4, "rng": torch.get_rng_state(), "best": float("inf")})
    tp = train_state_path(p)
    assert tp.name == "last.train.safetensors" and _is_safetensors(tp) and sidecar_path(tp).is_file()
    ts = load_train_state(p)
    assert ts["state"]["epoch"] == 4 and torch.equal(ts["state"]["rng"], torch.get_rng_state())
    opt2 = torch.optim.Adam(create_model("unet", "tiny").parameters(), lr=1e-3)
    opt2.load_state_dict(ts["optimizer"])
    a, b = opt.state_dict(), opt2.state_dict()
    for k in a["state"]:
        for kk, v in a["state"][k].items():
            assert torch.equal(torch.as_tensor(v), torch.as_tensor(b["state"][k][kk]))
    sched2 = torch.optim.lr_scheduler.ReduceLROnPlateau(opt2)
    sched2.load_state_dict(ts["scheduler"])
    assert sched2.state_dict() == sched.state_dict()


def test_bad_checkpoints_raise_one_line(tmp_path):
    m = create_model("unet", "tiny")
    p = tmp_path / "m.safetensors"
    save_checkpoint(p, m, "unet", m.init_kwargs)
    # corrupted weights
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(p.read_bytes()[:50])
    sidecar_path(bad).write_text(sidecar_path(p).read_text())
    with pytest.raises(QGuideError, match="bad.safetensors") as e:
        load_checkpoint(bad)
    assert "\n" not in str(e.value)
    # missing sidecar
    lone = tmp_path / "lone.safetensors"
    lone.write_bytes(p.read_bytes())
    with pytest.raises(QGuideError, match="sidecar"):
        load_checkpoint(lone)
    # missing file
    with pytest.raises(QGuideError, match="not found"):
        load_checkpoint(tmp_path / "nope.safetensors")
    # weights of another architecture (sidecar says wider / another model)
    for kwargs, name in (({"width": 8, "levels": 2}, "unet"), (create_model("fusionnet", "tiny").init_kwargs, "fusionnet")):
        meta = json.loads(sidecar_path(p).read_text())
        meta["model_kwargs"], meta["model_name"] = kwargs, name
        other = tmp_path / f"other_{name}.safetensors"
        other.write_bytes(p.read_bytes())
        sidecar_path(other).write_text(json.dumps(meta))
        with pytest.raises(QGuideError, match="do not match") as e:
            load_checkpoint(other)
        assert "\n" not in str(e.value)


def test_resolve_device_cpu_without_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(QGuideError):
        resolve_device("cuda")


def test_network_predictor(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    from qguide.predictors import create_predictor

    p = create_predictor("unet", size="tiny", batch_size=2)
    assert p.trained is False and p.uses_rgb and p.device == torch.device("cpu")
    rgb = np.random.default_rng(0).integers(0, 255, (3, 37, 53, 3), dtype=np.uint8)
    sparse = np.zeros((3, 37, 53), np.float32)
    sparse[:, ::7, ::5] = 12.0
    out = p.predict(rgb, sparse)
    assert out.shape == (3, 37, 53) and out.dtype == np.float32 and (out >= 0).all()
    t = p.predict_tensor(torch.from_numpy(rgb), torch.from_numpy(sparse))
    assert isinstance(t, torch.Tensor) and torch.allclose(t, torch.from_numpy(out))
    ck = tmp_path / "u.safetensors"
    save_checkpoint(ck, p.model, "unet", p.model.init_kwargs)
    q = create_predictor("unet", checkpoint=ck, device="cpu")
    assert q.trained and np.array_equal(q.predict(rgb, sparse), out)
    with pytest.raises(QGuideError, match="unet"):
        create_predictor("fusionnet", checkpoint=ck)


def test_meta_parameter_count_matches_the_built_network():
    """The count create_model checks against MAX_PARAMETERS is the real one, and counting leaves
    the global RNG where it was (the weights of a seeded build do not change)."""
    from qguide.nets import MODELS, check_model_kwargs, count_parameters_of

    for name, sizes in MODEL_PRESETS.items():
        for size in ("tiny", "cpu"):
            kw = check_model_kwargs(name, sizes[size])
            torch.manual_seed(0)
            n = count_parameters_of(name, kw)
            a = MODELS[name](**sizes[size])
            torch.manual_seed(0)
            b = MODELS[name](**sizes[size])
            assert n == count_parameters(a)
            assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_fold_batch_norms_is_the_eval_network_and_leaves_training_ones_alone():
    """nets.common.fold_batch_norms: a Conv2d + BatchNorm2d pair of a Sequential becomes one convolution with
    the same outputs in eval mode; a norm after anything else stays; the original is untouched; a network in
    training mode, or one with nothing to fold, is returned as it is."""
    from torch import nn

    from qguide.nets.common import fold_batch_norms

    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1, bias=False), nn.BatchNorm2d(8), nn.ReLU(),
                        nn.Sequential(nn.Conv2d(8, 4, 3, padding=1), nn.BatchNorm2d(4)), nn.BatchNorm2d(4))
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.normal_(0.0, 0.3)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0.0, 0.1)
    net.eval()
    folded = fold_batch_norms(net)
    assert folded is not net and not folded.training
    assert sum(isinstance(m, nn.BatchNorm2d) for m in folded.modules()) == 1  # the one after a Sequential
    assert sum(isinstance(m, nn.BatchNorm2d) for m in net.modules()) == 3
    x = torch.randn(2, 3, 9, 11)
    with torch.no_grad():
        assert torch.allclose(folded(x), net(x), atol=1e-5)
    assert fold_batch_norms(net.train()) is net
    plain = nn.Sequential(nn.Conv2d(3, 3, 1), nn.ReLU()).eval()
    assert fold_batch_norms(plain) is plain


def test_unet_unshuffle_keeps_every_sample_at_the_frame_density():
    """A U-Net with unshuffle=4 given a 640x480 frame at 1% runs at 160x120 inside, and what reaches its
    first convolution holds every one of the B samples in its own channel (none merged, none lost)."""
    from qguide.predictors.interpolation import linear_interpolate

    torch.manual_seed(0)
    net = create_model("unet", size="cpu", unshuffle=4).eval()
    assert net.pad_multiple == 4 * 2**net.levels
    rng = np.random.default_rng(0)
    h, w, B = 480, 640, 3072
    sparse = np.zeros((h, w), np.float32)
    sparse.flat[rng.choice(h * w, B, replace=False)] = rng.uniform(0.5, 4.0, B)
    rgb = torch.from_numpy(rng.integers(0, 256, (1, 3, h, w)).astype(np.float32))
    seen = {}
    hook = net.inc.register_forward_pre_hook(lambda m, args: seen.setdefault("x", args[0].detach()))
    with torch.no_grad():
        out = forward_padded(net, rgb, torch.from_numpy(sparse)[None, None])["depth"]
    hook.remove()
    x = seen["x"]
    assert x.shape == (1, 6 * 16, h // 4, w // 4)  # [rgb, sparse, validity, log prior] x 16 sub-pixels
    validity = x[0, 4 * 16:5 * 16]  # pixel_unshuffle puts channel c's r*r sub-pixels at c*16 .. c*16 + 15
    assert int(validity.sum()) == B and int(validity.max()) == 1
    assert int((validity.sum(0) > 0).sum()) == np.unique(np.argwhere(sparse > 0) // 4, axis=0).shape[0]
    # untrained (zero last layer): exactly the interpolation of the samples, at the frame's size
    assert out.shape == (1, 1, h, w)
    np.testing.assert_allclose(out[0, 0].numpy(), linear_interpolate(sparse), rtol=1e-5, atol=1e-5)


def test_unet_unshuffle_1_is_the_plain_unet():
    """unshuffle=1 (the default) builds the same layers as before the option, so older checkpoints load."""
    a, b = create_model("unet", size="cpu"), create_model("unet", size="cpu", unshuffle=1)
    assert {k: v.shape for k, v in a.state_dict().items()} == {k: v.shape for k, v in b.state_dict().items()}
    assert a.inc[0].in_channels == 6 and a.out.out_channels == 1
    s4 = create_model("unet", size="cpu", unshuffle=4)
    assert s4.inc[0].in_channels == 96 and s4.out.out_channels == 16
    for h, w in ((37, 50), (120, 161)):  # any size: padded to the multiple, cropped back
        rgb, sp = torch.rand(1, 3, h, w) * 255, torch.zeros(1, 1, h, w)
        sp[0, 0, ::7, ::5] = 2.0
        with torch.no_grad():
            assert forward_padded(s4.eval(), rgb, sp)["depth"].shape == (1, 1, h, w)


def test_unet_fold_of_a_channels_last_input_is_pixel_unshuffle():
    """The channels-last fast path folds exactly as pixel_unshuffle does (the fast kernel against the plain one)."""
    net = create_model("unet", size="tiny", unshuffle=4)
    x = torch.rand(2, 6, 32, 48)
    fast = net.fold(x.contiguous(memory_format=torch.channels_last))
    assert fast.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(fast, torch.nn.functional.pixel_unshuffle(x, 4)) and torch.equal(net.fold(x), fast)
