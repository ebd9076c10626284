"""Your own folder of images: RGB and depth files found by two globs, paired by name.

The format ``folder`` (:class:`FolderFormat`) reads any layout in which
every RGB image has a depth file whose path differs only in fixed text: two glob patterns,
relative to the dataset folder, find the files, and a frame's **name** is the text the
wildcards matched, joined by ``_``::

    rgb   = "rgb/*.png"       rgb/000123.png      -> name 000123
    depth = "depth/*.png"     depth/000123.png    -> name 000123

    rgb   = "*/image/*_sync_image_*.png"    # two wildcards: drive and frame
    depth = "*/groundtruth_depth/*_sync_groundtruth_depth_*.png"

``*`` and ``?`` match within one path component, ``**`` any number of folders (its match,
with ``/`` turned into ``_``, is part of the name); ``[...]`` is a character class. When a
pattern's last component ends with a wildcard (``rgb/*``), the file suffix is not part of the
name, so ``rgb/x.jpg`` pairs with ``depth/x.png``. Only image files (``.png .jpg .jpeg .tif
.tiff .bmp``; depth also ``.npy``) count, hidden files never.

Depth is decoded by :func:`qguide.data.io.read_depth`: integer codes (16-bit PNG/TIFF) are
divided by the declared ``depth_scale`` (stored value per metre; 1000 for millimetres, the
default), codes in ``invalid_values`` mean "no return"; float files (32-bit TIFF, ``.npy``)
hold metres.

Splits: frames are ordered by name in natural order (``f2`` before ``f10``), then split
consecutively by ``fractions`` (default 0.75 / 0.125 / 0.125: consecutive video frames are near
duplicates, so a split in time keeps them apart), or by explicit inclusive ``ranges``, either of
positions in that order (``range_by="index"``, 0-based) or of names (``range_by="name"``, compared
as strings like :func:`qguide.data.datasets.split_by_ranges`). Frames outside every range are
left out; ranges may not overlap.

:func:`qguide.data.datasets.load_paired_glob` pairs by the same rule from Python, but takes
absolute patterns, looks at the file name only and joins several wildcard matches without a
separator; this module is what ``qguide convert --from folder`` and a ``data.sources`` item ``{format = "folder", ...}``
use.
"""

from __future__ import annotations

import math
import re
from pathlib import Path, PurePosixPath
from typing import Any, Sequence

from qguide.data.datasets import _DEPTH_EXT, _IMAGE_EXT, SPLITS, FrameDataset, FrameFiles, split_by_ranges
from qguide.data.formats.dataset_format import Format, Intrinsics, _make, _pair, register_format, split_assignments
from qguide.core.errors import ConfigError, DataError

__all__ = ["FolderFormat", "glob_regex", "load_folder", "match_files", "natural_key", "parse_range", "split_frames"]

DEFAULT_FRACTIONS = (0.75, 0.125, 0.125)


