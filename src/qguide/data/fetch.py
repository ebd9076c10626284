"""Fetch public RGB-D datasets: ``qguide data fetch NAME --to DIR`` (``--list`` names them).

:data:`FETCHABLE` holds, per name, the official URL(s), the SHA-256 of each file where one is
known, the archive type, the layout it unpacks to (which :data:`qguide.data.formats.FORMATS`
loader reads it, and with which options), and the licence, which is printed before the
download starts and again when it is done.

A download

* is **resumable**: bytes go to ``<file>.part`` in a staging folder ``.<DIR name>.fetch`` beside
  ``DIR``; an interrupted download continues where it stopped (HTTP ``Range``), automatically
  for ``retries`` attempts and on the next run of the same command after that; a server that
  ignores ``Range`` is read again from the start;
* shows a tqdm progress bar with the total size (stderr);
* is **verified**: the file's SHA-256 is compared with the registry's (or the one given with
  ``sha256=`` / ``--sha256``); on a mismatch the download is deleted, the staging folder with it,
  and one line says so. Where no checksum is known (the projects publish none) the computed hash
  is printed and recorded in ``DIR/.qguide-fetch.json``, to pin later downloads with
  ``--sha256``;
* is **unpacked safely and atomically**: into a temporary folder beside ``DIR`` that is renamed
  to ``DIR`` only when everything is in place; members with absolute paths or ``..``, links that
  point outside the folder, device files and (in zip files) symbolic links are refused, and a
  refused or corrupt archive leaves nothing behind.

URLs: ``url=`` / ``--url`` replaces the URL of a single-file dataset; ``mirror=`` / ``--mirror``,
or else the environment variable :data:`ENV_BASE_URL` (``QGUIDE_FETCH_BASE_URL``), a base URL
under which every file is looked up by its official file name (``BASE/redkitchen.zip``), for
mirrors, caches and tests.

Provenance of the registry: the URLs were taken from the projects' download pages (7-Scenes:
<https://www.microsoft.com/en-us/research/project/rgb-d-dataset-7-scenes/>; TUM RGB-D:
<https://cvg.cit.tum.de/data/datasets/rgbd-dataset/download>; NYU Depth v2:
<https://cs.nyu.edu/~silberman/datasets/nyu_depth_v2.html>; KITTI depth completion:
<https://www.cvlibs.net/datasets/kitti/eval_depth.php?benchmark=depth_completion>) and could
not be reached from the machine this module was written on, so they are untested here. None of
these projects publishes checksums. The TUM entries carry the SHA-256 and size of each archive
as recorded, identically, by several independent public projects that downloaded them from the
TUM server; they are not publisher signatures (a mismatch means the file on the server changed
or the download is damaged; ``--sha256`` pins another). The 7-Scenes, NYU and KITTI entries
have ``sha256=None``: their hashes are computed at download time and printed.
"""

from __future__ import annotations

import contextlib
import difflib
import functools
import hashlib
import http.client
import json
import os
import posixpath
import re
import shlex
import shutil
import stat
import sys
import tarfile
import tempfile
import time
import zipfile
import zlib
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Mapping, Sequence
from urllib.error import HTTPError, URLError
from urllib.request import Request, urlopen

from qguide.core.errors import ConfigError, DataError, QGuideError

__all__ = [
    "ENV_BASE_URL",
    "FETCHABLE",
    "ArchiveError",
    "ChecksumError",
    "FetchEntry",
    "FetchResult",
    "Resource",
    "download",
    "fetch",
    "fetch_hint",
    "format_list",
    "get_entry",
    "resolve_urls",
    "safe_extract",
    "sha256_file",
]

#: Environment variable: a base URL that replaces every official URL (``BASE/<file name>``).
ENV_BASE_URL = "QGUIDE_FETCH_BASE_URL"
#: Written into every fetched folder: what was fetched, from where, with which hashes.
MARKER = ".qguide-fetch.json"
ARCHIVE_KINDS = ("zip", "tar.gz", "tgz", "tar", "plain")
_CHUNK = 1 << 20
_HEX64 = re.compile(r"^[0-9a-f]{64}$")


class ChecksumError(DataError):
    """A downloaded file does not have the expected SHA-256 (it has been deleted)."""


class ArchiveError(DataError):
    """An archive is corrupt or holds a member that would land outside the target folder."""


class _Interrupted(Exception):
    """One download attempt ended early (retried, then reported as a DataError)."""


# --------------------------------------------------------------------------------------------
# The registry
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Resource:
    """One file of a fetchable dataset.

    Parameters
    ----------
    url : str
        Official download URL.
    filename : str
        The file's name (also its name under a mirror's base URL).
    sha256 : str or None
        Lower-case hex SHA-256, or None where none is known.
    size : int or None
        Size in bytes where known (checked against the server's before downloading).
    archive : {"zip", "tar.gz", "tgz", "tar", "plain"}
        How to unpack it; ``plain`` files are placed in the folder as they are.
    strip : str or None
        The archive's single top folder, whose contents go directly into ``DIR``.
    nested : tuple of str
        Globs (relative to ``DIR``) of archives inside the archive to unpack in place, each into
        the folder of its stem (7-Scenes ``seq-01.zip`` -> ``seq-01/``), then deleted.
    """

    url: str
    filename: str
    sha256: str | None = None
    size: int | None = None
    archive: str = "plain"
    strip: str | None = None
    nested: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.archive not in ARCHIVE_KINDS:
            raise ConfigError(f"{self.filename}: archive type {self.archive!r} is not one of "
                              f"{', '.join(ARCHIVE_KINDS)}")
        if self.sha256 is not None and not _HEX64.match(self.sha256):
            raise ConfigError(f"{self.filename}: sha256 must be 64 lower-case hex digits, got {self.sha256!r}")
        if not self.filename or "/" in self.filename or "\\" in self.filename or self.filename.startswith("."):
            raise ConfigError(f"resource file name {self.filename!r}: must be a plain file name")


