"""The paper end to end as named, resumable stages (paper Steps 1-5 plus baselines and evaluation).

Stages, in order (each one's outputs live in ``RUNDIR/<stage>/`` with a ``stage.json``):

========================  ===============================================================
``data``                  the dataset in the reference layout (synthesised or imported)
``recon_random``          Step 1: train DepthReconRand on uniformly random patterns
``qmaps``                 Step 2: true Q maps on every split (Algorithm 1)
``rgb2q``                 Step 3: train RGB2Q on (RGB, Q) pairs of the training split
``qhat``                  Step 3: predict Q-hat for every split
``patterns_fixed``        grid and SLIC-superpixel patterns for every frame
``sigma``                 choose sigma of Gaussian sampling on the validation split
``patterns_importance``   Step 4: importance (Q-hat) and oracle (Q) patterns, coarse grid
``recon_grid``            DepthReconGrid   (baseline network)
``recon_superpixel``      DepthReconSP     (baseline network)
``recon_importance``      Step 5: DepthReconQ
``recon_oracle``          optional network trained on oracle patterns
``evaluate``              the paper's protocol (Sec. 5): Table 1, per-frame CSV, figures
``report``                the self-contained HTML report
========================  ===============================================================

A stage is skipped when its ``stage.json`` says it finished with the same *fingerprint*: a
hash of the configuration keys it reads and of its upstream stages' fingerprints. Changing one
parameter therefore reruns exactly the stages that depend on it. Within a stage, per-frame
outputs already written under the same fingerprint are kept, so an interrupted stage resumes.
"""

from __future__ import annotations

import functools
import inspect
import math
import platform
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from qguide import __version__
from qguide._io import read_json, write_json_atomic, write_text_atomic
from qguide.config import to_toml
from qguide.data.datasets import SPLITS, FrameDataset, load_reference_split
from qguide.data.frame import valid_mask
from qguide.errors import ConfigError, DataError
from qguide.patterns import grid_pattern, random_pattern, resolve_budget, superpixel_pattern
from qguide.seeding import derive_rng, derive_seed
from qguide.store import FrameStore, PatternStore, StageManifest, fingerprint

LEARNED = ("fusionnet", "unet", "penet")


@dataclass(frozen=True)
class Stage:
    name: str
    deps: tuple[str, ...]
    keys: tuple[str, ...]  # configuration keys (or "section." prefixes) the stage reads
    doc: str


PRED_TRAIN_KEYS = ("predictor.name", "predictor.size", "predictor.epochs", "predictor.batch_size",
                   "predictor.lr", "predictor.patience", "sampling.budget", "sampling.depth_threshold",
                   "sampling.metric", "run.seed")

STAGES: tuple[Stage, ...] = (
    Stage("data", (), ("data.source", "data.root", "data.depth_scale", "data.frames", "data.width", "data.height",
                       "data.resize", "data.max_frames", "run.seed"), "dataset in the reference layout"),
    Stage("check", ("data",), ("data.on_bad_frame", "sampling.depth_threshold", "sampling.budget"),
          "check every frame"),
    Stage("recon_random", ("check",), PRED_TRAIN_KEYS, "Step 1: DepthReconRand"),
    Stage("qmaps", ("recon_random",), ("sampling.J", "sampling.qmap_region"), "Step 2: true Q maps"),
    Stage("rgb2q", ("qmaps",), ("rgb2q.",), "Step 3: train RGB2Q"),
    Stage("qhat", ("rgb2q",), (), "Step 3: predict Q-hat"),
    Stage("patterns_fixed", ("check",), ("sampling.budget", "sampling.compactness"), "grid + superpixel patterns"),
    Stage("sigma", ("qhat", "recon_random"), ("sampling.sigma", "sampling.sigma_grid", "sampling.grid_fraction",
                                              "sampling.border", "sampling.smoothing", "sampling.smoothing_grid"),
          "choose sigma (and blur) on validation"),
    Stage("patterns_importance", ("sigma", "qmaps"), (), "Step 4: Gaussian sampling + coarse grid"),
    Stage("recon_grid", ("patterns_fixed", "recon_random"), ("predictor.init_from_rand", "predictor.finetune_epochs"), "DepthReconGrid"),
    Stage("recon_superpixel", ("patterns_fixed", "recon_random"), ("predictor.init_from_rand", "predictor.finetune_epochs"), "DepthReconSP"),
    Stage("recon_importance", ("patterns_importance", "recon_random"), ("predictor.init_from_rand", "predictor.finetune_epochs"),
          "Step 5: DepthReconQ"),
    Stage("recon_oracle", ("patterns_importance", "recon_random"), ("predictor.init_from_rand",
                                                                    "predictor.finetune_epochs",
                                                                    "predictor.train_oracle"), "oracle network"),
    Stage("gofer", ("recon_random",), ("gofer.", "predictor.init_from_rand", "predictor.finetune_epochs"), "Gofer et al. 2021: ensemble, patterns, final network"),
    Stage("evaluate", ("recon_grid", "recon_superpixel", "recon_importance", "recon_oracle", "patterns_fixed",
                       "gofer"),
          ("evaluation.random_patterns", "evaluation.bootstrap"), "paper's protocol: Table 1"),
    Stage("report", ("evaluate",), ("evaluation.figures", "run.name"), "HTML report"),
)
STAGE_NAMES = tuple(s.name for s in STAGES)
_BY_NAME = {s.name: s for s in STAGES}


