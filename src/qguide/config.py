"""The run configuration: typed sections, one declaration per setting.

A configuration is a :class:`Config` of seven sections (``run``, ``data``, ``sampling``,
``predictor``, ``rgb2q``, ``gofer``, ``evaluation``), each a dataclass whose fields are declared
with :func:`qguide._settings.setting` (type, default, range, meaning). That declaration is the
only place that holds a default: presets are TOML data over it, ``--set key=value`` and the CLI
flags map onto its fields, ``qguide config`` lists it, and the pipeline's stage fingerprints are
derived from the keys a stage declares it reads (:mod:`qguide.pipeline.engine`).

The training settings of the ``predictor`` and ``rgb2q`` sections are the library's own
:class:`qguide.training.settings.ReconSettings` and :class:`~qguide.training.settings.RGB2QSettings`
(the sections subclass them), so ``qguide run`` reaches every training setting that exists.

Unknown keys, wrong types and out-of-range values are :class:`~qguide.errors.ConfigError` with
one line naming the key (and, for a misspelt key, the nearest known one), raised when the
configuration is loaded, before any stage runs.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import numbers
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Iterator

from qguide._settings import coerce, describe, setting, validate_settings
from qguide.errors import ConfigError
from qguide.training.settings import ReconSettings, RGB2QSettings


@dataclass
class RunSection:
    """Identity of a run: seed, device, parallelism."""

    name: str = setting("run", "name shown in the report title")
    seed: int = setting(0, "run seed; every random stream derives from it and the frame name", ge=0, le=2**63 - 1)
    device: str = setting("auto", "auto | cpu | cuda | cuda:N (checked when the configuration is loaded)")
    workers: int = setting(0, "worker processes for per-frame stages (0 = all cores)", ge=0, le=1024, inert=True)


@dataclass
class DataSection:
    """Where the frames come from (the ``data`` and ``check`` stages)."""

    source: str = setting("synthetic", "synthetic | reference | a format name (7scenes, kitti, ...)")
    root: str = setting("", "dataset folder (not used for synthetic)")
    depth_scale: float = setting(256.0, "stored depth value per metre (reference layout)", gt=0, le=1e9)
    seed: int = setting(-1, "synthetic: seed of the generated scenes (-1 = run.seed; fix it to vary only the "
                            "training seed, e.g. in qguide sweep)", ge=-1, le=2**63 - 1)
    frames: int = setting(60, "synthetic: number of frames (70/15/15 % train/validation/test)", ge=3, le=100_000)
    width: int = setting(160, "synthetic: frame width", ge=16, le=8192)
    height: int = setting(96, "synthetic: frame height", ge=16, le=8192)
    resize: list = setting([], "optional [W, H] to resize every frame to (nearest for depth)",
                           items=(16, 8192, 2))
    max_frames: list = setting([], "optional [train, validation, test] caps on frames per split (0 = no cap)",
                               items=(0, 10_000_000, None))
    on_bad_frame: str = setting("fail", "what a bad frame in the dataset does", choices=("fail", "skip"))
    sources: list = setting([], "several datasets at once instead of source/root: a list of tables {format, root, "
                                "name, depth_scale, split_preset, max_frames, options} (qguide.data.sources)", new=True)


@dataclass
class SamplingSection:
    """The sampling problem (B, DT, M) and the method's sampling parameters (Steps 2 and 4)."""

    budget: float = setting(0.01, "B: a count, or a fraction of the frame (0 < B < 1)", gt=0, le=1e9)
    depth_threshold: float = setting(100.0, "DT in metres: samples beyond return nothing", gt=0, le=1e6)
    metric: str = setting("rmse", "error measure M (rmse, rel, mad or a registered one)")
    J: int = setting(100, "random patterns per Q map (Algorithm 1)", ge=1, le=100_000)
    qmap_region: str = setting("valid", "where Q-map random patterns are drawn", choices=("valid", "frame"))
    qmap_predictor: str = setting("", "predictor whose Q maps guide the sampling ('' = P itself, the paper's; "
                                  "or an interpolation such as linear, whose error RGB2Q follows more "
                                  "closely); P still completes every pattern", new=True)
    sigma: float | str = setting("auto", "Gaussian sampling sigma in px, or 'auto' (validation sweep)",
                                 gt=0, le=1024, choices=("auto",))
    sigma_grid: list = setting([], "sigmas tried by 'auto'; default scales with sqrt(H*W/B)",
                               items=(0.05, 1024, None))
    smoothing: float | str = setting("auto", "Gaussian pre-blur of Q/Q-hat in px (0 = paper), or 'auto'",
                                     ge=0, le=256, choices=("auto",))
    smoothing_grid: list = setting([0.0, 1.0, 2.0], "blurs tried by 'auto'", items=(0, 256, None))
    grid_fraction: float | str = setting("auto", "alpha: share of B on the coarse grid (paper 0.05), or 'auto' "
                                         "(chosen with sigma on validation)", ge=0, lt=1, choices=("auto",))
    grid_fraction_grid: list = setting([0.05, 0.15, 0.3, 0.5], "grid shares tried by 'auto'",
                                       items=(0, 0.99, None))
    grid_fraction_margin: float = setting(0.0, "'auto' keeps the smallest share of the grid unless another one "
                                          "lowers the validation error by more than this fraction", ge=0, lt=1)
    border: int = setting(0, "pixels of Q-hat border zeroed before sampling", ge=0, le=4096)
    compactness: float = setting(20.0, "SLIC compactness of the superpixel baseline", gt=0, le=1e4)


