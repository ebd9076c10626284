import pytest

from qguide.config import SCHEMA, list_presets, load_config, parse_value, to_toml
from qguide.errors import ConfigError
from qguide.pipeline import STAGE_NAMES, fingerprints


def test_presets_load():
    names = list_presets()
    for p in ("quick", "paper", "7scenes", "tiny", "linear"):
        assert p in names
        load_config(preset=p)
    paper = load_config(preset="paper")
    assert (paper["data.width"], paper["data.height"], paper["sampling.budget"], paper["sampling.J"]) == (1280, 760, 9728, 100)


def test_overrides_and_types(tmp_path):
    cfg = load_config(preset="quick", overrides=["sampling.budget=0.02", "sampling.metric=rel", "run.name=x y"])
    assert cfg["sampling.budget"] == 0.02 and cfg["sampling.metric"] == "rel" and cfg["run.name"] == "x y"
    assert parse_value("[1, 2]") == [1, 2] and parse_value("true") is True and parse_value("abc") == "abc"
    with pytest.raises(ConfigError, match="unknown key 'sampling.budgett'"):
        load_config(overrides=["sampling.budgett=3"])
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
    assert load_config(overrides=["predictor.qmap_batch=auto"])["predictor.qmap_batch"] == "auto"
    assert load_config(overrides=["predictor.qmap_batch=6"])["predictor.qmap_batch"] == 6
    for bad_batch in ("fast", "0", "-2"):
        with pytest.raises(ConfigError, match="predictor.qmap_batch: must be a count >= 1 or 'auto'"):
            load_config(overrides=[f"predictor.qmap_batch={bad_batch}"])
    bad = tmp_path / "c.toml"
    bad.write_text("[sampling]\nbudget = 'lots'\n")
    with pytest.raises(ConfigError, match=r"c\.toml: sampling.budget must be"):
        load_config(bad)
    bad.write_text("[sampling\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(bad)


def test_toml_roundtrip(tmp_path):
    cfg = load_config(preset="paper")
    p = tmp_path / "c.toml"
    p.write_text(to_toml(cfg))
    assert load_config(p) == cfg
    assert set(cfg) == set(SCHEMA)


def test_fingerprints_change_only_downstream():
    a = fingerprints(load_config(preset="quick"))
    b = fingerprints(load_config(preset="quick", overrides=["sampling.grid_fraction=0.1"]))
    changed = {s for s in STAGE_NAMES if a[s] != b[s]}
    assert "data" not in changed and "qmaps" not in changed and "rgb2q" not in changed
    assert {"sigma", "patterns_importance", "recon_importance", "evaluate", "report"} <= changed
    assert "recon_grid" not in changed and "patterns_fixed" not in changed
