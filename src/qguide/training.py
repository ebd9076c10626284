"""One training loop for every network of the pipeline.

* :func:`train_recon` - a depth-completion network P (FusionNet, U-Net) on random patterns
  (DepthReconRand, paper Step 1) or on fixed per-frame patterns (grid, superpixel, importance,
  oracle: DepthReconGrid / SP / Q, Step 5). The loss follows the error measure M
  (:func:`loss_for_metric`) on valid pixels ``0 < y <= DT``.
* :func:`train_rgb2q` - the RGB2Q translator (Pix2PixHD, Step 3) on (RGB, Q**power) pairs with
  LSGAN + feature matching (+ optional VGG and L1), or plain L1 regression
  (``adversarial=False``).

Conventions shared by both (``out_dir``):

* ``best.safetensors`` (+ ``.json``): the weights with the best validation metric;
* ``last.safetensors`` (+ ``.json``, ``last.train.safetensors`` + ``.json``): the latest epoch
  with optimizer, scheduler, epoch and RNG state; a rerun with the same configuration resumes
  from the next epoch, bit-identically on CPU (data order and augmentation depend only on the
  seed and the epoch);
* ``log.csv``: epoch, train loss, validation metric, learning rate, seconds;
* ``done.json``: written when training is complete; a rerun then returns at once.

A different configuration in an ``out_dir`` that holds a run raises :class:`ConfigError`
(raising ``epochs`` is allowed: the run continues).

Multi-GPU / multi-node (launched by ``torchrun``, :mod:`qguide.distributed`): the networks run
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

import csv
import hashlib
import io
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset

from qguide import distributed as qdist
from qguide._io import read_json, write_json_atomic, write_text_atomic
from qguide.checkpoint import (
    load_train_state,
    load_weights,
    read_checkpoint_meta,
    resolve_device,
    save_checkpoint,
    sidecar_path,
    train_state_path,
)
from qguide.data.frame import Frame, valid_mask
from qguide.errors import ConfigError, DataError, QGuideError
from qguide.metrics import evaluate, get_metric
from qguide.nets import DEPTH_MODELS, create_model, forward_padded, pad_to_multiple
from qguide.patterns import random_pattern
from qguide.seeding import derive_rng, derive_seed


@dataclass
class TrainConfig:
    """Training settings shared by every network.

    Attributes
    ----------
    epochs : int
        Maximum number of epochs.
    batch_size : int
    lr : float or None
        Adam learning rate; None: 1e-3 for reconstruction and L1 RGB2Q, 2e-4 for GAN training.
    lr_factor, lr_patience, min_lr :
        ``ReduceLROnPlateau`` on the validation metric (halve after ``lr_patience`` epochs
        without improvement).
    patience : int
        Early stop after this many epochs without improvement of the validation metric.
    seed : int
        Seeds weights, data order, patterns and augmentation.
    device : str
        ``"auto"`` (CUDA if available), ``"cpu"``, ``"cuda"``, ``"cuda:1"`` ...
    amp : bool
        Mixed precision (float16 autocast + grad scaling); used on CUDA only.
    flip : bool
        Random horizontal flips of rgb / depth / pattern / Q together.
    num_workers : int
        DataLoader workers (frames are read lazily by the workers).
    aux_weight : float
        Weight of FusionNet's auxiliary outputs (local, global, guidance) in the loss.
    weight_decay : float
    progress : bool
        tqdm progress bars with the loss and the validation metric.
    """

    epochs: int = 20
    batch_size: int = 4
    lr: float | None = None
    lr_factor: float = 0.5
    lr_patience: int = 2
    min_lr: float = 1e-6
    patience: int = 6
    seed: int = 0
    device: str = "auto"
    amp: bool = False
    flip: bool = True
    num_workers: int = 0
    aux_weight: float = 0.1
    weight_decay: float = 0.0
    progress: bool = True

    def __post_init__(self):
        if int(self.epochs) < 1:
            raise ConfigError(f"epochs must be >= 1, got {self.epochs}")
        if int(self.batch_size) < 1:
            raise ConfigError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.lr is not None and not float(self.lr) > 0:
            raise ConfigError(f"lr must be > 0, got {self.lr}")
        if int(self.patience) < 1:
            raise ConfigError(f"patience must be >= 1, got {self.patience}")
        if int(self.num_workers) < 0:
            raise ConfigError(f"num_workers must be >= 0, got {self.num_workers}")


#: settings that do not change the result of a run (may differ on resume)
_NON_RESULT_FIELDS = {"epochs", "patience", "device", "num_workers", "progress"}


# ------------------------------------------------------------------ losses
def loss_for_metric(metric) -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]:
    """The training loss that follows error measure M: the mean of its pointwise q over valid pixels.

    MSE for ``rmse``, relative L1 for ``rel``, L1 for ``mad``, the pointwise q of any registered
    metric otherwise. The returned ``loss(pred, y, valid)`` averages over the valid pixels of
    the whole batch; pixels outside ``valid`` get no gradient, and a batch without valid pixels
    gives a zero loss (no NaN).
    """
    m = get_metric(metric)

    def loss(pred: torch.Tensor, y: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        pred = pred.float()
        y_safe = torch.where(valid, y.float(), torch.ones_like(pred))
        q = m.pointwise(y_safe, pred)
        q = torch.where(valid, q, torch.zeros_like(q))
        return q.sum() / valid.sum().clamp_min(1)

    loss.metric = m.name  # type: ignore[attr-defined]
    return loss


def _valid_t(y: torch.Tensor, dt: float) -> torch.Tensor:
    return (y > 0) & (y <= dt) & torch.isfinite(y)


# ------------------------------------------------------------------ datasets
def _collate(items):
    shapes = {tuple(it[0].shape) for it in items}
    if len(shapes) != 1:
        raise DataError(f"frames of different sizes in one batch ({sorted(shapes)}); use batch size 1 or one frame size")
    return tuple(torch.stack([it[k] for it in items]) for k in range(len(items[0])))


def _flip(seed: int, epoch: int, name: str) -> bool:
    return bool(derive_rng(seed, "flip", epoch, name).random() < 0.5)


def phase_counts(budget: int, phases: int) -> list[int]:
    """Samples gathered before each of ``phases`` phases of ``budget`` in all (remainder to the first phases)."""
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
    """Lazy (rgb, target, q, depth) items; target = Q**power scaled to [-1, 1]."""

    def __init__(self, frames, qmaps, power, scale, seed, train, flip):
        self.frames, self.qmaps, self.power, self.scale = frames, qmaps, power, scale
        self.seed, self.train, self.flip = seed, train, flip
        self.epoch = 0

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        from qguide.rgb2q.model import q_to_target

        f = self.frames[i]
        q = _load_q(self.qmaps, f)
        depth = np.nan_to_num(f.depth, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
        t = q_to_target(q, self.power, self.scale)
        rgb = f.rgb
        if self.train and self.flip and _flip(self.seed, self.epoch, f.name):
            rgb, t, q, depth = rgb[:, ::-1], t[:, ::-1], q[:, ::-1], depth[:, ::-1]
        return tuple(torch.from_numpy(np.array(a, order="C")) for a in (rgb, t, q, depth))


def _load_q(qmaps, f: Frame) -> np.ndarray:
    q = np.asarray(qmaps(f.name), dtype=np.float32)
    if q.shape != f.shape:
        raise DataError(f"Q map of frame {f.name} is {q.shape}, the frame is {f.shape}")
    return np.nan_to_num(np.maximum(q, 0), nan=0.0, posinf=0.0)


def _global_batches(n: int, cfg: TrainConfig, epoch: int, shuffle: bool) -> list[list[int]]:
    """The epoch's batches of ``cfg.batch_size`` indices (a permutation seeded by seed and epoch)."""
    if shuffle:
        g = torch.Generator().manual_seed(derive_seed(cfg.seed, "order", epoch))
        order = torch.randperm(n, generator=g).tolist()
    else:
        order = list(range(n))
    return [order[i:i + cfg.batch_size] for i in range(0, n, cfg.batch_size)]


