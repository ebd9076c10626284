"""Distributed execution (torchrun-style, 2 gloo ranks on CPU) matches a single process.

(a) the Q-map stage sharded over 2 ranks writes exactly the maps of one process (linear and a
tiny untrained FusionNet); (b) DDP training with a global batch of 4 split over 2 ranks gives
the single-process loss curve and weights within floating-point tolerance (SyncBatchNorm,
a short last batch that leaves one rank empty); (c) a run resumes on another world size.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from qguide.core import distributed as qdist
from qguide.core.config import load_config
from qguide.pipeline import Run, run_pipeline, stage_config, STAGES
from qguide.core.store import StageManifest

torch.set_num_threads(1)
DT = 100.0
_NET = "unet"  # conv + BN without a bias: no parameter with a (mathematically) zero gradient
_BY = {s.name: s for s in STAGES}


def _upto(stage: str) -> list[str]:
    """``stage`` and every stage it depends on, in pipeline order."""
    need, todo = set(), [stage]
    while todo:
        s = todo.pop()
        if s not in need:
            need.add(s)
            todo.extend(_BY[s].deps)
    return [s.name for s in STAGES if s.name in need]


def _cfg(predictor: str) -> dict:
    return load_config(preset="tiny", overrides=["data.sources.0.options.frames=6", f"predictor.name={predictor}", "sampling.J=3",
                                                 "run.workers=1", "run.device=cpu", "predictor.qmap_batch=3"])


def _prepare_learned(rundir: Path, cfg: dict) -> None:
    """data stage + an untrained tiny FusionNet standing in for DepthReconRand."""
    from qguide.core.checkpoint import save_checkpoint
    from qguide.nets import create_model

    run_pipeline(rundir, cfg, stages=[s for s in _upto("recon_random") if s != "recon_random"], progress=False,
                 log=lambda _m: None)
    run = Run(rundir, cfg)
    torch.manual_seed(0)
    m = create_model("fusionnet", size="tiny")
    save_checkpoint(run.dir("recon_random") / "best.safetensors", m, "fusionnet", m.init_kwargs)
    StageManifest(run.dir("recon_random")).finish(run.fps["recon_random"], stage_config(cfg, _BY["recon_random"]))


def _qmap_worker(root: str) -> None:
    root = Path(root)
    run_pipeline(root / "dist_linear", _cfg("linear"), stages=_upto("qmaps"), progress=False,
                 distributed=True, log=lambda _m: None)
    run_pipeline(root / "dist_fusion", _cfg("fusionnet"), stages=["qmaps"], progress=False, distributed=True,
                 log=lambda _m: None)


def _maps(rundir: Path) -> dict:
    files = sorted((rundir / "qmaps").glob("*/*.npz"))
    return {f.relative_to(rundir).as_posix(): np.load(f)["q"] for f in files}


def test_distributed_qmaps_equal_single_process(tmp_path):
    for name, pred in (("single_linear", "linear"), ("single_fusion", "fusionnet")):
        if pred == "fusionnet":
            _prepare_learned(tmp_path / name, _cfg(pred))
            stages = ["qmaps"]
        else:
            stages = _upto("qmaps")
        run_pipeline(tmp_path / name, _cfg(pred), stages=stages, progress=False, log=lambda _m: None)
    _prepare_learned(tmp_path / "dist_fusion", _cfg("fusionnet"))
    qdist.launch_local(_qmap_worker, 2, args=(str(tmp_path),))
    for kind in ("linear", "fusion"):
        a, b = _maps(tmp_path / f"single_{kind}"), _maps(tmp_path / f"dist_{kind}")
        assert len(a) == 6 and a.keys() == b.keys()
        for k in a:
            assert np.array_equal(a[k], b[k]), (kind, k)
        man = StageManifest(tmp_path / f"dist_{kind}" / "qmaps").read()
        assert man["status"] == "done" and man["info"]["computed"] == 6


# ------------------------------------------------------------------ training
def _frames():
    from qguide.data.synthetic import synthesize_frame

    train = [synthesize_frame(64, 48, seed) for seed in range(5)]  # 5 = 4 + 1: the last batch leaves a rank empty
    val = [synthesize_frame(64, 48, seed) for seed in range(10, 13)]
    return train, val


def _train(out_dir, epochs: int):
    from qguide.training import TrainConfig, train_recon

    train, val = _frames()
    cfg = TrainConfig(epochs=epochs, batch_size=4, progress=False, seed=3, device="cpu", patience=5)
    return train_recon(_NET, {"size": "tiny"}, train, val, "random", 60, "rmse", DT, cfg, out_dir)


def _train_worker(root: str) -> None:
    root = Path(root)
    _train(root / "dist", 2)          # (b) two epochs on 2 ranks
    _train(root / "resume_1to2", 2)   # (c) resumes a 1-rank epoch on 2 ranks
    _train(root / "resume_2to1", 1)   # (c) one epoch on 2 ranks, resumed below on 1 rank


def _log(out_dir) -> np.ndarray:
    with open(Path(out_dir) / "log.csv") as fh:
        rows = list(csv.DictReader(fh))
    return np.array([[float(r["epoch"]), float(r["train_loss"]), float(r["val_rmse"]), float(r["lr"])] for r in rows])


def _weights(out_dir) -> dict:
    return load_file(str(Path(out_dir) / "last.safetensors"))


def _close_weights(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if a[k].is_floating_point():
            torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=k)
        else:
            assert torch.equal(a[k], b[k]), k


def test_ddp_training_matches_single_process_and_resumes_on_other_world_size(tmp_path):
    _train(tmp_path / "single", 2)
    _train(tmp_path / "resume_1to2", 1)
    qdist.launch_local(_train_worker, 2, args=(str(tmp_path),))
    _train(tmp_path / "resume_2to1", 2)
    ref, ref_w = _log(tmp_path / "single"), _weights(tmp_path / "single")
    assert ref.shape == (2, 4)
    for name in ("dist", "resume_1to2", "resume_2to1"):
        got = _log(tmp_path / name)
        assert got.shape == ref.shape, name
        np.testing.assert_allclose(got, ref, rtol=1e-4, err_msg=name)
        _close_weights(_weights(tmp_path / name), ref_w)
    # the checkpoint holds the plain (un-wrapped, BatchNorm) network: it loads without DDP
    from qguide.core.checkpoint import load_checkpoint

    model, meta = load_checkpoint(tmp_path / "dist" / "best.safetensors")
    assert meta["model_name"] == _NET
    assert not any(isinstance(m, qdist.GlooSyncBatchNorm) for m in model.modules())


def test_shard_and_single_process_fallback():
    ctx = qdist.DistContext(rank=1, world_size=3)
    assert qdist.shard(range(8), ctx) == [1, 4, 7]
    single = qdist.init_distributed("cpu")
    assert single.world_size == 1 and single.is_main and single.device.type == "cpu"
    assert qdist.shard([1, 2, 3]) == [1, 2, 3]
    assert qdist.all_reduce_mean(2.5) == 2.5 and qdist.broadcast_object({"a": 1}) == {"a": 1}
    qdist.barrier()
