"""Multi-process (multi-GPU, multi-node) execution with PyTorch's own distributed engine.

Launch any ``qguide`` command under ``torchrun`` (``torchrun --nproc_per_node N -m qguide.cli run
paper``); :func:`init_distributed` reads the torchrun environment (``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``LOCAL_WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``) and joins the process
group: NCCL for CUDA tensors (plus gloo for CPU objects) when the device is CUDA, gloo on CPU.
Without ``WORLD_SIZE`` (or with ``WORLD_SIZE=1``) everything runs as a single process and every
helper here is a no-op, so the same code runs unchanged in both cases.

* per-frame stages: :func:`shard` gives rank ``r`` the items ``i`` with ``i % world_size == r``;
* training: :class:`torch.nn.parallel.DistributedDataParallel` (see :mod:`qguide.training`);
  BatchNorm layers are synchronised across ranks (:func:`convert_sync_batchnorm`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Sequence

import torch
import torch.distributed as dist
from torch import nn

from qguide.core.errors import QGuideError


@dataclass
class DistContext:
    """Where this process stands in the job.

    Attributes
    ----------
    rank, world_size : int
        Global rank and number of processes.
    local_rank, local_world_size : int
        Rank and number of processes on this node.
    device : torch.device
        ``cuda:LOCAL_RANK`` when the job runs on CUDA, else ``cpu``.
    backend : str or None
        The process-group backend (None for a single process).
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1
    device: torch.device = torch.device("cpu")
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def barrier(self) -> None:
        barrier()

    def all_reduce_mean(self, x):
        return all_reduce_mean(x)

    def all_reduce_sum(self, x):
        return all_reduce_sum(x)

    def broadcast_object(self, obj: Any, src: int = 0) -> Any:
        return broadcast_object(obj, src)

    def shard(self, items: Sequence) -> list:
        return shard(items, self)


_CTX: DistContext | None = None
_OWNED = False  # True when init_distributed created the process group (cleanup destroys it)


def env_world_size() -> int:
    """``WORLD_SIZE`` of the torchrun environment (1 when absent)."""
    try:
        return int(os.environ.get("WORLD_SIZE", "1") or 1)
    except ValueError:
        return 1


def launched_distributed() -> bool:
    """Whether this process was started by torchrun (or similar) with more than one process."""
    return env_world_size() > 1


def _want_cuda(device) -> bool:
    name = str(device or "auto").lower()
    if name == "cpu":
        return False
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise QGuideError(f"device {device!r} requested but CUDA is not available (use --device cpu or auto)")
        return True
    return torch.cuda.is_available()


def init_distributed(device: str | torch.device = "auto", timeout_s: float | None = None) -> DistContext:
    """Join the torchrun job (or describe a single process); idempotent.

    Parameters
    ----------
    device : str
        ``"auto"`` (CUDA when available), ``"cpu"`` or ``"cuda"``: picks the backend (NCCL for
        CUDA tensors, gloo otherwise) and ``ctx.device`` (the local-rank GPU on CUDA).
    timeout_s : float, optional
        Collective timeout; default ``QGUIDE_DIST_TIMEOUT_S`` or 2 hours (ranks wait at barriers
        while rank 0 alone synthesises data or evaluates).
    """
    global _CTX, _OWNED
    if _CTX is not None:
        return _CTX
    ws = env_world_size()
    cuda = _want_cuda(device)
    if ws <= 1 and not (dist.is_available() and dist.is_initialized()):
        dev = torch.device("cuda") if cuda else torch.device("cpu")
        _CTX = DistContext(device=dev)
        return _CTX
    if not dist.is_available():
        raise QGuideError("WORLD_SIZE > 1 but this PyTorch build has no torch.distributed")
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if cuda:
        n = torch.cuda.device_count()
        if local_rank >= n:
            raise QGuideError(f"LOCAL_RANK {local_rank} but only {n} CUDA device(s) on this node; "
                              f"use --nproc_per_node <= {n}")
        torch.cuda.set_device(local_rank)
        dev = torch.device("cuda", local_rank)
    else:
        dev = torch.device("cpu")
    if not dist.is_initialized():
        backend = "cpu:gloo,cuda:nccl" if cuda else "gloo"
        import datetime

        if timeout_s is None:
            timeout_s = float(os.environ.get("QGUIDE_DIST_TIMEOUT_S", 7200))
        kw = {"timeout": datetime.timedelta(seconds=float(timeout_s))}
        if cuda:
            kw["device_id"] = dev
        try:
            dist.init_process_group(backend=backend, **kw)
        except TypeError:  # older torch without device_id
            kw.pop("device_id", None)
            dist.init_process_group(backend=backend, **kw)
        _OWNED = True
        import atexit

        atexit.register(_leave_at_exit)
    backend = str(dist.get_backend())
    _CTX = DistContext(rank=dist.get_rank(), world_size=dist.get_world_size(), local_rank=local_rank,
                       local_world_size=int(os.environ.get("LOCAL_WORLD_SIZE", dist.get_world_size())),
                       device=dev, backend=backend)
    return _CTX


