"""Micro-batch sizes that fit the device: gradient accumulation for full-size frames.

The paper trains FusionNet at 1280x760 with batch 7; one such batch holds more activation
memory than many GPUs have (about 18 GB measured on a CPU). :func:`auto_micro_batch` estimates
the memory one frame needs in a training step from the network's own activations at the
training size, and returns the largest micro-batch that fits a share of the device's free
memory; :class:`~qguide.training.tasks.ReconTask` then accumulates the gradients of the
micro-batches of every batch, so the optimizer step stays the batch's
(``predictor.micro_batch``, :class:`~qguide.training.recipes.ReconSettings`).
"""

from __future__ import annotations

import math
import os

import torch
from torch import nn

__all__ = ["ACTIVATION_FACTOR", "MEMORY_SHARE", "activation_bytes", "auto_micro_batch", "free_memory",
           "micro_slices"]

#: bytes of a training step per byte of forward activations (the activations kept for backward,
#: their gradients, and the convolution workspace)
ACTIVATION_FACTOR = 3.0
#: the share of the free memory the micro-batch may use
MEMORY_SHARE = 0.6


def activation_bytes(model: nn.Module, make_inputs, device=None) -> int:
    """Bytes of every leaf module's output for one forward pass of ``make_inputs()`` (one frame).

    Parameters
    ----------
    model : nn.Module
        Run in eval mode under ``torch.no_grad`` (its training mode is restored).
    make_inputs : callable
        ``() -> tuple`` of the forward's arguments for one frame.

    Returns
    -------
    int
        The sum over leaf modules of the bytes of their tensor outputs: the activations a
        training step keeps for backward, to within the in-place and fused operations.
    """
    total = [0]

    def hook(_m, _inp, out):
        for t in (out if isinstance(out, (tuple, list)) else (out,)):
            if isinstance(t, torch.Tensor):
                total[0] += t.numel() * t.element_size()

    leaves = [m for m in model.modules() if not list(m.children())]
    handles = [m.register_forward_hook(hook) for m in leaves]
    was_training = model.training
    try:
        model.eval()
        with torch.no_grad():
            model(*make_inputs())
    finally:
        for h in handles:
            h.remove()
        model.train(was_training)
    return int(total[0])


def free_memory(device) -> int:
    """Free bytes on ``device``: ``cuda.mem_get_info`` on CUDA, ``MemAvailable`` of the host otherwise."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return int(torch.cuda.mem_get_info(dev)[0])
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 8 * 1024 ** 3


def auto_micro_batch(batch_size: int, per_frame_bytes: int, free_bytes: int) -> int:
    """The largest micro-batch in ``[1, batch_size]`` whose step fits ``MEMORY_SHARE`` of ``free_bytes``.

    A step of ``k`` frames is taken to need ``k * ACTIVATION_FACTOR * per_frame_bytes``.
    """
    need = ACTIVATION_FACTOR * max(int(per_frame_bytes), 1)
    k = int(math.floor(MEMORY_SHARE * max(int(free_bytes), 0) / need))
    return max(1, min(int(batch_size), k))


def micro_slices(n: int, micro: int) -> list[slice]:
    """Consecutive slices of ``n`` frames of at most ``micro`` each (one slice when ``micro`` is 0)."""
    if micro <= 0 or micro >= n:
        return [slice(0, n)]
    return [slice(i, min(i + micro, n)) for i in range(0, n, micro)]
