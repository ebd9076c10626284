"""Native-layout loaders (qguide.data.formats), convert, data check and their CLI."""

from __future__ import annotations

import argparse
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from qguide.cli.data_commands import register
from qguide.data.check import check_dataset, format_report
from qguide.data.convert import convert_dataset, safe_name
from qguide.data.formats import FORMATS, Intrinsics, associate, open_dataset, read_png_array
from qguide.core.errors import ConfigError, DataError, QGuideError

SEVEN = Path(__file__).resolve().parents[3] / "shared" / "data" / "7scenes-redkitchen"  # shared/ beside the clone
if not SEVEN.is_dir():
    SEVEN = Path("/work/shared/data/7scenes-redkitchen")
H, W = 6, 8


# ----------------------------------------------------------------------------- fixture writers


def rgb_img(seed: int = 0, h: int = H, w: int = W) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def save_rgb(path: Path, arr: np.ndarray | None = None, seed: int = 0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb_img(seed) if arr is None else arr).save(path)


def save_u16(path: Path, codes: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(codes, dtype=np.uint16)).save(path)


def save_png16_multi(path: Path, arr: np.ndarray, paeth: bool = False) -> None:
    """A 16-bit grey+alpha/RGB/RGBA PNG (Pillow cannot write these), rows with filter 0, or
    alternately Paeth (4) and Average (3) filtered as libpng's adaptive filtering does."""
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w, c = arr.shape
    colour = {2: 4, 3: 2, 4: 6}[c]
    raw = np.frombuffer(np.ascontiguousarray(arr.astype(">u2")).tobytes(), np.uint8).reshape(h, w * c * 2)
    if paeth:
        bpp, r = 2 * c, raw.astype(np.int32)
        a = np.zeros_like(r)
        a[:, bpp:] = r[:, :-bpp]
        b = np.zeros_like(r)
        b[1:] = r[:-1]
        cc = np.zeros_like(r)
        cc[1:, bpp:] = r[:-1, :-bpp]
        pa, pb, pc = abs(b - cc), abs(a - cc), abs(a + b - 2 * cc)
        pred = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, cc))
        filt = [(b"\x04", (r - pred) % 256), (b"\x03", (r - (a + b) // 2) % 256)]
        rows = b"".join(filt[y % 2][0] + filt[y % 2][1][y].astype(np.uint8).tobytes() for y in range(h))
    else:
        rows = b"".join(b"\x00" + raw[y].tobytes() for y in range(h))

    def chunk(t: bytes, d: bytes) -> bytes:
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)

    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, colour, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(rows))
        + chunk(b"IEND", b"")
    )


