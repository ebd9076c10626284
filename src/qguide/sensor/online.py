"""The Sampler's fast RGB -> pattern path and its sensor-loop stream (issue #30).

:meth:`Sampler.pattern <qguide.sensor.sampler.Sampler.pattern>` of the ``importance`` kind on a frame
larger than the training scale predicts Q-hat at the training scale, pre-blurs it there (the
sigma scaled to Q-hat's pixels) and resamples it bilinearly to the frame before Gaussian
sampling (paper Steps 3-4), as banded separable operators written straight into the sampling
kernel's workspace (:func:`qguide.patterns.resample.upsample_smooth`, cached per frame
geometry); no other full-resolution copy of Q-hat is formed.

:func:`stream` runs a sequence of frames through RGB -> pattern with the translator of frame
``t + 1`` in a worker thread while frame ``t`` is being sampled (the sampling kernel and PyTorch
both release the GIL), and reports per-frame latency percentiles (:class:`StreamStats`).

References
----------
Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022, Steps 3-4.
"""

from __future__ import annotations

import queue
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from qguide.core.errors import ConfigError


def fused_size(small: tuple[int, int], frame: tuple[int, int]) -> bool:
    """Whether Q-hat of shape ``small`` reaches ``frame`` by enlarging on both axes (the fused path)."""
    return small != frame and small[0] <= frame[0] and small[1] <= frame[1]


def importance_masks(q_small: np.ndarray, frame: tuple[int, int], budget: int, params: dict, constraints=None,
                     timings: dict | None = None) -> tuple[np.ndarray, dict]:
    """Importance patterns (Step 4 of the paper) from Q-hat at RGB2Q's resolution, (N, h, w).

    Q-hat blurred at its own resolution (``params["smoothing"]`` frame pixels, scaled to Q-hat's),
    resampled bilinearly to the frame, zero where the resampled Q-hat is 0
    (:func:`~qguide.patterns.resample.upsample_smooth_reference`), then
    :func:`~qguide.patterns.gaussian.gaussian_sampling` with ``sigma``, ``grid_fraction``,
    ``border``.

    Returns
    -------
    masks : ndarray (N, H, W) bool
        Exactly ``budget`` True each.
    timings : dict
        ``timings`` (RGB2Q's steps) with ``upsample`` grown by the fused map's seconds and
        ``sampling`` the kernel's.
    """
    from qguide.patterns.gaussian import gaussian_sampling_of
    from qguide.patterns.importance import check_smoothing
    from qguide.patterns.resample import upsample_smooth

    tm = dict(timings or {})
    smoothing = check_smoothing(float(params["smoothing"]), frame)
    out = np.empty((q_small.shape[0], *frame), dtype=bool)
    t_map = t_all = 0.0
    for i, q in enumerate(q_small):
        def fill(view, q=q):  # the map straight into the sampling kernel's workspace (no full-frame copy)
            nonlocal t_map
            t = time.perf_counter()
            upsample_smooth(q, frame, smoothing, out=view)
            t_map += time.perf_counter() - t

        t0 = time.perf_counter()
        out[i] = gaussian_sampling_of(fill, frame, budget, float(params["sigma"]),
                                      grid_fraction=float(params["grid_fraction"]), border=int(params["border"]),
                                      constraints=constraints)
        t_all += time.perf_counter() - t0
    t_smp = t_all - t_map
    tm["upsample"] = tm.get("upsample", 0.0) + t_map
    tm["sampling"] = t_smp
    return out, tm


# -------------------------------------------------------------------- streaming
def _percentiles(xs) -> dict[str, float]:
    a = np.asarray(xs, dtype=np.float64) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


@dataclass
class StreamStats:
    """Per-frame seconds of a :func:`stream`, by step; :meth:`summary` gives milliseconds.

    ``latency``: from the frame being taken from the iterator to its result being ready (the
    pattern, and with ``sense`` the dense depth). ``interval``: between consecutive results (the
    sustained frame time). ``rgb2q`` (the RGB resized to RGB2Q's size and its forward, in the
    worker thread with overlap), ``sampling`` (the map and Gaussian sampling after RGB2Q) and
    ``complete`` are the steps themselves.
    """

    latency: list[float] = field(default_factory=list)
    interval: list[float] = field(default_factory=list)
    rgb2q: list[float] = field(default_factory=list)
    sampling: list[float] = field(default_factory=list)
    complete: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, dict[str, float]]:
        """``{step: {"p50", "p95", "max"}}`` in milliseconds, for the steps that ran."""
        return {k: _percentiles(v) for k, v in vars(self).items() if v}


