"""CLI subcommands on RGB alone with a trained model: ``sample``, ``complete``, ``simulate``,
``models`` and ``export``.

``register(subparsers)`` adds them to the main parser; each sets ``func`` (and ``handler``) to a
function ``(args) -> int``. User errors are raised as :class:`~qguide.core.errors.QGuideError`
(one line, exit status 2). ``--model`` takes a pretrained name (``qguide models``), a model
folder or a run folder.

Examples::

    qguide models
    qguide sample --model indoor --rgb frame.jpg --budget 0.01 --out p/
    qguide sample --model runs/q1 --rgb frames/ --budget 154 --max-per-row 4 --intrinsics 585,585,320,240 --out p/
    qguide complete --model indoor --rgb frame.jpg --sparse p/frame.csv --out dense.png
    qguide simulate --model runs/q1 --data data/synth --split test
    qguide export --model indoor --out onnx/
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from qguide.cli.argtypes import count, number
from qguide.cli.setting_flags import add_setting_flag
from qguide.core.errors import ConfigError, DataError
from qguide.sensor.files import read_samples_csv

__all__ = ["IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "cmd_complete", "cmd_export", "cmd_models", "cmd_sample",
           "cmd_simulate", "iter_frames", "read_samples_csv", "register"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
VIDEO_HINT = "reading video needs a video plugin for imageio: pip install 'imageio[ffmpeg]' (or 'imageio[pyav]')"


# ------------------------------------------------------------------------- inputs
def _video_frames(path: Path) -> Iterator[tuple[str, np.ndarray]]:
    import importlib.util

    if importlib.util.find_spec("imageio_ffmpeg") is None and importlib.util.find_spec("av") is None:
        raise ConfigError(f"{path}: {VIDEO_HINT}")
    import imageio.v3 as iio

    try:
        for i, frame in enumerate(iio.imiter(path)):
            arr = np.asarray(frame)
            if arr.ndim == 2:
                arr = np.repeat(arr[..., None], 3, axis=2)
            yield f"{path.stem}_{i:06d}", np.ascontiguousarray(arr[..., :3], dtype=np.uint8)
    except ConfigError:
        raise
    except Exception as exc:  # noqa: BLE001 - the plugins raise their own types
        detail = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        raise DataError(f"{path}: cannot read the video ({detail})") from None


def iter_frames(source) -> Iterator[tuple[str, np.ndarray]]:
    """``(name, rgb)`` of an image file, every image of a folder (sorted), or every frame of a video.

    Raises
    ------
    DataError
        Missing source, a folder without images, an unreadable image or video.
    ConfigError
        A video without a video plugin installed (the message says what to install).
    """
    from qguide.data import read_rgb

    src = Path(source)
    if src.is_dir():
        files = sorted(p for p in src.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise DataError(f"{src}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
        for p in files:
            yield p.stem, read_rgb(p)
        return
    if not src.exists():
        raise DataError(f"{src}: RGB file or folder not found")
    if src.suffix.lower() in VIDEO_SUFFIXES:
        yield from _video_frames(src)
        return
    yield src.stem, read_rgb(src)


def _count_frames(source) -> int | None:
    src = Path(source)
    if src.is_dir():
        return sum(1 for p in src.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    return None if src.suffix.lower() in VIDEO_SUFFIXES else 1


def _constraints(args, shape):
    from qguide.cli.pattern_commands import _read_mask

    if (args.column_bands is None) != (args.max_per_band is None):
        raise ConfigError("--column-bands and --max-per-band must be given together")
    out = {}
    for k in ("max_per_row", "column_bands", "max_per_band"):
        if getattr(args, k) is not None:
            out[k] = getattr(args, k)
    if args.min_distance:
        out["min_distance"] = float(args.min_distance)
    if args.roi:
        out["roi"] = _read_mask(args.roi, shape, "--roi mask")
    if args.max_range_mask:
        out["max_range_mask"] = _read_mask(args.max_range_mask, shape, "--max-range-mask mask")
    return out


def _sampler(args):
    from qguide.sensor.sampler import load_sampler

    opts = {"device": args.device, "backend": args.backend}
    if getattr(args, "qhat_scale", None) is not None:
        opts["qhat_scale"] = args.qhat_scale
    if getattr(args, "completion", None) is not None:
        opts["completion"] = args.completion
    return load_sampler(args.model, **opts)


def _check_sample_outputs(source, out: Path, fmt: str) -> None:
    """Frames of a folder whose names differ only in the suffix (a.png, a.jpg) would write one
    OUT/a_mask.png: refused before anything is written."""
    from qguide.cli.argtypes import check_distinct_outputs

    src = Path(source)
    if src.is_dir():
        files = sorted(p for p in src.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        check_distinct_outputs(((p.name, out / f"{p.stem}.{fmt}") for p in files), "--out")


def _note_overrides(args, sampler) -> None:
    """Say which given options another one makes moot (printed, not silently dropped)."""
    from qguide.cli.argtypes import note

    kind = getattr(args, "kind", "importance")
    if getattr(args, "completion", None) == "linear" and kind != "importance":
        note(f"--completion linear: interpolation completes every kind; --kind {kind} picks no network")
    if getattr(args, "qhat_scale", None) is not None and kind != "importance":
        note(f"--qhat-scale {args.qhat_scale:g} applies to importance patterns only; --kind {kind} does not use Q-hat")


def _write_mask_png(path: Path, mask: np.ndarray) -> None:
    from PIL import Image

    from qguide.core.atomic import atomic_path

    with atomic_path(path) as tmp:
        Image.fromarray(np.where(mask, 255, 0).astype(np.uint8), "L").save(tmp, format="PNG")


# ------------------------------------------------------------------------- commands
def cmd_sample(args) -> int:
    """``qguide sample``: per frame a mask PNG and the sensor export (CSV or JSON)."""
    from tqdm.auto import tqdm

    from qguide.patterns.pattern_files import parse_intrinsics, write_pattern

    intr = parse_intrinsics(args.intrinsics) if args.intrinsics else None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    _check_sample_outputs(args.rgb, out, args.format)
    from qguide.patterns.kinds import get_kind

    if get_kind(args.kind).region == "valid":
        raise ConfigError(f"--kind {args.kind}: samples only where the sensor returns, which sample cannot know "
                          f"from RGB; use --kind random with --max-range-mask MASK.png (where it returns)")
    two_pass = get_kind(args.kind).two_pass
    if args.first is not None and not two_pass:
        raise ConfigError(f"--first: is for two-pass kinds (--kind twopass_rule), not --kind {args.kind}")
    if two_pass and args.first is not None and _count_frames(args.rgb) != 1:
        raise ConfigError(f"--first {args.first}: holds one frame's first pass; --rgb {args.rgb} must be one image")
    sampler = _sampler(args)
    _note_overrides(args, sampler)
    frames = iter_frames(args.rgb)
    bar = tqdm(frames, total=_count_frames(args.rgb), desc="sample", unit="frame", disable=args.quiet, leave=False)
    n = 0
    cons_cache: dict = {}
    budget_n = None
    for name, rgb in bar:
        shape = rgb.shape[:2]
        if shape not in cons_cache:
            cons_cache[shape] = _constraints(args, shape)
        if two_pass:
            mask = _two_pass_mask(sampler, args, rgb, cons_cache[shape])
        else:
            mask = sampler.pattern(rgb, args.budget, args.kind, seed=args.seed + n, **cons_cache[shape])
        budget_n = int(mask.sum())
        cons = {k: (v if not isinstance(v, np.ndarray) else "mask") for k, v in cons_cache[shape].items()}
        meta = {"kind": args.kind, "budget": budget_n, "model": str(args.model), "rgb": name,
                "network_for_completion": sampler.network_for(args.kind), "constraints": cons}
        _write_mask_png(out / f"{name}_mask.png", mask)
        write_pattern(out / f"{name}.{args.format}", mask, intr, meta)
        n += 1
    bar.close()
    what = "first-pass pattern" if two_pass and args.first is None else "pattern"
    print(f"wrote {n} {what}{'s' if n != 1 else ''} of {budget_n} samples ({args.kind}, model {sampler.name}) "
          f"to {out}")
    if two_pass and args.first is None:
        print(f"measure them, then rerun with --first SAMPLES.csv for the full pattern of {args.budget} samples")
    return 0


def _two_pass_mask(sampler, args, rgb, constraints) -> np.ndarray:
    """A two-pass kind's mask: its first pass, or with ``--first`` the full pattern from those returns."""
    from qguide.sensor.files import read_sparse

    if constraints:
        raise ConfigError(f"--kind {args.kind}: sensor constraints are not supported for two-pass kinds yet")
    first = sampler.first_pass(rgb, args.budget, args.kind)
    if args.first is None:
        return first
    measured = read_sparse(args.first, rgb.shape[:2], args.depth_scale, require_samples=False)
    stray = (np.nan_to_num(measured) > 0) & ~first
    if stray.any():
        raise DataError(f"--first {args.first}: {int(stray.sum())} sample(s) lie outside the first pass of "
                        f"{int(first.sum())} pixels (qguide sample --kind {args.kind} without --first writes it)")
    return sampler.pattern(rgb, args.budget, args.kind, first=measured)