def _loader(ds: Dataset, cfg: TrainConfig, epoch: int, shuffle: bool, batches: list | None = None) -> DataLoader:
    if batches is None:
        batches = _global_batches(len(ds), cfg, epoch, shuffle)
    return DataLoader(ds, batch_sampler=batches, num_workers=cfg.num_workers, collate_fn=_collate,
                      generator=torch.Generator().manual_seed(derive_seed(cfg.seed, "loader", epoch)))


def _rank_batches(ds: Dataset, cfg: TrainConfig, epoch: int, shuffle: bool, ctx):
    """This rank's share of every global batch, as ``(tensors, local indices, global batch size)``.

    Global batch ``k`` (the same as on a single process) is split like ``DistributedSampler``
    does: rank ``r`` takes its items ``r, r + W, r + 2W, ...``, so the union over ranks is the
    single-process batch and the per-rank batch is ``batch_size / W``. A rank whose share is
    empty (a last batch smaller than W) gets the batch's first item with no local indices;
    the caller gives it zero weight (or slices it to an empty batch) so that it still takes
    part in the collectives of that step.
    """
    glob = _global_batches(len(ds), cfg, epoch, shuffle)
    mine = [b[ctx.rank::ctx.world_size] for b in glob]
    loader = _loader(ds, cfg, epoch, shuffle, batches=[m or b[:1] for m, b in zip(mine, glob)])
    for tensors, m, b in zip(loader, mine, glob):
        yield tensors, m, len(b)