def natural_key(name: str) -> tuple:
    """Sort key that orders digit runs by value: ``f2`` before ``f10``."""
    return tuple((0, int(t), t) if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", name) if t)


def glob_regex(pattern: str) -> re.Pattern:
    """A regex matching relative POSIX paths as :meth:`pathlib.Path.glob` does, one group per wildcard.

    ``**`` (a whole component) captures zero or more folders, ``*`` a run within a component,
    ``?`` one character; ``[...]`` is a (non-capturing) character class.
    """
    parts = PurePosixPath(pattern).parts
    rx = ""
    for k, part in enumerate(parts):
        last = k == len(parts) - 1
        if part == "**":
            rx += "((?:[^/]+/)*)" if not last else "(.*)"
            continue
        i = 0
        while i < len(part):
            c = part[i]
            if c == "*":
                rx += "([^/]*)"
            elif c == "?":
                rx += "([^/])"
            elif c == "[":
                j = part.find("]", i + 2)
                if j < 0:
                    rx += re.escape(c)
                else:
                    body = part[i + 1 : j]
                    if body.startswith("!"):
                        body = "^" + body[1:]
                    rx += "[" + body.replace("\\", "\\\\") + "]"
                    i = j
            else:
                rx += re.escape(c)
            i += 1
        if not last:
            rx += "/"
    return re.compile("^" + rx + "$")


def _check_pattern(pattern: Any, what: str) -> str:
    if not isinstance(pattern, str) or not pattern.strip():
        raise ConfigError(f"option {what}: expected a glob pattern relative to the dataset folder, got {pattern!r}")
    pattern = pattern.strip().replace("\\", "/")
    p = PurePosixPath(pattern)
    if p.is_absolute() or re.match(r"^[A-Za-z]:", pattern):
        raise ConfigError(f"option {what}: {pattern!r} is absolute; give it relative to the dataset folder")
    if ".." in p.parts:
        raise ConfigError(f"option {what}: {pattern!r} leaves the dataset folder ('..'); give a pattern inside it")
    return pattern


def match_files(root: Path, pattern: str, suffixes: Sequence[str], what: str = "rgb") -> dict[str, Path]:
    """``{name: path}`` of the files under ``root`` matching ``pattern`` (see the module docstring)."""
    pattern = _check_pattern(pattern, what)
    rx = glob_regex(pattern)
    strip_suffix = bool(re.search(r"(\*|\?|\])$", PurePosixPath(pattern).name))
    out: dict[str, Path] = {}
    for p in sorted(root.glob(pattern)):
        rel = p.relative_to(root).as_posix()
        hidden = any(c.startswith(".") for c in PurePosixPath(rel).parts)
        if hidden or not p.is_file() or p.suffix.lower() not in suffixes:
            continue
        m = rx.match(rel)
        if m is None:  # pragma: no cover - glob and regex agree on every supported pattern
            continue
        groups = list(m.groups())
        if strip_suffix and groups and p.suffix and groups[-1].endswith(p.suffix):
            groups[-1] = groups[-1][: -len(p.suffix)]
        name = "_".join(g.strip("/").replace("/", "_") for g in groups if g.strip("/")) if groups else p.stem
        name = name or p.stem
        if name in out:
            raise DataError(f"{p}: gives the frame name {name!r} like {out[name]} (option {what}: make the wildcards "
                            "cover the part of the path that differs)")
        out[name] = p
    return out


def parse_range(value: Any, what: str) -> tuple[str, str]:
    """``"A-B"``, ``"A:B"`` or ``(A, B)`` -> ``(A, B)`` as strings (inclusive bounds)."""
    if isinstance(value, str):
        text = value.strip()
        if ":" in text:
            lo, hi = text.split(":", 1)
        elif text.count("-") == 1:
            lo, hi = text.split("-")
        else:
            raise ConfigError(f"option {what}: expected FIRST-LAST (or FIRST:LAST when names hold '-'), got {value!r}")
    else:
        try:
            lo, hi = value
        except (TypeError, ValueError):
            raise ConfigError(f"option {what}: expected (first, last), got {value!r}") from None
    lo, hi = str(lo).strip(), str(hi).strip()
    if not lo or not hi:
        raise ConfigError(f"option {what}: empty bound in {value!r}")
    return lo, hi


def _ranges(value: Any) -> dict[str, tuple[str, str]]:
    parsed = split_assignments(value, "ranges", "train=A-B;validation=C-D;test=E-F", "(first, last)")
    if not parsed:
        raise ConfigError(f"option ranges: expected a mapping split -> (first, last), got {value!r}")
    return {s: parse_range(v, f"ranges ({s})") for s, v in parsed.items()}


def _fractions(value: Any) -> tuple[float, float, float]:
    try:
        vals = [float(v) for v in (value.split(",") if isinstance(value, str) else value)]
    except (TypeError, ValueError):
        vals = []
    if (len(vals) != 3 or any(not math.isfinite(v) or v < 0 for v in vals)
            or not math.isclose(sum(vals), 1.0, abs_tol=1e-6)):
        raise ConfigError(f"option fractions: expected three non-negative fractions summing to 1, got {value!r}")
    return vals[0], vals[1], vals[2]


def split_frames(
    files: Sequence[FrameFiles],
    fractions: Any = None,
    ranges: Any = None,
    range_by: str = "index",
) -> dict[str, list[FrameFiles]]:
    """Split frames (already in natural name order) by ``fractions`` or inclusive ``ranges``.

    Parameters
    ----------
    files : sequence of FrameFiles
        The frames in order.
    fractions : three floats or "a,b,c", optional
        Consecutive split; default 0.75 / 0.125 / 0.125. Not together with ``ranges``.
    ranges : mapping or str, optional
        ``{"train": (first, last), ...}`` or ``"train=0-99;validation=100-119;test=120-139"``.
    range_by : {"index", "name"}
        Bounds are 0-based positions in ``files`` or frame names (string comparison).

    Returns
    -------
    dict
        Split -> frames (every split present, possibly empty).

    Raises
    ------
    ConfigError
        Both ``fractions`` and ``ranges``, a malformed or out-of-bounds range, overlapping ranges.
    """
    files = list(files)
    if ranges is None:
        fr = DEFAULT_FRACTIONS if fractions is None else _fractions(fractions)
        n = len(files)
        n_train = int(round(n * fr[0]))
        n_val = min(int(round(n * fr[1])), n - n_train)
        return {"train": files[:n_train], "validation": files[n_train : n_train + n_val],
                "test": files[n_train + n_val :]}
    if fractions is not None:
        raise ConfigError("options fractions and ranges: give one way to split, not both")
    rng = _ranges(ranges)
    if range_by not in ("index", "name"):
        raise ConfigError(f"option range_by: expected 'index' or 'name', got {range_by!r}")
    out: dict[str, list[FrameFiles]] = {s: [] for s in SPLITS}
    if range_by == "name":
        ds = FrameDataset(files, description="folder")
        try:
            parts = split_by_ranges(ds, rng)
        except DataError as exc:  # a range that holds no frame: say which option
            raise ConfigError(f"option ranges: {str(exc).split(': ', 1)[-1]}") from None
        for s, part in parts.items():
            out[s] = list(part.files)
    else:
        for s, (lo, hi) in rng.items():
            try:
                a, b = int(lo), int(hi)
            except ValueError:
                raise ConfigError(f"option ranges ({s}): {lo}-{hi} are not frame indices (use range_by=name "
                                  "to give names)") from None
            if not 0 <= a <= b < len(files):
                raise ConfigError(f"option ranges ({s}): {a}-{b} is outside the frame indices 0-{len(files) - 1}")
            out[s] = files[a : b + 1]
    seen: dict[str, str] = {}
    for s, part in out.items():
        for f in part:
            if f.name in seen:
                raise ConfigError(f"option ranges: frame {f.name} is in both {seen[f.name]} and {s}; ranges may not "
                                  "overlap")
            seen[f.name] = s
    return out


def _as_bool(value: Any, what: str) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    raise ConfigError(f"option {what}: expected true or false, got {value!r}")


def _intrinsics(value: Any):
    if value is None:
        return None
    try:
        vals = [float(v) for v in (value.split(",") if isinstance(value, str) else value)]
    except (TypeError, ValueError):
        vals = []
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals) or vals[0] <= 0 or vals[1] <= 0:
        raise ConfigError(f"option intrinsics: expected fx,fy,cx,cy in pixels, got {value!r}")
    return Intrinsics(*vals)


