"""The run configuration: one TOML file (plus ``--set key=value`` overrides) for every stage.

The schema below lists every key with its default and type. Unknown keys and values of the
wrong type are errors that name the key. Presets ship as TOML files in ``qguide/presets``.
"""

from __future__ import annotations

import copy
import math
import numbers
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from qguide.errors import ConfigError

# key -> (default, allowed python types, short description)
SCHEMA: dict[str, tuple[Any, tuple, str]] = {
    "run.name": ("run", (str,), "name shown in the report"),
    "run.seed": (0, (int,), "run seed; every random stream derives from it and the frame name"),
    "run.device": ("auto", (str,), "auto | cpu | cuda | cuda:N"),
    "run.workers": (0, (int,), "worker processes for per-frame stages (0 = all cores)"),
    "data.source": ("synthetic", (str,), "synthetic | reference | a format name (7scenes, kitti, ...)"),
    "data.root": ("", (str,), "dataset folder (not used for synthetic)"),
    "data.depth_scale": (256.0, (float, int), "stored depth value per metre (reference layout)"),
    "data.frames": (60, (int,), "synthetic: number of frames (70/15/15 % train/validation/test)"),
    "data.width": (160, (int,), "synthetic: frame width"),
    "data.height": (96, (int,), "synthetic: frame height"),
    "data.resize": ([], (list,), "optional [W, H] to resize every frame to (nearest for depth)"),
    "data.max_frames": ([], (list,), "optional [train, validation, test] caps on frames per split"),
    "data.on_bad_frame": ("fail", (str,), "fail | skip: what a bad frame in the dataset does"),
    "sampling.budget": (0.01, (float, int), "B: a count, or a fraction of the frame (0 < B < 1)"),
    "sampling.depth_threshold": (100.0, (float, int), "DT in metres: samples beyond return nothing"),
    "sampling.metric": ("rmse", (str,), "error measure M (rmse, rel, mad or a registered one)"),
    "sampling.J": (100, (int,), "random patterns per Q map (Algorithm 1)"),
    "sampling.qmap_region": ("valid", (str,), "valid | frame: where Q-map random patterns are drawn"),
    "sampling.sigma": ("auto", (str, float, int), "Gaussian sampling sigma, or 'auto' (validation sweep)"),
    "sampling.sigma_grid": ([], (list,), "sigmas tried by 'auto'; default scales with sqrt(H*W/B)"),
    "sampling.smoothing": ("auto", (str, float, int), "Gaussian pre-blur of Q/Q-hat in px (0 = paper), or 'auto'"),
    "sampling.smoothing_grid": ([0.0, 1.0, 2.0], (list,), "blurs tried by 'auto'"),
    "sampling.grid_fraction": (0.05, (float, int), "alpha: share of B on the coarse grid"),
    "sampling.border": (0, (int,), "pixels of Q-hat border zeroed before sampling"),
    "sampling.compactness": (20.0, (float, int), "SLIC compactness of the superpixel baseline"),
    "predictor.name": ("fusionnet", (str,), "P: linear | nearest | fusionnet | unet | penet"),
    "predictor.size": ("cpu", (str,), "network size preset: tiny | cpu | paper"),
    "predictor.epochs": (20, (int,), "training epochs per reconstruction network"),
    "predictor.batch_size": (8, (int,), "training batch size"),
    "predictor.lr": (1e-3, (float,), "Adam learning rate"),
    "predictor.patience": (8, (int,), "early stop after this many epochs without improvement"),
    "predictor.init_from_rand": (True, (bool,), "start DepthReconGrid/SP/Q from DepthReconRand's weights"),
    "predictor.finetune_epochs": (0, (int,), "epochs of the networks started from DepthReconRand (0 = predictor.epochs)"),
    "predictor.train_oracle": (False, (bool,), "train a separate network on oracle patterns"),
    "predictor.qmap_batch": ("auto", (str, int), "patterns per forward pass (Q maps, evaluation): a count, or "
                             "'auto' = sized to the CPU caches, or the largest that fits the GPU"),
    "rgb2q.name": ("pix2pixhd", (str,), "translator model"),
    "rgb2q.size": ("cpu", (str,), "translator size preset"),
    "rgb2q.adversarial": (True, (bool,), "Pix2PixHD losses (False: plain L1 regression)"),
    "rgb2q.power": (0.25, (float,), "train on Q**power (0.25 in the reference)"),
    "rgb2q.epochs": (30, (int,), "training epochs"),
    "rgb2q.batch_size": (4, (int,), "training batch size"),
    "rgb2q.lr": (2e-4, (float,), "Adam learning rate"),
    "rgb2q.patience": (10, (int,), "early stop patience"),
    "gofer.enabled": (False, (bool,), "add Gofer et al. 2021 (ensemble variance) as a row of Table 1"),
    "gofer.K": (4, (int,), "phases of B/K samples"),
    "gofer.M": (5, (int,), "ensemble members, trained on disjoint subsets of the training split"),
    "gofer.selection": ("proportional", (str,), "greedy | proportional: how variance picks a phase's samples"),
    "gofer.nms_radius": (0, (int,), "greedy only: minimum spacing of a phase's picks in px"),
    "gofer.epochs": (0, (int,), "epochs per ensemble member (0 = predictor.epochs)"),
    "evaluation.random_patterns": (10, (int,), "random patterns per test frame"),
    "evaluation.bootstrap": (2000, (int,), "bootstrap resamples for 95% confidence intervals"),
    "evaluation.figures": (4, (int,), "frames shown in the qualitative figures"),
}