# ------------------------------------------------------------------ the shared loop
def _names_hash(frames: Sequence) -> str:
    names = getattr(frames, "names", None)
    if names is None:
        names = [f.name for f in frames]
    return hashlib.sha256("\x1f".join(names).encode()).hexdigest()[:16]


def _normalise(obj):
    return json.loads(json.dumps(obj, default=str))


def _fingerprint(kind: str, cfg: TrainConfig, **items) -> dict:
    c = {k: v for k, v in asdict(cfg).items() if k not in _NON_RESULT_FIELDS}
    return _normalise({"kind": kind, "config": c, **items})


def _rng_state() -> dict:
    st = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        st["cuda"] = list(torch.cuda.get_rng_state_all())
    return st


def _set_rng_state(st: dict) -> None:
    torch.set_rng_state(st["torch"].to(torch.uint8).cpu())
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([t.to(torch.uint8).cpu() for t in st["cuda"]])


def _write_log(out_dir: Path, history: list[dict], metric_name: str) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["epoch", "train_loss", f"val_{metric_name}", "lr", "seconds"])
    for h in history:
        w.writerow([h["epoch"], f"{h['train_loss']:.6g}", f"{h['val']:.6g}", f"{h['lr']:.6g}", f"{h['seconds']:.2f}"])
    write_text_atomic(out_dir / "log.csv", buf.getvalue())


def _fit(out_dir, cfg: TrainConfig, fingerprint: dict, model_name: str, model_kwargs: dict, modules: dict,
         optimizers: dict, schedulers: dict, scaler, train_epoch: Callable[[int, float], float],
         validate: Callable[[], float], higher_better: bool, metric_name: str, extra: dict) -> Path:
    out_dir = Path(out_dir)
    ctx = qdist.get_context()  # under torchrun: rank 0 writes every file, the other ranks wait at barriers
    if ctx.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
    ctx.barrier()
    best_path, last_path, done_path = out_dir / "best.safetensors", out_dir / "last.safetensors", out_dir / "done.json"
    model = modules["model"]  # the un-wrapped module (not DDP): checkpoints load on any world size

    def finished(d: dict) -> bool:
        return d.get("stopped_early") or int(d.get("epochs_run", 0)) >= cfg.epochs

    if done_path.is_file():
        d = read_json(done_path)
        if d.get("fingerprint") != fingerprint:
            raise ConfigError(f"{out_dir}: holds a finished run with a different configuration; use another output folder")
        if finished(d) and best_path.is_file():
            return best_path

    start, best, best_epoch, bad, history, stopped = 0, None, -1, 0, [], False
    if last_path.is_file() and sidecar_path(last_path).is_file():
        meta = read_checkpoint_meta(last_path)
        if meta["extra"].get("fingerprint") != fingerprint:
            raise ConfigError(f"{out_dir}: holds a run with a different configuration (model, data, pattern or "
                              f"training settings); use another output folder or delete it")
        ts = load_train_state(last_path)
        st = ts["state"]
        if int(st["epoch"]) != int(meta["extra"].get("epoch", -1)):
            raise QGuideError(f"{train_state_path(last_path)}: training state (epoch {st['epoch']}) does not match "
                              f"{last_path.name} (epoch {meta['extra'].get('epoch')}); delete both to restart")
        load_weights(last_path, model)
        for k, m in modules.items():
            if k != "model":
                m.load_state_dict(st["modules"][k])
        for k, o in optimizers.items():
            o.load_state_dict(ts["optimizer"][k])
        for k, s in schedulers.items():
            s.load_state_dict(ts["scheduler"][k])
        if scaler is not None and st.get("scaler"):
            scaler.load_state_dict(st["scaler"])
        _set_rng_state(st["rng"])
        start, best, best_epoch, bad, history = int(st["epoch"]) + 1, st["best"], int(st["best_epoch"]), int(st["bad"]), st["history"]
        stopped = bad >= cfg.patience

    last_val = history[-1]["val"] if history else float("nan")
    epoch = start - 1
    for epoch in range(start, cfg.epochs):
        if stopped:
            break
        t0 = time.perf_counter()
        train_loss = float(train_epoch(epoch, last_val))
        val = float(validate())
        last_val = val
        for s in schedulers.values():
            s.step(val if math.isfinite(val) else (-math.inf if higher_better else math.inf))
        improved = math.isfinite(val) and (best is None or (val > best if higher_better else val < best))
        if improved:
            best, best_epoch, bad = val, epoch, 0
        else:
            bad += 1
        lr = float(next(iter(optimizers.values())).param_groups[0]["lr"])
        history.append({"epoch": epoch, "train_loss": train_loss, "val": val, "lr": lr,
                        "seconds": time.perf_counter() - t0})
        ex = {**extra, "fingerprint": fingerprint, "epoch": epoch, f"val_{metric_name}": val}
        if ctx.is_main:
            if improved or not best_path.is_file():
                save_checkpoint(best_path, model, model_name, model_kwargs, extra=ex)
            state = {"epoch": epoch, "best": best, "best_epoch": best_epoch, "bad": bad, "history": history,
                     "rng": _rng_state(), "scaler": scaler.state_dict() if scaler is not None else {},
                     "modules": {k: m.state_dict() for k, m in modules.items() if k != "model"}}
            save_checkpoint(last_path, model, model_name, model_kwargs, extra=ex,
                            optimizer=optimizers, scheduler=schedulers, state=state)
            _write_log(out_dir, history, metric_name)
        ctx.barrier()
        if bad >= cfg.patience:
            stopped = True
            break
    runs = (history[-1]["epoch"] + 1) if history else 0
    if ctx.is_main:
        write_json_atomic(done_path, {"fingerprint": fingerprint, "epochs_run": runs, "best_epoch": best_epoch,
                                      f"best_val_{metric_name}": best, "stopped_early": bool(stopped),
                                      "best": best_path.name})
    ctx.barrier()
    return best_path


