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

from qguide.core.errors import ConfigError, DataError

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


def test_finding1_fetched_datasets_are_read_with_their_recorded_encoding(tmp_path):
    from qguide.data.fetch import MARKER
    from qguide.data.formats import open_dataset

    _mm_folder(tmp_path / "f")
    (tmp_path / "f" / MARKER).write_text(json.dumps({"name": "x", "format": "folder", "root": ".",
                                                      "options": {"depth_scale": 500.0, "invalid_values": [0]}}))
    assert open_dataset("folder", tmp_path / "f")["test"].depth_scale == 500  # not the format's default 1000
    with pytest.raises(ConfigError, match=r"depth_scale 1000.* contradicts .*qguide-fetch.json \(depth_scale 500"):
        open_dataset("folder", tmp_path / "f", depth_scale=1000)
    assert qguide_main(["data", "check", str(tmp_path / "f"), "--format", "folder", "--depth-scale", "1000"]) == 2
    assert open_dataset("folder", tmp_path / "f", depth_scale=500.0)["test"].depth_scale == 500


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


# ---------------------------------------------------------------- helpers for the sensor-path tests
def _rc(argv) -> int:
    """Exit status of the CLI in-process (argparse's own errors exit 2 through SystemExit)."""
    try:
        return qguide_main([str(a) for a in argv])
    except SystemExit as exc:
        return int(exc.code or 0)


@pytest.fixture(scope="module")
def indoor_copy(tmp_path_factory):
    """A copy of the shipped ``indoor`` model folder (verified, so it is as packaged)."""
    import shutil

    from qguide.sensor.models import MODELS_DIR

    dst = tmp_path_factory.mktemp("models") / "indoorcopy"
    shutil.copytree(MODELS_DIR / "indoor", dst)
    return dst


@pytest.fixture(scope="module")
def indoor(indoor_copy):
    from qguide.sensor.sampler import Sampler

    return Sampler.from_pretrained(indoor_copy, device="cpu")


@pytest.fixture(scope="module")
def frame():
    from qguide.data.synthetic import synthesize_frame

    return synthesize_frame(160, 120, seed=3)


def _nan_weights(path: Path) -> None:
    from safetensors.torch import load_file, save_file

    w = load_file(str(path))
    k = next(k for k, v in w.items() if v.is_floating_point())
    w[k][...] = float("nan")
    save_file(w, str(path), metadata={"format": "pt"})


# ---------------------------------------------------------------- finding 3: model and ONNX folders verified
def test_finding3_model_folder_is_verified_before_use(indoor_copy, tmp_path, frame):
    import shutil

    from qguide.core.errors import QGuideError
    from qguide.sensor.sampler import Sampler
    from qguide.sensor.verify import write_model_hashes

    m = tmp_path / "m"
    shutil.copytree(indoor_copy, m)
    _nan_weights(m / "recon_importance.safetensors")
    with pytest.raises(ConfigError, match=r"recon_importance.safetensors: content differs from the hash"):
        Sampler.from_pretrained(m)
    png = tmp_path / "f.png"
    Image.fromarray(frame.rgb).save(png)
    assert _rc(["sample", "--model", m, "--rgb", png, "--budget", "0.01", "--out", tmp_path / "p", "--quiet"]) == 2
    assert not (tmp_path / "p").exists()
    write_model_hashes(m)  # the folder recorded as it is: now the weights themselves are refused
    s = Sampler.from_pretrained(m, device="cpu")
    sparse = s.sense(frame.depth, s.pattern(frame.rgb, 192))
    with pytest.raises(QGuideError, match=r"recon_importance.safetensors: tensor .* non-finite weight"):
        s.complete(frame.rgb, sparse)
    doc = json.loads((m / "model.json").read_text())
    doc["sampling"]["sigma"] = 1.0  # an edited model.json
    (m / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ConfigError, match=r"model.json: changed after its hashes were recorded"):
        Sampler.from_pretrained(m)


