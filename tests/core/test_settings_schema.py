"""Training recipes, the configuration schema and its one migration, 1, 2 or 3 -> 4 (issue 28)."""

import dataclasses
import tomllib
import warnings

import pytest

from qguide.core.config import (CONSTANT_IN_3, CONSTANT_IN_4, METHOD_KEYS, RECIPES, SCHEMA, Config, list_presets,
                                load_config, migrate, preset_text, to_toml)
from qguide.core.errors import ConfigError
from qguide.pipeline import fingerprints

# The per-network training settings that today's presets gave under the epoch cascade of schema 1
# ("predictor.epochs -> finetune_epochs -> branch_finetune_epochs -> branch_importance_epochs, 0 = fall
# back to the previous"; gofer.epochs, 0 = predictor.epochs), worked out by hand from the presets as they
# were before the recipes: network -> (epochs, batch_size, lr, patience, started from).
# "rand": DepthReconRand's weights; "first": the first branch's network of its kind; None: from scratch.
OLD_CASCADE = {
    "tiny": {"random": (2, 4, 1e-3, 2, None), "grid": (2, 4, 1e-3, 2, "rand"), "importance": (2, 4, 1e-3, 2, "rand"),
             "gofer": (2, 4, 1e-3, 2, None), "gofer_final": (2, 4, 1e-3, 2, "rand"), "rgb2q": (2, 4, 2e-4, 2, None)},
    "quick": {"random": (16, 8, 2e-3, 8, None), "grid": (8, 8, 2e-3, 8, "rand"), "superpixel": (8, 8, 2e-3, 8, "rand"),
              "importance": (8, 8, 2e-3, 8, "rand"), "random@rel": (4, 8, 2e-3, 8, "first"),
              "grid@rel": (4, 8, 2e-3, 8, "first"), "importance@rel": (4, 8, 2e-3, 8, "first"),
              "gofer": (2, 8, 2e-3, 8, None), "gofer_final": (8, 8, 2e-3, 8, "rand"), "rgb2q": (10, 4, 1e-3, 10, None)},
    "7scenes": {"random": (6, 4, 2e-3, 10, None), "grid": (4, 4, 2e-3, 10, "rand"),
                "importance": (4, 4, 2e-3, 10, "rand"), "random@rel": (2, 4, 2e-3, 10, "first"),
                "superpixel@rel": (2, 4, 2e-3, 10, "first"), "importance@rel": (6, 4, 2e-3, 10, "first"),
                "rgb2q": (10, 4, 1e-3, 10, None)},
    "indoor": {"random": (6, 4, 2e-3, 10, None), "grid": (4, 4, 2e-3, 10, "rand"),
               "importance": (4, 4, 2e-3, 10, "rand"), "rgb2q": (10, 4, 1e-3, 10, None)},
    "paper": {"random": (40, 7, 1e-3, 8, None), "grid": (40, 7, 1e-3, 8, None), "importance": (40, 7, 1e-3, 8, None),
              "random@rel": (40, 7, 1e-3, 8, None), "importance@rel": (40, 7, 1e-3, 8, None),
              "rgb2q": (60, 1, 2e-4, 15, None)},
    "penet": {"random": (12, 8, 2e-3, 6, None), "grid": (12, 8, 2e-3, 6, "rand"), "oracle": (12, 8, 2e-3, 6, "rand"),
              "rgb2q": (15, 4, 2e-4, 10, None)},
    "linear": {"random": (20, 8, 1e-3, 8, None), "rgb2q": (15, 4, 2e-4, 10, None)},
}


def _network(cfg, net: str):
    """(training config, started from) of one network of the pipeline, as its stage builds them."""
    from qguide.pipeline.recon_stages import branch_start, recon_role, train_config

    if net in ("gofer", "rgb2q"):
        return train_config(cfg, net, 0, "cpu", False), None
    if net == "gofer_final":
        return train_config(cfg, "recon_finetune", 0, "cpu", False), \
            "rand" if cfg["train.recon_finetune.from_rand"] else None
    kind, _, branch = net.partition("@")
    role = recon_role(cfg, kind, branch or None)
    start = "first" if branch_start(cfg, branch or None) else (
        "rand" if kind != "random" and cfg[f"train.{role}.from_rand"] else None)
    return train_config(cfg, role, 0, "cpu", False), start


