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

import numpy as np

from qguide.data.frame import valid_mask
from qguide.errors import ConfigError, DataError
from qguide.metrics import get_metric
from qguide.patterns._checks import check_budget
from qguide.patterns.random import as_generator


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
    """
    ok = mask & valid_mask(depth, depth_threshold)
    return np.where(ok, np.nan_to_num(depth, nan=0.0), 0.0).astype(np.float32)


def _prepare_frame(rgb, depth, budget, J, depth_threshold, region):
    """Checks shared by both versions of Algorithm 1: (depth, valid mask, candidate flat indices)."""
    depth = np.asarray(depth, dtype=np.float32)
    if rgb.shape[:2] != depth.shape:
        raise DataError(f"RGB is {rgb.shape[:2]} but depth is {depth.shape}")
    if isinstance(J, bool) or not isinstance(J, (int, np.integer)) or J < 1:
        raise ConfigError(f"J (number of random patterns) must be a positive integer, got {J!r}")
    valid = valid_mask(depth, depth_threshold)
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise DataError(f"no valid pixel (0 < depth <= {depth_threshold} m) in the frame")
    h, w = depth.shape
    if region == "valid":
        check_budget(budget, (h, w), region_size=n_valid)
        return depth, valid, np.flatnonzero(valid)
    if region == "frame":
        check_budget(budget, (h, w))
        return depth, valid, np.arange(h * w)
    raise ConfigError(f"unknown Q-map sampling region {region!r}; expected 'valid' or 'frame'")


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
        Ground truth y in metres (0/NaN = none).
    budget : int
        B, samples per random pattern.
    J : int
        Number of random patterns (the paper uses 100).
    metric : str
        Name of a registered metric (its pointwise term q is accumulated).
    depth_threshold : float
        DT in metres.
    rng : numpy.random.Generator or int
        Explicit source of randomness for the J patterns.
    batch_size : int
        Patterns per predictor call.
    region : {"valid", "frame"}
        Draw patterns inside ``0 < y <= DT`` (the reference) or over the whole frame (samples
        beyond DT then return nothing).
    dtype : numpy dtype
        Accumulator precision (float64 or float32).

    Returns
    -------
    ndarray, shape (H, W), float32
        Q; exactly 0 where y is invalid or beyond DT.

    Raises
    ------
    DataError
        No pixel of the frame is valid.
    ConfigError
        Bad budget, J or metric.
    """
    m = get_metric(metric)
    rng = as_generator(rng)
    depth, valid, cand = _prepare_frame(rgb, depth, budget, J, depth_threshold, region)
    h, w = depth.shape
    n_valid = int(valid.sum())
    y_valid = depth[valid].astype(np.float64)
    acc = np.zeros(n_valid, dtype=dtype)
    done = 0
    while done < J:
        n = min(batch_size, J - done)
        masks = np.zeros((n, h * w), dtype=bool)
        for i in range(n):
            masks[i, cand[rng.choice(cand.size, size=budget, replace=False)]] = True
        masks = masks.reshape(n, h, w)
        sparse = sparse_from_mask(depth[None], masks, depth_threshold)
        pred = predictor.predict(np.broadcast_to(rgb, (n, h, w, 3)), sparse)
        for i in range(n):
            acc += m.pointwise(y_valid, pred[i][valid].astype(np.float64)).astype(dtype)
        done += n
    q = np.zeros((h, w), dtype=np.float32)
    q[valid] = (acc / J).astype(np.float32)
    return q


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

    Parameters
    ----------
    seed : int
        Seed of the device generator (derive it per frame, e.g. with
        :func:`qguide.seeding.derive_seed`).
    accumulate_dtype : torch dtype, optional
        float64 by default on CPU, float32 on CUDA.

    Other parameters as in :func:`compute_qmap`.
    """
    import torch

    m = get_metric(metric)
    dev = predictor.device
    depth, valid, cand_np = _prepare_frame(rgb, depth, budget, J, depth_threshold, region)
    h, w = depth.shape
    n_valid = int(valid.sum())
    if accumulate_dtype is None:
        accumulate_dtype = torch.float64 if dev.type == "cpu" else torch.float32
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
            scores = torch.rand((n, cand.numel()), generator=gen, device=dev)
            pick = cand[scores.topk(budget, dim=1).indices]  # (n, B) flat pixel indices
            sparse = torch.zeros((n, h * w), dtype=torch.float32, device=dev)
            sparse.scatter_(1, pick, returns[pick])
            pred = predictor.predict_tensor(rgb_t.expand(n, h, w, 3), sparse.view(n, h, w))
            p_valid = pred.reshape(n, -1)[:, vidx].to(accumulate_dtype)
            acc += m.pointwise(y_valid.expand(n, -1), p_valid).sum(dim=0)
            done += n
        q = torch.zeros(h * w, dtype=torch.float32, device=dev)
        q[vidx] = (acc / J).to(torch.float32)
        return q.view(h, w).cpu().numpy()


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