@dataclass(frozen=True)
class FetchEntry:
    """A fetchable dataset: its files, the layout they unpack to, and its licence.

    ``format``, ``root`` (relative to ``DIR``) and ``options`` say how to open the result:
    ``open_dataset(entry.format, DIR / entry.root, **entry.options)``.
    """

    name: str
    description: str
    files: tuple[Resource, ...]
    format: str
    licence: str
    licence_url: str
    homepage: str
    root: str = "."
    options: Mapping[str, object] = field(default_factory=dict)

    @property
    def checksums_known(self) -> bool:
        return all(r.sha256 for r in self.files)

    @property
    def size(self) -> int | None:
        sizes = [r.size for r in self.files]
        return None if None in sizes else sum(sizes)  # type: ignore[arg-type]


_MS_7SCENES = "https://download.microsoft.com/download/2/8/5/28564B23-0828-408F-8631-23B1EFF1DAC8"
_SEVEN_SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
_SEVEN_LICENCE = ("Microsoft Research 7-Scenes: for non-commercial research use only, under the licence "
                  "agreement on the project page; cite Shotton et al., CVPR 2013 and Glocker et al., ISMAR 2013.")
_SEVEN_PAGE = "https://www.microsoft.com/en-us/research/project/rgb-d-dataset-7-scenes/"

_TUM = "https://cvg.cit.tum.de/rgbd/dataset"
_TUM_PAGE = "https://cvg.cit.tum.de/data/datasets/rgbd-dataset/download"
_TUM_LICENCE = ("TUM RGB-D benchmark: Creative Commons Attribution 4.0 (CC BY 4.0); cite Sturm et al., "
                "'A Benchmark for the Evaluation of RGB-D SLAM Systems', IROS 2012.")
#: (name, freiburg, sequence, bytes, sha256); see the module docstring for where the hashes come from.
_TUM_SEQUENCES = (
    ("tum-fr1-xyz", 1, "xyz", 448204271, "a0236d97b8c30cd93b653656d2b6c293ff7c982a4130ef2a1a8beecdb124ef98"),
    ("tum-fr1-rpy", 1, "rpy", 410268381, "78103722a25873dbbb4de027eaa8c810a6382100691f02b6cf95c3adc91c4ac1"),
    ("tum-fr1-desk", 1, "desk", 344011403, "e983d6830916e66dc4a46a71368046b149b283de87769690e7aa4e0b9483530c"),
    ("tum-fr1-desk2", 1, "desk2", 349445005, "a569e4cb453a3cd9285bc985fcb109e65f055c75b33a4b155acd9a68d96b77d2"),
    ("tum-fr1-room", 1, "room", 782381450, "5ace47a1d2e53696bc939a84999293a04a7226958e848a609666691fd3cc38da"),
    ("tum-fr2-xyz", 2, "xyz", 2201854648, "a4903027a7fe6bc6573a1ce96a8afa5689f15d74f4a3f0627e91b5799f62e40b"),
    ("tum-fr2-desk", 2, "desk", 1893351095, "1a0756d72510a26e26e2a02bf0b6c69c2796619fca531e176fc2e5110173807c"),
    ("tum-fr3-long-office-household", 3, "long_office_household", 1483556251,
     "c7cd8e1afb87c80e5744a356214819b110fa09b4744fa4ba0cc2382f9ba59e9c"),
)

_NYU = "http://horatio.cs.nyu.edu/mit/silberman"
_NYU_PAGE = "https://cs.nyu.edu/~silberman/datasets/nyu_depth_v2.html"
_NYU_LICENCE = ("NYU Depth Dataset V2: no licence is stated on the dataset page; it is distributed for "
                "research; cite Silberman et al., 'Indoor Segmentation and Support Inference from RGBD Images', "
                "ECCV 2012.")

_KITTI_URL = "https://s3.eu-central-1.amazonaws.com/avg-kitti/data_depth_selection.zip"
_KITTI_PAGE = "https://www.cvlibs.net/datasets/kitti/eval_depth.php?benchmark=depth_completion"
_KITTI_LICENCE = ("KITTI: Creative Commons Attribution-NonCommercial-ShareAlike 3.0 (CC BY-NC-SA 3.0); "
                  "cite Uhrig et al., 'Sparsity Invariant CNNs', 3DV 2017 and Geiger et al., CVPR 2012.")


