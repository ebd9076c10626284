"""RGB2Q translators (paper Step 3), chosen by name: a view of the model registry.

A translator is an image-to-image network ``forward(rgb (N,3,H,W) float 0..255) -> (N,1,H,W)``
in [-1, 1] (the scaled target ``Q**power``, :func:`qguide.rgb2q.model.q_to_target`), with an
integer ``pad_multiple`` (inputs are reflect-padded to a multiple of it; 1 when absent). Its
registry entry (a model of task ``"rgb2q"`` in :mod:`qguide.nets.registry`) says whether it
trains adversarially and, if so, which discriminator it trains against; :func:`qguide.training.train_rgb2q` trains any registered translator and
:func:`qguide.rgb2q.load_rgb2q` rebuilds any from its checkpoint.

Built in:

* ``pix2pixhd`` - the Pix2PixHD global generator (:class:`qguide.nets.Pix2PixHDGenerator`)
  against a multiscale PatchGAN (:class:`qguide.nets.MultiscaleDiscriminator`): LSGAN +
  feature matching (+ VGG19, + L1); adversarial (``adversarial = false`` trains it by L1);
* ``regression`` - a plain U-Net translator (:class:`qguide.rgb2q.plain.PlainTranslator`)
  trained by L1 regression only, no discriminator.

Register your own in its own module, like any network (this module needs no change)::

    from qguide.nets.registry import register_model

    @register_model("my_t", task="rgb2q", params=MyNetParams, sizes={"tiny": {"width": 4}})
    class MyNet(nn.Module): ...  # forward(rgb 0..255) -> (N,1,H,W) in [-1, 1]

or, the older spelling, ``@register_translator("my_t", adversarial=False, presets=...)`` on a
factory (no declared keywords). This module imports no torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from qguide.core.errors import ConfigError
from qguide.nets.registry import (
    ModelSpec,
    available_networks,
    create_model,
    model_kwargs,
    model_spec,
    register_model,
)

_WHAT = "RGB2Q translator"


@dataclass(frozen=True)
class TranslatorSpec:
    """A translator's registry entry, as the RGB2Q training reads it.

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
    inputs : tuple of str
        ``("rgb",)`` (paper Step 3) or ``("rgb", "first")``: a two-pass translator that also sees
        a first pass's returns (:mod:`qguide.rgb2q.rgbd2q`).
    """

    name: str
    factory: Callable[..., Any]
    adversarial: bool
    discriminator: Callable[..., Any] | None = None
    presets: Mapping[str, Mapping] | Callable[[], Mapping[str, Mapping]] = field(default_factory=dict)
    doc: str = ""
    inputs: tuple[str, ...] = ("rgb",)

    @property
    def two_pass(self) -> bool:
        """Whether the translator also sees a first pass (``inputs = ("rgb", "first")``)."""
        return "first" in self.inputs

    def preset_table(self) -> Mapping[str, Mapping]:
        """The ``size -> kwargs`` presets."""
        return self.presets() if callable(self.presets) else self.presets

    @classmethod
    def of(cls, spec: ModelSpec) -> "TranslatorSpec":
        """The view of a model of task ``"rgb2q"``."""
        disc = spec.build_discriminator if spec.adversarial else None
        return cls(spec.name, spec.builder, spec.adversarial, disc, spec.sizes, spec.doc, spec.inputs)


class _Translators(Mapping):
    """``name -> TranslatorSpec`` of every registered translator (a read-only view of the model registry)."""

    def __getitem__(self, name):
        if name not in available_networks("rgb2q"):
            raise KeyError(name)
        return translator_spec(name)

    def __iter__(self):
        return iter(available_networks("rgb2q"))

    def __len__(self):
        return len(available_networks("rgb2q"))


#: name -> entry (a view of the model registry)
TRANSLATORS: Mapping[str, TranslatorSpec] = _Translators()


def register_translator(name: str, *, adversarial: bool, discriminator: Callable[..., Any] | None = None,
                        presets: Mapping[str, Mapping] | Callable[[], Mapping[str, Mapping]] | None = None,
                        doc: str = ""):
    """Decorator registering a translator factory ``(**kwargs) -> nn.Module`` under ``name``.

    The same as ``register_model(name, task="rgb2q", sizes=presets, adversarial=...,
    discriminator=...)`` (:func:`qguide.nets.registry.register_model`) without declared
    keywords; prefer that, with ``params=``, for a new network.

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
    return register_model(name, task="rgb2q", sizes=presets, adversarial=adversarial, discriminator=discriminator,
                          doc=doc)


def available_translators() -> list[str]:
    """The registered translator names, sorted (imports no network module)."""
    return available_networks("rgb2q")


def translator_spec(name: str) -> TranslatorSpec:
    """The registry entry of ``name``; ConfigError naming the known ones when there is none."""
    return TranslatorSpec.of(model_spec(str(name), "rgb2q", _WHAT))


def translator_kwargs(name: str, size: str | None = "cpu", **overrides) -> dict:
    """The factory kwargs of translator ``name`` at preset ``size`` with ``overrides`` (``size=None``: none)."""
    spec = model_spec(str(name), "rgb2q", _WHAT)
    try:
        return model_kwargs(spec.name, size, **overrides)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("for model", "for translator", 1)) from None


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
        Factory keyword arguments (JSON-serialisable), checked against the translator's
        declared keywords when it has them.

    Returns
    -------
    nn.Module
        With ``model_name``, ``init_kwargs`` (the full kwargs: ``create_translator(name,
        size=None, **init_kwargs)`` rebuilds it, as checkpoints do) and ``pad_multiple``.

    Raises
    ------
    ConfigError
        Unknown name or size, or keyword arguments the translator does not take or out of range.
    """
    spec = model_spec(str(name), "rgb2q", _WHAT)
    kwargs = translator_kwargs(spec.name, size, **overrides)
    try:
        return create_model(spec.name, None, **kwargs)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("for model", "for translator", 1)) from None


__all__ = ["TRANSLATORS", "TranslatorSpec", "available_translators", "create_translator", "register_translator",
           "translator_kwargs", "translator_spec"]