def _leave_at_exit() -> None:
    if _OWNED and dist.is_available() and dist.is_initialized():
        try:
            dist.destroy_process_group()
        except Exception:  # pragma: no cover - best effort at interpreter exit
            pass


def get_context() -> DistContext:
    """The context of :func:`init_distributed`, initialising it (device ``auto``) if needed."""
    return _CTX if _CTX is not None else init_distributed()


def is_distributed() -> bool:
    return _CTX is not None and _CTX.world_size > 1


def cleanup(sync: bool = True) -> None:
    """Leave the process group (if :func:`init_distributed` joined it) and forget the context.

    ``sync``: wait for the other ranks first (skip it after an error, when they may be gone).
    """
    global _CTX, _OWNED
    if _OWNED and dist.is_available() and dist.is_initialized():
        try:
            if sync:
                dist.barrier()
        finally:
            dist.destroy_process_group()
    _CTX, _OWNED = None, False


def shard(items: Sequence, ctx: DistContext | None = None) -> list:
    """This rank's share of ``items``: item ``i`` goes to rank ``i % world_size`` (order kept)."""
    ctx = ctx or get_context()
    items = list(items)
    return items[ctx.rank::ctx.world_size] if ctx.world_size > 1 else items


def workers_per_rank(requested: int = 0, ctx: DistContext | None = None) -> int:
    """Worker processes for one rank's per-frame work: ``requested``, or (0) this node's cores
    divided among its ranks (at least 1), so N ranks on a node do not oversubscribe it."""
    from qguide.core.parallel import n_workers

    ctx = ctx or get_context()
    if int(requested) > 0:
        return int(requested)
    return max(1, n_workers(0) // max(1, ctx.local_world_size))


def barrier() -> None:
    if is_distributed():
        dist.barrier()


def _reduce_device() -> torch.device:
    # NCCL reduces CUDA tensors; gloo CPU ones ("cpu:gloo,cuda:nccl" picks by tensor device)
    return _CTX.device if _CTX is not None else torch.device("cpu")


def all_reduce_sum(x):
    """The sum over ranks of a number or tensor (float64 for Python numbers); ``x`` on one process."""
    if not is_distributed():
        return x
    if isinstance(x, torch.Tensor):
        t = x.detach().clone().to(_reduce_device())
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return t.to(x.device)
    t = torch.as_tensor(x, dtype=torch.float64, device=_reduce_device())
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    t = t.cpu()
    return t.item() if t.ndim == 0 else t.tolist()


def all_reduce_mean(x):
    """The mean over ranks of a number or tensor; ``x`` on one process."""
    if not is_distributed():
        return x
    s = all_reduce_sum(x)
    ws = _CTX.world_size
    if isinstance(s, torch.Tensor):
        return s / ws
    if isinstance(s, list):
        return [v / ws for v in s]
    return s / ws


def weighted_mean(total: float, count: float) -> float:
    """``sum(total) / sum(count)`` over ranks (NaN when the count is 0)."""
    t, c = all_reduce_sum([float(total), float(count)]) if is_distributed() else (total, count)
    return float(t) / float(c) if c else float("nan")


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """Rank ``src``'s ``obj`` on every rank (picklable objects)."""
    if not is_distributed():
        return obj
    box = [obj if _CTX.rank == src else None]
    dist.broadcast_object_list(box, src=src, device=torch.device("cpu") if _CTX.backend == "gloo" else None)
    return box[0]


def all_gather_object(obj: Any) -> list:
    """Every rank's ``obj``, in rank order."""
    if not is_distributed():
        return [obj]
    out = [None] * _CTX.world_size
    dist.all_gather_object(out, obj)
    return out


def any_rank(flag: bool) -> bool:
    """True when ``flag`` is true on at least one rank (used to fail all ranks together)."""
    if not is_distributed():
        return bool(flag)
    return bool(all_reduce_sum(1.0 if flag else 0.0) > 0)


# ------------------------------------------------------------------ local launcher (tests, benchmarks)
def free_port() -> int:
    """A TCP port free on this machine now (for ``MASTER_PORT``)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _local_entry(rank: int, fn, world_size: int, port: int, threads: int | None, args: tuple) -> None:
    os.environ.update({"RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world_size),
                       "LOCAL_WORLD_SIZE": str(world_size), "MASTER_ADDR": "127.0.0.1",
                       "MASTER_PORT": str(port)})
    if threads:
        os.environ["OMP_NUM_THREADS"] = str(threads)
        torch.set_num_threads(int(threads))
    try:
        fn(*args)
    finally:
        cleanup(sync=False)


def launch_local(fn, world_size: int, args: tuple = (), threads: int | None = 1, port: int | None = None) -> None:
    """Run ``fn(*args)`` in ``world_size`` spawned processes set up as torchrun would on one node.

    ``fn`` must be importable (a module-level function). Each process gets ``RANK`` /
    ``WORLD_SIZE`` / ``MASTER_PORT`` (a free port) and ``threads`` intra-op threads; an
    exception in any process is raised here. Equivalent to
    ``torchrun --standalone --nproc_per_node world_size``.
    """
    import torch.multiprocessing as tmp

    tmp.start_processes(_local_entry, args=(fn, int(world_size), int(port or free_port()), threads, tuple(args)),
                        nprocs=int(world_size), join=True, start_method="spawn")


# ------------------------------------------------------------------ synchronised BatchNorm
class _AllReduceSum(torch.autograd.Function):
    """Differentiable sum over ranks: the gradient of a rank's input is the sum of all ranks' output gradients."""

    @staticmethod
    def forward(ctx, x):
        y = x.clone()
        dist.all_reduce(y, op=dist.ReduceOp.SUM)
        return y

    @staticmethod
    def backward(ctx, g):
        g = g.contiguous().clone()
        dist.all_reduce(g, op=dist.ReduceOp.SUM)
        return g


class GlooSyncBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm whose training statistics are those of the global batch (all ranks), on CPU.

    ``torch.nn.SyncBatchNorm`` runs on GPUs only; this is the same computation for CPU tensors
    with gloo: per-channel sums and counts, then the centred sums of squares, are all-reduced
    with the differentiable :func:`torch.distributed.nn.functional.all_reduce`, so the
    gradient equals that of a single process holding the whole batch. Ranks with an empty
    share take part with zero counts. Eval mode and a single process behave as BatchNorm.
    The state dict is that of BatchNorm (checkpoints load into the plain network).
    """

    def _check_input_dim(self, input):
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D input)")

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        self._check_input_dim(input)
        if not (self.training and is_distributed()):
            return super().forward(input)
        dall_reduce = _AllReduceSum.apply
        c = input.shape[1]
        dims = [0] + list(range(2, input.dim()))
        shape = [1, c] + [1] * (input.dim() - 2)
        x = input.float() if input.dtype in (torch.float16, torch.bfloat16) else input
        n_local = x.numel() // c if c else 0
        s = torch.cat([x.sum(dims), x.new_full((1,), float(n_local))])
        s = dall_reduce(s)
        n = s[-1].detach()
        mean = s[:c] / n.clamp_min(1)
        sq = ((x - mean.view(shape)) ** 2).sum(dims)
        var = dall_reduce(sq) / n.clamp_min(1)
        if self.track_running_stats and self.running_mean is not None:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                if self.momentum is None:
                    f = 1.0 / float(self.num_batches_tracked)
                else:
                    f = float(self.momentum)
                nn_ = float(n)
                unbiased = var.detach() * (nn_ / max(nn_ - 1.0, 1.0))
                self.running_mean.mul_(1 - f).add_(mean.detach().to(self.running_mean.dtype), alpha=f)
                self.running_var.mul_(1 - f).add_(unbiased.to(self.running_var.dtype), alpha=f)
        y = (x - mean.view(shape)) * torch.rsqrt(var.view(shape) + self.eps)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y.to(input.dtype)