def cmd_complete(args) -> int:
    """``qguide complete``: dense depth (KITTI uint16 PNG, metres x scale) from RGB + samples."""
    from qguide.data import read_rgb
    from qguide.sensor.files import read_sparse, write_dense

    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise ConfigError(f"--out {out}: must end in .png (uint16 depth, metres x {args.depth_scale:g})")
    for flag in ("rgb", "sparse"):
        if out.resolve() == Path(getattr(args, flag)).resolve():
            raise ConfigError(f"--out {out}: is the --{flag} input; choose another file")
    rgb = read_rgb(args.rgb)
    shape = rgb.shape[:2]
    sparse = read_sparse(args.sparse, shape, args.depth_scale)
    sampler = _sampler(args)
    _note_overrides(args, sampler)
    dense = sampler.complete(rgb, sparse, args.kind)
    write_dense(out, dense, args.depth_scale)
    used = sampler.last_choice[0]
    w = sampler.last_weight[0]
    how = (f"{sampler.network_for(args.kind)} network" if used == "network" else
           "linear interpolation" if used == "linear" else
           f"{w:.1f} x {sampler.network_for(args.kind)} network + {1 - w:.1f} x linear interpolation" if used == "blend"
           else f"{used} predictor")
    if sampler.completion == "auto" and sampler.last_check[0] is not None and sampler.last_check[0].folds:
        c = sampler.last_check[0]
        how += (f"; self-check on {c.folds} folds of the samples: network {c.network:.4f}, interpolation "
                f"{c.linear:.4f}" + (f", the blend {min(c.errors):.4f}" if used == "blend" else ""))
    print(f"wrote dense depth {shape[1]}x{shape[0]} from {int((sparse > 0).sum())} samples ({how}) to {out}")
    return 0


