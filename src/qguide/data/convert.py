"""Convert any loaded dataset to the reference layout ``OUT/{train,validation,test}/{RGB,GT}/<name>.png``.

Every file is written atomically (temporary file + rename), RGB first and GT last, so a frame
whose GT exists is complete; a re-run skips complete pairs and so resumes an interrupted
conversion. ``OUT/layout.json`` records the depth scale and invalid codes (and the frame size when
frames are resized with ``resize=(W, H)``), marked incomplete until the last frame is written
(:mod:`qguide.data.encoding`: every reader refuses an incomplete dataset and takes the scale
from the record); a re-run with another scale or size is refused. Frame names are
sanitised so that no name can escape the output folder.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from qguide.core.atomic import read_json, write_json_atomic
from qguide.data.datasets import SPLITS
from qguide.data.encoding import begin_encoding, check_scale, finish_encoding
from qguide.data.frame import Frame
from qguide.data.io import DEFAULT_DEPTH_SCALE, write_depth, write_rgb
from qguide.data.resize import ResizedFrames
from qguide.core.errors import ConfigError, DataError

__all__ = ["convert_dataset", "resize_datasets", "safe_name"]

_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]")


def safe_name(name: str) -> str:
    """A file-name-safe version of a frame name (no separators, no '..', no leading dot).

    Characters other than letters, digits and ``._+-`` become ``_`` (so ``/`` and ``\\`` can
    never make a path), every run of two or more dots becomes ``_``, and a leading dot becomes
    ``_``; names are cut to 200 characters.

    >>> safe_name("../../etc/passwd")
    '____etc_passwd'
    >>> safe_name("seq01_Omni_F_000123")
    'seq01_Omni_F_000123'
    """
    if not isinstance(name, str) or not name:
        raise DataError(f"frame name {name!r}: empty or not a string")
    s = _UNSAFE.sub("_", name)
    s = re.sub(r"\.{2,}", "_", s)
    if s.startswith("."):
        s = "_" + s[1:]
    s = s[:200]
    if s in ("", ".", ".."):  # pragma: no cover - excluded by the rules above
        raise DataError(f"frame name {name!r}: cannot be made into a file name")
    return s


def _check_layout(out_dir: Path, depth_scale: float, size: tuple[int, int] | None = None) -> None:
    meta = out_dir / "layout.json"
    if meta.is_file():
        d = read_json(meta)
        old = d.get("depth_scale") if isinstance(d, dict) else None
        if old is not None and float(old) != float(depth_scale):
            raise ConfigError(
                f"{out_dir}: already holds a conversion with depth scale {old}; refusing to add frames "
                f"with depth scale {depth_scale} (choose another output folder)"
            )
        old_size = d.get("size") if isinstance(d, dict) else None
        if old_size is not None and (size is None or list(old_size) != list(size)):
            now = f"{size[0]}x{size[1]}" if size else "their own size"
            raise ConfigError(
                f"{out_dir}: already holds frames resized to {old_size[0]}x{old_size[1]}; refusing to add frames "
                f"at {now} (pass --resize {old_size[0]}x{old_size[1]} or choose another output folder)"
            )


class _ResizedSplit(ResizedFrames):
    """:class:`ResizedFrames` that keeps the split's names and semi-density, with scaled intrinsics."""

    def __init__(self, frames: Sequence[Frame], size: tuple[int, int]):
        super().__init__(frames, size)
        names = getattr(frames, "names", None)
        self.names = list(names) if names is not None and len(names) == len(frames) else None
        self.semi_dense = bool(getattr(frames, "semi_dense", False))
        self.description = getattr(frames, "description", "")
        intr = getattr(frames, "intrinsics", None)
        self.intrinsics = None
        if intr is not None and len(frames):
            h, w = frames[0].shape
            sx, sy = size[0] / w, size[1] / h
            # pixel centres: x' + 0.5 = (x + 0.5) * sx
            self.intrinsics = type(intr)(intr.fx * sx, intr.fy * sy, (intr.cx + 0.5) * sx - 0.5,
                                         (intr.cy + 0.5) * sy - 0.5)


