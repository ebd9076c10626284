from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from qguide.data import load_paired_glob, load_reference_split, read_depth, write_depth, write_rgb
from qguide.core.errors import DataError

SEVEN = Path(__file__).resolve().parents[3] / "shared" / "data" / "7scenes-redkitchen"
if not SEVEN.is_dir():
    SEVEN = Path("/work/shared/data/7scenes-redkitchen")


def _layout(root, split="train", n=2, h=6, w=8):
    for i in range(n):
        write_rgb(root / split / "RGB" / f"f{i}.png", np.full((h, w, 3), 10 * i, np.uint8))
        write_depth(root / split / "GT" / f"f{i}.png", np.full((h, w), 1.5 + i, np.float32))


def test_reference_roundtrip(tmp_path):
    _layout(tmp_path)
    ds = load_reference_split(tmp_path, "train")
    assert len(ds) == 2 and ds.names == ["f0", "f1"]
    f = ds[1]
    assert f.rgb.dtype == np.uint8 and f.depth.dtype == np.float32
    assert np.allclose(f.depth, 2.5, atol=1 / 256)


def test_reference_errors(tmp_path):
    with pytest.raises(DataError, match="folder not found"):
        load_reference_split(tmp_path, "train")
    _layout(tmp_path)
    (tmp_path / "train" / "GT" / "f1.png").unlink()
    with pytest.raises(DataError, match=r"f1\.png: RGB without depth"):
        load_reference_split(tmp_path, "train")


def test_bad_files_are_named(tmp_path):
    _layout(tmp_path)
    gt = tmp_path / "train" / "GT" / "f0.png"
    gt.write_bytes(gt.read_bytes()[:30])  # truncated
    ds = load_reference_split(tmp_path, "train")
    with pytest.raises(DataError, match=r"f0\.png: unreadable or truncated"):
        ds[0]
    Image.fromarray(np.zeros((6, 8), np.uint8)).save(gt)  # 8-bit depth
    with pytest.raises(DataError, match="8-bit"):
        ds[0]
    write_depth(gt, np.ones((5, 8), np.float32))  # size mismatch
    with pytest.raises(DataError, match="depth is 8x5 but its RGB"):
        ds[0]
    with pytest.raises(DataError, match="not found"):
        read_depth(tmp_path / "nope.png")


def test_paired_glob_7scenes_drops_65535():
    ds = load_paired_glob(str(SEVEN / "frame-*.color.jpg"), str(SEVEN / "frame-*.depth.png"),
                          depth_scale=1000, invalid_values=(0, 65535))
    assert len(ds) == 400 and ds.names[0] == "000000"
    i = ds.names.index("000234")
    raw = np.asarray(Image.open(ds.files[i].depth))
    assert (raw == 65535).any()
    f = ds[i]
    assert f.depth.max() < 5.0 and f.rgb.shape == (480, 640, 3)
    keep = load_paired_glob(str(SEVEN / "frame-*.color.jpg"), str(SEVEN / "frame-*.depth.png"),
                            depth_scale=1000, invalid_values=(0,))
    assert keep[i].depth.max() > 60  # the 65 m walls a careless loader sees


def test_paired_glob_errors(tmp_path):
    with pytest.raises(DataError, match="no RGB files match"):
        load_paired_glob(str(tmp_path / "*.jpg"), str(tmp_path / "*.png"), 1000)
