"""Smoke tests of the study scripts that no other test runs (compare_with_linear, rgb2q_study,
scaling_study, leave_one_room_out, blur_order_study, native_completion_study, ...) on a tiny run, and the rule that every script uses qguide's public API only.

The other scripts have their smoke tests beside the code they study: make_pretrained,
transfer_study, transfer_mix and correction_bound_study in test_sampler.py, completion_study in
test_selfcheck.py, twopass_rule_study in test_twopass.py, pattern_check_study in test_patterncheck.py.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pytest

from qguide.core.config import load_config
from qguide.pipeline import Run, run_pipeline

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
BENCHMARKS = SCRIPTS.parent / "benchmarks"
SMOKED_ELSEWHERE = {"make_pretrained": "test_sampler.py", "transfer_study": "test_sampler.py",
                    "transfer_mix": "test_sampler.py", "correction_bound_study": "test_sampler.py",
                    "completion_study": "test_selfcheck.py", "twopass_rule_study": "test_twopass.py",
                    "video_prior_study": "test_twopass.py", "pattern_check_study": "test_patterncheck.py"}
SMOKED_HERE = ("compare_with_linear", "rgb2q_study", "scaling_study", "leave_one_room_out", "blur_order_study",
               "twopass_scale_study", "learned_map_check", "native_completion_study")


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _private_uses(path: Path) -> list[str]:
    """Imports of private qguide code, of pipeline modules, of other scripts, and sys.path edits."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    local = {p.stem for p in SCRIPTS.glob("*.py")} | {p.stem for p in BENCHMARKS.glob("*.py")}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            mods, names = [node.module], [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            mods, names = [a.name for a in node.names], []
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Attribute) and \
                getattr(node.value.value, "id", None) == "sys" and node.value.attr == "path":
            out.append(f"line {node.lineno}: sys.path.{node.attr}")
            continue
        else:
            continue
        for m in mods:
            parts = m.split(".")
            if parts[0] in local:
                out.append(f"line {node.lineno}: imports the script {m}")
            elif parts[0] == "qguide" and (any(p.startswith("_") for p in parts) or parts[1:2] == ["pipeline"]
                                           and len(parts) > 2):
                out.append(f"line {node.lineno}: imports {m}")
        out += [f"line {node.lineno}: imports {n}" for n in names if n.startswith("_") and node.module.startswith("qguide")]
    return out


@pytest.mark.parametrize("path", sorted(SCRIPTS.glob("*.py")) + sorted(BENCHMARKS.glob("*.py")), ids=lambda p: p.name)
def test_public_api_only(path):
    assert _private_uses(path) == []


def test_the_rule_catches_private_uses(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import sys\nsys.path.insert(0, 'x')\nfrom qguide.core._hidden import read_json\n"
                   "from qguide.pipeline.recon_stages import train_config\nfrom qguide.sensor.sampler import _resize\n"
                   "import transfer_study\n")
    assert len(_private_uses(bad)) == 5


def test_every_script_has_a_smoke_test():
    tests = Path(__file__).resolve().parent
    for name in {p.stem for p in SCRIPTS.glob("*.py")}:
        if name in SMOKED_HERE:
            continue
        assert name in SMOKED_ELSEWHERE, f"scripts/{name}.py has no smoke test"
        found = list(tests.rglob(SMOKED_ELSEWHERE[name]))  # tests/ mirrors src/: the file is in a subfolder
        assert len(found) == 1 and f"{name}.py" in found[0].read_text(encoding="utf-8"), name


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    rundir = tmp_path_factory.mktemp("scripts") / "run"
    run_pipeline(rundir, load_config("tiny", ["data.sources.0.options.frames=6", "evaluation.figures=1", "run.workers=1"]),
                 progress=False, log=lambda _m: None)
    return rundir


@pytest.mark.slow
def test_compare_with_linear(tiny_run, capsys):
    assert _load(SCRIPTS / "compare_with_linear.py").main([str(tiny_run), "--patterns", "2"]) == 0
    out = capsys.readouterr().out
    assert "x 2 random patterns" in out and "| DepthReconRand (fusionnet) |" in out
    assert "| linear interpolation |" in out and "mean Spearman" in out


