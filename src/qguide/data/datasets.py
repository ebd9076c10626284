"""Datasets: lazily loaded sequences of :class:`Frame`.

A dataset lists its frames up front (names and file paths) and reads each frame only when it is
indexed, so that a stage streams a split from disk instead of holding it in memory.

Two layouts are read here:

* the **reference layout** ``ROOT/{train,validation,test}/{RGB,GT}/<name>.png`` (RGB and GT share
  the name; GT is uint16, metres x ``depth_scale``), written by ``qguide synth`` and ``qguide
  convert``;
* a **paired glob**: an RGB pattern and a depth pattern whose sorted matches pair by a shared
  stem (e.g. 7-Scenes ``frame-000000.color.jpg`` with ``frame-000000.depth.png``).
"""

from __future__ import annotations

import glob as _glob
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from qguide.data.frame import Frame
from qguide.data.io import DEFAULT_DEPTH_SCALE, read_depth, read_rgb
from qguide.core.errors import DataError

SPLITS = ("train", "validation", "test")
_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
#: ground truth may also be a ``.npy`` array (integer codes or float metres)
_DEPTH_EXT = _IMAGE_EXT + (".npy",)


@dataclass(frozen=True)
class FrameFiles:
    """Where one frame lives on disk."""

    name: str
    rgb: Path
    depth: Path


@dataclass
class FrameDataset(Sequence[Frame]):
    """A list of frame files read on demand.

    Depth files are decoded by :func:`~qguide.data.io.read_depth`: integer codes are divided
    by ``depth_scale``, float files (32-bit TIFF, ``.npy``) are metres already.

    Parameters
    ----------
    files : list of FrameFiles
        The frames, in order.
    depth_scale : float
        Stored depth value per metre (integer encodings).
    invalid_values : tuple of int
        Raw depth codes meaning "no return".
    """

    files: list[FrameFiles]
    depth_scale: float = DEFAULT_DEPTH_SCALE
    invalid_values: tuple[int, ...] = (0,)
    description: str = field(default="")

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return FrameDataset(self.files[index], self.depth_scale, self.invalid_values, self.description)
        f = self.files[index]
        rgb = read_rgb(f.rgb)
        depth = read_depth(f.depth, self.depth_scale, self.invalid_values)
        if rgb.shape[:2] != depth.shape:
            raise DataError(
                f"{f.depth}: depth is {depth.shape[1]}x{depth.shape[0]} but its RGB {f.rgb.name} is "
                f"{rgb.shape[1]}x{rgb.shape[0]}"
            )
        return Frame(rgb=rgb, depth=depth, name=f.name)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.files]


def _list_images(folder: Path, suffixes: tuple[str, ...] = _IMAGE_EXT) -> dict[str, Path]:
    return {
        p.stem: p
        for p in sorted(folder.iterdir())
        if p.is_file() and p.suffix.lower() in suffixes and not p.name.startswith(".")
    }


def load_reference_split(
    root: str | os.PathLike,
    split: str,
    depth_scale: float | None = None,
    invalid_values: tuple[int, ...] | None = None,
    allow_unpaired: bool = False,
    scale_name: str = "depth_scale",
) -> FrameDataset:
    """Open one split of the reference layout ``ROOT/SPLIT/{RGB,GT}/<name>.png``.

    The depth scale and invalid codes are the ones ``ROOT/layout.json`` records
    (:func:`qguide.data.encoding.resolve_encoding`); ``depth_scale`` / ``invalid_values``, when
    given, must agree with that record (without a record they are used, default 256 and 0).
    ``scale_name`` names the caller's depth scale in messages (``--depth-scale``).

    Raises
    ------
    DataError
        The split folder, ``RGB`` or ``GT`` is missing, it holds no frames, or an RGB file has no
        GT of the same name (or the reverse) unless ``allow_unpaired``; the dataset's record says
        its conversion did not finish.
    ConfigError
        ``depth_scale`` or ``invalid_values`` contradict the record.
    """
    from qguide.data.encoding import resolve_encoding

    root = Path(root)
    enc = resolve_encoding(root, depth_scale, invalid_values, scale_name, DEFAULT_DEPTH_SCALE)
    depth_scale, invalid_values = enc.depth_scale, enc.invalid_values
    if split not in SPLITS:
        raise DataError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    base = root / split
    for sub in ("RGB", "GT"):
        if not (base / sub).is_dir():
            raise DataError(f"{base / sub}: folder not found (expected the layout ROOT/{split}/RGB and ROOT/{split}/GT)")
    rgbs, gts = _list_images(base / "RGB"), _list_images(base / "GT", _DEPTH_EXT)
    if not allow_unpaired:
        only_rgb = sorted(set(rgbs) - set(gts))
        only_gt = sorted(set(gts) - set(rgbs))
        if only_rgb:
            raise DataError(f"{rgbs[only_rgb[0]]}: RGB without depth in {base / 'GT'} ({len(only_rgb)} such frames)")
        if only_gt:
            raise DataError(f"{gts[only_gt[0]]}: depth without RGB in {base / 'RGB'} ({len(only_gt)} such frames)")
    names = sorted(set(rgbs) & set(gts))
    if not names:
        raise DataError(f"{base}: no frames found")
    files = [FrameFiles(n, rgbs[n], gts[n]) for n in names]
    return FrameDataset(files, depth_scale, tuple(invalid_values), f"{root} [{split}]")


