"""Native-layout loaders for the RGB-D datasets the field uses, one module per format, behind one registry.

``open_dataset(fmt, root, split=None, **options)`` returns ``{split name: dataset}`` for the
splits ``train`` / ``validation`` / ``test`` (only the ones that hold frames; a single one when
``split`` is given). Every dataset is a lazy ``Sequence[Frame]`` (frames are read when indexed)
with ``names``, ``intrinsics`` (an :class:`Intrinsics` ``(fx, fy, cx, cy)`` in pixels, or
``None``), ``semi_dense`` and ``description``.

Formats (``FORMATS``; see ``docs/datasets.md`` for layouts and download pointers):

=========  ==========================================================  ===============================
name       native layout                                               depth encoding (default scale)
=========  ==========================================================  ===============================
reference  ``ROOT/{train,validation,test}/{RGB,GT}/<name>.png``        uint16, metres x 256
synthia    ``SYNTHIA-SEQS-XX-SUMMER/{RGB,Depth}/Stereo_Left/...``      16-bit, cm, first channel
kitti      ``data_depth_annotated/{train,val}/<drive>/...``            uint16, metres x 256, 0 = no GT
vkitti2    ``SceneXX/<variation>/frames/{rgb,depth}/Camera_N/``        uint16, cm, 65535 = sky
nyuv2      ``nyu_depth_v2_labeled.mat`` (HDF5)                         float metres
tum        ``rgb.txt`` + ``depth.txt`` (timestamps)                    uint16, metres x 5000
7scenes    ``frame-NNNNNN.color.jpg`` + ``frame-NNNNNN.depth.png``     uint16, mm, 0/65535 = none
folder     two globs (default ``rgb/*``, ``depth/*``), paired by name  uint16 / depth_scale (1000: mm)
=========  ==========================================================  ===============================

Options common to every format: ``depth_scale`` (stored value per metre; overrides the format's
convention), ``split_preset`` (format-specific, see each loader) and ``strict`` (default True:
a missing partner file raises :class:`~qguide.core.errors.DataError`; False skips the frame and
records the problem, which ``qguide data check`` uses to list every problem at once).

Adding a format is one module in this package: a :class:`Format` subclass decorated with
:func:`register_format` (see :mod:`qguide.data.formats.dataset_format`). Every module here whose name
does not start with ``_`` is imported with the package, the built-in ones first in the order
of the table above, then the others by name.
"""

from __future__ import annotations

import importlib
import pkgutil
from typing import Iterable

from qguide.data.formats.dataset_format import (
    FORMATS,
    Format,
    Intrinsics,
    NativeDataset,
    get_format,
    open_dataset,
    register_format,
    split_by_fractions,
)
from qguide.data.io import read_png_array

#: the modules of the built-in formats, imported first so that :data:`FORMATS` keeps this order
BUILTIN_MODULES = ("reference", "synthia", "kitti", "vkitti2", "nyuv2", "tum", "sevenscenes", "folder")


def import_format_modules(paths: Iterable[str] | None = None) -> list[str]:
    """Import every format module of this package (``paths``: its ``__path__`` by default).

    Returns the names of the modules imported, built-in ones first; importing a module runs its
    :func:`register_format` decorators. Modules named ``_*`` and ``dataset_format`` are not formats.
    """
    found = sorted(m.name for m in pkgutil.iter_modules(list(paths or __path__)) if not m.ispkg)
    others = [n for n in found if n not in BUILTIN_MODULES and n != "dataset_format" and not n.startswith("_")]
    names = [n for n in BUILTIN_MODULES if n in found] + others
    for name in names:
        importlib.import_module(f"{__name__}.{name}")
    return names


import_format_modules()

from qguide.data.formats.folder import FolderFormat  # noqa: E402
from qguide.data.formats.nyuv2 import H5Dataset  # noqa: E402
from qguide.data.formats.synthia import read_synthia_depth  # noqa: E402
from qguide.data.formats.tum import associate  # noqa: E402

__all__ = [
    "BUILTIN_MODULES",
    "FORMATS",
    "FolderFormat",
    "Format",
    "H5Dataset",
    "Intrinsics",
    "NativeDataset",
    "associate",
    "get_format",
    "import_format_modules",
    "open_dataset",
    "read_png_array",
    "read_synthia_depth",
    "register_format",
    "split_by_fractions",
]
