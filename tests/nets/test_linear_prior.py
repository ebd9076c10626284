"""Networks on the linear-interpolation prior: never worse than interpolation at the start, bounded
corrections, old checkpoints, and a short training that beats interpolation."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from qguide.core.checkpoint import load_checkpoint, save_checkpoint
from qguide.data.frame import Frame
from qguide.data.synthetic import synthesize_frame
from qguide.core.errors import ConfigError
from qguide.metrics import evaluate
from qguide.nets import MODEL_PRESETS, check_model_kwargs, create_model, forward_padded, linear_prior
from qguide.patterns import random_pattern
from qguide.predictors import create_predictor, linear_interpolate
from qguide.training import ReconDataset, TrainConfig, train_recon

torch.set_num_threads(1)
SEVEN = Path(__file__).resolve().parents[3] / "shared" / "data" / "7scenes-redkitchen"
if not SEVEN.is_dir():
    SEVEN = Path("/work/shared/data/7scenes-redkitchen")
NETS = ("fusionnet", "unet", "penet")


def _sparse(frame: Frame, budget: int, dt: float, seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    valid = frame.valid_mask(dt)
    return np.stack([np.where(random_pattern(frame.shape, budget, rng) & valid, frame.depth, 0).astype(np.float32)
                     for _ in range(n)])


def _seven_frame() -> Frame:
    from qguide.data.formats import open_dataset
    from qguide.data.resize import ResizedFrames

    f = ResizedFrames(open_dataset("7scenes", str(SEVEN))["test"], (160, 120))[0]
    return Frame(f.rgb, np.nan_to_num(f.depth), f.name)


FRAMES = {"synthetic": (lambda: synthesize_frame(64, 48, seed=3), 100.0, 40),
          "7scenes": (_seven_frame, 4.0, 192)}


@pytest.mark.parametrize("source", list(FRAMES))
@pytest.mark.parametrize("size", ["tiny", "cpu"])
@pytest.mark.parametrize("name", NETS)
def test_untrained_network_is_linear_interpolation_bit_for_bit(name, size, source):
    """An untrained network (zero corrections) predicts exactly what ``linear`` does: the same
    float32 numbers, not merely close ones, through ``predict`` and ``predict_tensor``."""
    if source == "7scenes" and not SEVEN.is_dir():
        pytest.skip("7-Scenes frames not available")
    make, dt, budget = FRAMES[source]
    frame = make()
    assert MODEL_PRESETS[name][size]["prior"] == "linear"
    torch.manual_seed(0)
    pred = create_predictor(name, size=size, device="cpu", batch_size=2)
    sparse = _sparse(frame, budget, dt, 0, 3)
    rgb = np.repeat(frame.rgb[None], 3, 0)
    expect = np.stack([linear_interpolate(s) for s in sparse])
    out = pred.predict(rgb, sparse)
    assert out.dtype == np.float32 and np.array_equal(out, expect)
    t = pred.predict_tensor(torch.from_numpy(rgb), torch.from_numpy(sparse)).numpy()
    assert np.array_equal(t, expect)


@pytest.mark.parametrize("name", NETS)
def test_without_samples_a_learned_constant(name):
    torch.manual_seed(0)
    m = create_model(name, "tiny").eval()
    rgb = torch.rand(2, 3, 24, 32) * 255
    sparse = torch.zeros(2, 1, 24, 32)
    sparse[1, 0, 5, 7] = 3.0  # one sample: the prior is that depth everywhere (nearest)
    with torch.no_grad():
        out = forward_padded(m, rgb, sparse)["depth"]
    assert torch.equal(out[0], torch.exp(m.linear.empty_log_depth.detach()).expand_as(out[0]))
    assert torch.equal(out[1], torch.full_like(out[1], 3.0))
    assert not linear_prior(np.zeros((4, 5), np.float32)).any()


@pytest.mark.parametrize("name", NETS)
def test_corrections_are_bounded_relative(name):
    """Whatever the weights, every depth output stays within a factor e**c of the prior."""
    torch.manual_seed(1)
    c = 0.3
    m = create_model(name, "tiny", correction_bound=c)
    for p in m.parameters():
        torch.nn.init.normal_(p, std=1.0)
    m.eval()
    frame = synthesize_frame(64, 48, seed=5)
    sparse = torch.from_numpy(_sparse(frame, 40, 100.0, 1, 2))[:, None]
    rgb = torch.from_numpy(np.repeat(frame.rgb[None], 2, 0)).permute(0, 3, 1, 2).float()
    prior = torch.from_numpy(np.stack([linear_interpolate(s) for s in sparse[:, 0].numpy()]))[:, None]
    with torch.no_grad():
        out = forward_padded(m, rgb, sparse, prior)
    keys = [k for k in out if not (name == "penet" and k == "depth")]  # PENet's refinement propagates further
    for k in keys:
        ratio = out[k] / prior
        assert float(ratio.min()) >= math.exp(-c) * (1 - 1e-5) and float(ratio.max()) <= math.exp(c) * (1 + 1e-5), k
    assert not torch.allclose(out["depth"], prior)  # the corrections are not trivially zero


def test_prior_keyword_validation_and_old_checkpoints(tmp_path):
    assert check_model_kwargs("unet", {"prior": True})["prior"] == "pyramid"
    assert check_model_kwargs("unet", {"prior": False})["prior"] == "none"
    assert check_model_kwargs("fusionnet", {"prior": "linear", "correction_bound": 2})["correction_bound"] == 2.0
    for bad in ({"prior": "cubic"}, {"prior": 1}, {"correction_bound": 0}, {"correction_bound": 50.0}):
        with pytest.raises(ConfigError):
            check_model_kwargs("penet", bad)
    assert MODEL_PRESETS["fusionnet"]["paper"].get("prior", "none") in ("none", False)
    # a checkpoint written with ``prior: true`` (the pyramid prior) still rebuilds, without pickle
    torch.manual_seed(0)
    old = create_model("unet", "tiny", prior=True).eval()
    assert old.prior == "pyramid" and old.init_kwargs["prior"] is True
    path = tmp_path / "old.safetensors"
    save_checkpoint(path, old, "unet", old.init_kwargs)
    new, meta = load_checkpoint(path)
    assert new.prior == "pyramid" and meta["model_kwargs"]["prior"] is True
    rgb, sparse = torch.rand(1, 3, 32, 48) * 255, torch.zeros(1, 1, 32, 48)
    sparse[0, 0, ::6, ::7] = 7.0
    with torch.no_grad():
        assert torch.equal(old(rgb, sparse)["depth"], new(rgb, sparse)["depth"])
    # and a linear-prior one records its prior in the sidecar
    lin = create_model("fusionnet", "tiny")
    save_checkpoint(tmp_path / "lin.safetensors", lin, "fusionnet", lin.init_kwargs)
    side = json.loads((tmp_path / "lin.safetensors.json").read_text())
    assert side["model_kwargs"]["prior"] == "linear"
    again, _ = load_checkpoint(tmp_path / "lin.safetensors")
    assert again.prior == "linear" and torch.equal(again.linear.empty_log_depth, lin.linear.empty_log_depth)


def test_dataset_gives_the_prior_of_each_item():
    frames = [synthesize_frame(64, 48, seed=s) for s in range(2)]
    ds = ReconDataset(frames, "random", 50, 100.0, 0, None, True, True, prior=True)
    for epoch in (0, 1):
        ds.epoch = epoch
        for i in range(2):
            rgb, sparse, target, prior = ds[i]
            assert np.array_equal(prior.numpy(), linear_interpolate(sparse.numpy()))
    assert len(ReconDataset(frames, "random", 50, 100.0, 0, None, True, True)[0]) == 3


def test_short_training_beats_linear_interpolation(tmp_path):
    """20 synthetic 64x48 frames, random 2% patterns: a few epochs of the tiny U-Net lower the
    validation RMSE below linear interpolation's on the same validation patterns. The network
    starts at interpolation exactly and the best epoch is kept, so the margin is what training
    adds; the bound is loose (measured: -12% after 20 epochs of 8 steps)."""
    frames = [synthesize_frame(64, 48, seed=s) for s in range(20)]
    train, val = frames[:16], frames[16:]
    dt, budget = 100.0, 61
    cfg = TrainConfig(epochs=20, batch_size=2, lr=3e-3, patience=20, seed=0, device="cpu", progress=False)
    best = train_recon("unet", {"size": "tiny"}, train, val, "random", budget, "rmse", dt, cfg, tmp_path)
    vds = ReconDataset(val, "random", budget, dt, 0, None, False, False)
    lin = float(np.mean([evaluate("rmse", np.nan_to_num(f.depth), linear_interpolate(vds[i][1].numpy()), dt)
                         for i, f in enumerate(val)]))
    done = json.loads((tmp_path / "done.json").read_text())
    pred = create_predictor("unet", checkpoint=best, device="cpu")
    net = float(np.mean([evaluate("rmse", np.nan_to_num(f.depth), pred.predict(f.rgb[None], vds[i][1].numpy()[None])[0],
                                  dt) for i, f in enumerate(val)]))
    print(f"validation RMSE: linear {lin:.3f} m, network {net:.3f} m ({net / lin - 1:+.1%}), "
          f"best epoch {done['best_epoch']}")
    assert net == pytest.approx(done["best_val_rmse"], rel=1e-5)
    assert net < 0.95 * lin


def test_a_network_that_trains_badly_falls_back_to_interpolation(tmp_path):
    """The starting weights (interpolation exactly) compete for the best checkpoint: a run whose
    every epoch is worse on validation ends with a P that is still linear interpolation."""
    frames = [synthesize_frame(64, 48, seed=s) for s in range(6)]
    cfg = TrainConfig(epochs=2, batch_size=2, lr=5.0, lr_schedule="plateau", patience=5, seed=0, device="cpu",
                      progress=False)
    best = train_recon("unet", {"size": "tiny"}, frames[:4], frames[4:], "random", 61, "rmse", 100.0, cfg, tmp_path)
    done = json.loads((tmp_path / "done.json").read_text())
    vals = [float(r.split(",")[2]) for r in (tmp_path / "log.csv").read_text().splitlines()[1:]]
    assert done["best_epoch"] == 0 and all(v > done["best_val_rmse"] for v in vals)
    pred = create_predictor("unet", checkpoint=best, device="cpu")
    sparse = _sparse(frames[5], 61, 100.0, 2, 2)
    assert np.array_equal(pred.predict(np.repeat(frames[5].rgb[None], 2, 0), sparse),
                          np.stack([linear_interpolate(s) for s in sparse]))


def test_predictor_prior_setting_reaches_the_pipeline_networks(tmp_path):
    """predictor.prior = "none" trains the plain network of a size whose preset has the linear
    prior (the scaling study's 'without prior' point); "auto" keeps the preset's."""
    from qguide.core.config import load_config
    from qguide.pipeline import run_pipeline
    from qguide.pipeline.recon_stages import network_kwargs

    base = ["data.sources.0.options.frames=6", "data.sources.0.options.width=64", "data.sources.0.options.height=48", "predictor.name=unet", "train.recon.epochs=1"]
    for prior, want in (("none", "none"), ("auto", "linear")):
        cfg = load_config(preset="tiny", overrides=[*base, f"predictor.prior={prior}"])
        assert network_kwargs(cfg.predictor) == ({"size": "tiny"} if prior == "auto" else
                                                 {"size": "tiny", "prior": "none"})
        run = run_pipeline(tmp_path / prior, cfg, stages=["data", "check", "recon_random"], progress=False,
                           log=lambda _m: None)
        model, _meta = load_checkpoint(run.layout.checkpoint("random"))
        assert model.init_kwargs.get("prior", "none") == want
