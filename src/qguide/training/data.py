"""Training data: lazy datasets of (inputs, targets) and the seeded batches of an epoch.

* :class:`ReconDataset` - (rgb, sparse, target) for depth completion (paper Steps 1 and 5);
* :class:`RGB2QDataset` - (rgb, target, q, depth) for RGB2Q (paper Step 3);
* :func:`global_batches` / :func:`rank_batches` - an epoch's batches, the same on any world
  size: a permutation seeded by the seed and the epoch, split over ranks like
  ``DistributedSampler``.

Data order and augmentation depend only on the seed, the epoch and the frame names, which is
what makes a resumed run bit-identical to an uninterrupted one.
"""

from __future__ import annotations

from typing import Callable, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from qguide.data.frame import Frame, valid_mask
from qguide.errors import DataError
from qguide.patterns import random_pattern
from qguide.seeding import derive_rng, derive_seed


def _collate(items):
    shapes = {tuple(it[0].shape) for it in items}
    if len(shapes) != 1:
        raise DataError(f"frames of different sizes in one batch ({sorted(shapes)}); use batch size 1 or one frame size")
    return tuple(torch.stack([it[k] for it in items]) for k in range(len(items[0])))


def _flip(seed: int, epoch: int, name: str) -> bool:
    return bool(derive_rng(seed, "flip", epoch, name).random() < 0.5)


def phase_counts(budget: int, phases: int) -> list[int]:
    """Samples gathered before each of ``phases`` phases of ``budget`` in all (remainder to the first phases).

    Parameters
    ----------
    budget : int
        B, the samples of the whole frame.
    phases : int
        K, the phases of Gofer et al. 2021.

    Returns
    -------
    list of int
        ``[0, B/K, ..., (K-1)B/K]`` with the remainder of ``B / K`` spread over the first phases.
    """
    q, r = divmod(int(budget), int(phases))
    return [k * q + min(k, r) for k in range(int(phases))]