def stage_config(cfg: dict, stage: Stage) -> dict:
    return {k: v for k, v in cfg.items() if any(k == p or (p.endswith(".") and k.startswith(p)) for p in stage.keys)}


def fingerprints(cfg: dict) -> dict[str, str]:
    """Fingerprint of every stage: its own keys plus its upstream stages' fingerprints."""
    fps: dict[str, str] = {}
    for st in STAGES:
        fps[st.name] = fingerprint({"stage": st.name, "config": stage_config(cfg, st),
                                    "deps": [fps[d] for d in st.deps]})
    return fps


@dataclass
class Run:
    """A run folder and its configuration."""

    rundir: Path
    cfg: dict
    progress: bool = True
    log: Callable[[str], None] = print
    _data: dict[str, FrameDataset] = field(default_factory=dict)
    _batch: int | None = None

    def __post_init__(self):
        self.rundir = Path(self.rundir)
        self.fps = fingerprints(self.cfg)

    # ---- paths and shared objects -------------------------------------------------------
    def dir(self, stage: str) -> Path:
        return self.rundir / stage

    @property
    def seed(self) -> int:
        return int(self.cfg["run.seed"])

    @property
    def learned(self) -> bool:
        return self.cfg["predictor.name"].lower() in LEARNED

    @property
    def dt(self) -> float:
        return float(self.cfg["sampling.depth_threshold"])

    def data_root(self) -> Path:
        info = read_json(self.dir("data") / "stage.json").get("info", {})
        return Path(info.get("root", self.dir("data")))

    def depth_scale(self) -> float:
        return float(self.cfg["data.depth_scale"]) if self.cfg["data.source"] == "reference" else 256.0

    def split(self, split: str, checked: bool = True) -> FrameDataset:
        """The frames of ``split``, without those the ``check`` stage skipped."""
        key = (split, checked)
        if key not in self._data:
            ds = load_reference_split(self.data_root(), split, depth_scale=self.depth_scale())
            skipped = self.skipped() if checked else {}
            if skipped:
                ds = FrameDataset([f for f in ds.files if f.name not in skipped], ds.depth_scale,
                                  ds.invalid_values, ds.description)
                if len(ds) == 0:
                    raise DataError(f"{self.data_root() / split}: every frame of the split was skipped as bad")
            self._data[key] = ds
        return self._data[key]

    def skipped(self) -> dict[str, str]:
        p = self.dir("check") / "skipped.json"
        return read_json(p) if p.is_file() else {}

    def frame_shape(self) -> tuple[int, int]:
        return self.split("train")[0].shape

    def budget(self) -> int:
        return resolve_budget(self.cfg["sampling.budget"], self.frame_shape())

    def qmaps(self) -> FrameStore:
        return FrameStore(self.dir("qmaps"), "q")

    def qhats(self) -> FrameStore:
        return FrameStore(self.dir("qhat"), "qhat")

    def patterns(self, kind: str) -> PatternStore:
        if kind == "gofer":
            return PatternStore(self.dir("gofer") / "patterns")
        sub = "patterns_fixed" if kind in ("grid", "superpixel") else "patterns_importance"
        return PatternStore(self.dir(sub) / kind)

    @property
    def gofer_enabled(self) -> bool:
        return bool(self.cfg["gofer.enabled"]) and self.learned

    def sampling_params(self, source: str) -> dict:
        """Chosen ``{"sigma", "smoothing"}`` for ``importance`` (Q-hat) or ``oracle`` (true Q)."""
        return read_json(self.dir("sigma") / "sigma.json")[source]

    def inference_batch(self) -> int:
        """Patterns per forward pass of the networks (``predictor.qmap_batch``).

        'auto' is :func:`qguide.qmaps.choose_batch_size` for the run's device and frame size
        (on CUDA probed with an untrained network of the run's architecture: memory does not
        depend on the weights). The rule never depends on timings, so a resumed run makes the
        same choice and the same float roundings.
        """
        v = self.cfg["predictor.qmap_batch"]
        if v != "auto":
            return int(v)
        if self._batch is None:
            from qguide.checkpoint import resolve_device
            from qguide.predictors import create_predictor
            from qguide.qmaps import choose_batch_size, cpu_batch_size

            device = resolve_device(self.cfg["run.device"])
            if device.type == "cuda":  # only the memory probe needs a network
                probe = create_predictor(self.cfg["predictor.name"], size=self.cfg["predictor.size"], device=device)
                self._batch = choose_batch_size(probe, self.frame_shape(), self.budget(), self.cfg["sampling.J"])
            else:
                self._batch = cpu_batch_size(self.frame_shape(), self.cfg["sampling.J"])
            self.log(f"inference batch: {self._batch} patterns per forward pass ({device})")
        return self._batch

    def predictor_for(self, kind: str):
        """The reconstruction network trained on pattern type ``kind`` (or P itself if untrained)."""
        from qguide.predictors import create_predictor

        name = self.cfg["predictor.name"]
        if not self.learned:
            return create_predictor(name)
        stage = {"random": "recon_random", "random_valid": "recon_random", "grid": "recon_grid",
                 "superpixel": "recon_superpixel", "importance": "recon_importance",
                 "oracle": "recon_oracle" if self.cfg["predictor.train_oracle"] else "recon_importance",
                 "gofer": "gofer/final"}[kind]
        return create_predictor(name, checkpoint=self.dir(stage) / "best.safetensors",
                                device=self.cfg["run.device"], batch_size=self.inference_batch())

    # ---- status ---------------------------------------------------------------------------
    def status(self) -> list[tuple[str, str, float]]:
        out = []
        for st in STAGES:
            m = StageManifest(self.dir(st.name)).read()
            if m is None:
                state = "pending"
            elif m.get("fingerprint") != self.fps[st.name]:
                state = "stale (configuration changed)"
            else:
                state = m.get("status", "?")
            out.append((st.name, state, float((m or {}).get("elapsed", 0.0))))
        return out


