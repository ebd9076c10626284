"""Online adaptive depth sampling with a trained model: RGB -> pattern -> sparse depth -> dense depth.

A :class:`Sampler` holds what a finished run (or a pretrained model built from one) learnt: the
RGB2Q translator (paper Step 3), the chosen parameters of Gaussian sampling with a coarse grid
(Step 4: sigma, pre-blur, grid share, border), and the depth-completion networks trained per
pattern kind (Steps 1 and 5). It then works on frames the run never saw, from RGB alone::

    from qguide import Sampler

    s = Sampler.from_pretrained("indoor")              # or Sampler.from_run("runs/q1")
    mask = s.pattern(rgb, 0.01)                        # exactly 1% of the pixels, from Q-hat
    mask = s.pattern(rgb, 614, max_per_row=4)          # under sensor constraints
    dense = s.complete(rgb, sparse)                    # metres; the network trained on importance
    for r in s.stream(frames, 0.01, sense=lidar):      # a sequence: RGB2Q one frame ahead, latency
        ...                                            # percentiles in s.stream_stats.summary()

Resolution rule
---------------
A model records the frame size (H0, W0) and the budget B0 it was trained with. For a frame of
size (H, W):

* its scale is ``s = sqrt(H0 * W0 / (H * W))``: the resize that gives the frame the training
  pixel count at its own aspect ratio. When ``1 / (1 + tol) <= s <= 1 + tol`` (``tol`` =
  ``scale_tolerance``, default 0.25) the frame counts as being at the training scale: ``s = 1``
  and every network runs on the frame as it is, fully convolutionally (padded to the network's
  multiple). The training size itself is such a frame, and there the Sampler reproduces the
  run's own patterns and predictions exactly.
* RGB2Q runs on the RGB image resized to ``round(s * qhat_scale * (H, W))`` (area averaging when
  shrinking, bilinear when enlarging); Q-hat is resampled bilinearly back to (H, W).
  ``qhat_scale < 1`` predicts Q-hat at a lower resolution for speed
  (``benchmarks/bench_online.py`` measures what it costs in Table 1 terms).
* Gaussian sampling runs on the frame's own grid and returns exactly B samples. Sigma is the
  run's sigma times the ratio of mean sample spacings ``sqrt(H*W/B) / sqrt(H0*W0/B0)`` (the run
  chose it as a fraction of that spacing); the pre-blur and the border are widths in Q-hat
  pixels and scale with ``1 / s``. At the training size and budget all three are the run's.
  When Q-hat is enlarged to the frame, the pre-blur runs first, at Q-hat's own resolution (its
  sigma scaled to Q-hat's pixels), then the bilinear resampling (:mod:`qguide.sensor.online`,
  :func:`qguide.patterns.resample.upsample_smooth`): 16x fewer filter taps at 640x480 than
  blurring the full-size map, with the same pattern quality on the kitchen's test frames at
  640x480 (``docs/results/online.md``).
* The two-pass kinds (``twopass_rule``, ``twopass``) measure their first pass on the frame's own
  grid, but compute the second pass's map at the training scale, with the RGB image resized as
  for RGB2Q: the ``rgbd2q`` translator of ``twopass`` from a first pass of the training density
  (each of its pixels takes the depth of the nearest measured one), the rule of ``twopass_rule``
  from every return, scattered as for completion. The map is then pre-blurred and resampled to
  the frame as Q-hat is, and Gaussian sampling on the frame places the rest
  (:mod:`qguide.sensor.twopass_scale`; ``twopass_at="frame"`` maps the frame as it is). At the
  training scale the map is the frame's.
* Completion keeps the training *density*, not the scale (:mod:`qguide.sensor.density`): the
  network runs on the frame as it is when the budget's share of the pixels is the training share
  (within ``tol``), else at the size ``f * (H, W)`` with ``f = sqrt(B H0 W0 / (B0 H W))`` that
  restores the training density: the RGB image is resized as for RGB2Q, the sparse depth is
  *scattered* (every sample moves to the pixel that holds its centre; depth is never averaged or
  interpolated across samples), and a shrink that would put two samples on one pixel is made
  smaller until none do. The dense prediction is resized bilinearly back to (H, W).
* The self-check (``completion="auto"``, the default; :mod:`qguide.sensor.selfcheck`) then compares the
  network with linear interpolation on the frame's own held-out samples and completes with the
  better; :attr:`Sampler.last_choice` records which.

The other pattern kinds of :mod:`qguide.patterns.kinds` (``random``, seeded; ``random_valid``
with ``valid=``; ``grid``; ``superpixel``; ``edges``, Gaussian sampling of the image gradient
with the sigma the run chose for it) are built on the frame's own grid; the oracle (true Q)
and closed-loop kinds (Gofer et al.) need more than the RGB image and are refused.

Backends: ``backend="torch"`` runs the PyTorch networks on ``device`` (``"auto"``: CUDA when
available); ``backend="onnxruntime"`` runs the same predictors with each network's forward
replaced by an onnxruntime session (:mod:`qguide.sensor.onnx_backend`): every host-side step (padding, the
inputs the predictor derives from the samples) is the PyTorch predictor's own code.

References
----------
Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022, Steps 3-5.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import time
import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from qguide.core.errors import ConfigError, DataError
from qguide.sensor.selfcheck import CHECK_FOLDS, CHECK_MARGIN, CHECK_WEIGHTS, choice_name
from qguide.sensor.spec import (
    SAMPLING_DEFAULTS,
    SCALE_TOLERANCE,
    SamplerSpec,
    spec_from_run,
)
from qguide.sensor.spec import check_qhat_scale as _check_qhat_scale
from qguide.sensor.spec import check_sampling as _check_sampling
from qguide.sensor.spec import check_train_shape_budget
from qguide.sensor.inputs import as_batch_rgb as _as_batch_rgb
from qguide.sensor.inputs import as_batch_sparse as _as_batch_sparse
from qguide.sensor.inputs import as_valid_mask, check_seed

__all__ = ["SAMPLING_DEFAULTS", "SCALE_TOLERANCE", "Sampler", "SamplerSpec", "load_sampler", "scatter_sparse"]

#: the inference backends
_BACKENDS = ("torch", "onnxruntime")
#: what :meth:`Sampler.complete` completes with
_COMPLETIONS = ("auto", "network", "linear")
#: where the two-pass kinds compute their second pass's map (:meth:`Sampler.two_pass_size`)
_TWOPASS_AT = ("training", "frame")


def _constraint_fields() -> tuple[str, ...]:
    from qguide.patterns.constraints import SensorConstraints

    return tuple(f.name for f in dataclasses.fields(SensorConstraints))


def _two_pass_maps(k, rgb: np.ndarray, first, budget: int, share: float, previous=None,
                   translator=None, small: tuple[int, int] | None = None, guides=None) -> np.ndarray:
    """A two-pass kind's maps of a batch from the first pass's returns (checked to lie on it), with
    the previous frames' completed depth (:func:`qguide.patterns.twopass.with_previous`) when given;
    ``translator``: the loaded two-pass translator a learned kind (``twopass``) maps with.

    ``small``: compute the maps at that (h0, w0), the training scale, with the RGB image resized as
    for RGB2Q and the previous depth by nearest neighbour, from the first pass of the training
    density for a learned kind (:func:`qguide.sensor.twopass_scale.lowres_first_pass`) and from
    every return, scattered (:func:`scatter_sparse`), for a hand-made rule, which has no training
    density; None: at the frame's size. ``guides``: per frame, the learned translator's guide map
    computed ahead (:mod:`qguide.sensor.guide_ahead`), or None."""
    from qguide.patterns.twopass import first_pass, with_previous

    n, h, w = rgb.shape[:3]
    fp = _as_batch_sparse(first, (n, h, w), require_samples=False)  # a first pass may return nothing
    expected = first_pass((h, w), budget, share)
    stray = (fp > 0) & ~expected
    if stray.any():
        raise DataError(f"first= holds {int(stray.sum())} sample(s) outside the first pass of B = {budget} "
                        f"(share {share:g}: {int(expected.sum())} grid pixels, Sampler.first_pass)")
    prev = None if previous is None else _as_batch_sparse(previous, (n, h, w), require_samples=False, what="previous depth")
    if small is not None and tuple(small) != (h, w):
        import cv2

        from qguide.sensor.twopass_scale import lowres_first_pass

        if k.learned_map:
            pts = np.nonzero(expected)  # the measured grid's pixels
            fp = np.stack([lowres_first_pass(x, pts, small, budget, share) for x in fp])
        else:
            fp = np.stack([scatter_sparse(x, small) for x in fp])
        rgb = np.stack([_resize(x, small) for x in rgb])
        if prev is not None:
            prev = np.stack([cv2.resize(x, small[::-1], interpolation=cv2.INTER_NEAREST) for x in prev])

    def one(i):
        args = (translator, None if guides is None else guides[i]) if k.learned_map else ()
        return np.asarray(with_previous(k.map_fn(rgb[i], fp[i], *args), None if prev is None else prev[i], 0.0),
                          dtype=np.float32)

    return np.stack([one(i) for i in range(n)])


def _two_pass_names() -> str:
    """The registered two-pass kinds, for messages (``twopass_rule, twopass``)."""
    from qguide.patterns.kinds import KINDS

    return ", ".join(k.name for k in KINDS.values() if k.two_pass)


def _resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize an (H, W[, C]) image to ``size = (h, w)``: area averaging down, bilinear up."""
    import cv2

    h, w = size
    if img.shape[:2] == (h, w):
        return img
    shrink = h * w < img.shape[0] * img.shape[1]
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def _upsample_qhat(q: np.ndarray, size: tuple[int, int], timings: dict) -> np.ndarray:
    """Q-hat (N, h, w) resampled to the frame's ``size`` (>= 0, float32); its seconds go to ``timings["upsample"]``."""
    if q.shape[1:] == tuple(size):
        return q
    t = time.perf_counter()
    q = np.stack([np.maximum(_resize(x, size), 0.0) for x in q]).astype(np.float32)
    timings["upsample"] = timings.get("upsample", 0.0) + time.perf_counter() - t
    return q


