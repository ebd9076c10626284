"""RGB2Q translators (paper Step 3) behind one registry, chosen by name.

A translator is an image-to-image network ``forward(rgb (N,3,H,W) float 0..255) -> (N,1,H,W)``
in [-1, 1] (the scaled target ``Q**power``, :func:`qguide.rgb2q.model.q_to_target`), with an
integer ``pad_multiple`` (inputs are reflect-padded to a multiple of it; 1 when absent). Its
registry entry says whether it trains adversarially and, if so, which discriminator it trains
against; :func:`qguide.training.train_rgb2q` trains any registered translator and
:func:`qguide.rgb2q.load_rgb2q` rebuilds any from its checkpoint.

Built in:

* ``pix2pixhd`` - the Pix2PixHD global generator (:class:`qguide.nets.Pix2PixHDGenerator`)
  against a multiscale PatchGAN (:class:`qguide.nets.MultiscaleDiscriminator`): LSGAN +
  feature matching (+ VGG19, + L1); adversarial (``adversarial = false`` trains it by L1);
* ``regression`` - a plain U-Net translator (:class:`qguide.rgb2q.plain.PlainTranslator`)
  trained by L1 regression only, no discriminator.

Register your own (one module; this one needs no change)::

    from qguide.rgb2q import register_translator

    @register_translator("my_t", adversarial=False, presets={"tiny": {"width": 4}})
    def my_translator(width: int = 16):
        return MyNet(width)  # forward(rgb 0..255) -> (N,1,H,W) in [-1, 1]

This module imports no torch: the factories import their networks when first called.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from qguide.errors import ConfigError


@dataclass(frozen=True)
class TranslatorSpec:
    """A registry entry.

    Attributes
    ----------
    name : str
    factory : callable
        ``(**kwargs) -> nn.Module``: the generator from JSON-serialisable keyword arguments.
    adversarial : bool
        Whether it trains against a discriminator (the Pix2PixHD objective).
    discriminator : callable or None
        ``(**kwargs) -> nn.Module`` for adversarial translators, called with ``input_nc``
        (4: RGB + target), ``ndf``, ``n_layers``, ``num_D``; it returns, like
        :class:`qguide.nets.MultiscaleDiscriminator`, one list of layer features per scale.
    presets : mapping or callable
        ``size -> kwargs`` (or a function returning that mapping, read when first needed).
    doc : str
        One line for listings.
    """

    name: str
    factory: Callable[..., Any]
    adversarial: bool
    discriminator: Callable[..., Any] | None = None
    presets: Mapping[str, Mapping] | Callable[[], Mapping[str, Mapping]] = field(default_factory=dict)
    doc: str = ""

    def preset_table(self) -> Mapping[str, Mapping]:
        """The ``size -> kwargs`` presets."""
        return self.presets() if callable(self.presets) else self.presets


#: name -> entry
TRANSLATORS: dict[str, TranslatorSpec] = {}


def _multiscale_discriminator(**kwargs):
    from qguide.nets import MultiscaleDiscriminator

    return MultiscaleDiscriminator(**kwargs)


def register_translator(name: str, *, adversarial: bool, discriminator: Callable[..., Any] | None = None,
                        presets: Mapping[str, Mapping] | Callable[[], Mapping[str, Mapping]] | None = None,
                        doc: str = ""):
    """Decorator registering a translator factory ``(**kwargs) -> nn.Module`` under ``name``.

    Parameters
    ----------
    name : str
        Registry name (case-insensitive); registering a name again replaces its entry.
    adversarial : bool
        True: trained with the Pix2PixHD objective against ``discriminator``; False: by
        regression only.
    discriminator : callable, optional
        The discriminator factory of an adversarial translator; default the multiscale
        PatchGAN (:class:`qguide.nets.MultiscaleDiscriminator`).
    presets : mapping or callable, optional
        ``size -> kwargs`` for :func:`create_translator` (``tiny``, ``cpu``, ``paper`` ...).
    doc : str
        One line for listings (default: the factory's first docstring line).

    Returns
    -------
    callable
        The decorator; it returns the factory unchanged.

    Raises
    ------
    ConfigError
        A discriminator given for a translator that is not adversarial.
    """
    if discriminator is not None and not adversarial:
        raise ConfigError(f"translator {name!r}: a discriminator needs adversarial=True")

    def deco(factory):
        line = doc or (factory.__doc__ or "").strip().split("\n")[0]
        key = str(name).lower()
        TRANSLATORS[key] = TranslatorSpec(key, factory, bool(adversarial),
                                          (discriminator or _multiscale_discriminator) if adversarial else None,
                                          presets if presets is not None else {}, line)
        return factory

    return deco


def available_translators() -> list[str]:
    """The registered translator names, sorted."""
    return sorted(TRANSLATORS)


def translator_spec(name: str) -> TranslatorSpec:
    """The registry entry of ``name``; ConfigError naming the known ones when there is none."""
    key = str(name).lower()
    if key not in TRANSLATORS:
        raise ConfigError(f"unknown RGB2Q translator {name!r}; known: {', '.join(available_translators())}")
    return TRANSLATORS[key]


def translator_kwargs(name: str, size: str | None = "cpu", **overrides) -> dict:
    """The factory kwargs of translator ``name`` at preset ``size`` with ``overrides`` (``size=None``: none)."""
    spec = translator_spec(name)
    kwargs: dict = {}
    if size is not None:
        table = spec.preset_table()
        if size not in table:
            raise ConfigError(f"unknown size {size!r} for translator {spec.name!r}; known: {', '.join(table) or 'none'}")
        kwargs = copy.deepcopy(dict(table[size]))
    kwargs.update(overrides)
    return kwargs


def create_translator(name: str, size: str | None = "cpu", **overrides):
    """Build translator ``name`` from preset ``size`` plus keyword ``overrides``.

    Parameters
    ----------
    name : str
        A registered translator (:func:`available_translators`).
    size : str or None
        A preset of the entry (``tiny``, ``cpu``, ``paper`` for the built-ins); None: the
        factory's defaults.
    **overrides
        Factory keyword arguments (JSON-serialisable).

    Returns
    -------
    nn.Module
        With ``model_name``, ``init_kwargs`` (the full kwargs: ``create_translator(name,
        size=None, **init_kwargs)`` rebuilds it, as checkpoints do) and ``pad_multiple``.

    Raises
    ------
    ConfigError
        Unknown name or size, or keyword arguments the factory does not take.
    """
    spec = translator_spec(name)
    kwargs = translator_kwargs(spec.name, size, **overrides)
    try:
        model = spec.factory(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"bad parameters for translator {spec.name!r}: {exc}") from None
    model.model_name = spec.name
    model.init_kwargs = kwargs
    if not hasattr(model, "pad_multiple"):
        model.pad_multiple = 1
    return model


# ------------------------------------------------------------------ built-in translators
def _pix2pixhd_presets():
    from qguide.nets import MODEL_PRESETS

    return MODEL_PRESETS["pix2pixhd"]


@register_translator("pix2pixhd", adversarial=True, presets=_pix2pixhd_presets)
def _pix2pixhd(**kwargs):
    """Pix2PixHD global generator vs a multiscale PatchGAN (LSGAN + feature matching)."""
    from qguide.nets import Pix2PixHDGenerator

    return Pix2PixHDGenerator(**kwargs)


def _plain_presets():
    from qguide.rgb2q.plain import PRESETS

    return PRESETS


@register_translator("regression", adversarial=False, presets=_plain_presets)
def _regression(**kwargs):
    """Plain U-Net translator trained by L1 regression (no discriminator)."""
    from qguide.rgb2q.plain import PlainTranslator

    return PlainTranslator(**kwargs)


__all__ = ["TRANSLATORS", "TranslatorSpec", "available_translators", "create_translator", "register_translator",
           "translator_kwargs", "translator_spec"]