def test_finding3_shipped_models_record_their_hashes():
    from qguide.sensor.models import MODELS_DIR, available_models, read_model
    from qguide.sensor.verify import model_hashes, verify_model_folder

    for name in ("indoor", "street"):
        assert name in available_models()
        folder = MODELS_DIR / name
        doc = read_model(folder)
        verify_model_folder(folder, doc)
        assert doc["sha256"] == model_hashes(folder, doc)  # computed, not hand-written


def test_finding3_onnx_files_are_verified_and_say_which_network(indoor_copy, tmp_path, frame):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    import shutil

    from qguide.sensor.onnx_export import export_onnx
    from qguide.sensor.sampler import Sampler

    out = tmp_path / "onnx"
    export_onnx(indoor_copy, out)
    man = json.loads((out / "onnx.json").read_text())
    assert all(len(e["sha256"]) == 64 for e in man["files"].values())
    s = Sampler.from_pretrained(indoor_copy, backend="onnxruntime", onnx_dir=out)
    sparse = s.sense(frame.depth, s.pattern(frame.rgb, 192))
    assert np.isfinite(s.complete(frame.rgb, sparse)).all()
    shutil.copyfile(out / "recon_random.onnx", out / "recon_importance.onnx")
    s = Sampler.from_pretrained(indoor_copy, backend="onnxruntime", onnx_dir=out)
    with pytest.raises(ConfigError, match=r"recon_importance.onnx: content differs from the sha256"):
        s.complete(frame.rgb, sparse)
    from qguide.core.store import file_digest

    man["files"]["recon_importance"]["sha256"] = file_digest(out / "recon_importance.onnx")  # a consistent lie
    (out / "onnx.json").write_text(json.dumps(man))
    s = Sampler.from_pretrained(indoor_copy, backend="onnxruntime", onnx_dir=out)
    with pytest.raises(ConfigError, match=r"recon_importance.onnx: is the ONNX file of recon_random .*not of "
                                          r"recon_importance"):
        s.complete(frame.rgb, sparse)


# ---------------------------------------------------------------- finding 4: non-finite or huge sparse depth
def test_finding4_infinite_or_huge_sparse_depth_is_refused(indoor, frame, tmp_path):
    from qguide.sensor.inputs import MAX_SPARSE_DEPTH

    sparse = indoor.sense(frame.depth, indoor.pattern(frame.rgb, 192)).astype(np.float64)
    for bad, msg in ((np.inf, "infinite"), (1e39, f"beyond {MAX_SPARSE_DEPTH:g} m"), (-1.0, "negative")):
        sp = sparse.copy()
        sp[np.nonzero(sp)[0][0], np.nonzero(sp)[1][0]] = bad
        with pytest.raises(DataError, match=msg):
            indoor.complete(frame.rgb, sp)
    rgb = tmp_path / "f.png"
    Image.fromarray(frame.rgb).save(rgb)
    csv_ = tmp_path / "s.csv"
    csv_.write_text("row,col,depth_m\n3,4,1e39\n5,6,2.0\n")
    assert _rc(["complete", "--model", "indoor", "--rgb", rgb, "--sparse", csv_, "--out", tmp_path / "d.png"]) == 2
    assert not (tmp_path / "d.png").exists()


# ---------------------------------------------------------------- finding 7: no samples, bad valid=
def test_finding7_completion_without_samples_and_bad_valid_masks(indoor, frame):
    for empty in (np.zeros(frame.shape, np.float32), np.full(frame.shape, np.nan, np.float32)):
        with pytest.raises(DataError, match="holds no sample"):
            indoor.complete(frame.rgb, empty)
    with pytest.raises(DataError, match="valid mask must be boolean"):
        indoor.pattern(frame.rgb, 100, "random_valid", valid=np.full(frame.shape, np.nan))
    with pytest.raises(DataError, match="no valid pixel"):
        indoor.pattern(frame.rgb, 100, "random_valid", valid=np.zeros(frame.shape, bool))
    valid = np.zeros(frame.shape)
    valid[:, :80] = 1.0  # 0/1 numbers are a mask
    mask = indoor.pattern(frame.rgb, 100, "random_valid", valid=valid)
    assert mask.sum() == 100 and not mask[:, 80:].any()


