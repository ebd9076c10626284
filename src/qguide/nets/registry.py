"""The one model registry (timm style): every network registers itself once, in its own module.

A network is a class (or a factory function) decorated in its own module::

    from dataclasses import dataclass
    from qguide.core.settings import setting
    from qguide.nets.registry import register_model

    @dataclass(frozen=True)
    class MyNetParams:
        width: int = setting(16, "channels of the first level", ge=1, le=4096)

    @register_model("mynet", task="depth", params=MyNetParams,
                    sizes={"tiny": {"width": 4}, "cpu": {"width": 8}, "paper": {"width": 16}})
    class MyNet(nn.Module):
        pad_multiple = 8

        def __init__(self, width: int = 16): ...

Nothing else changes: :func:`create_model` builds it by name, :func:`qguide.predictors.create_predictor`
serves it as a predictor (task ``"depth"``), :func:`qguide.training.train_recon` trains it and
:func:`qguide.core.checkpoint.load_checkpoint` rebuilds it from the ``name`` and ``kwargs`` its
checkpoint records. Tasks: ``"depth"`` (depth completion, the interface of
:mod:`qguide.nets.common`), ``"rgb2q"`` (a translator, paper Step 3: ``forward(rgb 0..255) ->
(N,1,H,W)`` in [-1, 1]; ``adversarial`` and ``discriminator`` say how it trains) and
``"discriminator"``.

The constructor's keywords are declared once, as the fields of the ``params`` dataclass, with
:func:`qguide.core.settings.setting` (type, default, range, meaning), exactly as the configuration
sections are; :func:`check_model_kwargs` checks overrides and checkpoint sidecars against it
before anything is built, and the constructor's own defaults must agree with it (checked when
the model registers).

This module imports no torch. The built-in networks live in the modules of :data:`SEARCHED`;
their names and tasks are read from the source (the ``@register_model`` lines) so that listing
them (``available_networks``, ``qguide config``) imports nothing, and a model's module is
imported on its first lookup.
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import difflib
import importlib
import inspect
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from qguide.core.settings import coerce, describe
from qguide.core.errors import ConfigError, ConfigTypeError

#: the tasks a model serves
TASKS = ("depth", "rgb2q", "discriminator")
#: the sizes of the built-in networks: ``tiny`` for tests, ``cpu`` for CPU runs, ``paper`` for the paper's
SIZES = ("tiny", "cpu", "paper")
#: the largest network :func:`create_model` builds (weights; 4 GB in float32). The paper-size
#: Pix2PixHD with a local enhancer has 0.73e9.
MAX_PARAMETERS = 1_000_000_000
#: where the built-in networks register themselves: every module of these packages, and these modules
SEARCHED = (("qguide.nets", None), ("qguide.rgb2q", "plain"), ("qguide.rgb2q", "rgbd2q"))
#: the default discriminator of an adversarial translator
DEFAULT_DISCRIMINATOR = "multiscale_discriminator"


@dataclass(frozen=True)
class ModelSpec:
    """A registry entry.

    Attributes
    ----------
    name : str
    task : str
        One of :data:`TASKS`.
    builder : callable
        ``(**kwargs) -> nn.Module``: the class or factory that was decorated.
    params : type or None
        A dataclass whose fields, declared with :func:`qguide.core.settings.setting`, are the
        builder's keywords (type, default, range, meaning); None: no checks beyond the builder's.
    sizes : mapping or callable
        ``size -> kwargs`` (or a function returning it, read when first needed).
    adversarial : bool
        For ``"rgb2q"``: trained against a discriminator (the Pix2PixHD objective).
    discriminator : str, callable or None
        For adversarial translators: a registered model name or a ``(**kwargs) -> nn.Module``
        called with ``input_nc``, ``ndf``, ``n_layers``, ``num_D``.
    check : callable or None
        ``(checked kwargs, where) -> None``: checks across keywords the declarations cannot say
        (it may normalise the checked kwargs in place, e.g. an older spelling of a value).
    doc : str
        One line for listings.
    inputs : tuple of str
        For ``"rgb2q"``: what the translator sees, ``("rgb",)`` (paper Step 3) or ``("rgb",
        "first")`` (a two-pass translator: the RGB image and the returns of a first pass,
        :mod:`qguide.rgb2q.rgbd2q`).
    """

    name: str
    task: str
    builder: Callable[..., Any]
    params: type | None = None
    sizes: Mapping[str, Mapping] | Callable[[], Mapping[str, Mapping]] = field(default_factory=dict)
    adversarial: bool = False
    discriminator: str | Callable[..., Any] | None = None
    check: Callable[[dict, str], None] | None = None
    doc: str = ""
    inputs: tuple[str, ...] = ("rgb",)

    def size_table(self) -> Mapping[str, Mapping]:
        """The ``size -> kwargs`` presets."""
        return self.sizes() if callable(self.sizes) else self.sizes

    def build_discriminator(self, **kwargs):
        """The discriminator of an adversarial translator, built from ``kwargs`` (None when there is none)."""
        d = self.discriminator
        if d is None:
            return None
        return model_spec(d).builder(**kwargs) if isinstance(d, str) else d(**kwargs)


#: name -> entry of every model registered so far (the built-ins join on first lookup)
_REGISTRY: dict[str, ModelSpec] = {}
#: name -> (module, task) of the built-in networks, read from their source (see :func:`_index`)
_INDEX: dict[str, tuple[str, str]] | None = None


def register_model(name: str, *, task: str, sizes: Mapping[str, Mapping] | Callable | None = None,
                   params: type | None = None, adversarial: bool = False,
                   discriminator: str | Callable[..., Any] | None = None,
                   check: Callable[[dict, str], None] | None = None, doc: str = "",
                   inputs: tuple[str, ...] = ("rgb",)):
    """Decorator registering a network class or factory ``(**kwargs) -> nn.Module`` under ``name``.

    Parameters
    ----------
    name : str
        Registry name (case-insensitive); registering a name again replaces its entry.
    task : {"depth", "rgb2q", "discriminator"}
        What the network does (see the module docstring).
    sizes : mapping or callable, optional
        ``size -> kwargs`` for :func:`create_model` (``tiny``, ``cpu``, ``paper`` ...).
    params : dataclass type, optional
        The keywords, declared with :func:`qguide.core.settings.setting`.
    adversarial : bool
        ``"rgb2q"`` only: trained with the Pix2PixHD objective against ``discriminator``.
    discriminator : str or callable, optional
        The discriminator of an adversarial translator; default :data:`DEFAULT_DISCRIMINATOR`.
    check : callable, optional
        ``(kwargs, where) -> None`` raising ConfigError for combinations the declarations cannot say.
    doc : str
        One line for listings (default: the first line of the builder's docstring).
    inputs : tuple of str
        ``"rgb2q"`` only: ``("rgb",)`` or ``("rgb", "first")`` (see :class:`ModelSpec`).

    Returns
    -------
    callable
        The decorator; it returns the builder unchanged.

    Raises
    ------
    ConfigError
        Unknown inputs, an unknown task, a discriminator for a model that is not an adversarial translator,
        ``params`` that is not a dataclass, or a constructor default that disagrees with its
        declaration in ``params``.
    """
    key = str(name).lower()
    if task not in TASKS:
        raise ConfigError(f"model {key!r}: task must be one of {', '.join(TASKS)}, got {task!r}")
    if (adversarial or discriminator is not None) and task != "rgb2q":
        raise ConfigError(f"model {key!r}: only an rgb2q translator trains against a discriminator")
    if discriminator is not None and not adversarial:
        raise ConfigError(f"translator {key!r}: a discriminator needs adversarial=True")
    inputs = tuple(inputs)
    if inputs not in (("rgb",), ("rgb", "first")) or (task != "rgb2q" and inputs != ("rgb",)):
        raise ConfigError(f"model {key!r}: inputs must be ('rgb',) or, for a translator, ('rgb', 'first'); "
                          f"got {inputs!r}")
    if params is not None and not dataclasses.is_dataclass(params):
        raise ConfigError(f"model {key!r}: params must be a dataclass declared with setting(), got {params!r}")

    def deco(builder):
        if params is not None:
            _check_defaults(key, builder, params)
        line = doc or (builder.__doc__ or "").strip().split("\n")[0]
        _REGISTRY[key] = ModelSpec(key, task, builder, params, sizes if sizes is not None else {},
                                   bool(adversarial), (discriminator or DEFAULT_DISCRIMINATOR) if adversarial else None,
                                   check, line, inputs)
        return builder

    return deco


def _defaults(params: type) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(params):
        out[f.name] = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
    return out


def _check_defaults(key: str, builder, params: type) -> None:
    """The builder's keyword defaults are those declared in ``params`` (one declaration, no drift)."""
    declared = _defaults(params)
    sig = inspect.signature(builder)
    for p in sig.parameters.values():
        if p.kind in (p.VAR_KEYWORD, p.VAR_POSITIONAL) or p.name == "self":
            continue
        if p.name not in declared:
            raise ConfigError(f"model {key!r}: constructor keyword {p.name!r} is not declared in {params.__name__}")
        d = p.default
        if d is not p.empty and (list(d) if isinstance(d, tuple) else d) != declared[p.name]:
            raise ConfigError(f"model {key!r}: the constructor default {p.name}={d!r} differs from its "
                              f"declaration in {params.__name__} ({declared[p.name]!r})")


def _registered_in(path: Path) -> list[tuple[str, str]]:
    """``(name, task)`` of every ``@register_model("name", task="...")`` in the source file ``path``."""
    try:
        tree = ast.parse(path.read_text(encoding="utf-8"))
    except (OSError, SyntaxError, UnicodeDecodeError):
        return []
    out = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.ClassDef, ast.FunctionDef)):
            for d in node.decorator_list:
                if isinstance(d, ast.Call) and getattr(d.func, "id", getattr(d.func, "attr", "")) == "register_model" \
                        and d.args and isinstance(d.args[0], ast.Constant):
                    task = {k.arg: k.value for k in d.keywords}.get("task")
                    if isinstance(task, ast.Constant):
                        out.append((str(d.args[0].value).lower(), str(task.value)))
    return out


