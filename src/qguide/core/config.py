"""The run configuration: method keys in typed sections, and a training recipe per network role.

A configuration is a :class:`Config` of seven **method sections** (``run``, ``data``,
``sampling``, ``predictor``, ``rgb2q``, ``gofer``, ``evaluation``) and the **training recipes**
``train.<role>`` (:data:`RECIPES`). Each section is a dataclass whose fields are declared with
:func:`qguide.core.settings.setting` (type, default, range, meaning). That declaration is the only
place that holds a default: presets are TOML data over it, ``--set key=value`` and the CLI flags
map onto its fields, ``qguide config`` lists it, and the pipeline's stage fingerprints are
derived from the keys a stage declares it reads (:mod:`qguide.pipeline.engine`).

The method sections hold what the paper's method is: the problem (B, DT, M), Algorithm 1's J,
Gaussian sampling's sigma, blur and grid share, the networks P and RGB2Q by name and size, the
data, the seed and device, the evaluation protocol. How a network is trained (epochs, batch,
learning rate and schedule, patience, precision, augmentation, loss weights, the discriminator,
warm starts) is a recipe: ``[train.base]`` holds the loop's settings, and every role's table
inherits from its parent (:data:`RECIPES`) and overrides what differs::

    [train.base]
    batch_size = 4
    [train.recon]                   # every depth-completion network; DepthReconRand as it is
    epochs = 16
    [train.recon_finetune]          # DepthReconGrid / SP (and Q), started from DepthReconRand
    epochs = 8
    [train.recon_importance]        # DepthReconQ: as recon_finetune, but 5 epochs
    epochs = 5

A key a table does not set is its parent's value (resolved: ``cfg["train.recon_finetune.lr"]``),
so ``--set train.recon.lr=0.002`` changes every reconstruction network that does not set its own.

Every ``config.toml`` a run writes records ``schema = 4`` (:data:`SCHEMA`); a file without one
(schema 1: per-network keys such as ``predictor.epochs`` and the epoch cascade
``predictor.finetune_epochs``) is upgraded by :func:`migrate`, with a DeprecationWarning naming
each old key and its new one, or refused with one line where it set a removed experiment switch.

The schemas, each of which :func:`migrate` upgrades to :data:`SCHEMA`. Schema 1 (no ``schema`` key: presets, run folders and model folders made before the
training recipes, or a ``--set`` with an old key name) held every training setting per
network (``predictor.epochs``, ``rgb2q.lr``, ...) and an epoch cascade ("0 = fall back to
the previous"). Schema 2 moved them to the recipes (:data:`RECIPES`):

* ``predictor.<loop or reconstruction setting>`` -> ``train.recon.<setting>``,
  ``rgb2q.<training setting>`` -> ``train.rgb2q.<setting>``, ``predictor.init_from_rand``
  -> ``train.recon_finetune.from_rand``;
* ``predictor.finetune_epochs = N`` -> ``train.recon_finetune.epochs = N`` (with
  ``init_from_rand``: without, schema 1 ignored it); ``predictor.branch_finetune_epochs = N``
  -> ``train.recon_branch.warm_start = true`` and ``train.recon_branch.epochs = N``;
  ``predictor.branch_importance_epochs = N`` -> ``train.recon_branch_importance.epochs = N``;
  ``gofer.epochs = N`` -> ``train.gofer.epochs = N``; a 0 (fall back) is dropped, which is
  what the recipes' inheritance gives;
* the experiment switches of :data:`REMOVED_IN_2` are dropped at their default and refused
  at any other value (their code path is gone).

Schema 3 kept the method keys only (:data:`MOVED_IN_3`, :data:`CONSTANT_IN_3`):

* ``sampling.sigma_grid``, ``smoothing_grid``, ``grid_fraction_grid`` -> the entries
  ``sigma``, ``smoothing``, ``grid_fraction`` of the table ``sampling.search``;
* ``data.seed``, ``frames``, ``width``, ``height`` -> ``data.options.<key>``, the synthetic
  source's options (dropped where ``data.source`` is another source, which ignored them);
* ``rgb2q.adversarial`` -> ``train.rgb2q.adversarial`` (how RGB2Q is trained);
* ``sampling.qmap_region``, ``sampling.compactness``, ``gofer.nms_radius`` and ``rgb2q.power``
  became constants of the code that uses them: dropped at that value, refused at another.

Schema 4 names the data one way, ``data.sources`` (:data:`SOURCE_IN_4`), and fixes Gofer et
al.'s parameters (:data:`CONSTANT_IN_4`):

* ``data.source``, ``root``, ``depth_scale``, ``options`` and ``max_frames`` -> the one item
  ``data.sources = [{format, root, depth_scale, options, max_frames}]`` (the keys at their
  defaults left out; ``depth_scale``, which only the reference layout read, dropped for a
  format; a partial ``max_frames`` padded with 0 = no cap). Beside a schema 3 ``data.sources``
  they were unused and are dropped; its single item without a ``name`` gets its root folder's
  name, which schema 3 prefixed its frames with. With ``partial`` (one ``--set`` key,
  :func:`upgrade_key`) each becomes the key of the first source (``data.sources.0.root``), so
  that ``--set data.source=7scenes --set data.root=DIR`` make one source;
* ``gofer.K``, ``gofer.M`` and ``gofer.selection`` (4, 5, ``"proportional"``: Gofer et al.'s
  own, which no preset or study changed) became constants of the gofer stage: dropped at that
  value, refused at another.

Unknown keys, wrong types and out-of-range values are :class:`~qguide.core.errors.ConfigError` with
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
import warnings
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Iterator

from qguide.core.settings import coerce, describe, retune, setting, validate_settings
from qguide.core.errors import ConfigError
from qguide.training.recipes import (BranchRecipe, FinetuneRecipe, ReconSettings, RGB2QBranchRecipe, RGB2QTraining,
                                      RGBD2QTraining, RunSettings, TrainSettings)

#: the configuration schema this qguide writes (``schema = 3`` at the top of every config.toml)
SCHEMA = 4


@dataclass
class RunSection:
    """Identity of a run.

    ``name`` titles the report; ``seed`` is the root of every random stream (the paper's results
    are means over seeds); ``device`` decides where the networks run; ``workers`` is the one
    resource knob of the per-frame stages (inert: no result depends on it).
    """

    name: str = setting("run", "name shown in the report title")
    seed: int = retune(RunSettings, "seed", 0)  # with the frame's name, the root of every per-frame stream
    device: str = retune(RunSettings, "device", "auto")
    workers: int = setting(0, "worker processes for per-frame stages (0 = all cores)", ge=0, le=1024, inert=True)


@dataclass
class DataSection:
    """Where the frames come from (the ``data`` and ``check`` stages).

    ``sources`` names the datasets, one way for one or several (:mod:`qguide.data.sources`: each
    a table ``{format, root, name, depth_scale, split_preset, max_frames, options}``, declared by
    :class:`qguide.data.sources.Source`; the default, the embedded synthetic generator with its
    :class:`~qguide.data.synthetic.SyntheticOptions`); ``resize`` fits every frame to a budget of
    compute; ``on_bad_frame`` decides whether a damaged frame stops the run.
    """

    sources: list = setting([{"format": "synthetic", "options": {}}],
                            "the datasets: a list of tables {format, root, name, depth_scale, split_preset, "
                            "max_frames, options} (qguide.data.sources; one source is a list of one)")
    resize: list = setting([], "optional [W, H] to resize every frame to (nearest for depth)",
                           items=(16, 8192, 2))
    on_bad_frame: str = setting("fail", "what a bad frame in the dataset does", choices=("fail", "skip"))


@dataclass
class SamplingSection:
    """The sampling problem (B, DT, M) and the method's sampling parameters (Steps 2 and 4).

    ``budget``, ``depth_threshold`` and ``metric`` are the paper's B, DT and M; ``J`` is
    Algorithm 1's number of random patterns (drawn in the valid region,
    :data:`qguide.pipeline.qmap_stage.QMAP_REGION`); ``sigma``, ``smoothing`` and
    ``grid_fraction`` are Gaussian sampling's sigma (Eq. 6), the map's blur and the coarse grid's
    share alpha (Step 4), each fixed or chosen on validation from its list in ``search``;
    ``border`` is the Q-hat border the reference zeroes. The superpixel baseline of Table 1 uses
    SLIC at the reference's compactness (:data:`qguide.patterns.superpixel.SLIC_COMPACTNESS`).
    """

    budget: float = setting(0.01, "B: a count, or a fraction of the frame (0 < B < 1)", gt=0, le=1e9)
    depth_threshold: float = setting(100.0, "DT in metres: samples beyond return nothing", gt=0, le=1e6)
    metric: str = setting("rmse", "error measure M (rmse, rel, mad or a registered one)")
    J: int = setting(100, "random patterns per Q map (Algorithm 1)", ge=1, le=100_000)
    sigma: float | str = setting("auto", "Gaussian sampling sigma in px, or 'auto' (validation sweep)",
                                 gt=0, le=1024, choices=("auto",))
    smoothing: float | str = setting("auto", "Gaussian pre-blur of Q/Q-hat in px (0 = paper), or 'auto'",
                                     ge=0, le=256, choices=("auto",))
    grid_fraction: float | str = setting("auto", "alpha: share of B on the coarse grid (paper 0.05), or 'auto' "
                                         "(chosen with sigma on validation)", ge=0, lt=1, choices=("auto",))
    search: dict = setting({"sigma": [], "smoothing": [0.0, 1.0, 2.0], "grid_fraction": [0.05, 0.15, 0.3, 0.5]},
                           "what 'auto' tries, chosen together on validation: sigma (px; [] = scaled with "
                           "sqrt(H*W/B)), smoothing (px), grid_fraction",
                           table={"sigma": (0.05, 1024, None), "smoothing": (0, 256, None),
                                  "grid_fraction": (0, 0.99, None)})
    border: int = setting(0, "pixels of Q-hat border zeroed before sampling", ge=0, le=4096)


@dataclass
class PredictorSection:
    """P, the depth-completion predictor (Steps 1 and 5); how it is trained: ``[train.recon*]``.

    ``name``, ``size`` and ``prior`` say which network P is; ``train_oracle`` whether the oracle
    row of Table 1 gets its own network (the paper feeds oracle patterns to DepthReconQ);
    ``qmap_batch`` how many patterns one forward pass completes (Q maps, evaluation).
    """

    name: str = setting("fusionnet", "P: linear | nearest | fusionnet | unet | penet (or a registered one)")
    size: str = setting("cpu", "network size preset", choices=("tiny", "cpu", "paper"))
    prior: str = setting("auto", "dense prior the network corrects: auto (its size's: linear for tiny/cpu, none "
                         "for paper), linear (triangulated interpolation of the samples) or none",
                         choices=("auto", "linear", "none"))
    train_oracle: bool = setting(False, "train a separate network on oracle patterns")
    qmap_batch: int | str = setting("auto", "patterns per forward pass (Q maps, evaluation): a count, or "
                                    "'auto' = sized to the CPU caches, or the largest that fits the GPU",
                                    ge=1, le=4096, choices=("auto",))


@dataclass
class RGB2QSection:
    """The RGB-to-Q translator (Step 3): which one, by name and size; how it is trained (the
    objective included): ``[train.rgb2q]``. It learns ``Q**0.25``, the reference's target
    (:data:`qguide.training.recipes.Q_POWER`, recorded in its checkpoint)."""

    name: str = setting("pix2pixhd", "translator (qguide.rgb2q.available_translators())")
    size: str = setting("cpu", "translator size preset", choices=("tiny", "cpu", "paper"))


@dataclass
class GoferSection:
    """Gofer et al. 2021 (ensemble variance), a competitor row of Table 1; its members' training:
    ``[train.gofer]``. ``enabled`` adds the row; that method's own parameters are its authors'
    (:data:`qguide.pipeline.gofer_stage.GOFER_K`, ``GOFER_M``, ``GOFER_SELECTION``).
    """

    enabled: bool = setting(False, "add Gofer et al. 2021 (ensemble variance) as a row of Table 1")


@dataclass
class EvaluationSection:
    """The paper's protocol (Sec. 5) and the report: the further metrics with their own branch
    (Table 1's columns), the random patterns per test frame, the bootstrap of the confidence
    intervals, the frames in the figures."""

    metrics: list = setting([], "more error measures M, each with its own pipeline branch (Q maps, RGB2Q, sigma, "
                                "networks): Table 1 takes each column from the branch of its metric, as the paper "
                                "does; the first branch is sampling.metric")
    random_patterns: int = setting(10, "random patterns per test frame", ge=1, le=10_000)
    bootstrap: int = setting(2000, "bootstrap resamples for 95% confidence intervals", ge=0, le=1_000_000)
    figures: int = setting(4, "frames shown in the qualitative figures", ge=0, le=100)


SECTIONS: dict[str, type] = {"run": RunSection, "data": DataSection, "sampling": SamplingSection,
                             "predictor": PredictorSection, "rgb2q": RGB2QSection, "gofer": GoferSection,
                             "evaluation": EvaluationSection}

#: the training recipes: role -> (settings class, parent role, the networks it trains). A role's
#: table inherits every key it does not set from its parent (``base`` from the declarations).
RECIPES: dict[str, tuple[type, str | None, str]] = {
    "base": (TrainSettings, None, "the training loop's settings, inherited by every role that does not set them"),
    "recon": (ReconSettings, "base", "every depth-completion network P; as it is, DepthReconRand (Step 1, stage "
                                     "recon_random)"),
    "recon_finetune": (FinetuneRecipe, "recon", "the networks that may start from DepthReconRand: DepthReconGrid / "
                                                "SP (stages recon_grid, recon_superpixel) and Gofer's final network"),
    "recon_importance": (FinetuneRecipe, "recon_finetune", "DepthReconQ (Step 5) and the other importance kinds' "
                                                           "networks (oracle, edges, two-pass: recon_<kind>)"),
    "recon_branch": (BranchRecipe, "recon_finetune", "with warm_start: a further metric branch's DepthReconRand / "
                                                     "Grid / SP, retrained from the first branch's (recon_<kind>@<m>)"),
    "recon_branch_importance": (ReconSettings, "recon_branch", "with recon_branch.warm_start: a further branch's "
                                                               "importance and oracle networks, from its "
                                                               "DepthReconRand"),
    "gofer": (ReconSettings, "recon", "the members of Gofer et al.'s ensemble (stage gofer)"),
    "rgb2q": (RGB2QTraining, "base", "the RGB2Q translator (Step 3, stage rgb2q)"),
    "rgbd2q": (RGBD2QTraining, "base", "the two-pass translator rgbd2q (stage rgbd2q, the twopass kind)"),
    "rgb2q_branch": (RGB2QBranchRecipe, "rgb2q", "with warm_start: a further metric branch's RGB2Q, retrained "
                                                 "from the first branch's (rgb2q@<m>); the switch of both translators"),
    "rgbd2q_branch": (RGBD2QTraining, "rgbd2q", "with rgb2q_branch.warm_start: a further metric branch's two-pass "
                                                "translator, retrained from the first branch's (rgbd2q@<m>)"),
}


def _fields(cls) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def _default(f: dataclasses.Field) -> Any:
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]


def recipe_chain(role: str) -> list[str]:
    """``role`` and its ancestors, nearest first (``recon_finetune``, ``recon``, ``base``)."""
    out = []
    while role is not None:
        out.append(role)
        role = RECIPES[role][1]
    return out


class Recipes:
    """The ``[train.<role>]`` tables: the values each sets, resolved through its parents.

    ``get(role, name)`` is the value the role's networks train with: the role's own, else the
    nearest ancestor's that sets it, else the declaration's default of the role's class.
    """

    def __init__(self, explicit: dict | None = None):
        self._explicit: dict[str, dict[str, Any]] = {r: dict((explicit or {}).get(r, {})) for r in RECIPES}

    def get(self, role: str, name: str) -> Any:
        f = _fields(RECIPES[role][0]).get(name)
        if f is None:
            raise ConfigError(f"unknown key 'train.{role}.{name}'")
        for r in recipe_chain(role):
            if name in self._explicit[r]:
                return copy.deepcopy(self._explicit[r][name])
        return _default(f)

    def set(self, role: str, name: str, value: Any, where: str) -> None:
        self._explicit[role][name] = coerce(RECIPES[role][0], name, value, where)

    def settings(self, role: str):
        """The role's resolved settings (an instance of its class, validated)."""
        cls = RECIPES[role][0]
        try:
            return cls(**{n: self.get(role, n) for n in _fields(cls)})
        except ConfigError as exc:
            raise ConfigError(f"train.{role}.{exc}") from None

    def explicit(self, role: str) -> dict[str, Any]:
        """What the role's own table sets (a copy)."""
        return copy.deepcopy(self._explicit[role])

    def __eq__(self, other) -> bool:
        return isinstance(other, Recipes) and all(self.settings(r) == other.settings(r) for r in RECIPES)

    def __repr__(self) -> str:
        return f"Recipes({ {r: v for r, v in self._explicit.items() if v} })"


def _keys() -> list[str]:
    return [f"{s}.{f.name}" for s, cls in SECTIONS.items() for f in dataclasses.fields(cls)]


def _recipe_keys() -> list[str]:
    return [f"train.{r}.{f.name}" for r, (cls, _, _) in RECIPES.items() for f in dataclasses.fields(cls)]


#: the method keys (``sampling.budget``)
METHOD_KEYS: tuple[str, ...] = tuple(_keys())
#: the recipe keys, resolved (``train.recon_finetune.epochs``)
RECIPE_KEYS: tuple[str, ...] = tuple(_recipe_keys())
KEYS: tuple[str, ...] = METHOD_KEYS + RECIPE_KEYS
#: the method keys whose value is a table (``sampling.search``): ``key.entry`` sets one entry
TABLE_KEYS: frozenset[str] = frozenset(f"{s}.{f.name}" for s, cls in SECTIONS.items() for f in dataclasses.fields(cls)
                                       if isinstance(_default(f), dict))


def key_field(key: str) -> dataclasses.Field:
    """The declaration of ``key`` (a method or a recipe key)."""
    sec, name = _split_key(key, "key")
    if sec == "train":
        role, _, name = name.partition(".")
        return _fields(RECIPES[role][0])[name]
    return _fields(SECTIONS[sec])[name]


def inert_keys() -> frozenset[str]:
    """The keys declared ``inert`` (no result depends on them): left out of stage fingerprints."""
    return frozenset(k for k in KEYS if key_field(k).metadata.get("inert"))


@dataclass
class Config:
    """A validated configuration: one attribute per section (``cfg.sampling.budget``) and the
    training recipes (``cfg.train.settings("recon")``).

    ``cfg["sampling.budget"]`` reads a key by its dotted name (as in TOML and ``--set``);
    ``cfg["train.recon_finetune.epochs"]`` a recipe's resolved value.
    """

    run: RunSection = dataclasses.field(default_factory=RunSection)
    data: DataSection = dataclasses.field(default_factory=DataSection)
    sampling: SamplingSection = dataclasses.field(default_factory=SamplingSection)
    predictor: PredictorSection = dataclasses.field(default_factory=PredictorSection)
    rgb2q: RGB2QSection = dataclasses.field(default_factory=RGB2QSection)
    gofer: GoferSection = dataclasses.field(default_factory=GoferSection)
    evaluation: EvaluationSection = dataclasses.field(default_factory=EvaluationSection)
    train: Recipes = dataclasses.field(default_factory=Recipes)

    def __post_init__(self):
        # the deprecated train_config(cfg.predictor, seed, ...) of schema 1 finds the recipes here
        for sec in (self.predictor, self.rgb2q):
            object.__setattr__(sec, "_recipes", self.train)

    def __getitem__(self, key: str) -> Any:
        sec, name = _split_key(key, "key")
        if sec == "train":
            return self.train.get(*name.split(".", 1))
        return getattr(getattr(self, sec), name)

    def set(self, key: str, value: Any, where: str | None = None) -> None:
        """Set one key, checked against its declaration (``where`` names the source in errors).

        An entry of a table-valued key (``sampling.search.sigma``) sets that entry and keeps the
        table's others; ``data.sources.0.root`` (``data.sources.0.options.frames``) sets one key
        (option) of one source and keeps the rest."""
        sec, name = _split_key(key, where or key)
        label = f"{where + ': ' if where else ''}{key}"
        if sec == "train":
            role, _, field = name.partition(".")
            self.train.set(role, field, value, label)
            return
        section = getattr(self, sec)
        name, _, entry = name.partition(".")
        if entry and key.startswith("data.sources."):
            value = _set_source_key(self.data.sources, entry, value, label)
            label = "data.sources"
        elif entry:
            value = {**getattr(section, name), entry: value}
            label = label[: -len(entry) - 1]
        setattr(section, name, coerce(type(section), name, value, label))

    def keys(self) -> Iterator[str]:
        return iter(KEYS)

    def __iter__(self) -> Iterator[str]:
        return iter(KEYS)

    def flat(self) -> dict[str, Any]:
        """Every key with its value (copies of lists; recipes resolved)."""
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


def _set_source_key(sources: list, entry: str, value: Any, where: str) -> list:
    """``sources`` with one key of one source set: ``entry`` is ``0.root`` or ``0.options.frames``
    (an index one past the end adds a source; :mod:`qguide.data.sources` checks the keys)."""
    idx, _, key = entry.partition(".")
    out = copy.deepcopy(sources)
    if int(idx) > len(out):
        raise ConfigError(f"{where}: data.sources has {len(out)} source(s); index {idx} is not the next one")
    if int(idx) == len(out):
        out.append({})
    src = out[int(idx)]
    key, _, option = key.partition(".")
    if option:
        opts = src.get(key, {})
        if not isinstance(opts, dict):
            raise ConfigError(f"{where}: data.sources[{idx}].{key} is not a table")
        value = {**opts, option: value}
    src[key] = value
    return out


#: the paper's symbols for keys of the sampling section (``sampling.dt`` -> ``sampling.depth_threshold``)
PAPER_NAMES = {"dt": "depth_threshold", "b": "budget", "m": "metric", "j": "J", "alpha": "grid_fraction"}


def _split_key(key: str, where: str) -> tuple[str, str]:
    sec, _, name = str(key).partition(".")
    if sec == "train":
        role, _, field = name.partition(".")
        if role in RECIPES and field in _fields(RECIPES[role][0]):
            return sec, name
    elif sec in SECTIONS and name in _fields(SECTIONS[sec]):
        return sec, name
    elif sec in SECTIONS and f"{sec}.{name.partition('.')[0]}" in TABLE_KEYS and name.partition(".")[2]:
        return sec, name  # an entry of a table (sampling.search.sigma)
    elif _is_source_key(str(key)):
        return sec, name  # a key of one source (data.sources.0.root, data.sources.0.options.frames)
    paper = PAPER_NAMES.get(name.lower()) if sec == "sampling" else None
    old = _old_key(str(key))
    if old:
        raise ConfigError(f"{where}: unknown key {key!r}: {old}")
    hint = [f"sampling.{paper}"] if paper else difflib.get_close_matches(str(key), KEYS, n=1, cutoff=0.6)
    raise ConfigError(f"{where}: unknown key {key!r}" + (f" (did you mean {hint[0]!r}?)" if hint else ""))


def defaults() -> Config:
    """A fresh configuration of default values."""
    return Config()


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": v}}`` -> ``{"a.b": v}``; an empty table-valued key (``sampling.search = {}``) is kept."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if v == {} and (key in TABLE_KEYS or key in SOURCE_IN_4 or _is_source_key(key)):
            out[key] = {}
        elif isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _is_source_key(key: str) -> bool:
    """Whether ``key`` names one key of one source (``data.sources.0.options``)."""
    parts = key.split(".")
    return len(parts) > 3 and parts[:2] == ["data", "sources"] and parts[2].isdigit()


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
        for k, v in _flatten(migrate(data, where)).items():
            cfg.set(k, v, where)
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        k, v = item.split("=", 1)
        k = k.strip()
        for key, value in upgrade_key(k, parse_value(v.strip()), f"--set {k}").items():
            cfg.set(key, value, f"--set {k}")
    validate(cfg)
    return cfg


def upgrade_key(key: str, value: Any, where: str) -> dict[str, Any]:
    """One override ``key = value`` as schema :data:`SCHEMA` names it: ``{key: value}``, or the
    keys :func:`migrate` maps an old key to (with its DeprecationWarning); a removed experiment
    switch at a non-default value is a :class:`~qguide.core.errors.ConfigError` naming ``where``."""
    return _flatten(migrate(_nest(key, value), where, partial=True))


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
    for role in RECIPES:
        cfg.train.settings(role)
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
    if cfg.sampling.smoothing == "auto" and not cfg.sampling.search["smoothing"]:
        raise ConfigError("sampling.search.smoothing: must hold at least one blur when sampling.smoothing = 'auto'")
    if cfg.sampling.grid_fraction == "auto" and not cfg.sampling.search["grid_fraction"]:
        raise ConfigError("sampling.search.grid_fraction: must hold at least one share when "
                          "sampling.grid_fraction = 'auto'")
    if isinstance(cfg.predictor.qmap_batch, str) and cfg.predictor.qmap_batch != "auto":
        raise ConfigError(f"predictor.qmap_batch: must be a count >= 1 or 'auto', got {cfg.predictor.qmap_batch!r}")
    _check_data(cfg.data)
    check_device(cfg.run.device, "run.device")


def _check_data(d: DataSection) -> None:
    """The sources, each checked against its declaration and by the source that takes its options."""
    from qguide.data.sources import check_sources

    d.sources = check_sources(d.sources)


def _check_predictor(name: str, key: str) -> None:
    """``name`` (the value of ``key``) is a registered predictor; otherwise the error names the closest."""
    from qguide.predictors import available_predictors

    known = available_predictors()
    if name.lower() not in known:
        hint = difflib.get_close_matches(name.lower(), known, n=1)
        raise ConfigError(f"{key}: unknown predictor {name!r}; known: {', '.join(known)}"
                          + (f" (did you mean {hint[0]!r}?)" if hint else ""))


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


def _toml_lines(rows, values: dict, comments: bool) -> list[str]:
    lines = []
    for row in rows:
        if comments:
            rng = f"; {row['range']}" if row["range"] else ""
            lines.append(f"# {row['doc']} ({row['type']}{rng})")
        value = values[row["name"]]
        if value is None:  # TOML has no null: a missing key loads as its default (None)
            lines.append(f"# {row['name']} = (none)")
        else:
            lines.append(f"{row['name']} = {_toml_value(value)}")
    return lines


def to_toml(cfg: Config, comments: bool = False) -> str:
    """Render a configuration as TOML: ``schema = 4``, one table per section, then the recipes.

    ``[train.base]`` holds every loop setting; every other role's table the values that differ
    from its parent's (so the file reloads to the same resolved recipes). ``comments``: each
    key's meaning."""
    out = [f"schema = {SCHEMA}\n"]
    for sec, cls in SECTIONS.items():
        section = getattr(cfg, sec)
        values = {f.name: getattr(section, f.name) for f in dataclasses.fields(cls)}
        out.append("\n".join([f"[{sec}]", *_toml_lines(describe(cls), values, comments)]) + "\n")
    for role, (cls, parent, doc) in RECIPES.items():
        values = {n: cfg.train.get(role, n) for n in _fields(cls)}
        rows = [r for r in describe(cls) if parent is None or r["name"] not in _fields(RECIPES[parent][0])
                or values[r["name"]] != cfg.train.get(parent, r["name"])]
        head = [f"# {doc}"] if comments else []
        out.append("\n".join([*head, f"[train.{role}]", *_toml_lines(rows, values, comments)]) + "\n")
    return "\n".join(out)


def describe_config(cfg: Config | None = None) -> list[dict]:
    """Every key with type, range, default, current value and meaning (``qguide config``): the
    method keys, then the recipes' keys with their resolved values."""
    cfg = cfg or Config()
    rows = []
    for sec, cls in SECTIONS.items():
        for row in describe(cls):
            rows.append({**row, "key": f"{sec}.{row['name']}", "value": getattr(getattr(cfg, sec), row["name"])})
    plain = Recipes()
    for role, (cls, _, _) in RECIPES.items():
        for row in describe(cls):
            rows.append({**row, "key": f"train.{role}.{row['name']}", "default": plain.get(role, row["name"]),
                         "value": cfg.train.get(role, row["name"])})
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


# ------------------------------------------------------------------ schema 1 -> 2
#: schema 1's experiment switches, removed in schema 2: key -> (its default, why it went)
REMOVED_IN_2: dict[str, tuple[Any, str]] = {
    "sampling.qmap_predictor": ("", "an experiment whose Q maps of an interpolation guided worse than P's own "
                                    "(measured and losing); the paper's Q is P's error"),
    "sampling.grid_fraction_margin": (0.0, "an experiment on how 'auto' picks the grid share; fix "
                                           "sampling.grid_fraction instead (e.g. 0.05, the paper's)"),
    "rgb2q.ensemble": (1, "an experiment (Q-hat as a mean of several translators); the paper trains one"),
}
#: the epoch cascade of schema 1 ("0 = fall back to the previous"), replaced by the recipes' inheritance
_CASCADE_1 = {"predictor.finetune_epochs": "train.recon_finetune.epochs",
              "predictor.branch_finetune_epochs": "train.recon_branch.epochs",
              "predictor.branch_importance_epochs": "train.recon_branch_importance.epochs",
              "gofer.epochs": "train.gofer.epochs"}


def _moved_1() -> dict[str, str]:
    """Schema 1's per-network training keys -> their recipe keys."""
    out = {f"predictor.{f.name}": f"train.recon.{f.name}" for f in dataclasses.fields(ReconSettings)}
    out.update({f"rgb2q.{f.name}": f"train.rgb2q.{f.name}" for f in dataclasses.fields(RGB2QTraining)})
    out["predictor.init_from_rand"] = "train.recon_finetune.from_rand"
    return out


MOVED_IN_2: dict[str, str] = {**_moved_1(), **_CASCADE_1}


# ------------------------------------------------------------------ schema 2 -> 3
#: schema 2's keys that schema 3 made constants of the code that uses them (no preset, document or
#: study set them): key -> (the value, now fixed; where it lives)
CONSTANT_IN_3: dict[str, tuple[Any, str]] = {
    "sampling.qmap_region": ("valid", "Algorithm 1 draws its random patterns in the valid region "
                                      "(qguide.pipeline.qmap_stage.QMAP_REGION; compute_qmap(region=...))"),
    "sampling.compactness": (20.0, "the superpixel baseline uses SLIC at the reference's compactness 20 (qguide."
                                   "patterns.superpixel.SLIC_COMPACTNESS; superpixel_pattern(compactness=...))"),
    "gofer.nms_radius": (0, "Gofer et al.'s greedy picks are not spaced apart (gofer_pattern(nms_radius=...))"),
    "rgb2q.power": (0.25, "RGB2Q learns Q**0.25, the reference's target, recorded in its checkpoint "
                          "(qguide.training.recipes.Q_POWER; train_rgb2q(power=...))"),
}
#: the synthetic generator's keys of schema 2, options of that source in schema 3
_SYNTHETIC_2 = ("seed", "frames", "width", "height")
#: schema 2's keys renamed by schema 3: old -> new
MOVED_IN_3: dict[str, str] = {
    "sampling.sigma_grid": "sampling.search.sigma", "sampling.smoothing_grid": "sampling.search.smoothing",
    "sampling.grid_fraction_grid": "sampling.search.grid_fraction", "rgb2q.adversarial": "train.rgb2q.adversarial",
    **{f"data.{k}": f"data.options.{k}" for k in _SYNTHETIC_2}}


# ------------------------------------------------------------------ schema 3 -> 4
#: schema 3's keys of a single source, the keys of the one item of ``data.sources`` in schema 4
SOURCE_IN_4: dict[str, str] = {"data.source": "format", "data.root": "root", "data.depth_scale": "depth_scale",
                               "data.options": "options", "data.max_frames": "max_frames"}


#: schema 3's keys that schema 4 made constants of the code that uses them (no preset, study or
#: document set another value): key -> (the value, now fixed; where it lives)
CONSTANT_IN_4: dict[str, tuple[Any, str]] = {
    "gofer.K": (4, "Gofer et al.'s phases (qguide.pipeline.gofer_stage.GOFER_K; gofer_pattern(K=...))"),
    "gofer.M": (5, "Gofer et al.'s ensemble size (qguide.pipeline.gofer_stage.GOFER_M; train_gofer_ensemble(M=...))"),
    "gofer.selection": ("proportional", "Gofer et al.'s selection (qguide.pipeline.gofer_stage.GOFER_SELECTION; "
                                        "gofer_pattern(selection=...))"),
}


def _old_key(key: str) -> str | None:
    """Why ``key`` is not a key of this schema, when an older schema had it."""
    if key in CONSTANT_IN_4:
        return f"no longer a setting since configuration schema 4: {CONSTANT_IN_4[key][1]}"
    if key in SOURCE_IN_4:
        return f"since configuration schema 4 it is the key {SOURCE_IN_4[key]!r} of an item of 'data.sources'"
    if key in MOVED_IN_3:
        return f"since configuration schema 3 it is {MOVED_IN_3[key]!r}"
    if key in CONSTANT_IN_3:
        return f"no longer a setting since configuration schema 3: {CONSTANT_IN_3[key][1]}"
    if key in MOVED_IN_2:
        return f"since configuration schema 2 it is {MOVED_IN_2[key]!r}"
    return None


def _nest(key: str, value: Any) -> dict:
    """``"a.b.c", v`` -> ``{"a": {"b": {"c": v}}}``."""
    out: dict = {}
    d = out
    parts = str(key).split(".")
    for p in parts[:-1]:
        d = d.setdefault(p, {})
    d[parts[-1]] = value
    return out


def _merge(into: dict, key: str, value: Any) -> None:
    d = into
    parts = key.split(".")
    for p in parts[:-1]:
        d = d.setdefault(p, {})
    d[parts[-1]] = value


def migrate(raw: dict, source: str, partial: bool = False) -> dict:
    """Upgrade a configuration as TOML reads it to schema :data:`SCHEMA` (1, 2 or 3 -> 4).

    What each schema changed: the module's docstring; in short, 1 -> 2 the training
    recipes, 2 -> 3 the method keys only, 3 -> 4 the data as ``data.sources``.

    Parameters
    ----------
    raw : dict
        The parsed TOML (nested tables); not modified.
    source : str
        The file, preset or ``--set`` item, named in warnings and errors.
    partial : bool
        ``raw`` sets some keys over another configuration (an override), not a whole one.

    Returns
    -------
    dict
        The same configuration in schema 4, without the ``schema`` key.

    Raises
    ------
    ConfigError
        A removed switch or constant at a value other than its own, a schema newer than this
        qguide's, or a ``schema`` that is not a positive integer.

    Warns
    -----
    DeprecationWarning
        Once per source, naming every old key and its new one.

    Examples
    --------
    >>> import warnings
    >>> with warnings.catch_warnings():
    ...     warnings.simplefilter("ignore")
    ...     migrate({"predictor": {"epochs": 16, "finetune_epochs": 8}, "data": {"frames": 8}}, "old.toml")
    {'train': {'recon': {'epochs': 16}, 'recon_finetune': {'epochs': 8}}, 'data': {'sources': [{'format': 'synthetic', 'options': {'frames': 8}}]}}
    """
    schema = raw.get("schema", 1)
    if isinstance(schema, bool) or not isinstance(schema, int) or schema < 1:
        raise ConfigError(f"{source}: schema must be a positive integer, got {schema!r}")
    if schema > SCHEMA:
        raise ConfigError(f"{source}: configuration schema {schema} is newer than this qguide's ({SCHEMA}); "
                          "upgrade qguide")
    flat = _flatten({k: v for k, v in raw.items() if k != "schema"})
    notes: list[str] = []
    if schema == 1:
        flat = _migrate_1(flat, source, notes)
    if schema <= 2:
        flat = _migrate_2(flat, source, notes)
    if schema <= 3:
        flat = _migrate_3(flat, source, notes, partial)
    if notes:
        warnings.warn(f"{source}: configuration schema {schema}, upgraded to {SCHEMA}: " + "; ".join(notes),
                      DeprecationWarning, stacklevel=3)
    out: dict = {}
    for k, v in flat.items():
        _merge(out, k, copy.deepcopy(v))
    return out


def migrate_recorded(recorded: dict[str, Any], schema: int, source: str) -> dict[str, Any] | None:
    """The keys one stage recorded under configuration schema ``schema`` (a flat ``{key: value}``,
    as ``stage.json`` holds them), upgraded to schema :data:`SCHEMA`, flat again.

    The stage recorded every key it read, so the dict is upgraded as a whole configuration would
    be (not as an override): schema 3's single-source keys beside a ``data.sources`` are dropped,
    a removed constant at its own value is dropped. Used to keep a run folder's finished stages
    across an upgrade of qguide (:func:`qguide.pipeline.upgrade.carry_over`).

    Returns
    -------
    dict or None
        The upgraded keys, or None where the recorded values cannot be upgraded (a removed switch
        at another value: that stage's outputs mean something schema :data:`SCHEMA` cannot say).

    Examples
    --------
    >>> migrate_recorded({"data.sources": [{"format": "tum", "root": "r", "name": "tum"}],
    ...                   "data.source": "synthetic", "data.root": "", "data.resize": None}, 3, "stage.json")
    {'data.sources': [{'format': 'tum', 'root': 'r', 'name': 'tum'}], 'data.resize': None}
    """
    raw: dict = {"schema": int(schema)}
    for k, v in recorded.items():
        _merge(raw, k, copy.deepcopy(v))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            return _flatten(migrate(raw, source))
    except ConfigError:
        return None


def _drop(key: str, value: Any, removed: dict, schema: int, source: str, notes: list[str], note: str) -> None:
    """A key that ``schema`` removed: noted at the value it had to hold, refused at any other."""
    kept, why = removed[key]
    if value != kept:
        raise ConfigError(f"{source}: {key} = {value!r} is no longer a setting (schema {schema}): {why}")
    notes.append(f"{key} (removed; {note})")


def _migrate_1(flat: dict[str, Any], source: str, notes: list[str]) -> dict[str, Any]:
    """Schema 1 -> 2 of a flattened configuration (see :func:`migrate`); ``notes`` collects what moved."""
    out: dict[str, Any] = {}
    from_rand = flat.get("predictor.init_from_rand", True)
    for k, v in flat.items():
        if k in REMOVED_IN_2:
            _drop(k, v, REMOVED_IN_2, 2, source, notes, "it was at its default")
        elif k in _CASCADE_1:
            new = _CASCADE_1[k]
            if not v or (k == "predictor.finetune_epochs" and not from_rand):
                notes.append(f"{k} (dropped: {'0 = fall back, which' if not v else 'without init_from_rand it'} is "
                             f"what {new.rsplit('.', 1)[0]} inherits)")
                continue
            out[new] = v
            if k == "predictor.branch_finetune_epochs":
                out["train.recon_branch.warm_start"] = True
                new += " + train.recon_branch.warm_start = true"
            notes.append(f"{k} -> {new}")
        elif k in MOVED_IN_2:
            out[MOVED_IN_2[k]] = v
            notes.append(f"{k} -> {MOVED_IN_2[k]}")
        else:
            out[k] = v
    return out


def _migrate_2(flat: dict[str, Any], source: str, notes: list[str]) -> dict[str, Any]:
    """Schema 2 -> 3 of a flattened configuration (see :func:`migrate`); ``notes`` collects what moved."""
    out: dict[str, Any] = {}
    other = flat.get("data.sources") or flat.get("data.source", "synthetic") != "synthetic"
    for k, v in flat.items():
        if k in CONSTANT_IN_3:
            _drop(k, v, CONSTANT_IN_3, 3, source, notes, f"it was {CONSTANT_IN_3[k][0]!r}, now a constant")
        elif k in MOVED_IN_3 and k.startswith("data.") and other:
            notes.append(f"{k} (dropped: only the synthetic source read it)")
        elif k in MOVED_IN_3:
            out[MOVED_IN_3[k]] = v
            notes.append(f"{k} -> {MOVED_IN_3[k]}")
        else:
            out[k] = v
    return out


def _migrate_3(flat: dict[str, Any], source: str, notes: list[str], partial: bool) -> dict[str, Any]:
    """Schema 3 -> 4 of a flattened configuration (see :func:`migrate`): the single-source keys
    -> one item of ``data.sources``, Gofer et al.'s parameters constants; ``notes`` collects what moved."""
    for k in [k for k in flat if k in CONSTANT_IN_4]:
        _drop(k, flat[k], CONSTANT_IN_4, 4, source, notes, f"it was {CONSTANT_IN_4[k][0]!r}, now a constant")
    flat = {k: v for k, v in flat.items() if k not in CONSTANT_IN_4}
    old = {k: v for k, v in flat.items() if k in SOURCE_IN_4 or k.startswith("data.options.")}
    out = {k: v for k, v in flat.items() if k not in old}
    if partial:  # an override: each sets its key of the first source
        for k, v in old.items():
            new = "data.sources.0." + SOURCE_IN_4.get(k, k[len("data."):])
            out[new] = v
            notes.append(f"{k} -> {new}")
        return out
    srcs = out.get("data.sources")
    if isinstance(srcs, list) and len(srcs) == 1 and isinstance(srcs[0], dict) and not srcs[0].get("name") \
            and srcs[0].get("root"):  # schema 3 prefixed its frames with the root folder's name
        out["data.sources"] = [{**srcs[0], "name": Path(str(srcs[0]["root"])).name}]
        notes.append(f"data.sources[0].name = {out['data.sources'][0]['name']!r} (the prefix of its frame names)")
    if not old:
        return out
    named = ", ".join(old)
    if srcs:
        notes.append(f"{named} (dropped: unused beside data.sources)")
        return out
    entry = _source_entry(old)
    out["data.sources"] = [entry]
    notes.append(f"{named} -> data.sources = [{_toml_value(entry)}]")
    return out


def _source_entry(old: dict[str, Any]) -> dict[str, Any]:
    """The one ``data.sources`` item of schema 3's single-source keys (flattened; see :func:`migrate`)."""
    fmt = old.get("data.source", "synthetic")
    entry: dict[str, Any] = {"format": fmt}
    if old.get("data.root"):
        entry["root"] = old["data.root"]
    scale = old.get("data.depth_scale")
    if fmt == "reference" and scale is not None and scale != 256.0:  # 256: the reference layout's default
        entry["depth_scale"] = scale
    opts = dict(old.get("data.options") or {})
    opts.update({k[len("data.options."):]: v for k, v in old.items() if k.startswith("data.options.")})
    if opts or fmt == "synthetic":
        entry["options"] = opts
    caps = old.get("data.max_frames") or []
    if isinstance(caps, list) and any(caps):
        entry["max_frames"] = (list(caps) + [0, 0, 0])[:3]
    return entry


def folder_schema(rundir) -> Any:
    """The ``schema`` of the ``config.toml`` in run folder ``rundir`` as written (1 where the file
    has no ``schema`` key), or None where there is no readable one (a new folder)."""
    try:
        return tomllib.loads((Path(rundir) / "config.toml").read_text(encoding="utf-8")).get("schema", 1)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None


def check_run_folder(rundir) -> None:
    """Refuse to resume a run folder whose ``config.toml`` records a schema newer than this qguide's.

    A folder of an older schema resumes: its stages were fingerprinted by that schema's key names
    (schema 3's ``data.source`` and ``data.root``, ...), so the engine first upgrades what each
    stage recorded and keeps the ones whose settings did not change
    (:func:`qguide.pipeline.upgrade.carry_over`); the others are redone. A newer schema's keys
    cannot be read, so such a folder is refused with one line (a folder without any finished
    stage, or without a ``config.toml``, passes).

    Raises
    ------
    ConfigError
        The folder holds stages of a newer schema.
    """
    rundir = Path(rundir)
    if not any(rundir.glob("*/stage.json")):
        return
    schema = folder_schema(rundir)
    if schema is None:
        return  # no configuration qguide wrote: the stages' fingerprints decide
    if not isinstance(schema, int) or isinstance(schema, bool) or schema > SCHEMA:
        raise ConfigError(f"{rundir}: a run folder of configuration schema {schema!r}, which this qguide (schema {SCHEMA}) "
                          "cannot read: its stages cannot resume here; upgrade qguide or run into a new folder")