# ---------------------------------------------------------------- finding 5: simulate counts its frames
def test_finding5_simulate_counts_frames_and_refuses_none(tmp_path, capsys):
    from qguide.data.synthetic import write_synthetic_dataset

    data = tmp_path / "d"
    write_synthetic_dataset(data, 14, 64, 48, workers=1)
    n_test = len(load_reference_split(data, "test"))
    assert n_test >= 2
    base = ["simulate", "--model", "indoor", "--data", data, "--quiet", "--against", "grid"]
    capsys.readouterr()
    assert _rc(base + ["--depth-threshold", "0.001"]) == 2  # no ground truth within DT anywhere
    err = capsys.readouterr()
    assert f"none of the {n_test} frames is usable ({n_test}: no ground truth within DT 0.001 m)" in err.err
    assert "better" not in err.out and "worse" not in err.out
    gt = sorted((data / "test" / "GT").iterdir())[0]
    Image.fromarray(np.zeros((48, 64), np.uint16)).save(gt)  # one frame without any ground truth
    assert _rc(base) == 0
    out = capsys.readouterr().out
    assert f"simulated {n_test - 1} of {n_test} frames (1 skipped: no ground truth within DT 4 m)" in out
    assert f"of {n_test - 1} frames: " in out  # the verdict counts the frames it compared


# ---------------------------------------------------------------- finding 8 and the tracebacks
def test_finding8_numeric_flags_outputs_overrides_clipping(tmp_path, frame, capsys):
    from qguide.sensor.files import write_dense

    rgb = tmp_path / "in"
    rgb.mkdir()
    Image.fromarray(frame.rgb).save(rgb / "a.png")
    Image.fromarray(frame.rgb).save(rgb / "a.jpg")
    # an output two inputs would write: refused before anything is written
    assert _rc(["sample", "--model", "indoor", "--rgb", rgb, "--budget", "0.01", "--out", tmp_path / "p"]) == 2
    assert "a.jpg and a.png would both write" in capsys.readouterr().err and not (tmp_path / "p").exists()
    # numeric flags checked at parse time
    for flags in (["--seed", "-1"], ["--min-distance", "-2"], ["--qhat-scale", "0"], ["--max-per-row", "0"]):
        assert _rc(["sample", "--model", "indoor", "--rgb", rgb / "a.png", "--budget", "0.01", "--out",
                    tmp_path / "p", *flags]) == 2
        assert f"argument {flags[0]}: must be" in capsys.readouterr().err
    # an option another one overrides is printed
    csv_ = tmp_path / "s.csv"
    csv_.write_text("row,col,depth_m\n3,4,2.5\n50,60,3.0\n")
    assert _rc(["complete", "--model", "indoor", "--rgb", rgb / "a.png", "--sparse", csv_, "--out",
                tmp_path / "d.png", "--completion", "linear", "--kind", "grid"]) == 0
    assert "--completion linear: interpolation completes every kind; --kind grid picks no network" in \
        capsys.readouterr().err
    # a value clipped on output is a warning naming the count and the limit
    dense = np.full((4, 5), 2.0, np.float32)
    dense[0, :3] = 300.0
    assert write_dense(tmp_path / "x.png", dense, 256.0) == 3
    assert "3 pixel(s) of dense depth beyond 255.996 m" in capsys.readouterr().err