def _index() -> dict[str, tuple[str, str]]:
    """name -> (module, task) of the built-in networks, from the source of :data:`SEARCHED` (no import)."""
    global _INDEX
    if _INDEX is None:
        root = Path(__file__).resolve().parents[1]  # src/qguide
        index: dict[str, tuple[str, str]] = {}
        for package, module in SEARCHED:
            folder = root.joinpath(*package.split(".")[1:])
            files = [folder / f"{module}.py"] if module else sorted(folder.glob("*.py"))
            for path in files:
                for name, task in _registered_in(path):
                    index[name] = (f"{package}.{path.stem}" if path.stem != "__init__" else package, task)
        _INDEX = index
    return _INDEX


def available_networks(task: str | None = None) -> list[str]:
    """The registered network architectures (of ``task`` when given), sorted; imports no network module.

    Not to be confused with :func:`qguide.sensor.models.available_models`, the shipped pretrained
    models. ``available_models`` is this function's old name (deprecated).
    """
    if task is not None and task not in TASKS:
        raise ConfigError(f"unknown model task {task!r}; known: {', '.join(TASKS)}")
    names = {n: t for n, (_, t) in _index().items()}
    names.update({n: s.task for n, s in _REGISTRY.items()})
    return sorted(n for n, t in names.items() if task is None or t == task)