@pytest.mark.parametrize("preset", sorted(OLD_CASCADE))
def test_recipes_of_every_preset_equal_the_old_cascade(preset):
    cfg = load_config(preset=preset)
    for net, (epochs, batch, lr, patience, start) in OLD_CASCADE[preset].items():
        tc, got_start = _network(cfg, net)
        assert (tc.epochs, tc.batch_size, tc.lr, tc.patience, got_start) == (epochs, batch, lr, patience, start), net
    assert set(OLD_CASCADE) == set(list_presets())


def test_quick_resolves_every_training_setting_as_before():
    """Beyond epochs: every setting of every network of the quick preset (augmentation, schedule,
    objective) is what the schema 1 sections gave."""
    cfg = load_config(preset="quick")
    for net in ("random", "grid", "importance", "random@rel", "importance@rel", "gofer", "gofer_final"):
        tc, _ = _network(cfg, net)
        assert (tc.lr_schedule, tc.warmup_epochs, tc.scale_aug, tc.colour_aug, tc.aux_weight, tc.flip, tc.amp,
                tc.micro_batch) == ("cosine", 1.0, 1.25, 0.2, 0.1, True, False, 0), net
    rq, _ = _network(cfg, "rgb2q")
    assert (rq.adversarial, rq.power, rq.scale_aug, rq.colour_aug, rq.l1_weight) == (False, 0.25, 1.0, 0.0, None)


def test_presets_and_shipped_models_are_the_current_schema():
    from importlib import resources

    for name in list_presets():
        assert tomllib.loads(preset_text(name)).get("schema") == SCHEMA, name
    for model in ("indoor", "street"):
        path = resources.files("qguide.sensor.models") / model / "config.toml"
        assert tomllib.loads(path.read_text(encoding="utf-8"))["schema"] == SCHEMA
        with warnings.catch_warnings():
            warnings.simplefilter("error", DeprecationWarning)  # nothing to migrate
            load_config(str(path))
        for preset in list_presets():  # none of them is an old record waiting for the migration
            with warnings.catch_warnings():
                warnings.simplefilter("error", DeprecationWarning)
                load_config(preset=preset)


def test_shipped_models_still_load_and_verify():
    from qguide.sensor.models import model_dir, spec_from_model_dir

    for model in ("indoor", "street"):
        spec = spec_from_model_dir(model_dir(model))  # verifies every hash model.json records
        assert spec.networks and "random" in spec.networks


def test_shipped_model_configs_are_the_migrated_records():
    """The shipped models' config.toml are their schema 1 records upgraded: the networks train the same."""
    cfg = load_config("src/qguide/sensor/models/street/config.toml")
    assert (cfg["train.recon.epochs"], cfg["train.recon_finetune.epochs"], cfg["train.gofer.epochs"],
            cfg["train.rgb2q.epochs"], cfg["train.rgb2q.lr"]) == (30, 12, 6, 20, 2e-4)
    assert cfg["train.recon_importance.epochs"] == 12 and cfg.predictor.train_oracle