def _verdict(c: dict, kind: str, other: str) -> str:
    """The end of simulate's line comparing ``kind`` with ``other`` (:func:`compare_results`' dict)."""
    n = c["frames"]
    if c["ties"] == 1.0:
        return f"equal on all {n} frames: {kind} gives the same samples as {other} here"
    ties = f", equal on {c['ties']:.0%}" if c["ties"] > 0 else ""
    verdict = f"better than {other}" if c["relative"] < 0 else f"worse than {other}" if c["relative"] > 0 \
        else f"level with {other}"
    return f"lower on {c['wins']:.0%} of {n} frames{ties}: {verdict} on this data"


def cmd_simulate(args) -> int:
    """``qguide simulate``: the closed loop on a dataset in the reference layout."""
    from qguide.data import load_reference_split
    from qguide.patterns.kinds import get_kind
    from qguide.cli.argtypes import check_distinct_outputs, note
    from qguide.sensor.simulate import compare_results, frames_line, simulate

    sampler = _sampler(args)
    frames = load_reference_split(args.data, args.split, depth_scale=args.depth_scale, scale_name="--depth-scale")
    if args.max_frames:
        from qguide.data.resize import evenly

        frames = evenly(frames, min(args.max_frames, len(frames)))
    budget = args.budget
    if budget is None:
        spec = sampler.spec
        if spec.train_budget is None or spec.train_shape is None:
            raise ConfigError(f"model {sampler.name}: records no training budget; give --budget")
        budget = spec.train_budget / (spec.train_shape[0] * spec.train_shape[1])
    cons = _constraints(args, frames[0].shape) if (args.max_per_row or args.column_bands or args.min_distance
                                                   or args.roi or args.max_range_mask) else {}
    against = [k.strip() for k in (args.against or "").split(",") if k.strip()]
    for k in against:
        get_kind(k)  # an unknown kind fails before any simulation
    if args.previous and not get_kind(args.kind).two_pass:
        raise ConfigError(f"--previous is for two-pass kinds (twopass_rule), not --kind {args.kind}")
    if args.pattern_check == "sequence" and args.kind != "importance":
        raise ConfigError(f"--pattern-check is for --kind importance (the pattern Q-hat places), not --kind {args.kind}")
    if args.kind in against:
        note(f"--against {args.kind}: is --kind itself; simulated once")
    _note_overrides(args, sampler)
    if args.out:
        out = Path(args.out)
        check_distinct_outputs([(args.kind, out)] + [(k, out.with_name(f"{out.stem}_{k}{out.suffix or '.csv'}"))
                                                     for k in against if k != args.kind])
    results = {}
    for kind in [args.kind] + [k for k in against if k != args.kind]:
        results[kind] = simulate(sampler, frames, budget, kind, depth_threshold=args.depth_threshold,
                                 progress=not args.quiet, seed=args.seed, check=args.check,
                                 previous=args.previous and get_kind(kind).two_pass,
                                 pattern_check=args.pattern_check if kind == "importance" else "off", **cons)
    res = results[args.kind]
    s = res.summary
    print(f"simulated {frames_line(s)} of {Path(args.data) / args.split}: {args.kind} patterns of {s['budget']} "
          f"samples, model {sampler.name}, DT {s['depth_threshold']:g} m"
          + (", each second pass also with the previous frame's completed depth" if args.previous else "")
          + (", completed by linear interpolation" if sampler.completion == "linear" else ""))
    print(res.describe())
    seq = (f" (the frames as a sequence: the self-check on {s['checked']} of {s['frames']}, Sampler.stream's running "
           "decision between" + ("; the checks after the warm-up in the background, each used from 10 frames later"
                                 if args.check == "background" else "") + ")")
    print(res.describe_completions() + ((" (the self-check of every frame on its own samples)" if args.check == "frame"
                                         else seq) if sampler.completion == "auto" else ""))
    if "pattern_check" in s:
        from qguide.sensor.patterncheck import AGREEMENT_THRESHOLD

        pc = s["pattern_check"]
        print(f"pattern check: {pc['at_model_share']} of {s['frames']} frames at the model's grid share, mean share "
              f"{pc['mean_grid_share']:.2f} (Q-hat's agreement with the held-out interpolation error: "
              f"{pc['agreement']:.3f}; below {AGREEMENT_THRESHOLD:g} the grid share grows)")
    for kind, other in results.items():
        if kind == args.kind:
            continue
        c = compare_results(res, other, "rmse")
        print(f"{kind}: {frames_line(other.summary)}; {other.describe()}")
        print(f"{args.kind} vs {kind}: RMSE {c['relative']:+.1%} ({c['mean_a']:.4f} vs {c['mean_b']:.4f} m), "
              + _verdict(c, args.kind, kind))
    if args.out:
        res.to_csv(args.out)
        out = Path(args.out)
        for kind, other in results.items():
            if kind != args.kind:
                other.to_csv(out.with_name(f"{out.stem}_{kind}{out.suffix or '.csv'}"))
        print(f"per-frame rows: {args.out}")
    return 0