@pytest.mark.slow
def test_rgb2q_study_on_variants(tiny_run, capsys):
    mod = _load(SCRIPTS / "rgb2q_study.py")
    assert mod.main(["--run", str(tiny_run), "--name", "base", "--max-frames", "2"]) == 0
    assert mod.main(["--run", str(tiny_run), "--name", "lr", "--set", "train.rgb2q.lr=0.001", "--max-frames", "2"]) == 0
    rows = json.loads((tiny_run / "rgb2q_study.json").read_text())
    assert [r["name"] for r in rows] == ["base", "lr"]
    for r in rows:
        for key in ("plain", "flip_tta"):
            for net in ("depthreconrand", "linear"):
                x = r[key][net]
                assert x["vs_grid"] == pytest.approx(x["importance_rmse"] / x["grid_rmse"] - 1, abs=1e-3)
    base, lr = (Run.open(tiny_run / "variants" / n) for n in ("base", "lr"))
    # base: the run's own translator, taken over; lr: trained again, everything upstream taken over
    assert os.stat(base.path("rgb2q")).st_ino == os.stat(tiny_run / "rgb2q" / "best.safetensors").st_ino
    assert os.stat(lr.path("rgb2q")).st_ino != os.stat(tiny_run / "rgb2q" / "best.safetensors").st_ino
    q = sorted(p.relative_to(tiny_run / "qmaps") for p in (tiny_run / "qmaps").rglob("*.npz"))
    assert q and all(os.stat(lr.dir("qmaps") / p).st_ino == os.stat(tiny_run / "qmaps" / p).st_ino for p in q)
    assert rows[0]["train_seconds"] < 60 and rows[1]["set"] == ["train.rgb2q.lr=0.001"]
    assert mod.main(["--run", str(tiny_run), "--name", "bad", "--set", "rgb2q.nope=1"]) == 2
    assert "rgb2q_study: error:" in capsys.readouterr().err
    assert mod.main(["--run", str(tiny_run), "--name", "bad", "--set", "run.seed=1"]) == 2
    assert "--seed S" in capsys.readouterr().err
    # the ensemble switch of the study itself: the run's translator plus one trained with seed 1, averaged
    assert mod.main(["--run", str(tiny_run), "--name", "ens", "--ensemble", "2", "--max-frames", "1"]) == 0
    ens = tiny_run / "rgb2q_study" / "ens"
    assert (ens / "ensemble2.safetensors").is_file() and (ens / "seed1" / "best.safetensors").is_file()
    row = json.loads((tiny_run / "rgb2q_study.json").read_text())[-1]
    assert row["name"] == "ens" and row["ensemble"] == 2 and "test_spearman" in row["plain"]


@pytest.mark.slow
def test_scaling_study_one_point(tmp_path, capsys):
    sets = ["data.sources.0.options.width=64", "data.sources.0.options.height=48", "rgb2q.size=tiny", "train.rgb2q.epochs=1", "sampling.J=4",
            "run.workers=1", "evaluation.bootstrap=20", "evaluation.figures=1", "sampling.search.sigma=[2.0]"]
    argv = ["--out", str(tmp_path), "--axes", "frames", "--frame-counts", "6"] + sum((["--set", s] for s in sets), [])
    assert _load(SCRIPTS / "scaling_study.py").main(argv) == 0
    assert "1 points ->" in capsys.readouterr().out
    (point,) = json.loads((tmp_path / "scaling.json").read_text())["points"]
    assert point["name"] == "frames_6" and point["m"]["frames"] and point["m"]["frame_shape"] == [48, 64]
    assert set(point["m"]["rmse"]) >= {"random", "grid", "importance", "oracle"}
    assert "frames_6" in (tmp_path / "scaling.md").read_text() or "6 frames" in (tmp_path / "scaling.md").read_text()
    assert (tmp_path / "scaling.png").stat().st_size > 0


