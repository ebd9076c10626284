"""``qguide data check``: look over a dataset and list *every* problem, each naming its file.

Checks: frames per split; RGB paired with depth (missing partners); unreadable or truncated
files; RGB/depth size mismatches; frames of different sizes within a split; depth encodings
that look wrong (8-bit or multi-channel depth, NaN/inf/negative values, no valid pixel, values
beyond ``max_depth`` metres for the declared scale, only codes <= 255 in a 16-bit file, the
uint16 ceiling 65535 appearing as a depth, a maximum below 0.1 m); the per-frame fraction of
valid pixels.

It also reports the depth distribution in metres over the valid pixels, as the loaders decode
it (integer codes / depth scale; float files are metres): percentiles, the share beyond DT and
the maximum, and warns where that distribution is implausible for the declared encoding (most
pixels beyond DT, a maximum far past DT, integer millimetres read at another scale).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from qguide.data.datasets import _DEPTH_EXT, SPLITS, FrameDataset, FrameFiles, _list_images
from qguide.data.formats.dataset_format import _load, get_format
from qguide.data.io import DEFAULT_DEPTH_SCALE, is_float_depth, read_depth_array, read_rgb
from qguide.core.errors import ConfigError, ConfigTypeError, DataError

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
    warnings : list of str
        Findings that are probably wrong but not certainly (an implausible depth distribution
        for the declared encoding); they do not make the report fail.
    depth_percentiles : dict
        ``"p1", "p5", "p50", "p95", "p99"`` -> metres, over (a deterministic subsample of) the
        valid pixels of the frames checked.
    beyond_dt_fraction : float or None
        Share of valid pixels deeper than ``depth_threshold`` (they count as no measurement).
    float_depth : bool
        Some depth files hold floats (read as metres, not scaled).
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
    warnings: list[str] = field(default_factory=list)
    depth_threshold: float = 100.0
    depth_percentiles: dict[str, float] = field(default_factory=dict)
    beyond_dt_fraction: float | None = None
    float_depth: bool = False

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
        rgbs, gts = _list_images(base / "RGB"), _list_images(base / "GT", _DEPTH_EXT)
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


#: valid depths kept per frame for the percentiles (every k-th valid pixel)
_SAMPLE_PER_FRAME = 4096


@dataclass
class _FrameResult:
    frac: float
    dmin: float
    dmax: float
    shape: tuple[int, int]
    is_float: bool
    n_valid: int = 0
    n_beyond: int = 0
    sample: np.ndarray | None = None


def _metres_summary(metres: np.ndarray, dt: float) -> tuple[int, np.ndarray]:
    """(pixels beyond DT, every k-th value) of the valid depths of one frame."""
    step = max(1, metres.size // _SAMPLE_PER_FRAME)
    return int(np.count_nonzero(metres > dt)), metres[::step].astype(np.float64)


def _check_pair(
    ff: FrameFiles,
    scale: float,
    invalid: tuple[int, ...],
    channel: int | None,
    max_depth: float,
    problems: list[str],
    depth_threshold: float = np.inf,
) -> _FrameResult | None:
    """Check one RGB/depth pair; None if the depth file is unusable."""
    rgb_shape = None
    try:
        rgb_shape = read_rgb(ff.rgb).shape[:2]
    except DataError as exc:
        problems.append(str(exc))
    path = ff.depth
    raw = _raw_depth(ff, scale, channel, rgb_shape, problems)
    if raw is None:
        return None
    is_float = is_float_depth(raw)
    r = raw.astype(np.float64)
    nonfinite = ~np.isfinite(r)
    if nonfinite.any():
        problems.append(f"{path}: depth holds {int(nonfinite.sum())} NaN or infinite values")
    with np.errstate(invalid="ignore"):
        neg = r < 0
    if neg.any():
        problems.append(f"{path}: depth holds {int(neg.sum())} negative values")
    valid = np.isfinite(r) & (r > 0)
    if not is_float:
        for code in invalid:
            valid &= r != code
    nvalid = int(valid.sum())
    frac = nvalid / r.size if r.size else 0.0
    shape = (int(raw.shape[0]), int(raw.shape[1]))
    if nvalid == 0:
        problems.append(f"{path}: no valid depth (all pixels are 0 or no-return codes)")
        return _FrameResult(frac, np.nan, np.nan, shape, is_float)
    codes = r[valid]
    cmax = float(codes.max())
    metres = codes if is_float else codes / scale
    how = "float metres" if is_float else f"depth scale {scale:g}"
    dmin, dmax = float(metres.min()), float(metres.max())
    if dmax > max_depth:
        code = "" if is_float else f" (code {cmax:.0f})"
        problems.append(
            f"{path}: depth up to {dmax:.1f} m{code} at {how}: beyond {max_depth:g} m, wrong depth scale?"
        )
    if not is_float:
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
        problems.append(f"{path}: depth at most {dmax:.3f} m at {how}: wrong depth scale?")
    n_beyond, sample = _metres_summary(metres, depth_threshold)
    return _FrameResult(frac, dmin, dmax, shape, is_float, nvalid, n_beyond, sample)


def _raw_depth(ff: FrameFiles, scale: float, channel: int | None, rgb_shape,
               problems: list[str]) -> np.ndarray | None:
    """The stored depth values of ``ff`` as one (H, W) channel, or None (with a problem) when unusable.

    A size that differs from the RGB's is a problem too, but the values are still returned.
    """
    path = ff.depth
    try:
        raw = read_depth_array(path)
    except DataError as exc:
        problems.append(str(exc))
        return None
    if raw.ndim == 3:
        if channel is None or channel >= raw.shape[2]:
            problems.append(f"{path}: depth image has {raw.shape[2]} channels, expected one 16-bit channel")
            return None
        raw = raw[..., channel]
    if raw.ndim != 2:
        problems.append(f"{path}: depth array has shape {raw.shape}, expected (H, W)")
        return None
    if raw.dtype == np.uint8 or raw.dtype == np.bool_:
        problems.append(f"{path}: depth image is 8-bit; expected 16-bit depth (value = metres x {scale:g})")
        return None
    if rgb_shape is not None and rgb_shape != raw.shape:
        problems.append(
            f"{path}: depth is {raw.shape[1]}x{raw.shape[0]} but its RGB {ff.rgb.name} is "
            f"{rgb_shape[1]}x{rgb_shape[0]}"
        )
    return raw

class _Distribution:
    """Depth statistics accumulated over the frames checked."""

    def __init__(self) -> None:
        self.samples: list[np.ndarray] = []
        self.n_valid = 0
        self.n_beyond = 0
        self.max = -np.inf
        self.integer_scales: set[float] = set()

    def add(self, res: _FrameResult, scale: float | None) -> None:
        if res.sample is None:
            return
        self.samples.append(res.sample)
        self.n_valid += res.n_valid
        self.n_beyond += res.n_beyond
        self.max = max(self.max, res.dmax)
        if not res.is_float and scale is not None:
            self.integer_scales.add(float(scale))

    def finish(self, report: "CheckReport") -> None:
        if not self.samples:
            return
        v = np.concatenate(self.samples)
        qs = np.percentile(v, [1, 5, 50, 95, 99])
        report.depth_percentiles = {k: float(x) for k, x in zip(("p1", "p5", "p50", "p95", "p99"), qs)}
        report.beyond_dt_fraction = self.n_beyond / self.n_valid if self.n_valid else 0.0
        dt = report.depth_threshold
        if report.beyond_dt_fraction > 0.5:
            report.warnings.append(
                f"{report.beyond_dt_fraction:.0%} of the valid pixels lie beyond DT = {dt:g} m (they count as no "
                "measurement): wrong depth scale, or DT too small for this sensor?")
        if self.max > 2 * dt:
            report.warnings.append(f"the maximum depth {self.max:.1f} m is far beyond DT = {dt:g} m: "
                                   "a far-plane or no-return code read as depth, or a wrong depth scale?")
        median = report.depth_percentiles["p50"]
        if len(self.integer_scales) == 1:
            scale = next(iter(self.integer_scales))
            median_mm = median * scale / 1000.0  # the same codes read as millimetres
            if abs(scale - 1000.0) > 1e-9 and median > 50.0 and 0.2 <= median_mm <= 20.0:
                report.warnings.append(
                    f"median depth {median:.1f} m at depth scale {scale:g} looks like millimetres (as millimetres "
                    f"it would be {median_mm:.2f} m): set depth_scale = 1000 in its data.sources item (--depth-scale 1000)")


def _check_sizes(split: str, shapes: dict[tuple[int, int], list[str]], problems: list[str]) -> None:
    """A split whose frames differ in size cannot be batched: one problem naming examples."""
    if len(shapes) < 2:
        return
    parts = [f"{w}x{h} ({len(names)} frame{'s' if len(names) != 1 else ''}, e.g. {names[0]})"
             for (h, w), names in sorted(shapes.items(), key=lambda kv: -len(kv[1]))]
    problems.append(f"{split}: frames of different sizes in one split: {'; '.join(parts)}")


def check_dataset(
    root: str | os.PathLike,
    fmt: str = "reference",
    max_frames: int | None = None,
    max_depth: float = 300.0,
    depth_threshold: float = 100.0,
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
        Read at most this many frames per split (evenly spaced, >= 1); pairing is still
        checked for all frames.
    max_depth : float
        Depth in metres above which values are flagged as implausible for the declared scale.
    depth_threshold : float
        DT in metres (``sampling.depth_threshold``): the report gives the share of valid pixels
        beyond it and warns when most are.
    **options
        Format options (``depth_scale`` ...), as for :func:`~qguide.data.formats.open_dataset`.

    Returns
    -------
    CheckReport
        ``problems`` (each naming its file; the report is not ``ok`` if there are any),
        ``warnings``, counts, valid fractions and the depth distribution in metres.

    Raises
    ------
    ConfigError
        Unknown format or option, or a bad ``max_frames``, ``max_depth`` or
        ``depth_threshold`` (a user error, not a data problem).
    """
    root = Path(root)
    get_format(fmt)
    _check_limits(max_frames, max_depth, depth_threshold)
    report = CheckReport(str(root), fmt, depth_threshold=float(depth_threshold))
    datasets = _open_for_check(root, fmt, report, options)
    tally = _Tally()
    for split, ds in datasets.items():
        n = len(ds)
        report.counts[split] = n
        report.semi_dense |= bool(getattr(ds, "semi_dense", False))
        idx = list(range(n))
        if max_frames is not None and n > max_frames:
            idx = sorted(set(np.linspace(0, n - 1, int(max_frames)).round().astype(int).tolist()))
            report.notes.append(f"{split}: read {len(idx)} of {n} frames (max_frames={max_frames})")
        if getattr(ds, "files", None) is not None:
            shapes = _check_file_frames(ds, idx, split, report, tally, max_depth)
        else:  # array-backed (NYU HDF5): check the decoded frames
            shapes = _check_array_frames(ds, idx, split, root, report, tally, max_depth)
        _check_sizes(split, shapes, report.problems)
    if len(tally.scales) == 1:
        report.depth_scale = tally.scales.pop()
    if tally.dmins:
        report.depth_min, report.depth_max = float(min(tally.dmins)), float(max(tally.dmaxs))
    tally.dist.finish(report)
    if report.float_depth and report.depth_scale not in (None, 1.0):
        report.notes.append(f"float depth files are read as metres (the depth scale {report.depth_scale:g} "
                            "applies to integer codes only)")
    if not datasets and not report.problems:
        report.problems.append(f"{root}: no frames found")
    return report


