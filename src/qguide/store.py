"""Artifact storage for runs: per-frame arrays and stage manifests, all written atomically."""

from __future__ import annotations

import hashlib
import json
import re
import time
from pathlib import Path
from typing import Any

import numpy as np

from qguide import __version__
from qguide._io import load_npz, read_json, write_json_atomic, write_npz_atomic
from qguide.errors import DataError, QGuideError

_SAFE = re.compile(r"[^A-Za-z0-9._-]")


def safe_name(name: str) -> str:
    """A frame name usable as a file name that cannot escape its folder."""
    s = _SAFE.sub("_", str(name))
    s = s.lstrip(".") or "_"
    return s


def fingerprint(obj: Any) -> str:
    """A short stable hash of a JSON-serialisable object."""
    text = json.dumps(obj, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class FrameStore:
    """Per-frame arrays of one artifact kind: ``ROOT/<split>/<name>.npz`` holding one named array."""

    def __init__(self, root: str | Path, key: str):
        self.root = Path(root)
        self.key = key

    def path(self, split: str, name: str) -> Path:
        return self.root / split / f"{safe_name(name)}.npz"

    def has(self, split: str, name: str) -> bool:
        return self.path(split, name).is_file()

    def save(self, split: str, name: str, array: np.ndarray, **extra: np.ndarray) -> None:
        write_npz_atomic(self.path(split, name), **{self.key: array}, **extra)

    def split_of(self, name: str) -> str:
        """The split whose folder holds ``name`` (frame names are unique across splits)."""
        for split in ("train", "validation", "test"):
            if self.has(split, name):
                return split
        raise DataError(f"{self.root}: no {self.key!r} file for frame {name} (expected {self.root}/<split>/"
                        f"{safe_name(name)}.npz)")

    def find(self, name: str, shape: tuple[int, int] | None = None) -> np.ndarray:
        """:meth:`load` from whichever split holds ``name``."""
        return self.load(self.split_of(name), name, shape)

    def load(self, split: str, name: str, shape: tuple[int, int] | None = None) -> np.ndarray:
        p = self.path(split, name)
        z = load_npz(p)
        if self.key not in z:
            raise DataError(f"{p}: holds no array {self.key!r}")
        a = z[self.key]
        if shape is not None and a.ndim == 2 and a.shape != tuple(shape):
            raise DataError(f"{p}: {self.key} is {a.shape[1]}x{a.shape[0]} but the frame is {shape[1]}x{shape[0]}")
        return a


class PatternStore(FrameStore):
    """Sampling patterns stored as flat indices (int32) with the frame shape."""

    def __init__(self, root: str | Path):
        super().__init__(root, "idx")

    def save_mask(self, split: str, name: str, mask: np.ndarray) -> None:
        idx = np.flatnonzero(mask).astype(np.int32)
        self.save(split, name, idx, shape=np.asarray(mask.shape, dtype=np.int32))

    def find_mask(self, name: str, shape: tuple[int, int]) -> np.ndarray:
        """:meth:`load_mask` from whichever split holds ``name``."""
        return self.load_mask(self.split_of(name), name, shape)

    def load_mask(self, split: str, name: str, shape: tuple[int, int]) -> np.ndarray:
        p = self.path(split, name)
        z = load_npz(p)
        if "mask" in z and "idx" not in z:  # a plain boolean mask written by another tool
            return z["mask"].astype(bool)
        if "idx" not in z or "shape" not in z:
            raise DataError(f"{p}: not a pattern file")
        if tuple(int(s) for s in z["shape"]) != tuple(shape):
            raise DataError(f"{p}: pattern is for a {tuple(z['shape'])} frame, the frame is {tuple(shape)}")
        m = np.zeros(int(np.prod(shape)), dtype=bool)
        m[z["idx"]] = True
        return m.reshape(shape)


class StageManifest:
    """``<stage dir>/stage.json``: status, fingerprint and configuration of a stage's outputs."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.path = self.folder / "stage.json"

    def read(self) -> dict | None:
        if not self.path.is_file():
            return None
        try:
            return read_json(self.path)
        except QGuideError:
            return None

    def is_done(self, fp: str) -> bool:
        m = self.read()
        return bool(m and m.get("status") == "done" and m.get("fingerprint") == fp)

    def start(self, fp: str, config: dict) -> bool:
        """Mark running; return True when earlier partial outputs with the same fingerprint may be kept."""
        m = self.read()
        keep = bool(m and m.get("fingerprint") == fp)
        write_json_atomic(self.path, {"status": "running", "fingerprint": fp, "config": config,
                                      "started": time.time(), "qguide": __version__,
                                      "elapsed_before": (m or {}).get("elapsed", 0.0) if keep else 0.0})
        return keep

    def finish(self, fp: str, config: dict, info: dict | None = None, elapsed: float = 0.0) -> None:
        m = self.read() or {}
        write_json_atomic(self.path, {"status": "done", "fingerprint": fp, "config": config,
                                      "finished": time.time(), "qguide": __version__,
                                      "elapsed": float(m.get("elapsed_before", 0.0)) + elapsed,
                                      "info": info or {}})