def test_migrate_maps_every_old_key_and_names_it():
    old = {"predictor": {"name": "unet", "epochs": 6, "lr": 0.002, "finetune_epochs": 4, "init_from_rand": True,
                         "branch_finetune_epochs": 2, "branch_importance_epochs": 0},
           "rgb2q": {"name": "regression", "epochs": 10, "adversarial": False},
           "gofer": {"enabled": True, "epochs": 3}, "sampling": {"grid_fraction_margin": 0.0}}
    with pytest.warns(DeprecationWarning) as rec:
        new = migrate(old, "old.toml")
    assert new == {"predictor": {"name": "unet"}, "rgb2q": {"name": "regression"}, "gofer": {"enabled": True},
                   "train": {"recon": {"epochs": 6, "lr": 0.002}, "recon_finetune": {"epochs": 4, "from_rand": True},
                             "recon_branch": {"epochs": 2, "warm_start": True},
                             "rgb2q": {"epochs": 10, "adversarial": False}, "gofer": {"epochs": 3}}}
    msg = str(rec[0].message)
    assert msg.startswith("old.toml: configuration schema 1")
    for pair in ("predictor.epochs -> train.recon.epochs", "rgb2q.epochs -> train.rgb2q.epochs",
                 "predictor.finetune_epochs -> train.recon_finetune.epochs", "gofer.epochs -> train.gofer.epochs",
                 "predictor.branch_finetune_epochs -> train.recon_branch.epochs",
                 "sampling.grid_fraction_margin (removed"):
        assert pair in msg, pair
    assert old["predictor"]["epochs"] == 6  # not modified
    # without init_from_rand, schema 1 ignored finetune_epochs: so does the migration
    with pytest.warns(DeprecationWarning, match="without init_from_rand"):
        off = migrate({"predictor": {"init_from_rand": False, "finetune_epochs": 3}}, "x")
    assert off == {"train": {"recon_finetune": {"from_rand": False}}}


def test_an_old_config_trains_what_it_did():
    """An old preset loads to the same recipes as its schema 2 form, and to the same fingerprints."""
    old_quick = """
[predictor]
name = "fusionnet"
epochs = 16
finetune_epochs = 8
branch_finetune_epochs = 4
batch_size = 8
lr = 0.002
patience = 8
[rgb2q]
adversarial = false
lr = 0.001
epochs = 10
batch_size = 4
[gofer]
enabled = true
epochs = 2
"""
    new = load_config(preset="quick")
    with pytest.warns(DeprecationWarning):
        old = migrate(tomllib.loads(old_quick), "quick (schema 1)")
    cfg = load_config(preset="quick")
    for k, v in __import__("qguide.core.config", fromlist=["_flatten"])._flatten(old).items():
        cfg.set(k, v)
    assert cfg == new and fingerprints(cfg) == fingerprints(new)


@pytest.mark.parametrize("item, match", [
    ("sampling.qmap_predictor=linear", "sampling.qmap_predictor = 'linear' is no longer a setting"),
    ("rgb2q.ensemble=3", "rgb2q.ensemble = 3 is no longer a setting"),
    ("sampling.grid_fraction_margin=0.03", "sampling.grid_fraction_margin = 0.03 is no longer a setting"),
    # schema 3's constants, at another value
    ("sampling.qmap_region=frame", "sampling.qmap_region = 'frame' is no longer a setting \\(schema 3\\): Algorithm 1"),
    ("sampling.compactness=10", "sampling.compactness = 10 is no longer a setting \\(schema 3\\): the superpixel"),
    ("gofer.nms_radius=2", "gofer.nms_radius = 2 is no longer a setting \\(schema 3\\)"),
    ("rgb2q.power=0.5", "rgb2q.power = 0.5 is no longer a setting \\(schema 3\\): RGB2Q learns Q\\*\\*0.25"),
])
def test_a_removed_switch_or_constant_is_refused_in_one_line(item, match):
    with pytest.raises(ConfigError, match=match) as exc:
        load_config(preset="tiny", overrides=[item])
    assert "\n" not in str(exc.value) and str(exc.value).startswith("--set ")


def test_old_set_keys_still_work_with_a_warning():
    with pytest.warns(DeprecationWarning, match=r"predictor.epochs -> train.recon.epochs"):
        cfg = load_config(preset="tiny", overrides=["predictor.epochs=3"])
    assert cfg["train.recon.epochs"] == 3 and cfg["train.recon_finetune.epochs"] == 3
    with pytest.warns(DeprecationWarning, match="removed; it was at its default"):
        load_config(preset="tiny", overrides=["rgb2q.ensemble=1"])


