"""The shared training loop: settings, losses, patterns, overfitting, exact resume, RGB2Q, done.json, CLI."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from qguide.data.frame import Frame
from qguide.core.errors import ConfigError
from qguide.nets import model_kwargs
from qguide.predictors import linear_interpolate
from qguide.training import RGB2QConfig, ReconDataset, TrainConfig, train_recon, train_rgb2q
from qguide.training.data import Augment, FrameTransform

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


def _rcfg(**kw) -> RGB2QConfig:
    base = dict(epochs=2, batch_size=2, progress=False, seed=3, device="cpu")
    base.update(kw)
    return RGB2QConfig(**base)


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


def test_a_save_interrupted_between_its_two_files_restarts_and_gives_the_same_weights(tmp_path):
    """Killed between the renames of last.train.* (epoch 2) and last.* (still epoch 1): the pair
    cannot resume, so training restarts from epoch 1 (with a warning) and ends where an
    uninterrupted run does."""
    import shutil

    frames, val = [_frame(i) for i in range(3)], [_frame(7)]
    kw = model_kwargs("unet", "tiny")
    a, b = tmp_path / "a", tmp_path / "b"
    train_recon("unet", kw, frames, val, "random", 120, "rmse", DT, _cfg(epochs=2), a)
    train_recon("unet", kw, frames, val, "random", 120, "rmse", DT, _cfg(epochs=1), b)
    for name in ("last.train.safetensors", "last.train.safetensors.json"):  # the newer half of epoch 2's save
        if (a / name).is_file():
            shutil.copy(a / name, b / name)
    with pytest.warns(RuntimeWarning, match="restarts from epoch 1"):
        train_recon("unet", kw, frames, val, "random", 120, "rmse", DT, _cfg(epochs=2), b)
    wa, wb = _weights(a / "last.safetensors"), _weights(b / "last.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert len((b / "log.csv").read_text().splitlines()) == 3  # epochs 1 and 2, once each


def test_done_json_makes_rerun_a_noop_and_config_change_refused(tmp_path, monkeypatch):
    frames = [_frame(0), _frame(1)]
    kw = model_kwargs("unet", "tiny")
    best = train_recon("unet", kw, frames, frames, "random", 100, "mad", DT, _cfg(epochs=1), tmp_path)
    done = json.loads((tmp_path / "done.json").read_text())
    assert done["epochs_run"] == 1
    stamp = (tmp_path / "last.safetensors").stat().st_mtime_ns
    import qguide.training.loop as loop

    monkeypatch.setattr(loop, "save_checkpoint", lambda *a, **k: (_ for _ in ()).throw(AssertionError("trained again")))
    assert train_recon("unet", kw, frames, frames, "random", 100, "mad", DT, _cfg(epochs=1), tmp_path) == best
    assert (tmp_path / "last.safetensors").stat().st_mtime_ns == stamp
    with pytest.raises(ConfigError, match="different configuration"):
        train_recon("unet", kw, frames, frames, "random", 100, "rmse", DT, _cfg(epochs=1), tmp_path)


def test_finetuned_run_folder_moves_with_its_starting_weights(tmp_path, monkeypatch):
    """The fingerprint holds the starting checkpoint's content, not its path: a copied run folder
    resumes without retraining, other starting weights are another configuration."""
    import shutil

    frames = [_frame(0), _frame(1)]
    kw = model_kwargs("unet", "tiny")
    start = train_recon("unet", kw, frames, frames, "random", 100, "rmse", DT, _cfg(epochs=1), tmp_path / "a" / "rand")
    best = train_recon("unet", kw, frames, frames, "random", 100, "rmse", DT, _cfg(epochs=1), tmp_path / "a" / "fine",
                       init_checkpoint=start)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    shutil.rmtree(tmp_path / "a")
    import qguide.training.loop as loop

    monkeypatch.setattr(loop, "save_checkpoint", lambda *a, **k: (_ for _ in ()).throw(AssertionError("trained again")))
    moved = train_recon("unet", kw, frames, frames, "random", 100, "rmse", DT, _cfg(epochs=1), tmp_path / "b" / "fine",
                        init_checkpoint=tmp_path / "b" / "rand" / best.name)
    assert moved == tmp_path / "b" / "fine" / best.name
    from safetensors.torch import save_file

    other = tmp_path / "other.safetensors"  # the same network with other weights
    save_file({k: v + 0.01 if v.is_floating_point() else v
               for k, v in load_file(tmp_path / "b" / "rand" / best.name).items()}, other)
    with pytest.raises(ConfigError, match="different configuration"):
        train_recon("unet", kw, frames, frames, "random", 100, "rmse", DT, _cfg(epochs=1), tmp_path / "b" / "fine",
                    init_checkpoint=other)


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
                       _rcfg(adversarial=adversarial), tmp_path, depth_threshold=DT)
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
                       _rcfg(adversarial=adversarial), tmp_path, depth_threshold=DT) == best
    assert time.time() - t < 2


def test_rgb2q_resume_bit_identical(tmp_path):
    frames = [_frame(i) for i in range(3)]
    qm = {f.name: _qmap(f) for f in frames}
    args = ("pix2pixhd", model_kwargs("pix2pixhd", "tiny"), frames[:2], frames[2:], qm.__getitem__)
    train_rgb2q(*args, _rcfg(epochs=2), tmp_path / "a", depth_threshold=DT)
    train_rgb2q(*args, _rcfg(epochs=1), tmp_path / "b", depth_threshold=DT)
    train_rgb2q(*args, _rcfg(epochs=2), tmp_path / "b", depth_threshold=DT)
    wa, wb = _weights(tmp_path / "a" / "last.safetensors"), _weights(tmp_path / "b" / "last.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    ta, tb = _weights(tmp_path / "a" / "last.train.safetensors"), _weights(tmp_path / "b" / "last.train.safetensors")
    assert all(torch.equal(ta[k], tb[k]) for k in ta if "rng" not in k)


def test_cli_train_and_predict_q(tmp_path):
    import argparse

    from qguide.cli.train_commands import register
    from qguide.data.io import write_depth, write_rgb
    from qguide.core.store import FrameStore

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


# ------------------------------------------------------------------ settings
def _numeric(cls, name) -> bool:
    import typing

    from qguide.core.settings import field_types

    tp = field_types(cls)[name]
    types = set(typing.get_args(tp)) or {tp}
    return bool(types & {int, float}) and bool not in types


def test_every_setting_is_declared_with_a_meaning_and_a_range():
    import dataclasses

    from qguide.training.recipes import RGB2QSettings, ReconSettings, RunSettings, TrainSettings

    for cls in (TrainSettings, ReconSettings, RGB2QSettings, RunSettings, TrainConfig, RGB2QConfig):
        for f in dataclasses.fields(cls):
            m = f.metadata
            assert m.get("doc"), f"{cls.__name__}.{f.name} has no meaning"
            if _numeric(cls, f.name):
                assert m.get("ge") is not None or m.get("gt") is not None, f"{cls.__name__}.{f.name}: no lower bound"
                if f.name != "seed":
                    assert m.get("le") is not None or m.get("lt") is not None, f"{cls.__name__}.{f.name}: no upper bound"


@pytest.mark.parametrize("cls, field, value", [
    (TrainConfig, "epochs", 0), (TrainConfig, "batch_size", 0), (TrainConfig, "batch_size", 5000),
    (TrainConfig, "lr", 0.0), (TrainConfig, "lr_factor", 1.0), (TrainConfig, "patience", 0),
    (TrainConfig, "num_workers", -1), (TrainConfig, "aux_weight", -0.1), (TrainConfig, "seed", -1),
    (TrainConfig, "epochs", "3"), (TrainConfig, "amp", 1), (RGB2QConfig, "power", 0.0),
    (RGB2QConfig, "l1_weight", -1.0), (RGB2QConfig, "discriminator_layers", 0), (RGB2QConfig, "epochs", 2.5),
])
def test_settings_out_of_range_raise_one_line_naming_the_field(cls, field, value):
    with pytest.raises(ConfigError, match=f"^{field} must be"):
        cls(**{field: value})


def test_settings_and_registry_import_without_torch():
    import subprocess
    import sys

    code = ("import sys, qguide.training, qguide.training.recipes, qguide.rgb2q; "
            "qguide.rgb2q.available_translators(); assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_rgb2q_options_from_config_defaults_and_keywords(tmp_path):
    from qguide.training import rgb2q_options

    assert rgb2q_options(_cfg())["power"] == 0.25 and rgb2q_options(_cfg())["adversarial"] is True
    assert rgb2q_options(_rcfg(power=0.5))["power"] == 0.5
    o = rgb2q_options(_rcfg(power=0.5, adversarial=False), power=0.3, vgg_weights=tmp_path / "vgg.pth")
    assert o["power"] == 0.3 and o["adversarial"] is False and o["vgg_weights"] == str(tmp_path / "vgg.pth")
    with pytest.raises(ConfigError, match="power must be > 0"):
        rgb2q_options(_cfg(), power=0)
    with pytest.raises(ConfigError, match="unknown RGB2Q option"):
        rgb2q_options(_cfg(), powr=0.3)


def test_every_rgb2q_option_reaches_the_fingerprint():
    from qguide.training.tasks import RGB2Q_OPTIONS, rgb2q_objective, rgb2q_options

    changed = {"power": 0.5, "adversarial": False, "l1_weight": 0.5, "fm_weight": 5.0, "vgg_weight": 5.0,
               "vgg_weights": "vgg19.pth", "discriminator_width": 8, "discriminator_layers": 2,
               "discriminator_scales": 1}
    # the augmentation options are no part of the objective: the task adds them to its fingerprint
    # (test_rgb2q_augmentation_reaches_the_training_fingerprint)
    augment = {"scale_aug", "colour_aug"}
    assert set(changed) | augment == set(RGB2Q_OPTIONS), "a new RGB2Q option: add it to rgb2q_objective and here"
    base = rgb2q_options(_rcfg())
    ref = rgb2q_objective(base, True, {"ngf": 4})
    assert ref["discriminator"] == {"input_nc": 4, "ndf": 4, "n_layers": 3, "num_D": 2} and ref["l1_weight"] == 0.0
    for k, v in changed.items():
        assert rgb2q_objective({**base, k: v}, True, {"ngf": 4}) != ref, k
    plain = rgb2q_objective(base, False, {})  # a translator without a discriminator
    assert not plain["adversarial"] and plain["discriminator"] is None and plain["l1_weight"] == 1.0


def test_rgb2q_config_and_legacy_keywords_are_one_run(tmp_path):
    frames = [_frame(i) for i in range(3)]
    qm = {f.name: _qmap(f) for f in frames}
    args = ("pix2pixhd", model_kwargs("pix2pixhd", "tiny"), frames[:2], frames[2:], qm.__getitem__)
    legacy = _cfg(epochs=1, lr=2e-4, device="cpu")
    train_rgb2q(*args, legacy, tmp_path / "a", power=0.5, fm_weight=5.0, depth_threshold=DT)
    new = _rcfg(epochs=1, power=0.5, fm_weight=5.0)
    best = train_rgb2q(*args, new, tmp_path / "b", depth_threshold=DT)
    wa, wb = _weights(tmp_path / "a" / "last.safetensors"), _weights(tmp_path / "b" / "last.safetensors")
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    da, db = (json.loads((tmp_path / d / "done.json").read_text()) for d in "ab")
    assert da["fingerprint"] == db["fingerprint"]
    stamp = (tmp_path / "b" / "last.safetensors").stat().st_mtime_ns
    assert train_rgb2q(*args, legacy, tmp_path / "b", power=0.5, fm_weight=5.0, depth_threshold=DT) == best
    assert (tmp_path / "b" / "last.safetensors").stat().st_mtime_ns == stamp  # the same run: nothing retrained
    with pytest.raises(ConfigError, match="different configuration"):  # a keyword overrides the config
        train_rgb2q(*args, new, tmp_path / "b", fm_weight=2.0, depth_threshold=DT)


def test_train_functions_check_their_config(tmp_path):
    frames = [_frame(0)]
    with pytest.raises(ConfigError, match="cfg must be a TrainConfig"):
        train_recon("unet", model_kwargs("unet", "tiny"), frames, frames, "random", 10, "rmse", DT, _rcfg(), tmp_path)
    from qguide.training.recipes import RGB2QSettings

    with pytest.raises(ConfigError, match="seed, device and progress"):
        train_rgb2q("pix2pixhd", model_kwargs("pix2pixhd", "tiny"), frames, frames, lambda n: _qmap(frames[0]),
                    RGB2QSettings(), tmp_path)


# ------------------------------------------------------------------ command line
def _parser():
    import argparse

    from qguide.cli.train_commands import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="cmd"))
    return parser


def test_cli_flags_take_their_defaults_from_the_settings(capsys):
    from qguide.cli.train_commands import settings_from_args

    p = _parser()
    a = p.parse_args(["train", "recon", "--data", "d", "--out", "o"])
    assert settings_from_args(TrainConfig, a) == TrainConfig()
    a = p.parse_args(["train", "rgb2q", "--data", "d", "--out", "o", "--qmaps", "q"])
    assert settings_from_args(RGB2QConfig, a) == RGB2QConfig()
    with pytest.raises(SystemExit):
        p.parse_args(["train", "rgb2q", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert f"(default: {RGB2QConfig().epochs})" in out and "--discriminator-layers" in out and "--no-flip" in out


def test_cli_flags_reach_every_setting():
    from qguide.cli.train_commands import settings_from_args

    a = _parser().parse_args(["train", "rgb2q", "--data", "d", "--out", "o", "--qmaps", "q", "--no-flip", "--lr", "none",
                              "--epochs", "3", "--quiet", "--discriminator-layers", "2", "--l1-weight", "0.5",
                              "--no-adversarial", "--amp", "--seed", "7"])
    c = settings_from_args(RGB2QConfig, a)
    assert (c.flip, c.lr, c.epochs, c.progress, c.discriminator_layers, c.l1_weight, c.adversarial, c.amp, c.seed) == \
        (False, None, 3, False, 2, 0.5, False, True, 7)
    with pytest.raises(SystemExit):  # out of the setting's range: refused when the line is parsed
        _parser().parse_args(["train", "recon", "--data", "d", "--out", "o", "--epochs", "0"])
    a = _parser().parse_args(["train", "recon", "--data", "d", "--out", "o"])
    a.epochs = 0  # and again when the settings are built
    with pytest.raises(ConfigError, match="epochs must be >= 1"):
        settings_from_args(TrainConfig, a)


def test_run_config_of_a_configuration_section():
    import dataclasses

    from qguide.core.settings import setting
    from qguide.training import run_config
    from qguide.training.recipes import RGB2QSettings, ReconSettings

    @dataclasses.dataclass
    class Predictor(ReconSettings):  # what a configuration section adds: fields outside training
        name: str = setting("unet", "the network")

    c = run_config(Predictor(epochs=3, aux_weight=0.2), seed=5, device="cpu", progress=False)
    assert c == TrainConfig(epochs=3, aux_weight=0.2, seed=5, device="cpu", progress=False)
    r = run_config(RGB2QSettings(power=0.5), seed=2)
    assert r == RGB2QConfig(power=0.5, seed=2)
    with pytest.raises(ConfigError, match="expected ReconSettings or RGB2QSettings"):
        run_config(object())


# ------------------------------------------------------------------ augmentation
_AUG = Augment(flip=True, scale=1.4, colour=0.3)


def _transforms(shape, n=40):
    ts = [FrameTransform.draw(_AUG, shape, 0, e, f"f{k}") for e in range(n // 4) for k in range(4)]
    assert any(t.flip for t in ts) and any(not t.flip for t in ts) and any(t.full != t.shape for t in ts)
    return ts


def test_augmentation_moves_every_sample_with_its_depth():
    """A sample at pixel p of the original lands on a pixel p' of the transformed frame where the
    transformed depth is the depth at p; samples cropped away are dropped, none merge."""
    f = _frame(0)
    rng = np.random.default_rng(0)
    depth = f.depth + rng.random(f.shape).astype(np.float32)  # every pixel distinct
    for t in _transforms(f.shape):
        mask = rng.random(f.shape) < 0.2
        moved = t.map_mask(mask)
        td = t.nearest(depth)
        assert td.shape == f.shape and moved.sum() <= mask.sum()
        src = set(depth[mask].tolist())
        assert set(td[moved].tolist()) <= src  # every moved sample shows the depth of one original sample
        assert len(set(td[moved].tolist())) == int(moved.sum())  # and no two the same one
        ys, xs = np.nonzero(mask)
        for y, x in zip(ys[:30], xs[:30]):  # each original sample: where it went, if it stayed in view
            hit = np.argwhere(moved & (td == depth[y, x]))
            assert len(hit) <= 1
            if len(hit):
                r, c = hit[0]
                assert t.rows[r] == y and t.cols[c] == x
        if t.full == t.shape:  # no zoom: nothing is cropped away
            assert moved.sum() == mask.sum()


def test_augmentation_transforms_rgb_with_the_depth():
    f = _frame(1)
    for t in _transforms(f.shape, 12):
        if t.full == t.shape:
            img = FrameTransform(t.shape, t.full, t.offset, t.flip, (1.0, 1.0, 1.0)).image(f.rgb)
            assert np.array_equal(img, f.rgb[:, ::-1] if t.flip else f.rgb)
        img = t.image(f.rgb)
        assert img.shape == f.rgb.shape and img.dtype == np.uint8
    t = FrameTransform(f.shape, (48, 72), (5, 9), True, (1.0, 1.0, 1.0))  # zoom 1.5, crop, flip
    ramp = np.repeat(np.repeat(np.arange(48, dtype=np.float32)[None, :, None] * 5, 32, 0), 3, 2).astype(np.uint8)
    img = t.image(ramp).astype(float)
    nearest = t.nearest(ramp).astype(float)
    assert np.abs(img - nearest).max() <= 5 * 0.5 + 1  # bilinear and nearest agree within half a pixel


def test_augmented_items_keep_patterns_aligned():
    frames = [_frame(i) for i in range(3)]
    aug_fixed = {}
    rng = np.random.default_rng(3)
    for f in frames:
        aug_fixed[f.name] = rng.random(f.shape) < 0.1
    ds = ReconDataset(frames, "superpixel", 0, DT, 0, lambda n: aug_fixed[n], train=True, flip=_AUG, prior=True)
    for epoch in range(6):
        ds.epoch = epoch
        for i, f in enumerate(frames):
            t = ds.transform(f)
            rgb, sparse, target, prior = (x.numpy() for x in ds[i])
            depth = np.nan_to_num(f.depth)
            assert np.array_equal(target, t.nearest(depth)) and np.array_equal(rgb, t.image(f.rgb))
            moved = t.map_mask(aug_fixed[f.name])
            assert np.array_equal(sparse > 0, moved & (target > 0) & (target <= DT))
            assert np.array_equal(sparse[sparse > 0], target[sparse > 0])
            assert np.array_equal(prior, linear_interpolate(sparse))
    # random patterns are drawn on the transformed frame: exactly B samples, as at test
    rd = ReconDataset(frames, "random", 200, DT, 0, None, train=True, flip=_AUG)
    for epoch in range(4):
        rd.epoch = epoch
        for i, f in enumerate(frames):
            _, sparse, target = (x.numpy() for x in rd[i])
            sel = rd.mask(f) & (target > 0) & (target <= DT)
            assert rd.mask(f).sum() == 200 and np.array_equal(sparse > 0, sel)


def test_grid_patterns_stay_on_their_test_lattice():
    from qguide.patterns import grid_pattern

    frames = [_frame(i) for i in range(4)]
    grid = grid_pattern((32, 48), 60)
    ds = ReconDataset(frames, "grid", 60, DT, 0, lambda name: grid, train=True, flip=_AUG)
    seen_flip = seen_zoom = False
    for epoch in range(8):
        ds.epoch = epoch
        for i, f in enumerate(frames):
            t = ds.transform(f)
            seen_flip |= t.flip
            seen_zoom |= t.full != t.shape
            _, sparse, target = (x.numpy() for x in ds[i])
            assert np.array_equal(sparse > 0, grid & (target > 0) & (target <= DT))
    assert seen_flip and seen_zoom


def test_augmentation_is_seeded_per_epoch_and_frame():
    frames = [_frame(i) for i in range(2)]
    a = ReconDataset(frames, "random", 100, DT, 5, None, train=True, flip=_AUG, prior=True)
    b = ReconDataset(frames, "random", 100, DT, 5, None, train=True, flip=_AUG, prior=True)
    a.epoch = b.epoch = 3
    assert all(torch.equal(x, y) for x, y in zip(a[1], b[1]))
    first = a[1]
    a.epoch = 4
    assert not torch.equal(first[0], a[1][0])
    val = ReconDataset(frames, "random", 100, DT, 5, None, train=False, flip=_AUG)
    assert val.transform(frames[0]) is None
    assert np.array_equal(val[0][0].numpy(), frames[0].rgb)


def test_warmup_cosine_schedule():
    from qguide.training.loop import WarmupCosine

    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    s = WarmupCosine(opt, 0.01, epochs=10, steps_per_epoch=4, warmup_epochs=1, min_lr=1e-5)
    rates = [s.rate(k) for k in range(40)]
    assert rates[:4] == pytest.approx([0.0025, 0.005, 0.0075, 0.01])
    assert all(x >= y for x, y in zip(rates[4:], rates[5:])) and rates[-1] < 5e-5
    assert s.rate(40) == pytest.approx(1e-5)  # the end of the last epoch
    s.set_position(2, 1)
    assert opt.param_groups[0]["lr"] == rates[9] and s.state_dict() == {}


@pytest.mark.parametrize("schedule", ["cosine", "plateau"])
def test_interrupted_run_resumes_bit_identical(tmp_path, monkeypatch, schedule):
    """A run killed after its first epoch and rerun with the same settings ends with the weights of
    an uninterrupted run (augmentation, patterns and the per-step schedule are all seeded)."""
    import qguide.training.loop as loop

    frames = [_frame(i) for i in range(3)]
    val = [_frame(7)]
    kw = model_kwargs("fusionnet", "tiny")
    cfg = _cfg(epochs=3, lr_schedule=schedule, scale_aug=1.3, colour_aug=0.2)
    train_recon("fusionnet", kw, frames, val, "random", 120, "rmse", DT, cfg, tmp_path / "a")
    real, calls = loop.validate, []

    def dies_in_epoch_two(task, c):
        # the first epoch has written its log (the validation of the starting weights, when the
        # task has one, comes before it): the next validation is epoch two's
        calls.append(1)
        if (tmp_path / "b" / "log.csv").is_file():
            raise KeyboardInterrupt
        return real(task, c)

    monkeypatch.setattr(loop, "validate", dies_in_epoch_two)
    with pytest.raises(KeyboardInterrupt):
        train_recon("fusionnet", kw, frames, val, "random", 120, "rmse", DT, cfg, tmp_path / "b")
    monkeypatch.setattr(loop, "validate", real)
    assert len((tmp_path / "b" / "log.csv").read_text().splitlines()) == 2
    train_recon("fusionnet", kw, frames, val, "random", 120, "rmse", DT, cfg, tmp_path / "b")
    for name in ("last.safetensors", "best.safetensors"):
        wa, wb = _weights(tmp_path / "a" / name), _weights(tmp_path / "b" / name)
        assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa), name
    la = [r.split(",")[:4] for r in (tmp_path / "a" / "log.csv").read_text().splitlines()]
    lb = [r.split(",")[:4] for r in (tmp_path / "b" / "log.csv").read_text().splitlines()]
    assert la == lb  # the same losses, metrics and learning rates


def test_best_epoch_weights_are_returned(tmp_path):
    frames = [_frame(i) for i in range(3)]
    best = train_recon("unet", model_kwargs("unet", "tiny"), frames, [_frame(8)], "random", 120, "rmse", DT,
                       _cfg(epochs=4, lr=0.05), tmp_path)
    done = json.loads((tmp_path / "done.json").read_text())
    meta = json.loads((tmp_path / "best.safetensors.json").read_text())
    assert best.name == "best.safetensors" and meta["extra"]["epoch"] == done["best_epoch"]
    assert meta["extra"]["val_rmse"] == done["best_val_rmse"]


def test_rgb2q_augmentation_moves_q_with_the_frame_and_off_keeps_the_flips():
    from qguide.rgb2q.model import q_to_target
    from qguide.training.data import RGB2QDataset

    frames = [_frame(i) for i in range(3)]
    qm = {f.name: _qmap(f) for f in frames}
    aug = Augment(flip=True, scale=1.3, colour=0.3)
    ds = RGB2QDataset(frames, qm.__getitem__, 0.25, 1.0, 7, True, True, aug)
    seen_zoom = seen_jitter = False
    for epoch in range(6):
        ds.epoch = epoch
        for i, f in enumerate(frames):
            t = FrameTransform.draw(aug, f.shape, 7, epoch, f.name)
            seen_zoom |= t.full != t.shape
            seen_jitter |= t.jitter != (1.0, 1.0, 1.0)
            rgb, target, q, depth = (x.numpy() for x in ds[i])
            assert np.array_equal(q, t.nearest(qm[f.name])) and np.array_equal(rgb, t.image(f.rgb))
            assert np.array_equal(target, t.nearest(q_to_target(qm[f.name], 0.25, 1.0)))
            assert np.array_equal(depth, t.nearest(np.nan_to_num(f.depth)))
    assert seen_zoom and seen_jitter
    # flips only: the same items as a dataset built before zoom and jitter existed
    plain = RGB2QDataset(frames, qm.__getitem__, 0.25, 1.0, 7, True, True)
    flips = RGB2QDataset(frames, qm.__getitem__, 0.25, 1.0, 7, True, True, Augment(flip=True))
    for epoch in range(4):
        plain.epoch = flips.epoch = epoch
        assert all(torch.equal(x, y) for i in range(3) for x, y in zip(plain[i], flips[i]))
    val = RGB2QDataset(frames, qm.__getitem__, 0.25, 1.0, 7, False, False, aug)
    assert np.array_equal(val[0][0].numpy(), frames[0].rgb)


def test_rgb2q_augmentation_reaches_the_training_fingerprint(tmp_path):
    frames = [_frame(i) for i in range(3)]
    qm = {f.name: _qmap(f) for f in frames}
    args = ("regression", {"size": "tiny"}, frames[:2], frames[2:], qm.__getitem__)
    train_rgb2q(*args, _rcfg(epochs=1), tmp_path / "a", depth_threshold=DT)
    train_rgb2q(*args, _rcfg(epochs=1, colour_aug=0.2), tmp_path / "b", depth_threshold=DT)
    fa = json.loads((tmp_path / "a" / "done.json").read_text())
    fb = json.loads((tmp_path / "b" / "done.json").read_text())
    assert fa["fingerprint"]["config"]["augment"] == {"scale": 1.0, "colour": 0.0}
    assert fb["fingerprint"]["config"]["augment"] == {"scale": 1.0, "colour": 0.2}
    assert "aux_weight" not in fa["fingerprint"]["config"]  # schema 1's legacy field is gone
    with pytest.raises(ConfigError, match="different configuration"):  # a finished folder refuses another configuration
        train_rgb2q(*args, _rcfg(epochs=1, colour_aug=0.3), tmp_path / "b", depth_threshold=DT)