def resize_datasets(datasets: dict[str, Sequence[Frame]], size: tuple[int, int]) -> dict[str, Sequence[Frame]]:
    """Lazy views of every split resized to ``size = (W, H)`` (:func:`qguide.data.resize.resize_frame`:
    RGB by area averaging, depth by nearest sample), keeping names and semi-density and scaling
    the intrinsics (read from the first frame's size)."""
    w, h = _check_size(size)
    return {s: _ResizedSplit(ds, (w, h)) for s, ds in datasets.items()}


def _check_size(size) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ConfigError(f"resize: expected (width, height), got {size!r}") from None
    if w < 1 or h < 1:
        raise ConfigError(f"resize: size must be positive, got {w}x{h}")
    return w, h


def _encodable(depth: np.ndarray, depth_scale: float) -> tuple[np.ndarray, int]:
    """Depth (metres, NaN = none) with values beyond what uint16 at ``depth_scale`` holds set to 0
    (no ground truth, never clipped), and how many were."""
    d = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0)
    far = d * depth_scale > 65535.0 + 0.5
    d[far] = 0.0
    return d, int(far.sum())


def _report_split(folder: Path, n: int, written: int, skipped: int, far: int, depth_scale: float,
                  progress: bool) -> None:
    """The progress line of a converted split, and a warning counting the depth dropped as beyond the encoding."""
    max_depth = 65535.0 / depth_scale
    if far:
        print(f"qguide: warning: convert {folder.name}: {far} depth pixel(s) beyond {max_depth:g} m, the most a "
              f"uint16 PNG at depth scale {depth_scale:g} holds, stored as no ground truth (lower --depth-scale to "
              f"keep them)", file=sys.stderr, flush=True)
    if progress:
        print(f"convert {folder.name}: {n} frames ({written} written, {skipped} already present) -> {folder}; "
              f"depth beyond {max_depth:.1f} m stored as no-GT", file=sys.stderr, flush=True)


def _check_known_names(datasets, out_dir: Path) -> None:
    """Refuse, before writing, two frame names of one split that sanitise to one file (when the
    splits know their names; otherwise the loop below finds it)."""
    for split, ds in datasets.items():
        names = list(getattr(ds, "names", None) or [])
        if len(names) != len(ds):
            continue
        seen: dict[str, str] = {}
        for name in names:
            f = safe_name(name)
            if f in seen:
                raise DataError(f"{out_dir / split}: frame names {seen[f]!r} and {name!r} both map to file {f}.png "
                                f"(nothing was written)")
            seen[f] = name