@dataclass
class PredictorSection(ReconSettings):
    """P, the depth-completion predictor, with its training settings (Steps 1 and 5)."""

    name: str = setting("fusionnet", "P: linear | nearest | fusionnet | unet | penet (or a registered one)")
    size: str = setting("cpu", "network size preset", choices=("tiny", "cpu", "paper"))
    prior: str = setting("auto", "dense prior the network corrects: auto (its size's: linear for tiny/cpu, none "
                         "for paper), linear (triangulated interpolation of the samples) or none",
                         choices=("auto", "linear", "none"))
    init_from_rand: bool = setting(True, "start DepthReconGrid/SP/Q from DepthReconRand's weights")
    finetune_epochs: int = setting(0, "epochs of the networks started from DepthReconRand (0 = epochs)",
                                   ge=0, le=100_000)
    branch_finetune_epochs: int = setting(0, "epochs of a further metric branch's networks, each started from the "
                                          "first branch's network of its kind (random, grid, superpixels) or from "
                                          "the branch's DepthReconRand (importance kinds); 0 = trained like the "
                                          "first branch's", ge=0, le=100_000)
    branch_importance_epochs: int = setting(0, "epochs of a further metric branch's importance networks "
                                            "(DepthReconQ, edges: their patterns differ between branches), "
                                            "each started from the branch's DepthReconRand; 0 = "
                                            "branch_finetune_epochs", ge=0, le=100_000)
    train_oracle: bool = setting(False, "train a separate network on oracle patterns")
    qmap_batch: int | str = setting("auto", "patterns per forward pass (Q maps, evaluation): a count, or "
                                    "'auto' = sized to the CPU caches, or the largest that fits the GPU",
                                    ge=1, le=4096, choices=("auto",))


@dataclass
class RGB2QSection(RGB2QSettings):
    """The RGB-to-Q translator and its training (Step 3)."""

    name: str = setting("pix2pixhd", "translator (qguide.rgb2q.available_translators())")
    size: str = setting("cpu", "translator size preset", choices=("tiny", "cpu", "paper"))
    ensemble: int = setting(1, "translators trained with seeds run.seed, run.seed + 1, ...; Q-hat is their mean "
                            "(1 = one translator, the paper's)", ge=1, le=16, new=True)


@dataclass
class GoferSection:
    """Gofer et al. 2021 (ensemble variance), a competitor row of Table 1."""

    enabled: bool = setting(False, "add Gofer et al. 2021 (ensemble variance) as a row of Table 1")
    K: int = setting(4, "phases of B/K samples", ge=1, le=1000)
    M: int = setting(5, "ensemble members, trained on disjoint subsets of the training split", ge=2, le=100)
    selection: str = setting("proportional", "how variance picks a phase's samples",
                             choices=("greedy", "proportional"))
    nms_radius: int = setting(0, "greedy only: minimum spacing of a phase's picks in px", ge=0, le=4096)
    epochs: int = setting(0, "epochs per ensemble member (0 = predictor.epochs)", ge=0, le=100_000)


