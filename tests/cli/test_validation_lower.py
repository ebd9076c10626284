"""Issue 14, lower layer: bad input gives one clean error (a ValueError/TypeError subclass naming
the parameter or file), nothing partial is left on disk, and inputs that used to give a wrong
result silently now give the right one."""

from __future__ import annotations

import errno
import json
import os
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from qguide.core import atomic as _io
from qguide.core.errors import ConfigError, ConfigTypeError, DataError, QGuideError
from qguide.metrics import METRICS, depth_metrics, evaluate, get_metric, register_metric
from qguide.predictors import create_predictor
from qguide.predictors.base import Predictor
from qguide.qmaps import compute_qmap, compute_qmap_device, sparse_from_mask

H, W = 6, 8


def _frame(h=H, w=W, seed=0):
    r = np.random.default_rng(seed)
    return r.integers(0, 256, (h, w, 3), dtype=np.uint8), r.uniform(1, 20, (h, w)).astype(np.float32)


class MeanPredictor(Predictor):
    """The mean of the samples everywhere (fast, exact)."""

    def predict(self, rgb, sparse):
        out = np.empty(sparse.shape, np.float32)
        for i, s in enumerate(sparse):
            v = s[s > 0]
            out[i] = v.mean() if v.size else 0.0
        return out


def _one_line(exc: BaseException) -> str:
    text = str(exc)
    assert "\n" not in text and text, text
    return text


# ----------------------------------------------------------------------------- Q maps


@pytest.mark.parametrize("value,needle", [(-1.0, "negative"), (-np.inf, "negative"), (np.inf, "infinite")])
def test_qmap_rejects_negative_and_infinite_depth(value, needle):
    rgb, d = _frame()
    d[2, 3] = value
    with pytest.raises(DataError, match=needle) as e:
        compute_qmap(MeanPredictor(), rgb, d, 3, J=2, rng=0)
    _one_line(e.value)


def test_qmap_nan_and_zero_mean_no_measurement():
    rgb, d = _frame()
    d[0, 0], d[1, 1] = np.nan, 0.0
    q = compute_qmap(MeanPredictor(), rgb, d, 3, J=4, rng=0)
    assert q[0, 0] == 0 and q[1, 1] == 0 and np.isfinite(q).all() and (q >= 0).all()


@pytest.mark.parametrize("bs,err", [(0, ConfigError), (-1, ConfigError), (2.5, ConfigTypeError),
                                    (True, ConfigTypeError), ("4", ConfigTypeError)])
def test_qmap_bad_batch_size(bs, err):
    rgb, d = _frame()
    with pytest.raises(err, match="batch_size"):
        compute_qmap(MeanPredictor(), rgb, d, 3, J=2, rng=0, batch_size=bs)


@pytest.mark.parametrize("J,err", [(0, ConfigError), (-3, ConfigError), (1.5, ConfigTypeError), (True, ConfigTypeError)])
def test_qmap_bad_J(J, err):
    rgb, d = _frame()
    with pytest.raises(err, match="J"):
        compute_qmap(MeanPredictor(), rgb, d, 3, J=J, rng=0)


@pytest.mark.parametrize("rng,err,needle", [(None, ConfigTypeError, "rng must be"), ("seed", ConfigTypeError, "rng"),
                                            (1.5, ConfigTypeError, "rng"), (-1, ConfigError, "rng seed")])
def test_qmap_bad_rng(rng, err, needle):
    rgb, d = _frame()
    with pytest.raises(err, match=needle) as e:
        compute_qmap(MeanPredictor(), rgb, d, 3, J=2, rng=rng)
    assert isinstance(e.value, (TypeError, ValueError))
    _one_line(e.value)


def test_qmap_rng_none_is_both_type_and_value_error():
    rgb, d = _frame()
    with pytest.raises(TypeError):
        compute_qmap(MeanPredictor(), rgb, d, 3, J=2, rng=None)
    with pytest.raises(ValueError):
        compute_qmap(MeanPredictor(), rgb, d, 3, J=2, rng=None)


