"""The one epoch / validation loop of every network: resume, checkpoints, early stop, plateau LR, DDP.

A task (:mod:`qguide.training.tasks`) supplies its networks, optimizers, datasets and two
methods, Lightning-style:

* ``training_step(batch, share) -> loss``: one optimisation step on this rank's share of a
  global batch (forward, loss, backward, optimizer steps), returning the step's loss;
* ``validation_step(batch) -> per-frame values`` of the validation metric.

:func:`fit` owns everything else: the seeded batches of an epoch and their split over ranks,
the epoch's mean loss, validation (each rank validates its shard, the mean is over all
frames), the learning-rate schedules (``ReduceLROnPlateau`` stepped on the validation metric
after each epoch; a per-step schedule such as :class:`WarmupCosine` set before every step),
early stopping, the checkpoints, ``log.csv``, ``done.json`` and
resuming from ``last.safetensors``.

Files of ``out_dir`` (rank 0 writes them; the other ranks wait at a barrier):

* ``best.safetensors`` + ``.json``: the weights of the best validation metric so far (for a
  task with ``validate_start = True`` the starting weights count too, as epoch 0);
* ``last.safetensors`` + ``.json`` and ``last.train.safetensors`` + ``.json``: the latest
  epoch's weights, and its optimizer, scheduler, epoch, history, RNG (and other networks')
  state;
* ``log.csv``: epoch, train loss, validation metric, learning rate, seconds;
* ``tb/``: the same curves as TensorBoard event files, with ``tensorboard = True`` and the
  ``tensorboard`` package installed (:func:`tensorboard_writer`);
* ``done.json``: written when the run is finished (the fingerprint, ``epochs_run``,
  ``best_epoch``, ``best_val_<metric>``, ``stopped_early``, ``best``).

Epochs are numbered from 1 everywhere a user sees them (the progress bar ``epoch 3/10``,
``log.csv``, the ``epoch`` of a checkpoint's sidecar, ``best_epoch`` of ``done.json``); epoch 0
is the starting weights, before any training step.

Every sidecar and ``done.json`` hold the run's *fingerprint*: the task, the model and its
kwargs, the data (hashes of the frame names), the task's options and the training settings
that change results (:data:`qguide.training.recipes.RESUMABLE` and inert ones left out).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from qguide.core import distributed as qdist
from qguide.core.atomic import read_json, write_json_atomic, write_text_atomic
from qguide.core.checkpoint import (
    load_train_state,
    load_weights,
    read_checkpoint_meta,
    resolve_device,
    save_checkpoint,
    sidecar_path,
    train_state_path,
)
from qguide.core.errors import ConfigError, QGuideError
from qguide.training.data import rank_batches
from qguide.training.recipes import RunSettings, TrainSettings, loop_fields


# ------------------------------------------------------------------ the device and precision
@dataclass
class TrainEnv:
    """Where a run trains: device, mixed precision, and the process group.

    Attributes
    ----------
    device : torch.device
        ``cuda:LOCAL_RANK`` for each rank of a CUDA job under ``torchrun``.
    amp : bool
        float16 autocast (CUDA only).
    scaler : torch.amp.GradScaler or None
        Gradient scaling with ``amp``.
    ctx : qguide.core.distributed.DistContext
    """

    device: torch.device
    amp: bool
    scaler: Any
    ctx: qdist.DistContext

    @classmethod
    def setup(cls, cfg) -> "TrainEnv":
        """Resolve ``cfg.device`` and join the process group (single process unless launched by torchrun)."""
        check_config(cfg)
        dev = resolve_device(cfg.device)
        ctx = qdist.init_distributed(cfg.device)
        if ctx.world_size > 1 and dev.type == "cuda":
            dev = ctx.device  # one GPU per rank: cuda:LOCAL_RANK
        use_amp = bool(cfg.amp) and dev.type == "cuda"
        scaler = torch.amp.GradScaler("cuda", enabled=use_amp) if use_amp else None
        return cls(dev, use_amp, scaler, ctx)

    @property
    def distributed(self) -> bool:
        return self.ctx.world_size > 1

    def autocast(self):
        """float16 autocast on the device when ``amp`` (else a no-op context)."""
        return torch.autocast(device_type=self.device.type, dtype=torch.float16, enabled=self.amp)

    def backward(self, loss: torch.Tensor) -> None:
        """Back-propagate ``loss`` (scaled with ``amp``), adding to the gradients already there."""
        (self.scaler.scale(loss) if self.scaler is not None else loss).backward()

    def step(self, opt: torch.optim.Optimizer) -> None:
        """Step ``opt`` on the accumulated gradients (unscaled and checked with ``amp``)."""
        if self.scaler is not None:
            self.scaler.step(opt)
            self.scaler.update()
        else:
            opt.step()

    def backward_step(self, loss: torch.Tensor, opt: torch.optim.Optimizer) -> None:
        """Zero the gradients, back-propagate ``loss`` (scaled with ``amp``) and step ``opt``."""
        opt.zero_grad(set_to_none=True)
        if self.scaler is not None:
            self.scaler.scale(loss).backward()
            self.scaler.step(opt)
            self.scaler.update()
        else:
            loss.backward()
            opt.step()

    @property
    def memory_format(self) -> torch.memory_format:
        """How the networks' weights (and so their activations) are laid out while they train.

        Channels-last on the CPU, where oneDNN's convolutions run faster on it (a training step
        of the demo's FusionNet 1.2x, its forward 1.5x, on 2 cores of an AMD EPYC); contiguous on
        CUDA, as before. Checkpoints are written contiguous either way, so this changes no file
        format, only the order of float sums inside a convolution.
        """
        return torch.channels_last if self.device.type == "cpu" else torch.contiguous_format

    def place(self, module: torch.nn.Module) -> torch.nn.Module:
        """``module`` on the device, its 4-D weights in :attr:`memory_format`."""
        return module.to(self.device, memory_format=self.memory_format)

    def wrap(self, module: torch.nn.Module) -> torch.nn.Module:
        """``module`` with synchronised BatchNorm in DistributedDataParallel under torchrun (else as is)."""
        return qdist.wrap_ddp(qdist.convert_sync_batchnorm(module, self.ctx), self.ctx)


def check_config(cfg) -> None:
    """Raise ConfigError unless ``cfg`` holds training settings and seed, device, progress."""
    if not isinstance(cfg, TrainSettings) or not isinstance(cfg, RunSettings):
        raise ConfigError(f"cfg must be a TrainConfig or RGB2QConfig (training settings with seed, device and "
                          f"progress), got {type(cfg).__name__}")


@dataclass(frozen=True)
class Share:
    """This rank's part of one global batch.

    Attributes
    ----------
    world_size : int
    local : list of int or None
        The global batch's items this rank holds (None in one process, where it holds all).
    total : int
        Items in the global batch.
    """

    world_size: int
    local: list | None
    total: int

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def empty(self) -> bool:
        """True for a rank with no item of a short last batch (it still joins the collectives)."""
        return self.distributed and not self.local

    @property
    def weight(self) -> float:
        """``W x local items / global items``: a rank's mean over its items times this, averaged over
        ranks by DDP, is the mean over the global batch (1 in one process)."""
        return self.world_size * len(self.local) / self.total if self.distributed else 1.0


class Task(Protocol):
    """What :func:`fit` needs of a task (see :class:`qguide.training.tasks.ReconTask`)."""

    env: TrainEnv
    label: str  # progress-bar label
    metric_name: str  # the validation metric, in ``log.csv``, ``done.json`` and the sidecars
    higher_better: bool
    empty_value: float  # the validation value when no frame gives a finite one
    model_name: str
    model_kwargs: dict
    modules: dict  # "model" (checkpointed weights) and any other network (training state)
    optimizers: dict
    schedulers: dict
    train_data: Dataset
    val_data: Dataset
    fingerprint: dict
    extra: dict
    # optional: ``validate_start = True`` makes the starting weights a candidate best (epoch 0)

    def training_step(self, batch: tuple, share: Share) -> torch.Tensor: ...

    def validation_step(self, batch: tuple) -> list[float]: ...


# ------------------------------------------------------------------ schedules
class WarmupCosine:
    """Linear warm-up then cosine decay of an optimizer's learning rate, set before every step.

    Step ``k`` of ``K = epochs * steps_per_epoch`` (``W`` warm-up steps) gets
    ``lr * (k + 1) / W`` while ``k < W``, then
    ``min_lr + (lr - min_lr) * (1 + cos(pi * (k - W) / (K - W))) / 2``.

    The rate is a function of the position (epoch, step) alone, so the scheduler has no state
    to save: a resumed run sets the same rates as an uninterrupted one. :func:`fit` calls
    :meth:`set_position` before every training step and never steps it on the validation
    metric (``per_step = True``).
    """

    per_step = True

    def __init__(self, optimizer, lr: float, epochs: int, steps_per_epoch: int, warmup_epochs: float = 1.0,
                 min_lr: float = 0.0):
        self.optimizer = optimizer
        self.lr, self.min_lr = float(lr), min(float(min_lr), float(lr))
        self.steps_per_epoch = max(1, int(steps_per_epoch))
        self.total = max(1, int(epochs) * self.steps_per_epoch)
        self.warmup = min(self.total, int(round(float(warmup_epochs) * self.steps_per_epoch)))
        self.set_position(0, 0)

    def rate(self, step: int) -> float:
        """The learning rate of global step ``step`` (0-based)."""
        k = int(step)
        if k < self.warmup:
            return self.lr * (k + 1) / self.warmup
        span = max(1, self.total - self.warmup)
        t = min(1.0, (k - self.warmup) / span)
        return self.min_lr + (self.lr - self.min_lr) * 0.5 * (1.0 + math.cos(math.pi * t))

    def set_position(self, epoch: int, step: int) -> None:
        """Set the rate of step ``step`` of epoch ``epoch``."""
        lr = self.rate(int(epoch) * self.steps_per_epoch + int(step))
        for g in self.optimizer.param_groups:
            g["lr"] = lr

    def step(self, *_args) -> None:  # per-step: nothing happens at the end of an epoch
        return None

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        return None


def _per_step(scheduler) -> bool:
    return bool(getattr(scheduler, "per_step", False))


# ------------------------------------------------------------------ fingerprints
def names_hash(frames: Sequence) -> str:
    """A short hash of the frames' names (the data part of a fingerprint)."""
    names = getattr(frames, "names", None)
    if names is None:
        names = [f.name for f in frames]
    return hashlib.sha256("\x1f".join(names).encode()).hexdigest()[:16]