def defaults() -> dict[str, Any]:
    """A fresh flat dict of default values."""
    return {k: copy.deepcopy(v[0]) for k, v in SCHEMA.items()}


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _check_value(key: str, value: Any, where: str) -> Any:
    if key not in SCHEMA:
        raise ConfigError(f"{where}: unknown key {key!r}")
    default, types, _ = SCHEMA[key]
    if float in types and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(value, bool) and bool not in types:
        raise ConfigError(f"{where}: {key} must be {_typename(types)}, got {value!r}")
    if not isinstance(value, types):
        raise ConfigError(f"{where}: {key} must be {_typename(types)}, got {value!r}")
    return value


def _typename(types) -> str:
    return " or ".join({str: "a string", int: "an integer", float: "a number", bool: "true/false",
                        list: "a list"}[t] for t in types)


def parse_value(text: str) -> Any:
    """Parse a ``--set`` value as TOML (numbers, booleans, lists, quoted strings) or a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def load_config(path: str | Path | None = None, overrides: list[str] | None = None,
                preset: str | None = None) -> dict[str, Any]:
    """Load and validate a configuration: defaults < preset or file < ``key=value`` overrides."""
    cfg = defaults()
    sources = []
    if preset is not None:
        sources.append((f"preset {preset}", preset_text(preset)))
    if path is not None:
        p = Path(path)
        if not p.is_file():
            # a bare preset name is accepted where a file is expected
            if str(path) in list_presets():
                sources.append((f"preset {path}", preset_text(str(path))))
            else:
                raise ConfigError(f"{p}: configuration file not found (presets: {', '.join(list_presets())})")
        else:
            try:
                sources.append((str(p), p.read_text(encoding="utf-8")))
            except (OSError, UnicodeDecodeError) as exc:
                raise ConfigError(f"{p}: unreadable configuration ({exc})") from None
    for where, text in sources:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{where}: invalid TOML ({exc})") from None
        for k, v in _flatten(data).items():
            cfg[k] = _check_value(k, v, where)
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        k, v = item.split("=", 1)
        k = k.strip()
        cfg[k] = _check_value(k, parse_value(v.strip()), f"--set {k}")
    validate(cfg)
    return cfg


def validate(cfg: dict[str, Any]) -> None:
    """Range checks across keys (types are checked on load)."""
    from qguide.metrics import get_metric
    from qguide.predictors import available_predictors

    get_metric(cfg["sampling.metric"])
    if cfg["predictor.name"].lower() not in available_predictors():
        raise ConfigError(f"predictor.name: unknown predictor {cfg['predictor.name']!r}; known: "
                          f"{', '.join(available_predictors())}")
    b = cfg["sampling.budget"]
    if not (b > 0) or (isinstance(b, float) and b >= 1 and not float(b).is_integer()):
        raise ConfigError(f"sampling.budget: must be a count >= 1 or a fraction in (0, 1), got {b!r}")
    dt = cfg["sampling.depth_threshold"]
    if not math.isfinite(dt) or dt <= 0:
        raise ConfigError(f"sampling.depth_threshold: must be > 0, got {dt!r}")
    s = cfg["sampling.sigma"]
    if isinstance(s, str):
        if s != "auto":
            raise ConfigError(f"sampling.sigma: must be a number > 0 or 'auto', got {s!r}")
    elif not (isinstance(s, numbers.Real) and math.isfinite(s) and s > 0):
        raise ConfigError(f"sampling.sigma: must be a number > 0 or 'auto', got {s!r}")
    sm = cfg["sampling.smoothing"]
    if isinstance(sm, str):
        if sm != "auto":
            raise ConfigError(f"sampling.smoothing: must be a number >= 0 or 'auto', got {sm!r}")
    elif not (math.isfinite(sm) and sm >= 0):
        raise ConfigError(f"sampling.smoothing: must be a number >= 0 or 'auto', got {sm!r}")
    for sg in cfg["sampling.smoothing_grid"]:
        if isinstance(sg, bool) or not isinstance(sg, numbers.Real) or not math.isfinite(sg) or sg < 0:
            raise ConfigError(f"sampling.smoothing_grid: every blur must be a number >= 0, got {sg!r}")
    for sg in cfg["sampling.sigma_grid"]:
        if isinstance(sg, bool) or not isinstance(sg, numbers.Real) or not math.isfinite(sg) or sg <= 0:
            raise ConfigError(f"sampling.sigma_grid: every sigma must be a number > 0, got {sg!r}")
    a = cfg["sampling.grid_fraction"]
    if not 0 <= a < 1:
        raise ConfigError(f"sampling.grid_fraction: must be in [0, 1), got {a!r}")
    if cfg["gofer.selection"] not in ("greedy", "proportional"):
        raise ConfigError(f"gofer.selection: must be 'greedy' or 'proportional', got {cfg['gofer.selection']!r}")
    if cfg["gofer.K"] < 1 or cfg["gofer.M"] < 2 or cfg["gofer.nms_radius"] < 0 or cfg["gofer.epochs"] < 0:
        raise ConfigError("gofer: K >= 1, M >= 2, nms_radius >= 0 and epochs >= 0 are required")
    if cfg["data.on_bad_frame"] not in ("fail", "skip"):
        raise ConfigError(f"data.on_bad_frame: must be 'fail' or 'skip', got {cfg['data.on_bad_frame']!r}")
    if cfg["sampling.qmap_region"] not in ("valid", "frame"):
        raise ConfigError(f"sampling.qmap_region: must be 'valid' or 'frame', got {cfg['sampling.qmap_region']!r}")
    qb = cfg["predictor.qmap_batch"]
    if isinstance(qb, str) and qb != "auto":
        raise ConfigError(f"predictor.qmap_batch: must be a count >= 1 or 'auto', got {qb!r}")
    if not isinstance(qb, str) and qb < 1:
        raise ConfigError(f"predictor.qmap_batch: must be a count >= 1 or 'auto', got {qb!r}")
    for key in ("sampling.J", "predictor.batch_size", "rgb2q.batch_size", "evaluation.random_patterns",
                "data.frames"):
        if cfg[key] < 1:
            raise ConfigError(f"{key}: must be >= 1, got {cfg[key]!r}")
    for key in ("predictor.epochs", "predictor.finetune_epochs", "rgb2q.epochs", "sampling.border", "evaluation.bootstrap", "run.workers"):
        if cfg[key] < 0:
            raise ConfigError(f"{key}: must be >= 0, got {cfg[key]!r}")
    if cfg["data.source"] == "synthetic":
        if cfg["data.width"] < 16 or cfg["data.height"] < 16:
            raise ConfigError("data.width/data.height: synthetic frames must be at least 16x16")
        if cfg["data.frames"] < 3:
            raise ConfigError("data.frames: at least 3 synthetic frames (one per split)")
    elif not cfg["data.root"]:
        raise ConfigError(f"data.root: required for data.source = {cfg['data.source']!r}")
    if cfg["data.resize"] and (len(cfg["data.resize"]) != 2 or not all(isinstance(v, int) and v >= 16 for v in cfg["data.resize"])):
        raise ConfigError(f"data.resize: must be [W, H] integers >= 16, got {cfg['data.resize']!r}")


def list_presets() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("qguide.presets").iterdir() if p.name.endswith(".toml"))


def preset_text(name: str) -> str:
    f = resources.files("qguide.presets") / f"{name}.toml"
    if not f.is_file():
        raise ConfigError(f"unknown preset {name!r}; known: {', '.join(list_presets())}")
    return f.read_text(encoding="utf-8")


def to_toml(cfg: dict[str, Any]) -> str:
    """Render a flat configuration as TOML (sections by key prefix)."""
    sections: dict[str, list[str]] = {}
    for k in SCHEMA:
        sec, name = k.split(".", 1)
        sections.setdefault(sec, []).append(f"{name} = {_toml_value(cfg[k])}")
    return "\n".join(f"[{s}]\n" + "\n".join(lines) + "\n" for s, lines in sections.items())


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)