def test_qmap_budget_bounds():
    rgb, d = _frame()
    d[:, 4:] = 0  # 24 valid pixels
    with pytest.raises(ConfigError, match="larger than the allowed region"):
        compute_qmap(MeanPredictor(), rgb, d, 25, J=2, rng=0)
    with pytest.raises(ConfigError, match="larger than the frame"):
        compute_qmap(MeanPredictor(), rgb, d, H * W + 1, J=2, rng=0, region="frame")
    with pytest.raises(ConfigError, match="at least 1"):
        compute_qmap(MeanPredictor(), rgb, d, 0, J=2, rng=0)
    with pytest.raises(ConfigError, match="integer"):
        compute_qmap(MeanPredictor(), rgb, d, 2.0, J=2, rng=0)
    assert compute_qmap(MeanPredictor(), rgb, d, 24, J=2, rng=0).shape == (H, W)


def test_qmap_bad_frames_and_parameters():
    rgb, d = _frame()
    p = MeanPredictor()
    with pytest.raises(DataError, match="RGB is"):
        compute_qmap(p, rgb[:-1], d, 3, J=2, rng=0)
    with pytest.raises(DataError, match=r"\(H, W, 3\)"):
        compute_qmap(p, rgb[..., 0], d, 3, J=2, rng=0)
    with pytest.raises(ConfigTypeError, match="uint8"):
        compute_qmap(p, rgb.astype(np.float32), d, 3, J=2, rng=0)
    with pytest.raises(DataError, match="empty"):
        compute_qmap(p, rgb[:0], d[:0], 3, J=2, rng=0)
    with pytest.raises(ConfigTypeError, match="depth must be a real numeric"):
        compute_qmap(p, rgb, d.astype(object), 3, J=2, rng=0)
    for dt in (0, -1.0, np.nan):
        with pytest.raises(ConfigError, match="depth_threshold"):
            compute_qmap(p, rgb, d, 3, J=2, rng=0, depth_threshold=dt)
    with pytest.raises(ConfigTypeError, match="depth_threshold"):
        compute_qmap(p, rgb, d, 3, J=2, rng=0, depth_threshold="100")
    with pytest.raises(ConfigError, match="region"):
        compute_qmap(p, rgb, d, 3, J=2, rng=0, region="everywhere")
    with pytest.raises(ConfigError, match="dtype"):
        compute_qmap(p, rgb, d, 3, J=2, rng=0, dtype=np.int32)
    with pytest.raises(ConfigTypeError, match="predict"):
        compute_qmap(object(), rgb, d, 3, J=2, rng=0)
    with pytest.raises(ConfigError, match="did you mean 'rmse'"):
        compute_qmap(p, rgb, d, 3, J=2, rng=0, metric="rmes")


def test_qmap_checks_what_the_predictor_returns():
    rgb, d = _frame()

    class WrongShape(Predictor):
        def predict(self, rgb, sparse):
            return np.zeros(sparse.shape[1:], np.float32)

    class NaNs(Predictor):
        def predict(self, rgb, sparse):
            return np.full(sparse.shape, np.nan, np.float32)

    with pytest.raises(ConfigError, match="predictor returned shape"):
        compute_qmap(WrongShape(), rgb, d, 3, J=2, rng=0)
    with pytest.raises(DataError, match="non-finite"):
        compute_qmap(NaNs(), rgb, d, 3, J=2, rng=0)


def test_qmap_memory_does_not_grow_with_J():
    rgb, d = _frame(12, 16)
    p = MeanPredictor()

    def peak(J):
        tracemalloc.start()
        compute_qmap(p, rgb, d, 5, J=J, rng=0, batch_size=4)
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top

    small, big = peak(8), peak(2000)
    assert big < 1.5 * small + 64 * 1024, (small, big)