def normalise(obj):
    """``obj`` as it reads back from JSON (tuples as lists, paths as strings)."""
    return json.loads(json.dumps(obj, default=str))


def fingerprint(kind: str, cfg, settings: dict | None = None, **items) -> dict:
    """The run's fingerprint: ``kind``, the loop settings of ``cfg`` (+ ``settings``) and ``items``."""
    c = {k: getattr(cfg, k) for k in loop_fields()}
    c.update(settings or {})
    return normalise({"kind": kind, "config": c, **items})


def config_record(cfg) -> dict:
    """Every setting of ``cfg`` (stored in the sidecars as ``train_config``)."""
    return normalise(asdict(cfg))


# ------------------------------------------------------------------ the loop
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


def tensorboard_writer(out_dir, purge_step: int | None = None):
    """A TensorBoard ``SummaryWriter`` on ``out_dir/tb``, or None without ``torch.utils.tensorboard``.

    Parameters
    ----------
    out_dir : path
        The training folder.
    purge_step : int, optional
        Events of earlier writers at this step or later are discarded by TensorBoard (a resumed
        run rewrites its curve from there).

    Returns
    -------
    SummaryWriter or None
        None when ``torch.utils.tensorboard`` cannot be imported (it needs the ``tensorboard``
        package, which qguide does not install).
    """
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    kw = {} if purge_step is None else {"purge_step": int(purge_step)}
    return SummaryWriter(log_dir=str(Path(out_dir) / "tb"), **kw)