# ---------------------------------------------------------------------------------------------
# stage implementations


def _stage_data(run: Run) -> dict:
    cfg = run.cfg
    out = run.dir("data")
    src = cfg["data.source"]
    if src == "synthetic":
        from qguide.data.synthetic import write_synthetic_dataset

        counts = write_synthetic_dataset(out, cfg["data.frames"], cfg["data.width"], cfg["data.height"],
                                         seed=run.seed, progress=run.progress, workers=cfg["run.workers"])
        return {"root": str(out), "counts": counts}
    if src == "reference" and not cfg["data.resize"] and not cfg["data.max_frames"]:
        root = Path(cfg["data.root"])
        counts = {s: len(load_reference_split(root, s, depth_scale=float(cfg["data.depth_scale"]))) for s in SPLITS}
        return {"root": str(root.resolve()), "counts": counts}
    from qguide.data.convert import convert_dataset

    if src == "reference":
        dsets = {s: load_reference_split(cfg["data.root"], s, depth_scale=float(cfg["data.depth_scale"]))
                 for s in SPLITS}
    else:
        from qguide.data.formats import open_dataset

        dsets = open_dataset(src, cfg["data.root"])
    caps = cfg["data.max_frames"]
    for i, s in enumerate(SPLITS):
        if s not in dsets:
            raise DataError(f"{cfg['data.root']}: format {src!r} gives no {s!r} split")
        if caps and i < len(caps) and caps[i] and len(dsets[s]) > caps[i]:
            dsets[s] = _evenly(dsets[s], int(caps[i]))
    if cfg["data.resize"]:
        w, h = cfg["data.resize"]
        dsets = {s: ResizedFrames(d, (w, h)) for s, d in dsets.items()}
    counts = convert_dataset(dsets, out, progress=run.progress)
    return {"root": str(out), "counts": counts}


def _check_job(args):
    root, split, i, scale, dt, budget = args
    from qguide.errors import QGuideError

    ds = load_reference_split(root, split, depth_scale=scale)
    f = ds.files[i]
    try:
        frame = ds[i]
    except QGuideError as exc:
        return f.name, str(exc)
    n_valid = int(valid_mask(frame.depth, dt).sum())
    if n_valid == 0:
        return f.name, f"{f.depth}: no valid pixel (0 < depth <= {dt:g} m)"
    if n_valid < budget:
        return f.name, f"{f.depth}: only {n_valid} valid pixels, fewer than the budget B = {budget}"
    return f.name, None


def _stage_check(run: Run) -> dict:
    """Read every frame once: unreadable files, size mismatches, NaN/negative depth, frames with no
    (or too few) valid pixels under DT. ``data.on_bad_frame = "fail"`` stops at the first with its
    file and problem; ``"skip"`` leaves such frames out of every later stage and lists them in the
    report."""
    from qguide.parallel import map_frames

    c = run.cfg
    root = run.data_root()
    first = run.split("train", checked=False)[0]
    budget = resolve_budget(c["sampling.budget"], first.shape)
    jobs = [(str(root), sp, i, run.depth_scale(), run.dt, budget)
            for sp in SPLITS for i in range(len(run.split(sp, checked=False)))]
    shapes = {}
    bad: dict[str, str] = {}
    for name, problem in map_frames(_check_job, jobs, workers=c["run.workers"], desc="check", progress=run.progress):
        if problem is not None:
            if c["data.on_bad_frame"] == "fail":
                raise DataError(problem + " (data.on_bad_frame = 'skip' leaves such frames out)")
            bad[name] = problem
    for sp in SPLITS:
        ds = run.split(sp, checked=False)
        kept = [n for n in ds.names if n not in bad]
        if not kept:
            raise DataError(f"{root / sp}: no usable frame left in the split")
        shapes[sp] = kept
    write_json_atomic(run.dir("check") / "skipped.json", bad)
    run._data.clear()
    return {"skipped": len(bad), "frames": {sp: len(v) for sp, v in shapes.items()}}


