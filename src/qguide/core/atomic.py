"""Atomic file writing: every artifact is written to a temporary file, then renamed.

A reader therefore sees either the complete old file, the complete new file, or nothing; an
interrupted stage never leaves a half-written artifact under its final name.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from qguide.core.errors import QGuideError

_UMASK = os.umask(0)
os.umask(_UMASK)


# Fault injection for the interruption tests (never set in normal use):
#   QGUIDE_FAULT_LOG=FILE          append the target of every atomic write to FILE
#   QGUIDE_FAULT_KILL=N:before|after  SIGKILL this process at its N-th atomic write (1-based),
#                                  just before or just after the rename
#   QGUIDE_FAULT_KILL=REL:before|after  the same at its first atomic write of a file whose path
#                                  ends with the relative path REL (a stage's file, whatever the
#                                  writes before it: a resumed run is killed in a given stage)
_FAULT_COUNT = 0


def _fault_point(path: Path, phase: str) -> None:
    global _FAULT_COUNT
    spec = os.environ.get("QGUIDE_FAULT_KILL")
    logf = os.environ.get("QGUIDE_FAULT_LOG")
    if not spec and not logf:
        return
    if phase == "before":
        _FAULT_COUNT += 1
        if logf:
            with open(logf, "a", encoding="utf-8") as fh:
                fh.write(f"{path}\n")
    if spec:
        target, when = spec.rsplit(":", 1)
        if when != phase:
            return
        hit = (int(target) == _FAULT_COUNT if target.isdigit()
               else Path(path).as_posix().endswith("/" + target.strip("/")))
        if hit:
            import signal

            os.kill(os.getpid(), signal.SIGKILL)


def _write_error(path: Path, exc: OSError) -> QGuideError:
    """One line naming ``path`` for an OS error met while writing it."""
    for parent in path.parents:  # a file where a folder is needed: say which
        if parent.exists() or parent.is_symlink():
            if not parent.is_dir():
                return QGuideError(f"{path}: cannot write: {parent} is a file, not a folder")
            break
    reason = exc.strerror or str(exc) or type(exc).__name__
    if exc.errno == errno.EROFS:
        reason = "read-only file system"
    return QGuideError(f"{path}: cannot write ({reason})")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` if the block succeeds.

    The parent folders are created as needed. On any exception the temporary file is removed
    and nothing is left under ``path``'s name (an existing file there is kept as it was).

    Raises
    ------
    QGuideError
        Any OS error on the way (a parent that cannot be created or is a file, permission
        denied, a read-only file system, no space left: ``ENOSPC``), as one line naming
        ``path``; the original error is chained as ``__cause__``.
    """
    path = Path(path)
    tmp_path: Path | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        tmp_path = Path(tmp)
        os.chmod(tmp_path, 0o666 & ~_UMASK)  # mkstemp makes 0600; artifacts get the usual permissions
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            fh.flush()
            os.fsync(fh.fileno())
        _fault_point(path, "before")
        os.replace(tmp_path, path)
        tmp_path = None
        _fault_point(path, "after")
    except OSError as exc:
        _discard(tmp_path)
        raise _write_error(path, exc) from exc
    except BaseException:
        _discard(tmp_path)
        raise


def _discard(tmp_path: Path | None) -> None:
    if tmp_path is not None:
        with contextlib.suppress(OSError):
            tmp_path.unlink(missing_ok=True)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    write_bytes_atomic(path, text.encode("utf-8"))


def write_rows_atomic(path: str | os.PathLike, rows: list[dict]) -> None:
    """Write ``rows`` (dicts with the first row's keys) as CSV with a header to ``path`` atomically
    (an empty file for no rows).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "rows.csv"
    >>> write_rows_atomic(p, [{"frame": "a", "rmse": 0.5}, {"frame": "b", "rmse": 0.25}])
    >>> p.read_text().splitlines()
    ['frame,rmse', 'a,0.5', 'b,0.25']
    """
    buf = io.StringIO()
    if rows:
        wr = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        wr.writeheader()
        wr.writerows(rows)
    write_text_atomic(path, buf.getvalue())


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented, key-sorted JSON to ``path`` atomically."""
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def write_npz_atomic(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    """Write arrays to a compressed ``.npz`` atomically (loadable with ``allow_pickle=False``)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_bytes_atomic(path, buf.getvalue())


def read_text(path: str | os.PathLike, what: str = "file", error: type = QGuideError) -> str:
    """A UTF-8 text file's contents; ``error`` naming the file (``<path>: <what> not found`` or
    ``cannot read``) when it is missing or unreadable."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read ({exc})") from None


def read_json(path: str | os.PathLike) -> Any:
    """Read a JSON file, raising :class:`QGuideError` naming the file on failure."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise QGuideError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise QGuideError(f"{path}: not readable JSON ({exc})") from None


def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Load an ``.npz`` without pickle, raising :class:`QGuideError` naming the file on failure."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise QGuideError(f"{path}: file not found") from None
    except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError ...
        raise QGuideError(f"{path}: corrupt or unreadable array file ({exc})") from None


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
