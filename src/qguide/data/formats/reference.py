"""The reference layout ``ROOT/{train,validation,test}/{RGB,GT}/<name>.png`` (what ``convert`` writes)."""

from __future__ import annotations

from typing import Sequence

from qguide.data.datasets import SPLITS, load_reference_split
from qguide.data.formats.dataset_format import Format, Intrinsics, _make, register_format
from qguide.data.frame import Frame
from qguide.core.errors import DataError


@register_format
class ReferenceFormat(Format):
    """The reference layout ``ROOT/{train,validation,test}/{RGB,GT}/<name>.png``.

    GT is uint16, value = metres x ``depth_scale`` (default 256), 0 = no ground truth. Intrinsics
    are read from ``ROOT/intrinsics.json`` (``{"fx":..,"fy":..,"cx":..,"cy":..}``, written by
    :func:`qguide.data.convert.convert_dataset`) when present.
    """

    name = "reference"
    summary = "ROOT/{train,validation,test}/{RGB,GT}/<name>.png, uint16 metres x 256"

    def load(self, root, depth_scale=None, split_preset=None, strict=True, invalid_values=None):
        from qguide.data.encoding import resolve_encoding

        self._preset(split_preset)
        enc = resolve_encoding(root, None if depth_scale is None else self._scale(depth_scale), invalid_values,
                               "depth_scale", self.default_depth_scale)  # ROOT/layout.json's record first
        scale, invalid_values = enc.depth_scale, enc.invalid_values
        intr = None
        ij = root / "intrinsics.json"
        if ij.is_file():
            from qguide.core.atomic import read_json

            d = read_json(ij)
            try:
                intr = Intrinsics(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]))
            except (KeyError, TypeError, ValueError):
                raise DataError(f"{ij}: expected keys fx, fy, cx, cy with numbers") from None
        present = [s for s in SPLITS if (root / s).is_dir()]
        if not present:
            raise DataError(f"{root}: no split folders ({', '.join(SPLITS)}) found (expected ROOT/SPLIT/RGB and ROOT/SPLIT/GT)")
        out: dict[str, Sequence[Frame]] = {}
        problems: list[str] = []
        for s in present:
            try:
                ds = load_reference_split(root, s, scale, tuple(invalid_values), allow_unpaired=not strict)
            except DataError as exc:
                if strict:
                    raise
                problems.append(str(exc))
                continue
            out[s] = _make(ds.files, scale, invalid_values, intr, ds.description)
        return out, problems