def _evenly(ds, n):
    idx = np.linspace(0, len(ds) - 1, n).round().astype(int)
    return [ds[int(i)] for i in idx] if not hasattr(ds, "files") else FrameDataset(
        [ds.files[int(i)] for i in idx], ds.depth_scale, ds.invalid_values, ds.description)


class ResizedFrames(Sequence):
    """A lazy view of frames resized to (W, H): RGB by area averaging, depth by nearest sample."""

    def __init__(self, frames, size):
        self.frames, self.size = frames, tuple(size)

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        from PIL import Image

        from qguide.data.frame import Frame

        f = self.frames[i]
        w, h = self.size
        rgb = np.asarray(Image.fromarray(f.rgb).resize((w, h), Image.BOX))
        H, W = f.shape
        rows = np.minimum((np.arange(h) + 0.5) * H / h, H - 1).astype(int)
        cols = np.minimum((np.arange(w) + 0.5) * W / w, W - 1).astype(int)
        depth = np.ascontiguousarray(f.depth[np.ix_(rows, cols)])
        return Frame(rgb=np.ascontiguousarray(rgb, dtype=np.uint8), depth=depth.astype(np.float32), name=f.name)


def _train_cfg(run: Run, section: str):
    from qguide.training import TrainConfig

    c = run.cfg
    kw = dict(epochs=c[f"{section}.epochs"], batch_size=c[f"{section}.batch_size"], lr=c[f"{section}.lr"],
              patience=c[f"{section}.patience"], seed=run.seed, device=c["run.device"], progress=run.progress)
    names = {f.name for f in __import__("dataclasses").fields(TrainConfig)}
    return TrainConfig(**{k: v for k, v in kw.items() if k in names})


def _finetune_cfg(run: Run):
    """Training settings of a network started from DepthReconRand's weights."""
    cfg = _train_cfg(run, "predictor")
    if run.cfg["predictor.init_from_rand"] and run.cfg["predictor.finetune_epochs"]:
        cfg.epochs = int(run.cfg["predictor.finetune_epochs"])
    return cfg


def _train_recon_stage(run: Run, pattern: str) -> dict:
    if not run.learned:
        return {"trained": False, "note": f"{run.cfg['predictor.name']} needs no training"}
    from qguide.training import train_recon

    c = run.cfg
    out = run.dir(f"recon_{pattern}" if pattern != "random" else "recon_random")
    fixed = None
    if pattern != "random":
        fixed = functools.partial(run.patterns(pattern).find_mask, shape=run.frame_shape())
    kwargs = dict(model_name=c["predictor.name"], model_kwargs={"size": c["predictor.size"]},
                  train_frames=run.split("train"), val_frames=run.split("validation"), pattern=pattern,
                  budget=run.budget(), metric=c["sampling.metric"], depth_threshold=run.dt,
                  cfg=_train_cfg(run, "predictor") if pattern == "random" else _finetune_cfg(run), out_dir=out,
                  fixed_patterns=fixed)
    if pattern != "random" and c["predictor.init_from_rand"]:
        if "init_checkpoint" in inspect.signature(train_recon).parameters:
            kwargs["init_checkpoint"] = run.dir("recon_random") / "best.safetensors"
    t = time.time()
    best = train_recon(**kwargs)
    return {"trained": True, "checkpoint": str(best), "seconds": time.time() - t}


def _index(ds: FrameDataset, key) -> int:
    """A worker reopens the split unfiltered: find a frame by name (or take an index as is)."""
    return ds.names.index(key) if isinstance(key, str) else int(key)


def _qmap_job(args):
    """One frame's Q map in a worker process (non-learned predictors)."""
    (root, split, i, scale, pname, budget, J, metric, dt, region, seed, out_root) = args
    from qguide.predictors import create_predictor
    from qguide.qmaps import compute_qmap

    ds = load_reference_split(root, split, depth_scale=scale)
    f = ds[_index(ds, i)]
    store = FrameStore(out_root, "q")
    if store.has(split, f.name):
        return f.name
    q = compute_qmap(create_predictor(pname), f.rgb, f.depth, budget, J, metric, dt,
                     rng=derive_rng(seed, "qmap", f.name), region=region)
    store.save(split, f.name, q)
    return f.name