def test_qmap_device_falls_back_to_the_host_for_interpolation():
    from qguide.core.seeding import derive_rng, derive_seed

    rgb, d = _frame(10, 12)
    lin = create_predictor("linear")
    seed = derive_seed(3, "qmap", "f0")
    got = compute_qmap_device(lin, rgb, d, 6, J=5, seed=seed, batch_size=2)
    want = compute_qmap(lin, rgb, d, 6, J=5, rng=derive_rng(3, "qmap", "f0"), batch_size=2)
    np.testing.assert_array_equal(got, want)  # the host pipeline's map, bit for bit
    with pytest.raises(ConfigTypeError, match="seed"):
        compute_qmap_device(lin, rgb, d, 6, J=5, seed=None)
    with pytest.raises(ConfigError, match="batch_size"):
        compute_qmap_device(lin, rgb, d, 6, J=5, seed=1, batch_size=0)
    with pytest.raises(ConfigTypeError, match="predict_tensor"):
        compute_qmap_device(object(), rgb, d, 6, J=5, seed=1)


def test_qmap_device_checks_like_the_host_version():
    pytest.importorskip("torch")
    from qguide.nets import create_model
    from qguide.predictors.learned import NetworkPredictor

    net = NetworkPredictor(create_model("unet", "tiny"), "unet", "cpu", 4)
    rgb, d = _frame(8, 8)
    for bs in (0, -1):
        with pytest.raises(ConfigError, match="batch_size"):
            compute_qmap_device(net, rgb, d, 4, J=2, seed=0, batch_size=bs)
    bad = d.copy()
    bad[0, 0] = -2
    with pytest.raises(DataError, match="negative"):
        compute_qmap_device(net, rgb, bad, 4, J=2, seed=0)
    with pytest.raises(ConfigError, match="larger than the allowed region"):
        compute_qmap_device(net, rgb, d, 65, J=2, seed=0)
    q = compute_qmap_device(net, rgb, d, 4, J=2, seed=0)
    assert q.shape == (8, 8) and np.isfinite(q).all()


def test_sparse_from_mask_checks():
    d = np.array([[5.0, 150.0, 0.0, np.nan]], np.float32)
    m = np.ones((1, 4), bool)
    np.testing.assert_array_equal(sparse_from_mask(d, m, 100.0), [[5.0, 0, 0, 0]])
    with pytest.raises(ConfigTypeError, match="boolean"):
        sparse_from_mask(d, m.astype(np.uint8), 100.0)
    with pytest.raises(ConfigError, match="broadcast"):
        sparse_from_mask(d, np.ones((2, 3), bool), 100.0)
    with pytest.raises(DataError, match="negative"):
        sparse_from_mask(-d, m, 100.0)
    with pytest.raises(ConfigError, match="depth_threshold"):
        sparse_from_mask(d, m, 0)
    out = sparse_from_mask(d[None], np.ones((3, 1, 4), bool), 100.0)
    assert out.shape == (3, 1, 4) and out.flags.writeable


# ----------------------------------------------------------------------------- metrics


def test_metrics_shape_mismatch_is_a_value_error():
    y, p = np.ones((4, 5)), np.ones((4, 6))
    for fn in (lambda: depth_metrics(y, p), lambda: evaluate("rmse", y, p), lambda: get_metric("mad")(y, p)):
        with pytest.raises(ConfigError, match=r"prediction is \(4, 6\) but ground truth is \(4, 5\)"):
            fn()


def test_metrics_bad_values():
    y = np.array([1.0, -2.0])
    with pytest.raises(DataError, match="negative"):
        depth_metrics(y, np.ones(2))
    with pytest.raises(DataError, match="infinite"):
        evaluate("rmse", np.array([1.0, np.inf]), np.ones(2))
    with pytest.raises(ConfigTypeError, match="numeric"):
        evaluate("rmse", np.array(["a", "b"]), np.ones(2))
    with pytest.raises(ConfigError, match="depth_threshold"):
        evaluate("rmse", np.ones(2), np.ones(2), depth_threshold=0)
    # NaN ground truth is "no ground truth"; a NaN prediction at a valid pixel is never hidden
    assert evaluate("mad", np.array([1.0, np.nan]), np.array([2.0, 5.0])) == 1.0
    assert np.isnan(evaluate("mad", np.array([1.0, 2.0]), np.array([np.nan, 2.0])))
    assert np.isnan(depth_metrics(np.zeros((0, 3)), np.zeros((0, 3)))["rmse"])


