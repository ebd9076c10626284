"""Training data: lazy datasets of (inputs, targets) and the seeded batches of an epoch.

* :class:`ReconDataset` - (rgb, sparse, target[, prior]) for depth completion (paper Steps 1
  and 5), with seeded augmentation (:class:`Augment`, :class:`FrameTransform`);
* :class:`RGB2QDataset` - (rgb, target, q, depth) for RGB2Q (paper Step 3); with a
  :class:`FirstPass`, the two-pass translator's input instead of the RGB image;
* :func:`global_batches` / :func:`rank_batches` - an epoch's batches, the same on any world
  size: a permutation seeded by the seed and the epoch, split over ranks like
  ``DistributedSampler``.

Data order and augmentation depend only on the seed, the epoch and the frame names, which is
what makes a resumed run bit-identical to an uninterrupted one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from qguide.data.frame import Frame, valid_mask
from qguide.core.errors import DataError
from qguide.patterns import random_pattern
from qguide.core.seeding import derive_rng, derive_seed


def _collate(items):
    shapes = {tuple(it[0].shape) for it in items}
    if len(shapes) != 1:
        raise DataError(f"frames of different sizes in one batch ({sorted(shapes)}); use batch size 1 or one frame size")
    return tuple(torch.stack([it[k] for it in items]) for k in range(len(items[0])))


def _flip(seed: int, epoch: int, name: str) -> bool:
    return bool(derive_rng(seed, "flip", epoch, name).random() < 0.5)


#: fixed patterns that depend on the frame size only (a lattice): under augmentation the stored
#: mask is applied to the transformed frame as it is, so that training sees the lattice the test
#: uses (transforming its positions would shift or stretch it onto lattices the test never uses)
LATTICE_PATTERNS = ("grid",)


@dataclass(frozen=True)
class Augment:
    """What training augmentation may do to a frame (all off by default).

    Attributes
    ----------
    flip : bool
        Horizontal flips (probability 1/2).
    scale : float
        Largest zoom ``s``: the frame is resized by a factor drawn uniformly from ``[1, scale]``
        (RGB bilinear, depth nearest) and a window of the original size is cropped at a random
        offset; 1 = no zoom and no crop.
    colour : float
        Colour jitter: brightness, contrast and saturation factors drawn from
        ``[1 - colour, 1 + colour]``; 0 = none.
    """

    flip: bool = False
    scale: float = 1.0
    colour: float = 0.0

    @property
    def active(self) -> bool:
        return self.flip or self.scale > 1.0 or self.colour > 0.0


def _src_index(n_out: int, n_src: int, n_full: int, offset: int) -> np.ndarray:
    """Source index of every output pixel of a nearest resize ``n_src -> n_full`` cropped at
    ``offset``: pixel centres map to pixel centres, ``floor((r + offset + 0.5) * n_src / n_full)``,
    in exact integer arithmetic."""
    r = np.arange(n_out, dtype=np.int64) + int(offset)
    return np.minimum(((2 * r + 1) * n_src) // (2 * n_full), n_src - 1)


def _bilinear_taps(n_out: int, n_src: int, n_full: int, offset: int):
    """(i0, i1, w1) of a bilinear resize ``n_src -> n_full`` cropped at ``offset`` (half-pixel centres)."""
    u = (np.arange(n_out, dtype=np.float64) + offset + 0.5) * n_src / n_full - 0.5
    u = np.clip(u, 0, n_src - 1)
    i0 = np.floor(u).astype(np.int64)
    i1 = np.minimum(i0 + 1, n_src - 1)
    return i0, i1, (u - i0).astype(np.float32)


@dataclass(frozen=True)
class FrameTransform:
    """One drawn augmentation of a frame of size ``shape``: zoom + crop, flip, colour jitter.

    The output has the input's size. Output pixel ``(r, c)`` shows the input pixel
    ``(rows[r], cols[c])`` (nearest, for depth and masks); the RGB image is resampled
    bilinearly on the same pixel-centre mapping. Because the zoom is never below 1, every input
    pixel has at least one output pixel showing it, and :meth:`map_mask` moves a sample at input
    pixel ``p`` to such a pixel ``p'`` (the middle one), where the transformed depth is the
    depth at ``p``: a moved pattern still samples what the sensor measured.
    """

    shape: tuple[int, int]
    full: tuple[int, int]  # the size after the zoom, before the crop
    offset: tuple[int, int]
    flip: bool
    jitter: tuple[float, float, float]  # brightness, contrast, saturation factors

    @classmethod
    def draw(cls, aug: Augment, shape, seed: int, epoch: int, name: str) -> "FrameTransform":
        """The transform of frame ``name`` in ``epoch``: ``derive_rng(seed, "augment", epoch, name)``."""
        h, w = (int(v) for v in shape)
        rng = derive_rng(seed, "augment", epoch, name)
        u = rng.random(6)  # a fixed number of draws whatever is switched on
        s = 1.0 + (float(aug.scale) - 1.0) * u[0] if aug.scale > 1.0 else 1.0
        fh, fw = max(h, int(round(s * h))), max(w, int(round(s * w)))
        oy, ox = int(u[1] * (fh - h + 1)), int(u[2] * (fw - w + 1))
        oy, ox = min(oy, fh - h), min(ox, fw - w)
        flip = bool(aug.flip and u[3] < 0.5)
        j = float(aug.colour)
        rest = rng.random(2)
        jitter = (1.0 + j * (2 * u[4] - 1), 1.0 + j * (2 * u[5] - 1), 1.0 + j * (2 * rest[0] - 1)) if j > 0 \
            else (1.0, 1.0, 1.0)
        return cls((h, w), (fh, fw), (oy, ox), flip, jitter)

    @property
    def identity(self) -> bool:
        return self.full == self.shape and not self.flip and self.jitter == (1.0, 1.0, 1.0)

    @property
    def rows(self) -> np.ndarray:
        return _src_index(self.shape[0], self.shape[0], self.full[0], self.offset[0])

    @property
    def cols(self) -> np.ndarray:
        c = _src_index(self.shape[1], self.shape[1], self.full[1], self.offset[1])
        return c[::-1] if self.flip else c

    def nearest(self, a: np.ndarray) -> np.ndarray:
        """An (H, W, ...) map (depth, a mask) resampled by nearest neighbour."""
        return np.ascontiguousarray(np.asarray(a)[self.rows][:, self.cols])

    def image(self, rgb: np.ndarray) -> np.ndarray:
        """The (H, W, 3) uint8 image zoomed (bilinear), cropped, flipped and colour-jittered."""
        h, w = self.shape
        x = np.asarray(rgb, dtype=np.float32)
        if self.full != self.shape:
            r0, r1, wr = _bilinear_taps(h, h, self.full[0], self.offset[0])
            c0, c1, wc = _bilinear_taps(w, w, self.full[1], self.offset[1])
            x = x[r0] * (1 - wr)[:, None, None] + x[r1] * wr[:, None, None]
            x = x[:, c0] * (1 - wc)[None, :, None] + x[:, c1] * wc[None, :, None]
        if self.flip:
            x = x[:, ::-1]
        b, c, sat = self.jitter
        if (b, c, sat) != (1.0, 1.0, 1.0):
            x = x * b
            grey = x @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
            x = (x - grey.mean()) * c + grey.mean()
            grey = (grey - grey.mean()) * c + grey.mean()
            x = grey[..., None] + (x - grey[..., None]) * sat
        return np.ascontiguousarray(np.clip(np.rint(x), 0, 255).astype(np.uint8))

    def map_mask(self, mask: np.ndarray) -> np.ndarray:
        """Move the samples of a (H, W) bool pattern with the frame (see the class notes).

        Samples whose pixel is cropped away are dropped; no two samples land on one pixel.
        """
        h, w = self.shape
        out = np.zeros((h, w), dtype=bool)
        ys, xs = np.nonzero(mask)
        ty = self._target(ys, h, self.full[0], self.offset[0])
        tx = self._target(xs, w, self.full[1], self.offset[1])
        keep = (ty >= 0) & (tx >= 0)
        tx = np.where(keep, tx, 0)
        if self.flip:
            tx = w - 1 - tx
        out[ty[keep], tx[keep]] = True
        return out

    @staticmethod
    def _target(src: np.ndarray, n: int, n_full: int, offset: int) -> np.ndarray:
        """The output index showing each source index (-1 where cropped away)."""
        full_src = _src_index(n_full, n, n_full, 0)  # every resized pixel's source, non-decreasing
        lo = np.searchsorted(full_src, src, "left")
        hi = np.searchsorted(full_src, src, "right")
        t = (lo + hi - 1) // 2 - int(offset)
        return np.where((t >= 0) & (t < n), t, -1)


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
    Gofer et al. 2021 ensemble, :mod:`qguide.patterns.gofer`): the same, but the same stream first picks
    the number of samples uniformly from the ``phases`` phase counts ``{0, B/K, ..., (K-1)B/K}``
    (:func:`phase_counts`). Any other pattern reads ``fixed_patterns(name)``.
    Samples on pixels without a return (``y > DT`` or no ground truth) give sparse = 0.
    Items: rgb (H,W,3) uint8, sparse (H,W) float32 metres, target (H,W) float32 (NaN -> 0), and
    with ``prior`` a fourth: the linear interpolation of sparse (H,W) float32
    (:func:`qguide.nets.linear_prior`, zeros without a sample), computed here, i.e. in the
    DataLoader workers.

    Augmentation (training only): ``flip`` (a bool, the former switch) or an :class:`Augment`.
    Each frame's transform is drawn per epoch from ``derive_rng(seed, "augment", epoch,
    name)`` (:class:`FrameTransform`) and applied to RGB and depth; the pattern follows the
    frame: random patterns are drawn on the transformed frame (exactly ``budget`` samples, as at
    test), lattice patterns (:data:`LATTICE_PATTERNS`) keep their stored mask on the transformed
    frame (the test's lattice), and any other fixed pattern has its samples moved with the frame
    (:meth:`FrameTransform.map_mask`; a zoom crops some away).
    """

    def __init__(self, frames: Sequence[Frame], pattern: str, budget: int, depth_threshold: float, seed: int,
                 fixed_patterns: Callable[[str], np.ndarray] | None, train: bool, flip: "bool | Augment",
                 phases: int = 1, prior: bool = False, lattice: bool | None = None):
        self.frames, self.pattern, self.budget, self.phases = frames, pattern, budget, int(phases)
        self.dt, self.seed, self.fixed, self.train = float(depth_threshold), int(seed), fixed_patterns, train
        self.augment = flip if isinstance(flip, Augment) else Augment(flip=bool(flip))
        self.flip = self.augment.flip
        self.prior = bool(prior)
        self.lattice = pattern in LATTICE_PATTERNS if lattice is None else bool(lattice)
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

    def transform(self, frame: Frame, epoch: int | None = None) -> FrameTransform | None:
        """The augmentation of ``frame`` in ``epoch`` (None: validation, or augmentation off)."""
        if not self.train or not self.augment.active:
            return None
        return FrameTransform.draw(self.augment, frame.shape, self.seed, self.epoch if epoch is None else epoch,
                                   frame.name)

    def __getitem__(self, i):
        f = self.frames[i]
        depth = np.nan_to_num(f.depth, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
        rgb = f.rgb
        tf = self.transform(f)
        drawn = self.pattern in ("random", "random_phases")
        mask = self.mask(f)
        if tf is not None and not tf.identity:
            rgb, depth = tf.image(rgb), tf.nearest(depth)
            if not drawn and not self.lattice:
                mask = tf.map_mask(mask)
        sparse = np.where(mask & valid_mask(depth, self.dt), depth, 0.0).astype(np.float32)
        items = [torch.from_numpy(np.array(rgb, dtype=np.uint8, order="C")),
                 torch.from_numpy(np.ascontiguousarray(sparse)),
                 torch.from_numpy(np.array(depth, dtype=np.float32, order="C"))]
        if self.prior:
            from qguide.nets.common import linear_prior

            items.append(torch.from_numpy(linear_prior(sparse)))
        return tuple(items)


@dataclass(frozen=True)
class FirstPass:
    """The first passes a two-pass translator (``rgbd2q``) is trained on.

    Attributes
    ----------
    budget : int
        B of the frames (both passes).
    shares : tuple of float
        The first-pass shares of B; each item draws one uniformly (seeded by the run's seed, the
        epoch and the frame's name), so one network serves every share the sigma stage tries.
    depth_threshold : float
        DT: a first-pass pixel returns its ground-truth depth when ``0 < y <= DT``, else 0
        (:func:`qguide.qmaps.sparse_from_mask`).
    guide : str or None
        The checkpoint of a trained RGB-only translator whose weights go into a guided
        translator's frozen guide (``RGBD2Q(guide=...)``) before training; recorded by its SHA-256.
    """

    budget: int
    shares: tuple[float, ...]
    depth_threshold: float
    guide: str | None = None

    def share(self, seed: int, epoch: int | None, name: str) -> float:
        """The share of frame ``name`` in ``epoch`` (None: validation, fixed per frame)."""
        rng = derive_rng(seed, "rgbd2q-share", name) if epoch is None else derive_rng(seed, "rgbd2q-share",
                                                                                       epoch, name)
        return float(self.shares[int(rng.integers(len(self.shares)))])

    def record(self) -> dict:
        rec = {"budget": int(self.budget), "shares": [float(a) for a in self.shares],
               "depth_threshold": float(self.depth_threshold)}
        if self.guide is not None:  # (an unguided translator's record is unchanged)
            from qguide.core.store import file_digest

            rec["guide_sha256"] = file_digest(self.guide)
        return rec


def first_pass_input(first: FirstPass, rgb: np.ndarray, depth: np.ndarray, share: float, power: float) -> np.ndarray:
    """A two-pass translator's input (H, W, 6) float32 for a frame as the sensor sees it: the
    coarse grid of ``floor(share * B)`` pixels measured from ``depth`` (:func:`qguide.rgb2q.rgbd2q.rgbd2q_inputs`)."""
    from qguide.patterns.twopass import first_pass
    from qguide.qmaps import sparse_from_mask
    from qguide.rgb2q.rgbd2q import rgbd2q_inputs

    mask = first_pass(depth.shape, first.budget, share)
    return rgbd2q_inputs(rgb, sparse_from_mask(depth, mask, first.depth_threshold), power)[0]


class RGB2QDataset(Dataset):
    """Lazy (rgb, target, q, depth) items; target = Q**power scaled to [-1, 1] (:func:`qguide.rgb2q.q_to_target`).

    With ``first`` (a two-pass translator, :class:`FirstPass`) the first item is the
    translator's (H, W, 6) float32 input instead of the RGB image: a first pass of a drawn share
    measured on the frame after its augmentation (the lattice stays the sensor's, the depth it
    returns moves with the frame, as Q and the RGB image do).
    """

    def __init__(self, frames, qmaps, power, scale, seed, train, flip, augment: Augment | None = None,
                 first: FirstPass | None = None):
        self.frames, self.qmaps, self.power, self.scale = frames, qmaps, power, scale
        self.seed, self.train, self.flip = seed, train, flip
        self.first = first
        # zoom and colour jitter (``rgb2q.scale_aug`` / ``rgb2q.colour_aug``); without them the
        # flips are drawn as before, so that runs made before the options resume unchanged
        self.augment = augment if augment is not None and (augment.scale > 1.0 or augment.colour > 0.0) else None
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
        if self.train and self.augment is not None:
            tr = FrameTransform.draw(self.augment, f.shape, self.seed, self.epoch, f.name)
            if not tr.identity:  # Q, its target and depth move with the frame (nearest); RGB is resampled
                rgb, t, q, depth = tr.image(rgb), tr.nearest(t), tr.nearest(q), tr.nearest(depth)
        elif self.train and self.flip and _flip(self.seed, self.epoch, f.name):
            rgb, t, q, depth = rgb[:, ::-1], t[:, ::-1], q[:, ::-1], depth[:, ::-1]
        if self.first is not None:
            share = self.first.share(self.seed, self.epoch if self.train else None, f.name)
            rgb = first_pass_input(self.first, rgb, np.ascontiguousarray(depth), share, self.power)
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


__all__ = ["Augment", "FirstPass", "FrameTransform", "LATTICE_PATTERNS", "RGB2QDataset", "ReconDataset", "global_batches", "load_q", "loader", "phase_counts", "rank_batches"]