def _stage_qmaps(run: Run) -> dict:
    from qguide import distributed as qdist
    from qguide.parallel import map_frames
    from qguide.qmaps import compute_qmap_device

    c = run.cfg
    store = run.qmaps()
    budget = run.budget()
    t = time.time()
    n = 0
    # under torchrun, frame k of the (split, index) list belongs to rank k % W, whether or not it
    # is done already, so ownership never depends on timing; each map is seeded by its frame
    # name only, hence identical on any world size (and a rerun computes what a dead rank left)
    ctx = qdist.get_context()
    frames = qdist.shard([(sp, i, name) for sp in SPLITS for i, name in enumerate(run.split(sp).names)], ctx)
    if not run.learned:
        scale = 256.0 if c["data.source"] != "reference" else float(c["data.depth_scale"])
        jobs = [(str(run.data_root()), sp, name, scale, c["predictor.name"], budget, c["sampling.J"],
                 c["sampling.metric"], run.dt, c["sampling.qmap_region"], run.seed, str(store.root))
                for sp, i, name in frames if not store.has(sp, name)]
        map_frames(_qmap_job, jobs, workers=qdist.workers_per_rank(c["run.workers"], ctx), desc="Q maps",
                   progress=run.progress)
        n = len(jobs)
    else:
        from tqdm.auto import tqdm

        pred = run.predictor_for("random")
        for sp, i, name in tqdm(frames, desc="Q maps", disable=not run.progress, leave=False):
            if store.has(sp, name):
                continue
            f = run.split(sp)[i]
            q = compute_qmap_device(pred, f.rgb, f.depth, budget, c["sampling.J"], c["sampling.metric"], run.dt,
                                    seed=derive_seed(run.seed, "qmap", f.name),
                                    batch_size=pred.batch_size, region=c["sampling.qmap_region"])
            store.save(sp, name, q)
            n += 1
    n = int(qdist.all_reduce_sum(n))
    out = {"computed": n, "seconds": time.time() - t, "budget": budget}
    if run.learned:
        out["batch"] = run.inference_batch()
    return out


def _stage_rgb2q(run: Run) -> dict:
    from qguide.training import train_rgb2q

    c = run.cfg
    qmap = functools.partial(run.qmaps().find, shape=run.frame_shape())
    t = time.time()
    best = train_rgb2q(c["rgb2q.name"], {"size": c["rgb2q.size"]}, run.split("train"), run.split("validation"),
                       qmap, _train_cfg(run, "rgb2q"), run.dir("rgb2q"), power=c["rgb2q.power"],
                       adversarial=c["rgb2q.adversarial"], depth_threshold=run.dt)
    return {"checkpoint": str(best), "seconds": time.time() - t}


def _stage_qhat(run: Run) -> dict:
    from qguide.rgb2q import load_rgb2q
    from qguide.rgb2q.fidelity import qfidelity

    from qguide import distributed as qdist

    model = load_rgb2q(run.dir("rgb2q") / "best.safetensors", device=run.cfg["run.device"])
    store, qstore = run.qhats(), run.qmaps()
    # frames sharded over the ranks (frame k to rank k % W); the fidelity rows are gathered in
    # frame order and rank 0 writes fidelity.json
    ctx = qdist.get_context()
    items = [(k, sp, i, name) for k, (sp, i, name) in
             enumerate((sp, i, name) for sp in SPLITS for i, name in enumerate(run.split(sp).names))]
    mine = []
    for k, sp, i, name in qdist.shard(items, ctx):
        f = run.split(sp)[i]
        if store.has(sp, name):
            qh = store.load(sp, name, f.shape)
        else:
            qh = model.predict_q(f.rgb[None])[0]
            store.save(sp, name, qh.astype(np.float32))
        q = qstore.load(sp, name, f.shape)
        r = qfidelity(qh, q, valid_mask(f.depth, run.dt))
        mine.append((k, sp, {"frame": name, **r}))
    fid = {sp: [] for sp in SPLITS}
    for _, sp, row in sorted((x for part in qdist.all_gather_object(mine) for x in part), key=lambda x: x[0]):
        fid[sp].append(row)
    if ctx.is_main:
        write_json_atomic(run.dir("qhat") / "fidelity.json", fid)
    return {sp: {"pearson": float(np.nanmean([r["pearson"] for r in rows])),
                 "spearman": float(np.nanmean([r["spearman"] for r in rows]))} for sp, rows in fid.items()}


def _fixed_job(args):
    root, split, i, scale, budget, compactness, out_root = args
    ds = load_reference_split(root, split, depth_scale=scale)
    i = _index(ds, i)
    name = ds.names[i]
    g, s = PatternStore(Path(out_root) / "grid"), PatternStore(Path(out_root) / "superpixel")
    if g.has(split, name) and s.has(split, name):
        return name
    f = ds[i]
    if not g.has(split, name):
        g.save_mask(split, name, grid_pattern(f.shape, budget))
    if not s.has(split, name):
        s.save_mask(split, name, superpixel_pattern(f.rgb, budget, compactness=compactness))
    return name