@pytest.mark.parametrize("kwargs,err,needle", [
    ({"q": 3}, ConfigTypeError, "q must be callable"),
    ({"q": None}, ConfigTypeError, "q must be callable"),
    ({"aggregate": "sqrt"}, ConfigTypeError, "aggregate must be callable"),
    ({"torch_q": 1}, ConfigTypeError, "torch_q"),
    ({"description": 5}, ConfigTypeError, "description"),
    ({"overwrite": "yes"}, ConfigTypeError, "overwrite"),
])
def test_register_metric_rejects_non_callables(kwargs, err, needle):
    args = {"q": lambda y, p: y - p, **kwargs}
    with pytest.raises(err, match=needle):
        register_metric("bad_metric_x", **args)
    assert "bad_metric_x" not in METRICS


@pytest.mark.parametrize("name,err", [("", ConfigError), ("9lives", ConfigError), ("a b", ConfigError),
                                      ("x" * 65, ConfigError), ("a/b", ConfigError), (5, ConfigTypeError),
                                      (None, ConfigTypeError)])
def test_register_metric_rejects_bad_names(name, err):
    with pytest.raises(err, match="name"):
        register_metric(name, lambda y, p: y - p)


def test_unknown_metric_suggests():
    with pytest.raises(ConfigError, match=r"unknown metric 'rmes'; did you mean 'rmse'\?") as e:
        get_metric("rmes")
    assert "known: mad, rel, rmse" in _one_line(e.value)
    with pytest.raises(ConfigError) as e:
        get_metric("zzzz")
    assert "did you mean" not in str(e.value)
    with pytest.raises(ConfigTypeError, match="metric must be a name"):
        get_metric(["rmse"])


# ----------------------------------------------------------------------------- checkpoints


def _checkpoint(tmp_path: Path, name="unet", size="tiny") -> Path:
    from qguide.core.checkpoint import save_checkpoint
    from qguide.nets import create_model, model_kwargs

    p = tmp_path / f"{name}.safetensors"
    save_checkpoint(p, create_model(name, size), name, model_kwargs(name, size))
    return p


def _tamper(path: Path, **changes) -> None:
    side = Path(str(path) + ".json")
    meta = json.loads(side.read_text())
    for k, v in changes.items():
        if k.startswith("kw_"):
            meta["model_kwargs"][k[3:]] = v
        else:
            meta[k] = v
    side.write_text(json.dumps(meta))


@pytest.mark.parametrize("change,needle", [
    ({"kw_width": -4}, "model unet: width must be >= 1, got -4"),
    ({"kw_width": 10**7}, "width must be <= 4096"),
    ({"kw_width": 4.0}, "width must be an integer"),
    ({"kw_width": True}, "width must be an integer"),
    ({"kw_width": "8"}, "width must be an integer"),
    ({"kw_levels": 10**6}, "levels must be <= 8"),
    ({"kw_prior": "yes"}, "prior must be one of 'none', 'pyramid', 'linear'"),
    ({"kw_depth_scale": -1}, "depth_scale must be > 0"),
    ({"kw_colour": 3}, "unknown argument(s) colour"),
    ({"model_kwargs": [4, 2]}, "model_kwargs must be a JSON object, got a list"),
    ({"model_kwargs": None}, "model_kwargs must be a JSON object, got null"),
    ({"model_name": ["unet"]}, "model_name must be a string"),
    ({"model_name": "resnet"}, "unknown model 'resnet'"),
    ({"extra": "x"}, "extra must be a JSON object"),
    ({"kw_width": 4096, "kw_levels": 8}, "weights with these arguments, more than the limit"),
])
def test_tampered_sidecar_fails_before_building(tmp_path, monkeypatch, change, needle):
    import dataclasses

    from qguide.core.checkpoint import load_checkpoint
    from qguide.nets import registry

    ck = _checkpoint(tmp_path)
    _tamper(ck, **change)
    import torch

    built = []  # devices the network was built on
    spec = registry.model_spec("unet")
    monkeypatch.setitem(registry._REGISTRY, "unet", dataclasses.replace(
        spec, builder=lambda **kw: built.append(torch.empty(0).device.type) or spec.builder(**kw)))
    t = time.perf_counter()
    with pytest.raises(QGuideError) as e:
        load_checkpoint(ck)
    assert time.perf_counter() - t < 5
    msg = _one_line(e.value)
    assert needle in msg, msg
    assert "unet.safetensors" in msg  # names the file (the sidecar or the weights)
    if needle.startswith("weights with"):
        assert built == ["meta"]  # counted on the meta device only, never built for real


