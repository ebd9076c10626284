"""Neural networks: FusionNet, PENet and a U-Net (depth completion), Pix2PixHD (RGB2Q).

Every network registers itself once, in its own module, with
:func:`qguide.nets.registry.register_model` (name, task, sizes, and its constructor keywords
declared with :func:`qguide.core.settings.setting`); ``create_model(name, size="cpu", **overrides)``
builds one from a size (``tiny`` for tests, ``cpu`` for CPU runs, ``paper`` for the paper's
sizes) with keyword overrides. Every constructor keyword is JSON-serialisable, so a checkpoint
stores ``model.init_kwargs`` and rebuilds the network from the file alone
(:mod:`qguide.core.checkpoint`). The predictors (:mod:`qguide.predictors`) and the RGB2Q translators
(:mod:`qguide.rgb2q.translators`) are views of the same registry.

Depth-completion networks (task ``"depth"``: ``fusionnet``, ``penet``, ``unet``) share one
interface (see :mod:`qguide.nets.common`): ``forward(rgb (N,3,H,W) float 0..255, sparse
(N,1,H,W) metres, prior=None)`` returns a dict of (N,1,H,W) metre maps with key ``"depth"``;
they normalise their own inputs (``rgb/255 - 0.5``, ``sparse/depth_scale`` + a validity
channel) and need H, W multiples of ``model.pad_multiple`` (use :func:`forward_padded` for any
size). The ``tiny`` and ``cpu`` sizes start from the linear interpolation of the samples
(``prior="linear"``: ``prior`` is that interpolation, computed on the host; an untrained network
returns it exactly); the ``paper`` sizes are the original networks (``prior="none"``).

Every keyword is checked against its declaration by :func:`check_model_kwargs` before anything
is built, and the parameter count of the network is bounded by :data:`MAX_PARAMETERS` (counted
on the ``meta`` device, which allocates nothing), so a tampered checkpoint sidecar or a typo in
an override gives one clear error instead of a network that takes minutes or all the memory to
build.

Importing this package imports no torch: the network classes and helpers below load on first
use. :data:`MODELS`, :data:`MODEL_PRESETS` and :data:`DEPTH_MODELS` are read-only views of the
registry, kept for older code. :func:`available_networks` lists the architectures (its old name
``available_models`` still works, with a DeprecationWarning; the shipped pretrained models are
:func:`qguide.sensor.models.available_models`).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence

from qguide.nets.registry import (
    MAX_PARAMETERS,
    SIZES,
    ModelSpec,
    available_networks,
    check_model_kwargs,
    count_parameters_of,
    create_model,
    model_kwargs,
    model_spec,
    register_model,
    renamed,
)

#: where the torch-side names live (imported on first use)
_LAZY = {
    "FusionNet": "fusionnet", "PENet": "penet", "UNet": "unet", "MultiscaleDiscriminator": "pix2pixhd",
    "Pix2PixHDGenerator": "pix2pixhd", "VGG19Features": "pix2pixhd",
    **{n: "common" for n in ("PRIORS", "bounded_relative", "count_parameters", "forward_padded", "linear_prior",
                             "linear_prior_tensor", "pad_to_multiple", "uses_linear_prior")},
}


class _View(Mapping):
    """A read-only, always current ``name -> value`` view of the registry."""

    def __init__(self, value, task: str | None = None):
        self._value, self._task = value, task

    def __getitem__(self, name):
        if name not in available_networks(self._task):
            raise KeyError(name)
        return self._value(model_spec(name))

    def __iter__(self):
        return iter(available_networks(self._task))

    def __len__(self):
        return len(available_networks(self._task))

    def __repr__(self):
        return f"{type(self).__name__}({sorted(self)})"


class _Names(Sequence):
    """The names of the models of one task, sorted (a read-only, always current view of the registry)."""

    def __init__(self, task: str):
        self._task = task

    def __getitem__(self, i):
        return available_networks(self._task)[i]

    def __len__(self):
        return len(available_networks(self._task))

    def __contains__(self, name):
        return name in available_networks(self._task)

    def __repr__(self):
        return repr(tuple(self))


#: name -> builder (a view of the registry)
MODELS = _View(lambda spec: spec.builder)
#: name -> size -> constructor kwargs (a view of the registry)
MODEL_PRESETS = _View(lambda spec: spec.size_table())
#: the depth-completion networks (``available_networks("depth")``)
DEPTH_MODELS = _Names("depth")


def __getattr__(name):  # torch is imported only when a network or helper is needed
    if name in _LAZY:
        return getattr(importlib.import_module(f"qguide.nets.{_LAZY[name]}"), name)
    return renamed(__name__, name, globals())  # an old name (available_models), with a DeprecationWarning


__all__ = [
    "DEPTH_MODELS",
    "FusionNet",
    "MODELS",
    "MAX_PARAMETERS",
    "MODEL_PRESETS",
    "ModelSpec",
    "PRIORS",
    "MultiscaleDiscriminator",
    "PENet",
    "Pix2PixHDGenerator",
    "SIZES",
    "UNet",
    "VGG19Features",
    "available_networks",
    "bounded_relative",
    "check_model_kwargs",
    "count_parameters",
    "count_parameters_of",
    "create_model",
    "forward_padded",
    "linear_prior",
    "linear_prior_tensor",
    "model_kwargs",
    "model_spec",
    "pad_to_multiple",
    "register_model",
    "uses_linear_prior",
]
