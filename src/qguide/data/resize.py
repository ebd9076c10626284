"""Resizing frames and subsampling datasets (``data.resize``, a source's ``max_frames``)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from qguide.data.frame import Frame
from qguide.core.errors import ConfigError


#: the largest frame side and pixel count ``--size`` / ``--resize`` accept (8192x8192 RGB-D is 320 MB a frame)
MAX_SIDE, MAX_PIXELS = 16384, 2**26


def parse_size(text: str, minimum: int = 1) -> tuple[int, int]:
    """``"WxH"`` -> ``(W, H)``, each side in ``[minimum, MAX_SIDE]`` and ``W * H <= MAX_PIXELS``
    (for ``--size`` and ``--resize``).

    Raises
    ------
    argparse.ArgumentTypeError
        Not of the form WxH, or a side or the pixel count out of range.
    """
    import argparse

    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a size WxH, e.g. 320x240, got {text!r}") from None
    if w < minimum or h < minimum:
        raise argparse.ArgumentTypeError(f"must be a size of at least {minimum}x{minimum}, got {text!r}")
    if w > MAX_SIDE or h > MAX_SIDE or w * h > MAX_PIXELS:
        raise argparse.ArgumentTypeError(f"must be a size of at most {MAX_SIDE} a side and {MAX_PIXELS} pixels "
                                         f"(8192x8192), got {text!r}")
    return w, h


def resize_frame(frame: Frame, size: tuple[int, int]) -> Frame:
    """``frame`` resized to ``size = (W, H)``: RGB by area averaging, depth by nearest sample.

    Depth is never interpolated: averaging across a depth edge would invent surfaces between
    the foreground and the background.
    """
    from PIL import Image

    w, h = (int(v) for v in size)
    if w < 1 or h < 1:
        raise ConfigError(f"resize: size must be positive, got {w}x{h}")
    rgb = np.asarray(Image.fromarray(frame.rgb).resize((w, h), Image.BOX))
    H, W = frame.shape
    rows = np.minimum((np.arange(h) + 0.5) * H / h, H - 1).astype(int)
    cols = np.minimum((np.arange(w) + 0.5) * W / w, W - 1).astype(int)
    depth = np.ascontiguousarray(frame.depth[np.ix_(rows, cols)])
    return Frame(rgb=np.ascontiguousarray(rgb, dtype=np.uint8), depth=depth.astype(np.float32), name=frame.name)


class ResizedFrames(Sequence):
    """A lazy view of a sequence of frames resized to ``size = (W, H)`` (:func:`resize_frame`)."""

    def __init__(self, frames: Sequence[Frame], size: tuple[int, int]):
        self.frames, self.size = frames, tuple(size)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i):
        return resize_frame(self.frames[i], self.size)


def evenly(frames, n: int):
    """``n`` frames spread evenly over ``frames`` (first and last included); a dataset stays lazy."""
    from qguide.data.datasets import FrameDataset

    idx = np.linspace(0, len(frames) - 1, n).round().astype(int)
    if isinstance(frames, FrameDataset):
        return FrameDataset([frames.files[int(i)] for i in idx], frames.depth_scale, frames.invalid_values,
                            frames.description)
    return [frames[int(i)] for i in idx]