def _stage_patterns_fixed(run: Run) -> dict:
    from qguide.parallel import map_frames

    c = run.cfg
    scale = 256.0 if c["data.source"] != "reference" else float(c["data.depth_scale"])
    jobs = []
    for sp in SPLITS:
        for name in run.split(sp).names:
            jobs.append((str(run.data_root()), sp, name, scale, run.budget(), float(c["sampling.compactness"]),
                         str(run.dir("patterns_fixed"))))
    t = time.time()
    from qguide import distributed as qdist

    ctx = qdist.get_context()  # frame k to rank k % W (a job skips patterns already written)
    map_frames(_fixed_job, qdist.shard(jobs, ctx), workers=qdist.workers_per_rank(c["run.workers"], ctx),
               desc="grid+superpixel", progress=run.progress)
    qdist.barrier()
    return {"frames": len(jobs), "seconds": time.time() - t}


def sigma_candidates(cfg: dict, shape: tuple[int, int], budget: int) -> list[float]:
    """Sigmas tried by ``sigma = "auto"``: fractions of the mean sample spacing ``sqrt(H*W/B)``."""
    if cfg["sampling.sigma_grid"]:
        return [float(s) for s in cfg["sampling.sigma_grid"]]
    spacing = math.sqrt(shape[0] * shape[1] / budget)
    return sorted({round(max(0.5, f * spacing), 2) for f in (0.1, 0.2, 0.3, 0.4, 0.55, 0.7)})


def _stage_sigma(run: Run) -> dict:
    """Choose sigma (and the pre-blur) of Gaussian sampling on the validation split.

    For Q-hat (importance) and true Q (oracle) separately: the mean metric M of DepthReconRand
    over validation frames for every (sigma, blur) pair of the grids; the smallest wins.
    """
    from qguide.metrics import evaluate as evaluate_metric
    from qguide.patterns import importance_pattern
    from qguide.qmaps import sparse_from_mask

    c = run.cfg
    val = run.split("validation")
    budget = run.budget()
    alpha, border = c["sampling.grid_fraction"], c["sampling.border"]
    sig_auto, sm_auto = c["sampling.sigma"] == "auto", c["sampling.smoothing"] == "auto"
    sigmas = sigma_candidates(c, run.frame_shape(), budget) if sig_auto else [float(c["sampling.sigma"])]
    blurs = [float(b) for b in c["sampling.smoothing_grid"]] if sm_auto else [float(c["sampling.smoothing"])]
    res = {"auto": sig_auto or sm_auto, "metric": c["sampling.metric"], "sweep": [],
           "spacing": math.sqrt(np.prod(run.frame_shape()) / budget)}
    if len(sigmas) == 1 and len(blurs) == 1:
        for src in ("importance", "oracle"):
            res[src] = {"sigma": sigmas[0], "smoothing": blurs[0]}
        write_json_atomic(run.dir("sigma") / "sigma.json", res)
        return {"importance": res["importance"], "oracle": res["oracle"]}
    pred = run.predictor_for("random")
    stores = {"importance": run.qhats(), "oracle": run.qmaps()}
    frames = [val[i] for i in range(len(val))]
    maps = {src: [st.load("validation", f.name, f.shape) for f in frames] for src, st in stores.items()}
    for blur in blurs:
        for s in sigmas:
            row = {"sigma": s, "smoothing": blur}
            for src in ("importance", "oracle"):
                errs = []
                for f, q in zip(frames, maps[src]):
                    m = importance_pattern(q, budget, s, smoothing=blur, grid_fraction=alpha, border=border)
                    y_hat = pred.predict(f.rgb[None], sparse_from_mask(f.depth, m, run.dt)[None])[0]
                    errs.append(evaluate_metric(c["sampling.metric"], f.depth, y_hat, run.dt))
                row[src] = float(np.nanmean(errs))
            res["sweep"].append(row)
            run.log(f"  sigma {s:g}, blur {blur:g}: {c['sampling.metric']} importance {row['importance']:.4f}, "
                    f"oracle {row['oracle']:.4f}")
    rnd = []
    for f in frames:
        m = random_pattern(f.shape, budget, derive_rng(run.seed, "sigma-random", f.name))
        y_hat = pred.predict(f.rgb[None], sparse_from_mask(f.depth, m, run.dt)[None])[0]
        rnd.append(evaluate_metric(c["sampling.metric"], f.depth, y_hat, run.dt))
    res["random"] = float(np.nanmean(rnd))
    for src in ("importance", "oracle"):
        best = min(res["sweep"], key=lambda r: r[src])
        res[src] = {"sigma": best["sigma"], "smoothing": best["smoothing"]}
    write_json_atomic(run.dir("sigma") / "sigma.json", res)
    return {"importance": res["importance"], "oracle": res["oracle"]}


