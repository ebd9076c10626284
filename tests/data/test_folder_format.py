"""The generic folder format (qguide.data.formats.folder), convert --resize, and the newcomer's path on the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from qguide.cli import main
from qguide.data.convert import convert_dataset
from qguide.data.datasets import FrameFiles
from qguide.data.formats.folder import glob_regex, match_files, natural_key, split_frames
from qguide.data.formats import FORMATS, open_dataset
from qguide.core.errors import ConfigError, DataError

W, H = 16, 12


def write_folder(root: Path, n: int = 10, w: int = W, h: int = H, rgb_dir: str = "rgb", depth_dir: str = "depth",
                 rgb_ext: str = ".png", prefix: str = "f", seed: int = 0) -> dict[str, np.ndarray]:
    """RGB PNGs and 16-bit millimetre depth PNGs; returns name -> the depth codes written."""
    rng = np.random.default_rng(seed)
    (root / rgb_dir).mkdir(parents=True, exist_ok=True)
    (root / depth_dir).mkdir(parents=True, exist_ok=True)
    codes = {}
    yy, xx = np.mgrid[0:h, 0:w]
    for i in range(n):
        name = f"{prefix}{i}"
        rgb = np.stack([(xx * 255 // max(w - 1, 1)), (yy * 255 // max(h - 1, 1)), np.full_like(xx, 40 * (i % 6))], -1)
        Image.fromarray(rgb.astype(np.uint8)).save(root / rgb_dir / f"{name}{rgb_ext}")
        d = (1500 + 80 * xx + 40 * yy + 10 * i).astype(np.uint16)  # a slanted wall, 1.5-3.3 m
        d[h // 3 : h // 2, w // 3 : w // 2] = 900 + 5 * i  # a box in front of it
        d[0, 0] = 0
        d[0, 1] = 65535
        d += rng.integers(0, 3, d.shape, dtype=np.uint16) * (d > 0) * (d < 65535)
        Image.fromarray(d).save(root / depth_dir / f"{name}.png")
        codes[name] = d
    return codes


def test_registered_and_reads_millimetres(tmp_path):
    assert "folder" in FORMATS
    codes = write_folder(tmp_path, n=10)
    splits = open_dataset("folder", tmp_path, rgb="rgb/*.png", depth="depth/*.png", depth_scale=1000,
                          invalid_values="0,65535")
    assert {s: len(d) for s, d in splits.items()} == {"train": 8, "validation": 1, "test": 1}  # 0.75/0.125/0.125
    # natural order: f2 before f10 would matter with 11+ frames; here the names are f0..f9
    assert splits["train"].names == [f"f{i}" for i in range(8)]
    fr = splits["test"][0]
    assert fr.name == "f9" and fr.rgb.shape == (H, W, 3)
    want = codes["f9"].astype(np.float64) / 1000
    want[0, 0] = want[0, 1] = 0  # 0 and 65535 are no return
    np.testing.assert_allclose(fr.depth, want, rtol=1e-6)
    assert splits["train"].intrinsics is None and not splits["train"].semi_dense


def test_defaults_pair_jpg_with_png_and_ignore_other_files(tmp_path):
    write_folder(tmp_path, n=8, rgb_ext=".jpg")
    (tmp_path / "rgb" / "notes.txt").write_text("not an image")
    (tmp_path / "depth" / ".hidden.png").write_bytes(b"x")
    splits = open_dataset("folder", tmp_path)  # rgb/* + depth/*, 1000 per metre, 0 = none
    assert sum(len(d) for d in splits.values()) == 8
    assert splits["train"][0].depth[0, 1] == pytest.approx(65.535)  # 65535 is a depth unless declared invalid


def test_float_depth_is_metres_whatever_the_scale(tmp_path):
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    for i in range(4):
        Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(tmp_path / "rgb" / f"{i}.png")
        np.save(tmp_path / "depth" / f"{i}.npy", np.full((H, W), 2.5 + i, np.float32))
    splits = open_dataset("folder", tmp_path, depth_scale=1000, fractions="0.5,0.25,0.25")
    assert [len(splits[s]) for s in ("train", "validation", "test")] == [2, 1, 1]
    assert float(splits["test"][0].depth.mean()) == pytest.approx(5.5)


def test_nested_globs_several_wildcards_name_the_frame(tmp_path):
    for drive in ("2011_a", "2011_b"):
        for k in range(2):
            for kind, sub in (("image", "image"), ("groundtruth_depth", "groundtruth_depth")):
                p = tmp_path / "sel" / sub / f"{drive}_sync_{kind}_{k:010d}_image_02.png"
                p.parent.mkdir(parents=True, exist_ok=True)
                if kind == "image":
                    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(p)
                else:
                    Image.fromarray(np.full((H, W), 2560 * (k + 1), np.uint16)).save(p)
    splits = open_dataset("folder", tmp_path, rgb="sel/image/*_sync_image_*.png",
                          depth="sel/groundtruth_depth/*_sync_groundtruth_depth_*.png", depth_scale=256,
                          ranges="train=0-1;validation=2-2;test=3-3", semi_dense="true")
    assert splits["train"].names == ["2011_a_0000000000_image_02", "2011_a_0000000001_image_02"]
    assert splits["test"].names == ["2011_b_0000000001_image_02"]
    assert splits["test"][0].depth.max() == pytest.approx(20.0) and splits["test"].semi_dense
    # ** spans folders and is part of the name
    assert glob_regex("**/x_*.png").match("a/b/x_1.png").groups() == ("a/b/", "1")
    (tmp_path / "s1" / "rgb").mkdir(parents=True)
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(tmp_path / "s1" / "rgb" / "0.png")
    assert set(match_files(tmp_path, "**/rgb/*.png", (".png",))) == {"s1_0"}


def test_splits_by_index_and_name_ranges(tmp_path):
    write_folder(tmp_path, n=12)
    by_index = open_dataset("folder", tmp_path, ranges={"train": ("0", "5"), "validation": "6-8", "test": "9-11"})
    assert by_index["train"].names == [f"f{i}" for i in range(6)]
    assert by_index["validation"].names == ["f6", "f7", "f8"]
    assert by_index["test"].names == ["f9", "f10", "f11"]  # natural order, not f1, f10, f11
    by_name = open_dataset("folder", tmp_path, ranges="train=f0:f5;test=f6:f9", range_by="name")
    assert set(by_name) == {"train", "test"}  # string comparison, as split_by_ranges: f0 f1 f10 f11 f2 .. f5
    assert by_name["train"].names == ["f0", "f1", "f2", "f3", "f4", "f5", "f10", "f11"]
    files = [FrameFiles(str(i), Path("r"), Path("d")) for i in range(5)]
    with pytest.raises(ConfigError, match="overlap"):
        split_frames(files, ranges="train=0-2;test=2-4")
    with pytest.raises(ConfigError, match="outside the frame indices 0-4"):
        split_frames(files, ranges="train=0-9")
    with pytest.raises(ConfigError, match="not both"):
        split_frames(files, fractions="0.6,0.2,0.2", ranges="train=0-2")
    with pytest.raises(ConfigError, match="summing to 1"):
        split_frames(files, fractions="0.6,0.6,0.2")
    assert natural_key("f2") < natural_key("f10")


def test_errors_name_the_file_or_option(tmp_path):
    write_folder(tmp_path, n=4)
    (tmp_path / "depth" / "f3.png").unlink()
    with pytest.raises(DataError, match=r"f3\.png: RGB without a depth file"):
        open_dataset("folder", tmp_path)
    assert sum(len(d) for d in open_dataset("folder", tmp_path, strict=False).values()) == 3
    with pytest.raises(DataError, match="no RGB image matches 'img/\\*.png'"):
        open_dataset("folder", tmp_path, rgb="img/*.png")
    with pytest.raises(ConfigError, match="absolute"):
        open_dataset("folder", tmp_path, rgb=str(tmp_path / "rgb" / "*.png"))
    with pytest.raises(ConfigError, match=r"leaves the dataset folder"):
        open_dataset("folder", tmp_path, rgb="../rgb/*.png")
    with pytest.raises(DataError, match="never agree"):
        open_dataset("folder", tmp_path, depth="depth/f*.png", rgb="rgb/*1.png")


def test_data_check_lists_every_problem_of_a_folder(tmp_path, capsys):
    write_folder(tmp_path, n=6)
    (tmp_path / "depth" / "f2.png").unlink()
    rc = main(["data", "check", str(tmp_path), "--format", "folder", "--rgb", "rgb/*.png", "--depth", "depth/*.png",
               "--invalid", "0,65535"])
    out = capsys.readouterr().out
    assert rc == 1 and "f2.png: RGB without a depth file" in out and "65535" not in out.split("problem")[-1]
    (tmp_path / "rgb" / "f2.png").unlink()
    assert main(["data", "check", str(tmp_path), "--format", "folder", "--invalid", "0,65535"]) == 0


def test_convert_cli_folder_splits_resize_and_refusals(tmp_path, capsys):
    src = tmp_path / "src"
    write_folder(src, n=10)
    out = tmp_path / "out"
    args = ["convert", "--from", "folder", str(src), "--to", str(out), "--rgb", "rgb/*.png", "--depth", "depth/*.png",
            "--source-depth-scale", "1000", "--invalid", "0,65535", "--splits", "0.6,0.2,0.2", "--resize", "8x6", "-q"]
    assert main(args) == 0
    assert "train 6, validation 2, test 2" in capsys.readouterr().out
    meta = json.loads((out / "layout.json").read_text())
    assert meta["size"] == [8, 6] and meta["depth_scale"] == 256
    gt = np.asarray(Image.open(out / "test" / "GT" / "f9.png"))
    assert gt.shape == (6, 8) and gt.dtype == np.uint16
    assert np.asarray(Image.open(out / "test" / "RGB" / "f9.png")).shape == (6, 8, 3)
    # nearest-sample depth: every stored value is one of the source frame's (metres x 256)
    src_m = np.unique(np.round(np.asarray(Image.open(src / "depth" / "f9.png")) / 1000 * 256))
    assert set(np.unique(gt).tolist()) <= set(src_m.tolist()) | {0}
    assert main(args) == 0  # resumable: a rerun at the same size is fine
    assert main(args[:-3] + ["--resize", "4x3", "-q"]) == 2
    err = capsys.readouterr().err
    assert "its outputs were made with other parameters" in err and err.count("\n") == 1  # the engine's stage.json
    # flags the source format does not have are refused by name
    assert main(["convert", "--from", "7scenes", str(src), "--to", str(tmp_path / "o2"), "--rgb", "x"]) == 2
    assert "--rgb: format 7scenes has no option 'rgb'" in capsys.readouterr().err
    # explicit ranges from the CLI
    out3 = tmp_path / "out3"
    assert main(["convert", "--from", "folder", str(src), "--to", str(out3), "--train-range", "0-4",
                 "--validation-range", "5-6", "--test-range", "7-9", "-q"]) == 0
    assert sorted(p.stem for p in (out3 / "validation" / "GT").iterdir()) == ["f5", "f6"]


def test_convert_resize_scales_intrinsics(tmp_path):
    write_folder(tmp_path / "src", n=8)
    splits = open_dataset("folder", tmp_path / "src", intrinsics="20,20,7.5,5.5")
    convert_dataset(splits, tmp_path / "out", resize=(8, 6))
    intr = json.loads((tmp_path / "out" / "intrinsics.json").read_text())
    assert intr == pytest.approx({"fx": 10.0, "fy": 10.0, "cx": 3.5, "cy": 2.5})


def test_folder_as_data_source_of_a_run(tmp_path):
    """A data.sources item of format "folder" passes the configuration check and the data stage reads rgb/ + depth/."""
    write_folder(tmp_path / "mine", n=8, w=64, h=48)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "qguide.cli", "run", "tiny", "--out", str(tmp_path / "run"), "--quiet",
                        "--set", "data.sources.0.format=folder", "--set", f"data.sources.0.root={tmp_path / 'mine'}",
                        "--set", "data.sources.0.options={}", "--stage", "data"],
                       capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    gts = sorted((tmp_path / "run" / "data").glob("*/GT/*.png"))
    assert len(gts) == 8


@pytest.mark.slow
def test_newcomer_folder_to_table1_on_the_cli(tmp_path):
    """A plain folder of RGB PNGs and millimetre depth PNGs -> convert -> data check -> run -> Table 1."""
    src = tmp_path / "my_frames"
    write_folder(src, n=8, w=64, h=48)
    env = dict(os.environ, OMP_NUM_THREADS="1")

    def qguide(*args, timeout=300):
        return subprocess.run([sys.executable, "-m", "qguide.cli", *args], capture_output=True, text=True,
                              timeout=timeout, env=env)

    data = tmp_path / "data"
    r = qguide("convert", "--from", "folder", str(src), "--to", str(data), "--rgb", "rgb/*.png", "--depth",
               "depth/*.png", "--source-depth-scale", "1000", "--invalid", "0,65535", "-q")
    assert r.returncode == 0, r.stderr
    r = qguide("data", "check", str(data))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "OK: no problems found" in r.stdout
    run = tmp_path / "run"
    r = qguide("run", "tiny", "--out", str(run), "--quiet", "--set", "data.sources.0.format=reference", "--set",
               f"data.sources.0.root={data}", "--set", "data.sources.0.options={}", "--set", "predictor.name=linear", "--set", "sampling.J=2")
    assert r.returncode == 0, r.stderr[-3000:]
    table = json.loads((run / "table1.json").read_text())
    assert {"random", "importance"} <= set(table["patterns"])
    assert all(v > 0 for v in table["patterns"]["random"].values())