def _registry() -> dict[str, FetchEntry]:
    out: list[FetchEntry] = []
    for scene in _SEVEN_SCENES:
        out.append(FetchEntry(
            name=f"7scenes-{scene}",
            description=f"Microsoft 7-Scenes '{scene}': every sequence of the scene, Kinect v1 640x480 RGB "
                        "with registered depth in millimetres (0/65535 = none), unpacked to DIR/seq-XX/",
            files=(Resource(f"{_MS_7SCENES}/{scene}.zip", f"{scene}.zip", None, None, "zip", strip=scene,
                            nested=("seq-*.zip",)),),
            format="7scenes", licence=_SEVEN_LICENCE, licence_url=_SEVEN_PAGE, homepage=_SEVEN_PAGE,
        ))
    for name, fr, seq, size, sha in _TUM_SEQUENCES:
        base = f"rgbd_dataset_freiburg{fr}_{seq}"
        out.append(FetchEntry(
            name=name,
            description=f"TUM RGB-D freiburg{fr}/{seq} ({size / 1e6:.0f} MB): 640x480 RGB and depth x 5000 with "
                        f"timestamps, unpacked to DIR/{base}/",
            files=(Resource(f"{_TUM}/freiburg{fr}/{base}.tgz", f"{base}.tgz", sha, size, "tgz"),),
            format="tum", licence=_TUM_LICENCE, licence_url="https://creativecommons.org/licenses/by/4.0/",
            homepage=_TUM_PAGE,
        ))
    out.append(FetchEntry(
        name="nyuv2-labeled",
        description="NYU Depth v2, the 1449 labeled frames (about 2.8 GB, MATLAB v7.3 / HDF5; reading it needs "
                    "h5py) with the standard 795/654 split (splits.mat)",
        files=(Resource(f"{_NYU}/indoor_seg_sup/splits.mat", "splits.mat"),
               Resource(f"{_NYU}/nyu_depth_v2/nyu_depth_v2_labeled.mat", "nyu_depth_v2_labeled.mat")),
        format="nyuv2", licence=_NYU_LICENCE, licence_url=_NYU_PAGE, homepage=_NYU_PAGE,
    ))
    out.append(FetchEntry(
        name="kitti-depth-selection",
        description="KITTI depth completion, the manually selected validation set (1000 frames of 1216x352, "
                    "semi-dense GT metres x 256) and the anonymous test inputs; about 2 GB; read with the "
                    "folder format",
        files=(Resource(_KITTI_URL, "data_depth_selection.zip", None, None, "zip", strip="depth_selection"),),
        format="folder",
        options={
            "rgb": "val_selection_cropped/image/*_sync_image_*.png",
            "depth": "val_selection_cropped/groundtruth_depth/*_sync_groundtruth_depth_*.png",
            "depth_scale": 256.0,
            "semi_dense": True,
        },
        licence=_KITTI_LICENCE, licence_url="https://creativecommons.org/licenses/by-nc-sa/3.0/",
        homepage=_KITTI_PAGE,
    ))
    return {e.name: e for e in out}


#: Every fetchable dataset by name.
FETCHABLE: dict[str, FetchEntry] = _registry()


def get_entry(name: str) -> FetchEntry:
    """The registry entry ``name`` (ConfigError naming close matches otherwise)."""
    try:
        return FETCHABLE[name]
    except (KeyError, TypeError):
        close = difflib.get_close_matches(str(name), list(FETCHABLE), n=3)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ConfigError(f"unknown dataset {name!r}{hint}; qguide data fetch --list names them") from None


def format_list() -> str:
    """The text of ``qguide data fetch --list``: the names, a blank line, one description per name."""
    lines = list(FETCHABLE)
    lines.append("")
    for e in FETCHABLE.values():
        sums = "SHA-256 known and verified" if e.checksums_known else "no known checksum (its hash is printed)"
        lines.append(f"{e.name}: {e.description}. Loader: {e.format}; {sums}; licence: {e.licence_url}")
    return "\n".join(lines)


def fetch_hint(format_name: str, root: str | os.PathLike | None = None) -> str:
    """The command that fetches a dataset of format ``format_name`` to ``root``, or ``""``.

    Used in the error for a missing dataset folder. The entry whose name is ``root``'s folder
    name is preferred (``../shared/data/7scenes-redkitchen`` -> ``7scenes-redkitchen``); only
    entries that unpack to a folder the format reads as it is (no options) are offered.

    Examples
    --------
    >>> fetch_hint("7scenes", "../shared/data/7scenes-redkitchen")
    'fetch it with: qguide data fetch 7scenes-redkitchen --to ../shared/data/7scenes-redkitchen'
    >>> fetch_hint("synthia")
    ''
    """
    names = [e.name for e in FETCHABLE.values() if e.format == format_name and e.root == "." and not e.options]
    if not names:
        return ""
    dest = str(root) if root is not None else "DIR"
    base = Path(dest).name
    if base in names:
        return f"fetch it with: qguide data fetch {base} --to {shlex.quote(dest)}"
    others = f" (or another of: {', '.join(names[1:])})" if len(names) > 1 else ""
    return f"fetch one with: qguide data fetch {names[0]} --to {shlex.quote(dest)}{others}"


def resolve_urls(entry: FetchEntry, url: str | None = None, mirror: str | None = None) -> list[str]:
    """The URL of each of ``entry.files``: ``url`` (single-file entries), else ``mirror``, else the
    environment's :data:`ENV_BASE_URL`, else the official ones."""
    if url:
        if len(entry.files) != 1:
            raise ConfigError(f"--url: {entry.name} has {len(entry.files)} files "
                              f"({', '.join(r.filename for r in entry.files)}); use --mirror BASE instead")
        return [url]
    base = mirror or os.environ.get(ENV_BASE_URL) or ""
    if base:
        return [base.rstrip("/") + "/" + r.filename for r in entry.files]
    return [r.url for r in entry.files]