def cmd_models(args) -> int:
    """``qguide models``: one name a line, a blank line, then each name with its description."""
    import sys

    from qguide.sensor.models import available_models, model_info

    from qguide.core.errors import QGuideError

    infos, broken = {}, {}
    for n in available_models():
        try:  # one broken folder of QGUIDE_MODEL_PATH does not hide the others
            infos[n] = model_info(n)
        except QGuideError as exc:
            broken[n] = str(exc)
    if not infos and not broken:
        print("no pretrained models are installed (a run folder works as --model too)", file=sys.stderr)
        return 0
    for n in infos:
        print(n)
    print()
    for n in infos:
        print(f"{n}: {infos[n].get('description', '')}")
    for n, why in broken.items():
        print(f"qguide: warning: model {n!r} is not usable and is not listed ({why})", file=sys.stderr)
    return 0


def cmd_export(args) -> int:
    """``qguide export``: ONNX files of RGB2Q and the completion networks, checked against PyTorch."""
    from qguide.sensor.onnx_export import export_onnx

    shape = None
    if args.shape:
        try:
            w, h = (int(v) for v in args.shape.lower().split("x"))
        except ValueError:
            raise ConfigError(f"--shape must be WxH, e.g. 640x480, got {args.shape!r}") from None
        shape = (h, w)
    files = export_onnx(args.model, args.out, shape=shape)
    from qguide.core.atomic import read_json

    doc = read_json(files["manifest"])
    for key, entry in doc["files"].items():
        print(f"{key}: {Path(args.out) / entry['file']}  inputs ({', '.join(entry['inputs'])})  "
              f"max |onnx - torch| = {entry['max_abs_diff']:.2g}")
    print(f"manifest: {files['manifest']}")
    return 0


