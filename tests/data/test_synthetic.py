"""Tests of the synthetic urban RGB-D generator (qguide.data.synthetic)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from qguide.data.frame import Frame
from qguide.data.io import read_depth, read_rgb
from qguide.data.synthetic import (
    render_preview,
    synthesize_frame,
    synthesize_split_names,
    write_synthetic_dataset,
)
from qguide.core.errors import ConfigError


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    return [synthesize_frame(320, 192, seed) for seed in range(4)]


def _rel_dx(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Relative horizontal depth difference on pairs of valid pixels, and the pair mask."""
    d = depth.astype(np.float64)
    pair = (d[:, 1:] > 0) & (d[:, :-1] > 0)
    rel = np.abs(np.diff(d, axis=1)) / np.maximum(np.minimum(d[:, 1:], d[:, :-1]), 1e-6)
    return rel, pair


def test_deterministic_per_seed():
    a = synthesize_frame(160, 96, seed=7)
    b = synthesize_frame(160, 96, seed=7)
    assert a.name == "synth_000007"
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth, b.depth)
    assert synthesize_frame(32, 16, seed=7, name="x").name == "x"


def test_different_seeds_differ(frames):
    for a, b in zip(frames, frames[1:]):
        assert np.mean(np.abs(a.rgb.astype(int) - b.rgb.astype(int))) > 10
        both = (a.depth > 0) & (b.depth > 0)
        rel = np.abs(a.depth[both] - b.depth[both]) / a.depth[both]
        assert np.mean(rel > 0.1) > 0.2


