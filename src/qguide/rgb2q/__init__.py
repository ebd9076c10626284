"""RGB2Q (paper Step 3): Q-hat from RGB alone, and how faithful it is to Q.

* :func:`load_rgb2q` / :class:`RGB2QPredictor` - inference with a trained Pix2PixHD generator
  (``predict_q(rgb) -> Q-hat``); training is :func:`qguide.training.train_rgb2q`.
* :func:`qfidelity` - Pearson / Spearman correlation of Q-hat with Q over valid pixels.
"""

from __future__ import annotations

from qguide.rgb2q.fidelity import qfidelity

_LAZY = {"RGB2QPredictor", "load_rgb2q", "q_to_target", "target_to_q"}


def __getattr__(name):  # torch is imported only when the model is needed
    if name in _LAZY:
        from qguide.rgb2q import model

        return getattr(model, name)
    raise AttributeError(f"module 'qguide.rgb2q' has no attribute {name!r}")


__all__ = ["RGB2QPredictor", "load_rgb2q", "q_to_target", "target_to_q", "qfidelity"]