# ------------------------------------------------------------------------- parser
def _add_model(p, backend: bool = True) -> None:
    p.add_argument("--model", required=True, metavar="NAME_OR_DIR",
                   help="a pretrained model name (qguide models), a model folder or a run folder")
    add_setting_flag(p, "run.device")
    if backend:
        p.add_argument("--backend", default="torch", choices=["torch", "onnxruntime"], help="inference backend")


def _add_completion(p) -> None:
    p.add_argument("--completion", default="auto", choices=["auto", "network", "linear"],
                   help="auto (default): per frame, the self-check on held-out samples picks the network's weight w "
                        "and completes with w x the model's network + (1 - w) x linear interpolation (w = 1: the "
                        "network, 0: interpolation); network / linear: always that one")


def _add_constraints(p) -> None:
    g = p.add_argument_group("sensor constraints (as in qguide pattern)")
    g.add_argument("--max-per-row", type=count(1), default=None, metavar="K", help="at most K samples per image row")
    g.add_argument("--column-bands", type=count(1), default=None, metavar="N", help="split the columns into N bands")
    g.add_argument("--max-per-band", type=count(1), default=None, metavar="K", help="at most K samples per column band")
    g.add_argument("--min-distance", type=number(0, unit="px"), default=0.0, metavar="D",
                   help="minimum distance between samples in px")
    g.add_argument("--roi", default=None, metavar="MASK.png", help="sample only where this mask is nonzero")
    g.add_argument("--max-range-mask", default=None, metavar="MASK.png",
                   help="sample only where this mask is nonzero (e.g. where depth is predicted within DT)")


def _kinds_help() -> str:
    return "pattern kind: importance (Q-hat), edges (image gradient), random, random_valid, grid, superpixel"


def _register_simulate(subparsers) -> None:
    """``qguide simulate``'s parser."""
    p = subparsers.add_parser(
        "simulate", help="closed loop on a dataset: RGB -> pattern -> sensor (ground truth) -> completion -> error",
        description="For every frame of a split in the reference layout: build the pattern from RGB, let the "
                    "'sensor' return the ground truth at those pixels (nothing beyond DT), complete it, and "
                    "report RMSE / REL / MAD and frames per second.")
    _add_model(p)
    p.add_argument("--data", required=True, metavar="DIR", help="dataset in the reference layout")
    p.add_argument("--split", default="test", choices=["train", "validation", "test"])
    # None: the model's training share of the frame (a sensor model records the B it was trained for)
    add_setting_flag(p, "sampling.budget", default=None, note="default: the model's training share of the frame")
    p.add_argument("--kind", default="importance", help=_kinds_help())
    # None: the DT the model was trained with
    add_setting_flag(p, "sampling.depth_threshold", default=None, note="default: the model's")
    # the declared None: the scale the dataset's layout.json records (else 256)
    add_setting_flag(p, "data.sources.depth_scale",
                     note="default: the dataset's layout.json, else 256; must agree with layout.json")
    p.add_argument("--max-frames", type=count(0), default=0, help="use this many frames, spread over the split (0 = all)")
    p.add_argument("--qhat-scale", type=number(0, 1, lo_open=True), default=None, metavar="S", help="RGB2Q resolution factor in (0, 1]")
    _add_completion(p)
    p.add_argument("--check", default="frame", choices=["frame", "sequence", "background"],
                   help="with --completion auto: frame (default) checks every frame; sequence takes the frames in "
                        "order as a camera's sequence and checks the first 3, then one in 10, as Sampler.stream does; "
                        "background: as Sampler.stream(check='background'), each later check's result used from "
                        "10 frames on")
    p.add_argument("--pattern-check", default="auto", choices=["auto", "off", "sequence"],
                   help="--kind importance, the frames as a sequence: sequence grows the coarse grid's share of the "
                        "next frames when Q-hat does not rank the held-out interpolation errors of the frames so far "
                        "(a room its RGB2Q never saw); auto (default): sequence for --kind importance, off for the "
                        "other kinds; off: the model's share on every frame")
    p.add_argument("--previous", action="store_true",
                   help="two-pass kinds (twopass_rule): the frames as a sequence, each second pass also using the "
                        "depth completed for the frame before (helps at a camera's full frame rate only)")
    add_setting_flag(p, "run.seed")
    p.add_argument("--out", default=None, metavar="ROWS.csv", help="write the per-frame rows here")
    p.add_argument("--against", default=None, metavar="KIND[,KIND]",
                   help="also simulate these kinds on the same frames and compare (e.g. grid: does the model's "
                        "importance pattern beat the grid on this data?); their rows go to ROWS_<kind>.csv")
    _add_constraints(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_simulate, handler=cmd_simulate)