@dataclass
class StreamFrame:
    """One frame's result of :func:`stream`: its index, pattern, dense depth (with ``sense``), seconds,
    and with ``sense`` what completed it (``choice``: ``"network"``, ``"linear"`` or ``"blend"``; the
    network's weight in it: ``network_weight``), whether the self-check ran on it (``checked``) and,
    with a pattern check, its grid share (``grid_share``)."""

    index: int
    mask: np.ndarray
    dense: np.ndarray | None
    latency: float
    choice: str | None = None
    checked: bool = False
    grid_share: float | None = None
    network_weight: float | None = None


_END = object()


class _Ahead:
    """Takes frames from the iterator and runs RGB2Q on them one frame ahead, in a worker thread.

    The worker reads frame ``t + 1`` only once the consumer has taken frame ``t``: at most one
    frame waits, so a slow consumer gets the camera's newer frames rather than a backlog.
    """

    def __init__(self, frames, prepare: Callable, threaded: bool):
        self._it, self._prepare = iter(frames), prepare
        self._threaded = threaded
        if threaded:
            self._q: queue.Queue = queue.Queue(maxsize=1)
            self._taken = threading.Semaphore(0)
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._run, name="qguide-stream-rgb2q", daemon=True)
            self._thread.start()

    def _one(self):
        frame = next(self._it, _END)
        if frame is _END:
            return _END
        t = time.perf_counter()
        return t, *self._prepare(frame)

    def _run(self):
        while not self._stop.is_set():
            try:
                item = self._one()
            except BaseException as e:  # handed to the consumer, raised there
                item = e
            while not self._stop.is_set():
                try:
                    self._q.put(item, timeout=0.05)
                    break
                except queue.Full:
                    continue
            if item is _END or isinstance(item, BaseException):
                return
            while not self._stop.is_set() and not self._taken.acquire(timeout=0.05):
                continue

    def get(self):
        if self._threaded:
            item = self._q.get()
            self._taken.release()
        else:
            item = self._one()
        if isinstance(item, BaseException):
            raise item
        return item

    def close(self):
        if self._threaded:
            self._stop.set()
            self._thread.join()


class BackgroundChecks:
    """The self-checks of a sequence that run in the background (a :class:`SequenceCheck` with ``lag``).

    :meth:`start` begins frame ``index``'s check (in a worker thread, or at once with
    ``threaded=False``, as :func:`~qguide.sensor.simulate.simulate` replays a stream);
    :meth:`record_due` records, in frame order, every check whose frame is ``lag`` or more frames
    back, waiting for those still running. So each frame's completion depends on the same checks
    whether they ran in a thread or not.
    """

    def __init__(self, threaded: bool = True):
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="qguide-check") if threaded else None
        self._pending: list[tuple[int, Any]] = []

    def start(self, index: int, run: Callable[[], Any]) -> None:
        """Begin the check of frame ``index`` (``run() -> SelfCheck or None``)."""
        self._pending.append((int(index), run() if self._pool is None else self._pool.submit(run)))

    def record_due(self, check, index: int) -> None:
        """Record into ``check`` each pending check of a frame ``<= index - check.lag``, oldest first."""
        while self._pending and self._pending[0][0] + check.lag <= index:
            i, item = self._pending.pop(0)
            if isinstance(item, Future):
                item = item.result()  # waits if need be; a check that failed raises here, in the sequence's thread
            if item is not None:
                check.update(i, item)

    def close(self, check) -> None:
        """Record the checks still pending (the sequence's last frames; one that failed is dropped:
        no frame is left to use it) and stop the worker."""
        for i, item in self._pending:
            try:
                item = item.result() if isinstance(item, Future) else item
            except Exception:  # noqa: BLE001 - nothing depends on it any more
                continue
            if item is not None:
                check.update(i, item)
        self._pending = []
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


