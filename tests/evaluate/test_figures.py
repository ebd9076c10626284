"""Readable figures: units on every colour bar, text >= 10 pt, no meaningless ticks, visible
sample markers, widths that the report shows at natural size, deterministic PNGs; and the
Q-map comparison over B, P and M."""

from __future__ import annotations

import numpy as np
import pytest

from qguide.evaluate import figures as F
from qguide.data.synthetic import synthesize_frame
from qguide.pipeline.evaluation_stages import comparison_budgets, predictor_label, qmap_comparison, qmap_of
from qguide.predictors import create_predictor

DT = 100.0


@pytest.fixture
def drawn(monkeypatch):
    """Every figure saved, as (figure, PNG size in px)."""
    from PIL import Image

    out = []
    real = F._save

    def save(fig, path):
        real(fig, path)
        with Image.open(path) as im:
            out.append((fig, im.size))

    monkeypatch.setattr(F, "_save", save)
    return out


def _texts(fig) -> list:
    from matplotlib.text import Text

    return [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]


def _check_readable(fig, size) -> list[str]:
    """The rules every figure keeps; returns its visible strings."""
    from matplotlib.image import AxesImage

    assert size[0] <= 1100, size  # shown at natural size in the report's 1100 px column
    small = [(t.get_text(), t.get_fontsize()) for t in _texts(fig) if t.get_fontsize() < 10]
    assert not small, small
    for ax in fig.get_axes():
        ims = [a for a in ax.get_children() if isinstance(a, AxesImage)]
        if ims and ax.get_label() != "<colorbar>":
            assert len(ax.get_xticks()) == 0 and len(ax.get_yticks()) == 0, ax.get_title()
    return [t.get_text() for t in _texts(fig)]


def _frames(n=2):
    return [synthesize_frame(64, 48, seed=s) for s in range(n)]


def test_units_of_q_and_metrics():
    assert F.q_label("rmse").endswith("squared error [m²]")
    assert F.q_label("mad").endswith("absolute error [m]")
    assert "relative error" in F.q_label("rel") and "[" not in F.q_label("rel")
    assert F.metric_label("rmse", 1.234) == "RMSE 1.23 m" and F.metric_label("rel") == "REL"
    assert F.q_ticks(16.0, 2) == [0.0, 1.0, 16.0]  # evenly spaced on the Q**0.25 scale


def test_marker_size_follows_frame_budget_and_panel():
    s = F.marker_size
    assert s((96, 160), 150, 2.5) > s((96, 160), 600, 2.5)  # denser patterns, smaller markers
    assert s((96, 160), 600, 3.0) > s((96, 160), 600, 2.0)  # larger panels, larger markers
    assert s((760, 1280), 9728, 2.5) == 1.5 and s((48, 64), 10, 2.5) == 6.0  # kept visible, never blobs


def test_qualitative_figure_units_titles_and_markers(drawn, tmp_path):
    frames = _frames(2)
    kinds = ["random", "grid", "superpixel", "importance", "oracle"]
    panels = []
    for f in frames:
        p = F.FramePanel(f)
        for i, k in enumerate(kinds):
            m = np.zeros(f.shape, bool)
            m.flat[np.random.default_rng(i).choice(m.size, 61, replace=False)] = True
            p.masks[k], p.predictions[k], p.errors[k] = m, f.depth * 0.9, 0.1 + i
        panels.append(p)
    F.qualitative_figure(panels, tmp_path / "q.png", metric="rel")
    [(fig, size)] = drawn
    texts = _check_readable(fig, size)
    assert texts.count("depth [m]") == 2  # one colour bar per frame, in metres
    assert sum("REL 0.1" in t for t in texts) == 2 and not any("RMSE" in t for t in texts)
    from matplotlib.collections import PathCollection

    dots = [c for c in fig.findobj(PathCollection) if len(c.get_offsets()) == 61]
    assert len(dots) == 2 * len(kinds)
    d = F.marker_size(frames[0].shape, 61, (F.WIDTH - 1.0) / 4)
    for c in dots:
        assert np.allclose(c.get_sizes(), d * d) and d >= 1.5
        assert np.allclose(c.get_edgecolors()[0][:3], 1.0)  # white edge around red


