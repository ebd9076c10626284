"""Q maps: the per-pixel expected error of a predictor under random sampling (paper Step 2).

``Q = (1/J) sum_j q(y, P(RGB, s_r^j))`` (Eq. 5), computed by :func:`compute_qmap` exactly as
Algorithm 1: J uniform random patterns of B samples, the predictor's reconstruction from each,
the pointwise error term q of the chosen metric accumulated per pixel, Q set to 0 where
``y > DT`` (or y has no ground truth), divided by J.

Details the paper leaves out, as the reference code does them: the random patterns are drawn
inside the valid region ``0 < y <= DT`` (a sample beyond DT would return nothing anyway), q is
accumulated only there, and for RMSE the squared error is accumulated (no root).
"""

from __future__ import annotations

import numbers

import numpy as np

from qguide.data.frame import valid_mask
from qguide.core.errors import ConfigError, ConfigTypeError, DataError
from qguide.metrics import get_metric
from qguide.patterns._checks import check_budget


# ---------------------------------------------------------------- argument checks
def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def _check_count(value, name: str) -> int:
    """An integer >= 1 (J, batch_size)."""
    if not _is_int(value):
        raise ConfigTypeError(f"{name} must be a positive integer, got {value!r}")
    if value < 1:
        raise ConfigError(f"{name} must be a positive integer (>= 1), got {value!r}")
    return int(value)


def _check_threshold(depth_threshold) -> float:
    if isinstance(depth_threshold, (bool, np.bool_)) or not isinstance(depth_threshold, numbers.Real):
        raise ConfigTypeError(f"depth_threshold must be a number of metres, got {depth_threshold!r}")
    dt = float(depth_threshold)
    if not dt > 0:  # also NaN
        raise ConfigError(f"depth_threshold must be > 0 metres, got {depth_threshold!r}")
    return dt


def _check_depth(depth, name: str = "depth") -> np.ndarray:
    """Depth in metres as float32; 0 and NaN mean "no measurement", negative or infinite raise."""
    d = np.asarray(depth)
    if not (np.issubdtype(d.dtype, np.floating) or np.issubdtype(d.dtype, np.integer)):
        raise ConfigTypeError(f"{name} must be a real numeric array of metres, got dtype {d.dtype}")
    d = d.astype(np.float32, copy=False)
    with np.errstate(invalid="ignore"):
        neg = d < 0
    if neg.any():
        raise DataError(f"{name} holds {int(neg.sum())} negative values (0 or NaN mean no measurement)")
    inf = np.isinf(d)
    if inf.any():
        raise DataError(f"{name} holds {int(inf.sum())} infinite values (0 or NaN mean no measurement)")
    return d