@dataclass
class EvaluationSection:
    """The paper's protocol (Sec. 5) and the report."""

    metrics: list = setting([], "more error measures M, each with its own pipeline branch (Q maps, RGB2Q, sigma, "
                                "networks): Table 1 takes each column from the branch of its metric, as the paper "
                                "does; the first branch is sampling.metric")
    random_patterns: int = setting(10, "random patterns per test frame", ge=1, le=10_000)
    bootstrap: int = setting(2000, "bootstrap resamples for 95% confidence intervals", ge=0, le=1_000_000)
    figures: int = setting(4, "frames shown in the qualitative figures", ge=0, le=100)


SECTIONS: dict[str, type] = {"run": RunSection, "data": DataSection, "sampling": SamplingSection,
                             "predictor": PredictorSection, "rgb2q": RGB2QSection, "gofer": GoferSection,
                             "evaluation": EvaluationSection}


def _keys() -> list[str]:
    return [f"{s}.{f.name}" for s, cls in SECTIONS.items() for f in dataclasses.fields(cls)]


KEYS: tuple[str, ...] = tuple(_keys())


@dataclass
class Config:
    """A validated configuration: one attribute per section (``cfg.sampling.budget``).

    ``cfg["sampling.budget"]`` reads a key by its dotted name (as in TOML and ``--set``).
    """

    run: RunSection = dataclasses.field(default_factory=RunSection)
    data: DataSection = dataclasses.field(default_factory=DataSection)
    sampling: SamplingSection = dataclasses.field(default_factory=SamplingSection)
    predictor: PredictorSection = dataclasses.field(default_factory=PredictorSection)
    rgb2q: RGB2QSection = dataclasses.field(default_factory=RGB2QSection)
    gofer: GoferSection = dataclasses.field(default_factory=GoferSection)
    evaluation: EvaluationSection = dataclasses.field(default_factory=EvaluationSection)

    def __getitem__(self, key: str) -> Any:
        sec, name = _split_key(key, "key")
        return getattr(getattr(self, sec), name)

    def set(self, key: str, value: Any, where: str | None = None) -> None:
        """Set one key, checked against its declaration (``where`` names the source in errors)."""
        sec, name = _split_key(key, where or key)
        section = getattr(self, sec)
        setattr(section, name, coerce(type(section), name, value, f"{where + ': ' if where else ''}{key}"))

    def keys(self) -> Iterator[str]:
        return iter(KEYS)

    def __iter__(self) -> Iterator[str]:
        return iter(KEYS)

    def flat(self) -> dict[str, Any]:
        """Every key with its value (copies of lists)."""
        return {k: copy.deepcopy(self[k]) for k in KEYS}

    def copy(self) -> "Config":
        return copy.deepcopy(self)

    @property
    def branches(self) -> list[str]:
        """The error measures with a pipeline branch: ``sampling.metric`` first, then the
        others of ``evaluation.metrics``."""
        return list(dict.fromkeys([self.sampling.metric, *self.evaluation.metrics]))

    @property
    def learned(self) -> bool:
        """Whether P is a trained network (as opposed to interpolation)."""
        from qguide.predictors import is_learned

        return is_learned(self.predictor.name)


#: the paper's symbols for keys of the sampling section (``sampling.dt`` -> ``sampling.depth_threshold``)
PAPER_NAMES = {"dt": "depth_threshold", "b": "budget", "m": "metric", "j": "J", "alpha": "grid_fraction"}


def _split_key(key: str, where: str) -> tuple[str, str]:
    sec, _, name = str(key).partition(".")
    if sec not in SECTIONS or not name or name not in {f.name for f in dataclasses.fields(SECTIONS[sec])}:
        paper = PAPER_NAMES.get(name.lower()) if sec == "sampling" else None
        hint = [f"sampling.{paper}"] if paper else difflib.get_close_matches(str(key), KEYS, n=1, cutoff=0.6)
        raise ConfigError(f"{where}: unknown key {key!r}" + (f" (did you mean {hint[0]!r}?)" if hint else ""))
    return sec, name