def test_q_figure_colour_bar_in_units_of_q(drawn, tmp_path):
    f = _frames(1)[0]
    q = np.where(f.valid_mask(DT), f.depth / 10, 0).astype(np.float32)
    F.q_figure([(f, q, q * 1.1)], tmp_path / "a.png", metric="rel", dt=DT)
    F.q_figure([(f, q, q * 1.1)], tmp_path / "b.png", metric="rmse", dt=DT)
    (fa, sa), (fb, sb) = drawn
    assert F.q_label("rel") in _check_readable(fa, sa) and F.q_label("rmse") in _check_readable(fb, sb)
    assert (tmp_path / "a.png").read_bytes() != (tmp_path / "b.png").read_bytes()
    F.q_figure([(f, q, q * 1.1)], tmp_path / "c.png", metric="rel", dt=DT)
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "c.png").read_bytes()  # deterministic


def test_scatter_sigma_and_training_figures_readable(drawn, tmp_path):
    rows = [{"network": "own", "pattern": p, "frame": f"f{i}", "rmse": 1.0 + i + j, "rel": 0.1 * (i + j + 1)}
            for i in range(4) for j, p in enumerate(["random", "grid", "importance"])]
    F.scatter_figure(rows, tmp_path / "s.png", ["random", "grid", "importance"])
    sweep = {"metric": "rel", "random": 0.2, "kinds": ["importance"],
             "sweep": [{"sigma": s, "smoothing": b, "importance": 0.1 * s + b} for b in (0.0, 1.0) for s in (1.0, 2.0)]}
    assert F.sigma_figure(sweep, tmp_path / "g.png", predictor="linear interpolation")
    text = "epoch,train_loss,val_rmse,lr,seconds\n1,3.0,2.0,0.001,1.0\n2,2.0,1.5,0.001,1.0\n"
    curves = [F.TrainingCurve.from_csv(text, "recon_random", "depth-completion networks"),
              F.TrainingCurve.from_csv(text.replace("val_rmse", "val_spearman"), "rgb2q", "RGB2Q translator")]
    assert F.training_figure(curves, tmp_path / "t.png")
    assert not F.training_figure([], tmp_path / "none.png") and not (tmp_path / "none.png").exists()
    (fs, ss), (fg, sg), (ft, st) = drawn
    assert "RMSE [m]" in _check_readable(fs, ss)
    assert any("reconstructed by linear interpolation" in t for t in _check_readable(fg, sg))
    tt = _check_readable(ft, st)
    assert "validation rmse" in tt and "validation spearman" in tt and "recon_random" in tt and "rgb2q" in tt


def test_training_log_parsing():
    c = F.TrainingCurve.from_csv("epoch,train_loss,val_rel,lr,seconds\n1,0.5,nan,0.001,1\n", "x", "y")
    assert c.val_name == "rel" and c.epochs == [1] and np.isnan(c.val[0])
    assert F.TrainingCurve.from_csv("epoch,train_loss,val_rel,lr,seconds\n", "x", "y") is None
    assert F.TrainingCurve.from_csv("a,b\n1,2\n", "x", "y") is None


def test_qmap_comparison_same_patterns_for_every_metric(drawn, tmp_path):
    """At one budget every metric averages over the same J patterns: then Q_REL * y is Q_MAD
    exactly and Q_RMSE >= Q_MAD ** 2 (Jensen), pixel by pixel."""
    frames = _frames(2)
    lin = create_predictor("linear")
    budgets = comparison_budgets(61)
    assert budgets == [61, 6] and comparison_budgets(5) == [5, 1] and comparison_budgets(1) == [1]
    label = predictor_label(False, "linear")
    cmp = qmap_comparison(frames, {label: lin, "nearest": create_predictor("nearest")}, budgets,
                          ["rmse", "rel", "mad"], 5, DT, 7, "valid")
    assert len(cmp.maps) == 2 * 2 * 2 * 3
    for f in frames:
        v = f.valid_mask(DT)
        for b in budgets:
            q = {m: cmp.maps[(f.name, label, b, m)].astype(np.float64) for m in ("rmse", "rel", "mad")}
            assert np.allclose(q["rel"][v] * f.depth[v], q["mad"][v], rtol=1e-5, atol=1e-6)
            assert np.all(q["rmse"][v] >= q["mad"][v] ** 2 * (1 - 1e-5) - 1e-9)
            assert np.all(q["rmse"][~v] == 0)
        # the run's cell is the map stage qmaps stores (Algorithm 1 seeded by run seed and frame)
        assert np.array_equal(cmp.maps[(f.name, label, 61, "rmse")], qmap_of(lin, f, 61, 5, "rmse", DT, 7, "valid"))
        assert not np.array_equal(cmp.maps[(f.name, label, 61, "rmse")], cmp.maps[(f.name, label, 6, "rmse")])
    F.qmap_comparison_figure(cmp, tmp_path / "bpm.png")
    [(fig, size)] = drawn
    texts = _check_readable(fig, size)
    for m in ("rmse", "rel", "mad"):
        assert texts.count(F.q_label(m)) == 2 and texts.count(f"M = {m.upper()}") == 2  # per frame
    assert sum(t.startswith(f"{label}\nB = 6 (0.2%)") for t in texts) == 2