def model_task(name: str) -> str | None:
    """The task of model ``name`` (None when there is no such model); imports no network module."""
    key = str(name).lower()
    if key in _REGISTRY:
        return _REGISTRY[key].task
    hit = _index().get(key)
    return hit[1] if hit else None


def unknown_model(name: Any, what: str = "model", task: str | None = None,
                  known: list[str] | None = None) -> ConfigError:
    """The one-line error for an unknown name: the known ones (default: the models of ``task``) and the closest."""
    known = available_networks(task) if known is None else known
    hint = difflib.get_close_matches(str(name).lower(), known, n=1)
    return ConfigError(f"unknown {what} {name!r}; known: {', '.join(known)}"
                       + (f" (did you mean {hint[0]!r}?)" if hint else ""))


def model_spec(name: str, task: str | None = None, what: str = "model") -> ModelSpec:
    """The registry entry of ``name`` (importing its module on first lookup).

    Raises
    ------
    ConfigTypeError
        ``name`` is not a string.
    ConfigError
        No model ``name`` (of ``task`` when given): the message lists the known ones and the closest.
    """
    if not isinstance(name, str):
        raise ConfigTypeError(f"{what} name must be a string, got {type(name).__name__}")
    key = name.lower()
    if key not in _REGISTRY and key in _index():
        importlib.import_module(_index()[key][0])
    spec = _REGISTRY.get(key)
    if spec is None or (task is not None and spec.task != task):
        raise unknown_model(name, what, task)
    return spec


