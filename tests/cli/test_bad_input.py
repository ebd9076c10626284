"""Bad input: one clear line naming the file or parameter, exit status 2, no traceback, nothing partial."""

import errno
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from qguide.core import atomic as _io
from qguide.cli import main
from qguide.data import write_depth, write_rgb

H, W = 24, 32


def _dataset(root: Path, n=(3, 1, 1), depth=None):
    for split, k in zip(("train", "validation", "test"), n):
        for i in range(k):
            yy, xx = np.mgrid[:H, :W]
            write_rgb(root / split / "RGB" / f"f{i}.png", np.stack([yy * 8, xx * 6, yy + xx], -1).astype(np.uint8))
            d = (5 + 0.2 * xx + (xx > 16) * 10).astype(np.float32) if depth is None else depth
            write_depth(root / split / "GT" / f"f{i}.png", d)
    return root


def _run(args, capsys):
    rc = main([str(a) for a in args])
    err = capsys.readouterr().err.strip()
    return rc, err


def _files(root: Path) -> set:
    return {p for p in root.rglob("*") if p.is_file()} if root.exists() else set()


def _expect(args, capsys, *needles, out: Path | None = None):
    before = _files(out) if out is not None else None
    rc, err = _run(args, capsys)
    assert rc == 2, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("qguide: error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, (n, err)
    if out is not None:
        assert _files(out) - before <= {out / "stage.json"}, "partial output left"
        assert not any(p.name.endswith(".tmp") for p in _files(out))
    return err


QMAPS = ["qmaps", "-J", "2", "--workers", "1", "--quiet"]


def test_missing_folder(tmp_path, capsys):
    _expect([*QMAPS, "--data", tmp_path / "none", "--out", tmp_path / "q"], capsys, "none/train/RGB", "not found")


def test_rgb_without_depth_and_reverse(tmp_path, capsys):
    d = _dataset(tmp_path / "d")
    (d / "train" / "GT" / "f1.png").unlink()
    _expect([*QMAPS, "--data", d, "--out", tmp_path / "q"], capsys, "f1.png", "RGB without depth")
    _dataset(d)
    (d / "train" / "RGB" / "f2.png").unlink()
    _expect([*QMAPS, "--data", d, "--out", tmp_path / "q"], capsys, "f2.png", "depth without RGB")


@pytest.mark.parametrize("which", ["RGB", "GT"])
def test_truncated_image(tmp_path, capsys, which):
    d = _dataset(tmp_path / "d")
    f = d / "train" / which / "f0.png"
    f.write_bytes(f.read_bytes()[:40])
    _expect([*QMAPS, "--data", d, "--out", tmp_path / "q"], capsys, f"{which}/f0.png", "truncated")


def test_size_mismatch(tmp_path, capsys):
    d = _dataset(tmp_path / "d")
    write_depth(d / "test" / "GT" / "f0.png", np.ones((H - 2, W), np.float32))
    _expect([*QMAPS, "--data", d, "--out", tmp_path / "q"], capsys, "test/GT/f0.png", "but its RGB")


def test_8bit_depth(tmp_path, capsys):
    d = _dataset(tmp_path / "d")
    Image.fromarray(np.full((H, W), 9, np.uint8)).save(d / "train" / "GT" / "f0.png")
    _expect([*QMAPS, "--data", d, "--out", tmp_path / "q"], capsys, "f0.png", "8-bit")


@pytest.mark.parametrize("value,needle", [(np.nan, "NaN"), (np.inf, "infinite"), (-1.0, "negative")])
def test_nan_inf_negative_depth(tmp_path, capsys, value, needle):
    d = _dataset(tmp_path / "d")
    gt = d / "train" / "GT" / "f0.png"
    gt.unlink()
    arr = np.full((H, W), 3.0, np.float32)
    arr[2, 3] = value
    Image.fromarray(arr, mode="F").save(d / "train" / "GT" / "f0.tif")
    (d / "train" / "RGB" / "f0.png").rename(d / "train" / "RGB" / "f0.png")
    _expect([*QMAPS, "--data", d, "--out", tmp_path / "q", "--depth-scale", "1"], capsys, "f0.tif", needle)


def test_all_zero_depth_and_nothing_under_dt(tmp_path, capsys):
    d = _dataset(tmp_path / "d", depth=np.zeros((H, W), np.float32))
    _expect([*QMAPS, "--data", d, "--out", tmp_path / "q"], capsys, "no valid pixel")
    d2 = _dataset(tmp_path / "d2", depth=np.full((H, W), 200.0, np.float32))
    _expect([*QMAPS, "--data", d2, "--out", tmp_path / "q2"], capsys, "no valid pixel", "100")


@pytest.mark.parametrize("budget,needle", [("0", "at least 1"), ("-3", "budget"), ("100000", "larger than the frame"),
                                           ("700", "larger than the allowed region"), ("2.5", "fraction")])
def test_bad_budgets(tmp_path, capsys, budget, needle):
    d = _dataset(tmp_path / "d")  # 768 pixels, valid region smaller when DT cuts it
    args = [*QMAPS, "--data", d, "--out", tmp_path / "q", f"--budget={budget}", "--depth-threshold", "12"]
    _expect(args, capsys, needle, out=tmp_path / "q")


@pytest.mark.parametrize("setting,needle", [
    ("sampling.sigma=0", "sampling.sigma"), ("sampling.sigma=nan", "sampling.sigma"),
    ("sampling.sigma=-2", "sampling.sigma"), ("sampling.grid_fraction=1.0", "grid_fraction"),
    ("sampling.grid_fraction=-0.1", "grid_fraction"), ("sampling.metric=psnr", "unknown metric 'psnr'"),
    ("predictor.name=magic", "unknown predictor 'magic'"), ("sampling.J=ten", "sampling.J must be an integer"),
    ("sampling.colour=red", "unknown key 'sampling.colour'"), ("data.on_bad_frame=ignore", "on_bad_frame"),
    ("sampling.budget=0", "sampling.budget"),
])
def test_bad_configuration(tmp_path, capsys, setting, needle):
    _expect(["run", "tiny", "--out", tmp_path / "run", "--set", setting], capsys, needle)
    assert not (tmp_path / "run").exists()


def test_unknown_names(tmp_path, capsys):
    _expect(["run", "enormous", "--out", tmp_path / "r"], capsys, "enormous", "presets:")
    d = _dataset(tmp_path / "d")
    _expect([*QMAPS, "--data", d, "--out", tmp_path / "q", "--metric", "psnr"], capsys, "unknown metric")
    _expect([*QMAPS, "--data", d, "--out", tmp_path / "q", "--predictor", "magic"], capsys, "unknown predictor")
    _expect(["train", "recon", "--data", d, "--out", tmp_path / "t", "--pattern", "spiral", "--quiet"], capsys,
            "spiral")
    cfg = tmp_path / "c.toml"
    cfg.write_text("[sampling]\nbudget = 'many'\n")
    _expect(["run", cfg, "--out", tmp_path / "r"], capsys, "c.toml", "sampling.budget")


def test_train_commands_leave_no_output_on_bad_input(tmp_path, capsys):
    """Found before the stage starts (a missing starting checkpoint) or by its body (not a network):
    one line, exit 2, and no --out folder."""
    d = _dataset(tmp_path / "d")
    base = ["train", "recon", "--data", d, "--size", "tiny", "--epochs", "1", "--quiet"]
    _expect([*base, "--out", tmp_path / "t1", "--init-checkpoint", tmp_path / "none.safetensors"], capsys,
            "none.safetensors", "not found")
    _expect([*base, "--out", tmp_path / "t2", "--model", "linear"], capsys, "'linear'", "depth-completion network")
    assert not (tmp_path / "t1").exists() and not (tmp_path / "t2").exists()


def test_bad_checkpoints(tmp_path, capsys):
    from qguide.core.checkpoint import save_checkpoint
    from qguide.nets import create_model, model_kwargs

    d = _dataset(tmp_path / "d")
    ck = tmp_path / "unet.safetensors"
    save_checkpoint(ck, create_model("unet", "tiny"), "unet", model_kwargs("unet", "tiny"))
    _expect([*QMAPS, "--data", d, "--out", tmp_path / "q", "--predictor", "fusionnet", "--checkpoint", ck], capsys,
            "unet.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(ck.read_bytes()[:100])
    (tmp_path / "bad.safetensors.json").write_text((tmp_path / "unet.safetensors.json").read_text())
    _expect([*QMAPS, "--data", d, "--out", tmp_path / "q2", "--predictor", "unet", "--checkpoint", bad], capsys,
            "bad.safetensors")
    for batch in ("0", "many"):
        _expect([*QMAPS, "--data", d, "--out", tmp_path / "q3", "--predictor", "unet", "--checkpoint", ck,
                 "--batch", batch], capsys, "--batch", out=tmp_path / "q3")


def test_learned_qmaps_cli_runs_on_the_device_pipeline(tmp_path, capsys):
    """``qguide qmaps --checkpoint`` gives the maps of ``compute_qmap_device`` (seeded per frame), for
    any --batch, and refuses to mix them into a folder made with other parameters."""
    from qguide.core.checkpoint import save_checkpoint
    from qguide.data import load_reference_split
    from qguide.nets import create_model, model_kwargs
    from qguide.predictors import create_predictor
    from qguide.qmaps import compute_qmap_device
    from qguide.core.seeding import derive_seed
    from qguide.core.store import FrameStore

    d = _dataset(tmp_path / "d")
    ck = tmp_path / "unet.safetensors"
    save_checkpoint(ck, create_model("unet", "tiny"), "unet", model_kwargs("unet", "tiny"))
    args = [*QMAPS, "--data", d, "--predictor", "unet", "--checkpoint", ck, "--budget", "20", "--device", "cpu"]
    assert main([str(a) for a in [*args, "--out", tmp_path / "qa"]]) == 0
    assert main([str(a) for a in [*args, "--out", tmp_path / "qb", "--batch", "1"]]) == 0
    pred = create_predictor("unet", checkpoint=ck, device="cpu")
    f = load_reference_split(d, "test")[0]
    want = compute_qmap_device(pred, f.rgb, f.depth, 20, J=2, seed=derive_seed(0, "qmap", f.name), batch_size=2)
    for out in ("qa", "qb"):
        got = FrameStore(tmp_path / out, "q").load("test", f.name)
        np.testing.assert_array_equal(got, want)
    _expect([*QMAPS, "--data", d, "--out", tmp_path / "qa", "--budget", "20"], capsys, "stage.json", "other parameters")


def test_qmap_of_wrong_size(tmp_path, capsys):
    from qguide.core.store import FrameStore

    d = _dataset(tmp_path / "d")
    store = FrameStore(tmp_path / "q", "q")
    for split, k in (("train", 3), ("validation", 1), ("test", 1)):
        for i in range(k):
            store.save(split, f"f{i}", np.ones((H, W + 1 if (split, i) == ("train", 1) else W), np.float32))
    _expect(["train", "rgb2q", "--data", d, "--qmaps", tmp_path / "q", "--out", tmp_path / "g", "--size", "tiny",
             "--epochs", "1", "--quiet"], capsys, "train/f1.npz", "33x24", "32x24")


def test_disk_full_leaves_nothing(tmp_path, capsys, monkeypatch):
    real = os.replace

    def full(src, dst):
        if str(dst).endswith(".png"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(src, dst)

    monkeypatch.setattr(_io.os, "replace", full)
    out = tmp_path / "s"
    _expect(["synth", "--out", out, "--frames", "3", "--size", "32x24", "--quiet"], capsys, "No space left on device")
    assert not [p for p in _files(out) if p.suffix in (".png", ".tmp")]


def test_debug_shows_traceback(tmp_path):
    with pytest.raises(Exception):
        main(["qmaps", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "q"), "--debug"])