@dataclass
class _Tally:
    """What :func:`check_dataset` gathers across splits: depth scales, depth ranges, the distribution."""

    scales: set = field(default_factory=set)
    dmins: list = field(default_factory=list)
    dmaxs: list = field(default_factory=list)
    dist: _Distribution = field(default_factory=_Distribution)


def _check_limits(max_frames, max_depth, depth_threshold) -> None:
    """ConfigError (or ConfigTypeError) for a bad ``max_frames``, ``max_depth`` or ``depth_threshold``."""
    for what, v in (("max_depth", max_depth), ("depth_threshold", depth_threshold)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise ConfigTypeError(f"{what} must be a number of metres, got {v!r}")
        if not v > 0:
            raise ConfigError(f"{what} must be > 0 metres, got {v!r}")
    if max_frames is not None and (isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer))
                                   or max_frames < 1):
        raise ConfigError(f"max_frames must be an integer >= 1, got {max_frames!r}")


def _open_for_check(root: Path, fmt: str, report: CheckReport, options: dict) -> dict[str, Sequence]:
    """Every split of the dataset, not stopping at unpaired files (they go to ``report.problems``)."""
    datasets: dict[str, Sequence] = {}
    if fmt == "reference":
        from qguide.data.encoding import resolve_encoding

        enc = resolve_encoding(root, options.pop("depth_scale", None), options.pop("invalid_values", None),
                               "--depth-scale", DEFAULT_DEPTH_SCALE)  # the dataset's own record first
        scale, invalid = enc.depth_scale, enc.invalid_values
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
    return datasets


