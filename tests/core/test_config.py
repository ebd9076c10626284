import dataclasses

import pytest

from qguide.core.settings import describe
from qguide.core.config import (KEYS, SECTIONS, Config, describe_config, key_field, list_presets, load_config, parse_value,
                           to_toml)
from qguide.core.errors import ConfigError
from qguide.pipeline import STAGE_NAMES, fingerprints, stage_table
from qguide.pipeline.engine import INERT


def test_presets_load():
    names = list_presets()
    for p in ("quick", "paper", "7scenes", "tiny", "linear"):
        assert p in names
        load_config(preset=p)
    paper = load_config(preset="paper")
    opts = paper.data.sources[0]["options"]
    assert (opts["width"], opts["height"], paper.sampling.budget, paper.sampling.J) == (1280, 760, 9728, 100)
    assert paper["data.sources"] == [{"format": "synthetic", "options": {"frames": 3000, "width": 1280, "height": 760}}]


def test_overrides_and_types(tmp_path):
    cfg = load_config(preset="quick", overrides=["sampling.budget=0.02", "sampling.metric=rel", "run.name=x y"])
    assert cfg.sampling.budget == 0.02 and cfg.sampling.metric == "rel" and cfg.run.name == "x y"
    assert parse_value("[1, 2]") == [1, 2] and parse_value("true") is True and parse_value("abc") == "abc"
    with pytest.raises(ConfigError, match="unknown key 'sampling.budgett' \\(did you mean 'sampling.budget'\\?\\)"):
        load_config(overrides=["sampling.budgett=3"])
    with pytest.raises(ConfigError, match="did you mean 'sampling.depth_threshold'"):
        load_config(overrides=["sampling.depth_treshold=3"])
    with pytest.raises(ConfigError, match="sampling.J must be an integer"):
        load_config(overrides=["sampling.J=many"])
    with pytest.raises(ConfigError, match="unknown metric"):
        load_config(overrides=["sampling.metric=psnr"])
    with pytest.raises(ConfigError, match="grid_fraction"):
        load_config(overrides=["sampling.grid_fraction=1.0"])
    with pytest.raises(ConfigError, match="sigma"):
        load_config(overrides=["sampling.sigma=-1"])
    with pytest.raises(ConfigError, match="unknown preset"):
        load_config(preset="huge")
    assert load_config(overrides=["predictor.qmap_batch=auto"]).predictor.qmap_batch == "auto"
    assert load_config(overrides=["predictor.qmap_batch=6"]).predictor.qmap_batch == 6
    for bad_batch in ("fast", "0", "-2"):
        with pytest.raises(ConfigError, match="predictor.qmap_batch"):
            load_config(overrides=[f"predictor.qmap_batch={bad_batch}"])
    bad = tmp_path / "c.toml"
    bad.write_text("[sampling]\nbudget = 'lots'\n")
    with pytest.raises(ConfigError, match=r"c\.toml: sampling.budget must be"):
        load_config(bad)
    bad.write_text("[sampling\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(bad)


@pytest.mark.parametrize("item, match", [
    ("sampling.search.smoothing=[]", "sampling.search.smoothing: must hold at least one blur"),
    ("sampling.search.grid_fraction=[0.05, 1.5]", r"sampling.search.grid_fraction: every item must be a number in \[0, 0.99\]"),
    ("sampling.search.sigmas=[1.0]", "sampling.search: unknown entry 'sigmas' \\(did you mean 'sigma'\\?\\)"),
    ("sampling.search.sigma=2.0", "sampling.search.sigma must be a list"),
    ("data.sources.0.depth_scale=0", r"data.sources\[0\].depth_scale must be >"),
    ("train.recon.patience=-1", "train.recon.patience must be >="),
    ("evaluation.figures=-2", "evaluation.figures must be >="),
    ("train.rgb2q.lr=nan", "train.rgb2q.lr must be finite"),
    ("sampling.J=1000000000", "sampling.J must be <="),
    ("data.sources.0.options.frames=1000000000", r"data.sources\[0\].options.frames must be <="),
    ("data.sources.0.options.frame=10", r"data.sources\[0\].options: unknown option 'frame' of the synthetic source \(did you mean 'frames'\?\)"),
    ("data.sources.0.fromat=tum", r"data.sources\[0\]: unknown key 'fromat' \(did you mean 'format'\?\)"),
    ("data.sources=[]", "data.sources must be a list of at least one table"),
    ("sampling.sigma=1e6", "sampling.sigma must be <="),
    ("sampling.smoothing=1e9", "sampling.smoothing must be <="),
    ("run.device=mps", "run.device: unsupported device 'mps'"),
    ("data.resize=[8, 8]", "data.resize"),
    ("rgb2q.name=cyclegan", "rgb2q.name: unknown translator"),
    ("predictor.name=fusionnett", "did you mean 'fusionnet'"),
])
def test_ranges_checked_at_load(item, match):
    with pytest.raises(ConfigError, match=match):
        load_config(preset="tiny", overrides=[item])


def test_cuda_without_cuda_is_a_load_error():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ConfigError, match="CUDA is not available"):
        load_config(preset="tiny", overrides=["run.device=cuda"])


