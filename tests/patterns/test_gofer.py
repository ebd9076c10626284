"""Gofer et al. 2021 ensemble-variance sampling: budgets, closed loop, selection, ensemble training."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from qguide.data.frame import Frame
from qguide.core.errors import ConfigError
from qguide.patterns.gofer import gofer_pattern, gofer_patterns, load_ensemble, phase_budgets, train_gofer_ensemble
from qguide.nets import create_model, forward_padded
from qguide.nets.common import dense_priors
from qguide.predictors.base import Predictor
from qguide.training import ReconDataset, TrainConfig, phase_counts

torch.set_num_threads(1)
DT = 100.0


class ToyMember(Predictor):
    """A cheap ensemble member whose output depends on RGB, on the sample values and on m."""

    uses_rgb = True

    def __init__(self, m: int, log: list | None = None):
        self.m, self.log = m, log

    def predict(self, rgb, sparse):
        rgb, sparse = self.check_batch(rgb, sparse)
        if self.log is not None:
            self.log.append(sparse.copy())
        n, h, w = sparse.shape
        yy, xx = np.mgrid[:h, :w].astype(np.float32)
        cnt = (sparse > 0).sum(axis=(1, 2), keepdims=True)
        mean = sparse.sum(axis=(1, 2), keepdims=True) / np.maximum(cnt, 1)
        wave = np.sin(0.37 * (self.m + 1) * xx + 0.21 * self.m * yy + 0.05 * mean)
        out = mean + (1 + self.m) * (rgb[..., 0] / 255.0) * wave
        return np.where(sparse > 0, sparse, out).astype(np.float32)


def _frame(i: int = 0, h: int = 24, w: int = 32) -> Frame:
    r = np.random.default_rng(i)
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    d = (5 + 0.3 * yy + 0.2 * xx + r.uniform(0, 2, (h, w))).astype(np.float32)
    d[:3] = 150.0  # beyond DT
    d[4, 4:8] = 0.0  # no ground truth
    rgb = r.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return Frame(rgb, d, f"g{i}")


def _ens(k=3, log=None):
    return [ToyMember(m, log) for m in range(k)]


def test_phase_budgets_exact_and_balanced():
    for b in range(0, 60):
        for k in range(1, 9):
            pb = phase_budgets(b, k)
            assert len(pb) == k and sum(pb) == b and max(pb) - min(pb) <= 1
            assert pb == sorted(pb, reverse=True)  # remainder to the first phases
            assert phase_counts(b, k) == list(np.cumsum([0] + pb[:-1]))
    assert phase_budgets(154, 4) == [39, 39, 38, 38] and phase_budgets(2, 4) == [1, 1, 0, 0]
    with pytest.raises(ConfigError):
        phase_budgets(10, 0)


@pytest.mark.parametrize("selection", ["greedy", "proportional"])
def test_exact_budget_many_budgets_and_phases(selection):
    f = _frame()
    for b in (1, 2, 3, 5, 7, 10, 33, 154):
        for k in (1, 2, 3, 4, 5, 7):
            mask, ph = gofer_pattern(f.rgb, f.depth, b, _ens(), K=k, depth_threshold=DT, selection=selection,
                                     rng=b * 10 + k, return_phases=True)
            assert mask.dtype == bool and mask.shape == f.shape and mask.sum() == b
            assert np.array_equal(ph > 0, mask)
            assert [int((ph == j).sum()) for j in range(1, k + 1)] == phase_budgets(b, k)
    with pytest.raises(ConfigError):
        gofer_pattern(f.rgb, f.depth, 0, _ens())
    with pytest.raises(ConfigError):
        gofer_pattern(f.rgb, f.depth, f.depth.size + 1, _ens())


def test_phase_one_sees_rgb_only_then_the_measured_samples():
    f = _frame()
    log: list = []
    M, K, B = 3, 4, 22
    mask, ph = gofer_pattern(f.rgb, f.depth, B, _ens(M, log), K=K, depth_threshold=DT, return_phases=True)
    assert len(log) == M * K  # every member once per phase
    counts = np.cumsum([0] + phase_budgets(B, K)[:-1])
    for k in range(K):
        before = (ph > 0) & (ph <= k)  # samples of phases 1..k are the input of phase k+1
        expect = np.where(before & f.valid_mask(DT), f.depth, 0.0)
        for s in log[k * M:(k + 1) * M]:
            assert np.array_equal(s[0], expect)
            assert (s[0] > 0).sum() <= counts[k]
    assert not log[0].any()  # phase 1: empty sparse input


@pytest.mark.parametrize("selection,nms", [("greedy", 0), ("greedy", 2), ("proportional", 0)])
def test_closed_loop_uses_ground_truth_only_at_samples(selection, nms):
    f = _frame(1)
    kw = dict(K=4, depth_threshold=DT, selection=selection, nms_radius=nms)
    mask = gofer_pattern(f.rgb, f.depth, 40, _ens(), rng=7, **kw)
    r = np.random.default_rng(99)
    other = f.depth.copy()
    junk = r.choice([0.0, np.nan, 500.0, 1.0, 42.0], size=f.shape).astype(np.float32) * r.uniform(0.5, 2, f.shape)
    other[~mask] = junk[~mask]  # arbitrary, including no return, NaN and beyond DT
    assert np.array_equal(gofer_pattern(f.rgb, other, 40, _ens(), rng=7, **kw), mask)
    # ... while the ground truth AT the samples does steer later phases (the test can see a leak)
    _, ph = gofer_pattern(f.rgb, f.depth, 40, _ens(), rng=7, return_phases=True, **kw)
    moved = f.depth.copy()
    moved[ph == 1] = np.where(moved[ph == 1] <= DT, moved[ph == 1] + 7.0, 20.0)
    assert not np.array_equal(gofer_pattern(f.rgb, moved, 40, _ens(), rng=7, **kw), mask)


def test_samples_beyond_dt_return_nothing():
    f = _frame(2)
    far = f.depth.copy()
    far[:12] = 150.0
    log: list = []
    mask, ph = gofer_pattern(f.rgb, far, 60, _ens(3, log), K=3, depth_threshold=DT, return_phases=True)
    assert (mask & (far > DT)).any()  # the method does not know where the returns are
    last = log[-1][0]  # the input of phase 3: the measurements of phases 1 and 2
    assert ((ph[:12] > 0) & (ph[:12] < 3)).any()
    assert (last[far > DT] == 0).all() and (last[~mask] == 0).all()
    ok = (ph > 0) & (ph < 3) & (far > 0) & (far <= DT)
    assert np.array_equal(last > 0, ok) and np.array_equal(last[ok], far[ok])


def test_proportional_deterministic_per_rng_and_greedy_ignores_it():
    f = _frame(3)
    a = gofer_pattern(f.rgb, f.depth, 50, _ens(), selection="proportional", rng=np.random.default_rng(5))
    b = gofer_pattern(f.rgb, f.depth, 50, _ens(), selection="proportional", rng=np.random.default_rng(5))
    c = gofer_pattern(f.rgb, f.depth, 50, _ens(), selection="proportional", rng=6)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    with pytest.raises(TypeError):
        gofer_pattern(f.rgb, f.depth, 50, _ens(), selection="proportional", rng=None)
    g1 = gofer_pattern(f.rgb, f.depth, 50, _ens(), rng=1)
    assert np.array_equal(g1, gofer_pattern(f.rgb, f.depth, 50, _ens(), rng=2))
    named = dict(gofer_patterns([f, _frame(4)], 50, _ens(), selection="proportional", seed=3))
    assert sorted(named) == ["g3", "g4"] and all(m.sum() == 50 for m in named.values())
    with pytest.raises(ConfigError):
        gofer_pattern(f.rgb, f.depth, 5, _ens(), selection="best")


def test_greedy_top_variance_ties_nms_and_allowed():
    f = _frame(5)
    # one member: zero variance everywhere -> the lowest flat indices, phase after phase
    m1 = gofer_pattern(f.rgb, f.depth, 10, _ens(1), K=3)
    assert np.array_equal(np.flatnonzero(m1), np.arange(10))
    # phase 1 of greedy = the top-variance pixels of the RGB-only predictions
    ens = _ens()
    preds = np.stack([p.predict(f.rgb[None], np.zeros((1,) + f.shape, np.float32))[0] for p in ens]).astype(np.float64)
    v = preds.var(0).ravel()
    _, ph = gofer_pattern(f.rgb, f.depth, 20, ens, K=2, return_phases=True)
    top = np.argsort(-v, kind="stable")[:10]
    assert set(np.flatnonzero(ph == 1)) == set(top)
    # NMS: picks more than nms_radius apart; budget exact even when the radius is far too large
    mask = gofer_pattern(f.rgb, f.depth, 12, ens, K=2, nms_radius=3)
    ys, xs = np.nonzero(mask)
    d2 = (ys[:, None] - ys[None]) ** 2 + (xs[:, None] - xs[None]) ** 2
    assert mask.sum() == 12 and (d2[~np.eye(12, dtype=bool)] > 9).all()
    assert gofer_pattern(f.rgb, f.depth, 30, ens, K=2, nms_radius=40).sum() == 30
    # allowed region
    allowed = np.zeros(f.shape, bool)
    allowed[10:20, 5:25] = True
    for sel in ("greedy", "proportional"):
        m = gofer_pattern(f.rgb, f.depth, 37, ens, selection=sel, rng=0, allowed=allowed)
        assert m.sum() == 37 and not (m & ~allowed).any()
    with pytest.raises(ConfigError):
        gofer_pattern(f.rgb, f.depth, 201, ens, allowed=allowed)


def test_random_phases_training_patterns():
    frames = [_frame(i) for i in range(4)]
    ds = ReconDataset(frames, "random_phases", 154, DT, 0, None, train=True, flip=False, phases=4)
    seen = set()
    for epoch in range(12):
        ds.epoch = epoch
        for f in frames:
            n = int(ds.mask(f).sum())
            assert n in (0, 39, 78, 116)
            seen.add(n)
    assert seen == {0, 39, 78, 116}
    val = ReconDataset(frames, "random_phases", 154, DT, 0, None, train=False, flip=False, phases=4)
    a = val.mask(frames[0])
    val.epoch = 3
    assert np.array_equal(a, val.mask(frames[0]))
    ds.epoch = next(e for e in range(50) if ReconDataset(frames[:1], "random_phases", 154, DT, 0, None, True, False,
                                                         phases=4).mask(frames[0], e).sum() == 0)
    _, sparse, _ = ds[0]
    assert not sparse.numpy().any()


@pytest.mark.parametrize("name", ["fusionnet", "unet"])
def test_networks_accept_zero_samples(name):
    s = torch.zeros(2, 1, 24, 32)
    pa, p = dense_priors(s, (s > 0).float())
    # no sample at all: a constant first guess, so the networks still predict from RGB alone
    assert torch.equal(pa, torch.full_like(s, 0.1)) and torch.equal(p, torch.full_like(s, 0.1))
    torch.manual_seed(0)
    model = create_model(name, size="tiny").eval()
    rgb = torch.from_numpy(np.stack([_frame(0).rgb, _frame(1).rgb])).permute(0, 3, 1, 2).float()
    with torch.no_grad():
        out = forward_padded(model, rgb, s)
    assert all(torch.isfinite(v).all() for v in out.values())


def test_train_tiny_ensemble_and_sample_with_it(tmp_path):
    frames = [_frame(i) for i in range(4)]
    val = [_frame(9)]
    cfg = TrainConfig(epochs=1, batch_size=2, progress=False, seed=1, device="cpu")
    paths = train_gofer_ensemble("unet", {"size": "tiny"}, frames, val, 24, 4, 2, "rmse", DT, cfg, tmp_path)
    assert [p.parent.name for p in paths] == ["member_0", "member_1"] and all(p.is_file() for p in paths)
    fps = [json.loads((tmp_path / f"member_{m}" / "done.json").read_text())["fingerprint"] for m in range(2)]
    assert fps[0]["train"] != fps[1]["train"] and fps[0]["pattern"] == "random_phases" and fps[0]["phases"] == 4
    assert fps[0]["val"] == fps[1]["val"] and fps[0]["config"]["seed"] != fps[1]["config"]["seed"]
    assert train_gofer_ensemble("unet", {"size": "tiny"}, frames, val, 24, 4, 2, "rmse", DT, cfg, tmp_path) == paths
    ens = load_ensemble(paths, device="cpu")
    assert len(ens) == 2 and len(load_ensemble(tmp_path, device="cpu")) == 2
    f = _frame(11)
    mask = gofer_pattern(f.rgb, f.depth, 24, ens, K=4, depth_threshold=DT)
    assert mask.sum() == 24
    with pytest.raises(Exception):
        train_gofer_ensemble("unet", {"size": "tiny"}, frames[:1], val, 24, 4, 2, "rmse", DT, cfg, tmp_path / "x")