def _build(name: str, model_kwargs: dict):
    """Build a model from kwargs; a ``"size"`` key picks a preset that the other keys override."""
    kw = dict(model_kwargs or {})
    size = kw.pop("size", None)
    return create_model(name, size=size, **kw)


def _setup(cfg: TrainConfig):
    dev = resolve_device(cfg.device)
    ctx = qdist.init_distributed(cfg.device)  # single process unless launched by torchrun (WORLD_SIZE > 1)
    if ctx.world_size > 1 and dev.type == "cuda":
        dev = ctx.device  # one GPU per rank: cuda:LOCAL_RANK
    use_amp = bool(cfg.amp) and dev.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp) if use_amp else None
    return dev, use_amp, scaler


def _autocast(dev, use_amp):
    return torch.autocast(device_type=dev.type, dtype=torch.float16, enabled=use_amp)


def _loss_share(loss, world_size: int, count: int) -> tuple[float, int]:
    """This step's contribution to an epoch's mean loss: ``(loss / world_size * count, count)``.

    Under DDP every rank's loss is already weighted to the global batch (``count`` samples over
    all ranks), so a rank adds its ``1 / world_size`` share; in one process ``world_size`` is 1
    and ``count`` the local batch.
    """
    return float(loss.detach()) / world_size * count, count


def _backward_step(loss, opt, scaler):
    opt.zero_grad(set_to_none=True)
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
    else:
        loss.backward()
        opt.step()


def _bar(loader, cfg, desc):
    from tqdm.auto import tqdm

    return tqdm(loader, desc=desc, disable=not cfg.progress or not qdist.get_context().is_main, leave=False,
                dynamic_ncols=True)


