"""data.sources: a run learns from several datasets at once, each with its own format, depth scale and split."""

from pathlib import Path

import numpy as np
import pytest

from qguide.cli import main as qguide_main
from qguide.data import load_reference_split
from qguide.data.sources import ConcatFrames, check_sources, open_sources
from qguide.core.errors import ConfigError, DataError

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data"
KITCHEN = SHARED / "7scenes-redkitchen"
TUM = SHARED / "rgbd_dataset_freiburg1_rpy"
needs_data = pytest.mark.skipif(not (KITCHEN.is_dir() and TUM.is_dir()), reason="../shared/data not here")

SOURCES = [
    {"format": "7scenes", "root": str(KITCHEN), "name": "kitchen", "max_frames": [6, 2, 2]},
    {"format": "tum", "root": str(TUM), "name": "tum", "max_frames": [4, 2, 2]},
]


@needs_data
def test_open_sources_concatenates_each_in_its_own_encoding():
    d = open_sources(SOURCES)
    assert [len(d[s]) for s in ("train", "validation", "test")] == [10, 4, 4]
    names = [d["train"][i].name for i in range(10)]
    assert names[0].startswith("kitchen_") and names[-1].startswith("tum_rgbd_dataset_freiburg1_rpy_")
    assert len(set(names)) == 10
    k, t = d["train"][0], d["train"][9]
    # each source in metres by its own format's scale (7-Scenes mm, TUM x 5000): both rooms at 0.3-10 m
    for f in (k, t):
        v = f.depth[f.depth > 0]
        assert f.rgb.shape == (480, 640, 3) and 0.3 < np.median(v) < 5.0
    # the test split of the kitchen is its last frames in time (000700-000798), capped evenly
    assert d["test"][0].name == "kitchen_000700" and d["test"][1].name == "kitchen_000798"


@needs_data
def test_run_data_stage_with_two_rooms(tmp_path):
    cfg = tmp_path / "two.toml"
    rows = ",\n  ".join("{" + ", ".join(f'{k} = {v!r}'.replace("'", '"') for k, v in s.items()) + "}" for s in SOURCES)
    cfg.write_text(f'[run]\nname = "two"\n[data]\nresize = [80, 60]\nsources = [\n  {rows}\n]\n'
                   '[sampling]\ndepth_threshold = 4.0\n')
    out = tmp_path / "run"
    assert qguide_main(["run", str(cfg), "--out", str(out), "--stage", "data", "--quiet"]) == 0
    train = load_reference_split(out / "data", "train")
    assert len(train) == 10 and train[0].shape == (60, 80)
    assert sum(f.name.startswith("tum_") for f in train) == 4
    from qguide.core.config import load_config

    assert load_config(out / "config.toml").data.sources == SOURCES  # the run's own record reads back


def test_check_sources_errors():
    with pytest.raises(ConfigError, match=r"data.sources\[0\].format: unknown format 'kinect'"):
        check_sources([{"format": "kinect", "root": "x"}])
    with pytest.raises(ConfigError, match=r"data.sources\[0\]: unknown key 'depth_scal' \(did you mean 'depth_scale'"):
        check_sources([{"format": "tum", "root": "x", "depth_scal": 5000}])
    with pytest.raises(ConfigError, match=r"data.sources\[1\].name: 'a' names two sources"):
        check_sources([{"format": "tum", "root": "x/a"}, {"format": "7scenes", "root": "y/a"}])
    with pytest.raises(ConfigError, match=r"data.sources\[0\].max_frames must be a list of 3 values"):
        check_sources([{"format": "tum", "root": "x", "max_frames": [1, 2]}])
    with pytest.raises(ConfigError, match=r"data.sources\[0\].depth_scale must be > 0"):
        check_sources([{"format": "tum", "root": "x", "depth_scale": 0}])
    with pytest.raises(DataError, match="not found"):
        open_sources([{"format": "tum", "root": "/nonexistent/tum"}])


def test_config_validates_sources(tmp_path):
    from qguide.core.config import load_config

    bad = tmp_path / "bad.toml"
    bad.write_text('[data]\nsources = [{format = "tum"}]\n')
    with pytest.raises(ConfigError, match=r"data.sources\[0\].root: required"):
        load_config(bad)


def test_concat_frames_indexing():
    from qguide.data.frame import Frame

    def fr(n):
        return Frame(rgb=np.zeros((2, 2, 3), np.uint8), depth=np.ones((2, 2), np.float32), name=n)

    c = ConcatFrames([("a", [fr("0"), fr("1")]), ("b", [fr("0")])])
    assert len(c) == 3 and [c[i].name for i in range(3)] == ["a_0", "a_1", "b_0"] and c[-1].name == "b_0"
    with pytest.raises(IndexError):
        c[3]


@needs_data
def test_one_source_keeps_its_frames_names_a_named_one_is_prefixed():
    """A list of one without a name is the dataset as its format gives it (the frames the single-source
    keys of schema 3 gave, byte for byte); a name prefixes every frame as with several sources."""
    from qguide.data.formats import open_dataset
    from qguide.data.resize import evenly

    one = open_sources([{"format": "7scenes", "root": str(KITCHEN), "max_frames": [6, 2, 2]}])
    native = open_dataset("7scenes", KITCHEN)
    for i, s in enumerate(("train", "validation", "test")):
        want = evenly(native[s], [6, 2, 2][i])
        assert [f.name for f in one[s]] == [f.name for f in want]
        assert np.array_equal(one[s][0].depth, want[0].depth) and np.array_equal(one[s][-1].rgb, want[-1].rgb)
    named = open_sources([{"format": "7scenes", "root": str(KITCHEN), "name": "k", "max_frames": [6, 2, 2]}])
    assert [f.name for f in named["test"]] == ["k_" + f.name for f in one["test"]]
