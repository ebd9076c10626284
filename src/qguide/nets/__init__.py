"""Neural networks: FusionNet, PENet and a U-Net (depth completion), Pix2PixHD (RGB2Q).

``create_model(name, size="cpu", **overrides)`` builds a network from a preset of
:data:`MODEL_PRESETS` (``tiny`` for tests, ``cpu`` for CPU runs, ``paper`` for the paper's
sizes) with keyword overrides. Every constructor keyword is JSON-serialisable, so a checkpoint
stores ``model.init_kwargs`` and rebuilds the network from the file alone
(:mod:`qguide.checkpoint`).

Depth-completion networks (``fusionnet``, ``penet``, ``unet``) share one interface (see
:mod:`qguide.nets.common`): ``forward(rgb (N,3,H,W) float 0..255, sparse (N,1,H,W) metres,
prior=None)`` returns a dict of (N,1,H,W) metre maps with key ``"depth"``; they normalise their
own inputs (``rgb/255 - 0.5``, ``sparse/depth_scale`` + a validity channel) and need H, W
multiples of ``model.pad_multiple`` (use :func:`forward_padded` for any size). The ``tiny`` and
``cpu`` sizes start from the linear interpolation of the samples (``prior="linear"``: ``prior``
is that interpolation, computed on the host; an untrained network returns it exactly); the
``paper`` sizes are the original networks (``prior="none"``).

Every constructor keyword has a declared type and range in :data:`MODEL_PARAMS`, checked by
:func:`check_model_kwargs` before anything is built, and the parameter count of the network is
bounded by :data:`MAX_PARAMETERS` (counted on the ``meta`` device, which allocates nothing), so
a tampered checkpoint sidecar or a typo in an override gives one clear error instead of a
network that takes minutes or all the memory to build.
"""

from __future__ import annotations

import copy
import math
import numbers
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import nn

from qguide.errors import ConfigError, ConfigTypeError
from qguide.nets.common import (
    PRIORS,
    bounded_relative,
    count_parameters,
    forward_padded,
    linear_prior,
    linear_prior_tensor,
    pad_to_multiple,
    uses_linear_prior,
)
from qguide.nets.fusionnet import FusionNet
from qguide.nets.penet import PENet
from qguide.nets.pix2pixhd import MultiscaleDiscriminator, Pix2PixHDGenerator, VGG19Features
from qguide.nets.unet import UNet

#: name -> constructor
MODELS: dict[str, Callable[..., nn.Module]] = {
    "fusionnet": FusionNet,
    "penet": PENet,
    "unet": UNet,
    "pix2pixhd": Pix2PixHDGenerator,
    "multiscale_discriminator": MultiscaleDiscriminator,
}

#: which models are depth-completion networks (vs. image translators)
DEPTH_MODELS = ("fusionnet", "penet", "unet")

#: name -> size -> constructor kwargs
MODEL_PRESETS: dict[str, dict[str, dict]] = {
    "fusionnet": {
        "tiny": {"width": 4, "n_enc_blocks": 1, "n_dilated_groups": 1, "n_dec_blocks": 1, "prior": "linear"},
        "cpu": {"width": 8, "n_enc_blocks": 2, "n_dilated_groups": 1, "n_dec_blocks": 1, "prior": "linear"},
        "paper": {"width": 16, "n_enc_blocks": 5, "n_dilated_groups": 2, "n_dec_blocks": 2, "dropout": 0.3},
    },
    "penet": {
        "tiny": {"width": 4, "n_blocks": 1, "levels": 3, "refine": True, "refine_iters": 2, "prior": "linear"},
        "cpu": {"width": 8, "n_blocks": 1, "levels": 4, "refine": True, "refine_iters": 4, "prior": "linear"},
        "paper": {"width": 32, "n_blocks": 2, "levels": 5, "refine": True, "refine_iters": 12},
    },
    "unet": {
        "tiny": {"width": 4, "levels": 2, "prior": "linear"},
        "cpu": {"width": 24, "levels": 3, "prior": "linear"},
        "paper": {"width": 32, "levels": 4},
    },
    "pix2pixhd": {
        "tiny": {"ngf": 4, "n_downsampling": 2, "n_blocks": 1},
        "cpu": {"ngf": 12, "n_downsampling": 3, "n_blocks": 3},
        "paper": {"ngf": 64, "n_downsampling": 4, "n_blocks": 9},
    },
    "multiscale_discriminator": {
        "tiny": {"ndf": 4, "n_layers": 2, "num_D": 2},
        "cpu": {"ndf": 12, "n_layers": 3, "num_D": 2},
        "paper": {"ndf": 64, "n_layers": 3, "num_D": 2},
    },
}
SIZES = ("tiny", "cpu", "paper")