def test_metric_comparison_figure(drawn, tmp_path):
    f = _frames(1)[0]
    m = np.zeros(f.shape, bool)
    m[::6, ::6] = True
    views = [F.BranchView("rmse", f.depth ** 2 / 100, m, 1.0, 0.0), F.BranchView("rel", f.depth / 100, m, 3.0, 0.0)]
    F.metric_comparison_figure([(f, views)], tmp_path / "m.png")
    [(fig, size)] = drawn
    texts = _check_readable(fig, size)
    assert "Q-hat, M = RMSE" in texts and "Q-hat, M = REL" in texts
    assert "Q-hat: expected squared error [m²]" in texts and "Q-hat: expected relative error |y − ŷ|/y" in texts
    assert any(t.startswith("importance pattern, M = REL") and "sigma 3 px" in t for t in texts)


def test_two_pass_figure_shows_both_passes(drawn, tmp_path):
    from qguide.patterns.twopass import depth_edge_importance, first_pass, second_pass

    f = _frames(1)[0]
    budget, share = 60, 0.5
    first = first_pass(f.shape, budget, share)
    returns = np.where(first, f.depth, 0.0)
    qmap = depth_edge_importance(returns)
    mask = second_pass(qmap, budget, 2.0, share, first=first)
    view = F.TwoPassView("twopass_rule", first, returns, qmap, mask, share, 2.0)
    F.two_pass_figure([(f, [view])], tmp_path / "t.png")
    [(fig, size)] = drawn
    texts = _check_readable(fig, size)
    assert f"first pass: {int(first.sum())} samples\non the coarse grid (share 0.5)" in texts
    assert f"full pattern: {budget} samples\n{budget - int(first.sum())} in the second pass, sigma 2 px" in texts
    assert "depth [m]" in texts and "first pass" in texts and "second pass" in texts
    # the full pattern's panel draws every sample once: the first pass in white, the rest in red
    [ax] = [a for a in fig.get_axes() if a.get_title().startswith("full pattern")]
    pts = [c for c in ax.collections if len(c.get_offsets())]
    assert sorted(len(c.get_offsets()) for c in pts) == sorted([int(first.sum()), budget - int(first.sum())])


def test_paper_preset_is_the_papers_method_and_others_name_their_additions():
    from qguide.core.config import load_config
    from qguide.evaluate.report import paper_differences

    assert paper_differences(load_config(preset="paper")) == []
    quick = " ".join(paper_differences(load_config(preset="quick")))
    for needle in ("blurred", "linear interpolation", "train.recon_finetune.from_rand", "train.recon_branch.warm_start",
                   "grid_fraction", "train.rgbd2q_branch",
                   "zoom + crop", "Pix2PixHD", "train.rgb2q.adversarial"):
        assert needle in quick, needle
    assert "train_oracle" not in quick  # the demo feeds oracle patterns to DepthReconQ, as the paper does
    assert "train_oracle" in " ".join(paper_differences(load_config(preset="quick",
                                                                    overrides=["predictor.train_oracle=true"])))
    assert "predictor.prior" not in quick and "the paper's P is the plain network" in quick
    assert not any("linear interpolation of the samples" in d
                   for d in paper_differences(load_config(preset="quick", overrides=["predictor.prior=none"])))
    lin = paper_differences(load_config(preset="linear"))
    assert not any("DepthRecon" in d or "P (" in d for d in lin)
    assert paper_differences(load_config(preset="paper", overrides=["sampling.smoothing=1.0"]))[0].startswith("Q and")