@pytest.mark.parametrize("size", [(97, 61), (16, 16), (1, 1)])
def test_odd_sizes(size):
    w, h = size
    f = synthesize_frame(w, h, seed=1)
    assert f.rgb.shape == (h, w, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == (h, w) and f.depth.dtype == np.float32
    assert np.all(np.isfinite(f.depth)) and np.all(f.depth >= 0)


def test_full_resolution_frame():
    f = synthesize_frame(1280, 760, seed=2)
    assert f.rgb.shape == (760, 1280, 3) and f.depth.shape == (760, 1280)
    assert f.depth.dtype == np.float32
    assert (f.depth == 0).any() and (f.depth > 100).any() and (f.depth < 10).any()


def test_thin_structures(frames):
    """Poles and sign posts: runs of 1-3 pixels much nearer than both horizontal neighbours."""
    for f in frames:
        d = np.where(f.depth > 0, f.depth, np.inf).astype(np.float64)
        found = 0
        for w in (1, 2, 3):
            run = np.max(np.stack([d[:, 1 + k: d.shape[1] - w + k] for k in range(w)]), axis=0)
            left, right = d[:, : d.shape[1] - w - 1], d[:, w + 1:]
            found += int(np.sum((run < 0.7 * left) & (run < 0.7 * right)))
        assert found > 5


def test_resolution_independent_scene():
    lo = synthesize_frame(160, 96, seed=5).depth.astype(np.float64)
    hi = synthesize_frame(320, 192, seed=5).depth.astype(np.float64)
    blocks = hi.reshape(96, 2, 160, 2).transpose(0, 2, 1, 3).reshape(96, 160, 4)
    near = np.min(np.abs(blocks - lo[..., None]) / np.maximum(lo[..., None], 1e-3), axis=-1)
    both_sky = (lo == 0) & np.all(blocks == 0, axis=-1)
    agree = np.where(lo > 0, near < 0.05, both_sky)
    assert agree.mean() > 0.95


def test_depth_ranges(frames):
    for f in frames:
        d = f.depth
        valid = d > 0
        assert 0.01 < (~valid).mean() < 0.5, "sky (no return) pixels"
        assert (d > 100).sum() > 50, "structures beyond the usual 100 m threshold"
        assert ((d > 60) & (d <= 100)).sum() > 50
        assert (valid & (d < 10)).mean() > 0.1
        assert d.max() <= 250.0
        assert d[valid].min() > 0.5


def test_sharp_depth_discontinuities(frames):
    for f in frames:
        rel, pair = _rel_dx(f.depth)
        r = rel[pair]
        assert np.percentile(r, 99) > 0.15
        assert np.mean(r > 0.1) > 0.005


def test_colour_edges_without_depth_edges(frames):
    """Lane markings, windows and shadows: strong RGB gradient where depth is smooth."""
    for f in frames:
        rel, pair = _rel_dx(f.depth)
        grad = np.abs(np.diff(f.rgb.astype(np.int32), axis=1)).sum(axis=-1)
        flat_edges = pair & (grad > 90) & (rel < 0.002)
        assert flat_edges.sum() > 100
        # on the road (lower third of the image) in particular: the lane markings
        h = f.depth.shape[0]
        assert flat_edges[2 * h // 3:].sum() > 10


def test_sky_is_upper_part(frames):
    for f in frames:
        sky = f.depth == 0
        h = sky.shape[0]
        assert not sky[h // 2:].any()
        assert sky[: h // 4].mean() > 0.02


def test_split_names():
    s = synthesize_split_names(3)
    assert {k: len(v) for k, v in s.items()} == {"train": 1, "validation": 1, "test": 1}
    s = synthesize_split_names(100)
    assert {k: len(v) for k, v in s.items()} == {"train": 70, "validation": 15, "test": 15}
    for n in (3, 4, 7, 10, 61):
        s = synthesize_split_names(n)
        idx = sorted(s["train"] + s["validation"] + s["test"])
        assert idx == list(range(n))
        assert all(len(v) >= 1 for v in s.values())
        assert synthesize_split_names(n) == s


@pytest.mark.parametrize("n", [2, 0, -1, 2.5, "5"])
def test_split_names_bad(n):
    with pytest.raises(ConfigError):
        synthesize_split_names(n)


def test_write_dataset_and_resume(tmp_path):
    root = tmp_path / "synth"
    counts = write_synthetic_dataset(root, n_frames=4, width=48, height=32, seed=3)
    assert counts == {"train": 2, "validation": 1, "test": 1}
    split = synthesize_split_names(4)
    files = []
    for name, idx in split.items():
        for i in idx:
            rgb_p = root / name / "RGB" / f"synth_{i:06d}.png"
            gt_p = root / name / "GT" / f"synth_{i:06d}.png"
            assert rgb_p.is_file() and gt_p.is_file()
            files += [rgb_p, gt_p]
            ref = synthesize_frame(48, 32, seed=3 * 100003 + i)
            np.testing.assert_array_equal(read_rgb(rgb_p), ref.rgb)
            depth = read_depth(gt_p)
            assert depth.shape == (32, 48)
            np.testing.assert_allclose(depth, ref.depth, atol=0.5 / 256 + 1e-6)
            np.testing.assert_array_equal(depth == 0, ref.depth == 0)
    assert not list(root.rglob("*.tmp"))
    # resume: nothing is rewritten
    for p in files:
        os.utime(p, ns=(1_000_000_000, 1_000_000_000))
    assert write_synthetic_dataset(root, n_frames=4, width=48, height=32, seed=3) == counts
    assert all(p.stat().st_mtime_ns == 1_000_000_000 for p in files)
    # a frame with a missing file is rendered again
    files[0].unlink()
    write_synthetic_dataset(root, n_frames=4, width=48, height=32, seed=3)
    assert files[0].is_file() and files[0].stat().st_mtime_ns != 1_000_000_000
    assert all(p.stat().st_mtime_ns == 1_000_000_000 for p in files[2:])


def test_write_dataset_progress(tmp_path, capsys):
    write_synthetic_dataset(tmp_path, n_frames=3, width=16, height=16, progress=True)
    assert len(list(tmp_path.rglob("*.png"))) == 6


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_frames": 2},
        {"n_frames": 5, "width": 8},
        {"n_frames": 5, "height": 15},
        {"n_frames": 5, "seed": -1},
        {"n_frames": 5.0},
        {"n_frames": 5, "width": 32.5},
        {"n_frames": True},
    ],
)
def test_write_dataset_bad_arguments(tmp_path, kwargs):
    with pytest.raises(ConfigError):
        write_synthetic_dataset(tmp_path / "x", **kwargs)
    assert not (tmp_path / "x").exists()


def test_synthesize_frame_bad_arguments():
    for kwargs in ({"width": 0}, {"height": -3}, {"seed": -1}, {"seed": 1.5}):
        with pytest.raises(ConfigError):
            synthesize_frame(**kwargs)


def test_render_preview(tmp_path):
    frames = [synthesize_frame(64, 40, s) for s in range(2)]
    out = tmp_path / "sub" / "preview.png"
    render_preview(frames, out, depth_max=80.0)
    assert out.is_file() and out.stat().st_size > 1000
    assert [p.name for p in out.parent.iterdir()] == ["preview.png"]
    img = read_rgb(out)
    assert img.shape[0] > 40 and img.shape[1] > 128
    with pytest.raises(ConfigError):
        render_preview([], tmp_path / "empty.png")


# SHA-256 of generated frames, computed on main at 68f475f (issue 28), when the generator was the one
# module src/qguide/data/synthetic.py, by:
#     f = synthesize_frame(w, h, seed)
#     sha256(f.rgb.tobytes() + f.depth.tobytes() + repr((f.rgb.shape, f.rgb.dtype.str, f.depth.dtype.str)).encode())
# The split into qguide/data/synthetic/ by scene part must render the very same bits.
_FRAME_SHA256 = {
    (64, 40, 0): "a06b8739bb1d4f9a02388b84f4a812bfb8608b628db1b499f0b853930a303ca6",
    (160, 96, 7): "375dee78ffac95a0cc7e0c171f3eb33428bdddae4b35ca3cd541242b2c743238",
    (320, 192, 3): "46edf59a4e9418dba98c897f29ae920c10dca8517eb9a9b97f9bdeb8fac5177c",
    (97, 61, 123456): "6e99a156a69d8709baa2c5f3e485c289f4a11e6b0c7ba8a7d3f771adea123bf5",
}
# ... and of write_synthetic_dataset(out, 5, 48, 32, seed=2): every PNG in sorted path order, its
# relative path + the decoded array (read_rgb for RGB/, read_depth(p, 256.0) for GT/).
_DATASET_SHA256 = "3797a5dff87bf022883feb38e096e38ceb28b1e80b7ede67953f795db509f24e"


@pytest.mark.parametrize("key", sorted(_FRAME_SHA256))
def test_frames_bit_identical_to_the_single_module_generator(key):
    import hashlib

    w, h, seed = key
    f = synthesize_frame(w, h, seed)
    meta = repr((f.rgb.shape, f.rgb.dtype.str, f.depth.dtype.str)).encode()
    assert hashlib.sha256(f.rgb.tobytes() + f.depth.tobytes() + meta).hexdigest() == _FRAME_SHA256[key]


def test_dataset_bit_identical_to_the_single_module_generator(tmp_path):
    import hashlib

    assert write_synthetic_dataset(tmp_path, 5, 48, 32, seed=2, workers=1) == {"train": 3, "validation": 1, "test": 1}
    digest = hashlib.sha256()
    for p in sorted(tmp_path.rglob("*.png")):
        arr = read_rgb(p) if p.parent.name == "RGB" else read_depth(p, 256.0)
        digest.update(str(p.relative_to(tmp_path)).encode() + arr.tobytes())
    assert digest.hexdigest() == _DATASET_SHA256


def test_the_synthetic_source_declares_and_checks_its_options():
    """The options of the synthetic source: declared by the source, one line naming a bad option."""
    from qguide.core.config import load_config
    from qguide.core.errors import ConfigError
    from qguide.data.synthetic import SyntheticOptions, synthetic_options

    assert synthetic_options({}) == SyntheticOptions(frames=60, width=160, height=96, seed=-1)
    o = synthetic_options({"frames": 8, "seed": 3})
    assert (o.frames, o.width, o.scene_seed(7), synthetic_options({}).scene_seed(7)) == (8, 160, 3, 7)
    for bad, match in (({"fps": 3}, "options: unknown option 'fps' of the synthetic source; known: frames"),
                       ({"width": 8}, "options.width must be >= 16"),
                       ({"frames": "many"}, "options.frames must be an integer")):
        with pytest.raises(ConfigError, match=match) as exc:
            synthetic_options(bad)
        assert "\n" not in str(exc.value)
    with pytest.raises(ConfigError, match=r"data.sources\[0\].options: frames: not options of the reference source "
                                          r"\(it takes none\); clear them with --set 'data.sources.0.options=\{\}'"):
        load_config(overrides=['data.sources=[{format = "reference", root = "/x"}]', "data.sources.0.options.frames=6"])
    # a preset's synthetic frames under another source: named, with how to clear them
    with pytest.raises(ConfigError, match="frames, height, width: not options of the folder source"):
        load_config(preset="tiny", overrides=["data.sources.0.format=folder", "data.sources.0.root=/x"])
    cfg = load_config(preset="tiny", overrides=["data.sources.0.format=folder", "data.sources.0.root=/x",
                                                "data.sources.0.options={}"])
    assert cfg.data.sources == [{"format": "folder", "root": "/x", "options": {}}]
    from qguide.data.sources import _SYNTHETIC_OPTIONS

    assert _SYNTHETIC_OPTIONS == {f.name for f in __import__("dataclasses").fields(SyntheticOptions)}
    with pytest.raises(ConfigError, match=r"data.sources\[1\].format: the synthetic source is a run's only source"):
        load_config(overrides=['data.sources=[{format = "tum", root = "/x"}, {format = "synthetic"}]'])
