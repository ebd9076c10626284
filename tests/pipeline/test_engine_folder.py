"""One stage run by the engine in a folder of its own (``execute_in_folder``), and ``qguide qmaps`` on it.

The folder resumes and is verified as a run's stage is: a finished folder is skipped, a damaged
per-frame file is recomputed (and only it), an interrupted one keeps what it wrote, and a folder
made with other parameters is refused rather than cleared.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from qguide.cli import main
from qguide.core.config import defaults
from qguide.data import write_depth, write_rgb
from qguide.core.errors import ConfigError
from qguide.pipeline.engine import Stage, UndeclaredRead, execute_in_folder
from qguide.core.store import FrameStore

NAMES = ("a", "b", "c")


def _stage(calls: list, reads=("sampling.J", "run.seed"), salt=()):
    def body(ctx):
        store = FrameStore(ctx.run.rundir, "q")
        done = []
        for n in NAMES:
            if not store.has("test", n):
                store.save("test", n, np.full((2, 3), ctx.cfg.sampling.J + ctx.cfg.run.seed, np.float32))
                done.append(n)
        calls.append(done)
        return {"computed": len(done)}

    return Stage("toy", (), reads, body, "toy maps", per_frame=True, salt=salt)


def test_folder_stage_is_skipped_verified_and_resumed(tmp_path):
    calls: list = []
    cfg, out = defaults(), tmp_path / "out"
    assert execute_in_folder(out, _stage(calls), cfg, log=lambda m: None)
    assert calls == [list(NAMES)]
    man = json.loads((out / "stage.json").read_text())
    assert man["status"] == "done" and set(man["outputs"]) == {f"test/{n}.npz" for n in NAMES}
    assert man["config"] == {"sampling.J": 100, "run.seed": 0}
    assert not execute_in_folder(out, _stage(calls), cfg, log=lambda m: None)  # up to date
    assert len(calls) == 1
    b = out / "test" / "b.npz"
    keep_a = (out / "test" / "a.npz").stat().st_mtime_ns
    b.write_bytes(b"damaged")
    assert execute_in_folder(out, _stage(calls), cfg, log=lambda m: None)
    assert calls[-1] == ["b"] and (out / "test" / "a.npz").stat().st_mtime_ns == keep_a
    assert FrameStore(out, "q").load("test", "b")[0, 0] == 100
    # interrupted: status running with the same fingerprint keeps the written maps
    man = json.loads((out / "stage.json").read_text())
    man["status"] = "running"
    (out / "stage.json").write_text(json.dumps(man))
    (out / "test" / "c.npz").unlink()
    assert execute_in_folder(out, _stage(calls), cfg, log=lambda m: None)
    assert calls[-1] == ["c"]


def test_folder_of_other_parameters_is_refused_not_cleared(tmp_path):
    calls: list = []
    out = tmp_path / "out"
    execute_in_folder(out, _stage(calls), defaults(), log=lambda m: None)
    other = defaults()
    other.set("sampling.J", 7)
    with pytest.raises(ConfigError, match="stage.json.*other parameters"):
        execute_in_folder(out, _stage(calls), other, log=lambda m: None)
    with pytest.raises(ConfigError, match="other parameters"):  # the salt is part of the fingerprint too
        execute_in_folder(out, _stage(calls, salt=(("data", "/elsewhere"),)), defaults(), log=lambda m: None)
    assert len(list((out / "test").glob("*.npz"))) == 3 and len(calls) == 1
    base = defaults()
    base.set("run.workers", 3)  # inert: not part of the fingerprint
    assert not execute_in_folder(out, _stage(calls), base, log=lambda m: None)


def test_folder_continues_under_resumable_keys_only(tmp_path):
    """A key named ``resumable`` continues the folder's outputs (the body gets them back); any
    other change is still refused."""
    calls: list = []
    out = tmp_path / "out"
    execute_in_folder(out, _stage(calls), defaults(), log=lambda m: None)
    more = defaults()
    more.set("sampling.J", 7)
    assert execute_in_folder(out, _stage(calls), more, log=lambda m: None, resumable=("sampling.J",))
    assert calls[-1] == []  # every map kept: the body resumed on them
    man = json.loads((out / "stage.json").read_text())
    assert man["status"] == "done" and man["config"]["sampling.J"] == 7
    assert not execute_in_folder(out, _stage(calls), more, log=lambda m: None, resumable=("sampling.J",))
    both = more.copy()
    both.set("run.seed", 1)
    with pytest.raises(ConfigError, match="other parameters"):
        execute_in_folder(out, _stage(calls), both, log=lambda m: None, resumable=("sampling.J",))


def test_folder_of_an_older_qguide_is_adopted_or_refused(tmp_path):
    out = tmp_path / "old"
    FrameStore(out, "q").save("test", "a", np.zeros((2, 3), np.float32))
    calls: list = []
    with pytest.raises(ConfigError, match="no stage.json"):
        execute_in_folder(out, _stage(calls), defaults(), log=lambda m: None, adopt=lambda f: False)
    assert execute_in_folder(out, _stage(calls), defaults(), log=lambda m: None, adopt=lambda f: True)
    assert calls == [["b", "c"]] and json.loads((out / "stage.json").read_text())["status"] == "done"

    def fails(ctx):
        raise ConfigError("the body refuses these files")

    other = tmp_path / "other"
    FrameStore(other, "q").save("test", "a", np.zeros((2, 3), np.float32))
    with pytest.raises(ConfigError, match="refuses"):  # left as it was found: no stage.json
        execute_in_folder(other, Stage("toy", (), (), fails, "toy"), defaults(), adopt=lambda f: True)
    assert not (other / "stage.json").exists() and (other / "test" / "a.npz").is_file()


def test_folder_created_by_a_failed_stage_is_removed(tmp_path):
    def fails(ctx):
        raise ConfigError("bad input found late")

    with pytest.raises(ConfigError, match="late"):
        execute_in_folder(tmp_path / "new", Stage("toy", (), (), fails, "toy"), defaults(), log=lambda m: None)
    assert not (tmp_path / "new").exists()
    (tmp_path / "given").mkdir()  # a folder the user made is kept (only stage.json in it)
    with pytest.raises(ConfigError, match="late"):
        execute_in_folder(tmp_path / "given", Stage("toy", (), (), fails, "toy"), defaults(), log=lambda m: None)
    assert (tmp_path / "given").is_dir()


def test_folder_with_foreign_files_is_refused_and_kept(tmp_path):
    out = tmp_path / "mine"
    (out / "notes").mkdir(parents=True)
    (out / "notes" / "keep.txt").write_text("mine")
    with pytest.raises(ConfigError, match="no stage.json"):
        execute_in_folder(out, _stage([]), defaults(), log=lambda m: None)
    assert (out / "notes" / "keep.txt").read_text() == "mine" and not (out / "stage.json").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert execute_in_folder(empty, _stage([]), defaults(), log=lambda m: None)


def test_folder_stage_reads_only_what_it_declares(tmp_path):
    with pytest.raises(UndeclaredRead, match="sampling.J"):
        execute_in_folder(tmp_path / "o", _stage([], reads=("run.seed",)), defaults(), log=lambda m: None)
    with pytest.raises(ValueError, match="upstream"):
        execute_in_folder(tmp_path / "o2", Stage("x", ("data",), (), lambda c: {}, "x"), defaults())


def _dataset(root, h=24, w=32):
    for split, k in (("train", 2), ("validation", 1), ("test", 1)):
        for i in range(k):
            yy, xx = np.mgrid[:h, :w]
            write_rgb(root / split / "RGB" / f"f{i}.png", np.stack([yy * 8, xx * 6, yy + xx], -1).astype(np.uint8))
            write_depth(root / split / "GT" / f"f{i}.png", (5 + 0.2 * xx + (xx > 16) * 10).astype(np.float32))
    return root


def test_qmaps_command_resumes_through_the_engine(tmp_path, capsys):
    d = _dataset(tmp_path / "d")
    args = ["qmaps", "--data", d, "--out", tmp_path / "q", "-J", "2", "--workers", "1", "--quiet", "--budget", "20"]
    assert main([str(a) for a in args]) == 0
    man = json.loads((tmp_path / "q" / "stage.json").read_text())
    assert man["status"] == "done" and man["info"]["computed"] == 4 and man["info"]["budget"] == 20
    assert man["config"]["sampling.J"] == 2 and man["config"]["sampling.budget"] == 20.0
    assert "run.device" not in man["config"]  # an interpolating predictor runs on the host
    victim = tmp_path / "q" / "test" / "f0.npz"
    want = victim.read_bytes()
    victim.write_bytes(b"edited")
    capsys.readouterr()
    assert main([str(a) for a in args]) == 0
    assert victim.read_bytes() == want
    assert json.loads((tmp_path / "q" / "stage.json").read_text())["info"]["computed"] == 1
    assert main([str(a) for a in args]) == 0 and "up to date" in capsys.readouterr().out
    assert main([str(a) for a in [*args[:-2], "--budget", "21"]]) == 2
    assert "other parameters" in capsys.readouterr().err


# ---------------------------------------------------------------- lock
#: a second process: runs the toy stage in OUT, its body waiting until GO exists (signalled by READY)
_HOLDER = """
import sys, time
from pathlib import Path
import numpy as np
from qguide.core.config import defaults
from qguide.core.store import FrameStore
from qguide.pipeline.engine import Stage, execute_in_folder

