"""File names for frame artifacts: unique, reversible, safe on every filesystem.

A frame's artifacts (Q map, Q-hat, patterns) are stored under a name derived from the frame's
name by :func:`artifact_name`. The mapping keeps ASCII letters, digits, ``-``, ``_`` and ``.``
(not leading) and percent-encodes every other character's UTF-8 bytes, so two distinct frame
names never share a file name and :func:`frame_name` recovers the original. Names differing only
in letter case stay distinct strings but would share a file on a case-insensitive filesystem
(macOS, Windows): :func:`check_unique` reports such pairs (and any other collision) as a
one-line error naming both frames.
"""

from __future__ import annotations

import hashlib
import re
from typing import Iterable

from qguide.core.errors import DataError

_KEEP = re.compile(r"[A-Za-z0-9_.\-]")
#: longest file stem written (bytes); longer encodings end in a hash of the full name
MAX_STEM = 200


def artifact_name(name: str) -> str:
    """The file stem for frame ``name`` (percent-encoding, reversible below :data:`MAX_STEM`).

    Examples
    --------
    >>> artifact_name("seq01_000123")
    'seq01_000123'
    >>> artifact_name("帧一")
    '%E5%B8%A7%E4%B8%80'
    >>> artifact_name("../x")
    '%2E.%2Fx'
    """
    s = str(name)
    if not s:
        return "%"  # the empty name
    out = []
    for i, ch in enumerate(s):
        if _KEEP.fullmatch(ch) and not (i == 0 and ch == "."):
            out.append(ch)
        else:
            out.append("".join(f"%{b:02X}" for b in ch.encode("utf-8", "surrogatepass")))
    stem = "".join(out)
    if len(stem) > MAX_STEM:
        digest = hashlib.sha256(s.encode("utf-8", "surrogatepass")).hexdigest()[:16]
        stem = stem[: MAX_STEM - 18] + "~~" + digest
    return stem


def frame_name(stem: str) -> str:
    """Invert :func:`artifact_name` (for stems below :data:`MAX_STEM`)."""
    if stem == "%":
        return ""
    data = bytearray()
    i = 0
    while i < len(stem):
        if stem[i] == "%":
            data += bytes([int(stem[i + 1:i + 3], 16)])
            i += 3
        else:
            data += stem[i].encode("ascii")
            i += 1
    return data.decode("utf-8", "surrogatepass")


def check_unique(names: Iterable[str], where: str = "dataset") -> None:
    """Raise :class:`DataError` when two frames would share an artifact file.

    Compared case-insensitively, so a run folder moved to macOS or Windows holds the same files.
    """
    seen: dict[str, str] = {}
    for n in names:
        key = artifact_name(n).lower()
        if key in seen and seen[key] != n:
            raise DataError(f"{where}: frames {seen[key]!r} and {n!r} would share the artifact file "
                            f"{artifact_name(n)!r} (names must differ in more than letter case)")
        seen[key] = n
