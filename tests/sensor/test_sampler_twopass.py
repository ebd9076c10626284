"""The sensor path of the learned two-pass kind: Sampler.first_pass / pattern(kind="twopass") (issue 27)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from qguide.core.errors import ConfigError
from qguide.patterns.twopass import first_pass


def _scene(shape=(60, 80), seed=0):
    rng = np.random.default_rng(seed)
    d = np.full(shape, 2.0)
    d[:, 35 + seed:] = 3.5
    d[20:35, 10:25] = 1.2
    return d + 0.01 * rng.random(shape)


def _samplers(tmp_path):
    from qguide import Sampler
    from qguide.core.checkpoint import save_checkpoint
    from qguide.rgb2q.translators import create_translator

    model = create_translator("rgbd2q", size="tiny")  # untrained: the rule's map exactly
    ckpt = save_checkpoint(tmp_path / "rgbd2q.safetensors", model, "rgbd2q", model.init_kwargs,
                           extra={"q_power": 0.25, "q_scale": 1.0})
    plain = Sampler.from_checkpoints(predictor="linear", sampling={"sigma": 2.0, "smoothing": 1.0,
                                                                   "grid_fraction": 0.05})
    chosen = {"sigma": 2.0, "smoothing": 1.0, "grid_fraction": 0.3}
    spec = dataclasses.replace(plain.spec, translators={"rgbd2q": ckpt},
                               kind_sampling={"twopass": chosen, "twopass_rule": chosen})
    return Sampler(spec, device="cpu"), plain


def test_sampler_twopass_has_exactly_b_with_its_first_pass_and_an_untrained_one_is_the_rule(tmp_path):
    s, _ = _samplers(tmp_path)
    d = _scene()
    rgb = np.random.default_rng(1).integers(0, 256, d.shape + (3,), dtype=np.uint8)
    first = s.first_pass(rgb, 96, "twopass")
    np.testing.assert_array_equal(first, first_pass(d.shape, 96, 0.3))  # the chosen share
    measured = np.where(first, d, 0.0)
    mask = s.pattern(rgb, 96, "twopass", first=measured)
    assert mask.sum() == 96 and not (first & ~mask).any() and (mask & ~first).sum() == 96 - first.sum()
    np.testing.assert_array_equal(mask, s.pattern(rgb, 96, "twopass_rule", first=measured))


def test_a_model_without_the_translator_says_so_in_one_line(tmp_path):
    _, plain = _samplers(tmp_path)
    d = _scene()
    rgb = np.zeros(d.shape + (3,), np.uint8)
    measured = np.where(plain.first_pass(rgb, 96, "twopass"), d, 0.0)
    with pytest.raises(ConfigError, match="has no rgbd2q network, which the 'twopass' pattern needs") as e:
        plain.pattern(rgb, 96, "twopass", first=measured)
    assert "\n" not in str(e.value)


def test_simulate_runs_both_passes_of_twopass(tmp_path):
    from qguide.data.frame import Frame
    from qguide.sensor.simulate import simulate

    s, _ = _samplers(tmp_path)
    frames = [Frame(rgb=np.zeros((60, 80, 3), np.uint8), depth=_scene(seed=k).astype(np.float32), name=f"f{k}")
              for k in range(2)]
    res = simulate(s, frames, 96, "twopass", depth_threshold=4.0, progress=False)
    rule = simulate(s, frames, 96, "twopass_rule", depth_threshold=4.0, progress=False)
    assert res.summary["frames"] == 2 and all(r["samples"] == 96 for r in res.rows)
    assert [r["rmse"] for r in res.rows] == [r["rmse"] for r in rule.rows]