def test_tracebacks_are_one_line_errors(tmp_path, indoor, frame, indoor_copy, capsys):
    from qguide.sensor.sampler import Sampler
    from qguide.sensor.verify import write_model_hashes

    with pytest.raises(ConfigError, match=r"seed must be an integer in \[0, 2\*\*63 - 1\]"):
        indoor.pattern(frame.rgb, 100, "random", seed=-1)
    assert _rc(["sweep", "tiny", "--seeds", "0,x", "--out", tmp_path / "sw"]) == 2
    assert _rc(["simulate", "--model", "indoor", "--data", tmp_path, "--max-frames", "-1"]) == 2
    assert _rc(["pattern", "--kind", "random", "--rgb", tmp_path / "x.png", "--budget", "5", "--seed", "-1",
                "--out", tmp_path / "x.csv"]) == 2
    src = tmp_path / "src"
    _mm_folder(src, 4)
    assert _rc(["convert", "--from", "folder", src, "--to", tmp_path / "big", "--resize", "100000x100000"]) == 2
    assert not (tmp_path / "big").exists()  # no layout.json left behind
    capsys.readouterr()
    import shutil

    for key, value, msg in (("train_shape", [0, 0], "train_shape must be"), ("train_budget", 0, "train_budget must"),
                            ("train_shape", [120], "train_shape must be")):
        m = tmp_path / f"m_{key}_{len(str(value))}"
        shutil.copytree(indoor_copy, m)
        doc = json.loads((m / "model.json").read_text())
        doc[key] = value
        (m / "model.json").write_text(json.dumps(doc))
        write_model_hashes(m)
        with pytest.raises(ConfigError, match=msg):
            Sampler.from_pretrained(m)


def test_unclear_messages_made_clear(tmp_path, frame, indoor_copy, capsys, monkeypatch):
    rgb = tmp_path / "f.png"
    Image.fromarray(frame.rgb).save(rgb)
    # a UTF-8 BOM CSV (Excel's default) is read
    bom = tmp_path / "bom.csv"
    bom.write_bytes("\ufeffrow,col,depth_m\r\n3,4,2.5\r\n50,60,3.0\r\n".encode("utf-8"))
    assert _rc(["complete", "--model", "indoor", "--rgb", rgb, "--sparse", bom, "--out", tmp_path / "d1.png"]) == 0
    # sample's own JSON, with the measured depth filled in, is --sparse
    assert _rc(["sample", "--model", "indoor", "--rgb", rgb, "--budget", "20", "--format", "json", "--out",
                tmp_path / "p", "--quiet"]) == 0
    js = tmp_path / "p" / "f.json"
    assert _rc(["complete", "--model", "indoor", "--rgb", rgb, "--sparse", js, "--out", tmp_path / "d2.png"]) == 2
    assert "holds the pattern but no measured depth: add a list depth_m" in capsys.readouterr().err
    doc = json.loads(js.read_text())
    doc["depth_m"] = [2.0 + 0.01 * i for i in range(len(doc["pixels"]))]
    js.write_text(json.dumps(doc))
    assert _rc(["complete", "--model", "indoor", "--rgb", rgb, "--sparse", js, "--out", tmp_path / "d2.png"]) == 0
    capsys.readouterr()
    # --roi names the flag, not a "depth file"
    assert _rc(["sample", "--model", "indoor", "--rgb", rgb, "--budget", "20", "--roi", tmp_path / "nope.png",
                "--out", tmp_path / "p2"]) == 2
    assert "nope.png: --roi mask not found" in capsys.readouterr().err
    # NaN in a Q map names the file and the flag
    q = tmp_path / "q.npz"
    np.savez(q, q=np.full(frame.shape, np.nan, np.float32))
    assert _rc(["pattern", "--kind", "importance", "--rgb", rgb, "--q", q, "--budget", "20", "--out",
                tmp_path / "x.csv"]) == 2
    assert "q.npz (--q): importance map must be finite" in capsys.readouterr().err
    # --depth-scale 0 is refused at parse time, naming the flag
    assert _rc(["complete", "--model", "indoor", "--rgb", rgb, "--sparse", bom, "--out", tmp_path / "d3.png",
                "--depth-scale", "0"]) == 2
    assert "argument --depth-scale: must be a finite number in (0, 1e+09] per metre" in capsys.readouterr().err
    # one broken folder of QGUIDE_MODEL_PATH does not hide the other models
    broken = tmp_path / "models" / "broken"
    broken.mkdir(parents=True)
    (broken / "model.json").write_text("{not json")
    monkeypatch.setenv("QGUIDE_MODEL_PATH", str(tmp_path / "models"))
    assert _rc(["models"]) == 0
    out = capsys.readouterr()
    assert "indoor" in out.out.split() and "model 'broken' is not usable" in out.err
    # random_valid in the CLI names what the CLI offers, not a Python keyword
    assert _rc(["sample", "--model", "indoor", "--rgb", rgb, "--budget", "20", "--kind", "random_valid",
                "--out", tmp_path / "p3"]) == 2
    err = capsys.readouterr().err
    assert "--kind random_valid" in err and "valid=" not in err