@dataclass(frozen=True)
class Param:
    """Type and range of one constructor keyword.

    ``kind`` is ``"int"``, ``"real"``, ``"bool"``, ``"ints"`` (a list of ints of length
    ``min_len .. max_len``, each in ``[lo, hi]``) or ``"choice"`` (one of ``choices``, or a
    value of ``aliases``: ``(old, new)`` pairs, e.g. a boolean that older checkpoints stored,
    normalised to ``new``). Ranges are inclusive except ``hi`` of a real when ``hi_open``.
    """

    kind: str
    lo: float = -math.inf
    hi: float = math.inf
    hi_open: bool = False
    lo_open: bool = False
    choices: tuple = ()
    min_len: int = 1
    max_len: int = 8
    aliases: tuple = ()


_WIDTH = Param("int", 1, 4096)
_BLOCKS = Param("int", 0, 64)
_LEVELS = Param("int", 1, 8)
_SCALE = Param("real", 0, 1e6, lo_open=True)
_BOOL = Param("bool")
_CHANNELS = Param("int", 1, 64)
#: the dense prior of a depth network (``True`` / ``False`` in checkpoints older than ``"linear"``)
_PRIOR = Param("choice", choices=PRIORS, aliases=((True, "pyramid"), (False, "none")))
_BOUND = Param("real", 0, 20, lo_open=True)

#: name -> keyword -> :class:`Param`: every keyword a model accepts, with its type and range
MODEL_PARAMS: dict[str, dict[str, Param]] = {
    "fusionnet": {"width": _WIDTH, "n_enc_blocks": _BLOCKS, "n_dilated_groups": _BLOCKS,
                  "n_dec_blocks": _BLOCKS, "dropout": Param("real", 0, 1, hi_open=True),
                  "depth_scale": _SCALE, "prior": _PRIOR, "correction_bound": _BOUND},
    "penet": {"width": _WIDTH, "n_blocks": Param("int", 1, 64), "levels": _LEVELS, "refine": _BOOL,
              "refine_iters": _BLOCKS, "refine_dilations": Param("ints", 1, 64, min_len=1, max_len=8),
              "depth_scale": _SCALE, "prior": _PRIOR, "correction_bound": _BOUND},
    "unet": {"width": _WIDTH, "levels": Param("int", 0, 8), "depth_scale": _SCALE, "prior": _PRIOR,
             "correction_bound": _BOUND},
    "pix2pixhd": {"input_nc": _CHANNELS, "output_nc": _CHANNELS, "ngf": _WIDTH, "n_downsampling": Param("int", 0, 8),
                  "n_blocks": _BLOCKS, "n_local_enhancers": Param("choice", choices=(0, 1)),
                  "n_blocks_local": _BLOCKS},
    "multiscale_discriminator": {"input_nc": _CHANNELS, "ndf": _WIDTH, "n_layers": _LEVELS,
                                 "num_D": Param("int", 1, 8)},
}

#: the largest network :func:`create_model` builds (weights; 4 GB in float32). The paper-size
#: Pix2PixHD with a local enhancer has 0.73e9.
MAX_PARAMETERS = 1_000_000_000


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _check_param(where: str, key: str, spec: Param, v: Any) -> Any:
    """``v`` normalised (ints as int, reals as float) or a one-line error naming ``where.key``."""
    if spec.kind == "bool":
        if not isinstance(v, bool):
            raise ConfigTypeError(f"{where}: {key} must be true or false, got {v!r}")
        return v
    if spec.kind == "choice":
        for old, new in spec.aliases:
            if type(v) is type(old) and v == old:
                return new
        if isinstance(v, bool) or v not in spec.choices:
            raise ConfigError(f"{where}: {key} must be one of {', '.join(map(str, spec.choices))}, got {v!r}")
        return v
    if spec.kind == "ints":
        if not isinstance(v, (list, tuple)):
            raise ConfigTypeError(f"{where}: {key} must be a list of integers, got {v!r}")
        if not spec.min_len <= len(v) <= spec.max_len:
            raise ConfigError(f"{where}: {key} must hold {spec.min_len} to {spec.max_len} integers, got {len(v)}")
        return [_check_param(where, f"{key}[{i}]", Param("int", spec.lo, spec.hi), x) for i, x in enumerate(v)]
    if spec.kind == "int":
        if not _is_int(v):
            raise ConfigTypeError(f"{where}: {key} must be an integer, got {v!r}")
        v = int(v)
    else:
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
            raise ConfigTypeError(f"{where}: {key} must be a finite number, got {v!r}")
        v = float(v)
    lo_ok = v > spec.lo if spec.lo_open else v >= spec.lo
    hi_ok = v < spec.hi if spec.hi_open else v <= spec.hi
    if not (lo_ok and hi_ok):
        lo = "(" if spec.lo_open else "["
        hi = ")" if spec.hi_open else "]"
        raise ConfigError(f"{where}: {key} must be in {lo}{spec.lo:g}, {spec.hi:g}{hi}, got {v!r}")
    return v


