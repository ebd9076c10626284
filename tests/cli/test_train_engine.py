"""``qguide train recon``, ``qguide train rgb2q`` and ``qguide predict-q`` run their pipeline stage
(``recon_<kind>``, ``rgb2q``, ``qhat``) through the engine in ``--out``: the same result as the
pipeline's stage for the same inputs and settings, the engine's ``stage.json``, and its resume
rules (up to date, continued, refused, interrupted, an older qguide's folder taken over)."""

import dataclasses
import json
import shutil

import pytest

from qguide.cli import main
from qguide.core.config import load_config
from qguide.core.store import FrameStore
from qguide.pipeline import run_pipeline
from qguide.training.recipes import ReconSettings, RGB2QTraining

pytestmark = pytest.mark.slow  # each test trains tiny networks; the module runs the pipeline once

OVERRIDES = ["predictor.name=unet", "data.sources.0.options.frames=6", "data.sources.0.options.width=32", "data.sources.0.options.height=24",
             "sampling.J=2",
             "train.recon.epochs=1", "train.rgb2q.epochs=1", "run.workers=1", "run.device=cpu"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The pipeline's stages up to Q-hat on a few tiny frames."""
    rundir = tmp_path_factory.mktemp("train-engine") / "run"
    cfg = load_config(preset="tiny", overrides=OVERRIDES)
    run_pipeline(rundir, cfg, stages=["data", "check", "recon_random", "qmaps", "rgb2q", "qhat"], progress=False,
                 log=lambda _m: None)
    return rundir, cfg


def _flags(cfg, role: str, cls) -> list[str]:
    """The command-line flags of recipe ``train.<role>`` of ``cfg`` (fields of ``cls``) whose value
    is not the flag's default."""
    out = []
    for f in dataclasses.fields(cls):
        v, flag = cfg[f"train.{role}.{f.name}"], "--" + f.name.replace("_", "-")
        if v == f.default:
            continue
        if isinstance(v, bool):
            out.append(flag if v else "--no-" + flag[2:])
        else:
            out += [flag, "none" if v is None else str(v)]
    return out


def _recon_args(rundir, cfg, out, *extra):
    return ["train", "recon", "--data", rundir / "data", "--model", cfg.predictor.name, "--size", cfg.predictor.size,
            "--budget", cfg.sampling.budget, "--depth-threshold", cfg.sampling.depth_threshold, "--metric",
            cfg.sampling.metric, "--seed", cfg.run.seed, "--device", cfg.run.device, "--quiet", "--out", out,
            *_flags(cfg, "recon", ReconSettings), *extra]


def _main(args) -> int:
    return main([str(a) for a in args])


def _manifest(folder):
    return json.loads((folder / "stage.json").read_text())


def _mtimes(folder):
    return {p.name: p.stat().st_mtime_ns for p in folder.iterdir() if p.name not in ("stage.json", ".lock")}  # the lock: the engine's


def test_train_recon_is_the_pipelines_recon_random(run, tmp_path, capsys):
    rundir, cfg = run
    out = tmp_path / "rand"
    assert _main(_recon_args(rundir, cfg, out)) == 0
    assert f"best checkpoint: {out / 'best.safetensors'} (" in capsys.readouterr().out
    assert (out / "best.safetensors").read_bytes() == (rundir / "recon_random" / "best.safetensors").read_bytes()
    man, ref = _manifest(out), _manifest(rundir / "recon_random")
    assert man["status"] == "done" and man["config"] == ref["config"]  # the stage's keys, the same values
    assert set(man["outputs"]) == set(ref["outputs"])


def test_train_recon_resumes_continues_and_refuses(run, tmp_path, capsys):
    rundir, cfg = run
    out = tmp_path / "rand"
    assert _main(_recon_args(rundir, cfg, out)) == 0
    before, fp = _mtimes(out), _manifest(out)["fingerprint"]
    assert _main(_recon_args(rundir, cfg, out)) == 0  # up to date: nothing rewritten
    assert _mtimes(out) == before and "best checkpoint:" in capsys.readouterr().out
    assert _main(_recon_args(rundir, cfg, out, "--lr", "0.002")) == 2  # another setting: refused, kept
    assert "other parameters" in capsys.readouterr().err and _mtimes(out) == before
    # interrupted (stage.json says running): the files are kept and the training loop resumes on them
    man = _manifest(out)
    (out / "stage.json").write_text(json.dumps({**man, "status": "running"}))
    (out / "done.json").unlink()
    assert _main(_recon_args(rundir, cfg, out)) == 0
    assert _manifest(out)["status"] == "done" and _manifest(out)["fingerprint"] == fp
    assert {k: v for k, v in _mtimes(out).items() if k != "done.json"} == {
        k: v for k, v in before.items() if k != "done.json"}
    # raising --epochs continues the run from its last epoch (as the training loop allows)
    assert _main(_recon_args(rundir, cfg, out, "--epochs", "2")) == 0
    assert len((out / "log.csv").read_text().splitlines()) == 3  # header + epochs 1 and 2
    assert _manifest(out)["config"]["train.recon.epochs"] == 2 and _manifest(out)["status"] == "done"


def test_train_recon_takes_over_an_older_qguides_folder(run, tmp_path, capsys):
    rundir, cfg = run
    out, other = tmp_path / "rand", tmp_path / "other"
    assert _main(_recon_args(rundir, cfg, out)) == 0
    shutil.copytree(out, other)
    (out / "stage.json").unlink()  # as an older qguide left it: the training loop's files alone
    before = _mtimes(out)
    assert _main(_recon_args(rundir, cfg, out)) == 0
    assert _mtimes(out) == before and _manifest(out)["status"] == "done"
    # one of another configuration: the training loop refuses it, and the folder stays as it was
    (other / "stage.json").unlink()
    assert _main(_recon_args(rundir, cfg, other, "--seed", "3")) == 2
    assert "different configuration" in capsys.readouterr().err and not (other / "stage.json").exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")  # not a training folder: refused, untouched
    assert _main(_recon_args(rundir, cfg, tmp_path / "mine")) == 2
    assert "no stage.json" in capsys.readouterr().err
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["notes.txt"]


def test_train_recon_on_fixed_patterns_reads_the_recipe_of_its_kind(run, tmp_path, capsys):
    """A grid network trains with the fixed kinds' recipe (``train.recon_finetune``), from the
    given weights (``from_rand``), on the pattern files of ``--patterns``."""
    from qguide.core.store import PatternStore
    from qguide.patterns import grid_pattern

    rundir, cfg = run
    pats = PatternStore(tmp_path / "pats")
    for split in ("train", "validation"):
        for f in (rundir / "data" / split / "RGB").glob("*.png"):
            pats.save_mask(split, f.stem, grid_pattern((24, 32), 15))
    init = rundir / "recon_random" / "best.safetensors"
    args = _recon_args(rundir, cfg, tmp_path / "grid", "--pattern", "grid", "--patterns", tmp_path / "pats",
                       "--init-checkpoint", init)
    assert _main(args) == 0
    man = _manifest(tmp_path / "grid")
    assert man["config"]["train.recon_finetune.from_rand"] is True and "train.recon.epochs" not in man["config"]
    assert _main([*args[:-2]]) == 2  # without the starting weights: other parameters
    assert "other parameters" in capsys.readouterr().err


def test_train_rgb2q_and_predict_q_are_the_pipelines_stages(run, tmp_path, capsys):
    rundir, cfg = run
    out = tmp_path / "rgb2q"
    args = ["train", "rgb2q", "--data", rundir / "data", "--qmaps", rundir / "qmaps", "--model", cfg.rgb2q.name,
            "--size", cfg.rgb2q.size, "--depth-threshold", cfg.sampling.depth_threshold,
            "--seed", cfg.run.seed, "--device", cfg.run.device, "--quiet", "--out", out,
            *_flags(cfg, "rgb2q", RGB2QTraining)]  # train.rgb2q.adversarial among them where not the default
    assert _main([*args, "--power", "0.5"]) == 2  # the target's power is the method's, not a flag's
    assert "the target's power is the method's 0.25" in capsys.readouterr().err and not out.exists()
    assert _main(args) == 0
    assert (out / "best.safetensors").read_bytes() == (rundir / "rgb2q" / "best.safetensors").read_bytes()
    assert _manifest(out)["config"] == _manifest(rundir / "rgb2q")["config"]
    capsys.readouterr()
    assert _main(args) == 0 and "best checkpoint:" in capsys.readouterr().out
    ck = rundir / "rgb2q" / "best.safetensors"
    pq = ["predict-q", "--model", ck, "--data", rundir / "data", "--device", "cpu", "--out", tmp_path / "qh"]
    for split in ("test", "validation"):  # one --out for several splits, each its own stage.json
        assert _main([*pq, "--split", split]) == 0
        assert f"to {tmp_path / 'qh' / split}" in capsys.readouterr().out
        for f in (rundir / "qhat" / split).glob("*.npz"):
            assert (tmp_path / "qh" / split / f.name).read_bytes() == f.read_bytes()
    assert _main([*pq, "--split", "test"]) == 0 and "up to date" in capsys.readouterr().out
    victim = next((tmp_path / "qh" / "test").glob("*.npz"))
    want = victim.read_bytes()
    victim.write_bytes(b"edited")
    assert _main([*pq, "--split", "test"]) == 0 and victim.read_bytes() == want
    other = [a if a != out else tmp_path / "rgb2q-seed1" for a in args]
    assert _main([*other, "--seed", "1"]) == 0
    assert _main([*pq[:2], tmp_path / "rgb2q-seed1" / "best.safetensors", *pq[3:], "--split", "test"]) == 2
    assert "other parameters" in capsys.readouterr().err
    (tmp_path / "qh" / "test" / "stage.json").unlink()  # an older qguide's maps: made again
    victim.write_bytes(b"stale")
    assert _main([*pq, "--split", "test"]) == 0 and victim.read_bytes() == want
    assert FrameStore(tmp_path / "qh", "qhat").load("test", victim.stem).shape == (24, 32)
