"""The dataset-format registry and what every format's loader shares.

A format is a subclass of :class:`Format` in its own module of :mod:`qguide.data.formats`,
registered by the class decorator :func:`register_format`; :func:`open_dataset` opens a
dataset by the format's name. The shared pieces: :class:`Intrinsics`, :class:`NativeDataset`
(a lazy :class:`~qguide.data.datasets.FrameDataset` with intrinsics and an optional depth
reader), option parsers (lists, split maps, fractions; the depth scale is checked by
:func:`qguide.data.encoding.check_scale`), file pairing with one problem line per unpaired
file, and the consecutive split by fractions.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import numpy as np

from qguide.data.datasets import SPLITS, FrameDataset
from qguide.data.encoding import check_scale
from qguide.data.frame import Frame
from qguide.data.io import DEFAULT_DEPTH_SCALE, read_rgb
from qguide.core.errors import ConfigError, DataError

__all__ = [
    "FORMATS",
    "Format",
    "Intrinsics",
    "NativeDataset",
    "get_format",
    "open_dataset",
    "register_format",
    "split_assignments",
    "split_by_fractions",
]


class Intrinsics(NamedTuple):
    """Pinhole intrinsics in pixels of the frames as loaded."""

    fx: float
    fy: float
    cx: float
    cy: float

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self._asdict().items()}


# --------------------------------------------------------------------------------------------
# Datasets
# --------------------------------------------------------------------------------------------


@dataclass
class NativeDataset(FrameDataset):
    """A :class:`FrameDataset` that also carries intrinsics, semi-density and a depth reader.

    ``depth_reader`` (optional) is ``f(path) -> float32 metres`` used instead of
    :func:`~qguide.data.io.read_depth` for encodings Pillow cannot read (SYNTHIA's 16-bit
    multi-channel PNGs).
    """

    intrinsics: Intrinsics | None = None
    semi_dense: bool = False
    depth_reader: Callable[[Path], np.ndarray] | None = None

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return replace(self, files=self.files[index])
        if self.depth_reader is None:
            return super().__getitem__(index)
        f = self.files[index]
        rgb = read_rgb(f.rgb)
        depth = self.depth_reader(f.depth)
        if rgb.shape[:2] != depth.shape:
            raise DataError(
                f"{f.depth}: depth is {depth.shape[1]}x{depth.shape[0]} but its RGB {f.rgb.name} is "
                f"{rgb.shape[1]}x{rgb.shape[0]}"
            )
        return Frame(rgb=rgb, depth=depth, name=f.name)

# --------------------------------------------------------------------------------------------
# Helpers shared by the loaders
# --------------------------------------------------------------------------------------------


def _as_list(value: Any, what: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [v.strip() for v in value.split(",") if v.strip()]
    try:
        return [str(v) for v in value]
    except TypeError:
        raise ConfigError(f"option {what}: expected a list or a comma-separated string, got {value!r}") from None


def split_assignments(value: Any, what: str, example: str, holds: str) -> Mapping[str, Any]:
    """``{split: value}`` from a mapping or a ``"train=...;validation=...;test=..."`` string.

    The string form gives each split's text unparsed; ConfigError names option ``what`` (with
    ``example`` for a malformed string, ``holds`` for what a split maps to) and any unknown split.
    """
    if isinstance(value, str):
        out: dict[str, Any] = {}
        for part in value.split(";"):
            if not part.strip():
                continue
            if "=" not in part:
                raise ConfigError(f"option {what}: expected {example!r}, got {value!r}")
            k, v = part.split("=", 1)
            out[k.strip()] = v
        value = out
    if not isinstance(value, Mapping):
        raise ConfigError(f"option {what}: expected a mapping split -> {holds}, got {value!r}")
    bad = sorted(set(value) - set(SPLITS))
    if bad:
        raise ConfigError(f"option {what}: unknown split(s) {', '.join(bad)}; expected {', '.join(SPLITS)}")
    return value


def _split_map(value: Any, what: str) -> dict[str, list[str]]:
    """``{"train": [...], ...}`` or ``"train=a,b;validation=c;test=d"``."""
    value = split_assignments(value, what, "train=A,B;validation=C;test=D", "list")
    return {k: _as_list(v, what) for k, v in value.items()}


def _fractions(value: Any, what: str = "fractions") -> tuple[float, float, float]:
    vals = [float(v) for v in (_as_list(value, what) if isinstance(value, str) else value)]
    if len(vals) != 3 or any(v < 0 for v in vals) or not math.isclose(sum(vals), 1.0, abs_tol=1e-6):
        raise ConfigError(f"option {what}: expected three non-negative fractions summing to 1, got {value!r}")
    return vals[0], vals[1], vals[2]


def split_by_fractions(items: Sequence[Any], fractions: tuple[float, float, float]) -> dict[str, list[Any]]:
    """Consecutive split of ordered ``items``: first ``round(n*f_train)``, next ``round(n*f_val)``."""
    n = len(items)
    n_train = int(round(n * fractions[0]))
    n_val = int(round(n * fractions[1]))
    n_val = min(n_val, n - n_train)
    return {
        "train": list(items[:n_train]),
        "validation": list(items[n_train : n_train + n_val]),
        "test": list(items[n_train + n_val :]),
    }


def _require_dir(path: Path, what: str) -> None:
    if not path.is_dir():
        raise DataError(f"{path}: {what} folder not found")


def _pair(
    rgbs: dict[str, Path],
    depths: dict[str, Path],
    problems: list[str],
    rgb_hint: Callable[[str], Path] | None = None,
    depth_hint: Callable[[str], Path] | None = None,
) -> list[str]:
    """Keys present on both sides, sorted; unpaired files become problems naming the file."""
    for k in sorted(set(rgbs) - set(depths)):
        hint = f" (expected {depth_hint(k)})" if depth_hint else ""
        problems.append(f"{rgbs[k]}: RGB without a depth file{hint}")
    for k in sorted(set(depths) - set(rgbs)):
        hint = f" (expected {rgb_hint(k)})" if rgb_hint else ""
        problems.append(f"{depths[k]}: depth without an RGB file{hint}")
    return sorted(set(rgbs) & set(depths))


def _list_files(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    if not folder.is_dir():
        return []
    return sorted(
        p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes and not p.name.startswith(".")
    )


def _make(files, scale, invalid, intrinsics, description, semi_dense=False, depth_reader=None) -> NativeDataset:
    return NativeDataset(
        list(files),
        float(scale),
        tuple(int(v) for v in invalid),
        description,
        intrinsics=intrinsics,
        semi_dense=semi_dense,
        depth_reader=depth_reader,
    )


def _read_matrix_intrinsics(path: Path) -> Intrinsics | None:
    """A 3x3 camera matrix in a text file (7-Scenes ``camera-intrinsics.txt``)."""
    try:
        vals = [float(v) for v in path.read_text().split()]
    except (OSError, ValueError):
        raise DataError(f"{path}: expected a 3x3 camera matrix of numbers") from None
    if len(vals) < 9:
        raise DataError(f"{path}: expected a 3x3 camera matrix (9 numbers), found {len(vals)}")
    return Intrinsics(vals[0], vals[4], vals[2], vals[5])


# --------------------------------------------------------------------------------------------
# Formats
# --------------------------------------------------------------------------------------------


class Format:
    """A dataset format: ``load(root, **options) -> ({split: dataset}, problems)``."""

    name: str = ""
    summary: str = ""
    #: True where ground truth is semi-dense (KITTI): patterns may only sample pixels that have
    #: GT, and metrics use GT pixels only.
    SEMI_DENSE: bool = False
    default_depth_scale: float = DEFAULT_DEPTH_SCALE
    split_presets: tuple[str, ...] = ("default",)

    def load(self, root: Path, **options) -> tuple[dict[str, Sequence[Frame]], list[str]]:
        raise NotImplementedError

    def option_names(self) -> list[str]:
        sig = inspect.signature(self.load)
        return [p for p in sig.parameters if p not in ("root", "self")]

    def __call__(self, root, split: str | None = None, **options) -> dict[str, Sequence[Frame]]:
        return open_dataset(self.name, root, split, **options)

    def _scale(self, depth_scale) -> float:
        return self.default_depth_scale if depth_scale is None else check_scale(depth_scale, "option depth_scale")

    def _preset(self, split_preset) -> str:
        preset = self.split_presets[0] if split_preset in (None, "", "default") else str(split_preset)
        if preset not in self.split_presets:
            raise ConfigError(
                f"format {self.name}: unknown split preset {preset!r}; known: {', '.join(self.split_presets)}"
            )
        return preset


#: the registered formats by name, in registration order (the built-in ones first, see
#: :mod:`qguide.data.formats`); filled by :func:`register_format`
FORMATS: dict[str, Format] = {}


def register_format(cls: type[Format]) -> type[Format]:
    """Class decorator: register one instance of the :class:`Format` subclass ``cls`` under ``cls.name``.

    A new dataset format is one module in :mod:`qguide.data.formats` (found and imported when
    the package is) or anywhere else that is imported before use; its name then works in
    :func:`open_dataset`, ``qguide data convert --from NAME``, ``qguide data check`` and
    an item of ``data.sources``.

    Raises
    ------
    ConfigError
        ``cls`` is not a :class:`Format` subclass, has no ``name``, or another class already
        holds the name.
    """
    if not (isinstance(cls, type) and issubclass(cls, Format)):
        raise ConfigError(f"register_format: {cls!r} is not a subclass of qguide.data.formats.Format")
    name = getattr(cls, "name", "")
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"register_format: {cls.__qualname__} has no format name (set the class attribute name)")
    held = FORMATS.get(name)
    if held is not None and (type(held).__module__, type(held).__qualname__) != (cls.__module__, cls.__qualname__):
        raise ConfigError(f"register_format: format {name!r} is already registered by "
                          f"{type(held).__module__}.{type(held).__qualname__}")
    FORMATS[name] = cls()
    return cls


def get_format(fmt: str) -> Format:
    """The :class:`Format` named ``fmt`` (ConfigError listing the known names otherwise)."""
    try:
        return FORMATS[fmt]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown dataset format {fmt!r}; known formats: {', '.join(FORMATS)}") from None


def _load(fmt: str, root, **options) -> tuple[dict[str, Sequence[Frame]], list[str]]:
    """Open all splits without raising for unpaired files: ``(splits, problems)``."""
    f = get_format(fmt)
    known = f.option_names()
    bad = sorted(set(options) - set(known))
    if bad:
        raise ConfigError(f"format {fmt}: unknown option(s) {', '.join(bad)}; accepted: {', '.join(known)}")
    root = Path(root)
    if not root.exists():
        from qguide.data.fetch import fetch_hint

        hint = fetch_hint(fmt, root)
        raise DataError(f"{root}: not found" + (f"; {hint}" if hint else ""))
    options = {k: v for k, v in options.items() if v is not None}
    from qguide.data.encoding import fetched_options

    options = fetched_options(fmt, root, options)  # the encoding qguide data fetch recorded
    if isinstance(options.get("strict"), str):
        options["strict"] = options["strict"].strip().lower() in ("1", "true", "yes", "on")
    return f.load(root, **options)


def open_dataset(fmt: str, root, split: str | None = None, **options) -> dict[str, Sequence[Frame]]:
    """Open a dataset in its native layout: ``{split name: lazy Sequence[Frame]}``.

    Parameters
    ----------
    fmt : str
        A key of :data:`FORMATS`.
    root : path-like
        The dataset folder (or file, for ``nyuv2``).
    split : str, optional
        ``train``, ``validation`` or ``test``: return only that split. ``None``: every split
        that holds frames.
    **options
        Format options (see each format's docstring); ``None`` values mean "default".

    Raises
    ------
    ConfigError
        Unknown format (the message lists the known ones), option or split.
    DataError
        Missing folders or files, unpaired frames (with ``strict=True``, the default), no frames.
    """
    if split is not None and split not in SPLITS:
        raise ConfigError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    strict = options.get("strict", True)
    if isinstance(strict, str):
        strict = strict.strip().lower() in ("1", "true", "yes", "on")
    out, problems = _load(fmt, root, **options)
    if strict and problems:
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        raise DataError(problems[0] + more)
    if not out:
        raise DataError(f"{root}: no frames found for format {fmt} ({get_format(fmt).summary})")
    if split is not None:
        if split not in out:
            raise DataError(f"{root}: format {fmt} has no frames in split {split!r} (found: {', '.join(out)})")
        return {split: out[split]}
    return out