def scatter_sparse(sparse: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Move sparse samples of an (H, W) map onto an (h, w) grid without mixing depths.

    Every sample (row r, column c) goes to the target pixel holding its centre,
    ``(floor((r + 0.5) h / H), floor((c + 0.5) w / W))``. When several samples land on one
    target pixel, the one whose centre is nearest that pixel's centre keeps it (ties: the first
    in row-major order); depth is never averaged or interpolated across samples.

    Parameters
    ----------
    sparse : ndarray (H, W) float
        Metres at samples, 0 elsewhere.
    size : (int, int)
        Target (h, w).

    Returns
    -------
    ndarray (h, w) float32

    Examples
    --------
    >>> s = np.zeros((6, 6), np.float32); s[0, 0] = 2.0; s[1, 1] = 3.0
    >>> float(scatter_sparse(s, (2, 2))[0, 0])  # (1, 1) is the centre of its 3x3 block
    3.0
    """
    sparse = np.asarray(sparse, dtype=np.float32)
    H, W = sparse.shape
    h, w = (int(v) for v in size)
    out = np.zeros((h, w), dtype=np.float32)
    r, c = np.nonzero(sparse > 0)
    if r.size == 0:
        return out
    fr, fc = (r + 0.5) * h / H, (c + 0.5) * w / W
    tr, tc = np.minimum(fr.astype(np.int64), h - 1), np.minimum(fc.astype(np.int64), w - 1)
    dist = (fr - tr - 0.5) ** 2 + (fc - tc - 0.5) ** 2
    flat = tr * w + tc
    order = np.lexsort((np.arange(r.size), dist, flat))  # by target, then distance, then row-major
    first = np.ones(order.size, dtype=bool)
    first[1:] = flat[order][1:] != flat[order][:-1]
    keep = order[first]
    out.ravel()[flat[keep]] = sparse[r[keep], c[keep]]
    return out


def _sequence_check(check, margin: float, weights=CHECK_WEIGHTS):
    """The :class:`~qguide.sensor.selfcheck.SequenceCheck` of :meth:`Sampler.stream`'s ``check``."""
    from qguide.sensor.selfcheck import SEQUENCE_EVERY, SequenceCheck

    if isinstance(check, SequenceCheck):
        return check
    if check == "sequence":
        return SequenceCheck(margin=margin, weights=weights)
    if check == "background":
        return SequenceCheck(margin=margin, weights=weights, lag=SEQUENCE_EVERY)
    if check == "frame":
        return None
    raise ConfigError(f"check must be 'sequence', 'background', 'frame' or a SequenceCheck, got {check!r}")


