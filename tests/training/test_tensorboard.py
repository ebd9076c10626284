"""The optional TensorBoard log of the training loop (``tensorboard = True``), with a fake writer:
the ``tensorboard`` package is not a dependency of qguide."""

from __future__ import annotations

import csv
import sys
import types

import numpy as np
import pytest
import torch

from qguide.data.frame import Frame
from qguide.nets import model_kwargs
from qguide.training import TrainConfig, train_recon

torch.set_num_threads(1)
DT = 100.0


def _frame(i: int, h: int = 32, w: int = 48) -> Frame:
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    d = 6.0 + 0.15 * yy + 0.05 * (1 + i) * xx
    d[:, w // 2:] += 5.0
    rgb = np.stack([np.clip(d * 12, 0, 255), 4 * yy, 5 * xx], -1).astype(np.uint8)
    return Frame(rgb, d.astype(np.float32), f"f{i}")


class FakeWriter:
    """Records what ``fit`` sends to a ``torch.utils.tensorboard.SummaryWriter``."""

    made: list["FakeWriter"] = []

    def __init__(self, log_dir=None, purge_step=None):
        self.log_dir, self.purge_step = log_dir, purge_step
        self.scalars: list[tuple[str, float, int]] = []
        self.closed = False
        FakeWriter.made.append(self)

    def add_scalar(self, tag, value, step):
        assert isinstance(value, float) and isinstance(step, int)
        self.scalars.append((tag, value, step))

    def flush(self):
        pass

    def close(self):
        self.closed = True


@pytest.fixture
def fake_tensorboard(monkeypatch):
    FakeWriter.made = []
    mod = types.ModuleType("torch.utils.tensorboard")
    mod.SummaryWriter = FakeWriter
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", mod)
    return FakeWriter


def _train(out, epochs, **kw):
    frames = [_frame(0), _frame(1)]
    cfg = TrainConfig(epochs=epochs, batch_size=2, progress=False, seed=3, device="cpu", **kw)
    return train_recon("unet", model_kwargs("unet", "tiny"), frames, frames[:1], "random", 100, "rmse", DT, cfg, out)


def _log(out) -> list[dict]:
    with open(out / "log.csv", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def test_curves_go_to_tensorboard_per_epoch(tmp_path, fake_tensorboard):
    _train(tmp_path, 2, tensorboard=True)
    [w] = fake_tensorboard.made
    assert w.log_dir == str(tmp_path / "tb") and w.purge_step is None and w.closed
    rows = _log(tmp_path)
    assert [r["epoch"] for r in rows] == ["1", "2"]
    by = {(t, s): v for t, v, s in w.scalars}
    for r in rows:
        e = int(r["epoch"])
        assert by[("train/loss", e)] == pytest.approx(float(r["train_loss"]), rel=1e-5)
        assert by[("validation/rmse", e)] == pytest.approx(float(r["val_rmse"]), rel=1e-5)
        assert by[("train/lr", e)] == pytest.approx(float(r["lr"]), rel=1e-5)
    assert sorted({s for _, _, s in w.scalars}) == [1, 2]  # steps are epochs numbered from 1


def test_resumed_run_rewrites_its_history_with_purge(tmp_path, fake_tensorboard):
    _train(tmp_path, 1, tensorboard=True)
    _train(tmp_path, 2, tensorboard=True)  # raising epochs continues the run
    first, second = fake_tensorboard.made
    assert first.purge_step is None and [s for t, _, s in first.scalars if t == "train/loss"] == [1]
    assert second.purge_step == 1 and [s for t, _, s in second.scalars if t == "train/loss"] == [1, 2]
    assert [v for t, v, s in second.scalars if t == "train/loss" and s == 1] == \
        [v for t, v, s in first.scalars if t == "train/loss"]


def test_off_by_default_and_silent_without_the_package(tmp_path, fake_tensorboard, monkeypatch):
    _train(tmp_path / "off", 1)
    assert fake_tensorboard.made == []
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import now raises ImportError
    _train(tmp_path / "missing", 1, tensorboard=True)
    assert (tmp_path / "missing" / "log.csv").is_file() and not (tmp_path / "missing" / "tb").exists()


def test_tensorboard_setting_is_inert():
    from qguide.training.loop import fingerprint

    a = fingerprint("recon", TrainConfig(tensorboard=False))
    b = fingerprint("recon", TrainConfig(tensorboard=True))
    assert a == b and "tensorboard" not in a["config"]
