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
#: names whose factories live in modules imported on first use (torch is slow to import)
_LAZY = {"fusionnet": "qguide.predictors.learned", "unet": "qguide.predictors.learned",
         "penet": "qguide.predictors.learned"}


def register_predictor(name: str):
    """Decorator registering a factory ``(**options) -> Predictor`` under ``name``."""

    def deco(factory):
        PREDICTORS[name.lower()] = factory
        return factory

    return deco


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
    "create_predictor",
    "linear_interpolate",
    "linear_interpolate_reference",
    "nearest_interpolate",
    "register_predictor",
]
