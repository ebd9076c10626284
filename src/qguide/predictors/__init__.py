"""Depth-completion predictors: interpolation, and every depth network of the model registry.

``create_predictor(name, **options)`` builds one by name; ``create_predictor(name,
checkpoint=PATH)`` rebuilds a trained network from its checkpoint alone. Built in: ``linear``
and ``nearest`` interpolation (no training), registered here; the learned predictors are a view
of the model registry (:mod:`qguide.nets.registry`): every model of task ``"depth"``
(``fusionnet``, ``penet``, ``unet``, and any network that registers itself with
``@register_model(name, task="depth", ...)``) is a predictor, served by
:class:`qguide.predictors.learned.NetworkPredictor`.

Register your own predictor that is not a network::

    from qguide.predictors import Predictor, register_predictor

    @register_predictor("my_p")
    def _make(**options):
        return MyPredictor(**options)
"""

from __future__ import annotations

from typing import Callable

from qguide.nets.registry import available_networks, model_task, unknown_model
from qguide.predictors.base import Predictor
from qguide.predictors.interpolation import (
    LinearInterpolation,
    NearestInterpolation,
    linear_interpolate,
    linear_interpolate_reference,
    nearest_interpolate,
)

#: name -> factory of the predictors that are not networks of the model registry
PREDICTORS: dict[str, Callable[..., Predictor]] = {}
#: names of registered factories that are trained (their factory accepts ``checkpoint=``, ``device=``, ``batch_size=``)
TRAINABLE: set[str] = set()


def register_predictor(name: str, trainable: bool = False):
    """Decorator registering a factory ``(**options) -> Predictor`` under ``name``.

    For predictors that are not networks (a network registers itself with
    :func:`qguide.nets.registry.register_model` and is a predictor with no other step). A
    factory registered under a network's name takes precedence over the network.

    ``trainable``: the predictor is trained by the pipeline per pattern kind (its factory then
    accepts ``checkpoint=``, ``device=`` and ``batch_size=``).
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
    if key in PREDICTORS:
        return key in TRAINABLE
    return model_task(key) == "depth"


register_predictor("linear")(lambda **kw: LinearInterpolation(**kw))
register_predictor("nearest")(lambda **kw: NearestInterpolation(**kw))


def available_predictors() -> list[str]:
    """The predictor names: the registered factories and the depth networks, sorted."""
    return sorted(set(PREDICTORS) | set(available_networks("depth")))


def create_predictor(name: str, **options) -> Predictor:
    """Build the predictor registered as ``name`` (options go to its factory; for a network,
    :func:`qguide.predictors.learned.network_predictor`)."""
    key = str(name).lower()
    if key in PREDICTORS:
        return PREDICTORS[key](**options)
    if model_task(key) == "depth":
        from qguide.predictors.learned import network_predictor

        return network_predictor(key, **options)
    raise unknown_model(name, "predictor", known=available_predictors())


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
