"""Sampler.stream: a sequence of frames, RGB2Q one frame ahead; the same results as per-frame calls."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from qguide.data.synthetic import synthesize_frame
from qguide.core.errors import ConfigError, DataError
from qguide.sensor.sampler import Sampler
from qguide.sensor.online import StreamStats
from qguide.sensor.selfcheck import SelfCheck, SequenceCheck, choice_name


@pytest.fixture(scope="module")
def indoor():
    return Sampler.from_pretrained("indoor", device="cpu", verbose=False)


@pytest.fixture(scope="module")
def frames():
    # 320x240 (Q-hat enlarged: the fused path), then the training size 160x120 (no resampling)
    return [synthesize_frame(320, 240, seed=i) for i in range(3)] + [synthesize_frame(160, 120, seed=9)]


@pytest.mark.parametrize("overlap", [True, False])
def test_stream_equals_per_frame_calls(indoor, frames, overlap):
    got = list(indoor.stream((f.rgb for f in frames), 0.01, overlap=overlap))
    assert [r.index for r in got] == list(range(len(frames)))
    for r, f in zip(got, frames):
        assert int(r.mask.sum()) == int(round(0.01 * f.shape[0] * f.shape[1]))
        assert np.array_equal(r.mask, indoor.pattern(f.rgb, 0.01))
        assert r.dense is None and r.latency > 0
    st = indoor.stream_stats.summary()
    assert set(st) == {"latency", "interval", "rgb2q", "sampling"}
    assert len(indoor.stream_stats.latency) == len(frames) and len(indoor.stream_stats.interval) == len(frames) - 1
    assert st["latency"]["p50"] <= st["latency"]["p95"] <= st["latency"]["max"]


def test_stream_senses_and_completes(indoor, frames):
    seen = []
    stats = StreamStats()
    sense = lambda i, m: indoor.sense(frames[i].depth, m)  # noqa: E731
    out = list(indoor.stream([f.rgb for f in frames], 40, sense=sense, on_frame=seen.append, stats=stats,
                             check="frame"))
    assert [r.index for r in seen] == [r.index for r in out] and indoor.stream_stats is stats
    assert len(stats.complete) == len(frames) and indoor.stream_check is None
    for r, f in zip(out, frames):
        mask = indoor.pattern(f.rgb, 40)
        assert np.array_equal(r.mask, mask) and int(r.mask.sum()) == 40
        assert np.array_equal(r.dense, indoor.complete(f.rgb, indoor.sense(f.depth, mask)))
        assert r.checked and r.choice == indoor.last_choice[0]


def test_stream_checks_some_frames_and_completes_the_rest_with_the_running_decision(indoor, frames):
    seq_frames = [frames[i % 3] for i in range(7)]
    sense = lambda i, m: indoor.sense(seq_frames[i].depth, m)  # noqa: E731
    check = SequenceCheck(every=3, warmup=2, window=2)
    out = list(indoor.stream([f.rgb for f in seq_frames], 60, sense=sense, check=check))
    assert indoor.stream_check is check
    assert [r.index for r in out if r.checked] == check.checked == [0, 1, 3, 6]
    running = SequenceCheck(every=3, warmup=2, window=2)
    for r, f in zip(out, seq_frames):
        sparse = indoor.sense(f.depth, r.mask)
        if r.checked:  # a checked frame: exactly what complete() gives it, its own check's choice
            assert np.array_equal(r.dense, indoor.complete(f.rgb, sparse)) and r.choice == indoor.last_choice[0]
            running.update(r.index, indoor.last_check[0])
        else:  # the others: one completion, with the decision of the frames checked before them
            want = running.weight  # the network's weight in [0, 1]: network, interpolation or a blend
            assert r.choice == choice_name(want) and r.network_weight == want
            assert np.array_equal(r.dense, indoor.complete(f.rgb, sparse, completion=want))
    with pytest.raises(ConfigError, match="check must be"):
        indoor.stream([frames[0].rgb], 10, check="never")


def test_complete_takes_a_completion_for_one_call(indoor, frames):
    f = frames[0]
    sparse = indoor.sense(f.depth, indoor.pattern(f.rgb, 60))
    lin = Sampler.from_pretrained("indoor", device="cpu", verbose=False, completion="linear")
    assert np.array_equal(indoor.complete(f.rgb, sparse, completion="linear"), lin.complete(f.rgb, sparse))
    assert indoor.last_choice == ["linear"] and indoor.completion == "auto"
    net = indoor.complete(f.rgb, sparse, completion="network")
    assert indoor.last_choice == ["network"] and indoor.last_check == [None]
    assert not np.array_equal(net, lin.complete(f.rgb, sparse))
    half = indoor.complete(f.rgb, sparse, completion=0.5)  # a fixed blend
    assert indoor.last_choice == ["blend"] and indoor.last_weight == [0.5]
    np.testing.assert_allclose(half, 0.5 * net + 0.5 * lin.complete(f.rgb, sparse), rtol=1e-6, atol=1e-6)
    assert np.array_equal(indoor.complete(f.rgb, sparse, completion=1.0), net) and indoor.last_choice == ["network"]
    for bad in ("best", 1.5, -0.1, True, float("nan")):
        with pytest.raises(ConfigError, match="completion must be one of"):
            indoor.complete(f.rgb, sparse, completion=bad)


def test_stream_is_deterministic_and_takes_pattern_options(indoor, frames):
    rgbs = [f.rgb for f in frames[:2]]
    a = [r.mask for r in indoor.stream(rgbs, 50, "random", seed=4)]
    b = [r.mask for r in indoor.stream(rgbs, 50, "random", seed=4, overlap=False)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert np.array_equal(a[0], indoor.pattern(rgbs[0], 50, "random", seed=4))
    c = [r.mask for r in indoor.stream(rgbs, 50, max_per_row=2)]
    assert all(int(m.sum()) == 50 and int(m.sum(axis=1).max()) <= 2 for m in c)


def test_stream_errors_and_early_stop(indoor, frames):
    with pytest.raises(DataError, match="one \\(H, W, 3\\) frame"):
        list(indoor.stream([np.stack([frames[0].rgb] * 2)], 10))
    with pytest.raises(DataError, match="uint8"):
        list(indoor.stream([frames[0].rgb.astype(np.float32)], 10))

    def broken():
        yield frames[0].rgb
        raise RuntimeError("camera unplugged")

    with pytest.raises(RuntimeError, match="camera unplugged"):
        list(indoor.stream(broken(), 10))
    before = threading.active_count()
    it = indoor.stream((frames[0].rgb for _ in range(1000)), 10)
    next(it)
    it.close()  # the worker thread stops with the generator
    assert threading.active_count() == before


def test_stream_reads_at_most_one_frame_ahead(indoor, frames):
    """The worker takes frame t + 1 from the camera only once frame t is being processed."""
    read = []

    def camera():
        for i in range(6):
            read.append(i)
            yield frames[i % 2].rgb

    for r in indoor.stream(camera(), 20):
        time.sleep(0.05)  # a slow consumer: the worker must not run further ahead
        assert len(read) <= r.index + 2, (r.index, len(read))
    assert len(read) == 6


def test_simulate_as_a_sequence_checks_what_stream_checks(indoor, frames):
    from qguide.sensor.simulate import simulate

    seq_frames = [frames[3]] * 5  # the 160x120 frame five times: a still camera
    per_frame = simulate(indoor, seq_frames, 60)
    assert [r["checked"] for r in per_frame.rows] == [True] * 5 and per_frame.summary["checked"] == 5
    res = simulate(indoor, seq_frames, 60, check="sequence")
    assert [r["checked"] for r in res.rows] == [True, True, True, False, False] and res.summary["checked"] == 3
    first = per_frame.rows[0]
    assert [r["completion"] for r in res.rows] == [first["completion"]] * 5  # three agreeing checks decide
    assert [r["rmse"] for r in res.rows] == [first["rmse"]] * 5
    with pytest.raises(ConfigError, match="check must be"):
        simulate(indoor, seq_frames, 60, check="often")


def _replay_background(indoor, seq_frames, masks, every, warmup, window, lag):
    """The network weight each frame of a stream with a background check should get: the warm-up
    frames their own check's, the others the running decision of the checks recorded by then (a
    check after the warm-up only from frame index + lag on)."""
    running = SequenceCheck(every=every, warmup=warmup, window=window)
    pending, want = [], []
    for j, (f, m) in enumerate(zip(seq_frames, masks)):
        while pending and pending[0][0] + lag <= j:
            running.update(*pending.pop(0))
        sparse = indoor.sense(f.depth, m)
        chk = indoor.check(f.rgb, sparse)  # the stream gives no budget: the returns set the density
        if j < warmup:
            running.update(j, chk)
            want.append(chk.weight)
            continue
        want.append(running.weight)
        if running.due(j):
            pending.append((j, chk))
    return want


def test_a_background_check_applies_lag_frames_later_and_the_stream_stays_deterministic(indoor, frames):
    # the own checks' weights of these frames differ (frame 1's against frame 3's), so the lag shows
    seq_frames = [frames[i] for i in (3, 0, 1, 2, 1, 0, 0, 1, 3)]
    sense = lambda i, m: indoor.sense(seq_frames[i].depth, m)  # noqa: E731
    runs = []
    for _ in range(2):
        check = SequenceCheck(every=3, warmup=2, window=1, lag=2)  # window 1: the last check recorded decides
        runs.append(list(indoor.stream([f.rgb for f in seq_frames], 200, sense=sense, check=check)))
        assert check.checked == [0, 1, 3, 6]  # every check recorded, the last ones when the stream ended
    out = runs[0]
    assert [r.checked for r in out] == [True, True, False, True, False, False, True, False, False]
    masks = [r.mask for r in out]
    want = _replay_background(indoor, seq_frames, masks, 3, 2, 1, 2)
    assert [r.network_weight for r in out] == want
    assert want != _replay_background(indoor, seq_frames, masks, 3, 2, 1, 1)  # the lag shows in the weights
    for r, f, w in zip(out, seq_frames, want):
        sparse = indoor.sense(f.depth, r.mask)
        assert np.array_equal(r.dense, indoor.complete(f.rgb, sparse, completion=w)), r.index
    assert all(np.array_equal(a.dense, b.dense) and a.network_weight == b.network_weight for a, b in zip(*runs))


def test_check_background_is_the_sequence_schedule_with_a_lag_of_ten_and_simulate_replays_it(indoor, frames):
    from qguide.sensor.online import complete_in_sequence
    from qguide.sensor.simulate import simulate

    list(indoor.stream([frames[3].rgb], 60, sense=lambda i, m: indoor.sense(frames[3].depth, m), check="background"))
    c = indoor.stream_check
    assert (c.every, c.warmup, c.lag) == (10, 3, 10) and c.checked == [0]
    # 12 frames at the training size (simulate and the stream give the same density): frame 10's
    # check runs in the background
    seq_frames = [synthesize_frame(160, 120, seed=10 + k % 3) for k in range(12)]
    sense = lambda i, m: indoor.sense(seq_frames[i].depth, m)  # noqa: E731
    out = list(indoor.stream([f.rgb for f in seq_frames], 60, sense=sense, check="background", pattern_check="off"))
    res = simulate(indoor, seq_frames, 60, check="background", pattern_check="off")
    assert [r["checked"] for r in res.rows] == [r.checked for r in out] == [True] * 3 + [False] * 7 + [True, False]
    assert [r["network_weight"] for r in res.rows] == [r.network_weight for r in out]
    with pytest.raises(ConfigError, match="lag must be an integer >= 0"):
        SequenceCheck(lag=-1)
    f = frames[3]
    sparse = indoor.sense(f.depth, indoor.pattern(f.rgb, 60))
    with pytest.raises(ConfigError, match="needs background=") as e:
        complete_in_sequence(indoor, f.rgb, sparse, "importance", 5, SequenceCheck(lag=1))
    assert "\n" not in str(e.value)


def test_check_is_the_self_check_that_complete_decides_on(indoor, frames):
    f = frames[0]
    sparse = indoor.sense(f.depth, indoor.pattern(f.rgb, 200))
    indoor.complete(f.rgb, sparse)
    chk = indoor.check(f.rgb, sparse)
    assert chk == indoor.last_check[0] and chk.folds == indoor.check_folds
    assert Sampler.from_checkpoints(predictor="linear").check(f.rgb, sparse) is None  # interpolation: nothing to check
    with pytest.raises(DataError, match="one \\(H, W, 3\\) frame"):
        indoor.check(np.stack([f.rgb, f.rgb]), np.stack([sparse, sparse]))