def check_model_kwargs(name: str, kwargs: Any) -> dict:
    """Validate keyword arguments of model ``name`` against its declared ``params``, building nothing.

    Parameters
    ----------
    name : str
        A registered model (:func:`available_networks`).
    kwargs : dict
        Constructor keywords (a subset; missing ones take the declared defaults).

    Returns
    -------
    dict
        A copy with reals as ``float`` (JSON-serialisable).

    Raises
    ------
    ConfigTypeError
        ``name`` is not a string, or ``kwargs`` is not a mapping with string keys.
    ConfigError
        Unknown model or keyword, or a value of the wrong type or out of its range: one line
        ``model NAME: KEY must be ...``.
    """
    spec = model_spec(name)
    where = f"model {spec.name}"
    if not isinstance(kwargs, dict) or not all(isinstance(k, str) for k in kwargs):
        raise ConfigTypeError(f"{where}: the model arguments must be a mapping of names to values, "
                              f"got {type(kwargs).__name__}")
    if spec.params is None:  # a model registered without declarations: no checks beyond its builder's
        return dict(kwargs)
    declared = [f.name for f in dataclasses.fields(spec.params)]
    unknown = sorted(set(kwargs) - set(declared))
    if unknown:
        raise ConfigError(f"{where}: unknown argument(s) {', '.join(unknown)}; accepted: {', '.join(declared)}")
    hints = typing.get_type_hints(spec.params)
    out = {}
    for k, v in kwargs.items():
        try:
            out[k] = coerce(spec.params, k, v, f"{where}: {k}")
        except ConfigError as exc:  # a value of the wrong type is also a TypeError
            raise (ConfigError if _type_ok(hints[k], v) else ConfigTypeError)(str(exc)) from None
        if isinstance(v, list) and typing.get_args(hints[k]) == (int,) \
                and (not v or not all(_type_ok(int, x) for x in v)):
            raise (ConfigError if all(_type_ok(int, x) for x in v) else ConfigTypeError)(
                f"{where}: {k} must be a non-empty list of integers, got {v!r}")
    if spec.check is not None:
        spec.check(out, where)
    return out


def describe_model(name: str) -> list[dict]:
    """One row per keyword of model ``name``: name, type, default, range and meaning (its declarations)."""
    spec = model_spec(name)
    return describe(spec.params) if spec.params is not None else []


def _type_ok(tp, value) -> bool:
    """Whether ``value`` has the declared type ``tp`` (an int is a float; a bool is no number)."""
    union = typing.get_origin(tp) in (typing.Union, types.UnionType)
    allowed = tuple(typing.get_origin(a) or a for a in (typing.get_args(tp) if union else (tp,)))
    if isinstance(value, bool):
        return bool in allowed
    return isinstance(value, allowed + ((int,) if float in allowed else ()))