def _convert_gloo(module: nn.Module) -> nn.Module:
    out = module
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(module, GlooSyncBatchNorm):
        out = GlooSyncBatchNorm(module.num_features, module.eps, module.momentum, module.affine,
                                module.track_running_stats)
        if module.affine:
            with torch.no_grad():
                out.weight = module.weight
                out.bias = module.bias
        out.running_mean = module.running_mean
        out.running_var = module.running_var
        out.num_batches_tracked = module.num_batches_tracked
        out.training = module.training
    for name, child in module.named_children():
        out.add_module(name, _convert_gloo(child))
    return out


def convert_sync_batchnorm(module: nn.Module, ctx: DistContext | None = None) -> nn.Module:
    """Synchronise every BatchNorm layer across ranks when ``world_size > 1`` (else unchanged).

    CUDA: :meth:`torch.nn.SyncBatchNorm.convert_sync_batchnorm`; CPU: :class:`GlooSyncBatchNorm`.
    The parameters are kept (an optimizer built before the conversion stays valid).
    """
    ctx = ctx or get_context()
    if ctx.world_size <= 1:
        return module
    dev = next(iter(module.parameters()), torch.empty(0)).device
    if dev.type == "cpu":
        return _convert_gloo(module)
    return nn.SyncBatchNorm.convert_sync_batchnorm(module)