def test_recipes_inherit_and_set_reaches_one_role():
    cfg = load_config(preset="tiny", overrides=["train.recon_importance.epochs=5"])
    base = load_config(preset="tiny")
    a, b = fingerprints(base), fingerprints(cfg)
    changed = {s for s in a if a[s] != b[s]}
    assert "recon_importance" in changed and not changed & {"recon_random", "recon_grid", "recon_superpixel", "rgb2q"}
    assert cfg["train.recon_importance.epochs"] == 5 and cfg["train.recon.epochs"] == 2
    lr = load_config(preset="tiny", overrides=["train.base.lr=0.004"])
    assert all(lr[f"train.{r}.lr"] == 0.004 for r in RECIPES)  # no role of tiny sets its own lr
    with pytest.raises(ConfigError, match="unknown key 'train.recon.power'"):
        load_config(preset="tiny", overrides=["train.recon.power=1"])


def test_schema_is_written_and_checked(tmp_path):
    text = to_toml(load_config(preset="quick"))
    assert text.startswith(f"schema = {SCHEMA}\n")
    p = tmp_path / "c.toml"
    p.write_text(text)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        assert load_config(p) == load_config(preset="quick")
    p.write_text(f"schema = {SCHEMA + 1}\n")
    with pytest.raises(ConfigError, match=rf"c\.toml: configuration schema {SCHEMA + 1} is newer than this qguide's "
                                          rf"\({SCHEMA}\)"):
        load_config(p)
    p.write_text(f"schema = {SCHEMA}\n[predictor]\nepochs = 3\n")  # a schema 1 key in a current file
    with pytest.raises(ConfigError, match="since configuration schema 2 it is 'train.recon.epochs'"):
        load_config(p)
    p.write_text('schema = "two"\n')
    with pytest.raises(ConfigError, match="schema must be a positive integer"):
        load_config(p)


def test_method_keys_are_few_and_the_recipes_hold_the_training():
    """The permanent surface: 28 method keys (the issue's target is about 20; see the report), no
    training setting among them, and every recipe's class a training-settings class."""
    from collections import Counter

    from qguide.training.recipes import TrainSettings

    assert Counter(k.split(".")[0] for k in METHOD_KEYS) == {"run": 4, "data": 3, "sampling": 9, "predictor": 5,
                                                           "rgb2q": 2, "gofer": 1, "evaluation": 4}
    training = {f.name for f in dataclasses.fields(TrainSettings)}
    assert not [k for k in METHOD_KEYS if k.split(".")[1] in training]
    assert all(issubclass(cls, TrainSettings) for cls, _, _ in RECIPES.values())


def test_the_old_train_config_call_still_works():
    """Scripts call pipeline.recon.train_config(section, seed, device, progress): deprecated, the same
    settings as the recipe it stands for."""
    from qguide.pipeline.recon_stages import train_config

    cfg = load_config(preset="quick")
    with pytest.warns(DeprecationWarning, match=r"train_config\(section"):
        old_recon, old_rgb2q = train_config(cfg.predictor, 3, "cpu", False), train_config(cfg.rgb2q, 3, "cpu", False)
    assert old_recon == train_config(cfg, "recon", 3, "cpu", False) and old_recon.epochs == 16
    assert old_rgb2q == train_config(cfg, "rgb2q", 3, "cpu", False) and old_rgb2q.adversarial is False


# the tiny preset as schema 2 wrote it (qguide before the search table and the sources' options)
TINY_2 = """schema = 2
[run]
name = "tiny"
[data]
source = "synthetic"
seed = -1
frames = 8
width = 64
height = 48
[sampling]
budget = 0.02
J = 4
qmap_region = "valid"
sigma_grid = [1.0, 2.0]
smoothing_grid = [0.0, 1.0, 2.0]
grid_fraction_grid = [0.05, 0.15, 0.3, 0.5]
compactness = 20.0
[predictor]
size = "tiny"
[rgb2q]
size = "tiny"
power = 0.25
adversarial = true
[gofer]
nms_radius = 0
[evaluation]
random_patterns = 2
bootstrap = 100
figures = 1
[train.base]
batch_size = 4
patience = 2
[train.recon]
epochs = 2
[train.rgb2q]
epochs = 2
"""


