"""PENet: shapes, refinement keeps the samples, checkpoints, the predictor and a tiny training run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from qguide.core.checkpoint import load_checkpoint, save_checkpoint
from qguide.data.frame import Frame
from qguide.nets import DEPTH_MODELS, MODEL_PRESETS, create_model, forward_padded
from qguide.nets.common import dense_priors, normalise_inputs
from qguide.predictors import create_predictor
from qguide.training import TrainConfig, train_recon

torch.set_num_threads(1)
DT = 100.0


def _inputs(n=2, h=37, w=53, seed=0, k=40):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(n, 3, h, w, generator=g) * 255
    sparse = torch.zeros(n, 1, h, w)
    idx = torch.randperm(h * w, generator=g)[:k]
    sparse.view(n, -1)[:, idx] = 5 + 10 * torch.rand(n, k, generator=g)
    return rgb, sparse


def _frame(i: int, h: int = 32, w: int = 48) -> Frame:
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    d = 6.0 + 0.15 * yy + 0.05 * (1 + i % 3) * xx
    d[:, w // 2 + i % 4:] += 5.0
    d[:3] = 150.0  # beyond the sensor range
    rgb = np.stack([np.clip(d * 12, 0, 255), 4 * yy, 5 * xx], -1).astype(np.uint8)
    return Frame(rgb, d.astype(np.float32), f"f{i}")


def test_registered_as_depth_model():
    assert "penet" in DEPTH_MODELS and set(MODEL_PRESETS["penet"]) == {"tiny", "cpu", "paper"}
    assert not MODEL_PRESETS["penet"]["paper"].get("prior", False) and MODEL_PRESETS["penet"]["paper"]["refine"]
    assert all(MODEL_PRESETS["penet"][s]["prior"] == "linear" for s in ("tiny", "cpu"))


@pytest.mark.parametrize("refine", [False, True])
@pytest.mark.parametrize("prior", [False, True, "linear"])
def test_output_shapes_odd_size(refine, prior):
    torch.manual_seed(0)
    m = create_model("penet", "tiny", refine=refine, prior=prior).eval()
    assert m.pad_multiple == 2 ** m.levels
    rgb, sparse = _inputs()
    with torch.no_grad():
        out = forward_padded(m, rgb, sparse)
    expected = {"depth", "colour", "depth_branch"} | ({"backbone"} if refine else set())
    assert set(out) == expected and set(m.aux_outputs) == expected - {"depth"}
    assert all(v.shape == (2, 1, 37, 53) and v.dtype == torch.float32 for v in out.values())
    assert all(torch.isfinite(v).all() for v in out.values())
    json.dumps(m.init_kwargs)


def test_prior_starts_at_the_geometric_prior():
    torch.manual_seed(0)
    m = create_model("penet", "tiny", refine=True, prior="pyramid").eval()
    rgb, sparse = _inputs(h=32, w=48)
    with torch.no_grad():
        out = m(rgb, sparse)
    _, s, valid = normalise_inputs(rgb, sparse, m.depth_scale)
    p = dense_priors(s, valid)[1] * m.depth_scale
    for key in ("colour", "depth_branch", "backbone"):
        assert torch.allclose(out[key], p, atol=1e-4)
    # identity refinement at the start, apart from the measurements written back
    assert torch.allclose(out["depth"], torch.where(sparse > 0, sparse, p), atol=1e-4)


@pytest.mark.parametrize("prior", [False, True, "linear"])
def test_refinement_keeps_measurements(prior):
    torch.manual_seed(1)
    m = create_model("penet", "tiny", refine=True, refine_iters=3, prior=prior)
    # random affinities and outputs (prior=True starts with zero ones at the prior, which holds the
    # samples already): the check must not be trivial
    for layer in (m.refiner.affinity, m.cd_out, m.dd_out):
        torch.nn.init.normal_(layer.weight, std=0.5)
    m.train()  # BN in training mode too
    rgb, sparse = _inputs(k=60)
    out = forward_padded(m, rgb, sparse)
    hit = sparse > 0
    assert torch.allclose(out["depth"][hit], sparse[hit], atol=1e-4, rtol=0)
    assert not torch.allclose(out["backbone"][hit], sparse[hit], atol=1e-2)
    out["depth"].mean().backward()  # differentiable through the propagation
    assert m.refiner.affinity.weight.grad is not None and torch.isfinite(m.refiner.affinity.weight.grad).all()


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(2)
    m = create_model("penet", "tiny", refine=True, prior=False)
    m.train()
    rgb, sparse = _inputs()
    forward_padded(m, rgb, sparse)  # move the BN running statistics away from their init
    m.eval()
    with torch.no_grad():
        a = forward_padded(m, rgb, sparse)
    p = tmp_path / "penet.safetensors"
    save_checkpoint(p, m, "penet", m.init_kwargs)
    m2, meta = load_checkpoint(p)
    assert meta["model_name"] == "penet" and not m2.training
    with torch.no_grad():
        b = forward_padded(m2, rgb, sparse)
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)


def test_predictor():
    pred = create_predictor("penet", size="tiny", device="cpu")
    assert pred.uses_rgb and not pred.trained
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (2, 37, 53, 3), dtype=np.uint8)
    sparse = np.where(rng.random((2, 37, 53)) < 0.05, rng.uniform(5, 20, (2, 37, 53)), 0).astype(np.float32)
    out = pred.predict(rgb, sparse)
    assert out.shape == (2, 37, 53) and out.dtype == np.float32 and np.isfinite(out).all() and (out >= 0).all()


def test_tiny_training_run(tmp_path):
    frames = [_frame(0), _frame(1)]
    cfg = TrainConfig(epochs=2, batch_size=2, progress=False, seed=3, device="cpu")
    best = train_recon("penet", {"size": "tiny"}, frames, frames, "random", 100, "rmse", DT, cfg, tmp_path)
    assert best.is_file() and (tmp_path / "done.json").is_file()
    rows = (tmp_path / "log.csv").read_text().splitlines()[1:]
    assert len(rows) == 2 and all(np.isfinite(float(r.split(",")[1])) for r in rows)
    pred = create_predictor("penet", checkpoint=best, device="cpu")
    assert pred.trained
    sparse = np.zeros((1, 32, 48), np.float32)
    sparse[0, 10, 10], sparse[0, 20, 30] = 8.0, 14.0
    out = pred.predict(frames[0].rgb[None], sparse)
    assert out.shape == (1, 32, 48) and out.dtype == np.float32 and np.isfinite(out).all()
    assert abs(out[0, 10, 10] - 8.0) < 1e-4 and abs(out[0, 20, 30] - 14.0) < 1e-4  # tiny refines