def load_folder(
    root: Path,
    rgb: str,
    depth: str,
    depth_scale: float,
    invalid_values: Any = (0,),
    fractions: Any = None,
    ranges: Any = None,
    range_by: str = "index",
    semi_dense: Any = False,
    intrinsics: Any = None,
) -> tuple[dict, list[str]]:
    """Open a folder of RGB and depth files: ``({split: NativeDataset}, problems)``.

    See the module docstring for the pairing and split rules; ``problems`` lists unpaired files
    (one line each, naming the file). Raises :class:`~qguide.core.errors.DataError` when ``root`` is
    not a folder or a pattern matches nothing, :class:`~qguide.core.errors.ConfigError` for bad options.
    """
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: folder not found")
    try:
        invalid = tuple(int(v) for v in (str(invalid_values).split(",") if isinstance(invalid_values, (str, int))
                                         else invalid_values))
    except (TypeError, ValueError):
        raise ConfigError(f"option invalid_values: expected integer codes such as 0,65535, "
                          f"got {invalid_values!r}") from None
    rgbs = match_files(root, rgb, _IMAGE_EXT, "rgb")
    deps = match_files(root, depth, _DEPTH_EXT, "depth")
    if not rgbs:
        raise DataError(f"{root}: no RGB image matches {rgb!r} (option rgb / --rgb, relative to this folder)")
    if not deps:
        raise DataError(f"{root}: no depth file matches {depth!r} (option depth / --depth, relative to this folder)")
    problems: list[str] = []
    keys = _pair(rgbs, deps, problems)
    if not keys:
        some_r, some_d = next(iter(rgbs)), next(iter(deps))
        raise DataError(f"{root}: no RGB file pairs with a depth file: names from {rgb!r} (e.g. {some_r!r}) and from "
                        f"{depth!r} (e.g. {some_d!r}) never agree")
    files = [FrameFiles(k, rgbs[k], deps[k]) for k in sorted(keys, key=natural_key)]
    parts = split_frames(files, fractions, ranges, range_by)
    intr = _intrinsics(intrinsics)
    semi = _as_bool(semi_dense, "semi_dense")
    out = {s: _make(f, depth_scale, invalid, intr, f"{root} [folder {s}]", semi_dense=semi)
           for s, f in parts.items() if f}
    return out, problems


