"""What a model is made of: the files and parameters a :class:`~qguide.sensor.sampler.Sampler` loads.

:class:`SamplerSpec` names the RGB2Q checkpoint, the completion network of each pattern kind and
the parameters of Gaussian sampling (paper Steps 3-5); :func:`spec_from_run` reads one from a
finished run folder. Both :mod:`qguide.sensor.sampler` and :mod:`qguide.sensor.models` (pretrained models)
build on it, so it imports neither.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from qguide.core.errors import ConfigError, QGuideError
from qguide.core.defaults import PAPER_GRID_FRACTION, recorded_grid_fraction

__all__ = ["KIND_MAPS", "SAMPLING_DEFAULTS", "SCALE_TOLERANCE", "SamplerSpec", "check_kind_sampling", "check_qhat_scale", "check_sampling",
           "check_train_shape_budget", "spec_from_run"]

#: sampling parameters a model carries, with the defaults of the pipeline's configuration
SAMPLING_DEFAULTS: dict[str, float] = {"sigma": 2.0, "smoothing": 0.0, "grid_fraction": PAPER_GRID_FRACTION,
                                       "border": 0, "compactness": 20.0}
#: a frame whose scale is within this fraction of the training scale runs at its own size
SCALE_TOLERANCE = 0.25
@dataclass(frozen=True)
class SamplerSpec:
    """The files and parameters of a model (what :class:`Sampler` loads).

    Attributes
    ----------
    rgb2q : Path or None
        RGB2Q checkpoint (safetensors + sidecar); None: no importance patterns.
    networks : dict kind -> Path
        Depth-completion checkpoint trained on each pattern kind.
    sampling : dict
        ``sigma``, ``smoothing``, ``grid_fraction``, ``border`` (importance) and ``compactness``
        (superpixels).
    predictor : str
        Registry name of the completion predictor (``fusionnet``, ..., or ``linear``).
    train_shape : (int, int) or None
        (H0, W0) of the training frames; None: every frame runs at its own size.
    train_budget : int or None
        B0, the training budget; None: sigma is not rescaled.
    depth_threshold, metric : float, str, optional
        DT and M of the run (simulation defaults).
    qhat_scale : float
        Default resolution factor of RGB2Q (1: the training scale).
    name, source : str
        Shown in messages (model name, run or model folder).
    onnx_dir : Path, optional
        A folder written by :func:`qguide.sensor.onnx_export.export_onnx` for this model.
    kind_sampling : dict kind -> dict, optional
        ``sigma``, ``smoothing`` (and ``grid_fraction``) chosen for other importance kinds whose
        map is made from RGB alone (``edges``: the image gradient), each tuned by the run's sigma
        stage like ``importance``'s; a kind or key missing here uses ``sampling``'s. A learned
        two-pass kind whose run found on validation that its map does not beat its rule's holds
        ``map = "rule"`` (with the rule's sigma, blur and share): it then maps with the rule.
    translators : dict name -> Path, optional
        The two-pass translators (``rgbd2q``) a learned two-pass kind (``twopass``) needs, by
        name; a model without one has no such kind.
    native : dict, optional
        A completion network trained at a camera's own resolution (a U-Net with ``unshuffle``,
        :class:`qguide.nets.unet.UNet`): ``{"file": Path, "shape": (H, W), "budget": B}``, the
        frames and sample count it was trained on. :meth:`Sampler.complete` uses it, for every
        kind, on frames of that size at that density (:func:`native_matches`); empty: none
        (``model.json``'s ``native_network``, checked by :func:`qguide.sensor.models.spec_from_model_dir`).
    """

    rgb2q: Path | None
    networks: Mapping[str, Path]
    sampling: Mapping[str, float]
    predictor: str = "fusionnet"
    train_shape: tuple[int, int] | None = None
    train_budget: int | None = None
    depth_threshold: float | None = None
    metric: str | None = None
    qhat_scale: float = 1.0
    name: str = ""
    source: str = ""
    onnx_dir: Path | None = None
    extra: dict = field(default_factory=dict, compare=False)
    kind_sampling: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    translators: Mapping[str, Path] = field(default_factory=dict)
    native: Mapping[str, Any] = field(default_factory=dict)


def check_sampling(sampling: Mapping[str, Any] | None) -> dict[str, float]:
    out = dict(SAMPLING_DEFAULTS)
    for k, v in dict(sampling or {}).items():
        if k not in SAMPLING_DEFAULTS:
            hint = difflib.get_close_matches(str(k), SAMPLING_DEFAULTS, n=1)
            raise ConfigError(f"sampling: unknown key {k!r}" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                              + f"; known: {', '.join(SAMPLING_DEFAULTS)}")
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ConfigError(f"sampling.{k} must be a number, got {v!r}") from None
        if not math.isfinite(f) or f < 0 or (k in ("sigma", "compactness") and f <= 0) \
                or (k == "grid_fraction" and f >= 1) or (k == "border" and not f.is_integer()):
            bound = {"sigma": "> 0", "compactness": "> 0", "grid_fraction": "in [0, 1)",
                     "border": "(an integer) >= 0"}.get(k, ">= 0")
            raise ConfigError(f"sampling.{k} must be a finite number {bound}, got {v!r}")
        out[k] = int(f) if k == "border" else f
    return out


#: what a learned two-pass kind may map with (``kind_sampling.<kind>.map``; absent: ``learned``)
KIND_MAPS = ("learned", "rule")


def check_kind_sampling(kind_sampling: Mapping[str, Any] | None) -> dict[str, dict[str, Any]]:
    """Validated :attr:`SamplerSpec.kind_sampling`: kind -> {``sigma`` > 0, ``smoothing`` >= 0,
    optionally ``grid_fraction`` in [0, 1) and, for a learned two-pass kind whose run kept its
    rule's map (``qguide.patterns.twopass.learned_map_check``), ``map = "rule"``}."""
    out = {}
    for kind, v in dict(kind_sampling or {}).items():
        if not isinstance(v, Mapping) or set(v) - {"sigma", "smoothing", "grid_fraction", "map"} or "sigma" not in v:
            raise ConfigError(f"kind_sampling.{kind} must be a table of sigma (and smoothing, grid_fraction, map), "
                              f"got {v!r}")
        got = check_sampling({key: x for key, x in v.items() if key != "map"})
        out[str(kind)] = {"sigma": got["sigma"], "smoothing": got["smoothing"] if "smoothing" in v else 0.0}
        if "grid_fraction" in v:
            out[str(kind)]["grid_fraction"] = got["grid_fraction"]
        if "map" in v:
            if v["map"] not in KIND_MAPS:
                raise ConfigError(f"kind_sampling.{kind}.map must be one of {', '.join(KIND_MAPS)}, got {v['map']!r}")
            if v["map"] == "rule":  # (learned: the default, not written)
                out[str(kind)]["map"] = "rule"
    return out


#: the smallest training frame side a model may record (the networks' smallest input)
MIN_TRAIN_SIDE = 8


def check_train_shape_budget(shape, budget, where: str = "") -> tuple[tuple[int, int] | None, int | None]:
    """A model's (H0, W0) and B0: None, or integers with H0, W0 >= 8 and 1 <= B0 <= H0 * W0.

    ``where`` (a file) prefixes the message.
    """
    pre = f"{where}: " if where else ""
    if shape is not None:
        try:
            vals = [float(v) for v in shape]
        except (TypeError, ValueError):
            vals = []
        if len(vals) != 2 or not all(math.isfinite(v) and v.is_integer() and v >= MIN_TRAIN_SIDE for v in vals):
            raise ConfigError(f"{pre}train_shape must be [H, W], integers >= {MIN_TRAIN_SIDE}, got {shape!r}")
        shape = (int(vals[0]), int(vals[1]))
    if budget is not None:
        try:
            b = float(budget)
        except (TypeError, ValueError):
            b = float("nan")
        top = shape[0] * shape[1] if shape is not None else math.inf
        if isinstance(budget, bool) or not (math.isfinite(b) and b.is_integer() and 1 <= b <= top):
            rng = f"[1, {top}] (the training frame's pixels)" if shape is not None else ">= 1"
            raise ConfigError(f"{pre}train_budget must be an integer in {rng}, got {budget!r}")
        budget = int(b)
    return shape, budget


def check_qhat_scale(v) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"qhat_scale must be a number in (0, 1], got {v!r}") from None
    if not math.isfinite(f) or not 0 < f <= 1:
        raise ConfigError(f"qhat_scale must be a number in (0, 1], got {v!r}")
    return f


def spec_from_run(rundir) -> SamplerSpec:
    """The :class:`SamplerSpec` of a finished run folder (see :meth:`Sampler.from_run`)."""
    import tomllib

    from qguide.core.atomic import read_json
    from qguide.core.config import defaults
    from qguide.patterns.kinds import KINDS
    from qguide.pipeline.layout import RunLayout
    from qguide.predictors import is_learned

    rundir = Path(rundir)
    lay = RunLayout(rundir)
    if not lay.config_file.is_file():
        raise ConfigError(f"{rundir}: not a run folder (no config.toml; qguide run writes one)")
    try:
        raw = tomllib.loads(lay.config_file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{lay.config_file}: unreadable configuration ({exc})") from None
    d = defaults()

    def key(name: str):
        sec, _, k = name.partition(".")
        return raw.get(sec, {}).get(k, d[name])

    if not lay.sigma_file.is_file():
        raise ConfigError(f"{rundir}: {lay.sigma_file.relative_to(rundir)} is missing (the sigma stage has not run)")
    chosen = read_json(lay.sigma_file).get("importance")
    if not isinstance(chosen, dict) or "sigma" not in chosen:
        raise ConfigError(f"{lay.sigma_file}: holds no chosen sigma for 'importance'")
    gf = recorded_grid_fraction(chosen, key("sampling.grid_fraction"))  # the share the sigma stage used
    sampling = {"sigma": chosen["sigma"], "smoothing": chosen.get("smoothing", 0.0),
                "grid_fraction": gf, "border": key("sampling.border"),
                "compactness": raw.get("sampling", {}).get("compactness", SAMPLING_DEFAULTS["compactness"])}
    predictor = str(key("predictor.name")).lower()
    nets = {}
    if is_learned(predictor):
        for name, k in KINDS.items():
            if not k.trains_own or k.when == "stage" or (k.when == "importance" and k.map_source == "q"):
                continue
            p = lay.checkpoint(name)
            if p.is_file():
                nets[name] = p
        if "random" not in nets:
            raise ConfigError(f"{rundir}: {lay.checkpoint('random').relative_to(rundir)} is missing "
                              f"(DepthReconRand, stage recon_random, has not run)")
    sig = read_json(lay.sigma_file)
    kind_sampling = {name: {"sigma": float(sig[name]["sigma"]), "smoothing": float(sig[name].get("smoothing", 0.0)),
                            **({"grid_fraction": float(sig[name]["grid_fraction"])}
                               if "grid_fraction" in sig[name] else {})}
                     for name, k in KINDS.items()
                     if k.when == "importance" and k.map_source in ("rgb", "first") and isinstance(sig.get(name), dict)
                     and "sigma" in sig[name]}
    translators = _run_translators(lay, kind_sampling)
    rgb2q = lay.rgb2q_checkpoint if lay.rgb2q_checkpoint.is_file() else None
    _verify_used(rundir, lay, rgb2q, nets, translators)
    shape, budget = _run_shape_budget(rundir, lay)
    return SamplerSpec(rgb2q, nets, check_sampling(sampling), predictor, shape, budget,
                       float(key("sampling.depth_threshold")), str(key("sampling.metric")), 1.0,
                       name=rundir.name, source=str(rundir), kind_sampling=check_kind_sampling(kind_sampling),
                       translators=translators)


def _run_translators(lay, kind_sampling: dict) -> dict:
    """The run's two-pass translators (stage ``rgbd2q``) whose kinds' sampling was chosen; their
    kinds' chosen sampling (``sigma_rgbd2q``) is added to ``kind_sampling``."""
    from qguide.core.atomic import read_json
    from qguide.patterns.kinds import KINDS

    out = {}
    for name, k in KINDS.items():
        ckpt = lay.stage_dir(str(k.translator)) / "best.safetensors" if k.learned_map else None
        sig = lay.sigma_file_of(name) if k.learned_map else None
        if ckpt is None or not ckpt.is_file() or not sig.is_file():
            continue
        chosen = read_json(sig).get(name)
        if isinstance(chosen, dict) and "sigma" in chosen:
            kind_sampling[name] = {"sigma": float(chosen["sigma"]), "smoothing": float(chosen.get("smoothing", 0.0)),
                                   "grid_fraction": float(chosen["grid_fraction"]),
                                   **({"map": "rule"} if chosen.get("map") == "rule" else {})}
            out[str(k.translator)] = ckpt
    return out


def _verify_used(rundir: Path, lay, rgb2q, nets, translators=None) -> None:
    """The run's files the model loads, checked against the hashes their stages recorded."""
    from qguide.sensor.verify import verify_run_files

    ckpts = [p for p in (rgb2q, *nets.values(), *(translators or {}).values()) if p is not None]
    sigmas = [lay.sigma_file] + [p.parent.parent / f"sigma_{p.parent.name}" / "sigma.json"
                                 for p in (translators or {}).values()]
    verify_run_files(rundir, [*sigmas, *ckpts, *(Path(str(p) + ".json") for p in ckpts)])


def _run_shape_budget(rundir: Path, lay) -> tuple[tuple[int, int] | None, int | None]:
    """(H0, W0) and B0 of a run: from Table 1 when evaluated, else from its data and sidecars."""
    from qguide.core.atomic import read_json

    if lay.table1_json.is_file():
        t = read_json(lay.table1_json)
        if "frame_shape" in t and "budget" in t:
            return (int(t["frame_shape"][0]), int(t["frame_shape"][1])), int(t["budget"])
    try:
        from qguide.core.config import load_config
        from qguide.pipeline.run import Run

        run = Run(rundir, load_config(lay.config_file), progress=False, log=lambda _m: None)
        return run.frame_shape(), run.budget()
    except QGuideError:
        return None, None


def native_matches(native: Mapping, shape, budget: int, tolerance: float) -> bool:
    """Whether a model's native network (``SamplerSpec.native``) completes a frame of ``shape`` with
    ``budget`` samples: the frame is its training size and the samples its training density, each
    within a factor ``1 + tolerance`` (the Sampler's ``scale_tolerance``).

    Examples
    --------
    >>> nat = {"file": None, "shape": (480, 640), "budget": 3072}
    >>> native_matches(nat, (480, 640), 3072, 0.25), native_matches(nat, (120, 160), 192, 0.25)
    (True, False)
    >>> native_matches(nat, (480, 640), 768, 0.25)  # a quarter of the density
    False
    """
    from qguide.sensor.density import density_factor

    if not native or budget < 1:
        return False
    (h, w), (H, W) = shape, native["shape"]
    lo, hi = 1.0 / (1.0 + tolerance), 1.0 + tolerance
    return lo <= h / H <= hi and lo <= w / W <= hi and \
        lo <= density_factor(shape, budget, native["shape"], native["budget"]) <= hi