def complete_in_sequence(sampler, rgb: np.ndarray, sparse: np.ndarray, kind: str, index: int, check,
                         budget=None, background: BackgroundChecks | None = None) -> tuple[np.ndarray, bool]:
    """``(dense, checked)`` of frame ``index`` of a sequence (one (H, W, 3) frame and its samples).

    The sampler's own completion, or with ``check`` (a
    :class:`~qguide.sensor.selfcheck.SequenceCheck`; only for ``completion="auto"``) the
    self-check on the frames it is due, whose result it records, and its running decision on the
    others (one completion, with its running weight). With ``check.lag >= 1`` the checks after the
    warm-up go to ``background`` (:class:`BackgroundChecks`): the frame is completed with the
    running decision, and its check is recorded ``lag`` frames later. ``sampler.last_choice[0]``
    and ``sampler.last_weight[0]`` say what completed the frame.
    """
    if check is None or sampler.completion != "auto":
        return sampler.complete(rgb, sparse, kind=kind, budget=budget), sampler.completion == "auto"
    if check.lag > 0:
        if background is None:
            raise ConfigError("a SequenceCheck with lag >= 1 needs background= (BackgroundChecks)")
        background.record_due(check, index)
    if check.in_background(index):
        frame, samples = np.array(rgb, copy=True), np.array(sparse, dtype=np.float32, copy=True)
        background.start(index, lambda: sampler.check(frame, samples, kind=kind, budget=budget))
        return sampler.complete(rgb, sparse, kind=kind, budget=budget, completion=check.weight), True
    if check.due(index):
        dense = sampler.complete(rgb, sparse, kind=kind, budget=budget)
        if sampler.last_check[0] is not None:
            check.update(index, sampler.last_check[0])
        return dense, True
    return sampler.complete(rgb, sparse, kind=kind, budget=budget, completion=check.weight), False


def stream(sampler, frames: Iterable, budget, prepare: Callable, *, kind: str = "importance",
           sense: Callable | None = None, on_frame: Callable | None = None, overlap: bool = True,
           stats: StreamStats | None = None, check=None, pattern_check=None,
           **pattern_options) -> Iterator[StreamFrame]:
    """RGB -> pattern (-> dense depth) for a sequence of frames; see :meth:`Sampler.stream`.

    ``prepare(frame) -> (batch, pre)``: the checked (1, H, W, 3) frame and its ``_qhat_lowres``
    (or None), run in the worker thread with ``overlap``. ``check``: a
    :class:`~qguide.sensor.selfcheck.SequenceCheck`, or None to check every frame.
    ``pattern_check``: a :class:`~qguide.sensor.patterncheck.PatternCheck` (with ``sense``), or None.
    """
    stats = StreamStats() if stats is None else stats
    ahead = _Ahead(frames, prepare, overlap)
    background = BackgroundChecks(threaded=True) if check is not None and check.lag > 0 else None
    last, index = None, 0
    try:
        while True:
            item = ahead.get()
            if item is _END:
                return
            t_in, rgb, pre = item
            share, base = (pattern_check.shares_for(sampler, index, rgb.shape[1:3], budget, kind)
                           if pattern_check is not None else (None, None))
            mask = sampler._pattern_from(rgb, budget, pre, kind, grid_fraction=share, **pattern_options)[0]
            worker = sum(pre[1].values()) if pre is not None else 0.0  # RGB resized + RGB2Q's forward
            if pre is not None:
                stats.rgb2q.append(worker)
            stats.sampling.append(sum(sampler.timings.values()) - worker)
            dense, choice, checked, weight = None, None, False, None
            if sense is not None:
                t = time.perf_counter()
                sparse = sense(index, mask)
                dense, checked = complete_in_sequence(sampler, rgb[0], sparse, kind, index, check,
                                                      background=background)
                choice, weight = sampler.last_choice[0], sampler.last_weight[0]
                if share is not None and share == base:  # with the Q-hat its pattern used, not a second RGB2Q pass
                    pattern_check.measure(sampler, rgb[0], mask, np.asarray(sparse, dtype=np.float32), share,
                                          sampler._qhat(rgb, pre)[0])
                stats.complete.append(time.perf_counter() - t)
            ready = time.perf_counter()
            stats.latency.append(ready - t_in)
            if last is not None:
                stats.interval.append(ready - last)
            last = ready
            out = StreamFrame(index, mask, dense, ready - t_in, choice, checked, share, weight)
            if on_frame is not None:
                on_frame(out)
            yield out
            index += 1
    finally:
        ahead.close()
        if background is not None:
            background.close(check)