class Sampler:
    """RGB -> sampling pattern -> dense depth with a trained model.

    Build one with :meth:`from_pretrained`, :meth:`from_run` or :meth:`from_checkpoints`; the
    networks are loaded on first use. See the module docstring for the resolution rule.

    Parameters
    ----------
    spec : SamplerSpec
    device : str
        ``"auto"`` (CUDA when available, else CPU), ``"cpu"``, ``"cuda[:N]"``.
    backend : str
        ``"torch"`` or ``"onnxruntime"`` (needs ``pip install qguide[onnx]``).
    qhat_scale : float, optional
        Resolution factor of RGB2Q in (0, 1] relative to the training scale (default: the
        model's, 1 for a run).
    scale_tolerance : float
        See the resolution rule.
    batch_size : int
        Frames per forward pass. 1 (default) makes a batch's results equal its frames' results
        one by one, as in the pipeline's stages.
    onnx_dir : path, optional
        ONNX files written by :func:`qguide.sensor.onnx_export.export_onnx` for this model (onnxruntime
        backend); networks without a matching file there are exported in memory on first use.
    verbose : bool
        Warn (``warnings.warn``) when a kind is completed by another kind's network.
    completion : str or float
        ``"auto"`` (default): the self-check (:mod:`qguide.sensor.selfcheck`) of every frame on its own
        samples picks the network's weight ``w`` and the frame is completed by ``w * network +
        (1 - w) * linear interpolation`` (``w`` = 1: the network alone, 0: interpolation alone);
        ``"network"``: always the model's network trained on the pattern kind; ``"linear"``: always
        linear interpolation of the samples at the frame's own size; a number in [0, 1]: always
        that weight.
    check_folds : int
        Folds of the self-check (``completion="auto"``).
    check_margin : float
        Share by which the chosen blend must beat interpolation at the held-out samples
        (:func:`qguide.sensor.selfcheck.choose_weight`).
    check_weights : sequence of float
        The network's weights the self-check compares (:data:`~qguide.sensor.selfcheck.CHECK_WEIGHTS`:
        0, 0.1, ..., 1); ``(0, 1)`` picks the network or interpolation, never a blend.
    twopass_at : str
        Where the two-pass kinds compute the second pass's map (:meth:`two_pass_size`):
        ``"training"`` (default): at the training scale, from a first pass of the training
        density, resampled to the frame as Q-hat is (:mod:`qguide.sensor.twopass_scale`);
        ``"frame"``: at the frame's own size (slower at a camera's resolution; for comparison).

    Attributes
    ----------
    timings : dict
        Seconds of each step of the last :meth:`pattern` (``rgb2q``, ``upsample``: RGB down to
        RGB2Q's size and Q-hat up to the frame's, with the pre-blur when the two are fused,
        ``sampling``) or :meth:`complete` (``network``, ``check``) call.
    stream_stats : StreamStats or None
        Per-frame seconds of the last :meth:`stream` (``summary()``: p50 / p95 / max in ms).
    stream_check : SequenceCheck or None
        The running self-check of the last :meth:`stream` (``checked``: the frames it checked;
        ``choice``: its decision); None with ``check="frame"``.
    stream_pattern_check : PatternCheck or None
        The pattern check of the last :meth:`stream` (``agreements``: Q-hat's agreement with the
        samples of each frame it measured); None without ``pattern_check``.
    last_choice : list of str
        What :meth:`complete` completed each frame of its last call with: ``"network"``,
        ``"linear"`` (interpolation; also for models without networks) or ``"blend"`` (both).
    last_weight : list of float
        The network's weight in each frame's completion of the last call (1: the network, 0:
        interpolation).
    last_check : list of SelfCheck or None
        The self-check of each frame of the last call (None where none ran).
    last_network : list of str or None
        The network that completed each frame of the last call: ``"native"`` (the model's
        native-resolution network, :attr:`SamplerSpec.native`), the pattern kind whose network it
        was (:meth:`network_for`), or None (interpolation alone).
    """

    def __init__(self, spec: SamplerSpec, device: str = "auto", backend: str = "torch", qhat_scale: float | None = None,
                 scale_tolerance: float = SCALE_TOLERANCE, batch_size: int = 1, onnx_dir=None, verbose: bool = True,
                 completion: str | float = "auto", check_folds: int = CHECK_FOLDS,
                 check_margin: float = CHECK_MARGIN, twopass_at: str = "training", check_weights=CHECK_WEIGHTS):
        from qguide.patterns.kinds import get_kind

        if backend not in _BACKENDS:
            raise ConfigError(f"backend must be one of {', '.join(_BACKENDS)}, got {backend!r}")
        completion = _completion_mode(completion)
        if twopass_at not in _TWOPASS_AT:
            raise ConfigError(f"twopass_at must be one of {', '.join(_TWOPASS_AT)}, got {twopass_at!r}")
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ConfigError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        try:
            tol = float(scale_tolerance)
        except (TypeError, ValueError):
            tol = float("nan")
        if not math.isfinite(tol) or tol < 0:
            raise ConfigError(f"scale_tolerance must be a number >= 0, got {scale_tolerance!r}")
        for k in spec.networks:
            get_kind(k)  # unknown kinds: one line listing the registered ones
        if backend == "onnxruntime":
            from qguide.sensor.onnx_backend import require_onnxruntime

            require_onnxruntime()
        self.spec = spec
        self.sampling = _check_sampling(spec.sampling)
        self.device = device
        self.backend = backend
        self.qhat_scale = _check_qhat_scale(spec.qhat_scale if qhat_scale is None else qhat_scale)
        self.scale_tolerance = tol
        self.batch_size = batch_size
        self.onnx_dir = Path(onnx_dir) if onnx_dir is not None else spec.onnx_dir
        self.verbose = bool(verbose)
        self.completion = completion
        self.twopass_at = twopass_at
        from qguide.sensor.selfcheck import _check_folds, check_weights as _weights, choose_completion

        self.check_folds = _check_folds(check_folds)
        self.check_weights = _weights(check_weights)
        choose_completion(0.0, 0.0, float(check_margin))  # a margin outside [0, 1): one line
        self.check_margin = float(check_margin)
        self.last_choice: list[str] = []
        self.last_weight: list[float] = []
        self.last_check: list = []
        self.last_network: list[str | None] = []
        self.timings: dict[str, float] = {}
        self.stream_stats = None
        self.stream_check = None
        self.stream_pattern_check = None
        self._rgb2q = None
        self._translators: dict = {}
        self._nets: dict[str, Any] = {}
        self._warned: set[str] = set()
        from qguide.sensor.guide_ahead import GuideAhead

        self._guide_ahead = GuideAhead()  # first_pass(frame) -> the second pass of the same frame

    # ---------------------------------------------------------------- constructors
    @classmethod
    def from_pretrained(cls, name: str, **options) -> "Sampler":
        """A model shipped with qguide (``qguide models`` lists them) or a model folder.

        Parameters
        ----------
        name : str or path
            A name of :func:`qguide.sensor.models.available_models`, or a folder holding ``model.json``.
        **options
            Passed to :class:`Sampler` (``device``, ``backend``, ``qhat_scale``, ...).

        Raises
        ------
        ConfigError
            Unknown name (with a "did you mean"), or a corrupt model folder.
        """
        from qguide.sensor.models import model_dir, spec_from_model_dir

        p = Path(name)
        folder = p if (p / "model.json").is_file() else model_dir(str(name))
        return cls(spec_from_model_dir(folder), **options)

    @classmethod
    def from_run(cls, rundir, **options) -> "Sampler":
        """The model of a finished run folder (``qguide run``): its RGB2Q, ``sigma/sigma.json``,
        sampling configuration and every trained ``recon_<kind>`` network.

        Raises
        ------
        ConfigError
            Not a run folder, or one whose RGB2Q, sigma and network stages have not run.
        """
        return cls(spec_from_run(rundir), **options)

    @classmethod
    def from_checkpoints(cls, rgb2q=None, networks: Mapping[str, Any] | None = None,
                         sampling: Mapping[str, float] | None = None, predictor: str = "fusionnet",
                         train_shape: tuple[int, int] | None = None, train_budget: int | None = None,
                         **options) -> "Sampler":
        """A model from loose checkpoint files.

        Parameters
        ----------
        rgb2q : path, optional
            RGB2Q checkpoint.
        networks : dict kind -> path, optional
            Completion networks by the pattern kind they were trained on (``random`` is the
            fallback of every kind).
        sampling : dict, optional
            ``sigma``, ``smoothing``, ``grid_fraction``, ``border``, ``compactness``.
        predictor : str
            Predictor registry name of the networks (or ``linear``/``nearest``: no networks).
        train_shape, train_budget : optional
            (H0, W0) and B0 of training, for the resolution rule; without them every frame runs
            at its own size and sigma is used as given.
        """
        from qguide.predictors import available_predictors

        if str(predictor).lower() not in available_predictors():
            raise ConfigError(f"unknown predictor {predictor!r}; known: {', '.join(available_predictors())}")
        nets = {str(k): Path(v) for k, v in dict(networks or {}).items()}
        for k, v in nets.items():
            if not v.is_file():
                raise ConfigError(f"{v}: checkpoint of the {k!r} network not found")
        if rgb2q is not None and not Path(rgb2q).is_file():
            raise ConfigError(f"{rgb2q}: RGB2Q checkpoint not found")
        shape, budget = check_train_shape_budget(train_shape, train_budget)
        spec = SamplerSpec(Path(rgb2q) if rgb2q is not None else None, nets, _check_sampling(sampling),
                           str(predictor).lower(), shape, budget, source="checkpoints")
        return cls(spec, **options)

    # ---------------------------------------------------------------- description
    @property
    def name(self) -> str:
        return self.spec.name or self.spec.source

    @property
    def kinds(self) -> list[str]:
        """Pattern kinds :meth:`pattern` can build from RGB alone (``importance`` needs RGB2Q)."""
        from qguide.patterns.kinds import KINDS

        out = []
        for k in KINDS.values():
            if k.when == "stage" or (k.when == "importance" and k.map_source in ("q", "first")):
                continue
            if k.from_qhat and self.spec.rgb2q is None:
                continue
            out.append(k.name)
        return out

    def __repr__(self) -> str:
        return (f"Sampler({self.name!r}, predictor={self.spec.predictor!r}, networks={sorted(self.spec.networks)}, "
                f"backend={self.backend!r}, qhat_scale={self.qhat_scale:g}, completion={self.completion!r})")

    def scale(self, shape) -> float:
        """The factor frames of ``shape`` (H, W) are resized by for the networks (1: as they are)."""
        h, w = _check_shape(shape, "frame shape")
        if self.spec.train_shape is None:
            return 1.0
        H0, W0 = self.spec.train_shape
        s = math.sqrt(H0 * W0 / (h * w))
        return 1.0 if 1.0 / (1.0 + self.scale_tolerance) <= s <= 1.0 + self.scale_tolerance else s

    def _net_size(self, shape, factor: float) -> tuple[int, int]:
        h, w = shape
        if factor == 1.0:
            return int(h), int(w)
        return max(8, int(round(h * factor))), max(8, int(round(w * factor)))

    def sampling_for(self, shape, budget: int, kind: str = "importance") -> dict[str, float]:
        """Sigma, blur, grid share and border of Gaussian sampling for a frame (resolution rule).

        ``kind``: an importance kind with its own chosen sigma and blur
        (:attr:`SamplerSpec.kind_sampling`, e.g. ``edges``) uses them instead of Q-hat's.
        """
        if isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or budget < 1:
            raise ConfigError(f"budget must be a sample count >= 1, got {budget!r}")
        p = dict(self.sampling)
        p.update(self.spec.kind_sampling.get(kind, {}))
        p.pop("map", None)  # what the kind maps with (map_kind), not a parameter of the sampling
        p["grid_fraction"] = self._share_of(kind, p["grid_fraction"])
        s = self.scale(shape)
        h, w = shape
        if self.spec.train_shape is not None and self.spec.train_budget:
            H0, W0 = self.spec.train_shape
            p["sigma"] = p["sigma"] * math.sqrt(h * w / budget) / math.sqrt(H0 * W0 / self.spec.train_budget)
        if s != 1.0:
            p["smoothing"] = p["smoothing"] / s
            p["border"] = int(round(p["border"] / s))
        return p

    def map_kind(self, kind: str):
        """The registered kind whose map a pattern of ``kind`` samples: ``kind`` itself, or the rule
        a learned two-pass kind corrects (``twopass`` -> ``twopass_rule``) where the model's run kept
        the rule's map because the learned one did not beat it on validation
        (``kind_sampling.<kind>.map = "rule"``; :func:`qguide.patterns.kinds.map_kind`).
        The kind keeps its own sampling and completion network either way."""
        from qguide.patterns.kinds import get_kind
        from qguide.patterns.kinds import map_kind as map_kind_of

        return get_kind(map_kind_of(kind, self.spec.kind_sampling.get(kind)))

    def _share_of(self, kind: str, default: float) -> float:
        """The grid share of ``kind``: a two-pass kind's first-pass share is its chosen one, or the
        first of its candidate shares when the model did not choose one (a rule needs no training)."""
        from qguide.patterns.kinds import get_kind

        k = get_kind(kind)
        if not k.two_pass:
            return default
        return float(self.spec.kind_sampling.get(kind, {}).get("grid_fraction", k.shares[0]))

    def first_pass(self, shape, budget, kind: str = "twopass_rule", *, ahead: bool = True) -> np.ndarray:
        """The pixels to measure first for a two-pass kind: the coarse grid of its share (Step 4).

        Measure them, then give their depths to :meth:`pattern` as ``first=``; the full pattern
        it returns holds exactly ``budget`` pixels, these among them.

        Parameters
        ----------
        shape : (int, int) or ndarray (H, W, 3)
            The frame's size, or the frame itself.
        budget : int or float
            The frame's whole budget (both passes), as for :meth:`pattern`.
        kind : str
            A two-pass pattern kind (``twopass_rule``; ``twopass``, whose model needs an ``rgbd2q``
            translator for :meth:`pattern`).
        ahead : bool
            Given the frame itself and a kind whose translator has an RGB-only guide (``twopass``
            of the shipped models): start the guide's map of the frame in a worker thread, so that
            it runs while the sensor measures these pixels and :meth:`pattern` of the same frame
            does not wait for it (:mod:`qguide.sensor.guide_ahead`; the pattern is the same
            either way). False: :meth:`pattern` computes it.

        Returns
        -------
        ndarray of bool, (H, W)
            ``floor(share * B)`` True, share = the kind's first-pass share.
        """
        from qguide.patterns import resolve_budget
        from qguide.patterns.kinds import get_kind
        from qguide.patterns.twopass import first_pass

        k = get_kind(kind)
        if not k.two_pass:
            raise ConfigError(f"first_pass: {kind!r} is not a two-pass kind (two-pass kinds: {_two_pass_names()})")
        frame = None
        if isinstance(shape, np.ndarray) and shape.ndim == 3:
            frame, shape = shape, shape.shape[:2]
        h, w = _check_shape(shape, "frame shape")
        B = resolve_budget(budget, (h, w))
        mask = first_pass((h, w), B, self.sampling_for((h, w), B, kind)["grid_fraction"])
        k = self.map_kind(kind)
        if ahead and frame is not None and k.learned_map and str(k.translator) in dict(self.spec.translators or {}):
            rgb = _as_batch_rgb(frame)[0][0]
            small = self.two_pass_size((h, w))
            self._guide_ahead.start(k.name, rgb, self._translator(k.name), lambda x: _resize(x, small))
        return mask

    # ---------------------------------------------------------------- networks
    def _load_rgb2q(self):
        if self._rgb2q is None:
            if self.spec.rgb2q is None:
                raise ConfigError(f"model {self.name}: has no RGB2Q translator, so no importance patterns "
                                  f"(kinds available: {', '.join(self.kinds)})")
            from qguide.rgb2q import load_rgb2q

            pred = load_rgb2q(self.spec.rgb2q, device=self.device, batch_size=self.batch_size)
            if self.backend == "onnxruntime":
                from qguide.sensor.onnx_backend import onnx_rgb2q

                onnx_rgb2q(pred, self._onnx_file(self.spec.rgb2q), self._trace_shape())
            self._rgb2q = pred
        return self._rgb2q

    def _translator(self, kind: str):
        """The loaded two-pass translator of a learned two-pass kind (``twopass``: ``rgbd2q``)."""
        from qguide.patterns.kinds import get_kind

        return self._translator_named(str(get_kind(kind).translator), kind)

    def _translator_named(self, name: str, kind: str = "twopass"):
        """The loaded two-pass translator ``name`` (onnxruntime backend: its network runs there)."""
        path = dict(getattr(self.spec, "translators", {}) or {}).get(name)
        if path is None:
            raise ConfigError(f"model {self.name}: has no {name} network, which the {kind!r} pattern needs "
                              f"(a run with stage {name}; kind 'twopass_rule' needs none)")
        if name not in self._translators:
            from qguide.rgb2q.rgbd2q import load_rgbd2q

            pred = load_rgbd2q(path, device=self.device)
            if self.backend == "onnxruntime":
                from qguide.sensor.onnx_backend import onnx_rgbd2q

                onnx_rgbd2q(pred, self._onnx_file(path), self._trace_shape())
            self._translators[name] = pred
        return self._translators[name]

    def _trace_shape(self) -> tuple[int, int]:
        return tuple(self.spec.train_shape) if self.spec.train_shape else (64, 64)

    def _onnx_file(self, checkpoint: Path):
        if self.onnx_dir is None:
            return None
        from qguide.sensor.onnx_backend import find_onnx

        return find_onnx(self.onnx_dir, checkpoint)

    def network_for(self, kind: str) -> str | None:
        """The pattern kind whose network completes patterns of ``kind`` (None: interpolation).

        The kind's own network when the model has one; else the network the pattern-kind
        registry names for it (``random_valid`` -> ``random``, ``oracle`` -> ``importance``);
        else ``random`` (DepthReconRand), in which case :meth:`complete` says so with a warning.
        """
        return self._network_for(kind)[0]

    def _network_for(self, kind: str, completion: str | None = None) -> tuple[str | None, bool]:
        from qguide.patterns.kinds import get_kind, network_of
        from qguide.predictors import is_learned

        get_kind(kind)
        if (self.completion if completion is None else completion) == "linear" or not is_learned(self.spec.predictor):
            return None, False
        nets = self.spec.networks
        for cand in (kind, network_of(kind)):
            if cand in nets:
                return cand, False
        if "random" in nets:
            return "random", True
        raise ConfigError(f"model {self.name}: no completion network for {kind!r} patterns and no 'random' network "
                          f"to fall back to (networks: {', '.join(sorted(nets)) or 'none'})")

    def predictor(self, kind: str = "importance", completion: str | None = None):
        """The :class:`~qguide.predictors.Predictor` that :meth:`complete` uses for ``kind`` (with
        ``completion``, default the sampler's)."""
        from qguide.predictors import create_predictor

        net, fallback = self._network_for(kind, completion)
        if net is None:  # interpolation: no training, no network
            name = "linear" if (self.completion if completion is None else completion) == "linear" \
                else self.spec.predictor
            if (None, name) not in self._nets:
                self._nets[(None, name)] = create_predictor(name)
            return self._nets[(None, name)]
        if fallback and kind not in self._warned and self.verbose:
            self._warned.add(kind)
            warnings.warn(f"model {self.name} has no network trained on {kind!r} patterns; completing them with the "
                          f"'random' network (DepthReconRand)", stacklevel=3)
        if net not in self._nets:
            path = self.spec.networks[net]
            pred = create_predictor(self.spec.predictor, checkpoint=path, device=self.device,
                                    batch_size=self.batch_size)
            if self.backend == "onnxruntime":
                from qguide.sensor.onnx_backend import onnx_network

                onnx_network(pred, self._onnx_file(path), self._trace_shape(), self.spec.depth_threshold)
            self._nets[net] = pred
        return self._nets[net]

    # ---------------------------------------------------------------- Q-hat and patterns
    def qhat(self, rgb, at: str = "frame") -> np.ndarray:
        """Q-hat (paper Step 3): (H, W) or (N, H, W) float32 >= 0.

        RGB2Q runs at ``scale(shape) * qhat_scale`` of the frame (resolution rule).

        Parameters
        ----------
        rgb : ndarray (H, W, 3) or (N, H, W, 3) uint8
        at : str
            ``"frame"``: resampled bilinearly to the frame's size (H, W); ``"rgb2q"``: at RGB2Q's
            own resolution, as the importance pattern starts from it (it pre-blurs there, then
            resamples: :func:`qguide.patterns.resample.upsample_smooth`).
        """
        if at not in ("frame", "rgb2q"):
            raise ConfigError(f"at must be 'frame' or 'rgb2q', got {at!r}")
        rgb, single = _as_batch_rgb(rgb)
        if at == "rgb2q":
            q, self.timings = self._qhat_lowres(rgb)
        else:
            q = self._qhat(rgb)
        return q[0] if single else q

    def _qhat(self, rgb: np.ndarray, pre=None) -> np.ndarray:
        """Q-hat of the (N, H, W, 3) frames at their size; ``pre``: their ``_qhat_lowres`` computed already."""
        q, self.timings = self._qhat_lowres(rgb) if pre is None else (pre[0], dict(pre[1]))
        return _upsample_qhat(q, rgb.shape[1:3], self.timings)

    def _qhat_lowres(self, rgb: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
        """Q-hat at RGB2Q's resolution (resolution rule) and the seconds of its two steps."""
        model = self._load_rgb2q()
        h, w = rgb.shape[1:3]
        size = self._net_size((h, w), self.scale((h, w)) * self.qhat_scale)
        t0 = time.perf_counter()
        small = rgb if size == (h, w) else np.stack([_resize(f, size) for f in rgb])
        t1 = time.perf_counter()
        q = model.predict_q(small).astype(np.float32, copy=False)
        if not np.isfinite(q).all():
            raise DataError(f"model {self.name}: RGB2Q ({self.spec.rgb2q}) predicted {int((~np.isfinite(q)).sum())} "
                            f"non-finite Q-hat value(s) for these frames (NaN or infinity): no pattern from it")
        return q, {"rgb2q": time.perf_counter() - t1, "upsample": t1 - t0}

    def pattern(self, rgb, budget, kind: str = "importance", *, seed: int | None = 0, rng=None, valid=None,
                first=None, previous=None, grid_fraction: float | None = None, constraints=None,
                **constraint_fields) -> np.ndarray:
        """A sampling pattern with exactly ``budget`` samples from the RGB image alone.

        Parameters
        ----------
        rgb : ndarray (H, W, 3) or (N, H, W, 3) uint8
            Frames of any size (resolution rule in the module docstring).
        budget : int or float
            Samples per frame: a count, or a fraction of the frame in (0, 1).
        kind : str
            ``importance`` (Gaussian sampling of Q-hat with the model's sigma and blur, Step 4)
            or another registered kind: ``random`` (seeded), ``random_valid`` (needs
            ``valid``), ``grid``, ``superpixel``.
        seed : int, optional
            Seed of ``random`` / ``random_valid`` in [0, 2**63 - 1] (a batch draws its frames in
            turn from one generator).
        rng : numpy.random.Generator, optional
            Used instead of ``seed``.
        valid : ndarray (H, W) or (N, H, W) bool, optional
            Where ``random_valid`` may sample (bool, or exactly 0/1; each frame with a valid pixel).
        first : ndarray (H, W) or (N, H, W), optional
            For a two-pass kind (``twopass_rule``, ``twopass``): metres the sensor returned at the pixels of
            :meth:`first_pass` (0 or NaN: no return; nothing outside them). The pattern then
            holds those pixels and places the rest.
        previous : ndarray (H, W) or (N, H, W), optional
            For a two-pass kind in a sequence: the depth completed for the previous frame
            (metres, 0 = unknown). The second pass's map then adds its depth edges to the first
            pass's (:func:`qguide.patterns.twopass.with_previous`; it helped at a camera's full
            frame rate and not at a third of it, ``docs/results/video_prior.md``).
        grid_fraction : float, optional
            For ``importance`` and the other one-pass importance kinds: the coarse grid's share
            alpha of Step 4 for this call, in [0, 1) (default: the model's chosen one). The
            pattern check of a sequence sets it (:mod:`qguide.sensor.patterncheck`).
        constraints : SensorConstraints, optional
            Sensor constraints; or give their fields as keyword arguments instead.
        **constraint_fields
            ``max_per_row``, ``column_bands``, ``max_per_band``, ``min_distance``, ``roi``,
            ``max_range_mask`` (:class:`~qguide.patterns.SensorConstraints`).

        Returns
        -------
        ndarray of bool, (H, W) or (N, H, W)
            Exactly ``budget`` True per frame, satisfying the constraints.

        Raises
        ------
        ConfigError
            Unknown kind or constraint, a kind that needs more than RGB (oracle, gofer), a
            budget larger than the frame, infeasible constraints.
        DataError
            Not an (N, H, W, 3) uint8 image; a ``valid`` mask that is not boolean, of another
            shape or without a valid pixel.
        """
        return self._pattern_from(rgb, budget, None, kind, seed=seed, rng=rng, valid=valid, first=first,
                                  previous=previous, grid_fraction=grid_fraction, constraints=constraints,
                                  **constraint_fields)

    def _pattern_from(self, rgb, budget, pre, kind: str = "importance", *, seed: int | None = 0, rng=None,
                      valid=None, first=None, previous=None, grid_fraction: float | None = None, constraints=None,
                      **constraint_fields) -> np.ndarray:
        """:meth:`pattern`, given ``pre``: ``_qhat_lowres(rgb)`` computed already (or None)."""
        from qguide.patterns import make_pattern, resolve_budget
        from qguide.patterns.constraints import SensorConstraints
        from qguide.patterns.kinds import get_kind

        rgb, single = _as_batch_rgb(rgb)
        k = get_kind(kind)
        n, h, w = rgb.shape[:3]
        B = resolve_budget(budget, (h, w))
        if k.when == "stage":
            raise ConfigError(f"the {kind!r} pattern is built by its own closed-loop stage, not from one RGB frame; "
                              f"kinds from RGB: {', '.join(self.kinds)}")
        if k.when == "importance" and k.map_source == "q":
            raise ConfigError(f"the {kind!r} pattern samples the true Q map, which needs ground-truth depth; "
                              f"use kind='importance' (Q-hat from RGB)")
        if k.two_pass and first is None:
            raise ConfigError(f"the {kind!r} pattern needs first= (the depths measured at Sampler.first_pass's pixels)")
        if (first is not None or previous is not None) and not k.two_pass:
            raise ConfigError(f"{'first' if first is not None else 'previous'}= is for two-pass kinds "
                              f"({_two_pass_names()}), not {kind!r}")
        cons = _make_constraints(constraints, constraint_fields, SensorConstraints)
        if k.two_pass and cons is not None:
            raise ConfigError(f"the {kind!r} pattern does not take sensor constraints yet (its first pass is the grid)")
        if k.region == "valid":
            if valid is None:
                raise ConfigError(f"the {kind!r} pattern needs valid= (a boolean mask of pixels with a return)")
            valid = as_valid_mask(valid, (n, h, w))
        seed = check_seed(seed)
        if rng is None:
            rng = np.random.default_rng(0 if seed is None else seed)
        elif not isinstance(rng, np.random.Generator):
            raise ConfigError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        params = self.sampling_for((h, w), B, kind)
        if grid_fraction is not None:
            if k.when != "importance" or k.two_pass:
                raise ConfigError(f"grid_fraction= is for one-pass importance kinds, not {kind!r}")
            from qguide.patterns._checks import check_grid_fraction

            params["grid_fraction"] = check_grid_fraction(grid_fraction)
        if k.two_pass:
            out, q, timings = self._two_pass(self.map_kind(kind), rgb, first, B, params, previous)
            if out is not None:
                self.timings = timings
                return out[0] if single else out
        elif k.when == "importance" and k.map_source == "rgb":  # a hand-made map of the RGB image (edges)
            t = time.perf_counter()
            q = np.stack([np.asarray(k.map_fn(rgb[i]), dtype=np.float32) for i in range(n)])
            timings = {"map": time.perf_counter() - t}
        elif k.when == "importance":
            from qguide.sensor.online import fused_size, importance_masks

            small, timings = self._qhat_lowres(rgb) if pre is None else (pre[0], dict(pre[1]))
            if fused_size(small.shape[1:], (h, w)):  # resampling and pre-blur in one operator
                out, self.timings = importance_masks(small, (h, w), B, params, cons, timings)
                return out[0] if single else out
            q = _upsample_qhat(small, (h, w), timings)
        else:
            q, timings = None, {}
        t = time.perf_counter()
        out = np.empty((n, h, w), dtype=bool)
        for i in range(n):
            out[i] = make_pattern(kind, (h, w), B, rng=rng, rgb=rgb[i], q=None if q is None else q[i],
                                  valid=None if valid is None else valid[i], sigma=params["sigma"],
                                  smoothing=params["smoothing"], grid_fraction=params["grid_fraction"],
                                  border=int(params["border"]), compactness=params["compactness"], constraints=cons)
        timings["sampling"] = time.perf_counter() - t
        self.timings = timings
        return out[0] if single else out

    def two_pass_size(self, shape) -> tuple[int, int]:
        """Where a two-pass kind's second-pass map is computed for frames of ``shape`` (H, W).

        The training scale (RGB2Q's size at ``qhat_scale`` 1, :meth:`scale`) with
        ``twopass_at="training"`` (the default), so that the map's first pass has the training
        density (:mod:`qguide.sensor.twopass_scale`); the frame's own size at the training scale,
        for a model without a training size, or with ``twopass_at="frame"``.
        """
        h, w = _check_shape(shape, "frame shape")
        if self.twopass_at == "frame":
            return h, w
        return self._net_size((h, w), self.scale((h, w)))

    def _two_pass(self, k, rgb: np.ndarray, first, B: int, params: dict, previous):
        """(masks or None, map or None, timings) of a two-pass kind: the masks when the map was made at
        the training scale and resampled to the frame (the fused path of Q-hat); else the frame-size map."""
        from qguide.sensor.online import fused_size, importance_masks

        n, h, w = rgb.shape[:3]
        small = self.two_pass_size((h, w))
        t = time.perf_counter()
        tr = self._translator(k.name) if k.learned_map else None
        g = self._guide_ahead.take(k.name, rgb[0]) if n == 1 else None  # a pending guide serves one second pass
        q = _two_pass_maps(k, rgb, first, B, params["grid_fraction"], previous, tr, small,
                           None if g is None else [g])
        timings = {"map": time.perf_counter() - t}
        if g is not None:  # the guide's map came from first_pass: what was left of it when the returns came
            timings["guide wait"] = self._guide_ahead.waited
        if fused_size(small, (h, w)):  # the map at the training scale: blurred there, resampled, sampled
            out, timings = importance_masks(q, (h, w), B, params, None, timings)
            return out, None, timings
        return None, _upsample_qhat(q, (h, w), timings), timings

    def stream(self, frames, budget, kind: str = "importance", *, sense=None, on_frame=None, overlap: bool = True,
               stats=None, check="sequence", pattern_check="auto", **pattern_options):
        """Patterns (and dense depth) for a sequence of frames, RGB2Q running one frame ahead.

        Parameters
        ----------
        frames : iterable of ndarray (H, W, 3) uint8
            The camera's frames, one at a time (any sizes; a size seen before reuses its cached
            operator and buffers). With ``overlap`` the iterator is read in a worker thread.
        budget : int or float
            Samples per frame, as for :meth:`pattern`.
        kind : str
            The pattern kind, as for :meth:`pattern`.
        sense : callable ``(index, mask) -> sparse``, optional
            The sensor: given frame ``index``'s pattern, its returns (metres, 0 = none); each
            frame is then completed (:meth:`complete` with the kind's network).
        on_frame : callable ``(StreamFrame) -> None``, optional
            Called with every result before it is yielded.
        overlap : bool
            Run the RGB resize and RGB2Q of frame ``t + 1`` in a worker thread while frame ``t``
            is sampled and completed (PyTorch and the sampling kernel release the GIL).
        stats : StreamStats, optional
            Receives the per-frame seconds; by default a new one, kept as :attr:`stream_stats`.
        check : str or SequenceCheck
            How ``completion="auto"`` decides with ``sense``: ``"sequence"`` (default) checks the
            first frames and then one in ten, completing the others with the running decision of
            :class:`~qguide.sensor.selfcheck.SequenceCheck` (kept as :attr:`stream_check`), so that
            most frames cost one completion instead of ``2 * check_folds + 1``; ``"background"``:
            the checks after the warm-up in a worker thread, each used from ten frames on
            (``SequenceCheck(lag=10)``), every frame completed at once; ``"frame"`` checks every
            frame (:meth:`complete` frame by frame); or a ``SequenceCheck`` of your own.
        pattern_check : None, str or PatternCheck
            With ``sense`` and ``kind="importance"``: ``"sequence"`` (or a
            :class:`~qguide.sensor.patterncheck.PatternCheck`, kept as :attr:`stream_pattern_check`)
            grows the coarse grid's share of the next frames where Q-hat does not agree with the
            held-out errors of the samples so far (a room its RGB2Q never saw); each result says its
            ``grid_share``. ``"auto"`` (default): that where it applies; None / ``"off"``: never.
        **pattern_options
            ``seed``, ``rng``, ``valid``, ``constraints`` or constraint fields, as for :meth:`pattern`
            (the same for every frame: ``seed`` gives every frame the same draw, as calling
            :meth:`pattern` on each would).

        Yields
        ------
        StreamFrame
            ``index``, ``mask`` (exactly ``budget`` samples, the same as :meth:`pattern` of the
            frame), ``dense`` (with ``sense``), ``latency`` (seconds from the frame being read
            to its result), ``choice`` (what completed it) and ``checked`` (whether the
            self-check ran on it). Per-frame percentiles: ``sampler.stream_stats.summary()``.

        Examples
        --------
        >>> s = Sampler.from_pretrained("indoor", device="cpu")          # doctest: +SKIP
        >>> for r in s.stream(camera_frames(), 0.01, sense=lidar):       # doctest: +SKIP
        ...     publish(r.dense)
        >>> s.stream_stats.summary()["latency"]                           # doctest: +SKIP
        {'p50': ..., 'p95': ..., 'max': ...}
        """
        from qguide.patterns.kinds import get_kind
        from qguide.sensor.online import StreamStats, stream
        from qguide.sensor.patterncheck import as_pattern_check

        k = get_kind(kind)
        needs_q = k.from_qhat

        def prepare(frame):
            rgb, single = _as_batch_rgb(frame)
            if not single:
                raise DataError(f"stream takes one (H, W, 3) frame at a time, got shape {rgb.shape}")
            return rgb, (self._qhat_lowres(rgb) if needs_q else None)

        self.stream_stats = StreamStats() if stats is None else stats
        self.stream_check = _sequence_check(check, self.check_margin, self.check_weights)
        self.stream_pattern_check = as_pattern_check("off" if sense is None and pattern_check == "auto"
                                                     else pattern_check, kind, "stream")
        if self.stream_pattern_check is not None and sense is None:
            raise ConfigError("stream: pattern_check needs sense= (it reads the samples the sensor returned)")
        return stream(self, frames, budget, prepare, kind=kind, sense=sense, on_frame=on_frame, overlap=overlap,
                      stats=self.stream_stats, check=self.stream_check, pattern_check=self.stream_pattern_check,
                      **pattern_options)

    # ---------------------------------------------------------------- completion
    def complete(self, rgb, sparse, kind: str = "importance", budget=None, completion: str | None = None) -> np.ndarray:
        """Dense depth from the RGB image and sparse samples (Step 5's network for ``kind``).

        The network runs at the size where the samples have its training density
        (:func:`qguide.sensor.density.completion_size`: the frame's own size when the budget's
        share of the pixels is the training share). A model with a native-resolution network
        (:attr:`SamplerSpec.native`, :func:`qguide.sensor.models.add_native_network`) completes
        frames of its training size and density with it instead, for every kind: it runs at 1/r
        of the frame with every sample in its own channel (:class:`qguide.nets.unet.UNet`'s
        ``unshuffle``); :attr:`last_network` says which network completed each frame. With ``completion="auto"`` (the default) the
        self-check (:mod:`qguide.sensor.selfcheck`) holds out each fold of the frame's samples in turn,
        completes from the rest with the network and with linear interpolation, and the frame is
        completed with the blend ``w * network + (1 - w) * interpolation`` whose error at the
        held-out samples is lowest (``w`` in :attr:`check_weights`); :attr:`last_choice` and
        :attr:`last_weight` say which.

        Parameters
        ----------
        rgb : ndarray (H, W, 3) or (N, H, W, 3) uint8
        sparse : ndarray (H, W) or (N, H, W)
            Measured depth in metres at the sampled pixels, 0 (or NaN) elsewhere: finite, in
            [0, :data:`~qguide.sensor.inputs.MAX_SPARSE_DEPTH`], at least one sample per frame.
        kind : str
            The pattern kind the samples follow: completed by the network trained on that kind
            (:meth:`network_for`; the random network when the model has none, with a warning).
        budget : int, optional
            The pattern's sample count B, samples without a return included (it sets the
            density); default: the samples with a depth in each frame.
        completion : str or float, optional
            ``"auto"``, ``"network"``, ``"linear"`` or the network's weight in [0, 1] for this call
            only (default: the sampler's ``completion``); :meth:`stream` gives the running weight of
            its sequence check (:class:`~qguide.sensor.selfcheck.SequenceCheck`) between the frames
            it checks.

        Returns
        -------
        ndarray (H, W) or (N, H, W) float32
            Metres, >= 0.

        Raises
        ------
        DataError
            Bad image, sparse depth of another size, negative, infinite or implausibly large
            depth (the range is in the message), a frame without any sample.
        ConfigError
            Unknown kind, or a model without completion networks.
        """
        mode = self.completion if completion is None else _completion_mode(completion)
        rgb, single = _as_batch_rgb(rgb)
        n, h, w = rgb.shape[:3]
        sp = _as_batch_sparse(sparse, (n, h, w))
        pred = self.predictor(kind, completion=mode)
        name = self._network_for(kind, completion=mode)[0]
        learned = name is not None
        self.timings = {"network": 0.0, "check": 0.0}
        out, self.last_choice, self.last_weight, self.last_check = [], [], [], []
        self.last_network = []
        for i in range(n):
            if not learned:  # interpolation (forced, or a model without networks) at the frame's size
                out.append(pred.predict(rgb[i:i + 1], sp[i:i + 1])[0])
                self.last_choice.append("linear" if mode == "linear" else self.spec.predictor)
                self.last_weight.append(0.0 if mode == "linear" else 1.0)
                self.last_check.append(None)
                self.last_network.append(None)
                continue
            net, size, which = self._completion_net(pred, name, sp[i], budget)
            y, weight, chk = self._complete_one(net, rgb[i], sp[i], size, mode)
            self.last_network.append(which)
            out.append(y)
            self.last_choice.append(choice_name(weight))
            self.last_weight.append(weight)
            self.last_check.append(chk)
        y = np.stack(out).astype(np.float32, copy=False)
        return y[0] if single else y

    def _network_pass(self, pred, rgb: np.ndarray, sparse: np.ndarray, size, interp=None) -> np.ndarray:
        """One frame through the network at ``size`` (resized RGB, scattered samples), back at (H, W);
        ``interp``: the frame's :class:`_Interpolations`, whose interpolation of these samples is the
        network's linear prior (None: the network computes its own)."""
        h, w = sparse.shape
        if tuple(size) != (h, w):
            rgb, sparse = _resize(rgb, size), scatter_sparse(sparse, size)
        kw = {}
        if interp is not None and getattr(pred, "linear_prior", False) and (sparse > 0).any():
            kw["priors"] = interp(sparse)[None]  # == nets.common.linear_prior of samples >= 0 with at least one
        y = pred.predict(rgb[None], sparse[None], **kw)
        return y[0] if tuple(size) == (h, w) else np.maximum(_resize(y[0], (h, w)), 0.0)

    def _linear(self):
        if "__linear__" not in self._nets:
            from qguide.predictors import create_predictor

            self._nets["__linear__"] = create_predictor("linear")
        return self._nets["__linear__"]

    def _complete_one(self, pred, rgb: np.ndarray, sparse: np.ndarray, size, mode):
        """(dense, the network's weight, SelfCheck or None) of one frame with a network at ``size``."""
        interp = _Interpolations()
        t0 = time.perf_counter()
        y_net = self._network_pass(pred, rgb, sparse, size, interp)
        t1 = time.perf_counter()
        self.timings["network"] += t1 - t0
        if mode != "auto":
            w = 1.0 if mode == "network" else float(mode)
            return _blend(y_net, w, lambda: interp(sparse)), w, None
        chk = self._check_one(pred, rgb, sparse, size, interp)
        y = _blend(y_net, chk.weight, lambda: interp(sparse))
        self.timings["check"] += time.perf_counter() - t1
        return y, chk.weight, chk

    def _check_one(self, pred, rgb: np.ndarray, sparse: np.ndarray, size, interp=None):
        """The :func:`~qguide.sensor.selfcheck.self_check` of one frame, its network at ``size``
        (touches no state of the sampler but its loaded networks: a worker thread may run it).
        ``interp``: the frame's :class:`_Interpolations` (None: a new one)."""
        from qguide.sensor.selfcheck import self_check

        interp = _Interpolations() if interp is None else interp
        dt = self.spec.depth_threshold
        return self_check(lambda s: self._network_pass(pred, rgb, s, size, interp), interp,
                          sparse, self.check_folds, 0, self.spec.metric or "rmse",
                          math.inf if dt is None else float(dt), self.check_margin, self.check_weights)

    def check(self, rgb, sparse, kind: str = "importance", budget=None):
        """The self-check of one frame on its own samples, without completing it.

        What ``completion="auto"`` decides on (:meth:`complete`, :mod:`qguide.sensor.selfcheck`):
        each fold of the samples held out in turn, the rest completed by the network and by
        interpolation, the blends compared at the held-out samples. :meth:`stream` runs it in a
        worker thread with a background :class:`~qguide.sensor.selfcheck.SequenceCheck` (``lag``).

        Parameters
        ----------
        rgb : ndarray (H, W, 3) uint8
        sparse : ndarray (H, W)
            The frame's samples, as for :meth:`complete`.
        kind, budget
            As for :meth:`complete`.

        Returns
        -------
        SelfCheck or None
            None when the model completes ``kind`` by interpolation (nothing to check).
        """
        rgb, single = _as_batch_rgb(rgb)
        if not single:
            raise DataError(f"check takes one (H, W, 3) frame, got shape {rgb.shape}")
        sp = _as_batch_sparse(sparse, rgb.shape[:3])[0]
        name = self._network_for(kind, completion="auto")[0]
        if name is None:
            return None
        net, size, _ = self._completion_net(self.predictor(kind, completion="auto"), name, sp, budget)
        return self._check_one(net, rgb[0], sp, size)

    def _completion_net(self, pred, name: str, sparse: np.ndarray, budget):
        """(network, size, name) that completes one frame's samples: the model's native network at the
        frame's size when the frame is its training size and density (:func:`~qguide.sensor.spec.native_matches`),
        else ``pred`` (the network of kind ``name``) at :meth:`_completion_size`."""
        from qguide.sensor.spec import native_matches

        b = int((sparse > 0).sum()) if budget is None else int(budget)
        if native_matches(self.spec.native, sparse.shape, b, self.scale_tolerance):
            return self.native_predictor(), tuple(sparse.shape), "native"
        return pred, self._completion_size(sparse, b), name

    def native_predictor(self):
        """The model's native-resolution completion network as a :class:`~qguide.predictors.Predictor`
        (:attr:`SamplerSpec.native`; it runs with torch under either backend), None when it has none."""
        if not self.spec.native:
            return None
        if "__native__" not in self._nets:
            from qguide.predictors import create_predictor

            self._nets["__native__"] = create_predictor(self.spec.predictor, checkpoint=self.spec.native["file"],
                                                        device=self.device, batch_size=self.batch_size)
        return self._nets["__native__"]

    def _completion_size(self, sparse: np.ndarray, budget) -> tuple[int, int]:
        """Where the network completes one frame's samples: :func:`~qguide.sensor.density.completion_size`
        for the budget (default: the samples with a depth)."""
        from qguide.sensor.density import completion_size

        b = int((sparse > 0).sum()) if budget is None else int(budget)
        return completion_size(sparse, b, self.spec.train_shape, self.spec.train_budget, self.scale_tolerance)

    def sense(self, depth, mask, depth_threshold: float | None = None) -> np.ndarray:
        """What the sensor returns: ground truth at the pattern's pixels, 0 elsewhere and beyond DT.

        ``depth_threshold`` defaults to the model's DT (no limit when it has none).
        """
        from qguide.qmaps import sparse_from_mask

        dt = self.spec.depth_threshold if depth_threshold is None else depth_threshold
        dt = float("inf") if dt is None else _check_dt(dt)
        depth = np.asarray(depth, dtype=np.float32)
        mask = np.asarray(mask, dtype=bool)
        if depth.shape != mask.shape or depth.ndim not in (2, 3):
            raise DataError(f"sense: depth {depth.shape} and mask {mask.shape} must be one (H, W) or (N, H, W) shape")
        if depth.ndim == 2:
            return sparse_from_mask(depth, mask, dt)
        return np.stack([sparse_from_mask(d, m, dt) for d, m in zip(depth, mask)])


# -------------------------------------------------------------------- helpers
class _Interpolations:
    """Linear interpolation of one frame's sample sets, each triangulated once.

    The self-check interpolates every fold twice (the network's linear prior and the interpolation
    it is blended with), and the frame's full samples twice again; a call with samples seen
    before returns the array computed then (the same values: the result depends on the samples
    alone). :func:`qguide.predictors.interpolation.linear_interpolate` of (H, W) float32 samples,
    as :class:`~qguide.predictors.interpolation.LinearInterpolation` computes it. One frame's
    worth: make one per frame.
    """

    def __init__(self):
        self._memo: dict = {}

    def __call__(self, sparse: np.ndarray) -> np.ndarray:
        from qguide.predictors.interpolation import linear_interpolate

        s = np.asarray(sparse, dtype=np.float32)
        at = np.flatnonzero(s)
        key = (s.shape, at.tobytes(), s.ravel()[at].tobytes())
        y = self._memo.get(key)
        if y is None:
            y = self._memo[key] = linear_interpolate(s)
        return y


def _completion_mode(value):
    """``"auto"``, ``"network"``, ``"linear"``, or the network's weight in [0, 1] (0 and 1 are
    ``"linear"`` and ``"network"``)."""
    if isinstance(value, str):
        if value in _COMPLETIONS:
            return value
    elif not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating)):
        w = float(value)
        if 0.0 <= w <= 1.0:
            return "linear" if w == 0.0 else "network" if w == 1.0 else w
    raise ConfigError(f"completion must be one of {', '.join(_COMPLETIONS)} or the network's weight in [0, 1], "
                      f"got {value!r}")


