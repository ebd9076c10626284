"""Issue 29: nothing silently wrong on the sensor path (each numbered finding reproduced as a test)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from qguide.cli import main as qguide_main
from qguide.data import load_reference_split
from qguide.data.convert import convert_dataset

from qguide.errors import ConfigError, DataError

W, H = 16, 12


def _record(root: Path) -> dict:
    return json.loads((root / "layout.json").read_text())


def _mm_folder(root: Path, n: int = 8) -> np.ndarray:
    """A folder-format dataset of millimetre depth (1.5-2.6 m); returns the depth of the last frame in metres."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir(parents=True)
    yy, xx = np.mgrid[0:H, 0:W]
    for i in range(n):
        rgb = np.stack([xx * 15, yy * 20, np.full_like(xx, 30 * i)], -1).astype(np.uint8)
        Image.fromarray(rgb).save(root / "rgb" / f"f{i}.png")
        d = (1500 + 50 * xx + 30 * yy + i).astype(np.uint16)
        Image.fromarray(d).save(root / "depth" / f"f{i}.png")
    return d / 1000.0


# ---------------------------------------------------------------- finding 1: the recorded depth scale
def test_finding1_convert_depth_scale_is_honoured_by_every_reader(tmp_path, capsys):
    want = _mm_folder(tmp_path / "src")
    out = tmp_path / "ref"
    assert qguide_main(["convert", "--from", "folder", str(tmp_path / "src"), "--to", str(out),
                        "--depth-scale", "1000", "--quiet"]) == 0
    rec = _record(out)
    assert rec["depth_scale"] == 1000 and rec["complete"] is True and rec["written_by"] == "convert"
    test = load_reference_split(out, "test")  # no scale given: the record's
    assert test.depth_scale == 1000
    np.testing.assert_allclose(test[len(test) - 1].depth, want, atol=1e-3)
    capsys.readouterr()
    assert qguide_main(["data", "check", str(out)]) == 0
    assert "depth scale 1000" in capsys.readouterr().out
    # a flag contradicting the record: an error naming both, not a silent re-reading
    with pytest.raises(ConfigError, match=r"--depth-scale 256 contradicts .*layout.json \(depth scale 1000"):
        load_reference_split(out, "test", depth_scale=256, scale_name="--depth-scale")
    assert qguide_main(["data", "check", str(out), "--depth-scale", "256"]) == 2
    assert load_reference_split(out, "test", depth_scale=1000).depth_scale == 1000  # agreeing is fine


def test_finding1_synth_records_its_encoding(tmp_path):
    from qguide.data.synthetic import write_synthetic_dataset

    write_synthetic_dataset(tmp_path / "s", 3, 32, 16, workers=1)
    rec = _record(tmp_path / "s")
    assert rec["depth_scale"] == 256 and rec["invalid_values"] == [0] and rec["complete"] and rec["written_by"] == "synth"


# ---------------------------------------------------------------- finding 6: a failed convert
class _Failing:
    """A split whose third frame cannot be read (as a corrupt source file would)."""

    def __init__(self, frames):
        self.frames = frames

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        if i == 2:
            raise DataError("frame 2: unreadable source file")
        return self.frames[i]


def test_finding6_failed_convert_is_refused_until_completed(tmp_path):
    from qguide.data.synthetic import synthesize_frame

    frames = [synthesize_frame(32, 16, seed=i, name=f"x{i}") for i in range(4)]
    out = tmp_path / "ref"
    with pytest.raises(DataError, match="unreadable"):
        convert_dataset({"train": frames[:1], "validation": frames[:1], "test": _Failing(frames)}, out)
    assert (out / "test" / "GT" / "x1.png").is_file()  # half converted
    for split in ("train", "test"):
        with pytest.raises(DataError, match=r"unfinished convert .*complete: false"):
            load_reference_split(out, split)
    assert qguide_main(["data", "check", str(out)]) == 2
    convert_dataset({"train": frames[:1], "validation": frames[:1], "test": frames}, out)  # completed: usable
    assert len(load_reference_split(out, "test")) == 4
