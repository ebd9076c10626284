"""Neural networks: FusionNet, PENet and a U-Net (depth completion), Pix2PixHD (RGB2Q).

``create_model(name, size="cpu", **overrides)`` builds a network from a preset of
:data:`MODEL_PRESETS` (``tiny`` for tests, ``cpu`` for CPU runs, ``paper`` for the paper's
sizes) with keyword overrides. Every constructor keyword is JSON-serialisable, so a checkpoint
stores ``model.init_kwargs`` and rebuilds the network from the file alone
(:mod:`qguide.checkpoint`).

Depth-completion networks (``fusionnet``, ``penet``, ``unet``) share one interface (see
:mod:`qguide.nets.common`): ``forward(rgb (N,3,H,W) float 0..255, sparse (N,1,H,W) metres)``
returns a dict of (N,1,H,W) metre maps with key ``"depth"``; they normalise their own inputs
(``rgb/255 - 0.5``, ``sparse/depth_scale`` + a validity channel) and need H, W multiples of
``model.pad_multiple`` (use :func:`forward_padded` for any size).
"""

from __future__ import annotations

import copy
from typing import Callable

from torch import nn

from qguide.errors import ConfigError
from qguide.nets.common import count_parameters, forward_padded, pad_to_multiple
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
        "tiny": {"width": 4, "n_enc_blocks": 1, "n_dilated_groups": 1, "n_dec_blocks": 1, "prior": True},
        "cpu": {"width": 8, "n_enc_blocks": 2, "n_dilated_groups": 1, "n_dec_blocks": 1, "prior": True},
        "paper": {"width": 16, "n_enc_blocks": 5, "n_dilated_groups": 2, "n_dec_blocks": 2, "dropout": 0.3},
    },
    "penet": {
        "tiny": {"width": 4, "n_blocks": 1, "levels": 3, "refine": True, "refine_iters": 2, "prior": True},
        "cpu": {"width": 8, "n_blocks": 1, "levels": 4, "refine": True, "refine_iters": 4, "prior": True},
        "paper": {"width": 32, "n_blocks": 2, "levels": 5, "refine": True, "refine_iters": 12},
    },
    "unet": {
        "tiny": {"width": 4, "levels": 2, "prior": True},
        "cpu": {"width": 12, "levels": 3, "prior": True},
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


def model_kwargs(name: str, size: str | None = "cpu", **overrides) -> dict:
    """The constructor kwargs of ``name`` at ``size`` with ``overrides`` applied (``size=None``: class defaults)."""
    key = str(name).lower()
    if key not in MODELS:
        raise ConfigError(f"unknown model {name!r}; known: {', '.join(sorted(MODELS))}")
    kwargs: dict = {}
    if size is not None:
        presets = MODEL_PRESETS.get(key, {})
        if size not in presets:
            raise ConfigError(f"unknown size {size!r} for model {name!r}; known: {', '.join(presets)}")
        kwargs = copy.deepcopy(presets[size])
    kwargs.update(overrides)
    return kwargs


def create_model(name: str, size: str | None = "cpu", **overrides) -> nn.Module:
    """Build model ``name`` from preset ``size`` plus keyword ``overrides``.

    The returned module carries ``model_name`` and ``init_kwargs`` (the full JSON-serialisable
    constructor kwargs) for :func:`qguide.checkpoint.save_checkpoint`.
    """
    key = str(name).lower()
    kwargs = model_kwargs(key, size, **overrides)
    try:
        model = MODELS[key](**kwargs)
    except TypeError as exc:
        raise ConfigError(f"bad parameters for model {name!r}: {exc}") from None
    model.model_name = key
    model.init_kwargs = kwargs
    return model


__all__ = [
    "DEPTH_MODELS",
    "FusionNet",
    "MODELS",
    "MODEL_PRESETS",
    "MultiscaleDiscriminator",
    "PENet",
    "Pix2PixHDGenerator",
    "SIZES",
    "UNet",
    "VGG19Features",
    "count_parameters",
    "create_model",
    "forward_padded",
    "model_kwargs",
    "pad_to_multiple",
]
