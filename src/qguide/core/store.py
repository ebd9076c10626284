"""Artifact storage for runs: per-frame arrays and stage manifests, all written atomically."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np

from qguide import __version__
from qguide.core.atomic import load_npz, read_json, write_json_atomic, write_npz_atomic
from qguide.core.errors import ConfigError, DataError, QGuideError
from qguide.core.naming import artifact_name

#: the file name of a frame's artifacts (unique and reversible, see :mod:`qguide.core.naming`)
safe_name = artifact_name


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


def file_digest(path: str | Path, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file's content (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while True:
            b = fh.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def scan_outputs(folder: str | Path, previous: dict | None = None) -> dict[str, dict]:
    """``{relative path: {"size", "mtime_ns", "sha256"}}`` of every file under ``folder``.

    ``stage.json``, temporary files and a folder's lock file (:data:`LOCK_NAME`) are left out. A file whose size and modification time
    match ``previous`` keeps its recorded hash (no re-read).
    """
    folder = Path(folder)
    out: dict[str, dict] = {}
    if not folder.is_dir():
        return out
    prev = previous or {}
    for p in sorted(folder.rglob("*")):
        if not p.is_file() or p.name in ("stage.json", LOCK_NAME) or p.name.endswith(".tmp"):
            continue
        rel = p.relative_to(folder).as_posix()
        st = p.stat()
        old = prev.get(rel)
        if old and old.get("size") == st.st_size and old.get("mtime_ns") == st.st_mtime_ns:
            out[rel] = dict(old)
        else:
            out[rel] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": file_digest(p)}
    return out


def outputs_digest(outputs: dict[str, dict]) -> str:
    """One hash over a stage's recorded outputs (names and content hashes)."""
    return fingerprint({k: v["sha256"] for k, v in sorted(outputs.items())})


def verify_outputs(folder: str | Path, recorded: dict[str, dict]) -> list[str]:
    """Problems with a finished stage's outputs: missing files, or files whose content changed.

    Size and modification time are compared first; a file that differs in either is hashed,
    so a file merely touched (same content) passes.
    """
    folder = Path(folder)
    problems = []
    for rel, rec in recorded.items():
        p = folder / rel
        if not p.is_file():
            problems.append(f"{p}: missing")
            continue
        st = p.stat()
        if st.st_size != rec.get("size"):
            problems.append(f"{p}: changed (size {st.st_size}, recorded {rec.get('size')})")
        elif st.st_mtime_ns != rec.get("mtime_ns") and file_digest(p) != rec.get("sha256"):
            problems.append(f"{p}: changed (content differs from the recorded hash)")
    return problems


class StageManifest:
    """``<stage dir>/stage.json``: status, fingerprint, configuration and outputs of a stage.

    The one resume mechanism of qguide: pipeline stages, ``qguide qmaps`` and training folders
    record here what configuration made their outputs and what they wrote (sizes and SHA-256
    hashes); a stage whose fingerprint matches and whose recorded outputs are intact is done.
    """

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

    def is_done(self, fp: str, inputs: dict[str, str] | None = None) -> bool:
        """Finished with fingerprint ``fp``, outputs intact, and (if given) the same upstream
        output digests ``inputs`` as when it ran."""
        m = self.read()
        if not (m and m.get("status") == "done" and m.get("fingerprint") == fp):
            return False
        recorded = m.get("inputs")
        if inputs is not None and recorded and recorded != inputs:
            return False
        return not verify_outputs(self.folder, m.get("outputs", {}))

    def problems(self) -> list[str]:
        """What is wrong with a finished stage's recorded outputs (empty when intact)."""
        m = self.read() or {}
        return verify_outputs(self.folder, m.get("outputs", {})) if m.get("status") == "done" else []

    def changed_files(self) -> list[str]:
        """Relative paths of recorded outputs that are missing or whose content changed."""
        m = self.read() or {}
        folder = self.folder
        out = []
        for rel, rec in m.get("outputs", {}).items():
            if verify_outputs(folder, {rel: rec}):
                out.append(rel)
        return out

    def digest(self) -> str | None:
        """The digest of the outputs recorded when the stage finished (None if not done)."""
        m = self.read()
        if not m or m.get("status") != "done":
            return None
        return m.get("digest") or outputs_digest(m.get("outputs", {}))

    def start(self, fp: str, config: dict) -> bool:
        """Mark running; return True when earlier partial outputs with the same fingerprint may be kept."""
        m = self.read()
        keep = bool(m and m.get("fingerprint") == fp)
        write_json_atomic(self.path, {"status": "running", "fingerprint": fp, "config": config,
                                      "started": time.time(), "qguide": __version__,
                                      "elapsed_before": (m or {}).get("elapsed", 0.0) if keep else 0.0})
        return keep

    def finish(self, fp: str, config: dict, info: dict | None = None, elapsed: float = 0.0,
               inputs: dict[str, str] | None = None) -> None:
        """Mark done, recording every output file (size, mtime, SHA-256) and the upstream digests."""
        m = self.read() or {}
        outputs = scan_outputs(self.folder)
        write_json_atomic(self.path, {"status": "done", "fingerprint": fp, "config": config,
                                      "finished": time.time(), "qguide": __version__,
                                      "elapsed": float(m.get("elapsed_before", 0.0)) + elapsed,
                                      "inputs": inputs or {}, "outputs": outputs,
                                      "digest": outputs_digest(outputs), "info": info or {}})


#: the lock file of a folder a process works in (:class:`RunLock`); never a stage's output
LOCK_NAME = ".lock"


class RunLock:
    """An exclusive lock on a run folder (``RUNDIR/.lock``), held while a process works in it.

    Uses ``fcntl.flock``: the kernel drops the lock when the holder exits or dies, so a lock
    left by a killed process is taken over by the next run without any clean-up. The file
    records the holder (pid, host, start time) for the error message of a second process.
    """

    def __init__(self, rundir: str | Path):
        self.rundir = Path(rundir)
        self.path = self.rundir / LOCK_NAME
        self._fh = None

    def acquire(self) -> "RunLock":
        import fcntl

        try:
            self.rundir.mkdir(parents=True, exist_ok=True)
            fh = open(self.path, "a+", encoding="utf-8")
        except OSError as exc:
            raise QGuideError(f"{self.rundir}: cannot use as a run folder ({exc.strerror or exc})") from None
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            fh.close()
            if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise ConfigError(f"{self.rundir}: in use by {holder}; wait for it to finish or use another "
                                  "folder") from None
            raise QGuideError(f"{self.path}: cannot lock ({exc.strerror or exc})") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        fh.flush()
        self._fh = fh
        return self

    def release(self) -> None:
        if self._fh is not None:
            import fcntl

            try:
                fcntl.flock(self._fh.fileno(), fcntl.LOCK_UN)
            finally:
                self._fh.close()
                self._fh = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    @staticmethod
    def is_held(rundir: str | Path) -> bool:
        """Whether some live process holds the lock of ``rundir`` (this one included)."""
        import fcntl

        p = Path(rundir) / LOCK_NAME
        if not p.is_file():
            return False
        with open(p, "a+", encoding="utf-8") as fh:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                return True
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
            return False