def test_penet_and_pix2pixhd_block_bounds(tmp_path):
    from qguide.core.checkpoint import load_checkpoint

    for name, change, needle in (("penet", {"kw_n_blocks": 10**5}, "n_blocks must be <= 64"),
                                 ("penet", {"kw_refine_dilations": [1, 0]}, "refine_dilations: every item must be"),
                                 ("penet", {"kw_refine_dilations": 2}, "refine_dilations must be a list"),
                                 ("penet", {"kw_refine_dilations": [1.5]}, "non-empty list of integers"),
                                 ("penet", {"kw_refine_dilations": [1] * 9}, "1 to 8 integers"),
                                 ("pix2pixhd", {"kw_n_blocks": 10**4}, "n_blocks must be <= 64"),
                                 ("pix2pixhd", {"kw_n_local_enhancers": 2}, "n_local_enhancers must be <= 1")):
        ck = _checkpoint(tmp_path / name, name)
        _tamper(ck, **change)
        with pytest.raises(QGuideError, match=None) as e:
            load_checkpoint(ck)
        assert needle in _one_line(e.value), e.value
    # the paper sizes stay buildable
    from qguide.nets import available_networks, check_model_kwargs, model_spec

    for name in available_networks():
        for kw in model_spec(name).size_table().values():
            check_model_kwargs(name, kw)


def test_create_model_checks_overrides():
    from qguide.nets import create_model

    with pytest.raises(ConfigError, match="^model unet: width must be >= 1, got 0$"):
        create_model("unet", "tiny", width=0)
    with pytest.raises(ConfigTypeError, match="model name must be a string"):
        create_model(["unet"])
    with pytest.raises(ConfigError, match="unknown argument"):
        create_model("fusionnet", "tiny", widht=4)


# ----------------------------------------------------------------------------- atomic writers


def _writers(tmp_path):
    from qguide.data.io import write_depth, write_rgb

    return {
        "bytes": lambda p: _io.write_bytes_atomic(p, b"abc"),
        "text": lambda p: _io.write_text_atomic(p, "abc"),
        "json": lambda p: _io.write_json_atomic(p, {"a": 1}),
        "npz": lambda p: _io.write_npz_atomic(p, q=np.zeros(3)),
        "depth": lambda p: write_depth(p, np.ones((2, 2), np.float32)),
        "rgb": lambda p: write_rgb(p, np.zeros((2, 2, 3), np.uint8)),
    }


def _leftovers(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.endswith(".tmp")]


@pytest.mark.parametrize("kind", ["bytes", "text", "json", "npz", "depth", "rgb"])
def test_writer_parent_is_a_file(tmp_path, kind):
    blocker = tmp_path / "blocker"
    blocker.write_text("I am a file")
    for target in (blocker / "out.x", blocker / "deeper" / "out.x"):
        with pytest.raises(QGuideError, match="is a file, not a folder") as e:
            _writers(tmp_path)[kind](target)
        assert str(target) in _one_line(e.value)
    assert blocker.read_text() == "I am a file" and not _leftovers(tmp_path)


@pytest.mark.parametrize("code,needle", [(errno.EROFS, "read-only file system"), (errno.ENOSPC, "No space left"),
                                         (errno.EACCES, "Permission denied")])
