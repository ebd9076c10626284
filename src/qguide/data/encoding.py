"""The one record of how a dataset in the reference layout stores depth: ``ROOT/layout.json``.

Whatever writes a reference-layout dataset (``qguide convert``, ``qguide synth``, the pipeline's
data stage) records the depth scale (stored value per metre) and the codes meaning "no return"
there, and whether the writing finished::

    {"format": "reference", "depth_scale": 1000.0, "invalid_values": [0], "complete": true,
     "written_by": "convert"}

Every reader (:func:`qguide.data.load_reference_split` and through it ``data check``,
``simulate``, ``run``, ``sweep``, ``qmaps``, ``train``) takes the encoding from this record
(:func:`resolve_encoding`); a depth scale or invalid codes given by the caller that contradict it
are an error naming both, never a silent re-reading of the files. A record whose ``complete`` is
false (a conversion that was interrupted or failed) makes every reader refuse the dataset until
the conversion is run again to the end. A folder without ``layout.json`` (made by hand, or by an
older qguide) is read with the caller's encoding or the reference default (metres x 256, 0 = none).

A dataset fetched in its native layout (``qguide data fetch``) has its record in the fetch marker
``DIR/.qguide-fetch.json`` (format and options); :func:`fetched_options` gives every reader of
that format (``data check``, ``convert``, ``open_dataset``) its recorded depth scale and invalid
codes, and refuses options that contradict them.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from qguide.core.errors import ConfigError, DataError

__all__ = ["ENCODING_FILE", "Encoding", "begin_encoding", "check_scale", "fetched_options", "finish_encoding",
           "read_encoding", "resolve_encoding"]

#: the record's file name under the dataset root
ENCODING_FILE = "layout.json"


@dataclass(frozen=True)
class Encoding:
    """How depth is stored: ``value / depth_scale`` metres, ``invalid_values`` = no return.

    ``recorded`` tells whether it came from the dataset's ``layout.json`` (else from the caller
    or the default); ``written_by`` names the writer when recorded.
    """

    depth_scale: float
    invalid_values: tuple[int, ...]
    recorded: bool = False
    written_by: str = ""


def check_scale(v, what: str) -> float:
    """``v`` as a finite depth scale > 0 (stored value per metre), or a ConfigError naming ``what``."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"{what} must be a number > 0 (stored depth value per metre), got {v!r}") from None
    if not math.isfinite(f) or f <= 0:
        raise ConfigError(f"{what} must be a finite number > 0 (stored depth value per metre), got {v!r}")
    return f


def _check_codes(v, what: str) -> tuple[int, ...]:
    try:
        codes = tuple(int(c) for c in v)
    except (TypeError, ValueError):
        raise ConfigError(f"{what} must be integer codes in [0, 65535] such as 0,65535, got {v!r}") from None
    if any(not 0 <= c <= 65535 for c in codes):
        raise ConfigError(f"{what} must be integer codes in [0, 65535], got {list(codes)}")
    return codes


def read_encoding(root) -> dict | None:
    """The raw record of ``ROOT/layout.json`` (None when there is none).

    Raises
    ------
    DataError
        The record is unreadable, or is not a JSON object.
    """
    from qguide.core.atomic import read_json

    path = Path(root) / ENCODING_FILE
    if not path.is_file():
        return None
    d = read_json(path)
    if not isinstance(d, dict):
        raise DataError(f"{path}: expected a JSON object (the dataset's encoding record)")
    return d


