"""Native-layout loaders for the RGB-D datasets the field uses, behind one registry.

``open_dataset(fmt, root, split=None, **options)`` returns ``{split name: dataset}`` for the
splits ``train`` / ``validation`` / ``test`` (only the ones that hold frames; a single one when
``split`` is given). Every dataset is a lazy ``Sequence[Frame]`` (frames are read when indexed)
with ``names``, ``intrinsics`` (an :class:`Intrinsics` ``(fx, fy, cx, cy)`` in pixels, or
``None``), ``semi_dense`` and ``description``.

Formats (``FORMATS``; see ``docs/datasets.md`` for layouts and download pointers):

=========  ==========================================================  ===============================
name       native layout                                               depth encoding (default scale)
=========  ==========================================================  ===============================
reference  ``ROOT/{train,validation,test}/{RGB,GT}/<name>.png``        uint16, metres x 256
synthia    ``SYNTHIA-SEQS-XX-SUMMER/{RGB,Depth}/Stereo_Left/...``      16-bit, cm, first channel
kitti      ``data_depth_annotated/{train,val}/<drive>/...``            uint16, metres x 256, 0 = no GT
vkitti2    ``SceneXX/<variation>/frames/{rgb,depth}/Camera_N/``        uint16, cm, 65535 = sky
nyuv2      ``nyu_depth_v2_labeled.mat`` (HDF5)                         float metres
tum        ``rgb.txt`` + ``depth.txt`` (timestamps)                    uint16, metres x 5000
7scenes    ``frame-NNNNNN.color.jpg`` + ``frame-NNNNNN.depth.png``     uint16, mm, 0/65535 = none
folder     two globs (default ``rgb/*``, ``depth/*``), paired by name  uint16 / depth_scale (1000: mm)
=========  ==========================================================  ===============================

Options common to every format: ``depth_scale`` (stored value per metre; overrides the format's
convention), ``split_preset`` (format-specific, see each loader) and ``strict`` (default True:
a missing partner file raises :class:`~qguide.errors.DataError`; False skips the frame and
records the problem, which ``qguide data check`` uses to list every problem at once).
"""

from __future__ import annotations

import bisect
import functools
import inspect
import math
import os
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, NamedTuple, Sequence

import numpy as np

from qguide.data.datasets import SPLITS, FrameDataset, FrameFiles, load_reference_split
from qguide.data.frame import Frame
from qguide.data.io import DEFAULT_DEPTH_SCALE, read_depth, read_png_array, read_rgb
from qguide.errors import ConfigError, DataError