def defaults() -> Config:
    """A fresh configuration of default values."""
    return Config()


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def parse_value(text: str) -> Any:
    """Parse a ``--set`` value as TOML (numbers, booleans, lists, quoted strings) or a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def load_config(path: str | Path | None = None, overrides: list[str] | None = None,
                preset: str | None = None) -> Config:
    """Load and validate a configuration: defaults < preset or file < ``key=value`` overrides.

    Parameters
    ----------
    path : path or str, optional
        A TOML file, or a preset name.
    overrides : list of str, optional
        ``key=value`` items (values parsed as TOML, else taken as a string).
    preset : str, optional
        A preset applied before ``path``.

    Returns
    -------
    Config

    Raises
    ------
    ConfigError
        A missing or invalid file, an unknown key, a wrong type, a value out of range, an
        unavailable device.
    """
    cfg = Config()
    sources = []
    if preset is not None:
        sources.append((f"preset {preset}", preset_text(preset)))
    if path is not None:
        p = Path(path)
        if not p.is_file():
            if str(path) in list_presets():  # a bare preset name is accepted where a file is expected
                sources.append((f"preset {path}", preset_text(str(path))))
            else:
                raise ConfigError(f"{p}: configuration file not found (presets: {', '.join(list_presets())})")
        else:
            try:
                sources.append((str(p), p.read_text(encoding="utf-8")))
            except (OSError, UnicodeDecodeError) as exc:
                raise ConfigError(f"{p}: unreadable configuration ({exc})") from None
    for where, text in sources:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{where}: invalid TOML ({exc})") from None
        for k, v in _flatten(data).items():
            cfg.set(k, v, where)
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        k, v = item.split("=", 1)
        k = k.strip()
        cfg.set(k, parse_value(v.strip()), f"--set {k}")
    validate(cfg)
    return cfg


def validate(cfg: Config) -> None:
    """Checks across keys and against the registries and the machine (ranges are checked per key)."""
    from qguide.metrics import get_metric

    for name, sec in SECTIONS.items():
        validate_settings(getattr(cfg, name), f"{name}.")
    try:
        get_metric(cfg.sampling.metric)
    except ConfigError as exc:
        raise ConfigError(f"sampling.metric: {exc}") from None
    _check_predictor(cfg.predictor.name, "predictor.name")
    _check_qmap_predictor(cfg.sampling.qmap_predictor)
    for m in cfg.evaluation.metrics:
        if not isinstance(m, str):
            raise ConfigError(f"evaluation.metrics: every item must be a metric name, got {m!r}")
        try:
            get_metric(m)
        except ConfigError as exc:
            raise ConfigError(f"evaluation.metrics: {exc}") from None
    if len(set(cfg.evaluation.metrics)) != len(cfg.evaluation.metrics):
        raise ConfigError(f"evaluation.metrics: a metric is listed twice: {cfg.evaluation.metrics!r}")
    from qguide.rgb2q import available_translators

    if cfg.rgb2q.name not in available_translators():
        raise ConfigError(f"rgb2q.name: unknown translator {cfg.rgb2q.name!r}; known: "
                          f"{', '.join(available_translators())}")
    b = cfg.sampling.budget
    if b >= 1 and not float(b).is_integer():
        raise ConfigError(f"sampling.budget: must be a count >= 1 or a fraction in (0, 1), got {b!r}")
    if cfg.sampling.smoothing == "auto" and not cfg.sampling.smoothing_grid:
        raise ConfigError("sampling.smoothing_grid: must hold at least one blur when sampling.smoothing = 'auto'")
    if isinstance(cfg.predictor.qmap_batch, str) and cfg.predictor.qmap_batch != "auto":
        raise ConfigError(f"predictor.qmap_batch: must be a count >= 1 or 'auto', got {cfg.predictor.qmap_batch!r}")
    if cfg.data.sources:
        from qguide.data.sources import check_sources

        check_sources(cfg.data.sources)
    elif cfg.data.source == "synthetic":
        pass
    elif not cfg.data.root:
        raise ConfigError(f"data.root: required for data.source = {cfg.data.source!r}")
    else:
        _check_source(cfg.data.source)
    check_device(cfg.run.device, "run.device")


def _check_predictor(name: str, key: str) -> None:
    """``name`` (the value of ``key``) is a registered predictor; otherwise the error names the closest."""
    from qguide.predictors import available_predictors

    known = available_predictors()
    if name.lower() not in known:
        hint = difflib.get_close_matches(name.lower(), known, n=1)
        raise ConfigError(f"{key}: unknown predictor {name!r}; known: {', '.join(known)}"
                          + (f" (did you mean {hint[0]!r}?)" if hint else ""))


def _check_qmap_predictor(name: str) -> None:
    """``sampling.qmap_predictor`` is empty (P itself) or a registered predictor used as it is."""
    from qguide.predictors import is_learned

    if not name:
        return
    _check_predictor(name, "sampling.qmap_predictor")
    if is_learned(name):
        raise ConfigError(f"sampling.qmap_predictor: {name!r} is a network; the Q maps of a network come from "
                          "predictor.name itself (leave sampling.qmap_predictor empty)")


def _check_source(source: str) -> None:
    if source == "reference":
        return
    from qguide.data.formats import FORMATS

    if source not in FORMATS:
        hint = difflib.get_close_matches(source, list(FORMATS) + ["synthetic", "reference"], n=1)
        raise ConfigError(f"data.source: unknown source {source!r}; known: synthetic, reference, "
                          f"{', '.join(FORMATS)}" + (f" (did you mean {hint[0]!r}?)" if hint else ""))


def check_device(device: str, where: str = "device") -> None:
    """Reject a device this machine does not have, before any stage runs.

    ``auto`` and ``cpu`` always pass; ``cuda`` / ``cuda:N`` need CUDA (and N below the device
    count); anything else (``mps``, ``tpu``, a typo) is an error.
    """
    d = str(device).strip().lower()
    if d in ("auto", "cpu"):
        return
    head, _, idx = d.partition(":")
    if head != "cuda" or (idx and not idx.isdigit()):
        raise ConfigError(f"{where}: unsupported device {device!r}; use auto, cpu, cuda or cuda:N")
    import torch

    if not torch.cuda.is_available():
        raise ConfigError(f"{where}: {device!r} requested but CUDA is not available on this machine "
                          "(use 'auto' or 'cpu')")
    if idx and int(idx) >= torch.cuda.device_count():
        raise ConfigError(f"{where}: {device!r} requested but this machine has {torch.cuda.device_count()} "
                          "CUDA device(s)")


def list_presets() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("qguide.presets").iterdir() if p.name.endswith(".toml"))


def preset_text(name: str) -> str:
    f = resources.files("qguide.presets") / f"{name}.toml"
    if not f.is_file():
        hint = difflib.get_close_matches(name, list_presets(), n=1)
        raise ConfigError(f"unknown preset {name!r}; known: {', '.join(list_presets())}"
                          + (f" (did you mean {hint[0]!r}?)" if hint else ""))
    return f.read_text(encoding="utf-8")


def to_toml(cfg: Config, comments: bool = False) -> str:
    """Render a configuration as TOML, one table per section (``comments``: each key's meaning)."""
    out = []
    for sec, cls in SECTIONS.items():
        lines = [f"[{sec}]"]
        for row in describe(cls):
            if comments:
                rng = f"; {row['range']}" if row["range"] else ""
                lines.append(f"# {row['doc']} ({row['type']}{rng})")
            value = getattr(getattr(cfg, sec), row["name"])
            if value is None:  # TOML has no null: a missing key loads as its default (None)
                lines.append(f"# {row['name']} = (none)")
            else:
                lines.append(f"{row['name']} = {_toml_value(value)}")
        out.append("\n".join(lines) + "\n")
    return "\n".join(out)


def describe_config(cfg: Config | None = None) -> list[dict]:
    """Every key with type, range, default, current value and meaning (``qguide config``)."""
    cfg = cfg or Config()
    rows = []
    for sec, cls in SECTIONS.items():
        for row in describe(cls):
            rows.append({**row, "key": f"{sec}.{row['name']}", "value": getattr(getattr(cfg, sec), row["name"])})
    return rows


def _toml_value(v: Any) -> str:
    if v is None:
        raise ConfigError("a value of None cannot be written as TOML")
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):  # an inline table (the entries of data.sources)
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"a non-finite value {v!r} cannot be written as TOML")
    if isinstance(v, numbers.Integral):
        return str(int(v))
    return repr(v)