def _blend(y_net: np.ndarray, weight: float, linear) -> np.ndarray:
    """:func:`~qguide.sensor.selfcheck.blend` of ``y_net`` and ``linear()``; ``linear`` (a thunk)
    runs only when the weight needs it."""
    from qguide.sensor.selfcheck import blend

    return y_net if weight >= 1.0 else blend(y_net, np.asarray(linear(), dtype=np.float32), weight)


def _check_dt(dt) -> float:
    try:
        f = float(dt)
    except (TypeError, ValueError):
        f = float("nan")
    if not f > 0:  # NaN too; inf = no limit
        raise ConfigError(f"depth_threshold must be metres > 0, got {dt!r}")
    return f


def _check_shape(shape, what: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in shape)
    except (TypeError, ValueError):
        raise ConfigError(f"{what} must be (H, W), got {shape!r}") from None
    if h < 1 or w < 1:
        raise ConfigError(f"{what} must be positive, got {shape!r}")
    return h, w


def _make_constraints(constraints, fields: dict, cls):
    if constraints is not None and fields:
        raise ConfigError("give either constraints= or constraint keyword arguments, not both")
    if constraints is not None:
        if not isinstance(constraints, cls):
            raise ConfigError(f"constraints must be a SensorConstraints, got {type(constraints).__name__}")
        return constraints
    if not fields:
        return None
    known = _constraint_fields()
    for k in fields:
        if k not in known:
            hint = difflib.get_close_matches(k, known, n=1)
            raise ConfigError(f"unknown pattern option {k!r}" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                              + f"; sensor constraints: {', '.join(known)}")
    return cls(**fields)


def load_sampler(model: str, **options) -> Sampler:
    """A Sampler from a pretrained name, a model folder (``model.json``) or a run folder."""
    p = Path(str(model))
    if p.is_dir() and (p / "model.json").is_file():
        return Sampler.from_pretrained(p, **options)
    if p.is_dir() and (p / "config.toml").is_file():
        return Sampler.from_run(p, **options)
    if p.exists() or "/" in str(model) or str(model).startswith("."):
        raise ConfigError(f"{model}: neither a run folder (config.toml) nor a model folder (model.json)")
    return Sampler.from_pretrained(str(model), **options)
