"""The dataset-format registry: one module per format, and a new format added as one module.

Issue 28 asks that adding a dataset format be one new module. Before the split, a format was a
class in ``qguide/data/formats.py`` plus an entry in its ``FORMATS`` tuple and its docstring
table (1 file, 3 places); now it is one module with a ``@register_format`` class, found by
:func:`qguide.data.formats.import_format_modules`. These tests add such a module (written to
``tmp_path``) and read, convert, check and mix a tiny dataset with it through the public paths.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import textwrap

import numpy as np
import pytest
from PIL import Image

import qguide.data.formats as formats
from qguide.cli.data_commands import register
from qguide.data.check import check_dataset
from qguide.data.formats import FORMATS, Format, get_format, open_dataset, register_format
from qguide.data.sources import open_sources
from qguide.core.errors import ConfigError

H, W = 6, 8

#: a complete format module, as a newcomer would write it: ROOT/<name>.rgb.png + ROOT/<name>.mm.png
PLUGIN = textwrap.dedent('''
    """Toy format: ROOT/<name>.rgb.png beside ROOT/<name>.mm.png (uint16 millimetres)."""

    from qguide.data.datasets import FrameFiles
    from qguide.data.formats import Format, NativeDataset, register_format, split_by_fractions


    @register_format
    class ToyMmFormat(Format):
        name = "toymm"
        summary = "ROOT/<name>.rgb.png + ROOT/<name>.mm.png, uint16 mm"
        default_depth_scale = 1000.0

        def load(self, root, depth_scale=None, split_preset=None, strict=True, fractions=(0.5, 0.25, 0.25)):
            self._preset(split_preset)
            scale = self._scale(depth_scale)
            problems, files = [], []
            for rgb in sorted(root.glob("*.rgb.png")):
                key = rgb.name[: -len(".rgb.png")]
                depth = root / f"{key}.mm.png"
                if depth.is_file():
                    files.append(FrameFiles(key, rgb, depth))
                else:
                    problems.append(f"{rgb}: RGB without a depth file (expected {depth})")
            parts = split_by_fractions(files, tuple(float(f) for f in fractions))
            out = {s: NativeDataset(f, scale, (0,), f"{root} [toymm {s}]") for s, f in parts.items() if f}
            return out, problems
''')


def _write_toy_dataset(root, n: int = 4) -> dict[str, np.ndarray]:
    """``n`` frames of the toy layout; returns the depth in metres by frame name."""
    root.mkdir(parents=True)
    rng = np.random.default_rng(3)
    depths = {}
    for i in range(n):
        key = f"f{i}"
        Image.fromarray(rng.integers(0, 256, (H, W, 3), dtype=np.uint8)).save(root / f"{key}.rgb.png")
        mm = rng.integers(1, 60000, (H, W)).astype(np.uint16)
        mm[0, 0] = 0  # no return
        Image.fromarray(mm).save(root / f"{key}.mm.png")
        depths[key] = (mm.astype(np.float64) / 1000.0).astype(np.float32)
    return depths


@pytest.fixture
def toy_plugin(tmp_path, monkeypatch):
    """The toy format module in a folder of its own, put on the package's search path."""
    plugdir = tmp_path / "plugins"
    plugdir.mkdir()
    (plugdir / "toymm.py").write_text(PLUGIN)
    monkeypatch.setattr(formats, "__path__", list(formats.__path__) + [str(plugdir)])
    yield plugdir
    FORMATS.pop("toymm", None)
    sys.modules.pop("qguide.data.formats.toymm", None)


def test_builtin_formats_are_one_module_each():
    """Every module of the package (but base) registers exactly the formats it defines, in table order."""
    assert list(FORMATS)[:8] == ["reference", "synthia", "kitti", "vkitti2", "nyuv2", "tum", "7scenes", "folder"]
    by_module: dict[str, list[str]] = {}
    for name, fmt in FORMATS.items():
        by_module.setdefault(type(fmt).__module__.rsplit(".", 1)[-1], []).append(name)
    modules = {m.name for m in pkgutil.iter_modules(formats.__path__)} - {"dataset_format"}
    assert modules == set(by_module) == set(formats.BUILTIN_MODULES)
    assert all(len(names) == 1 for names in by_module.values())
    assert by_module["sevenscenes"] == ["7scenes"]