# A schema 3 file as a run folder recorded it (to_toml writes every key): the single-source keys.
TINY_3 = """schema = 3
[data]
source = "synthetic"
root = ""
depth_scale = 256.0
options = {seed = -1, frames = 8, width = 64, height = 48}
resize = []
max_frames = []
on_bad_frame = "fail"
sources = []
"""


def test_a_schema_2_file_loads_as_the_current_preset(tmp_path):
    """Every schema 2 key is upgraded (or, at its fixed value, dropped), each named in one warning,
    and the file gives the configuration, so the fingerprints, of today's preset."""
    p = tmp_path / "old.toml"
    p.write_text(TINY_2)
    with pytest.warns(DeprecationWarning) as rec:
        old = load_config(p)
    msgs = [str(w.message) for w in rec if issubclass(w.category, DeprecationWarning)]
    assert len(msgs) == 1 and msgs[0].startswith(f"{p}: configuration schema 2, upgraded to {SCHEMA}: ")
    for pair in ("data.frames -> data.options.frames", "data.seed -> data.options.seed", "-> data.sources = [",
                 "sampling.sigma_grid -> sampling.search.sigma", "sampling.smoothing_grid -> sampling.search.smoothing",
                 "sampling.grid_fraction_grid -> sampling.search.grid_fraction",
                 "rgb2q.adversarial -> train.rgb2q.adversarial", "sampling.qmap_region (removed",
                 "sampling.compactness (removed", "rgb2q.power (removed", "gofer.nms_radius (removed"):
        assert pair in msgs[0], pair
    new = load_config(preset="tiny")
    new.set("data.sources.0.options.seed", -1)  # written out by schema 2, the default
    assert old == new and fingerprints(old) == fingerprints(new)


def test_migrate_2_drops_the_synthetic_keys_of_another_source():
    raw = {"schema": 2, "data": {"source": "7scenes", "root": "x", "frames": 60, "width": 160, "height": 96},
           "sampling": {"sigma_grid": [1.0]}}
    with pytest.warns(DeprecationWarning, match=r"data.frames \(dropped: only the synthetic source read it\)"):
        new = migrate(raw, "m.toml")
    assert new == {"data": {"sources": [{"format": "7scenes", "root": "x"}]}, "sampling": {"search": {"sigma": [1.0]}}}
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # schema 4: nothing to do
        assert migrate({"schema": SCHEMA, **new}, "m.toml") == new


@pytest.mark.parametrize("key", sorted(CONSTANT_IN_3) + sorted(CONSTANT_IN_4))
def test_a_key_made_constant_is_dropped_at_its_value(key):
    value = {**CONSTANT_IN_3, **CONSTANT_IN_4}[key][0]
    with pytest.warns(DeprecationWarning, match=f"{key} \\(removed; it was {value!r}, now a constant\\)"):
        assert load_config(preset="tiny", overrides=[f"{key}={value!r}".replace("'", '"')]) == load_config(preset="tiny")


