"""Depth-completion predictors behind one registry.

``create_predictor(name, **options)`` builds one by name; ``create_predictor(name,
checkpoint=PATH)`` rebuilds a trained network from its checkpoint alone. Built in: ``linear``
and ``nearest`` interpolation (no training); the learned networks (``fusionnet``, ``unet``)
register themselves from :mod:`qguide.predictors.learned`.

Register your own predictor::

    from qguide.predictors import Predictor, register_predictor

    @register_predictor("my_p")
    def _make(**options):
        return MyPredictor(**options)
"""

from __future__ import annotations

import importlib
from typing import Callable

from qguide.errors import ConfigError
from qguide.predictors.base import Predictor
from qguide.predictors.interpolation import (
    LinearInterpolation,
    NearestInterpolation,
    linear_interpolate,
    linear_interpolate_reference,
    nearest_interpolate,
)

PREDICTORS: dict[str, Callable[..., Predictor]] = {}
#: names of predictors that are trained (networks); the others need no training
TRAINABLE: set[str] = set()
#: names whose factories live in modules imported on first use (torch is slow to import); all trainable
_LAZY = {"fusionnet": "qguide.predictors.learned", "unet": "qguide.predictors.learned",
         "penet": "qguide.predictors.learned"}


def register_predictor(name: str, trainable: bool = False):
    """Decorator registering a factory ``(**options) -> Predictor`` under ``name``.

    ``trainable``: the predictor is a network that the pipeline trains per pattern kind (its
    factory then accepts ``checkpoint=``, ``device=`` and ``batch_size=``).
    """

    def deco(factory):
        PREDICTORS[name.lower()] = factory
        if trainable:
            TRAINABLE.add(name.lower())
        else:
            TRAINABLE.discard(name.lower())
        return factory

    return deco


def is_learned(name: str) -> bool:
    """Whether predictor ``name`` is trained (a network) rather than used as it is."""
    key = str(name).lower()
    return key in TRAINABLE or (key in _LAZY and key not in PREDICTORS)


register_predictor("linear")(lambda **kw: LinearInterpolation(**kw))
register_predictor("nearest")(lambda **kw: NearestInterpolation(**kw))


def available_predictors() -> list[str]:
    return sorted(set(PREDICTORS) | set(_LAZY))


def create_predictor(name: str, **options) -> Predictor:
    """Build the predictor registered as ``name`` (options go to its factory)."""
    key = str(name).lower()
    if key not in PREDICTORS and key in _LAZY:
        importlib.import_module(_LAZY[key])
    if key not in PREDICTORS:
        raise ConfigError(f"unknown predictor {name!r}; known: {', '.join(available_predictors())}")
    return PREDICTORS[key](**options)


__all__ = [
    "PREDICTORS",
    "LinearInterpolation",
    "NearestInterpolation",
    "Predictor",
    "available_predictors",
    "is_learned",
    "create_predictor",
    "linear_interpolate",
    "linear_interpolate_reference",
    "nearest_interpolate",
    "register_predictor",
]
