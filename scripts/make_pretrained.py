"""Package a finished run folder as a pretrained qguide model (a folder of at most 5 MB files).

    python scripts/make_pretrained.py RUNDIR NAME [--card-from ABOUT.md] [--description TEXT]
                                      [--qhat-scale S] [--retrain "COMMAND"] [--out DIR] [--force]
                                      [--validity WHERE.md]
    python scripts/make_pretrained.py --update-card MODEL_DIR --validity WHERE.md

Copies RGB2Q, every completion network the run trained (``recon_<kind>``), the two-pass
translator ``rgbd2q`` with its sigma stage's choice (``sigma_rgbd2q.json``; what kind ``twopass``
needs), ``sigma/sigma.json``, the configuration and Table 1 out of RUNDIR into ``src/qguide/sensor/models/NAME/`` (or ``--out``),
checks that no file exceeds 5 MB, and writes ``model.json`` and the model card ``card.md``
(training data, configuration, Table 1, the command that retrains it, licences: MIT for the
weights; the dataset's terms for the data, e.g. "trained on 7-Scenes (Microsoft Research
licence terms apply to the data)").

``--qhat-scale S`` (< 1) makes RGB2Q run at S times the training resolution by default. It is
accepted only when the importance row's mean error on the run's test split with that Q-hat
stays inside Table 1's 95% interval (``qguide.sensor.simulate.compare_qhat_scales``; the comparison
goes into the card); ``--force`` records it anyway.

``--onnx`` also writes ONNX files of the networks into ``NAME/onnx/`` (``qguide export``), which
``Sampler(..., backend="onnxruntime")`` then uses instead of exporting in memory.

``--card-from`` names a Markdown file whose text goes into the card under "About" (what the data
is, intended use). ``--validity`` names one for the section "Where it was shown to work, and where
it was not" (measurements beyond the run's test split, e.g. ``scripts/transfer_study.py``);
``--update-card MODEL_DIR`` writes only that section into an existing model folder's card. Exit status 2 with one line on any user error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from qguide.core.errors import ConfigError, QGuideError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rundir", nargs="?", help="a finished (evaluated) run folder")
    ap.add_argument("name", nargs="?", help="model name (letters, digits, - and _)")
    ap.add_argument("--card-from", default=None, metavar="ABOUT.md", help="Markdown text for the card's About section")
    ap.add_argument("--description", default="", help="one line for qguide models (default: from the configuration)")
    ap.add_argument("--qhat-scale", type=float, default=1.0, help="default RGB2Q resolution factor in (0, 1]")
    ap.add_argument("--retrain", default=None, help="the exact command that made the run (recorded in the card)")
    ap.add_argument("--out", default=None, help="model folder (default src/qguide/sensor/models/NAME)")
    ap.add_argument("--kinds", default=None,
                    help="comma-separated pattern kinds whose networks (and two-pass translators: twopass needs "
                         "rgbd2q) to ship (random always; default: all)")
    ap.add_argument("--force", action="store_true", help="record --qhat-scale even outside Table 1's interval")
    ap.add_argument("--onnx", action="store_true",
                    help="also write ONNX files into NAME/onnx/ (used by the onnxruntime backend; needs qguide[onnx])")
    ap.add_argument("--validity", default=None, metavar="WHERE.md",
                    help="Markdown text for the card's section on where the model was shown to work and where not")
    ap.add_argument("--update-card", default=None, metavar="MODEL_DIR",
                    help="write only the --validity section into this model folder's card, then stop")
    args = ap.parse_args(argv)
    if args.update_card is None and (args.rundir is None or args.name is None):
        ap.error("RUNDIR and NAME are required (or --update-card MODEL_DIR --validity FILE)")
    try:
        from qguide.sensor.models import MODELS_DIR, comparison_markdown, package_run, set_card_section

        if args.update_card is not None:
            if args.validity is None:
                raise ConfigError("--update-card needs --validity FILE")
            print(f"updated {set_card_section(args.update_card, args.validity)}")
            return 0

        out = Path(args.out) if args.out else MODELS_DIR / args.name
        comparison = None
        if args.qhat_scale != 1.0:
            from qguide.sensor.simulate import compare_qhat_scales

            comparison = compare_qhat_scales(args.rundir, [args.qhat_scale])
            print(comparison_markdown(comparison), end="")
            if not comparison["rows"][-1]["inside"] and not args.force:
                raise ConfigError(f"--qhat-scale {args.qhat_scale:g}: the importance row leaves Table 1's 95% "
                                  "interval (see above); use a larger scale or --force")
        package_run(args.rundir, out, args.name, description=args.description, card_from=args.card_from,
                    qhat_scale=args.qhat_scale, retrain=args.retrain, comparison=comparison,
                    kinds=args.kinds.split(",") if args.kinds else None, validity=args.validity)
        if args.onnx:
            from qguide.sensor.onnx_export import export_onnx
            from qguide.sensor.models import MAX_FILE_BYTES

            for p in export_onnx(out, out / "onnx").values():
                if p.stat().st_size > MAX_FILE_BYTES:
                    raise ConfigError(f"{p}: more than 5 MB; ship the model without --onnx")
    except QGuideError as exc:
        print(f"make_pretrained: error: {exc}", file=sys.stderr)
        return 2
    sizes = sorted((p.stat().st_size, p.name) for p in out.rglob("*") if p.is_file())
    print(f"wrote model {args.name!r} to {out}: {len(sizes)} files, largest {sizes[-1][1]} "
          f"({sizes[-1][0] / 1024 / 1024:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