out, ready, go = map(Path, sys.argv[1:4])

def body(ctx):
    FrameStore(ctx.run.rundir, "q").save("test", "a", np.zeros((2, 3), np.float32))
    ready.write_text("in the body")
    while not go.exists():
        time.sleep(0.05)
    return {"computed": 1}

execute_in_folder(out, Stage("toy", (), ("sampling.J", "run.seed"), body, "toy", per_frame=True), defaults(),
                  progress=False, log=lambda m: None)
"""


def _start_holder(tmp_path, out):
    import os
    import subprocess
    import sys
    import time

    ready, go = tmp_path / "ready", tmp_path / "go"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    p = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out), str(ready), str(go)], env=env)
    while not ready.exists():  # the holder is inside its stage, lock held
        assert p.poll() is None, "the holding process ended early"
        time.sleep(0.05)
    return p, go


def test_a_second_process_on_the_same_folder_is_refused_at_once_and_writes_nothing(tmp_path, capsys):
    """execute_in_folder locks its folder: while one process runs a stage there, another (here the
    test's, and a command on the same --out) fails in one line naming the folder and changes nothing."""
    out = tmp_path / "out"
    p, go = _start_holder(tmp_path, out)
    try:
        before = sorted((q.relative_to(out).as_posix(), q.stat().st_mtime_ns) for q in out.rglob("*"))
        calls: list = []
        with pytest.raises(ConfigError, match=f"{out}: in use by pid {p.pid} ") as exc:
            execute_in_folder(out, _stage(calls), defaults(), log=lambda m: None)
        assert "\n" not in str(exc.value) and calls == []
        data = tmp_path / "data"
        _dataset(data)
        assert main(["qmaps", "--data", str(data), "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"{out}: in use by pid {p.pid}" in err[0], err
        assert sorted((q.relative_to(out).as_posix(), q.stat().st_mtime_ns) for q in out.rglob("*")) == before
    finally:
        go.write_text("go")
        assert p.wait(timeout=120) == 0
    # released on exit: the folder is the holder's finished stage again, whose lock file is no output
    stage = json.loads((out / "stage.json").read_text())
    assert ".lock" not in stage["outputs"] and (out / ".lock").is_file()


def test_the_lock_of_a_killed_process_dies_with_it(tmp_path):
    """kill -9 inside the stage: flock is released by the kernel, the next call resumes the folder."""
    import signal

    out = tmp_path / "out"
    p, _ = _start_holder(tmp_path, out)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=60)
    calls: list = []
    assert execute_in_folder(out, _stage(calls), defaults(), log=lambda m: None)
    assert calls == [["b", "c"]]  # "a", written before the kill under the same fingerprint, is kept
