"""One synthetic frame from a seed, and the frame seeds of a dataset's splits."""

from __future__ import annotations

import numpy as np

from qguide.data.frame import Frame
from qguide.data.synthetic.raycast import _Renderer
from qguide.data.synthetic.street import _Scene
from qguide.core.errors import ConfigError

#: Seed stride between frames of a dataset: frame ``i`` of dataset seed ``s`` uses ``s * 100003 + i``.
SEED_STRIDE = 100003
_SPLITS = ("train", "validation", "test")


def _check_int(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(f"{name}: expected an integer, got {value!r}")
    if value < minimum:
        raise ConfigError(f"{name}: must be at least {minimum}, got {value}")
    return int(value)


def synthesize_frame(width: int = 320, height: int = 192, seed: int = 0, name: str | None = None) -> Frame:
    """Render one synthetic urban street frame.

    Parameters
    ----------
    width, height : int
        Image size in pixels (any size of at least 1x1; the scene does not depend on it, the
        focal length is ``0.5 * width``).
    seed : int
        Non-negative seed of the scene layout, camera and lighting; the same seed gives
        bit-identical arrays.
    name : str, optional
        Frame name; defaults to ``f"synth_{seed:06d}"``.

    Returns
    -------
    Frame
        RGB (H, W, 3) uint8 and depth (H, W) float32 in metres along the optical axis; sky pixels
        have no return and hold 0.

    Raises
    ------
    ConfigError
        A size below 1 or a negative or non-integer seed.
    """
    width = _check_int(width, "width", 1)
    height = _check_int(height, "height", 1)
    seed = _check_int(seed, "seed", 0)
    scene = _Scene(seed)
    r = _Renderer(scene, width, height)
    r.cast()
    rgb, depth = r.shade()
    return Frame(rgb=rgb, depth=depth, name=name if name is not None else f"synth_{seed:06d}")


def synthesize_split_names(n_frames: int) -> dict[str, list[int]]:
    """Split frame indices ``range(n_frames)`` into train / validation / test (70 / 15 / 15 %).

    The split is contiguous and deterministic: the first indices are train, then validation,
    then test; validation and test each get ``max(1, round(0.15 * n_frames))`` frames.

    Parameters
    ----------
    n_frames : int
        Number of frames, at least 3 (one per split).

    Returns
    -------
    dict
        ``{"train": [...], "validation": [...], "test": [...]}`` lists of frame indices.

    Raises
    ------
    ConfigError
        ``n_frames`` is below 3 or not an integer.
    """
    n = _check_int(n_frames, "n_frames", 3)
    n_val = max(1, int(round(0.15 * n)))
    n_test = max(1, int(round(0.15 * n)))
    n_train = n - n_val - n_test
    idx = list(range(n))
    return {
        "train": idx[:n_train],
        "validation": idx[n_train:n_train + n_val],
        "test": idx[n_train + n_val:],
    }
