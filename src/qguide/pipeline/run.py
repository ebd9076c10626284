"""A run folder and the services every stage shares (frames, budget, networks, status).

:class:`Run` is what a script holds to look into a run (``Run.open(rundir).split("test")``,
``.predictor_for("importance")``, ``.status()``, ``.table()``) and to study a variant of it
(``run.variant({"rgb2q.lr": 1e-3}, name="lr").execute()``: a run in ``<run>/variants/<name>`` that
takes over every stage of its parent that the overrides leave unchanged and computes the rest);
inside the pipeline each stage gets a :class:`PipelineContext`, the same services reading the
configuration through the stage's checked view, so that a stage cannot depend on a key its
fingerprint misses.
"""

from __future__ import annotations

import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from qguide.core.atomic import read_json, write_json_atomic
from qguide.core.config import Config, load_config, upgrade_key, validate
from qguide.data.datasets import FrameDataset, load_reference_split
from qguide.core.errors import ConfigError, DataError, QGuideError
from qguide.patterns import resolve_budget
from qguide.patterns.kinds import network_of
from qguide.pipeline.engine import Stage, StageContext
from qguide.pipeline.layout import RunLayout
from qguide.core.store import RunLock, StageManifest


@dataclass
class Run:
    """A run folder and its configuration."""

    rundir: Path
    cfg: Config
    progress: bool = True
    log: Callable[[str], None] = print
    stages: tuple[Stage, ...] | None = None
    parent: Path | None = None
    _data: dict = field(default_factory=dict)
    _batch: dict = field(default_factory=dict)

    def __post_init__(self):
        from qguide.pipeline.engine import fingerprints
        from qguide.pipeline.stages import build_stages

        self.rundir = Path(self.rundir)
        if self.stages is None:
            self.stages = build_stages(self.cfg)
        self._branched = frozenset(s.name.partition("@")[0] for s in self.stages if s.branch)
        self.layout = RunLayout(self.rundir, None, self._branched)
        self.fps = fingerprints(self.cfg, self.stages)
        if self.parent is None and (self.rundir / VARIANT_FILE).is_file():
            self.parent = Path(read_json(self.rundir / VARIANT_FILE)["parent"])

    # ---- opening, running, variants -----------------------------------------------------------
    @classmethod
    def open(cls, rundir: str | Path, overrides: Mapping[str, Any] | None = None, progress: bool = False,
             log: Callable[[str], None] = lambda _msg: None) -> "Run":
        """The run in ``rundir`` with the configuration its last call recorded (``config.toml``).

        Parameters
        ----------
        rundir : path
            A run folder (finished or not) written by ``qguide run`` or :meth:`execute`.
        overrides : dict, optional
            ``{"section.key": value}`` applied on top (checked like ``--set``); to compute
            anything with them, use :meth:`variant` instead, which keeps the parent intact.
        progress, log
            Progress bars and the log function of later :meth:`execute` calls (quiet by default).

        Raises
        ------
        ConfigError
            ``rundir`` holds no ``config.toml``, or an override is unknown or invalid.
        """
        rundir = Path(rundir)
        if not (rundir / "config.toml").is_file():
            raise ConfigError(f"{rundir}: not a run folder (no config.toml; run `qguide run CONFIG --out {rundir}`)")
        cfg = load_config(rundir / "config.toml")
        return cls(rundir, with_overrides(cfg, overrides or {}, str(rundir)), progress=progress, log=log)

    def variant(self, overrides: Mapping[str, Any], name: str | None = None) -> "Run":
        """A resumable variant of this run: its configuration with ``overrides``, in
        ``<rundir>/variants/<name>``.

        Nothing is computed until :meth:`execute`, which first takes over, by the engine's own
        fingerprints, every stage of this run that is done with the variant's fingerprint and
        the same upstream outputs (:meth:`link_parent`): those stages' files are hard links to
        the parent's (no copy of a checkpoint or a Q map; a plain copy where the file system
        has no hard links). Only the stages the overrides change, and those downstream of them,
        are computed, in the variant's own folders. An interrupted :meth:`execute` resumes like
        any run; the parent is never written.

        Parameters
        ----------
        overrides : dict
            ``{"section.key": value}``, checked like ``--set`` (for example the paper's
            ``{"sampling.budget": 0.05}`` or a study's ``{"train.rgb2q.adversarial": False}``).
        name : str, optional
            Folder name of the variant (letters, digits, ``._-``); default: from the overrides.

        Returns
        -------
        Run
            The variant (``.execute()``, ``.table()``, ``.status()``, ``.variant()`` again).

        Raises
        ------
        ConfigError
            An unknown or invalid override, or a bad name.
        """
        name = name or "_".join(f"{k.rpartition('.')[2]}-{v}" for k, v in sorted(overrides.items())) or "base"
        name = re.sub(r"[^A-Za-z0-9._-]", "", str(name).replace(" ", ""))[:120]
        if not name or name in (".", ".."):
            raise ConfigError(f"variant name {name!r}: use letters, digits, '.', '_' or '-'")
        cfg = with_overrides(self.cfg, overrides, f"variant {name}")
        return Run(self.rundir / VARIANTS_DIR / name, cfg, progress=self.progress, log=self.log,
                   parent=self.rundir)

    def link_parent(self) -> list[str]:
        """Take over the parent's stages that are done for this run's configuration.

        A stage is taken over when this run does not have it done already, the parent's
        ``stage.json`` is done with the same fingerprint and intact outputs, and the parent ran
        it on the same upstream outputs as this run has now (so a stage this run recomputed
        with another result makes its dependents be recomputed too). Its files are hard-linked
        (copied where links fail) and its ``stage.json`` copied. Writes ``variant.json``.

        Returns
        -------
        list of str
            The stages taken over by this call.
        """
        if self.parent is None:
            return []
        with RunLock(self.rundir):
            return self._take_over(Run(self.parent, self.cfg, stages=self.stages))

    def _take_over(self, parent: "Run") -> list[str]:
        write_json_atomic(self.rundir / VARIANT_FILE, {"parent": str(Path(self.parent).resolve()),
                                                       "overrides": _diff(parent_config(self.parent), self.cfg)})
        taken = []
        for st in self.stages:
            fp, inputs = self.fps[st.name], self.inputs_of(st)
            if self.manifest(st.name).is_done(fp, inputs):
                continue
            pm = parent.manifest(st.name)
            if not (pm.is_done(fp, inputs) and parent.inputs_of(st) == inputs):
                continue
            _link_tree(pm.folder, self.dir(st.name))
            taken.append(st.name)
        if "report" in taken:  # the report stage's convenience copies at the top of the folder
            for f in ("report.html", "table1.json"):
                if (parent.rundir / f).is_file():
                    shutil.copy2(parent.rundir / f, self.rundir / f)
        if taken:
            self.log(f"variant of {self.parent}: took over {', '.join(taken)}")
        return taken

    def execute(self, stages: Sequence[str] | None = None, force: bool = False) -> "Run":
        """Run (or resume) this run's stages (all, or ``stages`` and what they need done); a
        variant first takes over its parent's unchanged stages (:meth:`link_parent`).

        Same engine as ``qguide run``: skipped when done, resumed when interrupted, the run
        folder locked while it works.
        """
        from qguide.pipeline.engine import execute

        self.link_parent()
        execute(self, self.stages, stages, force=force, progress=self.progress, log=self.log)
        return self

    # ---- results ----------------------------------------------------------------------------
    def stage_result(self, stage: str) -> dict[str, Any]:
        """The ``info`` that ``stage`` recorded when it finished (``{"root", "counts", ...}`` for
        ``data``, the chosen parameters for ``sigma``...).

        Raises
        ------
        QGuideError
            The stage is unknown, or not done for this run's configuration.
        """
        st = {s.name: s for s in self.stages}.get(stage)
        if st is None:
            raise ConfigError(f"unknown stage {stage!r}; stages: {', '.join(s.name for s in self.stages)}")
        man = self.manifest(stage)
        if not man.is_done(self.fps[stage], self.inputs_of(st)):
            raise QGuideError(f"{self.dir(stage)}: stage {stage} is not done for this configuration "
                              f"(run it: qguide run {self.rundir / 'config.toml'} --out {self.rundir})")
        return dict((man.read() or {}).get("info", {}))

    def table(self) -> dict:
        """Table 1 of the run (``table1/table1.json``: ``{"patterns": {kind: {metric: ...}}, ...}``).

        Raises
        ------
        QGuideError
            The ``table1`` stage is not done for this configuration.
        """
        self.stage_result("table1")
        return read_json(self.layout.stage_dir("table1") / "table1.json")

    def path(self, what: str, kind: str | None = None) -> Path:
        """Where an artifact lives: ``"checkpoint"`` (of pattern kind ``kind``), ``"rgb2q"`` (the
        translator's checkpoint), ``"sigma"`` (``sigma.json``) or a stage's folder by name."""
        if what == "checkpoint":
            return self.layout.checkpoint(kind or "random")
        if what == "rgb2q":
            return self.layout.rgb2q_checkpoint
        if what == "sigma":
            return self.layout.sigma_file
        return self.dir(what)

    def layout_for(self, branch: str | None) -> RunLayout:
        """The layout as a stage of metric branch ``branch`` sees it (None: the first branch)."""
        return self.layout if not branch else RunLayout(self.rundir, branch, self._branched)

    # ---- manifests -------------------------------------------------------------------------
    def dir(self, stage: str) -> Path:
        return self.layout.stage_dir(stage)

    def manifest(self, stage: str) -> StageManifest:
        return StageManifest(self.dir(stage))

    def inputs_of(self, stage: Stage) -> dict[str, str]:
        """The output digests of ``stage``'s upstream stages as they are now."""
        return {d: self.manifest(d).digest() or "" for d in stage.deps}

    def forget_cache(self) -> None:
        self._data.clear()

    def context(self, stage: Stage, view, log, progress) -> "PipelineContext":
        return PipelineContext(stage, view, self, log, progress)

    # ---- data (read from the data and check stages' records, not from the configuration) ----
    def data_info(self) -> dict:
        m = self.manifest("data").read() or {}
        info = m.get("info", {})
        if "root" not in info:
            raise DataError(f"{self.dir('data')}: the data stage has not run")
        return info

    def data_root(self) -> Path:
        return Path(self.data_info()["root"])

    def depth_scale(self) -> float:
        return float(self.data_info().get("depth_scale", 256.0))

    def skipped(self) -> dict[str, str]:
        p = self.layout.skipped_file
        return read_json(p) if p.is_file() else {}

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

    def frame_shape(self) -> tuple[int, int]:
        return self.split("train")[0].shape

    # ---- derived settings (``cfg``: a stage's view; default: the whole configuration) --------
    def _c(self, cfg):
        return self.cfg if cfg is None else cfg

    def budget(self, cfg=None) -> int:
        return resolve_budget(self._c(cfg).sampling.budget, self.frame_shape())

    @property
    def dt(self) -> float:
        """DT in metres."""
        return float(self.cfg.sampling.depth_threshold)

    @property
    def seed(self) -> int:
        return int(self.cfg.run.seed)

    def learned(self, cfg=None) -> bool:
        from qguide.predictors import is_learned

        return is_learned(self._c(cfg).predictor.name)

    def inference_batch(self, cfg=None) -> int:
        """Patterns per forward pass of the networks (``predictor.qmap_batch``).

        'auto' is :func:`qguide.qmaps.choose_batch_size` for the run's device and frame size
        (on CUDA probed with an untrained network of the run's architecture: memory does not
        depend on the weights). The rule never depends on timings, so a resumed run makes the
        same choice and the same float roundings.
        """
        c = self._c(cfg)
        v = c.predictor.qmap_batch
        if v != "auto":
            return int(v)
        key = (c.predictor.name, c.predictor.size, c.run.device, c.sampling.J)
        if key not in self._batch:
            from qguide.core.checkpoint import resolve_device
            from qguide.predictors import create_predictor
            from qguide.qmaps import choose_batch_size, cpu_batch_size

            device = resolve_device(c.run.device)
            if device.type == "cuda":  # only the memory probe needs a network
                probe = create_predictor(c.predictor.name, size=c.predictor.size, device=device)
                self._batch[key] = choose_batch_size(probe, self.frame_shape(), self.budget(c), c.sampling.J)
            else:
                self._batch[key] = cpu_batch_size(self.frame_shape(), c.sampling.J)
            self.log(f"inference batch: {self._batch[key]} patterns per forward pass ({device})")
        return self._batch[key]

    def network_kind(self, kind: str, cfg=None) -> str:
        """The pattern kind whose network reconstructs patterns of ``kind``."""
        from qguide.patterns.kinds import get_kind

        c = self._c(cfg)
        switch = get_kind(kind).trained_if
        return network_of(kind, {switch: bool(c[switch])} if switch else {})

    def predictor_for(self, kind: str, cfg=None, layout: RunLayout | None = None):
        """The reconstruction network trained on pattern kind ``kind`` (or P itself if untrained)."""
        from qguide.predictors import create_predictor

        c = self._c(cfg)
        if not self.learned(c):
            return create_predictor(c.predictor.name)
        ckpt = (layout or self.layout).checkpoint(self.network_kind(kind, c))
        return create_predictor(c.predictor.name, checkpoint=ckpt, device=c.run.device,
                                batch_size=self.inference_batch(c))

    def sampling_params(self, kind: str, layout: RunLayout | None = None) -> dict:
        """Chosen ``{"sigma", "smoothing", "grid_fraction"}`` for an importance kind (``importance``,
        ``oracle``, ``edges``); a ``sigma.json`` written before the grid share was chosen holds the
        configured share."""
        from qguide.core.defaults import recorded_grid_fraction

        chosen = dict(read_json((layout or self.layout).sigma_file_of(kind))[kind])
        chosen["grid_fraction"] = recorded_grid_fraction(chosen, self.cfg.sampling.grid_fraction)
        return chosen

    def train_settings(self, role: str = "recon", seed: int | None = None, epochs: int | None = None):
        """The training configuration the run's stages use for recipe ``train.<role>``
        (:data:`qguide.core.config.RECIPES`; ``"recon"`` gives a :class:`qguide.training.TrainConfig`,
        ``"rgb2q"`` a :class:`qguide.training.RGB2QConfig`), with seed ``seed`` (default
        ``run.seed``) and optionally other ``epochs``, for a study that trains a network by hand
        (``qguide.training.train_recon`` / ``train_rgb2q``). The section names of schema 1
        (``"predictor"``) are accepted for ``"recon"``."""
        import dataclasses

        from qguide.core.config import RECIPES
        from qguide.pipeline.recon_stages import train_config

        role = {"predictor": "recon"}.get(role, role)
        if role not in RECIPES:
            raise ConfigError(f"train_settings: role must be one of {', '.join(RECIPES)}, got {role!r}")
        out = train_config(self.cfg, role, self.seed if seed is None else int(seed), self.cfg.run.device, False)
        return out if epochs is None else dataclasses.replace(out, epochs=int(epochs))

    def network_kwargs(self) -> dict:
        """Constructor keywords of P as the ``recon_*`` stages build it (size preset, prior)."""
        from qguide.pipeline.recon_stages import network_kwargs

        return network_kwargs(self.cfg.predictor)

    # ---- status ---------------------------------------------------------------------------
    def status(self) -> list[tuple[str, str, float]]:
        """``(stage, state, seconds)`` per stage; state is one of ``pending``, ``done``,
        ``running`` (a live process holds the folder), ``interrupted``, ``stale (configuration
        changed)``, ``stale (outputs changed: ...)``, ``stale (upstream redone)``."""
        out = []
        held = RunLock.is_held(self.rundir)
        for st in self.stages:
            man = self.manifest(st.name)
            m = man.read()
            if m is None:
                state = "pending"
            elif m.get("fingerprint") != self.fps[st.name]:
                state = "stale (configuration changed)"
            elif m.get("status") == "running":
                state = "running" if held else "interrupted"
            elif m.get("status") == "done":
                problems = man.problems()
                if problems:
                    state = f"stale (outputs changed: {problems[0]}" + (" ...)" if len(problems) > 1 else ")")
                elif m.get("inputs", {}) and m.get("inputs") != self.inputs_of(st):
                    state = "stale (upstream redone)"
                else:
                    state = "done"
            else:
                state = str(m.get("status", "?"))
            out.append((st.name, state, float((m or {}).get("elapsed", 0.0))))
        return out