# ---------------------------------------------------------------- finding 2: run folders verified
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    rundir = tmp_path_factory.mktemp("run29") / "run"
    assert qguide_main(["run", "tiny", "--out", str(rundir), "--quiet", "--set", "data.sources.0.options.frames=6",
                        "--set", "evaluation.figures=0", "--set", "evaluation.bootstrap=50"]) == 0
    return rundir


def test_finding2_from_run_checks_the_hashes_status_checks(tiny_run, tmp_path, capsys):
    import shutil

    from qguide.core.errors import QGuideError
    from qguide.pipeline.layout import RunLayout
    from qguide.predictors import create_predictor
    from qguide.sensor.sampler import Sampler

    Sampler.from_run(tiny_run)  # intact: loads
    run = tmp_path / "r"
    shutil.copytree(tiny_run, run)
    lay = RunLayout(run)
    doc = json.loads(lay.sigma_file.read_text())
    doc["importance"]["sigma"] = 2 * doc["importance"]["sigma"]
    lay.sigma_file.write_text(json.dumps(doc))  # an edited sigma.json
    with pytest.raises(ConfigError, match=r"sigma.json: changed .* since stage sigma finished"):
        Sampler.from_run(run)
    assert _rc(["status", run]) == 0 and "stale (outputs changed" in capsys.readouterr().out
    shutil.copyfile(tiny_run / "sigma" / "sigma.json", lay.sigma_file)
    nan = tmp_path / "nan.safetensors"
    shutil.copyfile(lay.checkpoint("importance"), nan)
    shutil.copyfile(str(lay.checkpoint("importance")) + ".json", str(nan) + ".json")
    _nan_weights(nan)
    with pytest.raises(QGuideError, match=r"nan.safetensors: tensor .* non-finite weight"):
        create_predictor("fusionnet", checkpoint=nan)  # weights are checked finite wherever they are loaded
    shutil.copyfile(nan, lay.checkpoint("importance"))  # NaN weights in the run
    with pytest.raises(ConfigError, match=r"recon_importance/best.safetensors: changed"):
        Sampler.from_run(run)
    png = tmp_path / "f.png"
    Image.fromarray(load_reference_split(tiny_run / "data", "test")[0].rgb).save(png)
    assert _rc(["sample", "--model", run, "--rgb", png, "--budget", "0.01", "--out", tmp_path / "p"]) == 2
    assert not (tmp_path / "p").exists()


# ---------------------------------------------------------------- every numeric Sampler argument
@pytest.mark.parametrize("option,value", [
    ("qhat_scale", 0), ("qhat_scale", 1.5), ("qhat_scale", float("nan")), ("scale_tolerance", -0.1),
    ("scale_tolerance", float("inf")), ("batch_size", 0), ("batch_size", 2.0), ("batch_size", True)])