def check_model_kwargs(name: str, kwargs: Any) -> dict:
    """Validate constructor kwargs of model ``name`` against :data:`MODEL_PARAMS`, building nothing.

    Parameters
    ----------
    name : str
        A key of :data:`MODELS`.
    kwargs : dict
        Constructor keywords (a subset of the model's; missing ones take the class defaults).

    Returns
    -------
    dict
        A copy with ints as ``int`` and reals as ``float`` (JSON-serialisable).

    Raises
    ------
    ConfigTypeError
        ``name`` is not a string, ``kwargs`` is not a mapping with string keys, or a value has
        the wrong type (a float width, a string for a bool ...).
    ConfigError
        Unknown model or keyword, or a value out of its range.
    """
    if not isinstance(name, str):
        raise ConfigTypeError(f"model name must be a string, got {type(name).__name__}")
    key = name.lower()
    if key not in MODELS:
        raise ConfigError(f"unknown model {name!r}; known: {', '.join(sorted(MODELS))}")
    if not isinstance(kwargs, dict) or not all(isinstance(k, str) for k in kwargs):
        raise ConfigTypeError(f"model {key}: the model arguments must be a mapping of names to values, "
                              f"got {type(kwargs).__name__}")
    specs = MODEL_PARAMS.get(key)
    if specs is None:  # a model registered without a schema: no checks beyond the constructor's
        return dict(kwargs)
    unknown = sorted(set(kwargs) - set(specs))
    if unknown:
        raise ConfigError(f"model {key}: unknown argument(s) {', '.join(unknown)}; accepted: {', '.join(specs)}")
    return {k: _check_param(f"model {key}", k, specs[k], v) for k, v in kwargs.items()}


def count_parameters_of(name: str, kwargs: dict) -> int:
    """Weights of model ``name`` built with ``kwargs``, counted on the ``meta`` device (no memory, no RNG)."""
    with torch.random.fork_rng(devices=[]), torch.device("meta"):
        model = MODELS[name.lower()](**kwargs)
    return sum(p.numel() for p in model.parameters())


def model_kwargs(name: str, size: str | None = "cpu", **overrides) -> dict:
    """The constructor kwargs of ``name`` at ``size`` with ``overrides`` applied (``size=None``: class defaults)."""
    if not isinstance(name, str):
        raise ConfigTypeError(f"model name must be a string, got {type(name).__name__}")
    key = name.lower()
    if key not in MODELS:
        raise ConfigError(f"unknown model {name!r}; known: {', '.join(sorted(MODELS))}")
    kwargs: dict = {}
    if size is not None:
        presets = MODEL_PRESETS.get(key, {})
        if not isinstance(size, str) or size not in presets:
            raise ConfigError(f"unknown size {size!r} for model {name!r}; known: {', '.join(presets)}")
        kwargs = copy.deepcopy(presets[size])
    kwargs.update(overrides)
    return kwargs


def create_model(name: str, size: str | None = "cpu", **overrides) -> nn.Module:
    """Build model ``name`` from preset ``size`` plus keyword ``overrides``.

    The kwargs are checked first (:func:`check_model_kwargs`), then the network is counted on
    the ``meta`` device and refused above :data:`MAX_PARAMETERS`; only then is it built. The
    returned module carries ``model_name`` and ``init_kwargs`` (the full JSON-serialisable
    constructor kwargs) for :func:`qguide.checkpoint.save_checkpoint`.

    Raises
    ------
    ConfigError
        Unknown model, size or keyword, a value out of range, or a network above
        :data:`MAX_PARAMETERS` weights.
    ConfigTypeError
        A value of the wrong type.
    """
    kwargs = model_kwargs(name, size, **overrides)
    key = name.lower()
    checked = check_model_kwargs(key, kwargs)
    try:
        try:
            n = count_parameters_of(key, checked)
        except (RuntimeError, NotImplementedError):  # a registered model that cannot live on "meta"
            n = 0
        if n > MAX_PARAMETERS:
            raise ConfigError(f"model {key}: {n:,} weights with these arguments, more than the limit of "
                              f"{MAX_PARAMETERS:,} (qguide.nets.MAX_PARAMETERS)")
        model = MODELS[key](**kwargs)
    except TypeError as exc:
        raise ConfigError(f"bad parameters for model {name!r}: {exc}") from None
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"bad parameters for model {name!r}: {exc}") from None
    model.model_name = key
    model.init_kwargs = kwargs
    return model


__all__ = [
    "DEPTH_MODELS",
    "FusionNet",
    "MODELS",
    "MAX_PARAMETERS",
    "MODEL_PARAMS",
    "MODEL_PRESETS",
    "PRIORS",
    "Param",
    "MultiscaleDiscriminator",
    "PENet",
    "Pix2PixHDGenerator",
    "SIZES",
    "UNet",
    "VGG19Features",
    "bounded_relative",
    "check_model_kwargs",
    "count_parameters",
    "count_parameters_of",
    "create_model",
    "forward_padded",
    "linear_prior",
    "linear_prior_tensor",
    "model_kwargs",
    "pad_to_multiple",
    "uses_linear_prior",
]
