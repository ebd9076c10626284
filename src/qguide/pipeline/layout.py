"""Where every artifact of a run lives: one object names every path.

::

    RUNDIR/
      config.toml                  the configuration of the last call
      .lock                        held while a process works in the folder
      report.html, table1.json     copies of the report stage's outputs, for convenience
      data/                        the dataset in the reference layout (unless used in place)
      check/skipped.json           frames left out, with their problem
      recon_<kind>/best.safetensors  the network trained on patterns of <kind>
      qmaps/<split>/<frame>.npz    true Q maps (array q)
      rgb2q/best.safetensors       the RGB2Q translator
      qhat/<split>/<frame>.npz     Q-hat (array qhat); qhat/fidelity.json
      patterns_fixed/<kind>/<split>/<frame>.npz        grid, superpixel, ...
      sigma/sigma.json             the chosen sigma and blur per importance kind
      patterns_importance/<kind>/<split>/<frame>.npz   importance, oracle
      rgbd2q/best.safetensors      the two-pass translator (kind twopass)
      sigma_rgbd2q/sigma.json, patterns_rgbd2q/twopass/<split>/<frame>.npz   its sampling
      gofer/{ensemble,patterns,final}/
      evaluate/{per_frame.csv,table1.json,table1.md,fig_*.png}
      M_<metric>/<stage>/          the stages of a further metric branch (evaluation.metrics)
      table1/{table1.json,table1.md}   Table 1, each column from the branch of its metric
      report/{report.html,table1.json}

Frame file names come from :func:`qguide.core.naming.artifact_name` (unique and reversible).
"""

from __future__ import annotations

from pathlib import Path

from qguide.patterns.kinds import get_kind
from qguide.core.store import FrameStore, PatternStore


class RunLayout:
    """The paths of one run folder, as seen from one metric branch.

    Parameters
    ----------
    rundir : path
    branch : str, optional
        A metric branch other than the first (``"rel"``): the stages in ``branched`` then live
        in ``RUNDIR/M_<branch>/<stage>``; shared stages (data, check, fixed patterns, Gofer)
        stay where they are.
    branched : set of str
        Names of the stages that have one instance per branch.
    """

    def __init__(self, rundir: str | Path, branch: str | None = None, branched: frozenset = frozenset()):
        self.rundir = Path(rundir)
        self.branch = branch
        self.branched = frozenset(branched)

    # folders and files of the run
    def stage_dir(self, stage: str) -> Path:
        """The folder of ``stage``; ``"qmaps@rel"`` names the M = REL branch's explicitly."""
        base, _, br = stage.partition("@")
        if not br and self.branch and base in self.branched:
            br = self.branch
        return self.rundir / f"M_{br}" / base if br else self.rundir / base

    @property
    def config_file(self) -> Path:
        return self.rundir / "config.toml"

    @property
    def skipped_file(self) -> Path:
        return self.stage_dir("check") / "skipped.json"

    @property
    def sigma_file(self) -> Path:
        return self.stage_dir("sigma") / "sigma.json"

    def sigma_file_of(self, kind: str) -> Path:
        """The ``sigma.json`` holding ``kind``'s chosen sampling: the ``sigma`` stage's, or for a
        kind whose map needs a translator, its ``sigma_<translator>`` stage's."""
        t = get_kind(kind).translator
        return self.sigma_file if t is None else self.stage_dir(f"sigma_{t}") / "sigma.json"

    @property
    def fidelity_file(self) -> Path:
        return self.stage_dir("qhat") / "fidelity.json"

    @property
    def rgb2q_checkpoint(self) -> Path:
        return self.stage_dir("rgb2q") / "best.safetensors"

    @property
    def evaluate_dir(self) -> Path:
        return self.stage_dir("evaluate")

    @property
    def per_frame_csv(self) -> Path:
        return self.evaluate_dir / "per_frame.csv"

    @property
    def table1_json(self) -> Path:
        return self.evaluate_dir / "table1.json"

    @property
    def table1_md(self) -> Path:
        return self.evaluate_dir / "table1.md"

    def figure(self, name: str) -> Path:
        return self.evaluate_dir / f"fig_{name}.png"

    @property
    def report_dir(self) -> Path:
        return self.stage_dir("report")

    @property
    def report_html(self) -> Path:
        return self.report_dir / "report.html"

    # per-frame stores
    def qmaps(self) -> FrameStore:
        return FrameStore(self.stage_dir("qmaps"), "q")

    def qhats(self) -> FrameStore:
        return FrameStore(self.stage_dir("qhat"), "qhat")

    def importance_map(self, source: str) -> FrameStore:
        """The store of the map an importance kind samples: ``"qhat"`` or ``"q"``."""
        return self.qhats() if source == "qhat" else self.qmaps()

    def pattern_stage(self, kind: str) -> str:
        """The stage that writes the stored patterns of ``kind``."""
        k = get_kind(kind)
        if k.translator is not None:
            return f"patterns_{k.translator}"
        return {"fixed": "patterns_fixed", "importance": "patterns_importance", "stage": kind}[k.when]

    def patterns(self, kind: str) -> PatternStore:
        k = get_kind(kind)
        if k.when == "stage":
            return PatternStore(self.stage_dir(kind) / "patterns")
        return PatternStore(self.stage_dir(self.pattern_stage(kind)) / kind)

    def network_stage(self, kind: str) -> str:
        """The stage that trains the network of pattern kind ``kind`` (its own patterns)."""
        return kind if get_kind(kind).when == "stage" else f"recon_{kind}"

    def checkpoint(self, kind: str) -> Path:
        """The best checkpoint of the network trained on patterns of ``kind``."""
        if get_kind(kind).when == "stage":
            return self.stage_dir(kind) / "final" / "best.safetensors"
        return self.stage_dir(self.network_stage(kind)) / "best.safetensors"