def register(subparsers) -> None:
    """Add ``sample``, ``complete``, ``simulate``, ``models`` and ``export`` to an argparse ``subparsers``."""
    p = subparsers.add_parser(
        "sample", help="sampling patterns from RGB alone with a trained model (mask PNG + sensor export)",
        description="Build a pattern of exactly B samples for every frame (an image, a folder of images, or a "
                    "video) from the RGB image alone, and write OUT/<frame>_mask.png and OUT/<frame>.csv "
                    "(or .json): the pixels row-major and, with --intrinsics, beam angles. Video needs "
                    "pip install 'imageio[ffmpeg]'.")
    _add_model(p)
    p.add_argument("--rgb", required=True, metavar="IMAGE|FOLDER|VIDEO", help="the frames")
    add_setting_flag(p, "sampling.budget", required=True)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--kind", default="importance", help=_kinds_help())
    add_setting_flag(p, "run.seed", note="of random kinds; frame k uses seed + k")
    p.add_argument("--qhat-scale", type=number(0, 1, lo_open=True), default=None, metavar="S",
                   help="RGB2Q resolution factor in (0, 1] (default: the model's)")
    p.add_argument("--format", default="csv", choices=["csv", "json"], help="sensor export format (default csv)")
    p.add_argument("--intrinsics", default=None, metavar="fx,fy,cx,cy", help="pinhole intrinsics: also write angles")
    p.add_argument("--first", default=None, metavar="SAMPLES.csv|SPARSE.png",
                   help="two-pass kinds: the depths measured at the first pass's pixels (which this command writes "
                        "without --first); then the full pattern of --budget samples is written")
    # 256: KITTI's and the reference layout's (a source's depth_scale defaults to its format's)
    add_setting_flag(p, "data.sources.depth_scale", default=256.0, note="of a --first PNG, KITTI's")
    _add_constraints(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sample, handler=cmd_sample)

    p = subparsers.add_parser(
        "complete", help="dense depth from an RGB image and sparse samples with a trained model",
        description="Complete sparse depth (a uint16 PNG, metres x 256, 0 = none; or the sampler's CSV with a "
                    "depth_m column) to dense depth, written as a uint16 PNG (metres x 256).")
    _add_model(p)
    p.add_argument("--rgb", required=True, metavar="IMAGE")
    p.add_argument("--sparse", required=True, metavar="SPARSE.png|SAMPLES.csv")
    p.add_argument("--out", required=True, metavar="DENSE.png")
    p.add_argument("--kind", default="importance", help="the pattern kind of the samples (picks the network)")
    _add_completion(p)
    # 256: KITTI's and the reference layout's (a source's depth_scale defaults to its format's)
    add_setting_flag(p, "data.sources.depth_scale", default=256.0, note="of the PNGs, KITTI's")
    p.set_defaults(func=cmd_complete, handler=cmd_complete)

    _register_simulate(subparsers)

    p = subparsers.add_parser("models", help="list the pretrained models (names, then descriptions)",
                              description="One model name a line, a blank line, then 'name: description' lines.")
    p.set_defaults(func=cmd_models, handler=cmd_models)

    p = subparsers.add_parser("export", help="write ONNX files of RGB2Q and the completion networks",
                              description="Export RGB2Q and every completion network of a model to ONNX "
                                          "(dynamic batch and frame size), each checked against PyTorch with "
                                          "onnxruntime; needs pip install 'qguide[onnx]'.")
    p.add_argument("--model", required=True, metavar="NAME_OR_DIR")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--shape", default=None, metavar="WxH", help="frame size to trace at (default: the training size)")
    p.set_defaults(func=cmd_export, handler=cmd_export)
