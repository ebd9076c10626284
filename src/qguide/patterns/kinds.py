"""The registry of pattern kinds: one entry per row of Table 1.

A :class:`PatternKind` says everything the rest of qguide needs to know about a kind of
sampling pattern: its name and labels, its colour in figures, how a mask is built from a
frame's inputs, when it is built (drawn fresh at evaluation, built once per frame from the RGB
image, or by Gaussian sampling of an importance map after sigma is chosen), and which
depth-completion network reconstructs it (a network trained on its own patterns, or another
kind's). Evaluation, figures, the report, the CLI and the pipeline's stage table all read this
registry, so adding a kind is one :func:`register_kind` call::

    from qguide.patterns.kinds import PatternKind, register_kind

    register_kind(PatternKind(
        name="sobel", label="Sobel edges", short="Sobel", colour="tab:olive",
        when="fixed", build=lambda inp, budget, params: gaussian_sampling(edge_map(inp.rgb), budget, 2.0)))

The pipeline then builds ``sobel`` patterns for every frame in its ``patterns_fixed`` stage,
trains ``recon_sobel`` on them (``network`` defaults to the kind itself) and adds the row to
Table 1, the figures and the report.

References
----------
Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022, Sec. 5 and Table 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from qguide.core.errors import ConfigError

#: when a kind's masks are made: drawn fresh at evaluation (``"drawn"``), once per frame from the
#: frame itself (``"fixed"``, stage ``patterns_fixed``), by Gaussian sampling of an importance
#: map after sigma is chosen (``"importance"``, stage ``patterns_importance``), or by a stage of
#: its own (``"stage"``: Gofer et al.)
WHEN = ("drawn", "fixed", "importance", "stage")
#: where an importance kind's map comes from (see :attr:`PatternKind.map_source`)
MAP_SOURCES = ("qhat", "q", "rgb", "first")


@dataclass(frozen=True)
class PatternInputs:
    """What a frame offers a pattern builder.

    Attributes
    ----------
    shape : (int, int)
        Frame size (H, W).
    rgb : ndarray (H, W, 3) uint8, optional
    valid : ndarray (H, W) bool, optional
        Pixels with a return (0 < depth <= DT).
    qmap : ndarray (H, W) float, optional
        The importance map of the kind's ``map_source`` (Q-hat or true Q).
    rng : numpy.random.Generator, optional
        The kind's random stream for this frame (drawn kinds).
    """

    shape: tuple[int, int]
    rgb: np.ndarray | None = None
    valid: np.ndarray | None = None
    qmap: np.ndarray | None = None
    rng: np.random.Generator | None = None


Builder = Callable[[PatternInputs, int, Mapping[str, Any]], np.ndarray]


@dataclass(frozen=True)
class PatternKind:
    """One kind of sampling pattern (one row of Table 1).

    Attributes
    ----------
    name : str
        Registry name (``random``, ``grid``, ...); also names the stage ``recon_<name>`` that
        trains its network and the folder of its stored patterns.
    label : str
        Row label of Table 1 and legend entry.
    short : str
        Panel title in figures.
    colour : str
        Matplotlib colour.
    when : str
        One of :data:`WHEN`.
    build : callable, optional
        ``build(inputs, budget, params) -> bool mask`` with exactly ``budget`` samples (None for
        ``when = "stage"`` kinds). ``params`` holds ``compactness``, ``sigma``, ``smoothing``,
        ``grid_fraction``, ``border`` and ``constraints`` (a :class:`SensorConstraints` or None).
    network : str, optional
        The kind whose network reconstructs this kind's patterns; ``None``: a network trained on
        this kind's own patterns (stage ``recon_<name>``).
    fallback : str, optional
        The network used instead when this kind's own training is switched off by
        ``trained_if``.
    trained_if : str, optional
        A boolean configuration key that switches this kind's own network on.
    map_source : str, optional
        For ``when = "importance"``: ``"qhat"`` (RGB2Q's Q-hat), ``"q"`` (the true Q map),
        ``"rgb"`` (``map_fn`` of the frame's RGB image, a hand-made map), or ``"first"`` (a
        two-pass kind: ``map_fn`` of the RGB image and the returns of a first pass, the coarse
        grid share of Step 4, measured before the rest is placed; :mod:`qguide.patterns.twopass`).
    map_fn : callable, optional
        ``map_fn(rgb) -> map`` for ``map_source = "rgb"``; ``map_fn(rgb, first_sparse) -> map``
        for ``map_source = "first"`` (``first_sparse``: metres at the first-pass pixels that
        returned, 0 elsewhere).
    shares : tuple of float, optional
        For ``map_source = "first"``: the first-pass shares of B that the ``sigma`` stage chooses
        from (with sigma and the pre-blur) on validation, instead of the run's grid shares; the
        first is the default, used when nothing is swept.
    translator : str, optional
        For ``map_source = "first"``: the stage (and translator) whose trained network the map
        needs (``"rgbd2q"``); then ``map_fn(rgb, first_sparse, translator)`` gets the loaded
        :class:`~qguide.rgb2q.rgbd2q.RGBD2QPredictor`, and the kind's sigma and patterns are
        chosen and built by stages of their own (``sigma_<translator>``,
        ``patterns_<translator>``), after that network is trained, so that the other kinds'
        stages are unchanged by it.
    draws : str, optional
        For drawn kinds: the configuration key giving how many patterns a test frame gets.
    seed_key : str
        Name of the random stream of drawn kinds (``derive_rng(seed, seed_key, frame, k)``).
    region : str
        ``"frame"`` or ``"valid"``: where the budget must fit.
    ours : bool
        The method's own row (highlighted; win rates are computed against it).
    description : str
        A sentence for the report.
    """

    name: str
    label: str
    short: str
    colour: str
    when: str
    build: Builder | None = None
    network: str | None = None
    fallback: str | None = None
    trained_if: str | None = None
    map_source: str | None = None
    map_fn: Callable[..., np.ndarray] | None = None
    shares: tuple[float, ...] | None = None
    translator: str | None = None
    draws: str | None = None
    seed_key: str = ""
    region: str = "frame"
    ours: bool = False
    description: str = ""
    extra: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        if self.when not in WHEN:
            raise ConfigError(f"pattern kind {self.name!r}: when must be one of {', '.join(WHEN)}, got {self.when!r}")
        if self.when != "stage" and self.build is None:
            raise ConfigError(f"pattern kind {self.name!r}: a builder is required for when = {self.when!r}")
        if self.when == "importance" and self.map_source not in MAP_SOURCES:
            raise ConfigError(f"pattern kind {self.name!r}: map_source must be one of {', '.join(MAP_SOURCES)}")
        if self.map_source in ("rgb", "first") and self.map_fn is None:
            raise ConfigError(f"pattern kind {self.name!r}: map_source {self.map_source!r} needs a map_fn")
        if self.map_source == "first" and not self.shares:
            raise ConfigError(f"pattern kind {self.name!r}: map_source 'first' needs its candidate first-pass shares")
        if self.translator is not None and self.map_source != "first":
            raise ConfigError(f"pattern kind {self.name!r}: a translator is for map_source 'first' only")

    @property
    def trains_own(self) -> bool:
        """Whether a network may be trained on this kind's own patterns."""
        return self.network is None

    @property
    def two_pass(self) -> bool:
        """Whether the kind's map needs the returns of a first pass (``map_source = "first"``)."""
        return self.when == "importance" and self.map_source == "first"

    @property
    def from_qhat(self) -> bool:
        """Whether Q-hat, RGB2Q's map of the image, places the kind (``map_source = "qhat"``)."""
        return self.when == "importance" and self.map_source == "qhat"

    @property
    def learned_map(self) -> bool:
        """Whether the kind's map needs a trained translator (stages ``sigma_<translator>``,
        ``patterns_<translator>``) rather than the ``sigma`` and ``patterns_importance`` stages."""
        return self.translator is not None

    @property
    def stored(self) -> bool:
        """Whether masks are stored per frame (everything but drawn kinds)."""
        return self.when != "drawn"


KINDS: dict[str, PatternKind] = {}


def register_kind(kind: PatternKind, replace: bool = False) -> PatternKind:
    """Add ``kind`` to the registry (in table order: registration order).

    Raises
    ------
    ConfigError
        A kind of that name exists and ``replace`` is False, or the name is not a plain
        identifier (it names folders and stages).
    """
    if not kind.name.isidentifier():
        raise ConfigError(f"pattern kind name {kind.name!r}: must be a plain identifier")
    if kind.name in KINDS and not replace:
        raise ConfigError(f"pattern kind {kind.name!r} is registered already")
    for ref in (kind.network, kind.fallback):
        if ref is not None and ref not in KINDS and ref != kind.name:
            raise ConfigError(f"pattern kind {kind.name!r}: network {ref!r} is not a registered kind")
    KINDS[kind.name] = kind
    return kind


def unregister_kind(name: str) -> None:
    """Remove a kind (for tests and plug-ins that add one temporarily)."""
    KINDS.pop(name, None)


def get_kind(name: str) -> PatternKind:
    """The kind registered as ``name``; unknown names are a one-line error."""
    try:
        return KINDS[name]
    except KeyError:
        raise ConfigError(f"unknown pattern kind {name!r}; known: {', '.join(KINDS)}") from None


def kind_names(when: str | None = None) -> list[str]:
    """Registered names in table order (only those built ``when``, if given)."""
    return [k.name for k in KINDS.values() if when is None or k.when == when]


def labels() -> dict[str, str]:
    return {k.name: k.label for k in KINDS.values()}


def colours() -> dict[str, str]:
    return {k.name: k.colour for k in KINDS.values()}


def network_of(name: str, switches: Mapping[str, bool] | None = None) -> str:
    """The kind whose trained network reconstructs patterns of kind ``name``.

    ``switches`` maps configuration keys (``trained_if``) to their values; a kind whose own
    training is switched off is reconstructed by its ``fallback``.
    """
    k = get_kind(name)
    if k.network is not None:
        return k.network
    if k.trained_if is not None and not (switches or {}).get(k.trained_if, False):
        return k.fallback or name
    return name


def build_pattern(name: str, inputs: PatternInputs, budget: int, params: Mapping[str, Any] | None = None) -> np.ndarray:
    """Build one mask of kind ``name`` (see :attr:`PatternKind.build`)."""
    k = get_kind(name)
    if k.build is None:
        raise ConfigError(f"pattern kind {name!r} is built by its own stage, not from a frame's inputs")
    return k.build(inputs, int(budget), dict(params or {}))


# ---------------------------------------------------------------------------- built-in kinds
def _need(inputs: PatternInputs, what: str, kind: str):
    v = getattr(inputs, what)
    if v is None:
        raise ConfigError(f"the {kind} pattern needs {'the RGB image' if what == 'rgb' else what}")
    return v


def _random(inputs, budget, params):
    from qguide.patterns.random import random_pattern

    return random_pattern(inputs.shape, budget, _need(inputs, "rng", "random"), **_constraints(params))


def _random_valid(inputs, budget, params):
    from qguide.patterns.random import random_pattern

    valid = _need(inputs, "valid", "random_valid")
    return random_pattern(inputs.shape, budget, _need(inputs, "rng", "random_valid"), region=valid,
                          **_constraints(params))


def _grid(inputs, budget, params):
    from qguide.patterns.grid import grid_pattern

    return grid_pattern(inputs.shape, budget, **_constraints(params))


def _superpixel(inputs, budget, params):
    from qguide.patterns.superpixel import superpixel_pattern

    return superpixel_pattern(_need(inputs, "rgb", "superpixel"), budget,
                              compactness=float(params.get("compactness", 20.0)), **_constraints(params))


def _gaussian(inputs, budget, params):
    from qguide.patterns.importance import importance_pattern

    return importance_pattern(_need(inputs, "qmap", "importance"), budget, float(params["sigma"]),
                              float(params.get("smoothing", 0.0)),
                              grid_fraction=float(params.get("grid_fraction", 0.05)),
                              border=int(params.get("border", 0)), **_constraints(params))


def _constraints(params) -> dict:
    c = params.get("constraints")
    return {} if c is None else {"constraints": c}


register_kind(PatternKind("random", "Random", "Random", "tab:gray", "drawn", _random, draws="evaluation.random_patterns",
                          seed_key="eval-random", description="uniformly random pixels (the neutral pattern of Eq. 4)"))
register_kind(PatternKind("random_valid", "Random (valid region only)", "Random (valid)", "tab:purple", "drawn",
                          _random_valid, network="random", draws="evaluation.random_patterns",
                          seed_key="eval-random-valid", region="valid",
                          description="uniformly random pixels among those with a return (qguide's stronger baseline)"))
register_kind(PatternKind("grid", "Grid", "Grid", "tab:blue", "fixed", _grid,
                          description="an evenly spaced square lattice"))
register_kind(PatternKind("superpixel", "SuperPixels", "SuperPixels", "tab:green", "fixed", _superpixel,
                          description="one sample per SLIC superpixel (Wolff et al. 2020)"))
register_kind(PatternKind("gofer", "Gofer et al. 2021 (ensemble variance)", "Gofer", "tab:brown", "stage",
                          description="closed-loop ensemble-variance sampling (Gofer et al. 2021)"))
def _edges(rgb):
    from qguide.patterns.importance import edge_importance

    return edge_importance(rgb)


register_kind(PatternKind("edges", "Image edges (gradient magnitude)", "Edges", "tab:orange", "importance", _gaussian,
                          map_source="rgb", map_fn=_edges,
                          description="Gaussian sampling with the same grid share of the RGB image's gradient "
                                      "magnitude: how much RGB2Q learns beyond sampling at edges"))
register_kind(PatternKind("importance", "Importance (ours, Q-hat)", "Importance (Q-hat)", "tab:red", "importance",
                          _gaussian, map_source="qhat", ours=True,
                          description="Gaussian sampling with a coarse grid of RGB2Q's Q-hat (Step 4)"))
register_kind(PatternKind("oracle", "Importance oracle (true Q)", "Oracle (true Q)", "black", "importance",
                          _gaussian, map_source="q", fallback="importance", trained_if="predictor.train_oracle",
                          description="the same sampling of the true Q map (an upper bound: needs the depth)"))


def _depth_edges(rgb, first_sparse):
    from qguide.patterns.twopass import depth_edge_importance

    return depth_edge_importance(first_sparse, blur=0.0)  # the sigma stage chooses the pre-blur


register_kind(PatternKind("twopass_rule", "Two-pass rule (depth edges of a first pass)", "Two-pass rule", "tab:cyan",
                          "importance", _gaussian, map_source="first", map_fn=_depth_edges, shares=(0.5, 0.3, 0.7),
                          description="a first pass on the coarse grid is measured; the rest is placed by Gaussian "
                                      "sampling of the gradient of its interpolated log depth (no learning, no RGB)"))


def _learned_first(rgb, first_sparse, translator=None, guide=None):
    if translator is None:
        raise ConfigError("the twopass pattern needs the rgbd2q network (stage rgbd2q of a run)")
    # the rule's map, corrected (the sigma stage blurs it); guide: its RGB-only part computed already
    return translator.predict_map(rgb, first_sparse) if guide is None else \
        translator.predict_map(rgb, first_sparse, guide=guide)


register_kind(PatternKind("twopass", "Two-pass (ours, RGB-D Q-hat)", "Two-pass (RGB-D Q-hat)", "tab:pink",
                          "importance", _gaussian, map_source="first", map_fn=_learned_first, shares=(0.5, 0.3, 0.7),
                          translator="rgbd2q",
                          description="a first pass on the coarse grid is measured; the rest is placed by Gaussian "
                                      "sampling of the rgbd2q translator's map of the RGB image and the first pass "
                                      "(a learned, bounded correction of the two-pass rule's map)"))


def rule_kind(kind: str) -> str:
    """The hand-made two-pass kind that a learned one corrects (``twopass`` -> ``twopass_rule``):
    the one registered two-pass kind whose map needs no training."""
    rules = [n for n in kind_names("importance") if get_kind(n).two_pass and not get_kind(n).learned_map]
    if not get_kind(kind).learned_map or len(rules) != 1:
        raise ConfigError(f"{kind!r} is not a learned two-pass kind with one rule (rules: {', '.join(rules)})")
    return rules[0]


def map_kind(kind: str, chosen: Mapping[str, Any] | None) -> str:
    """The kind whose map a pattern of ``kind`` samples, given its chosen sampling ``chosen`` (a
    run's sigma record or a model's ``kind_sampling`` entry): :func:`rule_kind` for a learned
    two-pass kind whose run kept the rule's map (``"map": "rule"``,
    :func:`qguide.patterns.twopass.learned_map_check`), else ``kind``."""
    if get_kind(kind).learned_map and (chosen or {}).get("map") == "rule":
        return rule_kind(kind)
    return kind