def log_tensorboard(writer, row: dict, metric_name: str) -> None:
    """One epoch of ``log.csv`` as TensorBoard scalars, at global step = the epoch (from 1)."""
    step = int(row["epoch"])
    writer.add_scalar("train/loss", float(row["train_loss"]), step)
    writer.add_scalar(f"validation/{metric_name}", float(row["val"]), step)
    writer.add_scalar("train/lr", float(row["lr"]), step)
    writer.add_scalar("train/seconds", float(row["seconds"]), step)
    writer.flush()


def _loss_share(loss, world_size: int, count: int) -> tuple[float, int]:
    """This step's contribution to an epoch's mean loss: ``(loss / world_size * count, count)``.

    Under DDP every rank's loss is already weighted to the global batch (``count`` samples over
    all ranks), so a rank adds its ``1 / world_size`` share; in one process ``world_size`` is 1
    and ``count`` the batch.
    """
    return float(loss.detach()) / world_size * count, count


def _gather_mean(pairs: list[tuple[int, float]]) -> float:
    """Mean of the finite per-frame values of all ranks (each validated its shard), in frame order.

    The same number as a single process computes over the whole validation set: the
    frame-count weighted mean of the ranks' means.
    """
    allp = sorted(p for part in qdist.all_gather_object(pairs) for p in part)
    vals = [v for _, v in allp if math.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def _bar(batches, cfg, desc, total=None):
    from tqdm.auto import tqdm

    return tqdm(batches, desc=desc, total=total, unit="batch",
                disable=not cfg.progress or not qdist.get_context().is_main, leave=False, dynamic_ncols=True)


def train_epoch(task: Task, cfg, epoch: int, last_val: float) -> float:
    """One epoch of ``task.training_step`` over the seeded global batches; returns the mean loss.

    The mean is over the epoch's samples (each step's loss weighted by its global batch), the
    same number on any world size.
    """
    for m in task.modules.values():
        m.train()
    task.train_data.epoch = epoch
    ctx = task.env.ctx
    total, n = 0.0, 0
    batches = rank_batches(task.train_data, cfg.batch_size, cfg.seed, epoch, True, cfg.num_workers,
                           ctx.rank, ctx.world_size)
    n_batches = math.ceil(len(task.train_data) / cfg.batch_size)  # global_batches' count
    bar = _bar(batches, cfg, f"{task.label} epoch {epoch + 1}/{cfg.epochs}", total=n_batches)
    per_step = [s for s in task.schedulers.values() if _per_step(s)]
    for i, (batch, local, n_glob) in enumerate(bar):
        for s in per_step:
            s.set_position(epoch, i)
        loss = task.training_step(batch, Share(ctx.world_size, local, n_glob))
        part, k = _loss_share(loss, ctx.world_size, n_glob)
        total += part
        n += k
        bar.set_postfix(loss=f"{total / n:.4g}", **({"val": f"{last_val:.4g}"} if math.isfinite(last_val) else {}))
    if ctx.world_size > 1:
        total = qdist.all_reduce_sum(total)
    return total / max(n, 1)


def validate(task: Task, cfg) -> float:
    """The mean of ``task.validation_step``'s finite per-frame values over all validation frames.

    Each rank validates its shard of the frames (``task.empty_value`` when none is finite).
    """
    task.modules["model"].eval()
    ctx = task.env.ctx
    dd = ctx.world_size > 1
    vals: list = []
    batches = rank_batches(task.val_data, cfg.batch_size, cfg.seed, 0, False, cfg.num_workers, ctx.rank,
                           ctx.world_size)
    with torch.inference_mode():
        for batch, local, _ in batches:
            if dd and not local:
                continue
            vs = task.validation_step(batch)
            vals.extend(zip(local, vs) if dd else vs)
    if dd:
        v = _gather_mean(vals)
    else:
        finite = [v for v in vals if math.isfinite(v)]
        v = float(np.mean(finite)) if finite else float("nan")
    return v if math.isfinite(v) else task.empty_value


def is_done(out_dir, fingerprint: dict, epochs: int) -> bool:
    """Whether ``out_dir`` holds a finished run of ``fingerprint`` for ``epochs`` epochs.

    Finished: ``done.json`` holds the same fingerprint, and the run stopped early or ran at
    least ``epochs`` epochs, and ``best.safetensors`` exists. A ``done.json`` of another
    fingerprint raises ConfigError.
    """
    out_dir = Path(out_dir)
    done_path = out_dir / "done.json"
    if not done_path.is_file():
        return False
    d = read_json(done_path)
    if d.get("fingerprint") != fingerprint:
        raise ConfigError(f"{out_dir}: holds a finished run with a different configuration; use another output folder")
    finished = d.get("stopped_early") or int(d.get("epochs_run", 0)) >= int(epochs)
    return bool(finished) and (out_dir / "best.safetensors").is_file()


def _resume(task: Task, out_dir: Path, last_path: Path) -> tuple | None:
    """Load ``last``'s weights and training state into ``task``; returns ``(start, best, best_epoch, bad, history)``,
    or None (start afresh, with a warning) when the two files are of different epochs (a save interrupted
    between its two renames)."""
    fp, modules = task.fingerprint, task.modules
    meta = read_checkpoint_meta(last_path)
    if meta["extra"].get("fingerprint") != fp:
        raise ConfigError(f"{out_dir}: holds a run with a different configuration (model, data, pattern or "
                          f"training settings); use another output folder or delete it")
    ts = load_train_state(last_path)
    st = ts["state"]
    if int(st["epoch"]) + 1 != int(meta["extra"].get("epoch", -1)):
        # killed between the two renames of an epoch's checkpoint: the pair is of two epochs and
        # neither can go on; training restarts from its first epoch, which is deterministic, so
        # the rerun gives the uninterrupted run's result (it only costs the epochs done)
        warnings.warn(f"{train_state_path(last_path)}: training state (epoch {int(st['epoch']) + 1}) does not match "
                      f"{last_path.name} (epoch {meta['extra'].get('epoch')}), an interrupted save; training "
                      f"restarts from epoch 1", RuntimeWarning, stacklevel=2)
        return None
    load_weights(last_path, modules["model"])
    for k, m in modules.items():
        if k != "model":
            m.load_state_dict(st["modules"][k])
    for k, o in task.optimizers.items():
        o.load_state_dict(ts["optimizer"][k])
    for k, s in task.schedulers.items():
        s.load_state_dict(ts["scheduler"][k])
    scaler = task.env.scaler
    if scaler is not None and st.get("scaler"):
        scaler.load_state_dict(st["scaler"])
    _set_rng_state(st["rng"])
    return int(st["epoch"]) + 1, st["best"], int(st["best_epoch"]), int(st["bad"]), st["history"]


def _validate_start(task: Task, cfg, best_path: Path) -> tuple:
    """Validate the starting weights as epoch 0 (saved as ``best`` when finite); returns ``(best, best_epoch)``."""
    # the starting weights are a candidate too (a network that starts at linear interpolation,
    # or from DepthReconRand's weights): training can then only improve on them
    ctx = task.env.ctx
    val0 = float(validate(task, cfg))
    if not math.isfinite(val0):
        return None, -1
    if ctx.is_main:
        save_checkpoint(best_path, task.modules["model"], task.model_name, task.model_kwargs,
                        extra={**task.extra, "fingerprint": task.fingerprint, "epoch": 0,
                               f"val_{task.metric_name}": val0})
    ctx.barrier()
    return val0, 0


def _step_epoch_schedulers(task: Task, val: float) -> None:
    """Step the per-epoch schedulers on the validation metric (a non-finite one counts as the worst)."""
    for s in task.schedulers.values():
        if not _per_step(s):
            s.step(val if math.isfinite(val) else (-math.inf if task.higher_better else math.inf))


def _save_epoch(task: Task, out_dir: Path, ex: dict, improved: bool, state: dict) -> None:
    """Rank 0's checkpoints of an epoch: ``best`` when it improved (or is missing), ``last`` with its training state."""
    model = task.modules["model"]
    best_path = out_dir / "best.safetensors"
    if improved or not best_path.is_file():
        save_checkpoint(best_path, model, task.model_name, task.model_kwargs, extra=ex)
    state = {**state, "rng": _rng_state(), "scaler": task.env.scaler.state_dict() if task.env.scaler is not None else {},
             "modules": {k: m.state_dict() for k, m in task.modules.items() if k != "model"}}
    save_checkpoint(out_dir / "last.safetensors", model, task.model_name, task.model_kwargs, extra=ex,
                    optimizer=task.optimizers, scheduler=task.schedulers, state=state)


def _log_epoch(cfg, out_dir: Path, history: list[dict], metric_name: str, tb, tb_tried: bool, resumed: bool) -> tuple:
    """Rank 0's ``log.csv`` and TensorBoard rows of an epoch; returns the writer and whether one was tried."""
    _write_log(out_dir, history, metric_name)
    if not tb_tried and getattr(cfg, "tensorboard", False):
        # opened at the first epoch of this call; a resumed run writes its whole history
        # again (TensorBoard drops the earlier writer's events from step 1 on)
        tb_tried, new = True, history
        tb = tensorboard_writer(out_dir, purge_step=1 if resumed else None)
    else:
        new = history[-1:]
    if tb is not None:
        for row in new:
            log_tensorboard(tb, row, metric_name)
    return tb, tb_tried


def fit(task: Task, cfg, out_dir) -> Path:
    """Train ``task`` for up to ``cfg.epochs`` epochs in ``out_dir``; returns ``out_dir/best.safetensors``.

    Parameters
    ----------
    task : Task
        Networks, optimizers, schedulers, data and the two steps.
    cfg : TrainConfig or RGB2QConfig
        ``epochs``, ``batch_size``, ``patience``, ``seed``, ``num_workers``, ``progress`` are
        read here.
    out_dir : path

    Returns
    -------
    Path
        The best checkpoint.

    Raises
    ------
    ConfigError
        ``out_dir`` holds a run of another fingerprint.
    QGuideError
        ``last.safetensors`` and its training state disagree (a torn write).

    Notes
    -----
    A rerun returns at once when :func:`is_done`; otherwise it resumes from ``last`` (the
    epoch after the last one saved, with the optimizer, scheduler, early-stopping and RNG
    state), so that 1 + 1 epochs give the weights of 2 epochs bit for bit on CPU.
    """
    out_dir = Path(out_dir)
    ctx = task.env.ctx  # under torchrun: rank 0 writes every file, the other ranks wait at barriers
    if ctx.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
    ctx.barrier()
    best_path, last_path, fp = out_dir / "best.safetensors", out_dir / "last.safetensors", task.fingerprint
    if is_done(out_dir, fp, cfg.epochs):
        return best_path
    start, best, best_epoch, bad, history, stopped = 0, None, -1, 0, [], False
    resumed = _resume(task, out_dir, last_path) if last_path.is_file() and sidecar_path(last_path).is_file() else None
    if resumed is not None:
        start, best, best_epoch, bad, history = resumed
        stopped = bad >= cfg.patience
    metric_name, higher_better = task.metric_name, task.higher_better
    if start == 0 and best is None and getattr(task, "validate_start", False):
        best, best_epoch = _validate_start(task, cfg, best_path)
    last_val = history[-1]["val"] if history else (best if best is not None else float("nan"))
    tb, tb_tried = None, False  # the TensorBoard writer (rank 0, cfg.tensorboard)
    for epoch in range(start, cfg.epochs):
        if stopped:
            break
        t0 = time.perf_counter()
        train_loss = float(train_epoch(task, cfg, epoch, last_val))
        val = last_val = float(validate(task, cfg))
        _step_epoch_schedulers(task, val)
        improved = math.isfinite(val) and (best is None or (val > best if higher_better else val < best))
        if improved:
            best, best_epoch, bad = val, epoch + 1, 0
        else:
            bad += 1
        lr = float(next(iter(task.optimizers.values())).param_groups[0]["lr"])
        history.append({"epoch": epoch + 1, "train_loss": train_loss, "val": val, "lr": lr,
                        "seconds": time.perf_counter() - t0})
        if ctx.is_main:
            ex = {**task.extra, "fingerprint": fp, "epoch": epoch + 1, f"val_{metric_name}": val}
            state = {"epoch": epoch, "best": best, "best_epoch": best_epoch, "bad": bad, "history": history}
            _save_epoch(task, out_dir, ex, improved, state)
            tb, tb_tried = _log_epoch(cfg, out_dir, history, metric_name, tb, tb_tried, bool(start))
        ctx.barrier()
        if bad >= cfg.patience:
            stopped = True
            break
    if tb is not None:
        tb.close()
    if ctx.is_main:
        write_json_atomic(out_dir / "done.json", {
            "fingerprint": fp, "epochs_run": history[-1]["epoch"] if history else 0, "best_epoch": best_epoch,
            f"best_val_{metric_name}": best, "stopped_early": bool(stopped), "best": best_path.name})
    ctx.barrier()
    return best_path


__all__ = ["Share", "Task", "TrainEnv", "WarmupCosine", "check_config", "fingerprint", "fit", "is_done",
           "log_tensorboard", "names_hash", "tensorboard_writer", "train_epoch", "validate"]
