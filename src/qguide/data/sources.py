"""Several datasets as one: ``data.sources``, each with its own format, depth scale and split.

A run learns from more than one room when ``data.sources`` lists them::

    [data]
    resize = [160, 120]
    sources = [
      {format = "7scenes", root = "../shared/data/7scenes-redkitchen", name = "kitchen", max_frames = [300, 50, 50]},
      {format = "tum", root = "../shared/data/rgbd_dataset_freiburg1_rpy", name = "tum_rpy"},
    ]

Keys of a source: ``format`` (a registered format: ``reference``, ``7scenes``, ``tum``, ...), ``root``, and optionally
``name`` (prefix of its frame names, default the root folder's name), ``depth_scale`` (the stored
depth value per metre; default the format's), ``split_preset`` (the format's split preset),
``max_frames`` (``[train, validation, test]`` caps, 0 = none, spread evenly in time) and
``options`` (a table of further format options, e.g. ``{fractions = [0.8, 0.1, 0.1]}``). Every
split of the run is the concatenation of the sources' splits, in the listed order, each frame
named ``<name>_<its own name>`` so that names stay unique.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping, Sequence
from pathlib import Path

from qguide.data.datasets import SPLITS
from qguide.data.frame import Frame
from qguide.core.errors import ConfigError, DataError

__all__ = ["SOURCE_KEYS", "ConcatFrames", "check_sources", "open_sources", "sources_description"]

#: the keys a ``data.sources`` entry may hold
SOURCE_KEYS = ("format", "root", "name", "depth_scale", "split_preset", "max_frames", "options")


class ConcatFrames(Sequence):
    """Frames of several sequences one after another, each renamed ``<prefix>_<name>`` (lazy)."""

    def __init__(self, parts: Sequence[tuple[str, Sequence[Frame]]]):
        self.parts = list(parts)
        self._starts = []
        n = 0
        for _, seq in self.parts:
            self._starts.append(n)
            n += len(seq)
        self._len = n

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        k = max(j for j, s in enumerate(self._starts) if s <= i)
        prefix, seq = self.parts[k]
        f = seq[i - self._starts[k]]
        return Frame(rgb=f.rgb, depth=f.depth, name=f"{prefix}_{f.name}")


def _source_name(src: Mapping) -> str:
    return str(src.get("name") or Path(str(src["root"])).name)


def check_sources(sources, key: str = "data.sources") -> list[dict]:
    """Validate ``data.sources`` (one line naming the entry and the problem); returns them as dicts."""
    from qguide.data.formats import FORMATS

    if not isinstance(sources, list):
        raise ConfigError(f"{key} must be a list of tables, got {sources!r}")
    out, names = [], set()
    for i, src in enumerate(sources):
        where = f"{key}[{i}]"
        if not isinstance(src, Mapping):
            raise ConfigError(f"{where} must be a table with format and root, got {src!r}")
        for k in src:
            if k not in SOURCE_KEYS:
                hint = difflib.get_close_matches(str(k), SOURCE_KEYS, n=1)
                raise ConfigError(f"{where}: unknown key {k!r}" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                                  + f"; known: {', '.join(SOURCE_KEYS)}")
        fmt, root = src.get("format"), src.get("root")
        if fmt not in FORMATS:
            raise ConfigError(f"{where}.format: unknown format {fmt!r}; known: {', '.join(FORMATS)}")
        if not isinstance(root, str) or not root:
            raise ConfigError(f"{where}.root: required (the dataset folder), got {root!r}")
        ds = src.get("depth_scale")
        if ds is not None and (isinstance(ds, bool) or not isinstance(ds, (int, float)) or not ds > 0):
            raise ConfigError(f"{where}.depth_scale must be a number > 0, got {ds!r}")
        caps = src.get("max_frames", [])
        if not isinstance(caps, list) or len(caps) not in (0, 3) or \
                any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in caps):
            raise ConfigError(f"{where}.max_frames must be [train, validation, test] counts >= 0, got {caps!r}")
        if not isinstance(src.get("options", {}), Mapping):
            raise ConfigError(f"{where}.options must be a table of format options, got {src.get('options')!r}")
        name = _source_name(src)
        if name in names:
            raise ConfigError(f"{where}.name: {name!r} names two sources; give each a distinct name")
        names.add(name)
        out.append(dict(src))
    return out


def _open_one(src: Mapping) -> dict[str, Sequence[Frame]]:
    from qguide.data.formats import open_dataset
    from qguide.data.resize import evenly

    dsets = open_dataset(src["format"], src["root"], depth_scale=src.get("depth_scale"),
                         split_preset=src.get("split_preset"), **dict(src.get("options", {})))
    caps = src.get("max_frames", [])
    for i, s in enumerate(SPLITS):
        if s in dsets and caps and caps[i] and len(dsets[s]) > caps[i]:
            dsets[s] = evenly(dsets[s], int(caps[i]))
    return dsets


def open_sources(sources) -> dict[str, ConcatFrames]:
    """``{split: frames}`` of every source together (module docstring).

    Raises
    ------
    ConfigError
        A bad entry (:func:`check_sources`).
    DataError
        A source that cannot be read, or a split that no source has frames in.
    """
    parts: dict[str, list] = {s: [] for s in SPLITS}
    for src in check_sources(sources):
        for s, frames in _open_one(src).items():
            if len(frames):
                parts[s].append((_source_name(src), frames))
    for s in SPLITS:
        if not parts[s]:
            raise DataError(f"data.sources: no source has frames in the {s!r} split")
    return {s: ConcatFrames(p) for s, p in parts.items()}


def sources_description(sources) -> str:
    """One line naming every source: ``kitchen (7scenes at ROOT) + tum_rpy (tum at ROOT)``."""
    return " + ".join(f"{_source_name(s)} ({s['format']} at {s['root']})" for s in sources)
