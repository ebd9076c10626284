"""CLI subcommands ``qguide data check``, ``qguide data fetch`` and ``qguide convert``.

``register(subparsers)`` adds them to the main parser; each sets ``func`` (and ``handler``) to a
function ``(args) -> int``. User errors are raised as :class:`~qguide.core.errors.QGuideError`.

Examples::

    qguide data check DIR                         # reference layout
    qguide data check /data/7scenes --format 7scenes
    qguide data fetch --list
    qguide data fetch tum-fr1-desk --to data/tum-fr1-desk
    qguide convert --from kitti /data/kitti --to /data/kitti-ref -o raw_root=/data/kitti_raw
    qguide convert --from synthia /data/SYNTHIA --to /data/synthia-ref --split-preset paper
    qguide convert --from folder my_frames --to data/mine --rgb 'rgb/*.png' --depth 'depth/*.png' \
                   --source-depth-scale 1000 --invalid 0,65535 --splits 0.7,0.15,0.15 --resize 320x240
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from qguide.cli.argtypes import count, number
from qguide.cli.setting_flags import add_setting_flag
from qguide.core.errors import ConfigError, DataError

__all__ = ["register", "cmd_data_check", "cmd_data_fetch", "cmd_convert", "parse_options", "source_options"]


def parse_options(items: list[str] | None) -> dict[str, str]:
    """``["key=value", ...]`` -> dict (values stay strings; loaders parse lists ``a,b``)."""
    out: dict[str, str] = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--option {item!r}: expected KEY=VALUE")
        k, v = item.split("=", 1)
        k = k.strip().replace("-", "_")
        if not k:
            raise ConfigError(f"--option {item!r}: empty key")
        out[k] = v.strip()
    return out


def _format_help() -> str:
    from qguide.data.formats import FORMATS

    return "; ".join(FORMATS)


def _size(text: str) -> tuple[int, int]:
    """A ``--resize`` size: WxH, positive."""
    from qguide.data.resize import parse_size

    return parse_size(text)


_size.range = "WxH, each side in [1, 16384], at most 2**26 pixels"  # type: ignore[attr-defined]


#: source-layout flags -> format option they set
_SOURCE_FLAGS = (
    ("rgb", "--rgb", "rgb"),
    ("depth", "--depth", "depth"),
    ("invalid", "--invalid", "invalid_values"),
    ("splits", "--splits", "fractions"),
    ("range_by", "--range-by", "range_by"),
)


def source_options(args: argparse.Namespace, fmt: str, options: dict) -> dict:
    """Add the source-layout flags (``--rgb``, ``--depth``, ``--invalid``, ``--splits``, the
    ``--*-range`` flags, ``--range-by``) to ``options``, each checked against format ``fmt``."""
    from qguide.data.formats import get_format

    accepted = get_format(fmt).option_names()
    given: dict[str, tuple[str, object]] = {}
    for attr, flag, key in _SOURCE_FLAGS:
        v = getattr(args, attr, None)
        if v is not None:
            given[key] = (flag, v)
    ranges = {s: getattr(args, f"{s}_range", None) for s in ("train", "validation", "test")}
    ranges = {s: v for s, v in ranges.items() if v is not None}
    if ranges:
        from qguide.data.formats.folder import parse_range

        given["ranges"] = ("--" + "-range/--".join(ranges) + "-range",
                           {s: parse_range(v, f"--{s}-range") for s, v in ranges.items()})
    for key, (flag, v) in given.items():
        if key not in accepted:
            raise ConfigError(f"{flag}: format {fmt} has no option {key!r} (it takes: {', '.join(accepted)})")
        if key in options:
            raise ConfigError(f"{flag}: also given as -o {key}=...; give it once")
        options[key] = v
    return options


def _add_source_flags(p: argparse.ArgumentParser, convert: bool) -> None:
    g = p.add_argument_group("source layout (folder format; --invalid, --splits and ranges where the format has them)")
    g.add_argument("--rgb", default=None, metavar="GLOB",
                   help="RGB files, a glob relative to the source folder, e.g. 'rgb/*.png' (folder; default rgb/*)")
    g.add_argument("--depth", default=None, metavar="GLOB",
                   help="depth files, e.g. 'depth/*.png'; paired with RGB by the text the wildcards match "
                   "(folder; default depth/*)")
    g.add_argument("--invalid", default=None, metavar="CODES",
                   help="stored depth codes meaning no return, e.g. 0,65535 (default: the format's; folder: 0)")
    if convert:
        g.add_argument("--splits", default=None, metavar="F,F,F",
                       help="train,validation,test fractions of the frames in name order, e.g. 0.7,0.15,0.15")
        for s in ("train", "validation", "test"):
            g.add_argument(f"--{s}-range", default=None, metavar="A-B",
                           help=f"inclusive range of the {s} frames: indices in name order, 0-based (folder; names "
                           "with --range-by name; 7scenes: frame numbers); A:B when names hold '-'")
        g.add_argument("--range-by", default=None, choices=("index", "name"),
                       help="folder: range bounds are frame indices (default) or names")


def cmd_data_check(args: argparse.Namespace) -> int:
    """``qguide data check DIR``: print the report; 1 if there are problems, 0 if clean."""
    from qguide.data.check import check_dataset, format_report

    if not Path(args.dir).is_dir():
        raise DataError(f"{args.dir}: dataset folder not found")
    options = parse_options(getattr(args, "option", None))
    if args.depth_scale is not None:
        options["depth_scale"] = args.depth_scale
    if args.format != "reference":
        source_options(args, args.format, options)
    elif args.rgb or args.depth:
        raise ConfigError("--rgb/--depth: for --format folder (the reference layout has fixed folders)")
    elif args.invalid is not None:
        try:
            options["invalid_values"] = tuple(int(v) for v in args.invalid.split(",") if v.strip())
        except ValueError:
            raise ConfigError(f"--invalid {args.invalid!r}: expected integer codes such as 0,65535") from None
    report = check_dataset(args.dir, fmt=args.format, max_frames=args.max_frames,
                           depth_threshold=args.depth_threshold, **options)
    print(format_report(report))
    return 0 if report.ok else 1


def _old_convert_folder(dst: Path, depth_scale: float, resize) -> bool:
    """Whether ``dst`` (no stage.json) is what an older ``qguide convert`` wrote with this output
    encoding: its layout.json is convert's, at this depth scale and size, beside frame PNGs of the
    splits (and intrinsics.json) only. Its complete frames are kept (convert's resume rule)."""
    from qguide.core.atomic import read_json
    from qguide.data.datasets import SPLITS

    rec = read_json(dst / "layout.json") if (dst / "layout.json").is_file() else {}
    files = [p.relative_to(dst).parts for p in dst.rglob("*") if p.is_file() and p.name != ".lock"]
    frames = all(len(f) == 3 and f[0] in SPLITS and f[1] in ("RGB", "GT") and f[2].endswith(".png")
                 for f in files if f[0] not in ("layout.json", "intrinsics.json"))
    return (rec.get("written_by") == "convert" and float(rec.get("depth_scale", 0)) == float(depth_scale)
            and rec.get("size") == (list(resize) if resize else None) and frames)


def cmd_convert(args: argparse.Namespace) -> int:
    """``qguide convert --from NAME SRC --to DIR``: write the reference layout, run by the engine
    in ``--to`` as a stage whose fingerprint is the flags (resumable; a rerun with the same flags is
    up to date, other flags are refused; :func:`qguide.pipeline.engine.execute_in_folder`)."""
    from qguide.core.config import defaults
    from qguide.data.convert import convert_dataset
    from qguide.data.formats import open_dataset
    from qguide.pipeline.engine import Stage, execute_in_folder

    options = parse_options(getattr(args, "option", None))
    if args.split_preset is not None:
        options["split_preset"] = args.split_preset
    if args.source_depth_scale is not None:
        options["depth_scale"] = args.source_depth_scale
    source_options(args, args.from_format, options)
    src, dst = Path(args.src), Path(args.to)
    if dst.resolve() == src.resolve():
        raise ConfigError(f"--to {dst}: must differ from the source folder")
    datasets = open_dataset(args.from_format, src, args.split, **options)

    def body(ctx) -> dict:
        return {"counts": convert_dataset(datasets, dst, depth_scale=args.depth_scale, progress=ctx.progress,
                                          resize=args.resize)}

    salt = (("from", args.from_format), ("src", str(src.resolve())), ("split", args.split),
            ("options", tuple(sorted((k, repr(v)) for k, v in options.items()))),
            ("depth_scale", float(args.depth_scale)), ("resize", tuple(args.resize or ())))
    stage = Stage("convert", (), (), body, "dataset in the reference layout", salt=salt, per_frame=True)
    ran = execute_in_folder(dst, stage, defaults(), progress=not args.quiet, log=lambda _msg: None,
                            adopt=lambda d: _old_convert_folder(d, args.depth_scale, args.resize))
    from qguide.core.atomic import read_json

    counts = read_json(dst / "stage.json")["info"]["counts"]
    counts = {s: counts[s] for s in ("train", "validation", "test") if s in counts}  # stage.json sorts its keys
    total = sum(counts.values())
    size = f" at {args.resize[0]}x{args.resize[1]}" if args.resize else ""
    print(f"{dst}: up to date (total {total} frames)" if not ran else
          f"converted {args.from_format} {src} -> {dst}{size}: " + ", ".join(f"{s} {n}" for s, n in counts.items())
          + f" (total {total}); check it with: qguide data check {dst}")
    return 0


def cmd_data_fetch(args: argparse.Namespace) -> int:
    """``qguide data fetch NAME --to DIR`` (or ``--list``): download, verify, unpack."""
    from qguide.data.fetch import fetch, format_list

    if args.list:
        if args.name:
            raise ConfigError("--list: takes no dataset name")
        print(format_list())
        return 0
    if not args.name:
        raise ConfigError("data fetch: give a dataset name (qguide data fetch --list names them) and --to DIR")
    if not args.to:
        raise ConfigError(f"data fetch {args.name}: --to DIR is required (the folder to create)")
    if args.url and args.mirror:
        raise ConfigError("--url and --mirror: give one")
    sha: dict[str, str] | str | None = None
    for item in args.sha256 or []:
        if "=" in item:
            k, v = item.split("=", 1)
            if not isinstance(sha, dict):
                if sha is not None:
                    raise ConfigError("--sha256: give HEX once, or FILE=HEX per file")
                sha = {}
            sha[k.strip()] = v.strip()
        else:
            if sha is not None:
                raise ConfigError("--sha256: give HEX once, or FILE=HEX per file")
            sha = item.strip()
    fetch(args.name, args.to, url=args.url, mirror=args.mirror, sha256=sha, progress=not args.quiet,
          timeout=args.timeout, retries=args.retries)
    return 0


def register(subparsers) -> None:
    """Add ``data`` (with ``check``) and ``convert`` to an argparse ``subparsers`` object."""
    data = subparsers.add_parser("data", help="dataset utilities (check, fetch)", description="Dataset utilities.")
    data_sub = data.add_subparsers(dest="data_command", metavar="{check,fetch}")
    data_sub.required = True
    chk = data_sub.add_parser(
        "check",
        help="check a dataset and list every problem",
        description="Count frames per split, pair RGB with depth and list every problem (each naming "
        "its file): missing partners, unreadable or truncated files, size mismatches, implausible depth "
        "encodings, frames of different sizes in a split; report valid-pixel fractions and the depth distribution "
        "in metres (percentiles, share beyond DT, maximum), with warnings where it is implausible for the declared "
        "encoding. Exit status 1 if there are problems (warnings alone do not fail).",
    )
    chk.add_argument("dir", metavar="DIR", help="dataset folder (the .mat file for nyuv2)")
    chk.add_argument("--format", default="reference", metavar="NAME", help=f"layout: {_format_help()} (default reference)")
    # the declared None: the format's own convention (256 for the reference layout)
    add_setting_flag(chk, "data.sources.depth_scale",
                     note="default: the format's convention; 256 for reference")
    add_setting_flag(chk, "sampling.depth_threshold", note="the report gives the share of valid depth beyond it")
    chk.add_argument("--max-frames", type=count(1), default=None, metavar="N",
                     help="read at most N frames per split (evenly spaced); pairing is checked for all")
    chk.add_argument("-o", "--option", action="append", metavar="KEY=VALUE", help="format option (repeatable)")
    _add_source_flags(chk, convert=False)
    chk.set_defaults(func=cmd_data_check, handler=cmd_data_check)

    from qguide.data.fetch import ENV_BASE_URL

    fet = data_sub.add_parser(
        "fetch",
        help="download a public dataset (qguide data fetch --list)",
        description="Download a public RGB-D dataset from its official URL (resumable: rerun after an "
        "interruption), verify its SHA-256 where one is known (else print it), and unpack it safely and "
        "atomically into a new folder DIR, in the native layout its loader reads; the licence is printed "
        "before and after. Then: qguide data check DIR --format F, qguide convert --from F DIR --to OUT "
        "(the commands are printed).",
    )
    fet.add_argument("name", nargs="?", metavar="NAME", help="dataset name (see --list)")
    fet.add_argument("--list", action="store_true", help="print the fetchable names, then a description of each")
    fet.add_argument("--to", default=None, metavar="DIR", help="the folder to create (must not exist or be empty)")
    fet.add_argument("--mirror", default=None, metavar="BASE",
                     help=f"download every file from BASE/<file name> instead (default: ${ENV_BASE_URL} if set)")
    fet.add_argument("--url", default=None, metavar="URL", help="download this URL instead (single-file datasets)")
    fet.add_argument("--sha256", action="append", metavar="[FILE=]HEX",
                     help="expected SHA-256 (replaces the registry's; FILE=HEX per file, repeatable)")
    fet.add_argument("--timeout", type=number(0, lo_open=True, unit="s"), default=60.0, metavar="S", help="network timeout in seconds (default 60)")
    fet.add_argument("--retries", type=count(0), default=3, metavar="N",
                     help="resume an interrupted download up to N more times (default 3)")
    fet.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    fet.set_defaults(func=cmd_data_fetch, handler=cmd_data_fetch)

    conv = subparsers.add_parser(
        "convert",
        help="convert a dataset to the reference layout",
        description="Read a dataset in its native layout and write OUT/{train,validation,test}/{RGB,GT}/<name>.png "
        "(GT uint16 = metres x depth scale), and OUT/stage.json (the flags, output hashes): a stage run by the "
        "pipeline's engine, so a re-run with the same flags resumes (complete frames kept, damaged ones rewritten) "
        "or is up to date, and other flags are refused.",
    )
    conv.add_argument("--from", dest="from_format", required=True, metavar="NAME", help=f"source format: {_format_help()}")
    conv.add_argument("src", metavar="SRC", help="source dataset folder (the .mat file or its folder for nyuv2)")
    conv.add_argument("--to", required=True, metavar="DIR", help="output folder (reference layout)")
    # 256: the reference layout's (a source's depth_scale defaults to its format's, this is the output's)
    add_setting_flag(conv, "data.sources.depth_scale", default=256.0, note="of the output GT")
    # the declared None: the source format's own convention
    add_setting_flag(conv, "data.sources.depth_scale", "--source-depth-scale",
                     note="of the source, instead of its format's convention")
    conv.add_argument("--split-preset", default=None, metavar="P", help="source format's split preset (e.g. synthia: paper, time)")
    conv.add_argument("--split", default=None, choices=("train", "validation", "test"), help="convert only this split")
    conv.add_argument("-o", "--option", action="append", metavar="KEY=VALUE",
                      help="format option, e.g. raw_root=/data/kitti_raw, cameras=Omni_F,Omni_B (repeatable)")
    conv.add_argument("--resize", type=_size, default=None, metavar="WxH",
                      help="resize every frame (RGB by area averaging, depth by nearest sample), e.g. 320x240")
    conv.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")
    _add_source_flags(conv, convert=True)
    conv.set_defaults(func=cmd_convert, handler=cmd_convert)


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - convenience for testing by hand
    from qguide.core.errors import QGuideError

    parser = argparse.ArgumentParser(prog="qguide")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except QGuideError as exc:
        print(f"qguide: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
