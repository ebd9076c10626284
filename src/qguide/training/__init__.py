"""One training loop for every network of the pipeline.

* :func:`train_recon` - a depth-completion network P (FusionNet, PENet, U-Net) on random
  patterns (DepthReconRand, paper Step 1) or on fixed per-frame patterns (grid, superpixel,
  importance, oracle: DepthReconGrid / SP / Q, Step 5). The loss follows the error measure M
  (:func:`loss_for_metric`) on valid pixels ``0 < y <= DT``.
* :func:`train_rgb2q` - any registered RGB2Q translator (Step 3, :mod:`qguide.rgb2q`) on
  (RGB, Q**power) pairs: the Pix2PixHD objective for an adversarial translator (LSGAN +
  feature matching, + optional VGG and L1), plain L1 regression otherwise.

The parts:

* :mod:`~qguide.training.recipes` (torch-free) - :class:`TrainSettings`,
  :class:`ReconSettings`, :class:`RGB2QSettings`: every training setting with its default
  and range; :class:`TrainConfig` / :class:`RGB2QConfig` add seed, device and progress;
* :mod:`~qguide.training.loop` - the one epoch / validation loop (:func:`fit`): checkpoints,
  resume, early stopping, the plateau schedule, distributed execution;
* :mod:`~qguide.training.tasks` - :class:`ReconTask` and :class:`RGB2QTask`, each a
  ``training_step`` and a ``validation_step``;
* :mod:`~qguide.training.data` - the datasets and the seeded batches of an epoch.

Files of ``out_dir``: ``best.safetensors`` (+ ``.json``), the best validation metric's weights;
``last.safetensors`` (+ ``.json``, ``last.train.safetensors`` + ``.json``), the latest epoch with
optimizer, scheduler, epoch and RNG state; ``log.csv``; ``done.json`` when finished. A rerun
with the same configuration returns at once when ``done.json`` says the run is finished, or
resumes from the epoch after ``last``, bit-identically on CPU (data order and augmentation
depend only on the seed and the epoch). A different configuration in an ``out_dir`` that holds
a run raises :class:`~qguide.core.errors.ConfigError` (raising ``epochs`` or ``patience`` is allowed:
the run continues).

Multi-GPU / multi-node (launched by ``torchrun``, :mod:`qguide.core.distributed`): the networks run
in ``DistributedDataParallel``, BatchNorm layers are synchronised across ranks, and
``batch_size`` stays the *global* batch: each epoch's seeded batches are split like
``DistributedSampler`` does (rank r takes items r, r+W, ...; per-rank batch = batch_size / W),
so the union over ranks of a global batch is the single-process batch and, at the same
``batch_size`` and ``lr``, the loss curve matches a single process within floating-point
tolerance. To use more GPUs for a larger batch instead, raise ``batch_size`` to k x the
per-GPU batch times W and the learning rate linearly with it (a new configuration, other
results). Only rank 0 writes checkpoints, ``log.csv`` and ``done.json`` (the others wait at a
barrier); checkpoints hold the un-wrapped networks, so a run resumes on any world size.
Validation: each rank validates its shard of the frames, the mean is over all frames.
"""

from __future__ import annotations

from qguide.training.recipes import (
    RGB2QConfig,
    RGB2QSettings,
    ReconSettings,
    RunSettings,
    TrainConfig,
    TrainSettings,
    run_config,
)

#: name -> submodule, imported on first use (torch is slow to import; the settings need none)
_LAZY = {
    "RGB2QDataset": "data", "ReconDataset": "data", "phase_counts": "data",
    "Share": "loop", "Task": "loop", "TrainEnv": "loop", "fit": "loop", "is_done": "loop",
    "RGB2QTask": "tasks", "ReconTask": "tasks", "loss_for_metric": "tasks", "q_target_scale": "tasks",
    "rgb2q_objective": "tasks", "rgb2q_options": "tasks", "train_recon": "tasks", "train_rgb2q": "tasks",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"qguide.training.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'qguide.training' has no attribute {name!r}")


__all__ = [
    "RGB2QConfig",
    "RGB2QDataset",
    "RGB2QSettings",
    "RGB2QTask",
    "ReconDataset",
    "ReconSettings",
    "ReconTask",
    "RunSettings",
    "Share",
    "Task",
    "TrainConfig",
    "TrainEnv",
    "TrainSettings",
    "fit",
    "is_done",
    "loss_for_metric",
    "phase_counts",
    "q_target_scale",
    "rgb2q_objective",
    "rgb2q_options",
    "run_config",
    "train_recon",
    "train_rgb2q",
]