def depth_codes(seed: int, lo: int, hi: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(lo, hi, (H, W)).astype(np.uint16)


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


# ----------------------------------------------------------------------------- registry


def test_registry_and_unknown_format(tmp_path):
    assert set(FORMATS) == {"reference", "synthia", "kitti", "vkitti2", "nyuv2", "tum", "7scenes", "folder"}
    with pytest.raises(ConfigError, match="known formats: reference, synthia"):
        open_dataset("scannet", tmp_path)
    with pytest.raises(DataError, match="not found"):
        open_dataset("7scenes", tmp_path / "nope")
    with pytest.raises(ConfigError, match="unknown option"):
        open_dataset("7scenes", SEVEN, colour="yes")
    with pytest.raises(ConfigError, match="unknown split"):
        open_dataset("7scenes", SEVEN, split="val")


def test_png_decoder_matches_pillow_on_filtered_png(tmp_path):
    a = rgb_img(3, 40, 50)
    a[:, :25] = np.arange(25, dtype=np.uint8)[None, :, None] * 7  # smooth part: Sub/Up/Paeth rows
    Image.fromarray(a).save(tmp_path / "x.png")
    assert np.array_equal(read_png_array(tmp_path / "x.png", force=True), a)
    b = np.random.default_rng(1).integers(0, 65536, (5, 7, 3)).astype(np.uint16)
    save_png16_multi(tmp_path / "y.png", b)
    assert np.array_equal(read_png_array(tmp_path / "y.png"), b)
    truncate(tmp_path / "y.png")
    with pytest.raises(DataError, match=r"y\.png: truncated PNG"):
        read_png_array(tmp_path / "y.png")


@pytest.mark.parametrize("channels", [2, 3, 4])
@pytest.mark.parametrize("paeth", [False, True])
def test_png16_decoder_keeps_channels_and_order(tmp_path, channels, paeth):
    """16-bit grey+alpha, RGB and RGBA come back at 16 bits, in the file's channel order."""
    a = np.random.default_rng(channels).integers(0, 65536, (9, 11, channels)).astype(np.uint16)
    a[:, :5] = (np.arange(5, dtype=np.uint16) * 1000)[None, :, None]  # smooth part: filters matter
    save_png16_multi(tmp_path / "m.png", a, paeth=paeth)
    got = read_png_array(tmp_path / "m.png")
    assert got.dtype == np.uint16 and np.array_equal(got, a)
    assert np.array_equal(read_png_array(tmp_path / "m.png", force=True), a)


def test_png_decoder_errors_name_the_file(tmp_path):
    with pytest.raises(DataError, match=r"nope\.png: depth file not found"):
        read_png_array(tmp_path / "nope.png")
    (tmp_path / "head.png").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    with pytest.raises(DataError, match=r"head\.png: unreadable or truncated PNG"):
        read_png_array(tmp_path / "head.png")
    b = np.random.default_rng(1).integers(0, 65536, (5, 7, 3)).astype(np.uint16)
    save_png16_multi(tmp_path / "c.png", b)
    data = bytearray((tmp_path / "c.png").read_bytes())
    data[60:70] = b"\xff" * 10  # corrupt the compressed pixel data, keep the IEND chunk
    (tmp_path / "c.png").write_bytes(bytes(data))
    with pytest.raises(DataError, match=r"c\.png: (unreadable or corrupt|truncated) PNG"):
        read_png_array(tmp_path / "c.png")


# ----------------------------------------------------------------------------- 7-Scenes


def make_7scenes(root: Path, n: int = 8) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        k = f"{2 * i:06d}"
        save_rgb(root / f"frame-{k}.color.jpg", seed=i)
        d = depth_codes(i, 500, 4000)
        d[0, 0] = 0
        d[0, 1] = 65535
        save_u16(root / f"frame-{k}.depth.png", d)
    (root / "camera-intrinsics.txt").write_text("500 0 4\n0 501 3\n0 0 1\n")
    return root


def test_7scenes_fixture_loads(tmp_path):
    root = make_7scenes(tmp_path / "7s")
    ds = open_dataset("7scenes", root)
    assert {k: len(v) for k, v in ds.items()} == {"train": 6, "validation": 1, "test": 1}
    assert ds["train"].names[0] == "000000" and ds["test"].names == ["000014"]
    assert ds["train"].intrinsics == Intrinsics(500, 501, 4, 3)
    f = ds["train"][0]
    assert f.depth[0, 0] == 0 and f.depth[0, 1] == 0  # 0 and 65535 are no return
    assert 0.5 <= f.depth[1:].min() and f.depth.max() < 4.0
    ranges = open_dataset("7scenes", root, ranges="train=000000-000006;test=000008-000014")
    assert {k: len(v) for k, v in ranges.items()} == {"train": 4, "test": 4}


def test_7scenes_seq_folders(tmp_path):
    make_7scenes(tmp_path / "s" / "seq-01", 4)
    make_7scenes(tmp_path / "s" / "seq-02", 4)
    ds = open_dataset("7scenes", tmp_path / "s", fractions=(0.5, 0.25, 0.25))
    assert ds["train"].names == ["seq-01_000000", "seq-01_000002", "seq-02_000000", "seq-02_000002"]


def test_7scenes_malformed_files_name_the_file(tmp_path):
    root = make_7scenes(tmp_path / "bad", 4)
    # missing partner: raised at open time, naming the file
    (root / "frame-000006.color.jpg").unlink()
    with pytest.raises(DataError, match="frame-000006.depth.png"):
        open_dataset("7scenes", root)
    save_rgb(root / "frame-000006.color.jpg")
    # truncated PNG, 8-bit depth, size mismatch: raised when the frame is read
    truncate(root / "frame-000000.depth.png")
    Image.fromarray(np.full((H, W), 100, np.uint8)).save(root / "frame-000002.depth.png")
    save_u16(root / "frame-000004.depth.png", np.full((H + 1, W), 1000))
    ds = open_dataset("7scenes", root, fractions=(1, 0, 0))["train"]
    with pytest.raises(DataError, match=r"frame-000000\.depth\.png.*(truncated|unreadable)"):
        ds[0]
    with pytest.raises(DataError, match=r"frame-000002\.depth\.png.*8-bit"):
        ds[1]
    with pytest.raises(DataError, match=r"frame-000004\.depth\.png.*8x7"):
        ds[2]


def test_shared_7scenes_split_and_depths():
    ds = open_dataset("7scenes", SEVEN)
    assert {k: len(v) for k, v in ds.items()} == {"train": 300, "validation": 50, "test": 50}
    assert (ds["train"].names[0], ds["train"].names[-1]) == ("000000", "000598")
    assert (ds["validation"].names[0], ds["validation"].names[-1]) == ("000600", "000698")
    assert (ds["test"].names[0], ds["test"].names[-1]) == ("000700", "000798")
    assert ds["test"].intrinsics == Intrinsics(585.0, 585.0, 320.0, 240.0)
    train = ds["train"]
    for name in ("000234", "000000", "000300"):
        f = train[train.names.index(name)]
        v = f.depth > 0
        assert f.shape == (480, 640) and 0.5 <= f.depth[v].min() and f.depth[v].max() <= 4.5
    # 000234 and 000728 hold raw 65535 codes, which must read as invalid (0), not 65.5 m
    for split, name in (("train", "000234"), ("test", "000728")):
        d = ds[split]
        i = d.names.index(name)
        raw = np.asarray(Image.open(d.files[i].depth))
        assert (raw == 65535).any()
        depth = d[i].depth
        assert np.all(depth[raw == 65535] == 0) and depth.max() <= 4.5
    sub = open_dataset("7scenes", SEVEN, split="test")
    assert list(sub) == ["test"]


def test_shared_7scenes_check():
    rep = check_dataset(SEVEN, fmt="7scenes")
    text = format_report(rep)
    assert rep.ok, text
    assert rep.counts == {"train": 300, "validation": 50, "test": 50}
    assert rep.frames_checked == 400
    assert 0.86 <= rep.valid_fraction_mean <= 0.92
    assert 0.7 <= rep.valid_fraction_min and rep.valid_fraction_max <= 0.97
    assert 0.5 <= rep.depth_min and rep.depth_max <= 4.5
    assert "valid fraction: mean 0.8" in text and "OK" in text


# ----------------------------------------------------------------------------- check on broken data


def make_reference(root: Path, names=("a", "b", "c"), split="train", scale=256.0) -> Path:
    for i, n in enumerate(names):
        save_rgb(root / split / "RGB" / f"{n}.png", seed=i)
        save_u16(root / split / "GT" / f"{n}.png", depth_codes(i, 256, 256 * 20))
    return root


def test_check_lists_every_problem(tmp_path):
    root = make_reference(tmp_path / "ref", names=("a", "b", "c", "d", "e", "f", "g", "h"))
    gt, rgb = root / "train" / "GT", root / "train" / "RGB"
    (gt / "a.png").unlink()  # RGB without depth
    (rgb / "b.png").unlink()  # depth without RGB
    truncate(gt / "c.png")  # truncated
    Image.fromarray(np.full((H, W), 9, np.uint8)).save(gt / "d.png")  # 8-bit depth
    save_u16(gt / "e.png", np.full((H, W + 2), 512))  # size mismatch
    save_u16(gt / "f.png", np.zeros((H, W)))  # all zero
    save_u16(gt / "g.png", np.full((H, W), 65534))  # fine value but never mind
    save_u16(gt / "h.png", np.full((H, W), 5))  # 8-bit-looking data in 16 bits, 2 cm
    (root / "test" / "RGB").mkdir(parents=True)  # GT folder missing
    rep = check_dataset(root)
    assert not rep.ok
    text = "\n".join(rep.problems)
    for needle in ("a.png: RGB without depth", "b.png: depth without RGB", "c.png: truncated",
                   "d.png: depth image is 8-bit", "e.png: depth is 10x6", "f.png: no valid depth",
                   "h.png: 16-bit depth uses only codes <= 255", "test/GT: folder not found"):
        assert needle in text, text
    assert all(str(tmp_path) in p for p in rep.problems)
    # g.png: 255.99 m at scale 256 is fine; at scale 100 it is 655 m: flagged as a wrong scale
    rep100 = check_dataset(root, depth_scale=100)
    assert any("g.png: depth up to 655.3 m" in p for p in rep100.problems)
    assert "problem(s):" in format_report(rep)


def test_check_native_format_collects_unpaired(tmp_path):
    root = make_7scenes(tmp_path / "7s", 4)
    (root / "frame-000000.color.jpg").unlink()
    (root / "frame-000002.depth.png").unlink()
    rep = check_dataset(root, fmt="7scenes")
    assert len([p for p in rep.problems if "without" in p]) == 2
    assert rep.total == 2
    rep2 = check_dataset(tmp_path / "missing", fmt="7scenes")
    assert not rep2.ok and "not found" in rep2.problems[0]


# ----------------------------------------------------------------------------- convert


def test_convert_roundtrip_and_resume(tmp_path):
    ds = open_dataset("7scenes", SEVEN)
    small = {s: d[:3] for s, d in ds.items()}
    out = tmp_path / "ref"
    assert convert_dataset(small, out) == {"train": 3, "validation": 3, "test": 3}
    back = open_dataset("reference", out)
    assert back["test"].names == ["000700", "000702", "000704"]
    assert back["test"].intrinsics == Intrinsics(585.0, 585.0, 320.0, 240.0)
    for s in small:
        for a, b in zip(small[s], back[s]):
            assert np.array_equal(a.rgb, b.rgb)
            assert np.array_equal(a.depth > 0, b.depth > 0)
            assert np.max(np.abs(a.depth - b.depth)) <= 0.5 / 256 + 1e-6
    assert check_dataset(out).ok
    # resumable: a second run skips the complete pairs
    mtime = (out / "train" / "GT" / "000000.png").stat().st_mtime_ns
    (out / "train" / "GT" / "000002.png").unlink()
    assert convert_dataset(small, out)["train"] == 3
    assert (out / "train" / "GT" / "000000.png").stat().st_mtime_ns == mtime
    assert (out / "train" / "GT" / "000002.png").is_file()
    with pytest.raises(ConfigError, match="depth scale"):
        convert_dataset(small, out, depth_scale=1000)
    with pytest.raises(ConfigError, match="unknown split"):
        convert_dataset({"val": small["test"]}, tmp_path / "x")


def test_convert_sanitises_names(tmp_path):
    from qguide.data.frame import Frame

    frames = [Frame(rgb_img(0), np.ones((H, W), np.float32), "../../evil"),
              Frame(rgb_img(1), np.ones((H, W), np.float32), "a/b\\c"),
              Frame(rgb_img(2), np.full((H, W), 300.0, np.float32), ".hidden")]
    out = tmp_path / "o"
    convert_dataset({"test": frames}, out)
    files = sorted(p.name for p in (out / "test" / "GT").iterdir())
    assert files == ["____evil.png", "_hidden.png", "a_b_c.png"]
    assert not any(p.name == "evil.png" for p in tmp_path.rglob("*"))
    back = open_dataset("reference", out)["test"]
    assert back[back.names.index("_hidden")].depth.max() == 0  # 300 m > 255.99 m: no GT, not clipped
    assert safe_name("..") == "_" and "/" not in safe_name("x/../y")
    dup = [Frame(rgb_img(0), np.ones((H, W), np.float32), n) for n in ("a/b", "a_b")]
    with pytest.raises(DataError, match="both map"):
        convert_dataset({"test": dup}, tmp_path / "dup")


# ----------------------------------------------------------------------------- SYNTHIA


def make_synthia(root: Path, seqs=(1, 2, 4, 5, 6), n=4, cams=("Omni_F", "Omni_B")) -> Path:
    for s in seqs:
        base = root / f"SYNTHIA-SEQS-{s:02d}-SUMMER"
        for c in cams:
            for i in range(n):
                save_rgb(base / "RGB" / "Stereo_Left" / c / f"{i:06d}.png", seed=i + s)
                d = np.zeros((H, W, 3), np.uint16)
                d[..., 0] = depth_codes(i, 100, 20000)  # cm
                d[..., 1] = 12345
                d[..., 2] = 777
                d[0, 0, 0] = 65535
                save_png16_multi(base / "Depth" / "Stereo_Left" / c / f"{i:06d}.png", d)
    return root


def test_synthia_paper_split(tmp_path):
    root = make_synthia(tmp_path / "syn")
    ds = open_dataset("synthia", root, validation_frames=3)
    assert {k: len(v) for k, v in ds.items()} == {"train": 4 * 2 * 4, "validation": 3 * 2, "test": 1 * 2}
    assert ds["validation"].names[:3] == ["seq05_Omni_F_000000", "seq05_Omni_F_000001", "seq05_Omni_F_000002"]
    assert ds["test"].names == ["seq05_Omni_F_000003", "seq05_Omni_B_000003"]
    all_names = [n for d in ds.values() for n in d.names]
    assert len(set(all_names)) == len(all_names)
    f = ds["train"][1]
    d = np.zeros((H, W, 3), np.uint16)
    expect = depth_codes(1, 100, 20000) / 100.0
    expect[0, 0] = 0
    assert np.allclose(f.depth, expect, atol=1e-4)  # first channel, centimetres; 65535 = none
    assert ds["train"].intrinsics == Intrinsics(532.740352, 532.740352, 640.0, 380.0)
    only_f = open_dataset("synthia", root, cameras="Omni_F", split_preset="time", fractions=(0.5, 0.25, 0.25))
    assert len(only_f["train"]) == 5 * 2 and all("Omni_F" in n for n in only_f["train"].names)
    scaled = open_dataset("synthia", root, depth_scale=1000, split="train")["train"][1]
    assert np.allclose(scaled.depth, expect / 10, atol=1e-5)
    with pytest.raises(ConfigError, match="split preset"):
        open_dataset("synthia", root, split_preset="random")


def test_synthia_malformed(tmp_path):
    root = make_synthia(tmp_path / "syn", seqs=(1,), n=2, cams=("Omni_F",))
    ddir = root / "SYNTHIA-SEQS-01-SUMMER" / "Depth" / "Stereo_Left" / "Omni_F"
    Image.fromarray(np.full((H, W, 3), 7, np.uint8)).save(ddir / "000000.png")
    truncate(ddir / "000001.png")
    ds = open_dataset("synthia", root, cameras="Omni_F")["train"]
    with pytest.raises(DataError, match=r"000000\.png.*8-bit"):
        ds[0]
    with pytest.raises(DataError, match=r"000001\.png.*truncated"):
        ds[1]
    (ddir / "000001.png").unlink()
    with pytest.raises(DataError, match=r"RGB/Stereo_Left/Omni_F/000001\.png: RGB without a depth"):
        open_dataset("synthia", root, cameras="Omni_F")
    with pytest.raises(DataError, match="no SYNTHIA-SEQS"):
        open_dataset("synthia", tmp_path)
    rep = check_dataset(root, fmt="synthia", cameras="Omni_F")
    assert any("8-bit" in p for p in rep.problems) and any("without" in p for p in rep.problems)


# ----------------------------------------------------------------------------- KITTI


def make_kitti(root: Path, train=("2011_09_26_drive_0001_sync",),
               val=("2011_09_26_drive_0002_sync", "2011_09_26_drive_0005_sync", "2011_09_28_drive_0003_sync"),
               frames=("0000000005", "0000000006")) -> Path:
    for kind, drives in (("train", train), ("val", val)):
        for drive in drives:
            for i, fr in enumerate(frames):
                g = depth_codes(i, 0, 256 * 80)
                g[g < 256 * 50] = 0  # semi-dense
                save_u16(root / "data_depth_annotated" / kind / drive / "proj_depth" / "groundtruth" / "image_02" / f"{fr}.png", g)
                save_rgb(root / "raw" / drive[:10] / drive / "image_02" / "data" / f"{fr}.png", seed=i)
    (root / "raw" / "2011_09_26" / "calib_cam_to_cam.txt").write_text(
        "calib_time: x\nP_rect_02: 721.5 0 609.5 44.8 0 721.5 172.8 0.2 0 0 1 0.003\n")
    return root


def test_kitti(tmp_path):
    root = make_kitti(tmp_path / "kitti")
    assert FORMATS["kitti"].SEMI_DENSE is True and FORMATS["7scenes"].SEMI_DENSE is False
    ds = open_dataset("kitti", root)
    assert {k: len(v) for k, v in ds.items()} == {"train": 2, "validation": 4, "test": 2}
    assert ds["test"].names == ["2011_09_26_drive_0005_sync_image_02_0000000005",
                                "2011_09_26_drive_0005_sync_image_02_0000000006"]
    assert all(d.semi_dense for d in ds.values())
    assert ds["train"].intrinsics == Intrinsics(721.5, 721.5, 609.5, 172.8)
    assert ds["validation"].intrinsics is None  # two dates, one without calib
    f = ds["train"][0]
    g = np.asarray(Image.open(root / "data_depth_annotated/train/2011_09_26_drive_0001_sync/proj_depth/groundtruth/image_02/0000000005.png"))
    assert np.allclose(f.depth, g / 256.0) and (f.depth == 0).any()
    # raw_root elsewhere; missing RGB is named
    (root / "raw" / "2011_09_26" / "2011_09_26_drive_0001_sync" / "image_02" / "data" / "0000000006.png").unlink()
    with pytest.raises(DataError, match=r"image_02/data/0000000006\.png"):
        open_dataset("kitti", root / "data_depth_annotated", raw_root=root / "raw")
    with pytest.raises(ConfigError, match="image_02 or image_03"):
        open_dataset("kitti", root, cameras="image_01")
    rep = check_dataset(root, fmt="kitti")
    assert rep.semi_dense and rep.valid_fraction_mean < 0.6
    assert any("0000000006.png" in p for p in rep.problems)


# ----------------------------------------------------------------------------- Virtual KITTI 2


def make_vkitti2(root: Path, scenes=("Scene01", "Scene02", "Scene06"), n=3) -> Path:
    for s in scenes:
        base = root / s / "clone"
        for i in range(n):
            save_rgb(base / "frames" / "rgb" / "Camera_0" / f"rgb_{i:05d}.jpg", seed=i)
            d = depth_codes(i, 100, 8000)
            d[0, :] = 65535  # sky
            save_u16(base / "frames" / "depth" / "Camera_0" / f"depth_{i:05d}.png", d)
        (base / "intrinsic.txt").write_text(
            "frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]\n0 0 725.0087 725.0087 620.5 187\n0 1 725.0087 725.0087 620.5 187\n")
    return root


def test_vkitti2(tmp_path):
    root = make_vkitti2(tmp_path / "vk")
    ds = open_dataset("vkitti2", root)
    assert {k: len(v) for k, v in ds.items()} == {"train": 3, "validation": 3, "test": 3}
    assert ds["train"].names[0] == "Scene01_clone_Camera_0_00000"
    assert ds["test"].names[0].startswith("Scene02")
    assert ds["train"].intrinsics == Intrinsics(725.0087, 725.0087, 620.5, 187.0)
    f = ds["train"][0]
    assert np.all(f.depth[0] == 0) and 1.0 <= f.depth[1:].min() and f.depth.max() < 80
    custom = open_dataset("vkitti2", root, scenes="train=Scene01,Scene02;test=Scene06")
    assert {k: len(v) for k, v in custom.items()} == {"train": 6, "test": 3}
    (root / "Scene01" / "clone" / "frames" / "rgb" / "Camera_0" / "rgb_00001.jpg").unlink()
    with pytest.raises(DataError, match=r"depth_00001\.png: depth without an RGB"):
        open_dataset("vkitti2", root)


# ----------------------------------------------------------------------------- NYU Depth v2


def test_nyuv2(tmp_path):
    h5py = pytest.importorskip("h5py")
    import scipy.io

    n = 20
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 9.0, (n, H, W)).astype(np.float32)
    path = tmp_path / "nyu" / "nyu_depth_v2_labeled.mat"
    path.parent.mkdir()
    with h5py.File(path, "w") as f:
        f["images"] = rgb.transpose(0, 3, 2, 1)  # (N, 3, W, H) as MATLAB v7.3 stores it
        f["depths"] = depth.transpose(0, 2, 1)  # (N, W, H)
    ds = open_dataset("nyuv2", path.parent)  # no splits.mat: deterministic contiguous split
    assert {k: len(v) for k, v in ds.items()} == {"train": 10, "validation": 1, "test": 9}  # 11 = round(20*795/1449)
    f0 = ds["train"][0]
    assert f0.name == "nyu_0001" and np.array_equal(f0.rgb, rgb[0]) and np.allclose(f0.depth, depth[0])
    assert ds["test"].intrinsics.fx == pytest.approx(518.8579)
    scipy.io.savemat(path.parent / "splits.mat", {"trainNdxs": np.array([[1], [3], [5], [7], [9], [10]]),
                                                  "testNdxs": np.array([[2], [4], [6], [8], [20]])})
    ds = open_dataset("nyuv2", path, val_fraction=0.34)
    assert ds["train"].names == ["nyu_0001", "nyu_0003", "nyu_0005", "nyu_0007"]
    assert ds["validation"].names == ["nyu_0009", "nyu_0010"]
    assert ds["test"].names == ["nyu_0002", "nyu_0004", "nyu_0006", "nyu_0008", "nyu_0020"]
    assert np.array_equal(ds["test"][4].rgb, rgb[19])
    assert np.allclose(ds["test"][1].depth, depth[3])
    import pickle

    assert pickle.loads(pickle.dumps(ds["test"]))[0].name == "nyu_0002"
    assert check_dataset(path, fmt="nyuv2").ok
    bad = tmp_path / "bad.mat"
    with h5py.File(bad, "w") as f:
        f["images"] = rgb.transpose(0, 3, 2, 1)
    with pytest.raises(DataError, match=r"bad\.mat: no dataset 'depths'"):
        open_dataset("nyuv2", bad)
    (tmp_path / "junk.mat").write_bytes(b"not hdf5")
    with pytest.raises(DataError, match=r"junk\.mat"):
        open_dataset("nyuv2", tmp_path / "junk.mat")


