"""CLI subcommands ``qguide data check`` and ``qguide convert``.

``register(subparsers)`` adds them to the main parser; each sets ``func`` (and ``handler``) to a
function ``(args) -> int``. User errors are raised as :class:`~qguide.errors.QGuideError`.

Examples::

    qguide data check DIR                         # reference layout
    qguide data check /data/7scenes --format 7scenes
    qguide convert --from kitti /data/kitti --to /data/kitti-ref -o raw_root=/data/kitti_raw
    qguide convert --from synthia /data/SYNTHIA --to /data/synthia-ref --split-preset paper
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from qguide.errors import ConfigError

__all__ = ["register", "cmd_data_check", "cmd_convert", "parse_options"]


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


def cmd_data_check(args: argparse.Namespace) -> int:
    """``qguide data check DIR``: print the report; 1 if there are problems, 0 if clean."""
    from qguide.data.check import check_dataset, format_report

    options = parse_options(getattr(args, "option", None))
    if args.depth_scale is not None:
        options["depth_scale"] = args.depth_scale
    report = check_dataset(args.dir, fmt=args.format, max_frames=args.max_frames, **options)
    print(format_report(report))
    return 0 if report.ok else 1


def cmd_convert(args: argparse.Namespace) -> int:
    """``qguide convert --from NAME SRC --to DIR``: write the reference layout (resumable)."""
    from qguide.data.convert import convert_dataset
    from qguide.data.formats import open_dataset

    options = parse_options(getattr(args, "option", None))
    if args.split_preset is not None:
        options["split_preset"] = args.split_preset
    if args.source_depth_scale is not None:
        options["depth_scale"] = args.source_depth_scale
    src, dst = Path(args.src), Path(args.to)
    if dst.resolve() == src.resolve():
        raise ConfigError(f"--to {dst}: must differ from the source folder")
    datasets = open_dataset(args.from_format, src, args.split, **options)
    counts = convert_dataset(datasets, dst, depth_scale=args.depth_scale, progress=not args.quiet)
    total = sum(counts.values())
    print(f"converted {args.from_format} {src} -> {dst}: " + ", ".join(f"{s} {n}" for s, n in counts.items())
          + f" (total {total}); check it with: qguide data check {dst}")
    return 0


def register(subparsers) -> None:
    """Add ``data`` (with ``check``) and ``convert`` to an argparse ``subparsers`` object."""
    data = subparsers.add_parser("data", help="dataset utilities (check)", description="Dataset utilities.")
    data_sub = data.add_subparsers(dest="data_command", metavar="{check}")
    data_sub.required = True
    chk = data_sub.add_parser(
        "check",
        help="check a dataset and list every problem",
        description="Count frames per split, pair RGB with depth and list every problem (each naming "
        "its file): missing partners, unreadable or truncated files, size mismatches, implausible depth "
        "encodings; report valid-pixel fractions and the depth range. Exit status 1 if there are problems.",
    )
    chk.add_argument("dir", metavar="DIR", help="dataset folder (the .mat file for nyuv2)")
    chk.add_argument("--format", default="reference", metavar="NAME", help=f"layout: {_format_help()} (default reference)")
    chk.add_argument("--depth-scale", type=float, default=None, metavar="S",
                     help="stored depth value per metre (default: the format's convention; 256 for reference)")
    chk.add_argument("--max-frames", type=int, default=None, metavar="N",
                     help="read at most N frames per split (evenly spaced); pairing is checked for all")
    chk.add_argument("-o", "--option", action="append", metavar="KEY=VALUE", help="format option (repeatable)")
    chk.set_defaults(func=cmd_data_check, handler=cmd_data_check)

    conv = subparsers.add_parser(
        "convert",
        help="convert a dataset to the reference layout",
        description="Read a dataset in its native layout and write OUT/{train,validation,test}/{RGB,GT}/<name>.png "
        "(GT uint16 = metres x depth scale). Atomic and resumable: complete frames are skipped on a re-run.",
    )
    conv.add_argument("--from", dest="from_format", required=True, metavar="NAME", help=f"source format: {_format_help()}")
    conv.add_argument("src", metavar="SRC", help="source dataset folder (the .mat file for nyuv2)")
    conv.add_argument("--to", required=True, metavar="DIR", help="output folder (reference layout)")
    conv.add_argument("--depth-scale", type=float, default=256.0, metavar="S", help="output GT value per metre (default 256)")
    conv.add_argument("--source-depth-scale", type=float, default=None, metavar="S",
                      help="override the source format's depth value per metre")
    conv.add_argument("--split-preset", default=None, metavar="P", help="source format's split preset (e.g. synthia: paper, time)")
    conv.add_argument("--split", default=None, choices=("train", "validation", "test"), help="convert only this split")
    conv.add_argument("-o", "--option", action="append", metavar="KEY=VALUE",
                      help="format option, e.g. raw_root=/data/kitti_raw, cameras=Omni_F,Omni_B (repeatable)")
    conv.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")
    conv.set_defaults(func=cmd_convert, handler=cmd_convert)


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - convenience for testing by hand
    from qguide.errors import QGuideError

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
