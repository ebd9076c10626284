"""Smoke tests of the benchmarks issue #30 touched: they run end to end on tiny sizes (never timed)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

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
                   "x reference", "patterns identical"):
        assert needle in out, needle


def test_profile_online_smoke(capsys):
    mod = _load("profile_online")
    assert mod.main(["--quick"]) == 0
    out = capsys.readouterr().out
    assert "Sampler.pattern, 2 calls" in out and "Sampler.complete, 2 calls" in out