# ----------------------------------------------------------------------------- TUM RGB-D


def test_tum(tmp_path):
    seq = tmp_path / "rgbd_dataset_freiburg1_xyz"
    rgb_lines, depth_lines = ["# color images", "# timestamp filename"], ["# depth maps"]
    for i in range(8):
        t = 100.0 + i * 0.1
        save_rgb(seq / "rgb" / f"{t:.6f}.png", seed=i)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        td = t + (0.015 if i != 3 else 0.05)  # frame 3 has no depth within 0.02 s
        save_u16(seq / "depth" / f"{td:.6f}.png", depth_codes(i, 2500, 20000))
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
    (seq / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (seq / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    ds = open_dataset("tum", seq)
    assert sum(len(v) for v in ds.values()) == 7
    assert ds["train"].names[0] == "rgbd_dataset_freiburg1_xyz_100.000000"
    assert "rgbd_dataset_freiburg1_xyz_100.300000" not in [n for v in ds.values() for n in v.names]
    assert ds["train"].intrinsics == Intrinsics(517.3, 516.5, 318.6, 255.3)
    f = ds["train"][0]
    assert np.allclose(f.depth, depth_codes(0, 2500, 20000) / 5000.0)
    assert associate([1.0, 1.01], [1.005, 1.5]) == [(1.0, 1.005)]
    # parent folder of sequences works too; a listed file that is missing is named
    assert sum(len(v) for v in open_dataset("tum", tmp_path).values()) == 7
    (seq / "depth" / f"{100.015:.6f}.png").unlink()
    with pytest.raises(DataError, match=r"100\.015000\.png"):
        open_dataset("tum", seq)


# ----------------------------------------------------------------------------- CLI


def _parser():
    p = argparse.ArgumentParser(prog="qguide")
    register(p.add_subparsers(dest="command", required=True))
    return p


def test_cli_check_and_convert(tmp_path, capsys):
    p = _parser()
    args = p.parse_args(["data", "check", str(SEVEN), "--format", "7scenes", "--max-frames", "4"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "train 300, validation 50, test 50" in out and "OK" in out
    src = make_7scenes(tmp_path / "7s", 8)
    args = p.parse_args(["convert", "--from", "7scenes", str(src), "--to", str(tmp_path / "ref"), "-q"])
    assert args.func(args) == 0
    assert "train 6, validation 1, test 1" in capsys.readouterr().out
    args = p.parse_args(["data", "check", str(tmp_path / "ref")])
    assert args.func(args) == 0
    (tmp_path / "ref" / "train" / "RGB" / "000000.png").unlink()
    truncate(tmp_path / "ref" / "train" / "GT" / "000002.png")
    assert args.func(args) == 1
    out = capsys.readouterr().out
    assert "000000.png: depth without RGB" in out and "000002.png: truncated" in out
    args = p.parse_args(["convert", "--from", "nope", str(src), "--to", str(tmp_path / "x")])
    with pytest.raises(QGuideError, match="known formats"):
        args.func(args)
    args = p.parse_args(["data", "check", str(src), "--format", "7scenes", "-o", "bogus"])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        args.func(args)