def _gather_mean(pairs: list[tuple[int, float]]) -> float:
    """Mean of the finite per-frame values of all ranks (each validated its shard), in frame order.

    The same number as a single process computes over the whole validation set: the
    frame-count weighted mean of the ranks' means.
    """
    allp = sorted(p for part in qdist.all_gather_object(pairs) for p in part)
    vals = [v for _, v in allp if math.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


# ------------------------------------------------------------------ reconstruction
def train_recon(model_name: str, model_kwargs: dict, train_frames: Sequence[Frame], val_frames: Sequence[Frame],
                pattern: str, budget: int, metric: str, depth_threshold: float, cfg: TrainConfig, out_dir,
                fixed_patterns: Callable[[str], np.ndarray] | None = None, init_checkpoint=None,
                phases: int = 1) -> Path:
    """Train a depth-completion network; returns the best checkpoint (``out_dir/best.safetensors``).

    Parameters
    ----------
    model_name : str
        ``fusionnet`` or ``unet`` (:data:`qguide.nets.MODELS`).
    model_kwargs : dict
        Constructor kwargs (e.g. ``qguide.nets.model_kwargs("fusionnet", "cpu")``); a ``"size"``
        key selects a preset of :data:`qguide.nets.MODEL_PRESETS` that the other keys override.
    train_frames, val_frames : sequence of Frame
        Read lazily, one frame per index.
    pattern : str
        ``random`` (fresh uniform pattern of ``budget`` pixels per frame per epoch) or any fixed
        pattern name (``grid``, ``superpixel``, ``importance``, ``oracle``) read from
        ``fixed_patterns(frame name) -> bool HxW``. ``random_phases``: a uniform pattern whose
        size is drawn per frame per epoch from the ``phases`` phase counts ``{0, B/K, ...,
        (K-1)B/K}`` (Gofer et al. 2021 ensemble members, :mod:`qguide.gofer`).
    budget : int
        Samples per frame B (random patterns).
    metric : str
        The error measure M: the loss follows it and validation reports it (lower is better).
    depth_threshold : float
        DT in metres: samples and loss only where ``0 < y <= DT``.
    cfg : TrainConfig
    out_dir : path
    fixed_patterns : callable, optional
        ``name -> bool HxW`` pattern of a frame for the non-random patterns.
    init_checkpoint : path, optional
        Start from these weights (e.g. the DepthReconRand network) instead of a random init.
    phases : int
        K for ``pattern="random_phases"`` (ignored otherwise).
    """
    model_name = str(model_name).lower()
    if model_name not in DEPTH_MODELS:
        raise ConfigError(f"{model_name!r} is not a depth-completion network; use one of {', '.join(DEPTH_MODELS)}")
    if pattern == "random_phases" and int(phases) < 1:
        raise ConfigError(f"phases must be >= 1, got {phases}")
    if pattern not in ("random", "random_phases") and fixed_patterns is None:
        raise ConfigError(f"pattern {pattern!r} needs fixed_patterns (a pattern per frame name)")
    if len(train_frames) == 0 or len(val_frames) == 0:
        raise DataError("training and validation sets must each hold at least one frame")
    budget = int(budget)
    met = get_metric(metric)
    loss_fn = loss_for_metric(met)
    dt = float(depth_threshold)
    dev, use_amp, scaler = _setup(cfg)

    torch.manual_seed(derive_seed(cfg.seed, "init", model_name))
    model = _build(model_name, model_kwargs).to(dev)
    kwargs = model.init_kwargs
    init_from = None
    if init_checkpoint is not None:
        init_from = str(init_checkpoint)
        if not (Path(out_dir) / "last.safetensors").is_file():
            load_weights(init_checkpoint, model)
    # under torchrun: BatchNorm on the global batch, DDP averages the gradients (``net``); ``model``
    # stays the un-wrapped module that validates and goes to the checkpoints
    ctx = qdist.get_context()
    model = qdist.convert_sync_batchnorm(model, ctx)
    net = qdist.wrap_ddp(model, ctx)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr or 1e-3, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=cfg.lr_factor,
                                                       patience=cfg.lr_patience, min_lr=cfg.min_lr)
    train_ds = ReconDataset(train_frames, pattern, budget, dt, cfg.seed, fixed_patterns, True, cfg.flip, phases=phases)
    val_ds = ReconDataset(val_frames, pattern, budget, dt, cfg.seed, fixed_patterns, False, False, phases=phases)
    ph = {"phases": int(phases)} if pattern == "random_phases" else {}  # older fingerprints unchanged
    aux_keys = tuple(getattr(model, "aux_outputs", ("local", "global", "guidance")))

    def train_epoch(epoch: int, last_val: float) -> float:
        model.train()
        train_ds.epoch = epoch
        total, n = 0.0, 0
        dd = ctx.world_size > 1
        batches = (_rank_batches(train_ds, cfg, epoch, True, ctx) if dd
                   else ((b, None, None) for b in _loader(train_ds, cfg, epoch, True)))
        bar = _bar(batches, cfg, f"{model_name} epoch {epoch + 1}/{cfg.epochs}")
        for (rgb, sparse, target), mine, n_glob in bar:
            if dd and not mine:  # an empty share of a short last batch: still in the collectives
                rgb, sparse, target = rgb[:0], sparse[:0], target[:0]
            rgb = rgb.to(dev).permute(0, 3, 1, 2).float()
            sparse = sparse.to(dev)[:, None]
            target = target.to(dev)[:, None]
            valid = _valid_t(target, dt)
            with _autocast(dev, use_amp):
                out = forward_padded(net, rgb, sparse)
            loss = loss_fn(out["depth"], target, valid)
            aux = [loss_fn(out[k], target, valid) for k in aux_keys if k in out]
            if aux and cfg.aux_weight:
                loss = loss + cfg.aux_weight * sum(aux)
            if dd:
                # the loss averages over the valid pixels of the *global* batch: weight this rank's
                # mean by W x (its valid pixels / all ranks' valid pixels); DDP's gradient mean over
                # ranks is then the single-process gradient
                cnt = valid.sum().double()
                gcnt = qdist.all_reduce_sum(cnt.detach())
                loss = loss * (ctx.world_size * cnt / gcnt.clamp_min(1)).float()
            _backward_step(loss, opt, scaler)
            part, k = _loss_share(loss, ctx.world_size, n_glob) if dd else _loss_share(loss, 1, rgb.shape[0])
            total += part
            n += k
            bar.set_postfix(loss=f"{total / n:.4g}", val=f"{last_val:.4g}")
        if dd:
            total = qdist.all_reduce_sum(total)
        return total / max(n, 1)

    def validate() -> float:
        model.eval()
        vals = []
        dd = ctx.world_size > 1  # each rank validates its shard; the mean is over all frames
        batches = (_rank_batches(val_ds, cfg, 0, False, ctx) if dd
                   else ((b, None, None) for b in _loader(val_ds, cfg, 0, False)))
        with torch.inference_mode():
            for (rgb, sparse, target), mine, _ in batches:
                if dd and not mine:
                    continue
                rgb = rgb.to(dev).permute(0, 3, 1, 2).float()
                with _autocast(dev, use_amp):
                    pred = forward_padded(model, rgb, sparse.to(dev)[:, None])["depth"][:, 0].float().clamp_min(0)
                vs = [evaluate(met, y, p, dt) for y, p in zip(target.numpy(), pred.cpu().numpy())]
                vals.extend(zip(mine, vs) if dd else vs)
        if dd:
            return _gather_mean(vals)
        vals = [v for v in vals if math.isfinite(v)]
        return float(np.mean(vals)) if vals else float("nan")

    fp = _fingerprint("recon", cfg, model_name=model_name, model_kwargs=kwargs, pattern=pattern, budget=budget,
                      metric=met.name, depth_threshold=dt, init_from=init_from, train=_names_hash(train_frames), val=_names_hash(val_frames), **ph)
    extra = {"task": "recon", "pattern": pattern, "budget": budget, "metric": met.name, "depth_threshold": dt,
             "train_config": _normalise(asdict(cfg)), **ph}
    return _fit(out_dir, cfg, fp, model_name, kwargs, {"model": model}, {"model": opt}, {"model": sched}, scaler,
                train_epoch, validate, False, met.name, extra)