class ReconDataset(Dataset):
    """Lazy (rgb, sparse, target) triples for depth-completion training and validation.

    ``pattern == "random"``: training draws a fresh pattern of ``budget`` pixels per frame per
    epoch with ``derive_rng(seed, "train-pattern", epoch, name)``; validation a fixed one with
    ``derive_rng(seed, "val-pattern", name)``. ``pattern == "random_phases"`` (the members of a
    Gofer et al. 2021 ensemble, :mod:`qguide.gofer`): the same, but the same stream first picks
    the number of samples uniformly from the ``phases`` phase counts ``{0, B/K, ..., (K-1)B/K}``
    (:func:`phase_counts`). Any other pattern reads ``fixed_patterns(name)``.
    Samples on pixels without a return (``y > DT`` or no ground truth) give sparse = 0.
    Items: rgb (H,W,3) uint8, sparse (H,W) float32 metres, target (H,W) float32 (NaN -> 0).
    """

    def __init__(self, frames: Sequence[Frame], pattern: str, budget: int, depth_threshold: float, seed: int,
                 fixed_patterns: Callable[[str], np.ndarray] | None, train: bool, flip: bool, phases: int = 1):
        self.frames, self.pattern, self.budget, self.phases = frames, pattern, budget, int(phases)
        self.dt, self.seed, self.fixed, self.train, self.flip = float(depth_threshold), int(seed), fixed_patterns, train, flip
        self.epoch = 0

    def __len__(self):
        return len(self.frames)

    def mask(self, frame: Frame, epoch: int | None = None) -> np.ndarray:
        """The sampling pattern of ``frame`` (bool HxW) for ``epoch`` (training) or validation."""
        if self.pattern == "random":
            rng = (derive_rng(self.seed, "train-pattern", self.epoch if epoch is None else epoch, frame.name)
                   if self.train else derive_rng(self.seed, "val-pattern", frame.name))
            return random_pattern(frame.shape, self.budget, rng)
        if self.pattern == "random_phases":
            rng = (derive_rng(self.seed, "train-pattern", self.epoch if epoch is None else epoch, frame.name)
                   if self.train else derive_rng(self.seed, "val-pattern", frame.name))
            counts = phase_counts(self.budget, self.phases)
            n = counts[int(rng.integers(len(counts)))]
            return random_pattern(frame.shape, n, rng) if n > 0 else np.zeros(frame.shape, dtype=bool)
        m = np.asarray(self.fixed(frame.name))
        if m.shape != frame.shape:
            raise DataError(f"pattern for frame {frame.name} is {m.shape}, the frame is {frame.shape}")
        return m.astype(bool)

    def __getitem__(self, i):
        f = self.frames[i]
        depth = np.nan_to_num(f.depth, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
        mask = self.mask(f)
        sparse = np.where(mask & valid_mask(depth, self.dt), depth, 0.0).astype(np.float32)
        rgb = f.rgb
        if self.train and self.flip and _flip(self.seed, self.epoch, f.name):
            rgb, sparse, depth = rgb[:, ::-1], sparse[:, ::-1], depth[:, ::-1]
        return (torch.from_numpy(np.array(rgb, dtype=np.uint8, order="C")), torch.from_numpy(np.ascontiguousarray(sparse)),
                torch.from_numpy(np.array(depth, dtype=np.float32, order="C")))


class RGB2QDataset(Dataset):
    """Lazy (rgb, target, q, depth) items; target = Q**power scaled to [-1, 1] (:func:`qguide.rgb2q.q_to_target`)."""

    def __init__(self, frames, qmaps, power, scale, seed, train, flip):
        self.frames, self.qmaps, self.power, self.scale = frames, qmaps, power, scale
        self.seed, self.train, self.flip = seed, train, flip
        self.epoch = 0

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        from qguide.rgb2q.model import q_to_target

        f = self.frames[i]
        q = load_q(self.qmaps, f)
        depth = np.nan_to_num(f.depth, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
        t = q_to_target(q, self.power, self.scale)
        rgb = f.rgb
        if self.train and self.flip and _flip(self.seed, self.epoch, f.name):
            rgb, t, q, depth = rgb[:, ::-1], t[:, ::-1], q[:, ::-1], depth[:, ::-1]
        return tuple(torch.from_numpy(np.array(a, order="C")) for a in (rgb, t, q, depth))


def load_q(qmaps: Callable[[str], np.ndarray], f: Frame) -> np.ndarray:
    """The Q map of frame ``f`` from ``qmaps(name)``: float32, shape-checked, negatives and NaN as 0."""
    q = np.asarray(qmaps(f.name), dtype=np.float32)
    if q.shape != f.shape:
        raise DataError(f"Q map of frame {f.name} is {q.shape}, the frame is {f.shape}")
    return np.nan_to_num(np.maximum(q, 0), nan=0.0, posinf=0.0)


def global_batches(n: int, batch_size: int, seed: int, epoch: int, shuffle: bool) -> list[list[int]]:
    """The epoch's batches of ``batch_size`` indices: a permutation seeded by ``seed`` and ``epoch``, or in order."""
    if shuffle:
        g = torch.Generator().manual_seed(derive_seed(seed, "order", epoch))
        order = torch.randperm(n, generator=g).tolist()
    else:
        order = list(range(n))
    return [order[i:i + batch_size] for i in range(0, n, batch_size)]


def loader(ds: Dataset, batches: list[list[int]], seed: int, epoch: int, num_workers: int) -> DataLoader:
    """A DataLoader over ``batches`` of ``ds`` (workers seeded by ``seed`` and ``epoch``)."""
    return DataLoader(ds, batch_sampler=batches, num_workers=num_workers, collate_fn=_collate,
                      generator=torch.Generator().manual_seed(derive_seed(seed, "loader", epoch)))


def rank_batches(ds: Dataset, batch_size: int, seed: int, epoch: int, shuffle: bool, num_workers: int,
                 rank: int, world_size: int) -> Iterator[tuple[tuple, list[int] | None, int]]:
    """This rank's share of every global batch, as ``(tensors, local indices, global batch size)``.

    In one process (``world_size == 1``) the local indices are None and the batch is the global
    one. Otherwise global batch ``k`` (the same as on a single process) is split like
    ``DistributedSampler`` does: rank ``r`` takes its items ``r, r + W, r + 2W, ...``, so the
    union over ranks is the single-process batch and the per-rank batch is ``batch_size / W``.
    A rank whose share is empty (a last batch smaller than W) gets the batch's first item with
    no local indices; the task gives it zero weight (or slices it to an empty batch) so that it
    still takes part in the collectives of that step.
    """
    glob = global_batches(len(ds), batch_size, seed, epoch, shuffle)
    if world_size <= 1:
        for tensors, b in zip(loader(ds, glob, seed, epoch, num_workers), glob):
            yield tensors, None, len(b)
        return
    mine = [b[rank::world_size] for b in glob]
    ld = loader(ds, [m or b[:1] for m, b in zip(mine, glob)], seed, epoch, num_workers)
    for tensors, m, b in zip(ld, mine, glob):
        yield tensors, m, len(b)


__all__ = ["RGB2QDataset", "ReconDataset", "global_batches", "load_q", "loader", "phase_counts", "rank_batches"]
