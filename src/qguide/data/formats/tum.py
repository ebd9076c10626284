"""TUM RGB-D sequences: ``rgb.txt`` / ``depth.txt`` associated by timestamp, depth / 5000."""

from __future__ import annotations

import bisect
from pathlib import Path
from typing import Sequence

from qguide.data.datasets import SPLITS, FrameFiles
from qguide.data.formats.dataset_format import (
    Format, Intrinsics, _fractions, _make, _require_dir, register_format, split_by_fractions,
)
from qguide.core.errors import DataError

__all__ = ["TumFormat", "associate"]


@register_format
class TumFormat(Format):
    """TUM RGB-D benchmark (Sturm et al. IROS 2012).

    A sequence folder holds ``rgb.txt`` and ``depth.txt`` (``timestamp filename`` lines, ``#``
    comments) with ``rgb/`` and ``depth/`` PNGs; depth is uint16, metres x 5000, 0 = no return.
    ``ROOT`` is one sequence folder or a folder of them. RGB and depth are associated like the
    benchmark's ``associate.py``: candidate pairs within ``max_difference`` (default 0.02 s) are
    accepted greedily in order of increasing time difference, each image used at most once.
    Splits: each sequence in time by ``fractions`` (default 0.75 / 0.125 / 0.125). Names:
    ``<sequence>_<rgb timestamp>``. Intrinsics: the benchmark's published values for freiburg1/2/3
    by sequence name (fr1 517.3/516.5/318.6/255.3, fr2 520.9/521.0/325.1/249.7,
    fr3 535.4/539.2/320.1/247.6), else the ROS default 525/525/319.5/239.5.
    """

    name = "tum"
    summary = "rgb.txt + depth.txt associations (<= 0.02 s), depth PNG / 5000"
    default_depth_scale = 5000.0
    split_presets = ("time",)
    INTRINSICS = {
        "freiburg1": Intrinsics(517.3, 516.5, 318.6, 255.3),
        "freiburg2": Intrinsics(520.9, 521.0, 325.1, 249.7),
        "freiburg3": Intrinsics(535.4, 539.2, 320.1, 247.6),
    }
    DEFAULT_INTRINSICS = Intrinsics(525.0, 525.0, 319.5, 239.5)

    def load(self, root, depth_scale=None, split_preset=None, strict=True, max_difference=0.02, fractions=(0.75, 0.125, 0.125)):
        self._preset(split_preset)
        scale = self._scale(depth_scale)
        _require_dir(root, "TUM RGB-D")
        seqs = [root] if (root / "rgb.txt").is_file() else sorted(p for p in root.iterdir() if (p / "rgb.txt").is_file())
        if not seqs:
            raise DataError(f"{root}: no rgb.txt found (expected a TUM RGB-D sequence folder or a folder of them)")
        fr = _fractions(fractions)
        problems: list[str] = []
        split_files: dict[str, list[FrameFiles]] = {s: [] for s in SPLITS}
        intrs = set()
        for seq in seqs:
            dtxt = seq / "depth.txt"
            if not dtxt.is_file():
                problems.append(f"{dtxt}: depth list not found")
                continue
            rgb = _read_tum_list(seq / "rgb.txt")
            dep = _read_tum_list(dtxt)
            pairs = associate(list(rgb), list(dep), float(max_difference))
            if not pairs:
                problems.append(f"{seq}: no RGB/depth timestamps within {max_difference} s")
                continue
            files = []
            for tr, td in pairs:
                r, d = seq / rgb[tr], seq / dep[td]
                if not r.is_file():
                    problems.append(f"{r}: RGB file listed in rgb.txt not found")
                    continue
                if not d.is_file():
                    problems.append(f"{d}: depth file listed in depth.txt not found")
                    continue
                files.append(FrameFiles(f"{seq.name}_{tr:.6f}", r, d))
            for s, part in split_by_fractions(files, fr).items():
                split_files[s] += part
            intr = next((v for k, v in self.INTRINSICS.items() if k in seq.name), self.DEFAULT_INTRINSICS)
            intrs.add(intr)
        it = next(iter(intrs)) if len(intrs) == 1 else None
        out = {s: _make(f, scale, (0,), it, f"{root} [tum {s}]") for s, f in split_files.items() if f}
        return out, problems


def _read_tum_list(path: Path) -> dict[float, str]:
    out: dict[float, str] = {}
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or exc})") from None
    for n, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            out[float(parts[0])] = parts[1]
        except (ValueError, IndexError):
            raise DataError(f"{path}:{n}: expected 'timestamp filename', got {line!r}") from None
    return out


def associate(first: Sequence[float], second: Sequence[float], max_difference: float = 0.02) -> list[tuple[float, float]]:
    """TUM ``associate.py`` matching: greedy by time difference, one-to-one, within ``max_difference``.

    Returns the pairs ``(t_first, t_second)`` sorted by ``t_first``.
    """
    b = sorted(second)
    cands = []
    for a in first:
        lo = bisect.bisect_left(b, a - max_difference)
        hi = bisect.bisect_right(b, a + max_difference)
        for t in b[lo:hi]:
            diff = abs(a - t)
            if diff < max_difference:
                cands.append((diff, a, t))
    cands.sort()
    used_a, used_b, pairs = set(), set(), []
    for _d, a, t in cands:
        if a in used_a or t in used_b:
            continue
        used_a.add(a)
        used_b.add(t)
        pairs.append((a, t))
    return sorted(pairs)