@pytest.mark.parametrize("kind", ["bytes", "json", "npz", "depth"])
def test_writer_os_errors_at_rename(tmp_path, monkeypatch, code, needle, kind):
    target = tmp_path / "d" / "out.x"
    target.parent.mkdir()
    target.write_bytes(b"old")

    def fail(src, dst):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(_io.os, "replace", fail)
    with pytest.raises(QGuideError, match=needle) as e:
        _writers(tmp_path)[kind](target)
    assert str(target) in _one_line(e.value)
    assert target.read_bytes() == b"old" and not _leftovers(tmp_path)
    assert isinstance(e.value.__cause__, OSError)


def test_writer_disk_full_while_writing(tmp_path, monkeypatch):
    import builtins

    real_open = builtins.open

    class Full:
        def __init__(self, fh):
            self.fh = fh

        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.fh.close()

    def fake_open(file, mode="r", *a, **k):
        fh = real_open(file, mode, *a, **k)
        return Full(fh) if "w" in mode else fh

    monkeypatch.setattr(_io, "open", fake_open, raising=False)
    target = tmp_path / "x.bin"
    with pytest.raises(QGuideError, match="No space left on device") as e:
        _io.write_bytes_atomic(target, b"data")
    assert str(target) in _one_line(e.value)
    assert not target.exists() and not _leftovers(tmp_path)


def test_writer_temp_file_cannot_be_created(tmp_path, monkeypatch):
    def fail(*a, **k):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(_io.tempfile, "mkstemp", fail)
    with pytest.raises(QGuideError, match="read-only file system"):
        _io.write_json_atomic(tmp_path / "r" / "x.json", {})


def test_checkpoint_save_on_a_file_parent(tmp_path):
    from qguide.core.checkpoint import save_checkpoint
    from qguide.nets import create_model, model_kwargs

    (tmp_path / "f").write_text("x")
    with pytest.raises(QGuideError, match="is a file, not a folder"):
        save_checkpoint(tmp_path / "f" / "m.safetensors", create_model("unet", "tiny"), "unet",
                        model_kwargs("unet", "tiny"))
    with pytest.raises(QGuideError, match="model_kwargs must be a dict"):
        save_checkpoint(tmp_path / "m.safetensors", create_model("unet", "tiny"), "unet", [1])
    assert not _leftovers(tmp_path)


# ----------------------------------------------------------------------------- depth encodings


def _ref(root: Path, depth_writer, names=("a", "b"), shape=(H, W)):
    for i, n in enumerate(names):
        (root / "train" / "RGB").mkdir(parents=True, exist_ok=True)
        (root / "train" / "GT").mkdir(parents=True, exist_ok=True)
        Image.fromarray(_frame(*shape, seed=i)[0]).save(root / "train" / "RGB" / f"{n}.png")
        depth_writer(root / "train" / "GT", n, i)
    return root


def test_float_tiff_is_read_in_metres(tmp_path):
    from qguide.data import load_reference_split, read_depth
    from qguide.data.check import check_dataset, format_report

    metres = np.random.default_rng(0).uniform(0.5, 9.0, (H, W)).astype(np.float32)
    metres[0, 0] = 0.0

    def tif(folder, n, i):
        Image.fromarray(metres, mode="F").save(folder / f"{n}.tif")

    root = _ref(tmp_path / "ref", tif)
    got = read_depth(root / "train" / "GT" / "a.tif")  # default scale 256: not applied to floats
    assert got.dtype == np.float32 and np.array_equal(got, metres)
    assert np.array_equal(load_reference_split(root, "train")[0].depth, metres)
    rep = check_dataset(root)
    assert rep.ok, format_report(rep)
    assert rep.depth_max == pytest.approx(float(metres.max())) and rep.float_depth
    assert any("read as metres" in n for n in rep.notes)