def _stem_key(path: Path, pattern: str) -> str:
    """The part of ``path``'s name matched by the ``*`` of ``pattern``'s last component."""
    name_pat = Path(pattern).name
    rx = "^" + re.escape(name_pat).replace(r"\*", "(.*?)").replace(r"\?", "(.)") + "$"
    m = re.match(rx, path.name)
    if m and m.groups():
        return "".join(m.groups())
    return path.stem


def load_paired_glob(
    rgb_pattern: str,
    depth_pattern: str,
    depth_scale: float,
    invalid_values: tuple[int, ...] = (0,),
) -> FrameDataset:
    """Pair RGB and depth files by the text their patterns' wildcards match.

    Parameters
    ----------
    rgb_pattern, depth_pattern : str
        Glob patterns such as ``DIR/frame-*.color.jpg`` and ``DIR/frame-*.depth.png``. A frame's
        name is what ``*`` matched (``000000``), and RGB pairs with depth of the same name.
    depth_scale : float
        Stored depth value per metre (1000 for millimetres).
    invalid_values : tuple of int
        Raw codes meaning "no return" (7-Scenes: 0 and 65535).

    Examples
    --------
    >>> ds = load_paired_glob("7scenes/frame-*.color.jpg", "7scenes/frame-*.depth.png",
    ...                       depth_scale=1000, invalid_values=(0, 65535))  # doctest: +SKIP
    """
    rgb_paths = [Path(p) for p in sorted(_glob.glob(rgb_pattern))]
    depth_paths = [Path(p) for p in sorted(_glob.glob(depth_pattern))]
    if not rgb_paths:
        raise DataError(f"{rgb_pattern}: no RGB files match")
    if not depth_paths:
        raise DataError(f"{depth_pattern}: no depth files match")
    rgbs = {_stem_key(p, rgb_pattern): p for p in rgb_paths}
    depths = {_stem_key(p, depth_pattern): p for p in depth_paths}
    only_rgb = sorted(set(rgbs) - set(depths))
    if only_rgb:
        raise DataError(f"{rgbs[only_rgb[0]]}: RGB without a matching depth file ({len(only_rgb)} such)")
    only_d = sorted(set(depths) - set(rgbs))
    if only_d:
        raise DataError(f"{depths[only_d[0]]}: depth without a matching RGB file ({len(only_d)} such)")
    files = [FrameFiles(n, rgbs[n], depths[n]) for n in sorted(rgbs)]
    return FrameDataset(files, float(depth_scale), tuple(invalid_values), f"{rgb_pattern} + {depth_pattern}")


def split_by_ranges(ds: FrameDataset, ranges: dict[str, tuple[str, str]]) -> dict[str, FrameDataset]:
    """Split a dataset by inclusive name ranges, e.g. ``{"train": ("000000", "000598")}``."""
    out = {}
    for split, (lo, hi) in ranges.items():
        files = [f for f in ds.files if lo <= f.name <= hi]
        if not files:
            raise DataError(f"{ds.description}: no frames with names in [{lo}, {hi}] for split {split!r}")
        out[split] = FrameDataset(files, ds.depth_scale, ds.invalid_values, f"{ds.description} [{split}]")
    return out


def stack_frames(frames: Sequence[Frame]) -> tuple[np.ndarray, np.ndarray]:
    """Stack frames of one size into (N, H, W, 3) uint8 RGB and (N, H, W) float32 depth."""
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise DataError(f"frames have different sizes: {sorted(shapes)}")
    return np.stack([f.rgb for f in frames]), np.stack([f.depth for f in frames])