def wrap_ddp(module: nn.Module, ctx: DistContext | None = None, **kw) -> nn.Module:
    """``module`` in :class:`DistributedDataParallel` when ``world_size > 1`` (else ``module``).

    The wrapper keeps the module's ``pad_multiple`` (read by :func:`qguide.nets.forward_padded`).
    """
    ctx = ctx or get_context()
    if ctx.world_size <= 1:
        return module
    from torch.nn.parallel import DistributedDataParallel

    dev = next(iter(module.parameters()), torch.empty(0)).device
    ids = [dev] if dev.type == "cuda" else None
    ddp = DistributedDataParallel(module, device_ids=ids, output_device=dev if ids else None, **kw)
    if hasattr(module, "pad_multiple"):
        ddp.pad_multiple = module.pad_multiple
    return ddp


__all__ = [
    "DistContext",
    "GlooSyncBatchNorm",
    "all_gather_object",
    "all_reduce_mean",
    "all_reduce_sum",
    "any_rank",
    "barrier",
    "broadcast_object",
    "cleanup",
    "convert_sync_batchnorm",
    "get_context",
    "free_port",
    "init_distributed",
    "is_distributed",
    "launch_local",
    "launched_distributed",
    "shard",
    "weighted_mean",
    "workers_per_rank",
    "wrap_ddp",
]