@pytest.mark.slow
def test_leave_one_room_out_on_a_tiny_model(tiny_run, tmp_path, capsys):
    """The tiny run packaged as a model, on its own test split as a room and at home: every measure
    follows from completion_study's summary, the table names both, and a rerun resumes."""
    from qguide.sensor.models import package_run

    model = tmp_path / "tinymodel"
    package_run(tiny_run, model, "tinymodel", description="tiny test model")
    case = f"{model}@{tiny_run / 'data'}"
    argv = ["--out", str(tmp_path / "loro"), "--max-frames", "2", "--row", f"tiny -> tiny={case}",
            "--home", f"tiny at home={case}"]
    mod = _load(SCRIPTS / "leave_one_room_out.py")
    assert mod.main(argv) == 0
    doc = json.loads((tmp_path / "loro" / "leave_one_room_out.json").read_text())
    (row,), (home,) = doc["rows"], doc["home"]
    summary = json.loads((tmp_path / "loro" / "0-tiny-tiny" / "summary.json").read_text())["summary"]
    imp, grd = summary["importance"], summary["grid"]
    m = row["measures"]
    n = imp["frames"]
    assert 1 <= n <= 2 and m["frames"] == n and m["importance"]["auto"] == imp["auto"]
    assert m["a_auto_vs_linear"] == pytest.approx(imp["auto"] / imp["linear"] - 1)
    assert m["b_importance_auto_vs_grid_linear"] == pytest.approx(imp["auto"] / grd["linear"] - 1)
    assert m["c_importance_linear_vs_grid_linear"] == pytest.approx(imp["linear"] / grd["linear"] - 1)
    assert m["d_network_share"]["importance"] == imp["auto_chose_network"]
    assert home["measures"]["importance_network_vs_grid_network"] == pytest.approx(imp["network"] / grd["network"] - 1)
    md = (tmp_path / "loro" / "leave_one_room_out.md").read_text()
    assert f"| tiny -> tiny | {n} |" in md and f"| tiny at home | {n} |" in md and "of 1 rooms" in md
    assert "python scripts/completion_study.py --model" in md
    capsys.readouterr()
    assert mod.main(argv) == 0  # resumed: completion_study finds its rows and recomputes no frame
    assert json.loads((tmp_path / "loro" / "leave_one_room_out.json").read_text())["rows"] == doc["rows"]
    assert mod.main(["--out", str(tmp_path / "home"), "--max-frames", "1", "--home", f"tiny at home={case}"]) == 0
    md = (tmp_path / "home" / "leave_one_room_out.md").read_text()
    assert "## At home" in md and "Rooms the model never saw" not in md  # no empty table