def _expected(entry: FetchEntry, sha256: str | Mapping[str, str] | None) -> dict[str, str | None]:
    given: dict[str, str] = {}
    if isinstance(sha256, str):
        if len(entry.files) != 1:
            raise ConfigError(f"--sha256: {entry.name} has {len(entry.files)} files; give FILE=HEX for each")
        given = {entry.files[0].filename: sha256}
    elif sha256:
        given = dict(sha256)
    names = {r.filename for r in entry.files}
    bad = sorted(set(given) - names)
    if bad:
        raise ConfigError(f"--sha256: {entry.name} has no file {bad[0]} (its files: {', '.join(sorted(names))})")
    out: dict[str, str | None] = {}
    for r in entry.files:
        h = given.get(r.filename, r.sha256)
        if h is not None:
            h = h.strip().lower()
            if not _HEX64.match(h):
                raise ConfigError(f"--sha256 {r.filename}: expected 64 hex digits, got {h!r}")
        out[r.filename] = h
    return out


# --------------------------------------------------------------------------------------------
# Downloading
# --------------------------------------------------------------------------------------------


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(_CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def _user_agent() -> str:
    from qguide import __version__

    return f"qguide/{__version__} (dataset fetch)"


def _content_range(value: str | None) -> tuple[int | None, int | None]:
    """``bytes START-END/TOTAL`` -> (START, TOTAL); ``bytes */TOTAL`` -> (None, TOTAL)."""
    m = re.match(r"^\s*bytes\s+(?:(\d+)-\d+|\*)/(\d+|\*)\s*$", value or "")
    if not m:
        return None, None
    start = int(m.group(1)) if m.group(1) is not None else None
    total = int(m.group(2)) if m.group(2) != "*" else None
    return start, total


def _source_path(part: Path) -> Path:
    """Beside ``x.part``: where its bytes come from (URL and the server's ETag / Last-Modified)."""
    return part.with_name(part.name + ".source.json")


def _read_source(part: Path) -> dict:
    try:
        d = json.loads(_source_path(part).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return d if isinstance(d, dict) else {}


def _attempt(url: str, part: Path, size: int | None, progress: bool, timeout: float) -> None:
    """One try: append to ``part`` from where it ends; raise _Interrupted if it ends early.

    A ``.part`` from another URL is discarded; when the first response carried an ``ETag`` or
    ``Last-Modified``, the resume sends it as ``If-Range``, so a file changed on the server in the
    meantime comes back whole (200) instead of being spliced onto the old bytes.
    """
    have = part.stat().st_size if part.is_file() else 0
    source = _read_source(part) if have else {}
    if have and source.get("url") != url:
        part.unlink()
        have = 0
    if size is not None and have > size:
        part.unlink()
        have = 0
    if size is not None and have == size:
        return
    headers = {"User-Agent": _user_agent(), "Accept-Encoding": "identity"}
    if have:
        headers["Range"] = f"bytes={have}-"
        if source.get("validator"):
            headers["If-Range"] = str(source["validator"])
    try:
        resp = urlopen(Request(url, headers=headers), timeout=timeout)
    except HTTPError as exc:
        if exc.code == 416 and have:  # nothing left to send: the .part may be the whole file
            _, total = _content_range(exc.headers.get("Content-Range") if exc.headers else None)
            if total is None or total == have:
                return
            part.unlink()
            raise _Interrupted(f"the server refused to resume at byte {have} of {total}; starting again") from None
        raise DataError(f"{url}: HTTP error {exc.code} ({exc.reason})") from None
    except (URLError, OSError, http.client.HTTPException) as exc:
        reason = getattr(exc, "reason", None) or exc
        raise _Interrupted(f"cannot connect: {reason}") from None
    with resp:
        status = getattr(resp, "status", None) or 200  # file:// responses have none
        total: int | None = None
        if have and status == 206:
            start, total = _content_range(resp.headers.get("Content-Range"))
            if start != have:
                part.unlink()
                raise _Interrupted(f"the server resumed at byte {start}, not {have}; starting again")
            mode = "ab"
        elif status == 200:
            have, mode = 0, "wb"  # the server ignores Range, the file changed, or nothing yet: from the start
            length = resp.headers.get("Content-Length")
            total = int(length) if length and length.isdigit() else None
        else:
            raise DataError(f"{url}: unexpected HTTP status {status}")
        if size is not None and total is not None and total != size:
            part.unlink(missing_ok=True)
            _source_path(part).unlink(missing_ok=True)
            raise DataError(f"{url}: the server offers {total} bytes but {part.name[:-5]} has {size}; "
                            "it is another file (a different mirror or version?)")
        total = total if total is not None else size
        if total is not None:
            free = shutil.disk_usage(part.parent).free
            if free < total - have:
                raise DataError(f"{part.parent}: not enough free space for {part.name[:-5]} "
                                f"({(total - have) / 1e9:.2f} GB needed, {free / 1e9:.2f} GB free)")
        if mode == "wb":
            validator = resp.headers.get("ETag") or resp.headers.get("Last-Modified")
            _source_path(part).write_text(json.dumps({"url": url, "validator": validator}), encoding="utf-8")
        written = _copy_body(resp, part, mode, have, total, progress)
        if total is not None and written < total:
            raise _Interrupted(f"the connection closed after {written} of {total} bytes")


def _copy_body(resp, part: Path, mode: str, have: int, total: int | None, progress: bool) -> int:
    """Write the response body to ``part`` (``mode`` "ab" to append, "wb" to start over); returns its size now.

    A read error is an _Interrupted (the caller retries from where the file ends); a write error
    a QGuideError naming the file.
    """
    from tqdm import tqdm

    written = have
    with tqdm(total=total, initial=have, unit="B", unit_scale=True, unit_divisor=1024, desc=part.name[:-5],
              disable=not progress, file=sys.stderr, dynamic_ncols=True) as bar:
        try:
            fh = open(part, mode)
        except OSError as exc:
            raise QGuideError(f"{part}: cannot write ({exc.strerror or exc})") from None
        with fh:
            while True:
                try:
                    block = resp.read(_CHUNK)
                except (OSError, http.client.HTTPException) as exc:
                    raise _Interrupted(f"{type(exc).__name__}: {exc}") from None
                if not block:
                    break
                try:
                    fh.write(block)
                except OSError as exc:
                    raise QGuideError(f"{part}: cannot write ({exc.strerror or exc})") from None
                written += len(block)
                bar.update(len(block))
    return written


def download(
    url: str,
    dest: str | os.PathLike,
    *,
    sha256: str | None = None,
    size: int | None = None,
    progress: bool = True,
    timeout: float = 60.0,
    retries: int = 3,
    retry_wait: float = 1.0,
) -> str:
    """Download ``url`` to ``dest`` through ``dest.part``, resumably, and verify it.

    Parameters
    ----------
    url : str
        ``http(s)://`` (or ``file://``) URL.
    dest : path-like
        Final path; the bytes go to ``dest + ".part"`` first, which a later call continues.
    sha256 : str, optional
        Expected lower-case hex SHA-256; on a mismatch the file is deleted and
        :class:`ChecksumError` is raised.
    size : int, optional
        Expected size in bytes (a server offering another size is refused before downloading).
    progress : bool
        Show a tqdm bar on stderr.
    timeout : float
        Socket timeout in seconds.
    retries : int
        Further attempts (each resuming) after an interrupted one, ``retry_wait * n`` s apart.

    Returns
    -------
    str
        The file's hex SHA-256.

    Raises
    ------
    DataError
        HTTP errors, a download still incomplete after the retries (the message says how to
        resume), a size mismatch; :class:`ChecksumError` for a wrong checksum.
    """
    dest = Path(dest)
    part = dest.with_name(dest.name + ".part")
    part.parent.mkdir(parents=True, exist_ok=True)
    for attempt in range(int(retries) + 1):
        try:
            _attempt(url, part, size, progress, timeout)
            break
        except _Interrupted as exc:
            if attempt == int(retries):
                have = part.stat().st_size if part.is_file() else 0
                if not have:
                    raise DataError(f"{url}: download failed ({exc}); check the URL and the network, then run "
                                    "the same command again") from None
                raise DataError(f"{url}: download interrupted ({exc}); {have} bytes are in {part}: run the same "
                                "command again to resume") from None
            time.sleep(retry_wait * (attempt + 1))
    if not part.is_file():
        raise DataError(f"{url}: nothing was downloaded")
    digest = sha256_file(part)
    if sha256 is not None and digest != sha256:
        part.unlink()
        _source_path(part).unlink(missing_ok=True)
        raise ChecksumError(f"{dest.name}: SHA-256 mismatch (expected {sha256}, got {digest}): the download is "
                            f"corrupt or {url} serves another file; it has been deleted")
    os.replace(part, dest)
    _source_path(part).unlink(missing_ok=True)
    return digest


# --------------------------------------------------------------------------------------------
# Unpacking
# --------------------------------------------------------------------------------------------


def _member_parts(name: str, archive: Path, strip: str | None) -> list[str] | None:
    """Safe relative path components of an archive member (None: the stripped top folder itself)."""
    norm = name.replace("\\", "/")
    if "\x00" in norm or norm.startswith("/") or re.match(r"^[A-Za-z]:", norm):
        raise ArchiveError(f"{archive}: refusing member {name!r}: an absolute path")
    parts = [p for p in norm.split("/") if p not in ("", ".")]
    if ".." in parts:
        raise ArchiveError(f"{archive}: refusing member {name!r}: '..' would leave the target folder")
    if strip:
        if not parts or parts[0] != strip:
            raise ArchiveError(f"{archive}: member {name!r} is not inside the expected top folder {strip}/ "
                               "(is this the right archive?)")
        parts = parts[1:]
    return parts or None


def _inside(path: Path, top: Path) -> bool:
    real = os.path.realpath(path)
    top_real = os.path.realpath(top)
    return real == top_real or real.startswith(top_real + os.sep)


def _target(dest: Path, parts: Sequence[str], archive: Path, name: str) -> Path:
    target = dest.joinpath(*parts)
    if not _inside(target, dest):
        raise ArchiveError(f"{archive}: refusing member {name!r}: it would be written outside {dest} "
                           "(through a link)")
    return target


def _copy_member(src, target: Path, archive: Path, name: str) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.is_symlink() or target.is_dir():
        raise ArchiveError(f"{archive}: refusing member {name!r}: it would replace a link or a folder")
    try:
        with open(target, "wb") as out:
            shutil.copyfileobj(src, out, _CHUNK)
    except OSError as exc:
        raise QGuideError(f"{target}: cannot write ({exc.strerror or exc})") from None


def _open_error(archive: Path, kind: str, exc: Exception) -> ArchiveError:
    return ArchiveError(f"{archive}: not a readable {kind} archive ({exc})")


def safe_extract(archive: str | os.PathLike, kind: str, dest: str | os.PathLike, strip: str | None = None) -> int:
    """Unpack ``archive`` into the folder ``dest``, refusing anything that would leave it.

    Parameters
    ----------
    archive : path-like
        A zip or (optionally gzip-compressed) tar file.
    kind : {"zip", "tar.gz", "tgz", "tar"}
        Its type.
    dest : path-like
        An existing folder.
    strip : str, optional
        Every member must lie in this top folder, whose contents go directly into ``dest``.

    Returns
    -------
    int
        Number of files written.

    Raises
    ------
    ArchiveError
        A corrupt archive, or a member with an absolute path or ``..``, outside ``strip``, a link
        pointing outside ``dest``, a device file or fifo, or a symbolic link in a zip file.
        Members written before the refusal stay in ``dest`` (:func:`fetch` unpacks into a
        temporary folder and deletes it).
    """
    archive, dest = Path(archive), Path(dest)
    if kind == "zip":
        return _extract_zip(archive, dest, strip)
    if kind not in ("tar.gz", "tgz", "tar"):
        raise ConfigError(f"{archive}: cannot unpack archive type {kind!r}")
    return _extract_tar(archive, kind, dest, strip)


def _extract_zip(archive: Path, dest: Path, strip: str | None) -> int:
    """:func:`safe_extract` of a zip file (symbolic links refused); returns the number of files written."""
    n = 0
    try:
        zf = zipfile.ZipFile(archive)
    except (zipfile.BadZipFile, OSError) as exc:
        raise _open_error(archive, "zip", exc) from None
    with zf:
        for info in zf.infolist():
            parts = _member_parts(info.filename, archive, strip)
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise ArchiveError(f"{archive}: refusing member {info.filename!r}: a symbolic link")
            if parts is None:
                continue
            target = _target(dest, parts, archive, info.filename)
            if info.is_dir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            try:
                with zf.open(info) as src:  # verifies the CRC
                    _copy_member(src, target, archive, info.filename)
            except (zipfile.BadZipFile, EOFError, zlib.error) as exc:
                raise ArchiveError(f"{archive}: member {info.filename!r} is corrupt ({exc})") from None
            n += 1
    return n


def _extract_tar(archive: Path, kind: str, dest: Path, strip: str | None) -> int:
    """:func:`safe_extract` of a (compressed) tar file (links checked to stay inside); returns files written."""
    n = 0
    try:
        tf = tarfile.open(archive, "r:*")
    except (tarfile.TarError, OSError, EOFError) as exc:
        raise _open_error(archive, kind, exc) from None
    with tf:
        try:
            for m in tf:
                parts = _member_parts(m.name, archive, strip)
                if m.issym() or m.islnk():
                    _tar_link(tf, m, parts, archive, dest, strip)
                    n += int(m.islnk())
                    continue
                if not (m.isdir() or m.isfile()):
                    raise ArchiveError(f"{archive}: refusing member {m.name!r}: a device file or fifo")
                if parts is None:
                    continue
                target = _target(dest, parts, archive, m.name)
                if m.isdir():
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                src = tf.extractfile(m)
                if src is None:  # pragma: no cover - regular members always have data
                    continue
                with src:
                    _copy_member(src, target, archive, m.name)
                n += 1
        except (tarfile.TarError, EOFError, zlib.error) as exc:
            raise ArchiveError(f"{archive}: corrupt or truncated {kind} archive ({exc})") from None
    return n


def _tar_link(tf: tarfile.TarFile, m: tarfile.TarInfo, parts, archive: Path, dest: Path, strip) -> None:
    if parts is None:
        raise ArchiveError(f"{archive}: refusing member {m.name!r}: the top folder is a link")
    target = _target(dest, parts, archive, m.name)
    if m.islnk():  # a hard link names another member: copy its data
        _member_parts(m.linkname, archive, strip)
        src = tf.extractfile(m)
        if src is None:
            raise ArchiveError(f"{archive}: refusing member {m.name!r}: a hard link to nothing")
        with src:
            _copy_member(src, target, archive, m.name)
        return
    link = m.linkname.replace("\\", "/")
    if link.startswith("/") or re.match(r"^[A-Za-z]:", link):
        raise ArchiveError(f"{archive}: refusing member {m.name!r}: a link to the absolute path {m.linkname!r}")
    rel = posixpath.normpath(posixpath.join(posixpath.dirname("/".join(parts)), link))
    if rel == ".." or rel.startswith("../"):
        raise ArchiveError(f"{archive}: refusing member {m.name!r}: a link to {m.linkname!r}, outside the folder")
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.exists() or target.is_symlink():
        raise ArchiveError(f"{archive}: refusing member {m.name!r}: a link over an existing file")
    os.symlink(link, target)
    if not _inside(target, dest):
        target.unlink()
        raise ArchiveError(f"{archive}: refusing member {m.name!r}: the link {m.linkname!r} leads outside the folder")


def _archive_kind(path: Path) -> str | None:
    name = path.name.lower()
    for suffix, kind in ((".zip", "zip"), (".tar.gz", "tar.gz"), (".tgz", "tgz"), (".tar", "tar")):
        if name.endswith(suffix):
            return kind
    return None


def _top_folders(archive: Path, kind: str) -> set[str]:
    """First path components of an archive's members ("" for a file at the top)."""
    try:
        if kind == "zip":
            with zipfile.ZipFile(archive) as zf:
                members = [(i.filename, i.is_dir()) for i in zf.infolist()]
        else:
            with tarfile.open(archive, "r:*") as tf:
                members = [(m.name, m.isdir()) for m in tf.getmembers()]
    except (zipfile.BadZipFile, tarfile.TarError, OSError, EOFError, zlib.error) as exc:
        raise _open_error(archive, kind, exc) from None
    tops = set()
    for name, is_dir in members:
        parts = [p for p in name.replace("\\", "/").split("/") if p not in ("", ".")]
        if parts:
            tops.add(parts[0] if len(parts) > 1 or is_dir else "")
    return tops


def _unpack_nested(folder: Path, patterns: Sequence[str]) -> None:
    """Unpack inner archives (7-Scenes ``seq-01.zip``) in place, each into the folder of its stem."""
    for pat in patterns:
        for inner in sorted(folder.glob(pat)):
            if not inner.is_file() or not _inside(inner, folder):
                continue
            kind = _archive_kind(inner)
            if kind is None:
                continue
            stem = re.sub(r"(\.tar\.gz|\.tgz|\.zip|\.tar)$", "", inner.name, flags=re.IGNORECASE)
            if _top_folders(inner, kind) == {stem}:
                safe_extract(inner, kind, inner.parent)  # members already lie in stem/
            else:
                (inner.parent / stem).mkdir(exist_ok=True)
                safe_extract(inner, kind, inner.parent / stem)
            inner.unlink()


# --------------------------------------------------------------------------------------------
# fetch
# --------------------------------------------------------------------------------------------


@dataclass
class FetchResult:
    """What :func:`fetch` produced.

    Attributes
    ----------
    entry : FetchEntry
    path : Path
        ``DIR``.
    sha256 : dict
        File name -> its SHA-256.
    verified : dict
        File name -> whether that hash was checked against an expected one.
    already : bool
        ``DIR`` held this dataset already; nothing was downloaded.
    """

    entry: FetchEntry
    path: Path
    sha256: dict[str, str]
    verified: dict[str, bool]
    already: bool = False

    @property
    def loader_root(self) -> Path:
        """The path to pass to the loader (``DIR / entry.root``)."""
        return self.path if self.entry.root == "." else self.path / self.entry.root

    def commands(self) -> tuple[str, str]:
        """``(data check command, convert command)`` for the fetched folder."""
        e, root = self.entry, shlex.quote(str(self.loader_root))
        check = [f"qguide data check {root} --format {e.format}"]
        out = self.path.parent / f"{self.path.name}-ref"
        conv = [f"qguide convert --from {e.format} {root} --to {shlex.quote(str(out))}"]
        opts = dict(e.options)
        for key, flag in (("rgb", "--rgb"), ("depth", "--depth")):
            if key in opts:
                v = shlex.quote(str(opts.pop(key)))
                check.append(f"{flag} {v}")
                conv.append(f"{flag} {v}")
        if "depth_scale" in opts:
            v = f"{float(opts.pop('depth_scale')):g}"
            check.append(f"--depth-scale {v}")
            conv.append(f"--source-depth-scale {v}")
        for k, v in opts.items():
            text = str(v).lower() if isinstance(v, bool) else str(v)
            check.append(f"-o {k}={shlex.quote(text)}")
            conv.append(f"-o {k}={shlex.quote(text)}")
        return " ".join(check), " ".join(conv)


def _read_marker(path: Path) -> dict | None:
    m = path / MARKER
    if not m.is_file():
        return None
    try:
        d = json.loads(m.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def fetch(
    name: str | FetchEntry,
    to: str | os.PathLike,
    *,
    url: str | None = None,
    mirror: str | None = None,
    sha256: str | Mapping[str, str] | None = None,
    progress: bool = True,
    timeout: float = 60.0,
    retries: int = 3,
    retry_wait: float = 1.0,
    echo: Callable[[str], None] = print,
) -> FetchResult:
    """Download, verify and unpack the dataset ``name`` into the new folder ``to``.

    Parameters
    ----------
    name : str or FetchEntry
        A key of :data:`FETCHABLE` (or an entry of your own).
    to : path-like
        The dataset folder to create (it must not exist, or be empty). If it holds this dataset
        from an earlier fetch, nothing is done.
    url, mirror : str, optional
        Override the URL(s): see :func:`resolve_urls`.
    sha256 : str or mapping, optional
        Expected hash (single-file entries) or ``{file name: hash}``; replaces the registry's.
    progress : bool
        Progress bars on stderr.
    timeout, retries, retry_wait
        Per-connection timeout (s); further resuming attempts after an interruption, and the
        pause between them.
    echo : callable
        Where the licence and the summary lines go (``print``).

    Returns
    -------
    FetchResult

    Raises
    ------
    ConfigError
        Unknown name, ``to`` exists and holds something else, bad ``url``/``sha256``.
    DataError
        Network errors and interrupted downloads (rerun to resume), :class:`ChecksumError`
        (the download is deleted), :class:`ArchiveError` (nothing is left behind).
    """
    entry = name if isinstance(name, FetchEntry) else get_entry(name)
    to = Path(to)
    urls = resolve_urls(entry, url=url, mirror=mirror)
    expected = _expected(entry, sha256)
    already = _already_fetched(entry, to, echo)
    if already is not None:
        return already
    if to.exists() and (not to.is_dir() or any(to.iterdir())):
        raise ConfigError(f"{to}: exists and is not empty; give a new folder to --to (the dataset is unpacked "
                          "into it)")
    echo(f"{entry.name}: {entry.description}")
    echo(f"licence: {entry.licence} <{entry.licence_url}>")
    echo("by downloading you accept these terms.")
    parent = to.parent
    parent.mkdir(parents=True, exist_ok=True)
    staging = parent / f".{to.name}.fetch"
    staging.mkdir(exist_ok=True)
    get = functools.partial(download, progress=progress, timeout=timeout, retries=retries, retry_wait=retry_wait)
    digests = _download_all(entry, urls, expected, staging, get, echo)
    _unpack_into(entry, urls, expected, digests, staging, to, echo)
    shutil.rmtree(staging, ignore_errors=True)
    result = FetchResult(entry, to, digests, {k: v is not None for k, v in expected.items()})
    check, conv = result.commands()
    n_ok = sum(result.verified.values())
    echo(f"fetched {entry.name} -> {to} (format {entry.format}; {len(digests)} file(s), {n_ok} verified by SHA-256)")
    echo(f"  check it:   {check}")
    echo(f"  convert it: {conv}")
    echo(f"licence: {entry.licence} <{entry.licence_url}>")
    return result


def _already_fetched(entry: FetchEntry, to: Path, echo: Callable[[str], None]) -> FetchResult | None:
    """The result of an earlier fetch of ``entry`` into ``to`` (its marker), or None when there is none.

    Raises ConfigError when ``to`` holds another fetched dataset.
    """
    marker = _read_marker(to) if to.is_dir() else None
    if marker is None:
        return None
    if marker.get("name") != entry.name:
        raise ConfigError(f"{to}: holds the fetched dataset {marker.get('name')!r}, not {entry.name}; "
                          "choose another --to folder")
    files = [f for f in marker.get("files") or [] if isinstance(f, dict) and "filename" in f]
    res = FetchResult(entry, to, {f["filename"]: str(f.get("sha256")) for f in files},
                      {f["filename"]: bool(f.get("verified")) for f in files}, already=True)
    echo(f"{entry.name}: already in {to} (fetched {marker.get('fetched_at', '?')}); nothing to do")
    return res


def _download_all(entry: FetchEntry, urls: Sequence[str], expected: Mapping[str, str | None], staging: Path,
                  get: Callable[..., str], echo: Callable[[str], None]) -> dict[str, str]:
    """Download (or reuse a complete earlier download of) every file of ``entry`` into ``staging``.

    Returns ``{file name: sha256}``. A checksum mismatch removes ``staging``; any other
    interruption leaves ``staging/<file>.part`` for the next run to resume.
    """
    digests: dict[str, str] = {}
    try:
        for res_, u in zip(entry.files, urls):
            want = expected[res_.filename]
            dest = staging / res_.filename
            if dest.is_file():  # complete from an earlier run that stopped while unpacking
                digest = sha256_file(dest)
                if want is not None and digest != want:
                    dest.unlink()
            if not dest.is_file():
                echo(f"downloading {u}")
                digest = get(u, dest, sha256=want, size=res_.size if want == res_.sha256 else None)
            digests[res_.filename] = digest
            if want is None:
                echo(f"sha256 {res_.filename}: {digest} (no published checksum to verify against; pin it with "
                     f"--sha256 {res_.filename}={digest})")
            else:
                echo(f"sha256 {res_.filename}: {digest} (verified)")
    except ChecksumError:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    except BaseException:  # an interrupted download stays in staging/<file>.part for the next run
        with contextlib.suppress(OSError):
            staging.rmdir()  # only if empty
        raise
    return digests


def _unpack_into(entry: FetchEntry, urls: Sequence[str], expected: Mapping[str, str | None],
                 digests: Mapping[str, str], staging: Path, to: Path, echo: Callable[[str], None]) -> None:
    """Unpack the downloads into a temporary sibling of ``to``, write the marker, then move it to ``to``.

    Nothing is left behind on failure; an :class:`ArchiveError` also removes the downloads.
    """
    tmp = Path(tempfile.mkdtemp(prefix=f".{to.name}.unpack-", dir=to.parent))
    try:
        for res_ in entry.files:
            if res_.archive != "plain":
                echo(f"unpacking {res_.filename}")
                safe_extract(staging / res_.filename, res_.archive, tmp, strip=res_.strip)
                _unpack_nested(tmp, res_.nested)
        for res_ in entry.files:
            if res_.archive == "plain":
                target = tmp / res_.filename
                if target.exists():
                    raise ArchiveError(f"{res_.filename}: also a member of an archive of {entry.name}")
                try:  # a hard link: the download stays in staging until DIR is in place
                    os.link(staging / res_.filename, target)
                except OSError:
                    shutil.copy2(staging / res_.filename, target)
        from qguide.core.atomic import write_json_atomic

        write_json_atomic(tmp / MARKER, _marker_record(entry, urls, expected, digests))
        if to.is_dir():
            to.rmdir()  # empty (checked above)
        os.replace(tmp, to)
    except ArchiveError:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(staging, ignore_errors=True)
        raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _marker_record(entry: FetchEntry, urls: Sequence[str], expected: Mapping[str, str | None],
                   digests: Mapping[str, str]) -> dict:
    """What the ``MARKER`` file records of a fetch: the entry, its format and options, the files, their hashes."""
    return {
        "name": entry.name,
        "format": entry.format,
        "root": entry.root,
        "options": dict(entry.options),
        "licence": entry.licence,
        "licence_url": entry.licence_url,
        "fetched_at": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "files": [{"filename": r.filename, "url": u, "sha256": digests[r.filename],
                   "verified": expected[r.filename] is not None} for r, u in zip(entry.files, urls)],
    }
