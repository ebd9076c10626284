"""The datasets of a run: ``data.sources``, each with its own format, depth scale and split.

A run names its data by one list. One source is a list of one; the default is the embedded
synthetic generator, whose ``options`` are :class:`qguide.data.synthetic.SyntheticOptions`::

    [data]
    sources = [{format = "synthetic", options = {frames = 8, width = 64, height = 48}}]

A dataset on disk names its format and folder (``--set data.sources.0.root=DIR`` sets one key of
the first source)::

    [data]
    sources = [{format = "7scenes", root = "../shared/data/7scenes-redkitchen", max_frames = [300, 50, 50]}]

A run learns from more than one room when the list holds several::

    [data]
    resize = [160, 120]
    sources = [
      {format = "7scenes", root = "../shared/data/7scenes-redkitchen", name = "kitchen", max_frames = [300, 50, 50]},
      {format = "tum", root = "../shared/data/rgbd_dataset_freiburg1_rpy", name = "tum_rpy"},
    ]

The keys of a source are declared once, in :class:`Source`: ``format`` (``synthetic``,
``reference`` or a registered format: ``7scenes``, ``tum``, ...), ``root``, and optionally
``name``, ``depth_scale`` (the stored depth value per metre; default the format's, or what the
folder's ``layout.json`` records), ``split_preset`` (the format's split preset), ``max_frames``
(``[train, validation, test]`` caps, 0 = none, spread evenly in time) and ``options`` (a table of
further format options, e.g. ``{fractions = [0.8, 0.1, 0.1]}``). With several sources (or one
with a ``name``) every split of the run is the concatenation of the sources' splits, in the
listed order, each frame named ``<name>_<its own name>`` (``name`` defaults to the root folder's
name) so that names stay unique; one source without a ``name`` keeps its frames' own names.
The synthetic source is a run's only source (its frames are generated into the run folder).
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from qguide.core.errors import ConfigError, DataError
from qguide.core.settings import coerce, setting
from qguide.data.datasets import SPLITS
from qguide.data.frame import Frame

__all__ = ["SOURCE_KEYS", "ConcatFrames", "Source", "check_sources", "open_sources", "single_source",
           "sources_description"]


@dataclass(frozen=True)
class Source:
    """One item of ``data.sources`` (module docstring): every key it may hold, declared once."""

    format: str = setting("synthetic", "synthetic | reference | a format name (7scenes, kitti, ...)")
    root: str = setting("", "dataset folder (not used for synthetic)")
    name: str = setting("", "prefix of its frame names (default: none for one source, its root folder's name "
                            "for several)")
    depth_scale: float | None = setting(None, "stored depth value per metre (default: the folder's layout.json, "
                                              "else the format's)", gt=0, le=1e9)
    split_preset: str | None = setting(None, "the format's split preset (default: the format's)")
    max_frames: list = setting([], "optional [train, validation, test] caps on frames per split (0 = no cap)",
                               items=(0, 10_000_000, 3))
    options: dict = setting({}, "the source's own options, checked by the source: synthetic {frames, width, "
                                "height, seed} (qguide.data.synthetic.SyntheticOptions), a format's "
                                "(qguide.data.formats)", table=None)


#: the keys a ``data.sources`` entry may hold
SOURCE_KEYS = tuple(f.name for f in dataclasses.fields(Source))
#: the synthetic source's options (:class:`qguide.data.synthetic.SyntheticOptions`), which no format takes
_SYNTHETIC_OPTIONS = frozenset(("frames", "width", "height", "seed"))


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


def single_source(sources) -> dict | None:
    """The one source of a run whose frames keep their own names (one entry, no ``name``), else None."""
    return dict(sources[0]) if len(sources) == 1 and not sources[0].get("name") else None


def _check_options(src: Mapping, where: str) -> None:
    """A source's ``options``: the synthetic generator's checked by it; a format's by the format when
    opened, but never the synthetic ones (typically a preset's frames kept after ``--set`` of a format)."""
    opts = src.get("options", {})
    if src["format"] == "synthetic":
        from qguide.data.synthetic.options import synthetic_options

        synthetic_options(opts, f"{where}.options")
    elif opts and (src["format"] == "reference" or set(opts) & _SYNTHETIC_OPTIONS):
        raise ConfigError(f"{where}.options: {', '.join(sorted(opts))}: not options of the {src['format']} source "
                          f"({'it takes none' if src['format'] == 'reference' else 'the synthetic source takes those'}"
                          f"); clear them with --set '{where.replace('[', '.').rstrip(']')}.options={{}}'")


def _check_entry(src, where: str) -> dict:
    """One entry, each key checked against :class:`Source` (one line naming it)."""
    from qguide.data.formats import FORMATS

    if not isinstance(src, Mapping):
        raise ConfigError(f"{where} must be a table with format and root, got {src!r}")
    for k in src:
        if k not in SOURCE_KEYS:
            hint = difflib.get_close_matches(str(k), SOURCE_KEYS, n=1)
            raise ConfigError(f"{where}: unknown key {k!r}" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                              + f"; known: {', '.join(SOURCE_KEYS)}")
    out = {k: coerce(Source, k, v, f"{where}.{k}") for k, v in src.items()}
    fmt = out.setdefault("format", "synthetic")
    if fmt != "synthetic" and fmt not in FORMATS:
        hint = difflib.get_close_matches(str(fmt), ["synthetic", *FORMATS], n=1)
        raise ConfigError(f"{where}.format: unknown format {fmt!r}; known: synthetic, {', '.join(FORMATS)}"
                          + (f" (did you mean {hint[0]!r}?)" if hint else ""))
    if fmt != "synthetic" and not out.get("root"):
        raise ConfigError(f"{where}.root: required (the dataset folder) for format {fmt!r}, got {out.get('root')!r}")
    _check_options(out, where)
    return out


def check_sources(sources, key: str = "data.sources") -> list[dict]:
    """Validate ``data.sources`` (one line naming the entry and the problem); returns them as dicts."""
    if not isinstance(sources, list) or not sources:
        raise ConfigError(f"{key} must be a list of at least one table {{format, root, ...}}, got {sources!r}")
    out, names = [], set()
    for i, src in enumerate(sources):
        where = f"{key}[{i}]"
        entry = _check_entry(src, where)
        if entry["format"] == "synthetic" and len(sources) > 1:
            raise ConfigError(f"{where}.format: the synthetic source is a run's only source (its frames are "
                              "generated into the run folder)")
        name = _source_name(entry) if entry.get("root") or entry.get("name") else ""
        if name in names:
            raise ConfigError(f"{where}.name: {name!r} names two sources; give each a distinct name")
        names.add(name)
        out.append(entry)
    return out


def open_source(src: Mapping) -> dict[str, Sequence[Frame]]:
    """``{split: frames}`` of one source on disk (a format's, or the reference layout), capped by its
    ``max_frames``; ``depth_scale`` / ``split_preset`` / ``options`` go to the format as they are given."""
    from qguide.data.formats import open_dataset
    from qguide.data.resize import evenly

    given = {k: src[k] for k in ("depth_scale", "split_preset") if src.get(k) is not None}
    if src["format"] == "reference":
        from qguide.data.datasets import load_reference_split

        dsets = {s: load_reference_split(src["root"], s, depth_scale=given.get("depth_scale"),
                                         scale_name="data.sources.depth_scale") for s in SPLITS}
    else:
        dsets = open_dataset(src["format"], src["root"], **given, **dict(src.get("options", {})))
    caps = src.get("max_frames", [])
    for i, s in enumerate(SPLITS):
        if s in dsets and caps and caps[i] and len(dsets[s]) > caps[i]:
            dsets[s] = evenly(dsets[s], int(caps[i]))
    return dsets


def open_sources(sources) -> dict[str, Sequence[Frame]]:
    """``{split: frames}`` of every source together (module docstring).

    Raises
    ------
    ConfigError
        A bad entry (:func:`check_sources`).
    DataError
        A source that cannot be read, or a split that no source has frames in.
    """
    sources = check_sources(sources)
    one = single_source(sources)
    if one is not None:
        dsets = open_source(one)
        for s in SPLITS:
            if s not in dsets:
                raise DataError(f"{one['root']}: format {one['format']!r} gives no {s!r} split")
        return dsets
    parts: dict[str, list] = {s: [] for s in SPLITS}
    for src in sources:
        for s, frames in open_source(src).items():
            if len(frames):
                parts[s].append((_source_name(src), frames))
    for s in SPLITS:
        if not parts[s]:
            raise DataError(f"data.sources: no source has frames in the {s!r} split")
    return {s: ConcatFrames(p) for s, p in parts.items()}


def sources_description(sources) -> str:
    """One line naming the sources: ``7scenes at ROOT``, or ``kitchen (7scenes at ROOT) + tum_rpy (tum at ROOT)``."""
    one = single_source(sources)
    if one is not None:
        return f"{one['format']} at {one.get('root', '')}"
    return " + ".join(f"{_source_name(s)} ({s['format']} at {s['root']})" for s in sources)