def _check_rng(rng) -> np.random.Generator:
    """A Generator as is, an integer seed >= 0 or a SeedSequence through ``default_rng``."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None:
        raise ConfigTypeError("rng must be a numpy Generator or an integer seed, got None "
                              "(Q maps take an explicit seed so that they are reproducible)")
    if isinstance(rng, np.random.SeedSequence):
        return np.random.default_rng(rng)
    if not _is_int(rng):
        raise ConfigTypeError(f"rng must be a numpy Generator or an integer seed, got {type(rng).__name__}")
    if rng < 0:
        raise ConfigError(f"rng seed must be >= 0, got {rng}")
    return np.random.default_rng(int(rng))


def sparse_from_mask(depth: np.ndarray, mask: np.ndarray, depth_threshold: float) -> np.ndarray:
    """What a sensor returns for pattern ``mask``: depth at samples with ``0 < y <= DT``, else 0.

    Parameters
    ----------
    depth : ndarray (..., H, W)
        Ground-truth depth in metres (0/NaN = none).
    mask : ndarray of bool, broadcastable to ``depth``
        The sampling pattern.
    depth_threshold : float
        DT: samples beyond it return nothing (paper Sec. 3.3).

    Returns
    -------
    ndarray of float32, the broadcast shape of ``depth`` and ``mask``
        Metres at the samples that return, 0 elsewhere.

    Raises
    ------
    ConfigTypeError
        ``mask`` is not boolean, ``depth`` is not numeric, DT is not a number.
    ConfigError
        ``mask`` and ``depth`` do not broadcast, DT is not > 0.
    DataError
        ``depth`` holds negative or infinite values.

    Examples
    --------
    >>> sparse_from_mask(np.array([[5.0, 150.0]]), np.array([[True, True]]), 100.0)
    array([[5., 0.]], dtype=float32)
    """
    dt = _check_threshold(depth_threshold)
    depth = _check_depth(depth)
    mask = np.asarray(mask)
    if mask.dtype != np.bool_:
        raise ConfigTypeError(f"mask must be a boolean array, got dtype {mask.dtype}")
    try:
        np.broadcast_shapes(depth.shape, mask.shape)
    except ValueError:
        raise ConfigError(f"mask {mask.shape} does not broadcast to depth {depth.shape}") from None
    return _sparse(depth, mask, dt)


def _sparse(depth: np.ndarray, mask: np.ndarray, dt: float) -> np.ndarray:
    """:func:`sparse_from_mask` without the checks (inside Algorithm 1's loop)."""
    ok = mask & valid_mask(depth, dt)
    return np.where(ok, np.nan_to_num(depth, nan=0.0), 0.0).astype(np.float32)


def _prepare_frame(rgb, depth, budget, J, depth_threshold, region, batch_size):
    """Checks shared by both versions of Algorithm 1: (rgb, depth, valid mask, candidate flat indices)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise DataError(f"rgb must be an (H, W, 3) image, got shape {rgb.shape}")
    if rgb.dtype != np.uint8:
        raise ConfigTypeError(f"rgb must be uint8, got dtype {rgb.dtype}")
    depth = _check_depth(depth)
    if depth.ndim != 2:
        raise DataError(f"depth must be an (H, W) map, got shape {depth.shape}")
    if rgb.shape[:2] != depth.shape:
        raise DataError(f"RGB is {rgb.shape[:2]} but depth is {depth.shape}")
    if depth.size == 0:
        raise DataError(f"the frame is empty ({depth.shape[0]}x{depth.shape[1]} pixels)")
    _check_count(J, "J (number of random patterns)")
    _check_count(batch_size, "batch_size")
    dt = _check_threshold(depth_threshold)
    if not isinstance(region, str) or region not in ("valid", "frame"):
        raise ConfigError(f"unknown Q-map sampling region {region!r}; expected 'valid' or 'frame'")
    valid = valid_mask(depth, dt)
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise DataError(f"no valid pixel (0 < depth <= {depth_threshold} m) in the frame")
    h, w = depth.shape
    if region == "valid":
        check_budget(budget, (h, w), region_size=n_valid)
        return rgb, depth, valid, np.flatnonzero(valid)
    check_budget(budget, (h, w))
    return rgb, depth, valid, np.arange(h * w)


def _check_prediction(pred, n: int, h: int, w: int) -> np.ndarray:
    pred = np.asarray(pred)
    if pred.shape != (n, h, w):
        raise ConfigError(f"the predictor returned shape {pred.shape} for a batch of {n} frames of {h}x{w}; "
                          f"expected {(n, h, w)}")
    return pred


def _check_host_args(predictor, metric: str, rng, dtype) -> tuple:
    """Check :func:`compute_qmap`'s predictor, metric, rng and dtype; returns the metric and the Generator."""
    if not callable(getattr(predictor, "predict", None)):
        raise ConfigTypeError(f"predictor must have a predict(rgb, sparse) method, got {type(predictor).__name__}")
    m = get_metric(metric)
    rng = _check_rng(rng)
    if np.dtype(dtype) not in (np.float64, np.float32):
        raise ConfigError(f"dtype must be float64 or float32, got {dtype!r}")
    return m, rng


def _accumulate_q(predictor, m, rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray, cand: np.ndarray,
                  budget: int, J: int, dt: float, rng, batch_size: int, dtype) -> np.ndarray:
    """Steps 2-4 of Algorithm 1 on the host: the sum over J random patterns of q at the valid pixels."""
    h, w = depth.shape
    y_valid = depth[valid].astype(np.float64)
    acc = np.zeros(int(valid.sum()), dtype=dtype)
    done = 0
    while done < J:
        n = min(batch_size, J - done)
        masks = np.zeros((n, h * w), dtype=bool)
        for i in range(n):
            masks[i, cand[rng.choice(cand.size, size=budget, replace=False)]] = True
        masks = masks.reshape(n, h, w)
        sparse = _sparse(depth[None], masks, dt)
        pred = _check_prediction(predictor.predict(np.broadcast_to(rgb, (n, h, w, 3)), sparse), n, h, w)
        for i in range(n):
            acc += m.pointwise(y_valid, pred[i][valid].astype(np.float64)).astype(dtype)
        done += n
    return acc


def compute_qmap(
    predictor,
    rgb: np.ndarray,
    depth: np.ndarray,
    budget: int,
    J: int = 100,
    metric: str = "rmse",
    depth_threshold: float = 100.0,
    rng=None,
    batch_size: int = 8,
    region: str = "valid",
    dtype=np.float64,
) -> np.ndarray:
    """Algorithm 1 of the paper: the Q map of one frame.

    Parameters
    ----------
    predictor : qguide.predictors.Predictor
        P; called on batches of ``batch_size`` sparse inputs.
    rgb : ndarray, shape (H, W, 3), uint8
    depth : ndarray, shape (H, W), float32
        Ground truth y in metres; 0 or NaN = no measurement. Negative or infinite values are
        an error.
    budget : int
        B, samples per random pattern (at most the number of pixels of the sampling region).
    J : int
        Number of random patterns (the paper uses 100), >= 1. Memory does not grow with J:
        patterns are drawn, predicted and accumulated ``batch_size`` at a time.
    metric : str
        Name of a registered metric (its pointwise term q is accumulated).
    depth_threshold : float
        DT in metres (> 0).
    rng : numpy.random.Generator or int
        Explicit source of randomness for the J patterns (a Generator, an integer seed >= 0 or
        a ``SeedSequence``). Required: ``None`` raises, so that every Q map is reproducible.
    batch_size : int
        Patterns per predictor call (>= 1).
    region : {"valid", "frame"}
        Draw patterns inside ``0 < y <= DT`` (the reference) or over the whole frame (samples
        beyond DT then return nothing).
    dtype : {numpy.float64, numpy.float32}
        Accumulator precision.

    Returns
    -------
    ndarray, shape (H, W), float32
        Q; finite, exactly 0 where y is invalid or beyond DT.

    Raises
    ------
    DataError
        Bad frame: rgb not (H, W, 3), sizes differ, empty frame, negative or infinite depth, no
        valid pixel, or a Q map that is not finite (the predictor returned NaN/inf, or q
        overflows float32).
    ConfigError
        Bad budget (< 1 or larger than the region), J, batch_size, depth_threshold, region,
        metric or dtype, or a predictor output of the wrong shape.
    ConfigTypeError
        An argument of the wrong type (``rng=None``, a float J, non-uint8 rgb, a predictor
        without ``predict``); a ConfigError and a TypeError.

    Examples
    --------
    >>> from qguide.predictors import create_predictor
    >>> y = np.full((8, 8), 5.0, np.float32)
    >>> q = compute_qmap(create_predictor("linear"), np.zeros((8, 8, 3), np.uint8), y, 4, J=3, rng=0)
    >>> q.shape, float(q.max())
    ((8, 8), 0.0)
    """
    m, rng = _check_host_args(predictor, metric, rng, dtype)
    rgb, depth, valid, cand = _prepare_frame(rgb, depth, budget, J, depth_threshold, region, batch_size)
    acc = _accumulate_q(predictor, m, rgb, depth, valid, cand, budget, J, float(depth_threshold), rng,
                        batch_size, dtype)
    q = np.zeros(depth.shape, dtype=np.float32)
    with np.errstate(over="ignore"):
        q[valid] = (acc / J).astype(np.float32)
    _check_finite(q)
    return q


def _check_finite(q: np.ndarray) -> None:
    bad = ~np.isfinite(q)
    if bad.any():
        raise DataError(f"the Q map holds {int(bad.sum())} non-finite values: the predictor returned NaN or "
                        "infinite depths, or q overflows float32")


def _host_dtype(accumulate_dtype) -> type:
    """The NumPy accumulator of :func:`compute_qmap_device`'s host fallback for a torch ``accumulate_dtype``."""
    if accumulate_dtype is None:
        return np.float64
    dtype = {"torch.float32": np.float32, "torch.float64": np.float64}.get(str(accumulate_dtype))
    if dtype is None:
        raise ConfigError(f"accumulate_dtype must be torch.float32 or torch.float64, got {accumulate_dtype!r}")
    return dtype


def _device_batch_q(predictor, m, rgb_t, returns, cand, y_valid, vidx, shape: tuple, budget: int, gen, dev,
                    accumulate_dtype):
    """One batch of Algorithm 1 on the device: q summed over ``shape[0]`` random B-subsets of ``cand``."""
    import torch

    n, h, w = shape
    scores = torch.rand((n, cand.numel()), generator=gen, device=dev)
    pick = cand[scores.topk(budget, dim=1).indices]  # (n, B) flat pixel indices
    sparse = torch.zeros((n, h * w), dtype=torch.float32, device=dev)
    sparse.scatter_(1, pick, returns[pick])
    pred = predictor.predict_tensor(rgb_t.expand(n, h, w, 3), sparse.view(n, h, w))
    if tuple(pred.shape) != (n, h, w):
        raise ConfigError(f"the predictor returned shape {tuple(pred.shape)} for a batch of {n} frames of "
                          f"{h}x{w}; expected {(n, h, w)}")
    p_valid = pred.reshape(n, -1)[:, vidx].to(accumulate_dtype)
    return m.pointwise(y_valid.expand(n, -1), p_valid).sum(dim=0)


def compute_qmap_device(
    predictor,
    rgb: np.ndarray,
    depth: np.ndarray,
    budget: int,
    J: int = 100,
    metric: str = "rmse",
    depth_threshold: float = 100.0,
    seed: int = 0,
    batch_size: int = 16,
    region: str = "valid",
    accumulate_dtype=None,
) -> np.ndarray:
    """Algorithm 1 on the predictor's device: patterns drawn, predicted and accumulated there.

    The same computation as :func:`compute_qmap` for a learned predictor exposing
    ``predict_tensor(rgb_u8 (N,H,W,3), sparse (N,H,W)) -> (N,H,W)`` and ``device``: the J random
    patterns are drawn with a ``torch.Generator`` seeded by ``seed`` on the device (a uniform
    random B-subset of the region per pattern, as the top-B of i.i.d. uniform scores), the batch
    of sparse inputs is built by scattering, and q is accumulated on the device under
    ``torch.inference_mode``; only the final map returns to the host. Random streams differ from
    the NumPy version (and between CPU and CUDA), the distribution is the same.

    A predictor without ``predict_tensor`` (the ``linear`` and ``nearest`` interpolations) runs
    on the host instead: the result is ``compute_qmap(..., rng=numpy.random.default_rng(seed))``,
    i.e. with a seed from :func:`qguide.core.seeding.derive_seed` the same map as the host pipeline's
    (which seeds with :func:`qguide.core.seeding.derive_rng`).

    Parameters
    ----------
    seed : int
        Seed of the device generator (derive it per frame, e.g. with
        :func:`qguide.core.seeding.derive_seed`).
    accumulate_dtype : torch dtype, optional
        float64 by default on CPU, float32 on CUDA (float64 on the host fallback).

    Other parameters, the return value and the errors as in :func:`compute_qmap`.
    """
    if not _is_int(seed):
        raise ConfigTypeError(f"seed must be an integer, got {seed!r}")
    if not callable(getattr(predictor, "predict_tensor", None)) or getattr(predictor, "device", None) is None:
        if callable(getattr(predictor, "predict", None)):
            return compute_qmap(predictor, rgb, depth, budget, J, metric, depth_threshold,
                                rng=np.random.default_rng(int(seed) & ((1 << 63) - 1)),
                                batch_size=batch_size, region=region, dtype=_host_dtype(accumulate_dtype))
        raise ConfigTypeError(f"predictor must have predict_tensor() and device (or predict()), "
                              f"got {type(predictor).__name__}")
    import torch

    m = get_metric(metric)
    dev = predictor.device
    rgb, depth, valid, cand_np = _prepare_frame(rgb, depth, budget, J, depth_threshold, region, batch_size)
    h, w = depth.shape
    n_valid = int(valid.sum())
    if accumulate_dtype is None:
        accumulate_dtype = torch.float64 if dev.type == "cpu" else torch.float32
    elif accumulate_dtype not in (torch.float32, torch.float64):
        raise ConfigError(f"accumulate_dtype must be torch.float32 or torch.float64, got {accumulate_dtype!r}")
    gen = torch.Generator(device=dev)
    gen.manual_seed(int(seed) & ((1 << 63) - 1))
    with torch.inference_mode():
        y = torch.from_numpy(np.nan_to_num(depth, nan=0.0)).to(dev)
        valid_t = torch.from_numpy(valid).to(dev)
        returns = (y * valid_t).reshape(-1)  # what the sensor returns at each pixel (0 beyond DT)
        cand = torch.from_numpy(cand_np).to(dev)
        y_valid = y.reshape(-1)[torch.from_numpy(np.flatnonzero(valid)).to(dev)].to(accumulate_dtype)
        vidx = torch.from_numpy(np.flatnonzero(valid)).to(dev)
        rgb_t = torch.from_numpy(np.array(rgb, dtype=np.uint8, copy=True)).to(dev)
        acc = torch.zeros(n_valid, dtype=accumulate_dtype, device=dev)
        done = 0
        while done < J:
            n = min(batch_size, J - done)
            acc += _device_batch_q(predictor, m, rgb_t, returns, cand, y_valid, vidx, (n, h, w), budget, gen, dev,
                                   accumulate_dtype)
            done += n
        q = torch.zeros(h * w, dtype=torch.float32, device=dev)
        q[vidx] = (acc / J).to(torch.float32)
        out = q.view(h, w).cpu().numpy()
    _check_finite(out)
    return out


#: Pixels per forward pass on a CPU (patterns x H x W) that keep the activations of the qguide
#: networks near the caches; measured with FusionNet-cpu (ms per pattern, 1 thread):
#: 160x96: 20 / 12 / 11 / 11 / 15 at batch 1 / 4 / 8 / 16 / 32; 320x192: 47 / 45 / 53 / 71 at 1 / 4 /
#: 8 / 16 (``benchmarks/bench_qmaps.py``).
CPU_PIXELS_PER_PASS = 1 << 17


def choose_batch_size(predictor, shape, budget: int, limit: int, max_batch: int = 128) -> int:
    """Patterns per forward pass for Algorithm 1 (``predictor.qmap_batch = "auto"``).

    Larger batches are not always faster. On a CPU the activations of a big batch overflow the
    caches and the cost per pattern grows (FusionNet-cpu at 320x192: 45 ms per pattern at batch
    4, 71 ms at 16), so the batch is the largest power of two with at most
    :data:`CPU_PIXELS_PER_PASS` pixels (at most ``limit``). On CUDA it is ``min(limit,
    max_batch)``, halved until a forward pass fits in the device memory (catching the
    out-of-memory error).

    The rule depends on the device, the frame size and ``limit`` only, never on timings, so a
    rerun or a resumed run makes the same choice and hence the same float roundings (a
    convolution's rounding can depend on the batch it runs in: Q maps of different batch sizes
    agree to about 1e-7 relative, not bit for bit).

    Parameters
    ----------
    predictor : qguide.predictors.learned.NetworkPredictor
        Needs ``predict_tensor`` and ``device``.
    shape : (H, W)
        Frame size.
    budget : int
        Samples per pattern (of the CUDA probe's inputs).
    limit : int
        Largest batch worth using (J: a frame never needs more).
    max_batch : int
        Upper bound on CUDA.

    Returns
    -------
    int
        The batch size, between 1 and ``max(1, limit)``.
    """
    import torch

    h, w = (int(s) for s in shape)
    if predictor.device.type != "cuda":
        return cpu_batch_size(shape, limit)
    n = max(1, min(int(limit), int(max_batch)))
    old = predictor.batch_size
    try:
        with torch.inference_mode():
            while n > 1:
                rgb = torch.zeros((n, h, w, 3), device=predictor.device, dtype=torch.uint8)
                sparse = torch.zeros((n, h * w), device=predictor.device)
                sparse[:, : min(budget, h * w)] = 5.0
                predictor.batch_size = n
                try:
                    predictor.predict_tensor(rgb, sparse.view(n, h, w))
                    torch.cuda.synchronize(predictor.device)
                    break
                except torch.cuda.OutOfMemoryError:
                    del rgb, sparse
                    torch.cuda.empty_cache()
                    n //= 2
    finally:
        predictor.batch_size = old
        torch.cuda.empty_cache()
    return n


def cpu_batch_size(shape, limit: int) -> int:
    """The CPU rule of :func:`choose_batch_size`: the largest power of two with at most
    :data:`CPU_PIXELS_PER_PASS` pixels per pass, at most ``limit`` (and at least 1)."""
    h, w = (int(s) for s in shape)
    n = max(1, CPU_PIXELS_PER_PASS // max(1, h * w))
    return max(1, min(1 << (n.bit_length() - 1), int(limit)))
