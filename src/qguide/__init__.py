"""qguide: RGB-guided adaptive depth sampling.

An implementation of Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?" (CVPR 2022):
Q maps (the per-pixel expected error of a predictor under random sampling, Eq. 5 and
Algorithm 1), an RGB-to-Q translation network (Step 3), Gaussian sampling with a coarse grid
(Step 4, Eqs. 6-7) and the reconstruction networks and evaluation that compare it with random,
grid and superpixel patterns.
"""

__version__ = "0.1.0"

from qguide.errors import QGuideError  # noqa: E402

__all__ = ["QGuideError", "Sampler", "__version__"]


def __getattr__(name):  # ``from qguide import Sampler`` without importing torch at ``import qguide``
    if name == "Sampler":
        from qguide.sampler import Sampler

        return Sampler
    raise AttributeError(f"module 'qguide' has no attribute {name!r}")