def _importance_job(args):
    q_root, qh_root, out_root, split, name, shape, budget, params, alpha, border = args
    from qguide.patterns import importance_pattern

    out = {k: PatternStore(Path(out_root) / k) for k in ("importance", "oracle")}
    src = {"importance": FrameStore(qh_root, "qhat"), "oracle": FrameStore(q_root, "q")}
    for k in ("importance", "oracle"):
        if not out[k].has(split, name):
            q = src[k].load(split, name, shape)
            out[k].save_mask(split, name, importance_pattern(q, budget, params[k]["sigma"], params[k]["smoothing"],
                                                             grid_fraction=alpha, border=border))
    return name


def _stage_patterns_importance(run: Run) -> dict:
    from qguide.parallel import map_frames

    c = run.cfg
    params = {k: run.sampling_params(k) for k in ("importance", "oracle")}
    shape = run.frame_shape()
    jobs = [(str(run.dir("qmaps")), str(run.dir("qhat")), str(run.dir("patterns_importance")), sp, name, shape,
             run.budget(), params, float(c["sampling.grid_fraction"]), int(c["sampling.border"]))
            for sp in SPLITS for name in run.split(sp).names]
    t = time.time()
    from qguide import distributed as qdist

    # frame k to rank k % W (a job skips patterns already written); in-process on each rank
    map_frames(_importance_job, qdist.shard(jobs), workers=1, desc="Gaussian sampling", progress=run.progress)
    qdist.barrier()
    return {"frames": len(jobs), "params": params, "seconds": time.time() - t}


def _stage_recon_oracle(run: Run) -> dict:
    if not run.cfg["predictor.train_oracle"]:
        return {"trained": False, "note": "oracle patterns are fed to DepthReconQ (predictor.train_oracle = false)"}
    return _train_recon_stage(run, "oracle")


def _stage_gofer(run: Run) -> dict:
    """Gofer et al. 2021 as a competitor: train the ensemble, sample every frame in K closed-loop
    phases (each phase sees only the depths sampled so far), train the final network on the
    resulting patterns. Times of each part go into the report."""
    if not run.cfg["gofer.enabled"]:
        return {"enabled": False}
    if not run.learned:
        return {"enabled": False, "note": "Gofer needs a learned predictor for its ensemble"}
    from tqdm.auto import tqdm

    from qguide.gofer import gofer_pattern, load_ensemble, train_gofer_ensemble
    from qguide.training import train_recon

    c = run.cfg
    budget, out = run.budget(), run.dir("gofer")
    tcfg = _train_cfg(run, "predictor")
    if c["gofer.epochs"]:
        tcfg.epochs = int(c["gofer.epochs"])
    t0 = time.time()
    paths = train_gofer_ensemble(c["predictor.name"], {"size": c["predictor.size"]}, run.split("train"),
                                 run.split("validation"), budget, c["gofer.K"], c["gofer.M"], c["sampling.metric"],
                                 run.dt, tcfg, out / "ensemble")
    t1 = time.time()
    ens = load_ensemble(paths, device=c["run.device"], batch_size=run.inference_batch())
    store = run.patterns("gofer")
    for sp in SPLITS:
        ds = run.split(sp)
        for i in tqdm(range(len(ds)), desc=f"Gofer patterns [{sp}]", disable=not run.progress, leave=False):
            name = ds.names[i]
            if store.has(sp, name):
                continue
            f = ds[i]
            mask = gofer_pattern(f.rgb, f.depth, budget, ens, K=c["gofer.K"], depth_threshold=run.dt,
                                 selection=c["gofer.selection"], rng=derive_rng(run.seed, "gofer-pattern", name),
                                 nms_radius=c["gofer.nms_radius"])
            store.save_mask(sp, name, mask)
    t2 = time.time()
    fixed = functools.partial(store.find_mask, shape=run.frame_shape())
    kwargs = {}
    if c["predictor.init_from_rand"]:
        kwargs["init_checkpoint"] = run.dir("recon_random") / "best.safetensors"
    train_recon(c["predictor.name"], {"size": c["predictor.size"]}, run.split("train"), run.split("validation"),
                "gofer", budget, c["sampling.metric"], run.dt, _finetune_cfg(run), out / "final",
                fixed_patterns=fixed, **kwargs)
    t3 = time.time()
    return {"enabled": True, "ensemble_seconds": t1 - t0, "pattern_seconds": t2 - t1, "final_seconds": t3 - t2,
            "members": len(paths)}


def _stage_evaluate(run: Run) -> dict:
    from qguide.evaluate import evaluate_run

    return evaluate_run(run)


def _stage_report(run: Run) -> dict:
    from qguide.report import write_report

    path = write_report(run)
    return {"report": str(path)}


IMPL: dict[str, Callable[[Run], dict]] = {
    "data": _stage_data,
    "check": _stage_check,
    "recon_random": lambda r: _train_recon_stage(r, "random"),
    "qmaps": _stage_qmaps,
    "rgb2q": _stage_rgb2q,
    "qhat": _stage_qhat,
    "patterns_fixed": _stage_patterns_fixed,
    "sigma": _stage_sigma,
    "patterns_importance": _stage_patterns_importance,
    "recon_grid": lambda r: _train_recon_stage(r, "grid"),
    "recon_superpixel": lambda r: _train_recon_stage(r, "superpixel"),
    "recon_importance": lambda r: _train_recon_stage(r, "importance"),
    "recon_oracle": _stage_recon_oracle,
    "gofer": _stage_gofer,
    "evaluate": _stage_evaluate,
    "report": _stage_report,
}


