"""Microsoft 7-Scenes (format ``7scenes``): ``frame-NNNNNN.color.jpg`` + ``.depth.png`` in millimetres."""

from __future__ import annotations

import re
from pathlib import Path

from qguide.data.datasets import SPLITS, FrameFiles
from qguide.data.formats.dataset_format import (
    Format,
    Intrinsics,
    _fractions,
    _make,
    _pair,
    _read_matrix_intrinsics,
    _require_dir,
    _split_map,
    register_format,
    split_by_fractions,
)
from qguide.core.errors import ConfigError


@register_format
class SevenScenesFormat(Format):
    """Microsoft 7-Scenes / KinectFusion style folders.

    ``ROOT`` holds ``frame-NNNNNN.color.(jpg|png)`` + ``frame-NNNNNN.depth.png`` directly or in
    ``seq-XX`` sub-folders. Depth is uint16 millimetres (metres = value / 1000); 0 and 65535
    mean no return. Splits by frame number, in time (consecutive frames are near duplicates):
    each sequence's sorted frames split by ``fractions`` (default first 75 % train, next 12.5 %
    validation, last 12.5 % test; for the 400 shared redkitchen frames, 000000-000598 /
    000600-000698 / 000700-000798, the README's suggested split), or explicit ``ranges``
    (``{"train": ("000000", "000598"), ...}`` or ``"train=000000-000598;..."``, inclusive frame
    numbers). Names: ``NNNNNN`` (``seq-XX_NNNNNN`` with sequence folders). Intrinsics:
    ``camera-intrinsics.txt`` (3x3 matrix) if present, else the published fx = fy = 585,
    cx = 320, cy = 240.
    """

    name = "7scenes"
    summary = "frame-NNNNNN.color.jpg + frame-NNNNNN.depth.png (uint16 mm, 0/65535 = none)"
    default_depth_scale = 1000.0
    split_presets = ("fractions",)
    DEFAULT_INTRINSICS = Intrinsics(585.0, 585.0, 320.0, 240.0)

    def load(self, root, depth_scale=None, split_preset=None, strict=True, fractions=(0.75, 0.125, 0.125), ranges=None):
        self._preset(split_preset)
        scale = self._scale(depth_scale)
        _require_dir(root, "7-Scenes")
        folders = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("seq-")) or [root]
        rx = re.compile(r"^frame-(\d+)\.(color|depth)\.(png|jpg|jpeg)$", re.IGNORECASE)
        problems: list[str] = []
        rng = None
        if ranges is not None:
            rng = {}
            items = _split_map(ranges, "ranges") if isinstance(ranges, str) else {k: v for k, v in ranges.items()}
            for s, v in items.items():
                if s not in SPLITS:
                    raise ConfigError(f"option ranges: unknown split {s!r}")
                if isinstance(v, list) and len(v) == 1 and "-" in v[0]:
                    v = v[0].split("-", 1)
                if len(v) != 2:
                    raise ConfigError(f"option ranges: {s} needs (first, last) frame numbers, got {v!r}")
                rng[s] = (int(v[0]), int(v[1]))
        fr = _fractions(fractions)
        split_files: dict[str, list[FrameFiles]] = {s: [] for s in SPLITS}
        intr = self.DEFAULT_INTRINSICS
        for folder in folders:
            rgbs: dict[str, Path] = {}
            deps: dict[str, Path] = {}
            for p in folder.iterdir():
                m = rx.match(p.name)
                if not m:
                    continue
                (rgbs if m.group(2).lower() == "color" else deps)[m.group(1)] = p
            if not rgbs and not deps:
                problems.append(f"{folder}: no frame-NNNNNN.color/.depth files")
                continue
            keys = _pair(
                rgbs, deps, problems,
                lambda k, f=folder: f / f"frame-{k}.color.jpg",
                lambda k, f=folder: f / f"frame-{k}.depth.png",
            )
            prefix = "" if folder == root else f"{folder.name}_"
            files = [FrameFiles(prefix + k, rgbs[k], deps[k]) for k in sorted(keys, key=int)]
            if rng is not None:
                for s, (lo, hi) in rng.items():
                    split_files[s] += [f for f, k in zip(files, sorted(keys, key=int)) if lo <= int(k) <= hi]
            else:
                for s, part in split_by_fractions(files, fr).items():
                    split_files[s] += part
            ip = folder / "camera-intrinsics.txt"
            if not ip.is_file():
                ip = root / "camera-intrinsics.txt"
            if ip.is_file():
                intr = _read_matrix_intrinsics(ip)
        out = {s: _make(f, scale, (0, 65535), intr, f"{root} [7scenes {s}]") for s, f in split_files.items() if f}
        return out, problems
