"""``qguide synth`` and ``qguide convert`` run their stage through the engine in ``--out`` / ``--to``.

The bytes are those of the pipeline's data stage (synth) and of the converter as it was (convert);
a rerun with the same flags is up to date, other flags are refused, and a folder an older qguide
wrote without stage.json is adopted when its content is what these flags write (else refused).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from qguide.cli import main
from qguide.core.config import load_config
from qguide.data import write_depth, write_rgb
from qguide.data.convert import convert_dataset
from qguide.data.formats import open_dataset
from qguide.data.synthetic import write_synthetic_dataset
from qguide.pipeline import run_pipeline

SYNTH = ["synth", "--frames", "8", "--size", "64x48", "--seed", "0", "--quiet"]


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in ("stage.json", ".lock")}


def test_synth_writes_the_pipeline_data_stage_and_resumes_as_a_stage(tmp_path, capsys):
    out = tmp_path / "synth"
    assert main(SYNTH + ["--out", str(out)]) == 0
    assert json.loads((out / "stage.json").read_text())["status"] == "done"
    run = tmp_path / "run"  # the tiny preset's data: 8 frames of 64x48, run.seed 0
    run_pipeline(run, load_config(preset="tiny"), stages=["data"], progress=False, log=lambda _m: None)
    assert _files(out) == _files(run / "data")
    capsys.readouterr()
    assert main(SYNTH + ["--out", str(out)]) == 0
    assert "up to date" in capsys.readouterr().out
    assert main(["synth", "--frames", "9", "--size", "64x48", "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "made with other parameters" in err[0], err
    assert _files(out) == _files(run / "data")


def test_an_older_synth_folder_is_adopted_when_its_frames_are_these_flags(tmp_path, capsys):
    old = tmp_path / "old"
    write_synthetic_dataset(old, 8, 64, 48, seed=0)  # what qguide synth wrote before the engine
    before = _files(old)
    assert main(SYNTH + ["--out", str(old)]) == 0
    assert _files(old) == before and (old / "stage.json").is_file()
    other = tmp_path / "other"
    write_synthetic_dataset(other, 8, 64, 48, seed=1)  # another seed: not these flags' frames
    theirs = _files(other)
    capsys.readouterr()
    assert main(SYNTH + ["--out", str(other)]) == 2
    assert "holds files but no stage.json" in capsys.readouterr().err
    assert not (other / "stage.json").exists() and _files(other) == theirs


def _folder(root: Path, n=8, h=24, w=32):
    for i in range(n):
        yy, xx = np.mgrid[:h, :w]
        write_rgb(root / "rgb" / f"{i:04d}.png", np.stack([yy * 8, xx * 6 + i, yy + xx], -1).astype(np.uint8))
        write_depth(root / "depth" / f"{i:04d}.png", (1.0 + 0.05 * xx + 0.1 * i).astype(np.float32), 1000.0)
    return root


def test_convert_writes_the_converters_bytes_and_resumes_as_a_stage(tmp_path, capsys):
    src = _folder(tmp_path / "frames")
    want = tmp_path / "direct"  # the converter as qguide convert called it before the engine
    convert_dataset(open_dataset("folder", src), want, depth_scale=256.0, progress=False)
    out = tmp_path / "conv"
    args = ["convert", "--from", "folder", str(src), "--to", str(out), "--quiet"]
    assert main(args) == 0
    assert _files(out) == _files(want) and json.loads((out / "stage.json").read_text())["status"] == "done"
    capsys.readouterr()
    assert main(args) == 0 and "up to date" in capsys.readouterr().out
    assert main(args + ["--resize", "16x12"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "made with other parameters" in err[0], err
    (out / "test" / "GT").iterdir().__next__().unlink()  # a damaged output: recomputed
    assert main(args) == 0 and _files(out) == _files(want)
    # an older convert folder (no stage.json) at the same encoding is adopted, its frames kept
    assert main(["convert", "--from", "folder", str(src), "--to", str(want), "--quiet"]) == 0
    assert (want / "stage.json").is_file() and _files(want) == _files(out)
