"""``qguide data check``: look over a dataset and list *every* problem, each naming its file.

Checks: frames per split; RGB paired with depth (missing partners); unreadable or truncated
files; RGB/depth size mismatches; depth encodings that look wrong (8-bit or multi-channel
depth, NaN/inf/negative values, no valid pixel, values beyond ``max_depth`` metres for the
declared scale, only codes <= 255 in a 16-bit file, the uint16 ceiling 65535 appearing as a
depth, a maximum below 0.1 m); the per-frame fraction of valid pixels and the depth range over
valid pixels.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from qguide.data.datasets import SPLITS, FrameDataset, FrameFiles, _list_images
from qguide.data.formats import _load, get_format, read_png_array
from qguide.data.io import DEFAULT_DEPTH_SCALE, read_rgb
from qguide.errors import ConfigError, DataError

__all__ = ["CheckReport", "check_dataset", "format_report"]


@dataclass
class CheckReport:
    """What :func:`check_dataset` found.

    Attributes
    ----------
    counts : dict
        Split -> number of (paired) frames.
    problems : list of str
        One line per problem, each naming the file.
    notes : list of str
        Facts that are not problems (absent splits, frames sampled).
    valid_fractions : dict
        ``"split/name"`` -> fraction of pixels with valid depth, for the frames checked.
    """

    root: str
    fmt: str
    depth_scale: float | None = None
    counts: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    frames_checked: int = 0
    valid_fractions: dict[str, float] = field(default_factory=dict)
    depth_min: float | None = None
    depth_max: float | None = None
    semi_dense: bool = False

    @property
    def ok(self) -> bool:
        """No problems and at least one frame."""
        return not self.problems and sum(self.counts.values()) > 0

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def _vf(self) -> np.ndarray:
        return np.array(list(self.valid_fractions.values()), dtype=np.float64)

    @property
    def valid_fraction_mean(self) -> float | None:
        v = self._vf()
        return float(v.mean()) if v.size else None

    @property
    def valid_fraction_min(self) -> float | None:
        v = self._vf()
        return float(v.min()) if v.size else None

    @property
    def valid_fraction_max(self) -> float | None:
        v = self._vf()
        return float(v.max()) if v.size else None


def _reference_files(root: Path, report: CheckReport) -> dict[str, list[FrameFiles]]:
    """Pair the reference layout ourselves, recording every unpaired file as a problem."""
    out: dict[str, list[FrameFiles]] = {}
    if not root.is_dir():
        report.problems.append(f"{root}: folder not found")
        return out
    for split in SPLITS:
        base = root / split
        if not base.is_dir():
            report.notes.append(f"{base}: split folder absent")
            continue
        missing = [sub for sub in ("RGB", "GT") if not (base / sub).is_dir()]
        for sub in missing:
            report.problems.append(f"{base / sub}: folder not found (expected {split}/RGB and {split}/GT)")
        if missing:
            continue
        rgbs, gts = _list_images(base / "RGB"), _list_images(base / "GT")
        for n in sorted(set(rgbs) - set(gts)):
            report.problems.append(f"{rgbs[n]}: RGB without depth (expected {base / 'GT' / (n + '.png')})")
        for n in sorted(set(gts) - set(rgbs)):
            report.problems.append(f"{gts[n]}: depth without RGB (expected {base / 'RGB' / (n + '.png')})")
        names = sorted(set(rgbs) & set(gts))
        if not names:
            report.problems.append(f"{base}: no frames found")
            continue
        out[split] = [FrameFiles(n, rgbs[n], gts[n]) for n in names]
    return out


def _check_pair(
    ff: FrameFiles,
    scale: float,
    invalid: tuple[int, ...],
    channel: int | None,
    max_depth: float,
    problems: list[str],
) -> tuple[float, float, float] | None:
    """Check one RGB/depth pair; returns (valid fraction, min, max) or None if unusable."""
    rgb_shape = None
    try:
        rgb_shape = read_rgb(ff.rgb).shape[:2]
    except DataError as exc:
        problems.append(str(exc))
    path = ff.depth
    try:
        raw = read_png_array(path)
    except DataError as exc:
        problems.append(str(exc))
        return None
    if raw.ndim == 3:
        if channel is None or channel >= raw.shape[2]:
            problems.append(f"{path}: depth image has {raw.shape[2]} channels, expected one 16-bit channel")
            return None
        raw = raw[..., channel]
    if raw.dtype == np.uint8 or raw.dtype == np.bool_:
        problems.append(f"{path}: depth image is 8-bit; expected 16-bit depth (value = metres x {scale:g})")
        return None
    if rgb_shape is not None and rgb_shape != raw.shape:
        problems.append(
            f"{path}: depth is {raw.shape[1]}x{raw.shape[0]} but its RGB {ff.rgb.name} is "
            f"{rgb_shape[1]}x{rgb_shape[0]}"
        )
    r = raw.astype(np.float64)
    nonfinite = ~np.isfinite(r)
    if nonfinite.any():
        problems.append(f"{path}: depth holds {int(nonfinite.sum())} NaN or infinite values")
    with np.errstate(invalid="ignore"):
        neg = r < 0
    if neg.any():
        problems.append(f"{path}: depth holds {int(neg.sum())} negative values")
    valid = np.isfinite(r) & (r > 0)
    for code in invalid:
        valid &= r != code
    nvalid = int(valid.sum())
    frac = nvalid / r.size if r.size else 0.0
    if nvalid == 0:
        problems.append(f"{path}: no valid depth (all pixels are 0 or no-return codes)")
        return frac, np.nan, np.nan
    codes = r[valid]
    cmax = float(codes.max())
    metres = codes / scale
    dmin, dmax = float(metres.min()), float(metres.max())
    if dmax > max_depth:
        problems.append(
            f"{path}: depth up to {dmax:.1f} m (code {cmax:.0f}) at depth scale {scale:g}: "
            f"beyond {max_depth:g} m, wrong depth scale?"
        )
    if np.issubdtype(raw.dtype, np.integer):
        if cmax <= 255:
            problems.append(
                f"{path}: 16-bit depth uses only codes <= 255 (max {cmax:.0f}): 8-bit data saved as 16 bit?"
            )
        if 65535 not in invalid:
            n_ceiling = int((raw == 65535).sum())
            if n_ceiling:
                problems.append(
                    f"{path}: {n_ceiling} pixels hold 65535, the uint16 ceiling (read as {65535 / scale:.1f} m): "
                    "a clipping or no-return code?"
                )
    if dmax < 0.1:
        problems.append(f"{path}: depth at most {dmax:.3f} m at depth scale {scale:g}: wrong depth scale?")
    return frac, dmin, dmax


def check_dataset(
    root: str | os.PathLike,
    fmt: str = "reference",
    max_frames: int | None = None,
    max_depth: float = 300.0,
    **options,
) -> CheckReport:
    """Check a dataset in layout ``fmt`` and collect every problem (never stops at the first).

    Parameters
    ----------
    root : path-like
        The dataset folder (the ``.mat`` file for ``nyuv2``).
    fmt : str
        A name of :data:`qguide.data.formats.FORMATS`.
    max_frames : int, optional
        Read at most this many frames per split (evenly spaced); pairing is still checked for
        all frames.
    max_depth : float
        Depth in metres above which values are flagged as implausible for the declared scale.
    **options
        Format options (``depth_scale`` ...), as for :func:`~qguide.data.formats.open_dataset`.

    Raises
    ------
    ConfigError
        Unknown format or option (a user error, not a data problem).
    """
    root = Path(root)
    get_format(fmt)
    report = CheckReport(str(root), fmt)
    datasets: dict[str, Sequence] = {}
    if fmt == "reference":
        scale = float(options.pop("depth_scale", None) or DEFAULT_DEPTH_SCALE)
        invalid = tuple(options.pop("invalid_values", (0,)))
        if options:
            raise ConfigError(f"format reference: unknown option(s) {', '.join(sorted(options))}")
        for split, files in _reference_files(root, report).items():
            datasets[split] = FrameDataset(files, scale, invalid, f"{root} [{split}]")
    else:
        try:
            datasets, problems = _load(fmt, root, strict=False, **options)
            report.problems.extend(problems)
        except DataError as exc:
            report.problems.append(str(exc))
    scales = set()
    dmins, dmaxs = [], []
    for split, ds in datasets.items():
        n = len(ds)
        report.counts[split] = n
        report.semi_dense |= bool(getattr(ds, "semi_dense", False))
        idx = list(range(n))
        if max_frames is not None and n > max_frames:
            idx = sorted(set(np.linspace(0, n - 1, int(max_frames)).round().astype(int).tolist()))
            report.notes.append(f"{split}: read {len(idx)} of {n} frames (max_frames={max_frames})")
        files = getattr(ds, "files", None)
        if files is not None:
            scale = float(ds.depth_scale)
            scales.add(scale)
            reader = getattr(ds, "depth_reader", None)
            channel = None
            if isinstance(reader, functools.partial):
                channel = int(reader.keywords.get("channel", 0))
            for i in idx:
                res = _check_pair(files[i], scale, tuple(ds.invalid_values), channel, max_depth, report.problems)
                report.frames_checked += 1
                if res is None:
                    continue
                frac, dmin, dmax = res
                report.valid_fractions[f"{split}/{files[i].name}"] = frac
                if np.isfinite(dmin):
                    dmins.append(dmin)
                    dmaxs.append(dmax)
        else:  # array-backed (NYU HDF5): check the decoded frames
            names = ds.names
            for i in idx:
                report.frames_checked += 1
                try:
                    fr = ds[i]
                except DataError as exc:
                    report.problems.append(str(exc))
                    continue
                v = fr.valid_mask()
                frac = float(v.mean())
                report.valid_fractions[f"{split}/{names[i]}"] = frac
                where = f"{getattr(ds, 'path', root)} [{names[i]}]"
                if not v.any():
                    report.problems.append(f"{where}: no valid depth")
                    continue
                dmin, dmax = float(fr.depth[v].min()), float(fr.depth[v].max())
                if dmax > max_depth:
                    report.problems.append(f"{where}: depth up to {dmax:.1f} m: beyond {max_depth:g} m")
                dmins.append(dmin)
                dmaxs.append(dmax)
    if len(scales) == 1:
        report.depth_scale = scales.pop()
    if dmins:
        report.depth_min, report.depth_max = float(min(dmins)), float(max(dmaxs))
    if not datasets and not report.problems:
        report.problems.append(f"{root}: no frames found")
    return report


def format_report(report: CheckReport) -> str:
    """A human-readable summary, problems last (one per line)."""
    lines = [f"data check: {report.root} (format {report.fmt}"
             + (f", depth scale {report.depth_scale:g}" if report.depth_scale else "") + ")"]
    if report.counts:
        lines.append("  frames: " + ", ".join(f"{s} {n}" for s, n in report.counts.items())
                     + f" (total {report.total}, {report.frames_checked} read)")
    else:
        lines.append("  frames: none")
    if report.valid_fractions:
        lines.append(
            f"  valid fraction: mean {report.valid_fraction_mean:.3f}, min {report.valid_fraction_min:.3f}, "
            f"max {report.valid_fraction_max:.3f}" + (" (semi-dense GT)" if report.semi_dense else "")
        )
    if report.depth_min is not None:
        lines.append(f"  depth range over valid pixels: {report.depth_min:.3f} - {report.depth_max:.3f} m")
    for note in report.notes:
        lines.append(f"  note: {note}")
    if report.problems:
        lines.append(f"  {len(report.problems)} problem(s):")
        lines.extend(f"    {p}" for p in report.problems)
    else:
        lines.append("  OK: no problems found" if report.ok else "  no frames")
    return "\n".join(lines)
