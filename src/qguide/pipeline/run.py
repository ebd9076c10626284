"""A run folder and the services every stage shares (frames, budget, networks, status).

:class:`Run` is what a script holds to look into a run (``Run(rundir, cfg).split("test")``,
``.predictor_for("importance")``, ``.status()``); inside the pipeline each stage gets a
:class:`PipelineContext`, the same services reading the configuration through the stage's
checked view, so that a stage cannot depend on a key its fingerprint misses.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from qguide._io import read_json
from qguide.config import Config
from qguide.data.datasets import FrameDataset, load_reference_split
from qguide.errors import DataError
from qguide.patterns import resolve_budget
from qguide.patterns.kinds import network_of
from qguide.pipeline.engine import Stage, StageContext
from qguide.pipeline.layout import RunLayout
from qguide.store import RunLock, StageManifest


@dataclass
class Run:
    """A run folder and its configuration."""

    rundir: Path
    cfg: Config
    progress: bool = True
    log: Callable[[str], None] = print
    stages: tuple[Stage, ...] | None = None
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
            from qguide.checkpoint import resolve_device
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
        from qguide._defaults import recorded_grid_fraction

        chosen = dict(read_json((layout or self.layout).sigma_file)[kind])
        chosen["grid_fraction"] = recorded_grid_fraction(chosen, self.cfg.sampling.grid_fraction)
        return chosen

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