def test_every_training_setting_is_reachable():
    """Every field of every recipe's class is a key ``train.<role>.<field>``; [train.base] reaches
    every role that does not set the key itself."""
    from qguide.core.config import RECIPES

    for role, (cls, _, _) in RECIPES.items():
        for f in dataclasses.fields(cls):
            assert f"train.{role}.{f.name}" in KEYS
    cfg = load_config(preset="tiny", overrides=["train.base.amp=true", "train.rgb2q.vgg_weight=5.0",
                                                "train.recon_importance.epochs=5"])
    assert all(cfg[f"train.{r}.amp"] for r in RECIPES) and cfg["train.rgb2q.vgg_weight"] == 5.0
    assert cfg["train.recon_importance.epochs"] == 5 and cfg["train.recon_finetune.epochs"] == 2


def test_toml_roundtrip(tmp_path):
    for preset in list_presets():
        cfg = load_config(preset=preset)
        p = tmp_path / f"{preset}.toml"
        p.write_text(to_toml(cfg, comments=True))
        assert load_config(p) == cfg
    assert set(load_config(preset="tiny").flat()) == set(KEYS)


def test_describe_lists_every_key_with_doc():
    rows = describe_config(load_config(preset="quick"))
    assert [r["key"] for r in rows] == list(KEYS)
    assert all(r["doc"] for r in rows)
    by = {r["key"]: r for r in rows}
    assert by["sampling.J"]["value"] == 30 and by["sampling.J"]["default"] == 100
    assert "[1, 100000]" in by["sampling.J"]["range"]


def _other_value(key: str, cfg: Config):
    """A valid value of ``key`` different from the current one."""
    m, v = key_field(key).metadata, cfg[key]
    special = {"predictor.name": "unet", "rgb2q.name": "regression", "sampling.metric": "mad", "run.device": "cpu", "run.name": "other",
               "predictor.size": "paper", "rgb2q.size": "paper",
               "sampling.sigma": 2.5, "sampling.smoothing": 1.5, "predictor.qmap_batch": 3,
               "data.resize": [32, 24],
               "sampling.search": {"sigma": [1.5], "smoothing": [0.5], "grid_fraction": [0.05, 0.5]},
               "sampling.grid_fraction": 0.1,
               "data.sources": [{"format": "tum", "root": "/somewhere"}]}
    field = key.rsplit(".", 1)[1]
    special.update({key: {"lr": 0.003, "l1_weight": 2.0, "vgg_weights": "/vgg.pt"}[field]}
                   if field in ("lr", "l1_weight", "vgg_weights") else {})
    if key in special:
        return special[key]
    if isinstance(v, bool):
        return not v
    if isinstance(v, str):
        return next(c for c in m["choices"] if c != v)
    if isinstance(v, int):
        hi = m.get("le") if m.get("le") is not None else (m.get("lt", 10 ** 9) - 1)
        return v + 1 if v + 1 <= hi else v - 1
    if isinstance(v, float):
        for cand in (v * 0.5, v + 0.1, v * 1.5):
            try:
                cfg.copy().set(key, cand)
                if cand != v:
                    return cand
            except ConfigError:
                pass
    raise AssertionError(f"no alternative value for {key}")


@pytest.mark.parametrize("preset", ["tiny", "linear"])
def test_each_key_changes_exactly_the_stages_reading_it(preset):
    """Change every key in turn: the stages whose fingerprint changes are exactly those declaring
    the key and everything downstream of them (and none for inert keys)."""
    base = load_config(preset=preset)
    table = stage_table()
    fp0 = fingerprints(base)
    readers = {k: {s.name for s in table if k in s.keys()} for k in KEYS}
    down = {s.name: {s.name} for s in table}
    for s in table:  # stages in execution order: downstream closure
        for d in s.deps:
            for name, ds in down.items():
                if d in ds:
                    ds.add(s.name)
    flat0 = base.flat()
    for key in KEYS:
        if key == "evaluation.metrics":  # adds stages (a metric branch): tests/test_branches.py
            continue
        cfg = base.copy()
        cfg.set(key, _other_value(key, cfg))
        changed = {s for s, fp in fingerprints(cfg).items() if fp != fp0[s]}
        # a recipe key changes every role that inherits it: the resolved keys that moved
        moved = {k for k, v in cfg.flat().items() if v != flat0[k] and k not in INERT}
        assert key in moved or key in INERT, key
        expected = set().union(*[down[s] for k in moved for s in readers[k]])
        assert changed == expected, (key, sorted(changed ^ expected))
    # the keys the issue names are read (and fingerprinted) where they change results
    assert "qmaps" in readers["predictor.qmap_batch"] and "evaluate" in readers["predictor.qmap_batch"]
    assert {"recon_random", "qmaps", "rgb2q", "qhat", "evaluate"} <= readers["run.device"]
    assert not readers["run.workers"] - {"data", "check", "qmaps", "patterns_fixed"} and "run.workers" in INERT
    assert readers["train.recon.epochs"] == {"recon_random"} and "recon_importance" in readers["train.recon_importance.lr"]
    assert readers["train.rgb2q.epochs"] == {"rgb2q"} and not readers["train.base.epochs"]


def test_fingerprints_change_only_downstream():
    a = fingerprints(load_config(preset="quick"))
    b = fingerprints(load_config(preset="quick", overrides=["sampling.grid_fraction=0.1"]))
    changed = {s for s in STAGE_NAMES if a[s] != b[s]}
    assert "data" not in changed and "qmaps" not in changed and "rgb2q" not in changed
    assert {"sigma", "patterns_importance", "recon_importance", "evaluate", "report"} <= changed
    assert "recon_grid" not in changed and "patterns_fixed" not in changed


def test_every_section_field_declared_with_doc():
    for sec, cls in SECTIONS.items():
        for row in describe(cls):
            assert row["doc"], f"{sec}.{row['name']}"