def test_new_format_is_one_module(toy_plugin, tmp_path, capsys):
    assert "toymm" not in FORMATS
    assert "toymm" in formats.import_format_modules()
    assert get_format("toymm").summary.startswith("ROOT/<name>.rgb.png")
    depths = _write_toy_dataset(tmp_path / "toy")

    # the loader: open_dataset
    ds = open_dataset("toymm", tmp_path / "toy")
    assert {s: d.names for s, d in ds.items()} == {"train": ["f0", "f1"], "validation": ["f2"], "test": ["f3"]}
    np.testing.assert_array_equal(ds["validation"][0].depth, depths["f2"])

    # qguide convert --from toymm, then the reference layout reads back the same metres
    p = argparse.ArgumentParser(prog="qguide")
    register(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(["convert", "--from", "toymm", str(tmp_path / "toy"), "--to", str(tmp_path / "ref"), "-q"])
    assert args.func(args) == 0
    assert "train 2, validation 1, test 1" in capsys.readouterr().out
    ref = open_dataset("reference", tmp_path / "ref")
    assert ref["test"].names == ["f3"]
    np.testing.assert_allclose(ref["test"][0].depth, depths["f3"], atol=1 / 256 / 2 + 1e-6)

    # qguide data check and data.sources
    assert check_dataset(tmp_path / "toy", "toymm").ok
    mixed = open_sources([{"format": "toymm", "root": str(tmp_path / "toy"), "name": "toy"}])
    assert mixed["train"][1].name == "toy_f1"

    # an unpaired file is a problem line naming it (strict by default)
    (tmp_path / "toy" / "f9.rgb.png").write_bytes((tmp_path / "toy" / "f0.rgb.png").read_bytes())
    with pytest.raises(Exception, match=r"f9\.rgb\.png: RGB without a depth file"):
        open_dataset("toymm", tmp_path / "toy")


def test_register_format_in_a_test_module_and_its_errors(tmp_path):
    @register_format
    class Inline(Format):
        name = "inline_toy"

        def load(self, root, depth_scale=None, split_preset=None, strict=True):
            return {}, []

    try:
        assert isinstance(FORMATS["inline_toy"], Inline)
        with pytest.raises(Exception, match="no frames found for format inline_toy"):
            open_dataset("inline_toy", tmp_path)

        class Other(Format):
            name = "inline_toy"

        with pytest.raises(ConfigError, match="'inline_toy' is already registered by"):
            register_format(Other)
    finally:
        FORMATS.pop("inline_toy")

    class Nameless(Format):
        pass

    with pytest.raises(ConfigError, match="Nameless has no format name"):
        register_format(Nameless)
    with pytest.raises(ConfigError, match="is not a subclass"):
        register_format(dict)


def test_former_import_paths_still_work():
    old_folder = importlib.import_module("qguide.data.formats.folder")
    new_folder = importlib.import_module("qguide.data.formats.folder")
    assert old_folder.parse_range is new_folder.parse_range
    from qguide.data.formats import FolderFormat, H5Dataset, Intrinsics, associate, read_png_array, read_synthia_depth

    assert isinstance(FORMATS["folder"], FolderFormat) and H5Dataset.__module__.endswith("nyuv2")
    assert Intrinsics(1, 2, 3, 4).as_dict() == {"fx": 1.0, "fy": 2.0, "cx": 3.0, "cy": 4.0}
    assert associate([0.0, 1.0], [0.01, 1.5]) == [(0.0, 0.01)]
    assert callable(read_png_array) and callable(read_synthia_depth)


def test_split_assignments_shared_by_ranges_and_scenes():
    from qguide.data.formats.dataset_format import _split_map, split_assignments
    from qguide.data.formats.folder import _ranges

    assert split_assignments("train=a,b; test=c", "scenes", "EX", "list") == {"train": "a,b", "test": "c"}
    assert _split_map("train=Scene01,Scene18;validation=Scene06", "scenes") == {
        "train": ["Scene01", "Scene18"], "validation": ["Scene06"]}
    assert _ranges("train=0-9;test=10:12") == {"train": ("0", "9"), "test": ("10", "12")}
    with pytest.raises(ConfigError, match=r"option scenes: expected 'train=A,B;validation=C;test=D', got 'Scene01'"):
        _split_map("Scene01", "scenes")
    with pytest.raises(ConfigError, match=r"option ranges: unknown split\(s\) val; expected train, validation, test"):
        _ranges("train=0-9;val=10-12")
    with pytest.raises(ConfigError, match=r"option ranges: expected a mapping split -> \(first, last\), got ''"):
        _ranges("")
    with pytest.raises(ConfigError, match=r"option scenes: expected a mapping split -> list, got 3"):
        _split_map(3, "scenes")