def _check_file_frames(ds, idx, split: str, report: CheckReport, tally: _Tally, max_depth: float) -> dict:
    """Check the frames ``idx`` of a file-backed split; returns ``{(h, w): [depth files]}``."""
    shapes: dict[tuple[int, int], list[str]] = {}
    files = ds.files
    scale = float(ds.depth_scale)
    tally.scales.add(scale)
    reader = getattr(ds, "depth_reader", None)
    channel = None
    if isinstance(reader, functools.partial):
        channel = int(reader.keywords.get("channel", 0))
    dt = report.depth_threshold
    for i in idx:
        res = _check_pair(files[i], scale, tuple(ds.invalid_values), channel, max_depth, report.problems, dt)
        report.frames_checked += 1
        if res is None:
            continue
        shapes.setdefault(res.shape, []).append(str(files[i].depth))
        report.float_depth |= res.is_float
        report.valid_fractions[f"{split}/{files[i].name}"] = res.frac
        if np.isfinite(res.dmin):
            tally.dmins.append(res.dmin)
            tally.dmaxs.append(res.dmax)
            tally.dist.add(res, scale)
    return shapes


def _check_array_frames(ds, idx, split: str, root: Path, report: CheckReport, tally: _Tally,
                        max_depth: float) -> dict:
    """Check the decoded frames ``idx`` of an array-backed split (NYU HDF5); returns ``{(h, w): [where]}``."""
    shapes: dict[tuple[int, int], list[str]] = {}
    names = ds.names
    for i in idx:
        report.frames_checked += 1
        try:
            fr = ds[i]
        except DataError as exc:
            report.problems.append(str(exc))
            continue
        where = f"{getattr(ds, 'path', root)} [{names[i]}]"
        shapes.setdefault(fr.shape, []).append(where)
        v = fr.valid_mask()
        frac = float(v.mean())
        report.valid_fractions[f"{split}/{names[i]}"] = frac
        if not v.any():
            report.problems.append(f"{where}: no valid depth")
            continue
        metres = fr.depth[v]
        dmin, dmax = float(metres.min()), float(metres.max())
        if dmax > max_depth:
            report.problems.append(f"{where}: depth up to {dmax:.1f} m: beyond {max_depth:g} m")
        tally.dmins.append(dmin)
        tally.dmaxs.append(dmax)
        n_beyond, sample = _metres_summary(metres, report.depth_threshold)
        tally.dist.add(_FrameResult(frac, dmin, dmax, fr.shape, True, int(v.sum()), n_beyond, sample), None)
    return shapes


def format_report(report: CheckReport) -> str:
    """A human-readable summary: counts, valid fractions, the depth distribution, warnings, problems last."""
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
    if report.depth_percentiles:
        p = report.depth_percentiles
        lines.append(
            "  depth distribution [m]: " + ", ".join(f"{k} {v:.3f}" for k, v in p.items())
            + f", max {report.depth_max:.3f}; beyond DT {report.depth_threshold:g} m: "
            f"{100 * (report.beyond_dt_fraction or 0.0):.1f} %"
        )
    for note in report.notes:
        lines.append(f"  note: {note}")
    for w in report.warnings:
        lines.append(f"  warning: {w}")
    if report.problems:
        lines.append(f"  {len(report.problems)} problem(s):")
        lines.extend(f"    {p}" for p in report.problems)
    else:
        lines.append("  OK: no problems found" if report.ok else "  no frames")
    return "\n".join(lines)