def convert_dataset(
    datasets: dict[str, Sequence[Frame]],
    out_dir: str | os.PathLike,
    depth_scale: float = DEFAULT_DEPTH_SCALE,
    progress: bool = False,
    resize: tuple[int, int] | None = None,
) -> dict[str, int]:
    """Write ``{split: frames}`` to the reference layout under ``out_dir``.

    Parameters
    ----------
    datasets : dict
        Split name (``train``, ``validation``, ``test``) -> a sequence of :class:`Frame`
        (e.g. the result of :func:`qguide.data.formats.open_dataset`).
    out_dir : path-like
        Output root.
    depth_scale : float
        GT PNG value per metre (256: the reference convention, up to 255.99 m). Depth beyond the
        encodable range (65535 / depth_scale) is written as 0 (no GT) instead of being clipped.
    progress : bool
        Print one progress line per split (and every 100 frames) to stderr.
    resize : (int, int), optional
        Resize every frame to ``(W, H)`` (:func:`resize_datasets`); recorded in ``layout.json`` as
        ``size``, and a later conversion into ``out_dir`` at another size is refused.

    Returns
    -------
    dict
        Split -> number of frames now in the output (written now or already present).

    Raises
    ------
    ConfigError
        Unknown split name, bad scale or size, or ``out_dir`` converted before with another scale
        or size.
    DataError
        A source frame cannot be read, or two names of one split sanitise to the same file name.
    """
    out_dir = Path(out_dir)
    bad = sorted(set(datasets) - set(SPLITS))
    if bad:
        raise ConfigError(f"unknown split(s) {', '.join(bad)}; expected {', '.join(SPLITS)}")
    depth_scale = check_scale(depth_scale, "depth scale")
    if resize is not None:
        resize = _check_size(resize)
        datasets = resize_datasets(datasets, resize)
    _check_layout(out_dir, depth_scale, resize)
    _check_known_names(datasets, out_dir)  # before anything is written
    record = _begin_output(datasets, out_dir, depth_scale, resize)
    counts: dict[str, int] = {}
    for split, ds in datasets.items():
        n = len(ds)
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=n, desc=f"convert {split}", unit="frame", leave=False, dynamic_ncols=True)
        written, skipped, far = _write_split(ds, out_dir, split, depth_scale, bar)
        counts[split] = written + skipped
        if bar is not None:
            bar.close()
        _report_split(out_dir / split, counts[split], written, skipped, far, depth_scale, progress)
    finish_encoding(out_dir, record)  # readers refuse the dataset until here (qguide.data.encoding)
    return counts


def _begin_output(datasets, out_dir: Path, depth_scale: float, resize: tuple[int, int] | None) -> dict:
    """Record the encoding being written (:func:`begin_encoding`) and the shared intrinsics; returns the record."""
    intrinsics = {getattr(ds, "intrinsics", None) for ds in datasets.values()}
    extra: dict = {}
    if any(getattr(ds, "semi_dense", False) for ds in datasets.values()):
        extra["semi_dense"] = True
    if resize is not None:
        extra["size"] = list(resize)
    record = begin_encoding(out_dir, depth_scale, (0,), "convert", **extra)
    if len(intrinsics) == 1 and None not in intrinsics:
        (intr,) = intrinsics
        write_json_atomic(out_dir / "intrinsics.json", {k: float(v) for k, v in intr._asdict().items()})
    return record


def _write_split(ds: Sequence[Frame], out_dir: Path, split: str, depth_scale: float, bar) -> tuple[int, int, int]:
    """Write the frames of one split that are not there yet: ``(written, skipped, depth pixels dropped as far)``."""
    rgb_dir, gt_dir = out_dir / split / "RGB", out_dir / split / "GT"
    root_resolved = out_dir.resolve()
    names = list(getattr(ds, "names", None) or [])
    n = len(ds)
    if len(names) != n:
        names = [None] * n  # learn names from the frames themselves
    seen: dict[str, str] = {}
    written = skipped = far = 0
    for i in range(n):
        frame = None
        name = names[i]
        if name is None:
            frame = ds[i]
            name = frame.name
        fname = safe_name(name)
        if fname in seen:
            raise DataError(
                f"{out_dir / split}: frame names {seen[fname]!r} and {name!r} both map to file {fname}.png"
            )
        seen[fname] = name
        rgb_path, gt_path = rgb_dir / f"{fname}.png", gt_dir / f"{fname}.png"
        for p in (rgb_path, gt_path):
            if root_resolved not in p.resolve().parents:  # defence in depth
                raise DataError(f"{p}: frame name {name!r} would escape {out_dir}")
        if rgb_path.is_file() and gt_path.is_file():
            skipped += 1
        else:
            if frame is None:
                frame = ds[i]
            depth, n_far = _encodable(frame.depth, depth_scale)
            far += n_far
            write_rgb(rgb_path, frame.rgb)
            write_depth(gt_path, depth, depth_scale)
            written += 1
        if bar is not None:
            bar.update(1)
    return written, skipped, far