def test_sampler_options_are_range_checked(option, value):
    from qguide.sensor.sampler import Sampler

    with pytest.raises(ConfigError, match=option):
        Sampler.from_pretrained("indoor", **{option: value})


@pytest.mark.parametrize("kw,needle", [
    ({"train_shape": (0, 0)}, "train_shape"), ({"train_shape": (120, 7)}, "train_shape"),
    ({"train_shape": (12, 16), "train_budget": 193}, "train_budget"), ({"train_budget": 0}, "train_budget"),
    ({"train_budget": 2.5}, "train_budget"), ({"sampling": {"sigma": 0}}, "sampling.sigma"),
    ({"sampling": {"grid_fraction": 1.0}}, "sampling.grid_fraction"), ({"sampling": {"border": -1}}, "border"),
    ({"sampling": {"smoothing": float("inf")}}, "sampling.smoothing"), ({"sampling": {"compactness": 0}}, "compact")])
def test_from_checkpoints_arguments_are_range_checked(kw, needle):
    from qguide.sensor.sampler import Sampler

    with pytest.raises(ConfigError, match=needle):
        Sampler.from_checkpoints(predictor="linear", **kw)


def test_call_arguments_are_range_checked(indoor, frame):
    for kw, needle in (({"budget": 0}, "budget"), ({"budget": 1.0 + 1e-9}, "fraction"),
                       ({"budget": 100, "seed": 2**63}, "seed"), ({"budget": 100, "max_per_row": 0}, "max_per_row"),
                       ({"budget": 100, "min_distance": -1.0}, "min_distance")):
        with pytest.raises(ConfigError, match=needle):
            indoor.pattern(frame.rgb, kind="random", **kw)
    for dt in (0, -1.0, float("nan")):
        with pytest.raises(ConfigError, match="depth_threshold"):
            indoor.sense(frame.depth, np.ones(frame.shape, bool), dt)
    with pytest.raises(ConfigError, match="budget"):
        indoor.sampling_for(frame.shape, 0)


def test_paper_names_of_keys_suggest_the_key(tmp_path):
    from qguide.core.config import load_config

    for paper, key in (("dt", "depth_threshold"), ("b", "budget"), ("DT", "depth_threshold"), ("alpha", "grid_fraction")):
        with pytest.raises(ConfigError, match=rf"unknown key 'sampling.{paper}' \(did you mean 'sampling.{key}'\?\)"):
            load_config("tiny", [f"sampling.{paper}=4"])
    toml = tmp_path / "c.toml"
    toml.write_text("[sampling]\ndt = 4\n")
    with pytest.raises(ConfigError, match=r"did you mean 'sampling.depth_threshold'"):
        load_config(str(toml))


def test_convert_counts_what_it_drops_and_checks_names_first(tmp_path, capsys):
    from qguide.data.synthetic import synthesize_frame

    frames = [synthesize_frame(32, 16, seed=i, name=f"x{i}") for i in range(3)]  # the far street: beyond 65.5 m
    far = sum(int((np.nan_to_num(f.depth) * 1000 > 65535.5).sum()) for f in frames)
    assert far > 0
    convert_dataset({"train": frames[:1], "validation": frames[:1], "test": frames}, tmp_path / "a", depth_scale=1000)
    err = capsys.readouterr().err
    n_test = sum(int((np.nan_to_num(f.depth) * 1000 > 65535.5).sum()) for f in frames)
    assert f"convert test: {n_test} depth pixel(s) beyond 65.535 m" in err

    class Named(list):
        names = ["a/b", "a_b"]  # both sanitise to a_b

    with pytest.raises(DataError, match="both map to file a_b.png \\(nothing was written\\)"):
        convert_dataset({"test": Named(frames[:2])}, tmp_path / "b")
    assert not (tmp_path / "b").exists()
