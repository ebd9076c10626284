"""Smoke tests of the benchmarks issue #30 touched: they run end to end on tiny sizes (never timed)."""

from __future__ import annotations

import importlib.util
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
                   "x reference", "patterns identical"):
        assert needle in out, needle


def test_bench_online_identity_check_on_real_frames(capsys):
    """The fused and the plain pattern steps agree on two real kitchen frames (resized to 320x240)."""
    data = BENCH.parents[1] / "shared" / "data" / "7scenes-redkitchen"  # ../shared/data beside the checkout
    if not (data / "frame-000700.color.jpg").is_file():
        pytest.skip("the kitchen frames are not here")
    mod = _load("bench_online")
    from qguide.sampler import Sampler

    files = [data / "frame-000700.color.jpg", data / "frame-000750.color.jpg"]
    rows = mod.identity_check(Sampler.from_pretrained("indoor", device="cpu", verbose=False), files, [(320, 240)],
                              0.01)
    assert rows == [(320, 240, 2, 2)]


def test_profile_online_smoke(capsys):
    mod = _load("profile_online")
    assert mod.main(["--quick"]) == 0
    out = capsys.readouterr().out
    assert "Sampler.pattern, 2 calls" in out and "Sampler.complete, 2 calls" in out
