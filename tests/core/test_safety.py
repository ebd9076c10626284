"""Checkpoints load without executing code; dataset names never escape the output folder;
the HTML report escapes every string that comes from data or configuration."""

import json
from pathlib import Path

import numpy as np

from qguide.core.store import FrameStore, safe_name


def test_checkpoints_hold_no_pickle(tmp_path):
    from qguide.core.checkpoint import load_checkpoint, save_checkpoint
    from qguide.nets import create_model, model_kwargs

    p = tmp_path / "m.safetensors"
    save_checkpoint(p, create_model("unet", "tiny"), "unet", model_kwargs("unet", "tiny"))
    for f in tmp_path.iterdir():
        data = f.read_bytes()
        assert b"\x80\x04\x95" not in data[:64] and not data.startswith(b"PK")  # no pickle, no torch zip
        if f.suffix == ".json":
            json.loads(data)
    model, meta = load_checkpoint(p)
    assert meta["model_name"] == "unet"
    src = Path(__file__).resolve().parents[2] / "src"
    for py in src.rglob("*.py"):
        text = py.read_text()
        for line in text.splitlines():
            if "torch." + "load(" in line:
                assert "weights_only=True" in line, (py, line)
            assert "pickle.load" not in line, (py, line)
        assert "allow_pickle=True" not in text, py


def test_frame_names_cannot_escape(tmp_path):
    for evil in ("../../etc/passwd", "/abs/path", "..", ".hidden", "a/b\\c", "x\x00y"):
        s = safe_name(evil)
        assert "/" not in s and "\\" not in s and not s.startswith(".") and s
    store = FrameStore(tmp_path / "out", "q")
    store.save("train", "../../escape", np.zeros((2, 2), np.float32))
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert files and all((tmp_path / "out") in p.parents for p in files)


def test_convert_sanitises_names(tmp_path):
    from qguide.data.convert import convert_dataset
    from qguide.data.frame import Frame

    f = Frame(np.zeros((4, 5, 3), np.uint8), np.ones((4, 5), np.float32), "../../../evil")
    convert_dataset({"train": [f], "validation": [f], "test": [f]}, tmp_path / "ref")
    files = [p for p in tmp_path.rglob("*.png")]
    assert len(files) == 6 and all((tmp_path / "ref") in p.parents for p in files)


def test_report_escapes_strings(tmp_path):
    from qguide.evaluate.report import _e, _simple_table

    evil = "<script>alert(1)</script>"
    assert "<script>" not in _e(evil)
    assert "<script>" not in _simple_table([[evil, evil]], [evil])
