"""Stages ``data`` and ``check``: the dataset in the reference layout, every frame read once.

The data stage records where the frames are and how their depth is encoded (``root``,
``depth_scale``); every later stage reads those from its record, so the depth-scale rule lives
here only: frames written by qguide (synthesised, converted, resized) are stored at
:data:`qguide.data.convert.DEFAULT_DEPTH_SCALE`; a reference-layout folder used in place keeps
its own (the source's ``depth_scale``, else its ``layout.json``'s, else 256).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from qguide.core.atomic import write_json_atomic
from qguide.data.datasets import SPLITS, load_reference_split
from qguide.data.frame import valid_mask
from qguide.core.errors import DataError
from qguide.core.naming import check_unique
from qguide.patterns import resolve_budget


def write_synthetic_source(out, source: dict, run_seed: int, workers: int, progress: bool) -> dict:
    """The frames of a synthetic ``data.sources`` item written into ``out`` (resumable: frames
    present are kept); returns the data stage's record. ``qguide synth`` runs this too."""
    from qguide.data.convert import DEFAULT_DEPTH_SCALE
    from qguide.data.synthetic import synthetic_options, write_synthetic_dataset

    o = synthetic_options(source.get("options", {}), "data.sources[0].options")
    counts = write_synthetic_dataset(out, o.frames, o.width, o.height, seed=o.scene_seed(run_seed),
                                     progress=progress, workers=workers)
    return {"root": str(out), "counts": counts, "depth_scale": DEFAULT_DEPTH_SCALE, "source": "synthetic",
            "description": f"synthetic urban scenes, {o.width}x{o.height} (qguide.data.synthetic)"}


def stage_data(ctx) -> dict:
    """Synthesise, convert (resize, cap) or adopt the dataset of ``data.sources``; record its root and
    depth encoding."""
    from qguide.data.convert import DEFAULT_DEPTH_SCALE, convert_dataset
    from qguide.data.sources import open_sources, single_source, sources_description

    d = ctx.cfg.data
    out = ctx.out
    one = single_source(d.sources)
    src = one["format"] if one is not None else "sources"
    if src == "synthetic":
        return write_synthetic_source(out, one, ctx.seed, ctx.cfg.run.workers, ctx.progress)
    if src == "reference" and not d.resize and not one.get("max_frames"):
        root = Path(one["root"])
        dsets = {s: load_reference_split(root, s, depth_scale=one.get("depth_scale"),
                                         scale_name="data.sources[0].depth_scale") for s in SPLITS}
        return {"root": str(root.resolve()), "counts": {s: len(v) for s, v in dsets.items()},
                "depth_scale": float(dsets["train"].depth_scale), "source": src,
                "description": f"reference layout at {root}"}
    from qguide.data.resize import ResizedFrames

    dsets = open_sources(d.sources)
    if d.resize:
        dsets = {s: ResizedFrames(v, tuple(d.resize)) for s, v in dsets.items()}
    counts = convert_dataset(dsets, out, progress=ctx.progress)
    desc = sources_description(d.sources) + (f", resized to {d.resize[0]}x{d.resize[1]}" if d.resize else "")
    return {"root": str(out), "counts": counts, "depth_scale": DEFAULT_DEPTH_SCALE, "source": src,
            "description": desc}


@dataclass(frozen=True)
class CheckJob:
    """One frame to check (picklable for worker processes)."""

    root: str
    split: str
    index: int
    depth_scale: float
    depth_threshold: float
    budget: int


def check_frame(job: CheckJob) -> tuple[str, str | None, tuple[int, int] | None]:
    """``(name, problem or None, shape)`` of one frame: readable, finite depth >= 0, enough valid pixels."""
    from qguide.core.errors import QGuideError

    ds = load_reference_split(job.root, job.split, depth_scale=job.depth_scale)
    f = ds.files[job.index]
    try:
        frame = ds[job.index]
    except QGuideError as exc:
        return f.name, str(exc), None
    n_valid = int(valid_mask(frame.depth, job.depth_threshold).sum())
    if n_valid == 0:
        return f.name, f"{f.depth}: no valid pixel (0 < depth <= {job.depth_threshold:g} m)", frame.shape
    if n_valid < job.budget:
        return f.name, f"{f.depth}: only {n_valid} valid pixels, fewer than the budget B = {job.budget}", frame.shape
    return f.name, None, frame.shape


def stage_check(ctx) -> dict:
    """Read every frame once: unreadable files, size mismatches, NaN/negative depth, frames with no
    (or too few) valid pixels under DT, names that would share an artifact file.
    ``data.on_bad_frame = "fail"`` stops at the first with its file and problem; ``"skip"``
    leaves such frames out of every later stage and lists them in the report. Frames of
    different sizes are an error either way (networks train on batches of one size)."""
    from qguide.core.parallel import map_frames

    run = ctx.run
    root = run.data_root()
    splits = {sp: run.split(sp, checked=False) for sp in SPLITS}
    for sp, ds in splits.items():
        if len(ds) == 0:
            raise DataError(f"{root / sp}: the split holds no frame")
    check_unique([n for ds in splits.values() for n in ds.names], str(root))
    first = splits["train"][0]
    budget = resolve_budget(ctx.cfg.sampling.budget, first.shape)
    jobs = [CheckJob(str(root), sp, i, run.depth_scale(), ctx.dt, budget) for sp in SPLITS
            for i in range(len(splits[sp]))]
    bad: dict[str, str] = {}
    shape0, where0 = first.shape, splits["train"].files[0].rgb
    results = map_frames(check_frame, jobs, workers=ctx.cfg.run.workers, desc="check", progress=ctx.progress)
    for job, (name, problem, shape) in zip(jobs, results):
        if shape is not None and tuple(shape) != tuple(shape0):
            f = splits[job.split].files[job.index]
            raise DataError(f"{f.rgb}: frame is {shape[1]}x{shape[0]} but {where0} is {shape0[1]}x{shape0[0]}; "
                            "every frame of a run must have one size (data.resize = [W, H] resizes them)")
        if problem is not None:
            if ctx.cfg.data.on_bad_frame == "fail":
                raise DataError(problem + " (data.on_bad_frame = 'skip' leaves such frames out)")
            bad[name] = problem
    kept = {}
    for sp, ds in splits.items():
        kept[sp] = [n for n in ds.names if n not in bad]
        if not kept[sp]:
            raise DataError(f"{root / sp}: no usable frame left in the split")
    write_json_atomic(ctx.layout.skipped_file, bad)
    return {"skipped": len(bad), "frames": {sp: len(v) for sp, v in kept.items()}}