VARIANTS_DIR = "variants"
VARIANT_FILE = "variant.json"


def with_overrides(cfg: Config, overrides: Mapping[str, Any], where: str) -> Config:
    """A validated copy of ``cfg`` with ``{"section.key": value}`` set (``where`` names the source
    in errors)."""
    out = cfg.copy()
    for k, v in overrides.items():  # a schema 1 key is upgraded (with a warning) as on the command line
        for key, value in upgrade_key(k, v, f"{where}: {k}").items():
            out.set(key, value, f"{where}: {k}")
    validate(out)
    return out


def parent_config(rundir: Path) -> Config | None:
    """The recorded configuration of a run folder (None when it has none)."""
    p = Path(rundir) / "config.toml"
    return load_config(p) if p.is_file() else None


def _diff(base: Config | None, cfg: Config) -> dict[str, Any]:
    """The keys whose value in ``cfg`` differs from ``base``'s."""
    if base is None:
        return {}
    return {k: v for k, v in cfg.flat().items() if base[k] != v}


def _link_tree(src: Path, dst: Path) -> None:
    """Make ``dst`` a copy of folder ``src`` whose files are hard links (plain copies where the
    file system refuses links; ``stage.json`` always copied, since the engine rewrites it)."""
    if dst.is_symlink() or dst.is_file():
        dst.unlink()
    elif dst.exists():
        shutil.rmtree(dst)
    files = [p for p in sorted(src.rglob("*")) if p.is_file() and not p.name.endswith(".tmp")]
    for p in sorted(files, key=lambda p: p.name == "stage.json"):  # the manifest last: done only when complete
        q = dst / p.relative_to(src)
        q.parent.mkdir(parents=True, exist_ok=True)
        if p.name != "stage.json":
            try:
                os.link(p, q)
                continue
            except OSError:
                pass
        shutil.copy2(p, q)  # keeps the modification time the manifest recorded


@dataclass
class PipelineContext(StageContext):
    """A stage's context: :class:`Run` services read through the stage's checked configuration."""

    def split(self, split: str, checked: bool = True) -> FrameDataset:
        return self.run.split(split, checked)

    def frame_shape(self) -> tuple[int, int]:
        return self.run.frame_shape()

    def budget(self) -> int:
        return self.run.budget(self.cfg)

    @property
    def dt(self) -> float:
        return float(self.cfg.sampling.depth_threshold)

    @property
    def seed(self) -> int:
        return int(self.cfg.run.seed)

    @property
    def learned(self) -> bool:
        return self.run.learned(self.cfg)

    def inference_batch(self) -> int:
        return self.run.inference_batch(self.cfg)

    def predictor_for(self, kind: str):
        return self.run.predictor_for(kind, self.cfg, self.layout)

    def sampling_params(self, kind: str) -> dict:
        return self.run.sampling_params(kind, self.layout)

    def network_kind(self, kind: str) -> str:
        return self.run.network_kind(kind, self.cfg)

    def info(self, stage: str) -> dict[str, Any]:
        """The ``info`` an upstream stage recorded when it finished."""
        return (self.run.manifest(stage).read() or {}).get("info", {})
