"""The shared training loop: losses, patterns, overfitting, exact resume, RGB2Q, done.json."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from qguide.data.frame import Frame
from qguide.errors import ConfigError
from qguide.nets import model_kwargs
from qguide.training import ReconDataset, TrainConfig, train_recon, train_rgb2q

torch.set_num_threads(1)
DT = 100.0


def _frame(i: int, h: int = 32, w: int = 48) -> Frame:
    """Smooth planar depth with a step edge, some far pixels (> DT) and a hole."""
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    d = 6.0 + 0.15 * yy + 0.05 * (1 + i % 3) * xx
    d[:, w // 2 + i % 4:] += 5.0
    d[:3] = 150.0  # beyond the sensor range
    d[5, 5] = 0.0  # no ground truth
    rgb = np.stack([np.clip(d * 12, 0, 255), 4 * yy, 5 * xx], -1).astype(np.uint8)
    rgb[:, w // 2 + i % 4:, 2] = 255
    return Frame(rgb, d.astype(np.float32), f"f{i}")


def _cfg(**kw) -> TrainConfig:
    base = dict(epochs=2, batch_size=2, progress=False, seed=3)
    base.update(kw)
    return TrainConfig(**base)


def test_random_patterns_exact_budget_and_no_returns_beyond_dt():
    frames = [_frame(i) for i in range(3)]
    ds = ReconDataset(frames, "random", 300, DT, 0, None, train=True, flip=False)
    for epoch in (0, 1):
        ds.epoch = epoch
        for i, f in enumerate(frames):
            m = ds.mask(f)
            assert m.sum() == 300
            _, sparse, target = ds[i]
            sparse = sparse.numpy()
            assert (sparse[f.depth > DT] == 0).all() and (sparse[f.depth == 0] == 0).all()
            sel = m & f.valid_mask(DT)
            assert np.array_equal(sparse > 0, sel) and np.array_equal(sparse[sel], f.depth[sel])
    ds.epoch = 0
    a = ds.mask(frames[0])
    ds.epoch = 1
    assert not np.array_equal(a, ds.mask(frames[0]))  # fresh pattern per epoch
    val = ReconDataset(frames, "random", 300, DT, 0, None, train=False, flip=False)
    val.epoch = 5
    b = val.mask(frames[0])
    val.epoch = 0
    assert np.array_equal(b, val.mask(frames[0]))  # fixed validation pattern


def test_fixed_patterns_used(tmp_path):
    frames = [_frame(i) for i in range(2)]
    grid = np.zeros((32, 48), bool)
    grid[::4, ::4] = True
    ds = ReconDataset(frames, "grid", 0, DT, 0, lambda name: grid, train=True, flip=False)
    assert np.array_equal(ds[0][1].numpy() > 0, grid & frames[0].valid_mask(DT))
    with pytest.raises(ConfigError):
        train_recon("unet", model_kwargs("unet", "tiny"), frames, frames, "grid", 10, "rmse", DT, _cfg(), tmp_path)


def test_overfit_two_frames(tmp_path):
    frames = [_frame(0), _frame(1)]
    cfg = _cfg(epochs=60, lr=5e-3, patience=100, flip=False)
    t = time.time()
    best = train_recon("unet", {"size": "tiny", "width": 8, "prior": False}, frames, frames, "random", 150, "rmse", DT, cfg, tmp_path)
    rows = (tmp_path / "log.csv").read_text().splitlines()[1:]
    first, last = (float(r.split(",")[1]) for r in (rows[0], rows[-1]))
    val = json.loads((tmp_path / "done.json").read_text())["best_val_rmse"]
    print(f"overfit: train MSE {first:.1f} -> {last:.3f}, val RMSE {val:.3f} m in {time.time() - t:.1f} s")
    assert best.is_file()
    assert last < 0.05 * first
    assert val < 3.5  # depths 6-22 m; predicting 0 gives ~14 m


def _weights(path):
    return load_file(str(path))


@pytest.mark.parametrize("name", ["fusionnet", "unet"])
def test_resume_is_bit_identical(tmp_path, name):
    frames = [_frame(i) for i in range(3)]
    val = [_frame(7)]
    kw = model_kwargs(name, "tiny", **({"dropout": 0.3} if name == "fusionnet" else {}))
    a = tmp_path / "a"
    train_recon(name, kw, frames, val, "random", 120, "rmse", DT, _cfg(epochs=2), a)
    b = tmp_path / "b"
    train_recon(name, kw, frames, val, "random", 120, "rmse", DT, _cfg(epochs=1), b)
    assert len((b / "log.csv").read_text().splitlines()) == 2
    train_recon(name, kw, frames, val, "random", 120, "rmse", DT, _cfg(epochs=2), b)
    assert len((b / "log.csv").read_text().splitlines()) == 3
    wa, wb = _weights(a / "last.safetensors"), _weights(b / "last.safetensors")
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    assert _weights(a / "last.train.safetensors").keys() == _weights(b / "last.train.safetensors").keys()


def test_done_json_makes_rerun_a_noop_and_config_change_refused(tmp_path, monkeypatch):
    frames = [_frame(0), _frame(1)]
    kw = model_kwargs("unet", "tiny")
    best = train_recon("unet", kw, frames, frames, "random", 100, "mad", DT, _cfg(epochs=1), tmp_path)
    done = json.loads((tmp_path / "done.json").read_text())
    assert done["epochs_run"] == 1
    stamp = (tmp_path / "last.safetensors").stat().st_mtime_ns
    import qguide.training as tr

    monkeypatch.setattr(tr, "save_checkpoint", lambda *a, **k: (_ for _ in ()).throw(AssertionError("trained again")))
    assert train_recon("unet", kw, frames, frames, "random", 100, "mad", DT, _cfg(epochs=1), tmp_path) == best
    assert (tmp_path / "last.safetensors").stat().st_mtime_ns == stamp
    with pytest.raises(ConfigError, match="different configuration"):
        train_recon("unet", kw, frames, frames, "random", 100, "rmse", DT, _cfg(epochs=1), tmp_path)


def test_early_stopping(tmp_path):
    frames = [_frame(0)]
    cfg = _cfg(epochs=50, patience=1, lr=1e-7)
    train_recon("unet", model_kwargs("unet", "tiny"), frames, frames, "random", 100, "rmse", DT, cfg, tmp_path)
    done = json.loads((tmp_path / "done.json").read_text())
    assert done["stopped_early"] and done["epochs_run"] < 50


def _qmap(f: Frame) -> np.ndarray:
    gy, gx = np.gradient(f.depth.astype(np.float64))
    q = (np.abs(gx) + np.abs(gy)) ** 2 + 0.01
    q[~f.valid_mask(DT)] = 0
    return q.astype(np.float32)


@pytest.mark.parametrize("adversarial", [True, False])
def test_rgb2q_trains_and_predicts(tmp_path, adversarial):
    from qguide.rgb2q import load_rgb2q, qfidelity

    frames = [_frame(i) for i in range(3)]
    qm = {f.name: _qmap(f) for f in frames}
    best = train_rgb2q("pix2pixhd", model_kwargs("pix2pixhd", "tiny"), frames[:2], frames[2:], qm.__getitem__,
                       _cfg(epochs=2), tmp_path, adversarial=adversarial, depth_threshold=DT)
    meta = json.loads((tmp_path / "best.safetensors.json").read_text())
    assert meta["extra"]["q_power"] == 0.25 and meta["extra"]["q_scale"] > 0
    assert len((tmp_path / "log.csv").read_text().splitlines()) == 3
    model = load_rgb2q(best, device="cpu")
    rgb = np.random.default_rng(0).integers(0, 255, (2, 37, 53, 3), dtype=np.uint8)
    q = model.predict_q(rgb)
    assert q.shape == (2, 37, 53) and q.dtype == np.float32 and (q >= 0).all() and np.isfinite(q).all()
    assert model.predict_q(rgb[0]).shape == (37, 53)
    r = qfidelity(qm["f0"], qm["f0"], frames[0].valid_mask(DT))
    assert r["spearman"] == pytest.approx(1.0) and r["pearson"] == pytest.approx(1.0)
    # rerun after done.json: no-op
    t = time.time()
    assert train_rgb2q("pix2pixhd", model_kwargs("pix2pixhd", "tiny"), frames[:2], frames[2:], qm.__getitem__,
                       _cfg(epochs=2), tmp_path, adversarial=adversarial, depth_threshold=DT) == best
    assert time.time() - t < 2


def test_rgb2q_resume_bit_identical(tmp_path):
    frames = [_frame(i) for i in range(3)]
    qm = {f.name: _qmap(f) for f in frames}
    args = ("pix2pixhd", model_kwargs("pix2pixhd", "tiny"), frames[:2], frames[2:], qm.__getitem__)
    train_rgb2q(*args, _cfg(epochs=2), tmp_path / "a", depth_threshold=DT)
    train_rgb2q(*args, _cfg(epochs=1), tmp_path / "b", depth_threshold=DT)
    train_rgb2q(*args, _cfg(epochs=2), tmp_path / "b", depth_threshold=DT)
    wa, wb = _weights(tmp_path / "a" / "last.safetensors"), _weights(tmp_path / "b" / "last.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    ta, tb = _weights(tmp_path / "a" / "last.train.safetensors"), _weights(tmp_path / "b" / "last.train.safetensors")
    assert all(torch.equal(ta[k], tb[k]) for k in ta if "rng" not in k)


def test_cli_train_and_predict_q(tmp_path):
    import argparse

    from qguide.cli_train import register
    from qguide.data.io import write_depth, write_rgb
    from qguide.store import FrameStore

    root = tmp_path / "data"
    qstore = FrameStore(tmp_path / "q", "q")
    for split, ids in (("train", [0, 1]), ("validation", [2]), ("test", [3])):
        for i in ids:
            f = _frame(i)
            write_rgb(root / split / "RGB" / f"{f.name}.png", f.rgb)
            write_depth(root / split / "GT" / f"{f.name}.png", f.depth)
            qstore.save(split, f.name, _qmap(f))
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="cmd"))
    out = tmp_path / "recon"
    a = parser.parse_args(["train", "recon", "--data", str(root), "--model", "unet", "--size", "tiny", "--epochs", "1",
                           "--batch-size", "2", "--budget", "0.05", "--out", str(out), "--quiet"])
    assert a.func(a) == 0 and (out / "best.safetensors").is_file()
    extra = json.loads((out / "best.safetensors.json").read_text())["extra"]
    assert extra["budget"] == round(0.05 * 32 * 48)
    a = parser.parse_args(["train", "rgb2q", "--data", str(root), "--qmaps", str(tmp_path / "q"), "--size", "tiny",
                           "--epochs", "1", "--out", str(tmp_path / "rgb2q"), "--quiet"])
    assert a.func(a) == 0
    a = parser.parse_args(["predict-q", "--model", str(tmp_path / "rgb2q" / "best.safetensors"), "--data", str(root),
                           "--split", "test", "--out", str(tmp_path / "qhat")])
    assert a.func(a) == 0
    qh = FrameStore(tmp_path / "qhat", "qhat").load("test", "f3")
    assert qh.shape == (32, 48) and (qh >= 0).all()