def run_pipeline(rundir: str | Path, cfg: dict, stages: Sequence[str] | None = None, progress: bool = True,
                 log: Callable[[str], None] = print, force: bool = False, distributed: bool = False) -> Run:
    """Run (or resume) the pipeline in ``rundir``; only stages whose fingerprint changed are redone.

    Parameters
    ----------
    rundir : path
        The run folder; ``config.toml`` there records the configuration of the last call.
    cfg : dict
        A validated configuration (:func:`qguide.config.load_config`).
    stages : list of str, optional
        Run only these stages (their upstream stages must be done).
    force : bool
        Redo the selected stages even when they are up to date.
    distributed : bool
        Join the torchrun job (:mod:`qguide.distributed`). A process launched by torchrun with
        ``WORLD_SIZE > 1`` joins it anyway; without torchrun the run is a single process.
        Per-frame stages (``qmaps``, ``qhat``, ``patterns_fixed``, ``patterns_importance``)
        shard the frames over the ranks (frame k to rank k % W, each output written atomically
        by its rank, then a barrier); training stages use DDP on all ranks; ``data``, ``check``,
        ``sigma``, ``evaluate`` and ``report`` run on rank 0 while the others wait. Rank 0
        writes ``config.toml`` and every ``stage.json``.
    """
    from qguide import distributed as qdist
    from qguide.errors import QGuideError

    if distributed or qdist.launched_distributed():
        ctx = qdist.init_distributed(cfg["run.device"])
        if distributed and ctx.world_size == 1:
            log("--distributed: not launched by torchrun (WORLD_SIZE unset or 1); running as one process")
    else:
        ctx = qdist.get_context()
    main = ctx.is_main
    main_only = {"data", "check", "sigma", "evaluate", "report"}  # neither per-frame nor training: rank 0
    log = log if main else (lambda _msg: None)
    run = Run(Path(rundir), cfg, progress=progress and main, log=log)
    if main:
        run.rundir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(run.rundir / "config.toml", to_toml(cfg))
    selected = list(STAGE_NAMES) if not stages else list(stages)
    for s in selected:
        if s not in _BY_NAME:
            raise ConfigError(f"unknown stage {s!r}; stages: {', '.join(STAGE_NAMES)}")
    ctx.barrier()
    for st in STAGES:
        if st.name not in selected:
            continue
        for d in st.deps:
            if d not in selected and not StageManifest(run.dir(d)).is_done(run.fps[d]):
                raise ConfigError(f"stage {st.name} needs stage {d}, which is not done for this configuration")
        man = StageManifest(run.dir(st.name))
        fp = run.fps[st.name]
        if qdist.broadcast_object(man.is_done(fp) and not force):  # rank 0 decides for all
            log(f"[{st.name}] up to date, skipped")
            continue
        if main:
            keep = man.start(fp, stage_config(cfg, st)) and not force
            if not keep:
                _clear_stage(run.dir(st.name), keep={"stage.json"})
                man.start(fp, stage_config(cfg, st))
            else:  # resuming: temporary files of writes that an interruption cut short
                for tmp in run.dir(st.name).rglob(".*.tmp"):
                    tmp.unlink(missing_ok=True)
        ctx.barrier()
        log(f"[{st.name}] {st.doc} ..." + (f" [{ctx.world_size} ranks]" if ctx.world_size > 1 and
                                             st.name not in main_only else ""))
        t = time.time()
        err = None
        try:
            info = IMPL[st.name](run) if (main or st.name not in main_only) else {}
        except Exception as exc:  # fail every rank together instead of leaving them waiting
            err, info = exc, {}
        if qdist.any_rank(err is not None):
            if err is not None:
                raise err
            raise QGuideError(f"stage {st.name} failed on another rank")
        el = time.time() - t
        if main:
            man.finish(fp, stage_config(cfg, st), info, el)
        ctx.barrier()
        log(f"[{st.name}] done in {el:.1f} s")
    # the process group stays up for later calls in this process (a second init on the same
    # MASTER_PORT would race); it is left at exit (qguide.distributed registers that)
    return run


def _clear_stage(folder: Path, keep: set[str]) -> None:
    if not folder.is_dir():
        return
    for p in folder.iterdir():
        if p.name in keep:
            continue
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()


def environment_info() -> dict[str, Any]:
    import numpy
    import scipy
    import skimage

    info = {"qguide": __version__, "python": platform.python_version(), "platform": platform.platform(),
            "numpy": numpy.__version__, "scipy": scipy.__version__, "scikit-image": skimage.__version__}
    try:
        import torch

        info["torch"] = torch.__version__
        info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    except ImportError:  # pragma: no cover
        pass
    return info
