"""ONNX export of RGB2Q and the completion networks, checked against PyTorch with onnxruntime.

Tolerance (qguide.sensor.onnx_export.TOLERANCE): max |onnxruntime - PyTorch| <= 1e-4 x max(1, max |PyTorch|);
float32 convolutions summed in another order differ by about 1e-6 of the largest value.
"""

import sys

import numpy as np
import pytest

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

import torch  # noqa: E402

from qguide.core.checkpoint import save_checkpoint  # noqa: E402
from qguide.core.errors import ConfigError, QGuideError  # noqa: E402
from qguide.sensor.onnx_export import TOLERANCE, export_module, export_onnx, find_onnx  # noqa: E402
from qguide.nets import create_model, model_kwargs  # noqa: E402
from qguide.sensor.sampler import Sampler  # noqa: E402

SHAPE = (48, 64)


def _perturbed(model, seed):
    """Random weights (an untrained network with prior=True would output the prior alone)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return model


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("onnx_ckpt")
    gk = model_kwargs("pix2pixhd", "tiny")
    save_checkpoint(d / "rgb2q.safetensors", _perturbed(create_model("pix2pixhd", size=None, **gk), 0), "pix2pixhd",
                    gk, extra={"q_power": 0.5, "q_scale": 4.0})
    fk = model_kwargs("fusionnet", "tiny")
    nets = {}
    for i, kind in enumerate(("random", "importance")):
        nets[kind] = save_checkpoint(d / f"recon_{kind}.safetensors",
                                     _perturbed(create_model("fusionnet", size=None, **fk), i + 1), "fusionnet", fk)
    return {"rgb2q": d / "rgb2q.safetensors", "networks": nets, "sampling": {"sigma": 2.0}, "train_shape": SHAPE,
            "train_budget": 61}


def _frame(h, w, seed=0):
    from qguide.data.synthetic import synthesize_frame

    f = synthesize_frame(w, h, seed=seed)
    return f.rgb, f.depth


def _close(a, b):
    diff = float(np.max(np.abs(a - b)))
    return diff <= TOLERANCE * max(1.0, float(np.max(np.abs(b)))), diff


@pytest.fixture(scope="module")
def exported(ckpts, tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx_out")
    files = export_onnx(Sampler.from_checkpoints(**ckpts), out)
    return out, files


def test_export_writes_checked_files(exported):
    import onnx

    from qguide.core.atomic import read_json

    out, files = exported
    assert sorted(files) == ["manifest", "recon_importance", "recon_random", "rgb2q"]
    doc = read_json(out / "onnx.json")
    for key, entry in doc["files"].items():
        onnx.checker.check_model(onnx.load(str(out / entry["file"])))
        assert entry["max_abs_diff"] <= TOLERANCE * max(1.0, entry["reference_max"]), key
        assert entry["checkpoint_sha256"]
    # inputs are the forward's own arguments, by name (a cpu/tiny network also takes the
    # host-computed linear interpolation of the samples, its prior)
    assert doc["files"]["recon_random"]["inputs"] == ["rgb", "sparse", "prior"]
    assert doc["files"]["recon_random"]["outputs"][0] == "depth"
    assert doc["files"]["rgb2q"]["output_kind"] == "tensor"


@pytest.mark.parametrize("shape", [SHAPE, (96, 128), (37, 53)], ids=["train", "2x", "odd"])
def test_onnxruntime_equals_pytorch(ckpts, exported, shape):
    out, _ = exported
    ref = Sampler.from_checkpoints(**ckpts, completion="network")  # the networks, not the self-check's pick
    for ort in (Sampler.from_checkpoints(**ckpts, backend="onnxruntime", onnx_dir=out, completion="network"),
                Sampler.from_checkpoints(**ckpts, backend="onnxruntime", completion="network")):  # from files / exported in memory
        rgb, depth = _frame(*shape)
        ok, diff = _close(ort.qhat(rgb), ref.qhat(rgb))
        assert ok, f"Q-hat differs by {diff}"
        mask = ref.pattern(rgb, 0.02)
        got = ort.pattern(rgb, 0.02)
        assert int(got.sum()) == int(mask.sum())
        assert (got & mask).sum() >= 0.9 * mask.sum()  # Q-hat equal to ~1e-7: the same samples, bar ties
        sparse = ref.sense(depth, mask)
        for kind in ("importance", "random"):
            ok, diff = _close(ort.complete(rgb, sparse, kind), ref.complete(rgb, sparse, kind))
            assert ok, f"{kind}: depth differs by {diff} m"


def test_onnx_files_are_used_not_reexported(ckpts, exported, monkeypatch):
    import qguide.sensor.onnx_export as ex

    out, _ = exported
    monkeypatch.setattr(ex, "export_module", lambda *a, **k: pytest.fail("re-exported although a file matches"))
    s = Sampler.from_checkpoints(**ckpts, backend="onnxruntime", onnx_dir=out)
    rgb, depth = _frame(*SHAPE)
    s.complete(rgb, s.sense(depth, s.pattern(rgb, 30)))
    assert find_onnx(out, ckpts["networks"]["random"])[0].name == "recon_random.onnx"


def test_a_forward_with_more_inputs_exports_them():
    """A network taking a host-side prior (rgb, sparse, prior) exports and runs with all three."""
    from torch import nn

    from qguide.sensor.onnx_backend import OnnxModule, _session, require_onnxruntime

    class WithPrior(nn.Module):
        pad_multiple = 4

        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(5, 1, 3, padding=1)

        def forward(self, rgb, sparse, prior):
            return {"depth": prior + self.conv(torch.cat([rgb / 255, sparse, prior], 1))}

    def host_prior(sparse):  # what a predictor would compute on the host before the network
        return sparse.mean(dim=(2, 3), keepdim=True).expand_as(sparse).contiguous()

    class Pred:
        def __init__(self):
            self.model = WithPrior().eval()

        def predict(self, rgb, sparse):
            r = torch.from_numpy(rgb).permute(0, 3, 1, 2).float()
            s = torch.from_numpy(sparse)[:, None]
            with torch.inference_mode():
                return self.model(r, s, host_prior(s))["depth"][:, 0].numpy()

    p = Pred()
    rgb, depth = _frame(*SHAPE)
    sparse = np.where(np.random.default_rng(0).random(SHAPE) < 0.05, depth, 0).astype(np.float32)[None]
    ref = p.predict(rgb[None], sparse)
    data, info = export_module(p.model, lambda: p.predict(rgb[None], sparse))
    assert info["inputs"] == ["rgb", "sparse", "prior"] and info["outputs"] == ["depth"]
    p.model = OnnxModule(_session(require_onnxruntime(), data, torch.device("cpu")), info, p.model)
    assert p.model.pad_multiple == 4  # attributes come from the module it stands in for
    ok, diff = _close(p.predict(rgb[None], sparse), ref)
    assert ok, diff
    big = np.repeat(np.repeat(sparse, 2, 1), 2, 2)
    rgb2 = np.repeat(np.repeat(rgb, 2, 0), 2, 1)[None]
    out = p.predict(rgb2, big)
    assert out.shape == (1, 96, 128)


def test_tolerance_is_enforced(ckpts, monkeypatch):
    import qguide.sensor.onnx_backend as ex

    monkeypatch.setattr(ex, "TOLERANCE", -1.0)
    s = Sampler.from_checkpoints(**ckpts)
    with pytest.raises(QGuideError, match="differs from PyTorch"):
        ex.export_network(s.predictor("random"), SHAPE)


def test_missing_onnxruntime_is_one_line(ckpts, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(ConfigError, match=r"pip install 'qguide\[onnx\]'"):
        Sampler.from_checkpoints(**ckpts, backend="onnxruntime")
    with pytest.raises(ConfigError, match="backend must be one of"):
        Sampler.from_checkpoints(**ckpts, backend="tensorrt")


def test_manifest_errors(tmp_path, ckpts):
    with pytest.raises(ConfigError, match="no onnx.json"):
        find_onnx(tmp_path, ckpts["networks"]["random"])
    (tmp_path / "onnx.json").write_text('{"format": "other"}')
    with pytest.raises(ConfigError, match="not a qguide ONNX manifest"):
        find_onnx(tmp_path, ckpts["networks"]["random"])


def test_rgb2q_ensemble_exports_and_equals_pytorch(ckpts, tmp_path):
    """An RGB2Q ensemble (rgb2q.ensemble > 1) is one network: it exports and runs on onnxruntime like any other."""
    from qguide.rgb2q import save_ensemble

    gk = model_kwargs("pix2pixhd", "tiny")
    other = save_checkpoint(tmp_path / "other.safetensors", _perturbed(create_model("pix2pixhd", size=None, **gk), 7),
                            "pix2pixhd", gk, extra={"q_power": 0.25, "q_scale": 2.0})
    ens = save_ensemble([ckpts["rgb2q"], other], tmp_path / "ens.safetensors")
    spec = dict(ckpts, rgb2q=ens)
    rgb, _ = _frame(*SHAPE, seed=3)
    want = Sampler.from_checkpoints(**spec).qhat(rgb)
    got = Sampler.from_checkpoints(**spec, backend="onnxruntime").qhat(rgb)
    ok, diff = _close(got, want)
    assert ok, diff


# ---- issue 27: the two-pass translator rgbd2q (its input: RGB and the first pass) ----
@pytest.fixture(scope="module")
def twopass_spec(ckpts, tmp_path_factory):
    """The checkpoints above plus a perturbed rgbd2q (an untrained one's correction is exactly 0)."""
    import dataclasses

    from qguide.rgb2q.translators import create_translator

    d = tmp_path_factory.mktemp("onnx_rgbd2q")
    model = _perturbed(create_translator("rgbd2q", size="tiny"), 11)
    ck = save_checkpoint(d / "rgbd2q.safetensors", model, "rgbd2q", model.init_kwargs,
                         extra={"q_power": 0.25, "q_scale": 1.0})
    chosen = {"sigma": 2.0, "smoothing": 1.0, "grid_fraction": 0.5}
    return dataclasses.replace(Sampler.from_checkpoints(**ckpts).spec, translators={"rgbd2q": ck},
                               kind_sampling={"twopass": chosen})


def test_rgbd2q_exports_and_runs_in_onnxruntime(twopass_spec, tmp_path):
    """export_onnx writes rgbd2q.onnx (input: the 6-channel stack of RGB and the first pass; output:
    the rule's correction); Sampler(backend="onnxruntime") runs it, from the file or exported in
    memory. The correction is within TOLERANCE of PyTorch's. The pattern is compared by near-equality,
    not equality: the map goes through (u + c) ** (1 / power) and Gaussian sampling's greedy argmax,
    so a correction ~1e-7 off may swap two picks whose map values tie to that precision (and every
    later pick near them); on these frames the patterns come out identical."""
    from qguide.core.atomic import read_json
    from qguide.rgb2q.rgbd2q import rgbd2q_inputs

    files = export_onnx(Sampler(twopass_spec, device="cpu"), tmp_path)
    assert "rgbd2q" in files and files["rgbd2q"].name == "rgbd2q.onnx"
    entry = read_json(tmp_path / "onnx.json")["files"]["rgbd2q"]
    assert entry["inputs"] == ["x"] and entry["constants"] == {"output": "correction"}
    assert entry["max_abs_diff"] <= TOLERANCE * max(1.0, entry["reference_max"])
    ref = Sampler(twopass_spec, device="cpu")
    for ort in (Sampler(twopass_spec, device="cpu", backend="onnxruntime", onnx_dir=tmp_path),
                Sampler(twopass_spec, device="cpu", backend="onnxruntime")):
        for shape in (SHAPE, (96, 128), (37, 53)):
            rgb, depth = _frame(*shape, seed=5)
            B = max(20, shape[0] * shape[1] // 50)
            first = ref.first_pass(rgb, B, "twopass")
            measured = np.where(first, depth, 0.0)
            x = torch.from_numpy(rgbd2q_inputs(rgb, measured)[0]).permute(2, 0, 1)[None]
            with torch.no_grad():
                want = ref._translator("twopass").model(x, output="correction").numpy()
                got = ort._translator("twopass").model(x, output="correction").numpy()
            assert not np.array_equal(want, np.zeros_like(want))  # a real correction, not the untrained 0
            ok, diff = _close(got, want)
            assert ok, f"{shape}: the correction differs by {diff}"
            mask, other = ref.pattern(rgb, B, "twopass", first=measured), ort.pattern(rgb, B, "twopass", first=measured)
            assert mask.sum() == other.sum() == B and not (first & ~other).any()
            assert (other & mask).sum() >= 0.9 * B, shape
    assert find_onnx(tmp_path, twopass_spec.translators["rgbd2q"])[0].name == "rgbd2q.onnx"


def test_onnxruntime_sessions_do_not_spin_between_runs(ckpts):
    """The Sampler interleaves its own PyTorch ops with onnxruntime's runs on the same cores: its sessions'
    worker threads wait asleep, so that a spinning pool does not take those cores between two runs."""
    s = Sampler.from_checkpoints(**ckpts, backend="onnxruntime", completion="network")
    rgb, depth = _frame(*SHAPE)
    s.complete(rgb, s.sense(depth, s.pattern(rgb, 30)))  # loads the translator and a depth network
    sessions = [s._load_rgb2q().model.session, s.predictor("importance").model.session]
    for sess in sessions:
        assert sess.get_session_options().get_session_config_entry("session.intra_op.allow_spinning") == "0"