def model_kwargs(name: str, size: str | None = "cpu", **overrides) -> dict:
    """The keywords of ``name`` at preset ``size`` with ``overrides`` applied (``size=None``: the defaults).

    Raises
    ------
    ConfigError
        Unknown model, or a size the model has no preset for.
    """
    spec = model_spec(name)
    kwargs: dict = {}
    if size is not None:
        table = spec.size_table()
        if not isinstance(size, str) or size not in table:
            raise ConfigError(f"unknown size {size!r} for model {spec.name!r}; known: {', '.join(table) or 'none'}")
        kwargs = copy.deepcopy(dict(table[size]))
    kwargs.update(overrides)
    return kwargs


def count_parameters_of(name: str, kwargs: dict) -> int:
    """Weights of model ``name`` built with ``kwargs``, counted on the ``meta`` device (no memory, no RNG)."""
    import torch

    builder = model_spec(name).builder
    with torch.random.fork_rng(devices=[]), torch.device("meta"):
        model = builder(**kwargs)
    return sum(p.numel() for p in model.parameters())


def create_model(name: str, size: str | None = "cpu", **overrides):
    """Build model ``name`` from preset ``size`` plus keyword ``overrides``.

    The kwargs are checked first (:func:`check_model_kwargs`), then the network is counted on
    the ``meta`` device and refused above :data:`MAX_PARAMETERS`; only then is it built. The
    returned module carries ``model_name`` and ``init_kwargs`` (the preset plus the overrides,
    as given: ``create_model(name, None, **init_kwargs)`` rebuilds it, as checkpoints do) and,
    for translators, ``pad_multiple`` (1 when the network sets none).

    Raises
    ------
    ConfigError
        Unknown model, size or keyword, a value out of range, or a network above
        :data:`MAX_PARAMETERS` weights.
    ConfigTypeError
        A name that is not a string.
    """
    spec = model_spec(name)
    kwargs = model_kwargs(spec.name, size, **overrides)
    checked = check_model_kwargs(spec.name, kwargs)
    try:
        try:
            n = count_parameters_of(spec.name, checked)
        except (RuntimeError, NotImplementedError):  # a registered model that cannot live on "meta"
            n = 0
        if n > MAX_PARAMETERS:
            raise ConfigError(f"model {spec.name}: {n:,} weights with these arguments, more than the limit of "
                              f"{MAX_PARAMETERS:,} (qguide.nets.MAX_PARAMETERS)")
        model = spec.builder(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"bad parameters for model {spec.name!r}: {exc}") from None
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"bad parameters for model {spec.name!r}: {exc}") from None
    model.model_name = spec.name
    model.init_kwargs = kwargs
    if spec.task == "rgb2q" and not hasattr(model, "pad_multiple"):
        model.pad_multiple = 1
    return model


__all__ = ["DEFAULT_DISCRIMINATOR", "MAX_PARAMETERS", "ModelSpec", "SIZES", "TASKS", "available_networks",
           "check_model_kwargs", "count_parameters_of", "create_model", "describe_model", "model_kwargs", "model_spec",
           "model_task", "register_model", "unknown_model"]


#: old names of this module's public functions, kept for one release: old -> new
RENAMED = {"available_models": "available_networks"}


def renamed(module: str, name: str, namespace: Mapping[str, Any]) -> Any:
    """The function an old name of :data:`RENAMED` now has (from ``namespace``, the module
    ``module``'s globals), with a :class:`DeprecationWarning`; AttributeError for any other name."""
    import warnings

    new = RENAMED.get(name)
    if new is None:
        raise AttributeError(f"module {module!r} has no attribute {name!r}")
    warnings.warn(f"{module}.{name} is deprecated: use {module}.{new} (the network architectures; "
                  f"qguide.sensor.models.available_models lists the shipped pretrained models)",
                  DeprecationWarning, stacklevel=3)
    return namespace[new]


def __getattr__(name):
    return renamed(__name__, name, globals())