def test_schema_2_set_keys_still_work_with_a_warning():
    with pytest.warns(DeprecationWarning, match=r"data.frames -> data.options.frames; data.options.frames -> "
                                                r"data.sources.0.options.frames"):
        cfg = load_config(preset="tiny", overrides=["data.frames=6"])
    assert cfg.data.sources == [{"format": "synthetic", "options": {"frames": 6, "width": 64, "height": 48}}]
    with pytest.warns(DeprecationWarning, match=r"sampling.sigma_grid -> sampling.search.sigma"):
        cfg = load_config(preset="tiny", overrides=["sampling.sigma_grid=[1,3]"])
    assert cfg.sampling.search == {"sigma": [1.0, 3.0], "smoothing": [0.0, 1.0, 2.0],
                                   "grid_fraction": [0.05, 0.15, 0.3, 0.5]}
    with pytest.warns(DeprecationWarning, match=r"rgb2q.adversarial -> train.rgb2q.adversarial"):
        cfg = load_config(preset="tiny", overrides=["rgb2q.adversarial=false"])
    assert cfg["train.rgb2q.adversarial"] is False
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # the new names: no warning, the same values
        new = load_config(preset="tiny", overrides=["sampling.search.sigma=[1,3]", "data.sources.0.options.frames=6"])
    assert new.sampling.search["sigma"] == [1.0, 3.0] and new.data.sources[0]["options"]["frames"] == 6
    with pytest.raises(ConfigError, match="since configuration schema 3 it is 'sampling.search.sigma'"):
        Config().set("sampling.sigma_grid", [1.0])  # the Python API takes the current names only


@pytest.mark.parametrize("schema", [5, "four"])
def test_a_newer_run_folder_is_refused_with_one_line(tmp_path, schema):
    """A run folder of a schema this qguide does not know is refused in one line, and left as it
    was (an older one resumes: tests/pipeline/test_upgrade.py)."""
    from qguide.pipeline import run_pipeline

    old = tmp_path / "new"
    (old / "data").mkdir(parents=True)
    (old / "data" / "stage.json").write_text("{}")
    text = f"schema = {schema!r}\n".replace("'", '"')
    (old / "config.toml").write_text(text)
    with pytest.raises(ConfigError, match=f"a run folder of configuration schema .*{schema}.*, which this "
                                          rf"qguide \(schema {SCHEMA}\) cannot read") as exc:
        run_pipeline(old, load_config(preset="tiny"), stages=["data"], progress=False, log=lambda _m: None)
    assert "\n" not in str(exc.value) and (old / "config.toml").read_text() == text


def test_a_retuned_setting_is_one_declaration_with_another_default():
    """The recipes' epochs / batch / lr / patience, RGB2Q's augmentation and the run's seed and device
    are their base's declarations (meaning, range) with their own defaults, not second declarations."""
    from qguide.core.config import RunSection
    from qguide.core.settings import retune
    from qguide.training.recipes import ReconSettings, RGB2QTraining, RunSettings, TrainSettings

    def meta(cls, name):
        return dict(next(f for f in dataclasses.fields(cls) if f.name == name).metadata)

    pairs = [(ReconSettings, TrainSettings, n) for n in ("epochs", "batch_size", "lr", "patience")]
    pairs += [(RGB2QTraining, TrainSettings, n) for n in ("epochs", "batch_size", "lr", "patience")]
    pairs += [(RGB2QTraining, ReconSettings, n) for n in ("scale_aug", "colour_aug")]
    pairs += [(RunSection, RunSettings, n) for n in ("seed", "device")]
    for cls, base, name in pairs:
        assert meta(cls, name) == meta(base, name), (cls.__name__, name)
    assert (ReconSettings().epochs, RGB2QTraining().epochs, RGB2QTraining().scale_aug) == (20, 30, 1.0)
    with pytest.raises(ConfigError, match="train.recon.epochs must be >= 1"):
        load_config(overrides=["train.recon.epochs=0"])
    with pytest.raises(KeyError, match="TrainSettings declares no setting 'epoch'"):
        retune(TrainSettings, "epoch", 3)



def test_a_schema_3_file_names_its_one_source_in_data_sources(tmp_path):
    """Schema 3's data.source / root / depth_scale / options / max_frames: one item of data.sources,
    named in one warning; the data stage's fingerprint is today's preset's."""
    p = tmp_path / "old.toml"
    p.write_text(TINY_3)
    with pytest.warns(DeprecationWarning) as rec:
        old = load_config(p, preset="tiny")
    msgs = [str(w.message) for w in rec if issubclass(w.category, DeprecationWarning)]
    assert len(msgs) == 1 and msgs[0].startswith(f"{p}: configuration schema 3, upgraded to {SCHEMA}: data.source, "
                                                 "data.root, data.depth_scale, data.options.seed")
    assert old.data.sources == [{"format": "synthetic", "options": {"seed": -1, "frames": 8, "width": 64, "height": 48}}]
    new = load_config(preset="tiny")
    new.set("data.sources.0.options.seed", -1)
    assert fingerprints(old)["data"] == fingerprints(new)["data"]


