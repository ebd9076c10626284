"""Gradient accumulation over micro-batches (predictor.micro_batch) and its memory-based size."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from qguide.nets import create_model, model_kwargs
from qguide.training import TrainConfig, train_recon
from qguide.training.loop import Share, TrainEnv
from qguide.training.memory import activation_bytes, auto_micro_batch, micro_slices
from qguide.training.tasks import ReconTask

from test_training import DT, _cfg, _frame

torch.set_num_threads(1)


def _task(tmp_path, micro, name="fusionnet"):
    cfg = TrainConfig(epochs=1, batch_size=4, progress=False, seed=5, micro_batch=micro, flip=False, scale_aug=1.0,
                      colour_aug=0.0, device="cpu")
    frames = [_frame(i) for i in range(4)]
    return ReconTask(name, model_kwargs(name, "tiny"), frames, frames[:1], "random", 200, "rmse", DT, cfg,
                     TrainEnv.setup(cfg), tmp_path)


@pytest.mark.parametrize("micro", [1, 2, 3])
def test_accumulated_micro_batches_give_the_batch_step(tmp_path, micro):
    """With BatchNorm on running statistics (eval mode) every frame's gradient is independent of
    its micro-batch: the accumulated step equals the whole batch's step to float rounding."""
    whole, split = _task(tmp_path / "a", 0), _task(tmp_path / "b", micro)
    batch = next(iter(torch.utils.data.DataLoader(whole.train_data, batch_size=4, collate_fn=None)))
    losses = []
    for t in (whole, split):
        t.model.eval()
        losses.append(float(t.training_step(batch, Share(1, None, 4))))
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)
    for (k, a), (_, b) in zip(whole.model.state_dict().items(), split.model.state_dict().items()):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6), k


def test_micro_slices_cover_the_batch():
    assert micro_slices(7, 0) == [slice(0, 7)]
    assert micro_slices(7, 7) == [slice(0, 7)]
    assert micro_slices(7, 3) == [slice(0, 3), slice(3, 6), slice(6, 7)]


def test_auto_micro_batch_arithmetic():
    mb = 2 ** 20
    assert auto_micro_batch(7, 100 * mb, 10_000 * mb) == 7  # fits: the whole batch
    assert auto_micro_batch(7, 1000 * mb, 6000 * mb) == 1  # 0.6 * 6000 / (3 * 1000) = 1.2
    assert auto_micro_batch(7, 100 * mb, 1000 * mb) == 2
    assert auto_micro_batch(7, 10_000 * mb, 100 * mb) == 1  # never below one frame


def test_activation_estimate_scales_with_the_frame():
    m = create_model("fusionnet", **model_kwargs("fusionnet", "tiny"))

    def inputs(h, w):
        return lambda: (torch.zeros(1, 3, h, w), torch.zeros(1, 1, h, w), torch.ones(1, 1, h, w))

    small, large = activation_bytes(m, inputs(32, 48)), activation_bytes(m, inputs(64, 96))
    assert small > 0 and 3.5 < large / small < 4.5
    assert m.training  # the mode is restored


def test_auto_micro_batch_trains_with_little_memory(tmp_path, monkeypatch, capsys):
    import qguide.training.memory as mem

    monkeypatch.setattr(mem, "free_memory", lambda _dev: 1)  # nothing free: one frame per pass
    frames = [_frame(i) for i in range(4)]
    best = train_recon("unet", model_kwargs("unet", "tiny"), frames, frames[:1], "random", 200, "rmse", DT,
                       _cfg(epochs=1, batch_size=4, micro_batch="auto"), tmp_path)
    assert best.is_file()
    assert "micro-batches of 1 frames" in capsys.readouterr().out
    assert np.isfinite(float((tmp_path / "log.csv").read_text().splitlines()[1].split(",")[1]))


def test_cpu_training_lays_weights_out_channels_last_and_checkpoints_stay_contiguous(tmp_path):
    """On the CPU a task's network trains channels-last (oneDNN's faster layout); a step changes
    nothing of that, and the checkpoint it writes is contiguous and loads into a plain network."""
    from qguide.core.checkpoint import load_weights, save_checkpoint

    task = _task(tmp_path, 0)
    assert task.env.memory_format == torch.channels_last
    convs = [p for p in task.model.parameters() if p.dim() == 4]
    assert convs and all(p.is_contiguous(memory_format=torch.channels_last) for p in convs)
    assert any(not p.is_contiguous() for p in convs)  # (a 1x1 or one-channel kernel is both)
    batch = next(iter(torch.utils.data.DataLoader(task.train_data, batch_size=4)))
    task.training_step(batch, Share(1, None, 4))
    assert all(p.is_contiguous(memory_format=torch.channels_last) for p in convs)
    path = save_checkpoint(tmp_path / "w.safetensors", task.model, "fusionnet", task.model_kwargs)
    plain = create_model("fusionnet", None, **task.model_kwargs)
    load_weights(path, plain)
    for (k, a), (_, b) in zip(task.model.state_dict().items(), plain.state_dict().items()):
        assert torch.equal(a, b), k