def test_npy_depth(tmp_path):
    from qguide.data import read_depth

    m = np.random.default_rng(1).uniform(1, 5, (H, W))
    np.save(tmp_path / "f.npy", m.astype(np.float32))
    assert np.array_equal(read_depth(tmp_path / "f.npy"), m.astype(np.float32))
    codes = (m * 1000).astype(np.uint16)
    np.save(tmp_path / "i.npy", codes)
    assert np.array_equal(read_depth(tmp_path / "i.npy", 1000.0), (codes / 1000.0).astype(np.float32))
    np.save(tmp_path / "o.npy", np.array([{"a": 1}], dtype=object))
    with pytest.raises(DataError, match=r"o\.npy: unreadable"):
        read_depth(tmp_path / "o.npy")
    (tmp_path / "d.exr").write_bytes(b"v/1\x01")
    with pytest.raises(DataError, match=r"d\.exr: OpenEXR"):
        read_depth(tmp_path / "d.exr")
    m[0, 0] = np.nan
    np.save(tmp_path / "n.npy", m)
    with pytest.raises(DataError, match="NaN"):
        read_depth(tmp_path / "n.npy")


def test_check_reports_distribution_and_warns_on_millimetres(tmp_path):
    from qguide.data.check import check_dataset, format_report

    def mm(folder, n, i):  # outdoor-range millimetres, 14-19 m
        Image.fromarray(np.random.default_rng(i).integers(14000, 19000, (H, W)).astype(np.uint16)).save(folder / f"{n}.png")

    root = _ref(tmp_path / "mm", mm)
    rep = check_dataset(root)  # declared: metres x 256
    text = format_report(rep)
    assert rep.ok, text  # a warning, not a problem
    assert 54 < rep.depth_percentiles["p50"] < 75 and rep.beyond_dt_fraction == 0.0
    assert "depth distribution [m]: p1" in text and "beyond DT 100 m: 0.0 %" in text
    assert any("looks like millimetres" in w and "depth_scale = 1000 in its data.sources item" in w for w in rep.warnings), text
    good = check_dataset(root, depth_scale=1000)
    assert not good.warnings and 14 <= good.depth_percentiles["p50"] <= 19
    beyond = check_dataset(root, depth_threshold=10)
    assert beyond.beyond_dt_fraction == 1.0 and any("beyond DT = 10 m" in w for w in beyond.warnings)
    assert any("far beyond DT" in w for w in beyond.warnings)


def test_check_frames_of_different_sizes(tmp_path):
    from qguide.data.check import check_dataset

    def depth(folder, n, i):
        h, w = (H, W) if n != "c" else (H + 2, W)
        Image.fromarray(np.full((h, w), 1000, np.uint16)).save(folder / f"{n}.png")

    root = _ref(tmp_path / "sz", depth, names=("a", "b"))
    _ref(root, depth, names=("c",), shape=(H + 2, W))
    rep = check_dataset(root)
    assert not rep.ok
    hits = [p for p in rep.problems if "frames of different sizes" in p]
    assert len(hits) == 1 and "8x6 (2 frames" in hits[0] and "8x8 (1 frame, e.g." in hits[0] and "c.png" in hits[0]


def test_check_bad_arguments(tmp_path):
    from qguide.data.check import check_dataset

    for kw in ({"max_frames": 0}, {"depth_threshold": 0}, {"max_depth": -1}, {"depth_threshold": "x"}):
        with pytest.raises(ConfigError):
            check_dataset(tmp_path, **kw)


def test_cli_data_check_prints_warnings_and_exit_codes(tmp_path, capsys):
    import argparse

    from qguide.cli.data_commands import register

    def mm(folder, n, i):
        Image.fromarray(np.full((H, W), 15000 + i, np.uint16)).save(folder / f"{n}.png")

    root = _ref(tmp_path / "mm", mm)
    p = argparse.ArgumentParser(prog="qguide")
    register(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(["data", "check", str(root)])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "warning:" in out and "looks like millimetres" in out
    args = p.parse_args(["data", "check", str(root), "--depth-scale", "1000", "--depth-threshold", "50"])
    assert args.func(args) == 0
    assert "warning" not in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:  # a frame cap below 1 is refused when the line is parsed
        p.parse_args(["data", "check", str(root), "--max-frames", "0"])
    assert exc.value.code == 2 and "--max-frames: must be an integer >= 1" in capsys.readouterr().err