@pytest.mark.parametrize("data, sources", [
    # a format: depth_scale was read by the reference layout only, the defaults are left out, caps padded
    ({"source": "7scenes", "root": "k", "depth_scale": 256.0, "options": {}, "max_frames": [3]},
     [{"format": "7scenes", "root": "k", "max_frames": [3, 0, 0]}]),
    ({"source": "reference", "root": "r", "depth_scale": 1000.0}, [{"format": "reference", "root": "r",
                                                                     "depth_scale": 1000.0}]),
    ({"source": "tum", "root": "t", "options": {"max_difference": 0.01}},
     [{"format": "tum", "root": "t", "options": {"max_difference": 0.01}}]),
    # beside schema 3's data.sources the single-source keys were unused; one item keeps its frames' prefix
    ({"source": "synthetic", "sources": [{"format": "tum", "root": "a/rpy"}]},
     [{"format": "tum", "root": "a/rpy", "name": "rpy"}]),
])
def test_migrate_3_single_source_keys(data, sources):
    with pytest.warns(DeprecationWarning, match="configuration schema 3, upgraded to 4"):
        assert migrate({"schema": 3, "data": data}, "m.toml")["data"] == {"sources": sources}
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # schema 3's data.sources alone: nothing to do
        two = [{"format": "tum", "root": "a/x"}, {"format": "tum", "root": "b/y"}]
        assert migrate({"schema": 3, "data": {"sources": two}}, "m.toml")["data"] == {"sources": two}


def test_old_single_source_set_keys_make_one_source():
    """--set data.source=... --set data.root=... still work (a warning each) and combine into one source."""
    with pytest.warns(DeprecationWarning) as rec:
        cfg = load_config(preset="7scenes", overrides=["data.source=tum", "data.root=/x/rpy", "data.max_frames=[4,2,2]"])
    assert cfg.data.sources == [{"format": "tum", "root": "/x/rpy", "max_frames": [4, 2, 2]}]
    assert [str(w.message).rsplit(": ", 1)[1] for w in rec] == [
        "data.source -> data.sources.0.format", "data.root -> data.sources.0.root",
        "data.max_frames -> data.sources.0.max_frames"]
    with pytest.warns(DeprecationWarning) as rec:
        cfg = load_config(preset="tiny", overrides=["data.source=reference", "data.root=/d", "data.options={}"])
    assert cfg.data.sources == [{"format": "reference", "root": "/d", "options": {}}]
    assert str(rec[-1].message).endswith("data.options -> data.sources.0.options")
    with pytest.raises(ConfigError, match="since configuration schema 4 it is the key 'root' of an item of "
                                          "'data.sources'"):
        Config().set("data.root", "/x")  # the Python API takes the current names only


def test_gofer_parameters_are_the_stage_constants():
    """gofer.K / M / selection (schema 3) are Gofer et al.'s own values, constants of the gofer stage:
    another value is refused in one line saying where the constant lives."""
    from qguide.pipeline.gofer_stage import GOFER_K, GOFER_M, GOFER_SELECTION

    assert (GOFER_K, GOFER_M, GOFER_SELECTION) == tuple(CONSTANT_IN_4[k][0] for k in ("gofer.K", "gofer.M",
                                                                                    "gofer.selection"))
    with pytest.raises(ConfigError, match=r"gofer.M = 3 is no longer a setting \(schema 4\): Gofer et al.'s ensemble "
                                          r"size \(qguide.pipeline.gofer_stage.GOFER_M"):
        load_config(preset="quick", overrides=["gofer.M=3"])
    assert "gofer.K" not in METHOD_KEYS and "gofer.enabled" in METHOD_KEYS