def test_leave_one_room_out_refuses_a_bad_case(tmp_path, capsys):
    mod = _load(SCRIPTS / "leave_one_room_out.py")
    assert mod.main(["--out", str(tmp_path), "--row", "no model here"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "LABEL=MODEL@DATA" in err[0]
    assert mod.main(["--out", str(tmp_path)]) == 2
    assert "at least one --row or --home" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def _seven_scenes_frame_and_model(tiny_run, tmp_path):
    """The tiny run packaged as a model, and one 7-Scenes-layout frame at twice its size."""
    import cv2

    from qguide.data.synthetic import synthesize_frame
    from qguide.sensor.models import package_run

    model = tmp_path / "tinymodel"
    package_run(tiny_run, model, "tinymodel", description="tiny test model")
    f = synthesize_frame(128, 96, seed=11)
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "frame-000000.color.jpg"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
    mm = np.where(np.isfinite(f.depth) & (f.depth > 0), np.round(f.depth * 1000.0), 0).clip(0, 65534)
    cv2.imwrite(str(frames / "frame-000000.depth.png"), mm.astype(np.uint16))
    return model, frames


def _study_on_one_frame(tiny_run, tmp_path, script: str):
    """``script`` run on :func:`_seven_scenes_frame_and_model`'s frame (exit 0): its module, the model,
    the JSON path and its content."""
    model, frames = _seven_scenes_frame_and_model(tiny_run, tmp_path)
    mod = _load(SCRIPTS / f"{script}.py")
    out = tmp_path / f"{script}.json"
    assert mod.main(["--model", str(model), "--frames", str(frames / "*.color.jpg"), "--out", str(out)]) == 0
    return mod, model, out, json.loads(out.read_text())


def test_blur_order_study_on_a_frame_twice_the_models_size(tiny_run, tmp_path, capsys):
    """Both blur orders on a 7-Scenes-layout frame at twice the tiny model's size: the Sampler's
    pattern is the Q-hat-resolution order's (the script checks it), every RMSE is written."""
    mod, model, out, doc = _study_on_one_frame(tiny_run, tmp_path, "blur_order_study")
    (row,) = doc["rows"]
    assert row["budget"] == round(0.01 * 128 * 96) and 0 <= row["shared_samples"] <= row["budget"]
    assert row["sampler_is_plain"] is True  # on this frame no near-tie flips a pick
    for k in ("frame", "qhat", "grid"):
        for c in ("linear", "network"):
            assert np.isfinite(row[f"{k}_{c}"]) and row[f"{k}_{c}"] > 0
    assert "blur at frame res" in capsys.readouterr().out
    assert mod.main(["--model", str(model), "--frames", str(tmp_path / "none*.jpg"), "--out", str(out)]) == 2


def test_twopass_scale_study_on_a_frame_twice_the_models_size(tiny_run, tmp_path, capsys):
    """twopass_rule's map on the frame and at the training scale, on a 7-Scenes-layout frame at twice
    the tiny model's size: both patterns hold exactly B with their first pass (the script checks it),
    every RMSE is written; a glob that matches nothing exits 2."""
    mod, model, out, doc = _study_on_one_frame(tiny_run, tmp_path, "twopass_scale_study")
    (row,) = doc["rows"]
    assert doc["kind"] == "twopass_rule" and row["budget"] == round(0.01 * 128 * 96)
    assert 0 <= row["shared_samples"] <= row["budget"]
    assert all(np.isfinite(row[f"{k}_rmse"]) and row[f"{k}_rmse"] > 0 for k in ("frame", "training", "grid"))
    assert "at the training scale" in capsys.readouterr().out
    assert mod.main(["--model", str(model), "--frames", str(tmp_path / "none*.color.jpg"), "--out", str(out)]) == 2


@pytest.mark.slow
def test_learned_map_check_on_a_tiny_model(tiny_run, tmp_path, capsys):
    """scripts/learned_map_check.py on the tiny run's own splits: every pattern and completion per
    frame, the means, and the run's check of the learned map against the rule per completion."""
    from qguide.sensor.models import package_run

    model = tmp_path / "tinymodel"
    package_run(tiny_run, model, "tinymodel", description="tiny test model")
    out = tmp_path / "lmc"
    mod = _load(SCRIPTS / "learned_map_check.py")
    assert mod.main(["--model", str(model), "--data", str(tiny_run / "data"), "--out", str(out)]) == 0
    res = json.loads((out / "learned_map_check.json").read_text())
    assert set(res["summary"]) == {"validation", "test"}
    for split, s in res["summary"].items():
        rows = res["frames"][split]
        assert s["frames"] == len(rows) >= 1
        assert set(s["mean"]) == {f"{p}/{c}" for p in mod.PATTERNS for c in mod.COMPLETIONS}
        assert s["mean"]["twopass/rand"] == pytest.approx(np.mean([r["twopass/rand"] for r in rows]))
        for ch in s["check"].values():
            assert ch["map"] == ("learned" if ch["bound"] < 0 else "rule")
    assert "| validation | rand |" in (out / "learned_map_check.md").read_text()
    assert mod.main(["--model", str(model), "--data", str(tmp_path / "nothing"), "--out", str(out)]) == 2


@pytest.mark.slow
def test_native_completion_study_on_a_tiny_run(tiny_run, tmp_path, capsys):
    """scripts/native_completion_study.py: trains the unshuffled U-Net on the frames at their own size,
    completes the model's patterns with it, interpolation and the model's network, and resumes."""
    mod = _load(SCRIPTS / "native_completion_study.py")
    out = tmp_path / "native"
    args = ["--out", str(out), "--source", f"reference:{tiny_run / 'data'}", "--max-frames", "0,0,0",
            "--size", "tiny", "--epochs", "1", "--room", f"again=reference:{tiny_run / 'data'}", "--model-network"]
    assert mod.main(args) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["network"] == {"size": "tiny", "unshuffle": 4, "prior": "linear"}
    assert set(res["scores"]) == {"test", "again"}
    for sc in res["scores"].values():
        for kind in ("importance", "grid"):
            k = sc[kind]
            assert set(k) == {"linear", "native", "model", "native_vs_linear", "native_lower_on"}
            assert k["native_vs_linear"] == pytest.approx(k["native"] / k["linear"] - 1, abs=1e-3)
    assert "| test (" in capsys.readouterr().out
    assert mod.main(args) == 0  # resumes: the finished network is kept
    again = json.loads((out / "results.json").read_text())["scores"]
    for name, sc in res["scores"].items():  # the same errors; only the latency differs
        assert {k: v for k, v in again[name].items() if k != "forward_ms_p50"} == \
            {k: v for k, v in sc.items() if k != "forward_ms_p50"}
    assert mod.main(["--out", str(tmp_path / "bad"), "--source", "nothing"]) == 2