def resolve_encoding(root, depth_scale=None, invalid_values: Iterable[int] | None = None,
                     scale_name: str = "depth_scale", default_scale: float = 256.0) -> Encoding:
    """The encoding every reader of ``root`` uses: the record's, checked against the caller's.

    Parameters
    ----------
    root : path
        Dataset root in the reference layout.
    depth_scale : float, optional
        What the caller was told (a flag or a configuration key); None: take the record's.
    invalid_values : iterable of int, optional
        Likewise for the no-return codes.
    scale_name : str
        How the caller's depth scale is named in messages (``--depth-scale``, ``data.sources[0].depth_scale``).
    default_scale : float
        Used when neither the record nor the caller gives a scale.

    Returns
    -------
    Encoding

    Raises
    ------
    DataError
        The record says the writing did not finish (an interrupted or failed conversion), or it
        holds no valid depth scale.
    ConfigError
        The caller's depth scale or invalid codes contradict the record.
    """
    root = Path(root)
    rec = read_encoding(root)
    path = root / ENCODING_FILE
    if rec is None:
        scale = default_scale if depth_scale is None else check_scale(depth_scale, scale_name)
        codes = (0,) if invalid_values is None else _check_codes(invalid_values, "invalid_values")
        return Encoding(scale, codes)
    if rec.get("complete", True) is not True:
        writer = rec.get("written_by", "convert")
        raise DataError(f"{root}: an unfinished {writer} (layout.json records complete: false); run the same "
                        f"qguide {writer} command again to complete it before using the dataset")
    rec_scale = check_scale(rec.get("depth_scale", default_scale), f"{path}: depth_scale")
    rec_codes = _check_codes(rec.get("invalid_values", [0]), f"{path}: invalid_values")
    writer = str(rec.get("written_by", "convert"))
    if depth_scale is not None and check_scale(depth_scale, scale_name) != rec_scale:
        raise ConfigError(f"{scale_name} {float(depth_scale):g} contradicts {path} (depth scale {rec_scale:g}, "
                          f"recorded by {writer}); omit {scale_name} to read the dataset as recorded")
    if invalid_values is not None and set(_check_codes(invalid_values, "invalid_values")) != set(rec_codes):
        raise ConfigError(f"invalid codes {','.join(map(str, invalid_values))} contradict {path} (invalid_values "
                          f"{','.join(map(str, rec_codes))}, recorded by {writer}); omit them to read it as recorded")
    return Encoding(rec_scale, rec_codes, recorded=True, written_by=writer)


def begin_encoding(root, depth_scale: float, invalid_values: Iterable[int] = (0,), written_by: str = "convert",
                   **extra) -> dict:
    """Record ``root``'s encoding as *incomplete* before any frame is written; returns the record.

    A later :func:`finish_encoding` marks it complete. Until then every reader refuses the
    dataset (:func:`resolve_encoding`).
    """
    from qguide.core.atomic import write_json_atomic

    rec = {"format": "reference", "depth_scale": check_scale(depth_scale, "depth_scale"),
           "invalid_values": list(_check_codes(invalid_values, "invalid_values")), **extra,
           "written_by": written_by, "complete": False}
    try:
        os.makedirs(root, exist_ok=True)
    except OSError as exc:  # a file where a folder is needed, a read-only disk: one line naming the path
        from qguide.core.atomic import _write_error

        raise _write_error(Path(root) / ENCODING_FILE, exc) from None
    write_json_atomic(Path(root) / ENCODING_FILE, rec)
    return rec


def finish_encoding(root, record: dict) -> None:
    """Mark the record written by :func:`begin_encoding` complete (atomically)."""
    from qguide.core.atomic import write_json_atomic

    write_json_atomic(Path(root) / ENCODING_FILE, {**record, "complete": True})


#: the format options that say how depth is stored
_ENCODING_OPTIONS = ("depth_scale", "invalid_values")


def _codes_set(v):
    try:
        return frozenset(int(c) for c in (str(v).split(",") if isinstance(v, (str, int)) else v))
    except (TypeError, ValueError):
        return v


def fetched_options(fmt: str, root, options: dict) -> dict:
    """``options`` with the depth encoding that ``qguide data fetch`` recorded for ``root``.

    The fetch marker of ``root`` (or of its parent, when the loader root is a sub-folder of the
    fetched folder) is used when it records the same format; a recorded ``depth_scale`` or
    ``invalid_values`` fills an option not given, and a given one that differs is an error.

    Raises
    ------
    ConfigError
        A given encoding option contradicts the fetch record.
    """
    import json

    from qguide.data.fetch import MARKER

    root = Path(root)
    for base in (root, root.parent):
        marker = base / MARKER
        if not marker.is_file():
            continue
        try:
            rec = json.loads(marker.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return options
        if not isinstance(rec, dict) or rec.get("format") != fmt or (base / str(rec.get("root", "."))).resolve() \
                != root.resolve():
            return options
        out = dict(options)
        for key in _ENCODING_OPTIONS:
            if key not in (rec.get("options") or {}):
                continue
            want = rec["options"][key]
            if out.get(key) is None:
                out[key] = want
            elif (float(out[key]) != float(want)) if key == "depth_scale" else (_codes_set(out[key]) != _codes_set(want)):
                raise ConfigError(f"{key} {out[key]} contradicts {marker} ({key} {want}, recorded by qguide data "
                                  f"fetch for format {fmt}); omit it to read the dataset as recorded")
        return out
    return options
