"""The ``folder`` format's helpers under their former import path.

The format itself lives in :mod:`qguide.data.formats.folder`; this module re-exports its
public functions so that ``from qguide.data.folder import parse_range`` keeps working.
"""

from __future__ import annotations

from qguide.data.formats.folder import (
    DEFAULT_FRACTIONS,
    FolderFormat,
    glob_regex,
    load_folder,
    match_files,
    natural_key,
    parse_range,
    split_frames,
)

__all__ = [
    "DEFAULT_FRACTIONS",
    "FolderFormat",
    "glob_regex",
    "load_folder",
    "match_files",
    "natural_key",
    "parse_range",
    "split_frames",
]