@register_format
class FolderFormat(Format):
    """Your own folder: RGB and depth files found by two globs and paired by name.

    ``rgb`` and ``depth`` are glob patterns relative to ``ROOT`` (default ``rgb/*`` and
    ``depth/*``); a frame's name is the text the wildcards matched (joined by ``_``), and an RGB
    file pairs with the depth file of the same name (see :mod:`qguide.data.formats.folder`). Depth:
    integer codes / ``depth_scale`` (default 1000: millimetres), codes in ``invalid_values``
    (default ``0``; e.g. ``0,65535``) mean no return; float files (32-bit TIFF, ``.npy``) are
    metres. Splits: frames in natural name order, consecutively by ``fractions`` (default
    0.75 / 0.125 / 0.125) or by inclusive ``ranges`` (``"train=0-99;validation=100-119;test=120-139"``)
    of indices (``range_by="index"``, default) or names (``range_by="name"``). Other options:
    ``semi_dense`` (default false; true for LiDAR-like GT such as KITTI's), ``intrinsics``
    (``"fx,fy,cx,cy"`` in pixels, default none).
    """

    name = "folder"
    summary = "RGB and depth files matched by two globs (default rgb/* and depth/*) and paired by name"
    default_depth_scale = 1000.0
    split_presets = ("fractions",)

    def load(self, root, depth_scale=None, split_preset=None, strict=True, rgb="rgb/*", depth="depth/*",
             invalid_values=(0,), fractions=None, ranges=None, range_by="index", semi_dense=False, intrinsics=None):
        self._preset(split_preset)
        return load_folder(root, rgb, depth, self._scale(depth_scale), invalid_values, fractions, ranges,
                           range_by, semi_dense, intrinsics)
