"""SYNTHIA-SEQS video sequences: 16-bit PNG depth in centimetres in the first channel."""

from __future__ import annotations

import functools
import os
import re
from pathlib import Path
from typing import Iterable

import numpy as np

from qguide.data.datasets import SPLITS, FrameFiles
from qguide.data.formats.dataset_format import (
    Format, Intrinsics, _as_list, _fractions, _list_files, _make, _pair, register_format, split_by_fractions,
)
from qguide.data.io import decode_codes, read_png_array
from qguide.core.errors import ConfigError, DataError

__all__ = ["SynthiaFormat", "read_synthia_depth"]


def read_synthia_depth(
    path: str | os.PathLike,
    scale: float = 100.0,
    invalid_values: Iterable[int] = (0,),
    channel: int = 0,
) -> np.ndarray:
    """Read a SYNTHIA-SEQS depth PNG as float32 metres.

    SYNTHIA-SEQS stores depth as a 16-bit PNG whose *first* channel holds the depth in
    centimetres (the other channels are copies or unused); see the module docstring of
    :class:`SynthiaFormat` for the source of this convention. A single-channel 16-bit PNG is
    accepted as well. 8-bit depth files are rejected (DataError naming the file).
    """
    path = Path(path)
    raw = read_png_array(path)
    if raw.dtype == np.uint8:
        raise DataError(f"{path}: depth image is 8-bit; SYNTHIA depth must be 16-bit (centimetres)")
    if raw.ndim == 3:
        if not 0 <= channel < raw.shape[2]:
            raise ConfigError(f"{path}: depth channel {channel} requested but the PNG has {raw.shape[2]}")
        raw = raw[..., channel]
    return decode_codes(raw, scale, invalid_values)


@register_format
class SynthiaFormat(Format):
    """SYNTHIA video sequences (SYNTHIA-SEQS, Ros et al. CVPR 2016).

    Layout: ``ROOT/SYNTHIA-SEQS-XX-<WEATHER>/RGB/Stereo_Left/<camera>/NNNNNN.png`` and
    ``.../Depth/Stereo_Left/<camera>/NNNNNN.png`` (``ROOT`` may also be one sequence folder).

    Depth encoding implemented: the depth PNG is 16 bit per channel; the **first channel** holds
    the depth in **centimetres** (metres = value / 100), 0 = no depth, and 65535 (the uint16
    ceiling) is treated as "no return". Source of the convention: the README shipped with the
    SYNTHIA-SEQS archives ("Depth: ... depth in centimetres encoded in the first channel of a
    16-bit PNG"); note SYNTHIA-SF uses a different 24-bit RGB encoding, which this loader does
    not read. Override with ``depth_scale`` (value per metre), ``depth_channel`` and
    ``invalid_values`` if your copy differs; ``qguide data check --format synthia`` flags
    implausible ranges. Pillow truncates 16-bit colour PNGs to 8 bit, so these files are decoded
    by :func:`read_png_array` (with OpenCV).

    Options: ``cameras`` (default the paper's left-front ``Omni_F`` and left-rear ``Omni_B``),
    ``weather`` (default ``SUMMER``), ``stereo`` (default ``Stereo_Left``), ``split_preset``:

    * ``paper`` (default): train = sequences 1, 2, 4, 6; sequence 5: validation = its first
      300 frames (per camera), test = the rest;
    * ``time``: every sequence/camera split in time by ``fractions`` (default 0.75/0.125/0.125).

    Frame names: ``seqXX_<camera>_NNNNNN`` (unique across sequences and cameras). Intrinsics:
    ``CameraParams/intrinsics.txt`` (focal, cx, cy) of the first sequence if present, else the
    SYNTHIA-SEQS value f = 532.740352, cx = 640, cy = 380 (1280x760 frames).
    """

    name = "synthia"
    summary = "SYNTHIA-SEQS-XX-SUMMER/{RGB,Depth}/Stereo_Left/Omni_{F,B}/NNNNNN.png, 16-bit cm (1st channel)"
    default_depth_scale = 100.0
    split_presets = ("paper", "time")
    PAPER_TRAIN = (1, 2, 4, 6)
    PAPER_EVAL = 5
    PAPER_VALIDATION_FRAMES = 300
    DEFAULT_INTRINSICS = Intrinsics(532.740352, 532.740352, 640.0, 380.0)

    def load(
        self,
        root,
        depth_scale=None,
        split_preset=None,
        strict=True,
        cameras=("Omni_F", "Omni_B"),
        weather="SUMMER",
        stereo="Stereo_Left",
        depth_channel=0,
        invalid_values=(0, 65535),
        fractions=(0.75, 0.125, 0.125),
        validation_frames=PAPER_VALIDATION_FRAMES,
    ):
        preset = self._preset(split_preset)
        scale = self._scale(depth_scale)
        cams = _as_list(cameras, "cameras")
        invalid = tuple(int(v) for v in (_as_list(invalid_values, "invalid_values") if isinstance(invalid_values, str) else invalid_values))
        rx = re.compile(r"^SYNTHIA-SEQS-(\d+)-(.+)$", re.IGNORECASE)
        seqs: list[tuple[int, Path]] = []
        candidates = [root] + (sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else [])
        for p in candidates:
            m = rx.match(p.name)
            if m and m.group(2).upper() == str(weather).upper():
                seqs.append((int(m.group(1)), p))
        if not seqs:
            raise DataError(f"{root}: no SYNTHIA-SEQS-XX-{str(weather).upper()} sequence folders found")
        reader = functools.partial(read_synthia_depth, scale=scale, invalid_values=invalid, channel=int(depth_channel))
        problems: list[str] = []
        groups: dict[tuple[int, str], list[FrameFiles]] = {}
        for num, seq in sorted(seqs):
            for cam in cams:
                rdir = seq / "RGB" / stereo / cam
                ddir = seq / "Depth" / stereo / cam
                if not rdir.is_dir() and not ddir.is_dir():
                    problems.append(f"{rdir}: camera folder not found (and no {ddir})")
                    continue
                rgbs = {p.stem: p for p in _list_files(rdir, (".png",))}
                deps = {p.stem: p for p in _list_files(ddir, (".png",))}
                keys = _pair(rgbs, deps, problems, lambda k: rdir / f"{k}.png", lambda k: ddir / f"{k}.png")
                groups[(num, cam)] = [FrameFiles(f"seq{num:02d}_{cam}_{k}", rgbs[k], deps[k]) for k in keys]
        intr = self.DEFAULT_INTRINSICS
        ip = sorted(seqs)[0][1] / "CameraParams" / "intrinsics.txt"
        if ip.is_file():
            try:
                vals = [float(v) for v in ip.read_text().split()]
                intr = Intrinsics(vals[0], vals[0], vals[1], vals[2])
            except (ValueError, IndexError, OSError):
                raise DataError(f"{ip}: expected focal length, cx, cy as numbers") from None
        split_files: dict[str, list[FrameFiles]] = {s: [] for s in SPLITS}
        if preset == "paper":
            nval = int(validation_frames)
            for (num, _cam), files in groups.items():
                if num in self.PAPER_TRAIN:
                    split_files["train"].extend(files)
                elif num == self.PAPER_EVAL:
                    split_files["validation"].extend(files[:nval])
                    split_files["test"].extend(files[nval:])
        else:
            fr = _fractions(fractions)
            for files in groups.values():
                for s, part in split_by_fractions(files, fr).items():
                    split_files[s].extend(part)
        out = {
            s: _make(f, scale, invalid, intr, f"{root} [synthia {s}]", depth_reader=reader)
            for s, f in split_files.items()
            if f
        }
        return out, problems
