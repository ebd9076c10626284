"""NYU Depth v2 labeled subset: one MATLAB v7.3 (HDF5) file read lazily with h5py."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from qguide.data.encoding import check_scale
from qguide.data.formats.dataset_format import Format, Intrinsics, register_format
from qguide.data.frame import Frame
from qguide.core.errors import ConfigError, DataError

__all__ = ["H5Dataset", "NyuV2Format"]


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


@register_format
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
        if depth_scale is not None and check_scale(depth_scale, "option depth_scale") != 1.0:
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
