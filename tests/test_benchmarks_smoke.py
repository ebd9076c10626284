"""Smoke tests of every benchmark: each runs end to end on tiny sizes (never timed) and prints its
measurements; the tests check the lines and the identity checks, never the times."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_online_smoke(capsys):
    mod = _load("bench_online")
    assert mod.main(["--sizes", "320x240", "--repeats", "2", "--ref-repeats", "1", "--backends", "torch",
                     "--device", "cpu", "--stream-frames", "3", "--fps", "1000", "--no-full-res"]) == 0
    out = capsys.readouterr().out  # 320x240: Q-hat is enlarged, the fused resampling and blur run
    for needle in ("RGB -> pattern", "sparse -> dense", "reference computation", "Sampler.stream", "latency",
                   "x reference", "patterns identical", "check='frame': self-check on 3 of 3 frames",
                   "check='sequence': self-check on 3 of 3 frames",  # 3 frames: all in the warm-up
                   "second pass of twopass (the model's rgbd2q", "second pass  p50", "first pass   p50",
                   "rgbd2q       p50",  # the indoor model ships its rgbd2q
                   "second pass, guide inside p50", "guide wait", "sensor       p50",  # the guide ahead, and not
                   "check='background': self-check on 3 of 3 frames"):
        assert needle in out, needle


def test_bench_stream_check_smoke(capsys):
    mod = _load("bench_stream_check")
    assert mod.main(["--size", "64x48", "--frames", "12", "--rounds", "1"]) == 0
    out = capsys.readouterr().out  # 12 frames: frame 10 is checked, in the sequence or in the background
    for needle in ("64x48, B = 31, 12 frames", "sequence   after the warm-up", "background after the warm-up",
                   "checked frames [10]", "reference computation p50"):
        assert needle in out, needle


def test_bench_online_identity_check_on_real_frames(capsys):
    """The fused and the plain pattern steps agree on two real kitchen frames (resized to 320x240)."""
    data = BENCH.parents[1] / "shared" / "data" / "7scenes-redkitchen"  # ../shared/data beside the checkout
    if not (data / "frame-000700.color.jpg").is_file():
        pytest.skip("the kitchen frames are not here")
    mod = _load("bench_online")
    from qguide.sensor.sampler import Sampler

    files = [data / "frame-000700.color.jpg", data / "frame-000750.color.jpg"]
    rows = mod.identity_check(Sampler.from_pretrained("indoor", device="cpu", verbose=False), files, [(320, 240)],
                              0.01)
    assert rows == [(320, 240, 2, 2)]


def test_profile_online_smoke(capsys):
    mod = _load("profile_online")
    assert mod.main(["--quick"]) == 0
    out = capsys.readouterr().out
    assert "Sampler.pattern, 2 calls" in out and "Sampler.complete, 2 calls" in out


# ---- issue 28: a smoke test for every benchmark (the three above, bench_selfcheck in test_selfcheck.py) ----
SMOKED_ELSEWHERE = {"bench_selfcheck": "test_selfcheck.py"}


def test_every_benchmark_has_a_smoke_test():
    here = Path(__file__).read_text(encoding="utf-8")
    for path in BENCH.glob("*.py"):
        other = SMOKED_ELSEWHERE.get(path.stem)
        text = next(Path(__file__).parent.rglob(other)).read_text(encoding="utf-8") if other else here
        assert f'"{path.stem}"' in text or f"{path.name}" in text, f"benchmarks/{path.name} has no smoke test"


def test_bench_synthetic_smoke():
    # a process of its own: its worker processes unpickle the frame function from the script
    r = subprocess.run([sys.executable, str(BENCH / "bench_synthetic.py"), "--quick"], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout
    assert "| 64x48 |" in out and "| 160x96 |" in out and "4 frames at 64x48: 1 process" in out


def test_bench_gaussian_smoke(capsys):
    assert _load("bench_gaussian").main(["--quick", "--repeats", "1", "--ref-repeats", "1", "--frames", "2"]) == 0
    out = capsys.readouterr().out  # the fast picks must be those of the plain reference (exit 1 otherwise)
    assert "Gaussian sampling, 320x190" in out and "speed-up" in out and "workers=" in out and " NO" not in out


def test_bench_qmaps_smoke(capsys):
    assert _load("bench_qmaps").main(["--size", "48x32", "--model-size", "tiny", "--J", "4", "--frames", "1",
                                      "--batch", "2", "--repeats", "1"]) == 0
    out = capsys.readouterr().out  # exit 0: the rasteriser's Q map is find_simplex's
    assert "| pipeline (device, batch 2, channels-last) |" in out and "vs pipeline" in out
    assert "same Q map: yes" in out


@pytest.mark.slow
def test_bench_memory_smoke(capsys):
    rc = _load("bench_memory").main(["--small", "3", "--large", "4", "--size", "32x24"])
    out = capsys.readouterr().out  # tiny datasets measure the interpreter, flat or not: both are answers
    assert rc in (0, 1) and "| qmaps |" in out and "| train |" in out
    assert ("\nflat" in out) == (rc == 0)


@pytest.mark.slow
def test_bench_distributed_qmaps_smoke():
    # a process of its own: the spawned ranks unpickle the worker function from the script
    r = subprocess.run([sys.executable, str(BENCH / "bench_distributed_qmaps.py"), "--frames", "3", "--size", "32",
                        "24", "--J", "2", "--ranks", "2"], capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]  # exit 0: the maps of 1 and 2 ranks are identical
    out = r.stdout
    assert "1 rank(s) x 1 thread" in out and "2 rank(s) x 1 thread" in out and "maps identical: True" in out


@pytest.mark.slow
def test_bench_paper_smoke_on_tiny(tmp_path, capsys):
    assert _load("bench_paper_smoke").main(["--preset", "tiny", "--frames", "4", "--keep", str(tmp_path / "run")]) == 0
    out = capsys.readouterr().out
    assert "tiny preset, 4 synthetic frames" in out and "peak host RSS" in out and "| Random |" in out
    assert (tmp_path / "run" / "table1" / "table1.json").is_file()
