"""RGB2Q (paper Step 3): Q-hat from RGB alone, and how faithful it is to Q.

* translators by name (:mod:`qguide.rgb2q.translators`, the ``"rgb2q"`` models of the one model
  registry, :mod:`qguide.nets.registry`): :func:`create_translator`, :func:`available_translators`,
  :func:`register_translator` - ``pix2pixhd`` (adversarial) and ``regression`` built in; a new
  translator is one module with ``@register_model(name, task="rgb2q", ...)``; training is
  :func:`qguide.training.train_rgb2q`;
* :func:`load_rgb2q` / :class:`RGB2QPredictor` - inference with a trained translator
  (``predict_q(rgb) -> Q-hat``); :func:`save_ensemble` averages several in one checkpoint;
* :func:`qfidelity` - Pearson / Spearman correlation of Q-hat with Q over valid pixels.
"""

from __future__ import annotations

from qguide.rgb2q.fidelity import qfidelity
from qguide.rgb2q.translators import (
    TRANSLATORS,
    TranslatorSpec,
    available_translators,
    create_translator,
    register_translator,
    translator_kwargs,
    translator_spec,
)

_LAZY = {"ENSEMBLE_NAME", "EnsembleTranslator", "RGB2QPredictor", "load_rgb2q", "q_to_target", "save_ensemble",
         "target_to_q"}


def __getattr__(name):  # torch is imported only when the model is needed
    if name in _LAZY:
        from qguide.rgb2q import model

        return getattr(model, name)
    raise AttributeError(f"module 'qguide.rgb2q' has no attribute {name!r}")


__all__ = ["ENSEMBLE_NAME", "EnsembleTranslator", "RGB2QPredictor", "save_ensemble", "TRANSLATORS", "TranslatorSpec", "available_translators", "create_translator", "load_rgb2q",
           "q_to_target", "qfidelity", "register_translator", "target_to_q", "translator_kwargs", "translator_spec"]