# ------------------------------------------------------------------ RGB2Q
def q_target_scale(qmaps, frames: Sequence[Frame], power: float, seed: int, n_maps: int = 32,
                   percentile: float = 99.5) -> float:
    """The ``percentile`` of ``Q**power`` over up to ``n_maps`` training maps (chosen by seed); 1.0 if degenerate."""
    n = len(frames)
    idx = np.sort(derive_rng(seed, "q-scale").choice(n, size=min(n, n_maps), replace=False))
    vals = []
    for i in idx:
        f = frames[int(i)]
        vals.append(_load_q(qmaps, f).ravel() ** power)
    v = float(np.percentile(np.concatenate(vals), percentile))
    return v if math.isfinite(v) and v > 0 else 1.0


def train_rgb2q(model_name: str, model_kwargs: dict, train_frames: Sequence[Frame], val_frames: Sequence[Frame],
                qmaps: Callable[[str], np.ndarray], cfg: TrainConfig, out_dir, power: float = 0.25,
                adversarial: bool = True, depth_threshold: float = np.inf, discriminator_kwargs: dict | None = None,
                l1_weight: float | None = None, fm_weight: float = 10.0, vgg_weights=None,
                vgg_weight: float = 10.0) -> Path:
    """Train the RGB2Q translator on (RGB, Q) pairs; returns the best checkpoint path.

    Parameters
    ----------
    model_name : str
        ``pix2pixhd``.
    model_kwargs : dict
        Generator kwargs (e.g. ``qguide.nets.model_kwargs("pix2pixhd", "cpu")``).
    qmaps : callable
        ``qmaps(frame name) -> Q`` (float32 HxW, Q units).
    power : float
        Targets are ``Q**power`` (0.25 in the paper) scaled to [-1, 1] by the 99.5th percentile
        over up to 32 training maps (values above are clipped); the scale goes to the sidecar
        (``extra.q_power``, ``extra.q_scale``).
    adversarial : bool
        True: Pix2PixHD losses (LSGAN + ``fm_weight`` x feature matching with a multiscale
        discriminator, + ``vgg_weight`` x VGG19 perceptual loss when ``vgg_weights`` names a
        local VGG19 state dict, + ``l1_weight`` x L1, default 0). False: plain L1 regression
        (``l1_weight`` default 1).
    depth_threshold : float
        Validation correlation is computed over pixels with ``0 < y <= DT``.
    discriminator_kwargs : dict, optional
        Multiscale discriminator kwargs; default ``ndf = min(64, ngf)``, 3 layers, 2 scales.

    Validation: mean Spearman correlation of Q-hat and Q over the validation frames (higher is
    better; best checkpoint and early stopping follow it).
    """
    from qguide.nets.pix2pixhd import VGG19Features, feature_matching_loss, lsgan_loss, vgg_loss
    from qguide.rgb2q.fidelity import qfidelity
    from qguide.rgb2q.model import target_to_q

    model_name = str(model_name).lower()
    if model_name != "pix2pixhd":
        raise ConfigError(f"RGB2Q needs an image translator ('pix2pixhd'), got {model_name!r}")
    if len(train_frames) == 0 or len(val_frames) == 0:
        raise DataError("training and validation sets must each hold at least one frame")
    if not float(power) > 0:
        raise ConfigError(f"power must be > 0, got {power}")
    power = float(power)
    dt = float(depth_threshold)
    l1w = float(l1_weight) if l1_weight is not None else (0.0 if adversarial else 1.0)
    dev, use_amp, scaler = _setup(cfg)

    torch.manual_seed(derive_seed(cfg.seed, "init", model_name))
    G = _build(model_name, model_kwargs).to(dev)
    kwargs = G.init_kwargs
    mult = int(G.pad_multiple)
    modules = {"model": G}
    lr = cfg.lr or (2e-4 if adversarial else 1e-3)
    betas = (0.5, 0.999) if adversarial else (0.9, 0.999)
    optimizers = {"model": torch.optim.Adam(G.parameters(), lr=lr, betas=betas, weight_decay=cfg.weight_decay)}
    dk = None
    if adversarial:
        dk = {"input_nc": 4, "ndf": min(64, int(kwargs.get("ngf", 64))), "n_layers": 3, "num_D": 2, **(discriminator_kwargs or {})}
        D = create_model("multiscale_discriminator", size=None, **dk).to(dev)
        modules["discriminator"] = D
        optimizers["discriminator"] = torch.optim.Adam(D.parameters(), lr=lr, betas=betas)
    schedulers = {k: torch.optim.lr_scheduler.ReduceLROnPlateau(o, mode="max", factor=cfg.lr_factor,
                                                                patience=cfg.lr_patience, min_lr=cfg.min_lr)
                  for k, o in optimizers.items()}
    vgg = VGG19Features.from_file(vgg_weights).to(dev) if (vgg_weights and adversarial) else None
    # under torchrun: generator and discriminator in DDP (their gradients averaged over ranks);
    # ``modules`` keeps the un-wrapped networks for validation and checkpoints. Pix2PixHD uses
    # InstanceNorm (per sample), so there is no BatchNorm to synchronise (converted anyway).
    ctx = qdist.get_context()
    nets = {k: qdist.wrap_ddp(qdist.convert_sync_batchnorm(m, ctx), ctx) for k, m in modules.items()}

    out_dir = Path(out_dir)
    last = out_dir / "last.safetensors"
    scale = None
    if sidecar_path(last).is_file():
        scale = read_checkpoint_meta(last)["extra"].get("q_scale")
    if scale is None:
        scale = q_target_scale(qmaps, train_frames, power, cfg.seed)
    train_ds = RGB2QDataset(train_frames, qmaps, power, scale, cfg.seed, True, cfg.flip)
    val_ds = RGB2QDataset(val_frames, qmaps, power, scale, cfg.seed, False, False)

    def train_epoch(epoch: int, last_val: float) -> float:
        for m in modules.values():
            m.train()
        train_ds.epoch = epoch
        total, n = 0.0, 0
        dd = ctx.world_size > 1
        batches = (_rank_batches(train_ds, cfg, epoch, True, ctx) if dd
                   else ((b, None, None) for b in _loader(train_ds, cfg, epoch, True)))
        bar = _bar(batches, cfg, f"rgb2q epoch {epoch + 1}/{cfg.epochs}")
        for (rgb, target, _q, _d), mine, n_glob in bar:
            # every loss term is a mean over the batch's samples: weight this rank's means by
            # W x (its samples / the global batch) so that DDP's mean over ranks is the
            # single-process gradient; an empty share runs one sample with weight 0
            wr = ctx.world_size * len(mine) / n_glob if dd else 1.0
            rgb = rgb.to(dev).permute(0, 3, 1, 2).float()
            real = target.to(dev)[:, None]
            h, w = rgb.shape[-2:]
            with _autocast(dev, use_amp):
                fake = nets["model"](pad_to_multiple(rgb, mult, "reflect"))[..., :h, :w]
            fake = fake.float()
            loss_g = l1w * F.l1_loss(fake, real) if l1w else fake.new_zeros(())
            if adversarial:
                D = modules["discriminator"]
                rgb_n = rgb / 127.5 - 1.0
                Dn = nets["discriminator"]
                with _autocast(dev, use_amp):
                    pred_fake_pool = Dn(torch.cat([rgb_n, fake.detach()], 1))
                    pred_real = Dn(torch.cat([rgb_n, real], 1))
                    if dd:
                        # the generator's pass: gradients to the fake only (D's from it are
                        # discarded anyway), so D's DDP hooks fire once, in loss_d's backward
                        D.requires_grad_(False)
                        pred_fake = D(torch.cat([rgb_n, fake], 1))
                        D.requires_grad_(True)
                    else:
                        pred_fake = D(torch.cat([rgb_n, fake], 1))
                loss_g = loss_g + lsgan_loss(pred_fake, True) + fm_weight * feature_matching_loss(pred_fake, pred_real, int(dk["n_layers"]))
                if vgg is not None:
                    loss_g = loss_g + vgg_weight * vgg_loss(vgg, fake, real)
                loss_d = 0.5 * (lsgan_loss(pred_fake_pool, False) + lsgan_loss(pred_real, True))
                if dd:
                    loss_g, loss_d = loss_g * wr, loss_d * wr
                _backward_step(loss_g, optimizers["model"], scaler)
                _backward_step(loss_d, optimizers["discriminator"], scaler)
            else:
                if dd:
                    loss_g = loss_g * wr
                _backward_step(loss_g, optimizers["model"], scaler)
            part, k = _loss_share(loss_g, ctx.world_size, n_glob) if dd else _loss_share(loss_g, 1, rgb.shape[0])
            total += part
            n += k
            bar.set_postfix(loss=f"{total / n:.4g}", val=f"{last_val:.4g}")
        if dd:
            total = qdist.all_reduce_sum(total)
        return total / max(n, 1)

    def validate() -> float:
        G.eval()
        vals = []
        dd = ctx.world_size > 1  # each rank validates its shard; the mean is over all frames
        batches = (_rank_batches(val_ds, cfg, 0, False, ctx) if dd
                   else ((b, None, None) for b in _loader(val_ds, cfg, 0, False)))
        with torch.inference_mode():
            for (rgb, _t, q, depth), mine, _ in batches:
                if dd and not mine:
                    continue
                rgb = rgb.to(dev).permute(0, 3, 1, 2).float()
                h, w = rgb.shape[-2:]
                out = G(pad_to_multiple(rgb, mult, "reflect"))[:, 0, :h, :w].float()
                qhat = target_to_q(out, power, scale).cpu().numpy()
                vs = [qfidelity(qh, qq, valid_mask(d, dt))["spearman"] for qh, qq, d in zip(qhat, q.numpy(), depth.numpy())]
                vals.extend(zip(mine, vs) if dd else vs)
        if dd:
            v = _gather_mean(vals)
            return v if math.isfinite(v) else 0.0
        vals = [v for v in vals if math.isfinite(v)]
        return float(np.mean(vals)) if vals else 0.0

    fp = _fingerprint("rgb2q", cfg, model_name=model_name, model_kwargs=kwargs, power=power, adversarial=bool(adversarial),
                      depth_threshold=dt, discriminator=dk, l1_weight=l1w, fm_weight=float(fm_weight),
                      vgg=bool(vgg is not None), vgg_weight=float(vgg_weight),
                      train=_names_hash(train_frames), val=_names_hash(val_frames))
    extra = {"task": "rgb2q", "q_power": power, "q_scale": float(scale), "adversarial": bool(adversarial),
             "depth_threshold": dt, "discriminator_kwargs": dk, "train_config": _normalise(asdict(cfg))}
    return _fit(out_dir, cfg, fp, model_name, kwargs, modules, optimizers, schedulers, scaler,
                train_epoch, validate, True, "spearman", extra)


__all__ = ["RGB2QDataset", "ReconDataset", "TrainConfig", "loss_for_metric", "phase_counts", "q_target_scale", "train_recon",
           "train_rgb2q"]