__all__ = [
    "FORMATS",
    "Format",
    "H5Dataset",
    "Intrinsics",
    "NativeDataset",
    "open_dataset",
    "read_png_array",
    "read_synthia_depth",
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


class H5Dataset(Sequence[Frame]):
    """Frames held in one HDF5 file (NYU Depth v2 labeled ``.mat``), read lazily with h5py.

    Parameters
    ----------
    path : path-like
        The ``.mat`` (MATLAB v7.3 = HDF5) file with datasets ``images`` (N, 3, W, H) uint8 and
        ``depths`` (N, W, H) float metres (HDF5 sees MATLAB's column-major arrays transposed).
    indices : sequence of int
        0-based frame indices of this split.
    names : sequence of str
        One name per index.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        indices: Sequence[int],
        names: Sequence[str],
        intrinsics: Intrinsics | None = None,
        description: str = "",
    ) -> None:
        self.path = Path(path)
        self.indices = [int(i) for i in indices]
        self._names = list(names)
        self.intrinsics = intrinsics
        self.semi_dense = False
        self.description = description or str(self.path)
        self._file = None

    def __getstate__(self):  # the open h5py handle is not picklable: reopen on demand
        state = dict(self.__dict__)
        state["_file"] = None
        return state

    def _h5(self):
        if self._file is None:
            self._file = _open_h5(self.path)
        return self._file

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return H5Dataset(self.path, self.indices[index], self._names[index], self.intrinsics, self.description)
        i = self.indices[index]
        name = self._names[index]
        h5 = self._h5()
        try:
            rgb = np.asarray(h5["images"][i]).transpose(2, 1, 0)
            depth = np.asarray(h5["depths"][i], dtype=np.float64).T
        except Exception as exc:
            raise DataError(f"{self.path}: cannot read frame {i} ({exc})") from None
        if rgb.dtype != np.uint8:
            raise DataError(f"{self.path}: images are {rgb.dtype}, expected uint8")
        if np.any(np.isinf(depth)) or np.any(depth < 0):
            raise DataError(f"{self.path}: frame {i} depth holds negative or infinite values")
        depth = np.nan_to_num(depth, nan=0.0).astype(np.float32)
        return Frame(rgb=np.ascontiguousarray(rgb), depth=np.ascontiguousarray(depth), name=name)

    def __iter__(self) -> Iterator[Frame]:
        for k in range(len(self)):
            yield self[k]

    @property
    def names(self) -> list[str]:
        return list(self._names)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def _open_h5(path: Path):
    try:
        import h5py
    except ImportError:
        raise ConfigError(f"{path}: reading NYU Depth v2 .mat (HDF5) files needs h5py: pip install h5py") from None
    try:
        return h5py.File(path, "r")
    except Exception as exc:
        raise DataError(f"{path}: not a readable HDF5 / MATLAB v7.3 file ({exc})") from None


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
    raw = raw.astype(np.float64)
    invalid = np.zeros(raw.shape, dtype=bool)
    for code in invalid_values:
        invalid |= raw == code
    depth = (raw / float(scale)).astype(np.float32)
    depth[invalid] = 0.0
    return depth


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


def _as_float(value: Any, what: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"option {what}: expected a number, got {value!r}") from None
    if not math.isfinite(out) or out <= 0:
        raise ConfigError(f"option {what}: must be a positive number, got {value!r}")
    return out


def _split_map(value: Any, what: str) -> dict[str, list[str]]:
    """``{"train": [...], ...}`` or ``"train=a,b;validation=c;test=d"``."""
    if isinstance(value, str):
        out: dict[str, list[str]] = {}
        for part in value.split(";"):
            if not part.strip():
                continue
            if "=" not in part:
                raise ConfigError(f"option {what}: expected 'train=A,B;validation=C;test=D', got {value!r}")
            k, v = part.split("=", 1)
            out[k.strip()] = _as_list(v, what)
        value = out
    if not isinstance(value, dict):
        raise ConfigError(f"option {what}: expected a mapping split -> list, got {value!r}")
    bad = sorted(set(value) - set(SPLITS))
    if bad:
        raise ConfigError(f"option {what}: unknown split(s) {', '.join(bad)}; expected {', '.join(SPLITS)}")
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
        return self.default_depth_scale if depth_scale is None else _as_float(depth_scale, "depth_scale")

    def _preset(self, split_preset) -> str:
        preset = self.split_presets[0] if split_preset in (None, "", "default") else str(split_preset)
        if preset not in self.split_presets:
            raise ConfigError(
                f"format {self.name}: unknown split preset {preset!r}; known: {', '.join(self.split_presets)}"
            )
        return preset


class ReferenceFormat(Format):
    """The reference layout ``ROOT/{train,validation,test}/{RGB,GT}/<name>.png``.

    GT is uint16, value = metres x ``depth_scale`` (default 256), 0 = no ground truth. Intrinsics
    are read from ``ROOT/intrinsics.json`` (``{"fx":..,"fy":..,"cx":..,"cy":..}``, written by
    :func:`qguide.data.convert.convert_dataset`) when present.
    """

    name = "reference"
    summary = "ROOT/{train,validation,test}/{RGB,GT}/<name>.png, uint16 metres x 256"

    def load(self, root, depth_scale=None, split_preset=None, strict=True, invalid_values=None):
        from qguide.data.encoding import resolve_encoding

        self._preset(split_preset)
        enc = resolve_encoding(root, None if depth_scale is None else self._scale(depth_scale), invalid_values,
                               "depth_scale", self.default_depth_scale)  # ROOT/layout.json's record first
        scale, invalid_values = enc.depth_scale, enc.invalid_values
        intr = None
        ij = root / "intrinsics.json"
        if ij.is_file():
            from qguide._io import read_json

            d = read_json(ij)
            try:
                intr = Intrinsics(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]))
            except (KeyError, TypeError, ValueError):
                raise DataError(f"{ij}: expected keys fx, fy, cx, cy with numbers") from None
        present = [s for s in SPLITS if (root / s).is_dir()]
        if not present:
            raise DataError(f"{root}: no split folders ({', '.join(SPLITS)}) found (expected ROOT/SPLIT/RGB and ROOT/SPLIT/GT)")
        out: dict[str, Sequence[Frame]] = {}
        problems: list[str] = []
        for s in present:
            try:
                ds = load_reference_split(root, s, scale, tuple(invalid_values), allow_unpaired=not strict)
            except DataError as exc:
                if strict:
                    raise
                problems.append(str(exc))
                continue
            out[s] = _make(ds.files, scale, invalid_values, intr, ds.description)
        return out, problems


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


class KittiFormat(Format):
    """KITTI depth completion ground truth with RGB from KITTI raw (Uhrig et al. 3DV 2017).

    GT: ``ROOT/data_depth_annotated/{train,val}/<drive>/proj_depth/groundtruth/<camera>/<frame>.png``
    (``ROOT`` may also be the ``data_depth_annotated`` folder itself): uint16, metres x 256,
    0 = no ground truth. RGB: ``<raw_root>/<date>/<drive>/<camera>/data/<frame>.png`` with
    ``date = drive[:10]``; ``raw_root`` defaults to ``ROOT/raw`` if it exists, else ``ROOT``.

    **The GT is semi-dense** (``SEMI_DENSE = True``, and every dataset has ``semi_dense``): only
    about 15-20 % of pixels (accumulated LiDAR, none in the top rows) have ground truth, so
    sampling patterns may only sample pixels that have GT, and metrics are computed on GT
    pixels only.

    Options: ``cameras`` (``image_02`` default, ``image_03``, or both), ``raw_root``.
    Splits: KITTI ``train`` -> ``train``; KITTI ``val`` -> ``validation`` / ``test`` **by drive**:
    the val drives are sorted by name and alternate, even positions (0, 2, ...) to validation and
    odd positions to test; with a single val drive its frames are halved in time (first half
    validation). Intrinsics: ``P_rect_02`` / ``P_rect_03`` of ``<raw_root>/<date>/calib_cam_to_cam.txt``
    when every drive of the split shares them, else ``None``.
    """

    name = "kitti"
    summary = "data_depth_annotated/{train,val}/<drive>/proj_depth/groundtruth/image_02 + KITTI raw RGB"
    SEMI_DENSE = True
    default_depth_scale = 256.0
    split_presets = ("alternate",)

    def load(self, root, depth_scale=None, split_preset=None, strict=True, cameras=("image_02",), raw_root=None):
        self._preset(split_preset)
        scale = self._scale(depth_scale)
        cams = _as_list(cameras, "cameras")
        for c in cams:
            if c not in ("image_02", "image_03"):
                raise ConfigError(f"format kitti: camera {c!r} is not image_02 or image_03")
        ann = root / "data_depth_annotated" if (root / "data_depth_annotated").is_dir() else root
        if not (ann / "train").is_dir() and not (ann / "val").is_dir():
            raise DataError(f"{ann}: neither train/ nor val/ found (expected data_depth_annotated/{{train,val}}/<drive>)")
        raw = Path(raw_root) if raw_root else (root / "raw" if (root / "raw").is_dir() else root)
        _require_dir(raw, "KITTI raw (option raw_root)")
        problems: list[str] = []
        calib_cache: dict[tuple[str, str], Intrinsics | None] = {}

        def drive_files(kind: str, drive: Path) -> tuple[list[FrameFiles], set]:
            files: list[FrameFiles] = []
            intrs = set()
            date = drive.name[:10]
            for cam in cams:
                gdir = drive / "proj_depth" / "groundtruth" / cam
                rdir = raw / date / drive.name / cam / "data"
                gts = {p.stem: p for p in _list_files(gdir, (".png",))}
                if not gts:
                    problems.append(f"{gdir}: no ground-truth PNGs found")
                    continue
                rgbs = {k: rdir / f"{k}.png" for k in gts if (rdir / f"{k}.png").is_file()}
                if not rdir.is_dir():
                    problems.append(f"{rdir}: KITTI raw RGB folder not found for {len(gts)} GT frames of {drive.name}")
                    continue
                keys = _pair(rgbs, gts, problems, rgb_hint=lambda k: rdir / f"{k}.png")
                files += [FrameFiles(f"{drive.name}_{cam}_{k}", rgbs[k], gts[k]) for k in keys]
                key = (date, cam)
                if key not in calib_cache:
                    calib_cache[key] = _kitti_calib(raw / date / "calib_cam_to_cam.txt", cam)
                intrs.add(calib_cache[key])
            return files, intrs

        split_files: dict[str, list[FrameFiles]] = {s: [] for s in SPLITS}
        split_intr: dict[str, set] = {s: set() for s in SPLITS}
        train_drives = sorted(p for p in (ann / "train").iterdir() if p.is_dir()) if (ann / "train").is_dir() else []
        val_drives = sorted(p for p in (ann / "val").iterdir() if p.is_dir()) if (ann / "val").is_dir() else []
        for d in train_drives:
            f, i = drive_files("train", d)
            split_files["train"] += f
            split_intr["train"] |= i
        if len(val_drives) == 1:
            f, i = drive_files("val", val_drives[0])
            half = (len(f) + 1) // 2
            split_files["validation"] += f[:half]
            split_files["test"] += f[half:]
            split_intr["validation"] |= i
            split_intr["test"] |= i
        else:
            for n, d in enumerate(val_drives):
                s = "validation" if n % 2 == 0 else "test"
                f, i = drive_files("val", d)
                split_files[s] += f
                split_intr[s] |= i
        out = {}
        for s, files in split_files.items():
            if files:
                intr = next(iter(split_intr[s])) if len(split_intr[s]) == 1 else None
                out[s] = _make(files, scale, (0,), intr, f"{root} [kitti {s}]", semi_dense=True)
        return out, problems


def _kitti_calib(path: Path, cam: str) -> Intrinsics | None:
    if not path.is_file():
        return None
    key = "P_rect_" + cam[-2:] + ":"
    for line in path.read_text(errors="replace").splitlines():
        if line.startswith(key):
            try:
                v = [float(x) for x in line[len(key) :].split()]
                return Intrinsics(v[0], v[5], v[2], v[6])
            except (ValueError, IndexError):
                raise DataError(f"{path}: malformed {key[:-1]} line") from None
    return None


class VKitti2Format(Format):
    """Virtual KITTI 2 (Cabon et al. 2020).

    Layout: ``ROOT/SceneXX/<variation>/frames/rgb/Camera_N/rgb_NNNNN.jpg`` and
    ``ROOT/SceneXX/<variation>/frames/depth/Camera_N/depth_NNNNN.png``: uint16 centimetres
    (metres = value / 100); 65535 (655.35 m) marks sky / far plane and is treated as no return,
    as is 0.

    Options: ``variations`` (default ``clone``), ``cameras`` (default ``Camera_0``), ``scenes``
    (split by scene; default ``train=Scene01,Scene18,Scene20; validation=Scene06; test=Scene02``,
    a mapping or that string). Names: ``SceneXX_<variation>_<camera>_NNNNN``. Intrinsics: the
    ``K[0,0] K[1,1] K[0,2] K[1,2]`` of the first row of ``SceneXX/<variation>/intrinsic.txt`` for
    the camera.
    """

    name = "vkitti2"
    summary = "SceneXX/clone/frames/{rgb,depth}/Camera_0/{rgb_NNNNN.jpg,depth_NNNNN.png}, uint16 cm"
    default_depth_scale = 100.0
    split_presets = ("scene",)
    DEFAULT_SCENES = {"train": ["Scene01", "Scene18", "Scene20"], "validation": ["Scene06"], "test": ["Scene02"]}

    def load(
        self,
        root,
        depth_scale=None,
        split_preset=None,
        strict=True,
        variations=("clone",),
        cameras=("Camera_0",),
        scenes=None,
    ):
        self._preset(split_preset)
        scale = self._scale(depth_scale)
        _require_dir(root, "Virtual KITTI 2")
        smap = _split_map(scenes, "scenes") if scenes is not None else self.DEFAULT_SCENES
        present = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("Scene"))
        if not present:
            raise DataError(f"{root}: no SceneXX folders found (expected ROOT/Scene01/clone/frames/rgb/Camera_0)")
        problems: list[str] = []
        out = {}
        for s, names in smap.items():
            files: list[FrameFiles] = []
            intrs = set()
            for scene in names:
                if scene not in present:
                    continue
                for var in _as_list(variations, "variations"):
                    base = root / scene / var
                    if not base.is_dir():
                        problems.append(f"{base}: variation folder not found")
                        continue
                    for cam in _as_list(cameras, "cameras"):
                        rdir = base / "frames" / "rgb" / cam
                        ddir = base / "frames" / "depth" / cam
                        rgbs = {p.stem.split("_", 1)[-1]: p for p in _list_files(rdir, (".jpg", ".png"))}
                        deps = {p.stem.split("_", 1)[-1]: p for p in _list_files(ddir, (".png",))}
                        if not rgbs and not deps:
                            problems.append(f"{rdir}: no frames found")
                            continue
                        keys = _pair(rgbs, deps, problems, lambda k: rdir / f"rgb_{k}.jpg", lambda k: ddir / f"depth_{k}.png")
                        files += [FrameFiles(f"{scene}_{var}_{cam}_{k}", rgbs[k], deps[k]) for k in keys]
                        intrs.add(_vkitti_intrinsics(base / "intrinsic.txt", cam))
            if files:
                intr = next(iter(intrs)) if len(intrs) == 1 else None
                out[s] = _make(files, scale, (0, 65535), intr, f"{root} [vkitti2 {s}]")
        if not out:
            raise DataError(f"{root}: no frames in scenes {smap} (found {', '.join(present)})")
        return out, problems


def _vkitti_intrinsics(path: Path, cam: str) -> Intrinsics | None:
    if not path.is_file():
        return None
    cam_id = cam.rsplit("_", 1)[-1]
    for line in path.read_text(errors="replace").splitlines()[1:]:
        parts = line.split()
        if len(parts) >= 6 and parts[1] == cam_id:
            try:
                return Intrinsics(*(float(v) for v in parts[2:6]))
            except ValueError:
                raise DataError(f"{path}: malformed intrinsics row {line!r}") from None
    return None


class NyuV2Format(Format):
    """NYU Depth v2, labeled subset (Silberman et al. ECCV 2012): ``nyu_depth_v2_labeled.mat``.

    A MATLAB v7.3 file, i.e. HDF5, read lazily with h5py: ``images`` is (N, 3, W, H) uint8 and
    ``depths`` (N, W, H) float metres as HDF5 sees them (MATLAB's column-major (H, W, 3, N) and
    (H, W, N) arrays, axes reversed); frames are transposed back to (H, W). 640x480, in-painted
    (dense) depth.

    ``ROOT`` is the ``.mat`` file or a folder holding it. Splits: if ``splits`` (a path) is given
    or a ``splits.mat`` lies beside the data file, its ``trainNdxs`` / ``testNdxs`` (1-based; the
    standard 795 / 654 split) are used; otherwise a deterministic contiguous split: the first
    ``round(N * 795 / 1449)`` frames train, the rest test (the labeled frames are ordered by
    scene, so this mostly keeps scenes apart). Validation is carved from train: its last
    ``val_fraction`` (default 0.1) of frames in index order. Names: ``nyu_NNNN`` with the 1-based
    MATLAB index. Intrinsics: the standard NYU Kinect values fx = 518.8579, fy = 519.4696,
    cx = 325.5824, cy = 253.7362.
    """

    name = "nyuv2"
    summary = "nyu_depth_v2_labeled.mat (HDF5: images, depths), standard 795/654 split via splits.mat"
    default_depth_scale = 1.0
    split_presets = ("standard",)
    INTRINSICS = Intrinsics(518.8579, 519.4696, 325.5824, 253.7362)

    def load(self, root, depth_scale=None, split_preset=None, strict=True, splits=None, val_fraction=0.1):
        self._preset(split_preset)
        if depth_scale is not None and _as_float(depth_scale, "depth_scale") != 1.0:
            raise ConfigError("format nyuv2: depths are float metres; depth_scale cannot be changed")
        path = root
        if root.is_dir():
            path = root / "nyu_depth_v2_labeled.mat"
            if not path.is_file():
                mats = sorted(p for p in root.glob("*.mat") if p.name != "splits.mat")
                if len(mats) != 1:
                    raise DataError(f"{root}: nyu_depth_v2_labeled.mat not found")
                path = mats[0]
        if not path.is_file():
            raise DataError(f"{path}: NYU Depth v2 .mat file not found")
        h5 = _open_h5(path)
        try:
            for key in ("images", "depths"):
                if key not in h5:
                    raise DataError(f"{path}: no dataset {key!r} (expected the NYU Depth v2 labeled .mat)")
            n = int(h5["images"].shape[0])
            if h5["images"].ndim != 4 or h5["images"].shape[1] != 3 or h5["depths"].shape != (n,) + h5["images"].shape[2:]:
                raise DataError(
                    f"{path}: images {h5['images'].shape} and depths {h5['depths'].shape} do not match "
                    "(expected (N,3,W,H) and (N,W,H))"
                )
        finally:
            h5.close()
        if n == 0:
            raise DataError(f"{path}: no frames")
        split_path = Path(splits) if splits else path.parent / "splits.mat"
        if split_path.is_file():
            train, test = _read_nyu_splits(split_path, n)
        elif splits:
            raise DataError(f"{split_path}: splits file not found")
        else:
            n_train = int(round(n * 795 / 1449))
            train, test = list(range(n_train)), list(range(n_train, n))
        vf = float(val_fraction)
        if not 0 <= vf < 1:
            raise ConfigError(f"option val_fraction: must be in [0, 1), got {val_fraction!r}")
        n_val = int(round(len(train) * vf))
        parts = {"train": train[: len(train) - n_val], "validation": train[len(train) - n_val :], "test": test}
        out = {
            s: H5Dataset(path, idx, [f"nyu_{i + 1:04d}" for i in idx], self.INTRINSICS, f"{path} [nyuv2 {s}]")
            for s, idx in parts.items()
            if idx
        }
        return out, []


def _read_nyu_splits(path: Path, n: int) -> tuple[list[int], list[int]]:
    d: dict[str, Any] = {}
    try:
        import scipy.io

        d = scipy.io.loadmat(path)
    except NotImplementedError:  # v7.3
        h5 = _open_h5(path)
        try:
            d = {k: np.asarray(h5[k]) for k in h5.keys()}
        finally:
            h5.close()
    except Exception as exc:
        raise DataError(f"{path}: unreadable splits file ({exc})") from None
    if "trainNdxs" not in d or "testNdxs" not in d:
        raise DataError(f"{path}: expected variables trainNdxs and testNdxs")
    train = sorted(int(v) - 1 for v in np.ravel(d["trainNdxs"]))
    test = sorted(int(v) - 1 for v in np.ravel(d["testNdxs"]))
    bad = [i for i in train + test if not 0 <= i < n]
    if bad:
        raise DataError(f"{path}: index {bad[0] + 1} outside 1..{n}")
    return train, test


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


#: the registered formats; :mod:`qguide.data.folder` adds ``folder`` when ``qguide.data`` is imported
FORMATS: dict[str, Format] = {
    f.name: f
    for f in (
        ReferenceFormat(),
        SynthiaFormat(),
        KittiFormat(),
        VKitti2Format(),
        NyuV2Format(),
        TumFormat(),
        SevenScenesFormat(),
    )
}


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
