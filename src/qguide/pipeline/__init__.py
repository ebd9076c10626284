"""The paper end to end as named, resumable stages (paper Steps 1-5 plus baselines and evaluation).

* :mod:`~qguide.pipeline.engine` - stages, fingerprints derived from the keys a stage reads,
  manifests with output hashes, resume, ranks, the run-folder lock;
* :mod:`~qguide.pipeline.layout` - every artifact path of a run folder;
* :mod:`~qguide.pipeline.run` - a run folder's shared services (frames, budget, networks, status);
* one module per paper step: :mod:`~qguide.pipeline.data_stages` (data, check),
  :mod:`~qguide.pipeline.recon_stages` (Steps 1 and 5), :mod:`~qguide.pipeline.qmap_stage` (Step 2),
  :mod:`~qguide.pipeline.rgb2q_stages` (Step 3), :mod:`~qguide.pipeline.sampling_stages` (Step 4),
  :mod:`~qguide.pipeline.gofer_stage` (a competitor), :mod:`~qguide.pipeline.evaluation_stages` (Sec. 5);
* :mod:`~qguide.pipeline.stages` - the stage table, derived from the pattern-kind registry.

What a study script uses (nothing else of the package's modules): :class:`Run` (``Run.open``,
``.variant``, ``.execute``, ``.table``, ``.stage_result``, ``.split``, ``.predictor_for``,
``.train_settings``), :func:`run_pipeline`, :func:`fingerprints`, and the atomic writers every
stage uses, :func:`write_json_atomic` and :func:`write_text_atomic` (a killed script leaves the
old file or the new one, never half of one).

A stage is skipped when its ``stage.json`` says it finished with the same fingerprint and its
recorded outputs are intact; changing one parameter reruns exactly the stages that read it and
those downstream; an interrupted stage resumes from the per-frame outputs it had written.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

from qguide.core.atomic import write_json_atomic, write_text_atomic
from qguide.core.config import Config
from qguide.pipeline.engine import Stage, execute, stage_config
from qguide.pipeline.engine import fingerprints as _fingerprints
from qguide.pipeline.layout import RunLayout
from qguide.pipeline.run import Run, with_overrides
from qguide.pipeline.sampling_stages import sigma_candidates
from qguide.pipeline.stages import build_stages

STAGES: tuple[Stage, ...] = build_stages()
STAGE_NAMES: tuple[str, ...] = tuple(s.name for s in STAGES)


def stage_table(cfg: Config | None = None) -> tuple[Stage, ...]:
    """The stage table for the pattern kinds registered now (a kind added later adds stages) and
    the metric branches of ``cfg`` (``evaluation.metrics``)."""
    return build_stages(cfg)


def fingerprints(cfg: Config) -> dict[str, str]:
    """Fingerprint of every stage of ``cfg``'s pipeline."""
    return _fingerprints(cfg, build_stages(cfg))


def run_pipeline(rundir: str | Path, cfg: Config, stages: Sequence[str] | None = None, progress: bool = True,
                 log: Callable[[str], None] = print, force: bool = False, distributed: bool = False) -> Run:
    """Run (or resume) the pipeline in ``rundir``; only stages that are not done are redone.

    Parameters
    ----------
    rundir : path
        The run folder; ``config.toml`` there records the configuration of the last call.
    cfg : Config
        A validated configuration (:func:`qguide.core.config.load_config`).
    stages : list of str, optional
        Run only these stages (their upstream stages must be done).
    force : bool
        Redo the selected stages even when they are up to date.
    distributed : bool
        Join the torchrun job (:mod:`qguide.core.distributed`). A process launched by torchrun with
        ``WORLD_SIZE > 1`` joins it anyway; without torchrun the run is a single process.
        Per-frame stages shard the frames over the ranks (frame k to rank k % W, each output
        written atomically by its rank, then a barrier); training stages use DDP on all ranks;
        ``data``, ``check``, ``sigma``, ``evaluate`` and ``report`` run on rank 0 while the
        others wait. Rank 0 holds the run-folder lock and writes ``config.toml`` and every
        ``stage.json``.

    Returns
    -------
    Run
        The run folder's handle (``.status()``, ``.split()``, ``.predictor_for()``, ``.table()``,
        ``.variant()``).

    Raises
    ------
    QGuideError
        Another process works in ``rundir``; a stage failed on bad input (one line).
    """
    from qguide.core import distributed as qdist
    if distributed or qdist.launched_distributed():
        ctx = qdist.init_distributed(cfg.run.device)
        if distributed and ctx.world_size == 1:
            log("--distributed: not launched by torchrun (WORLD_SIZE unset or 1); running as one process")
    else:
        ctx = qdist.get_context()
    main = ctx.is_main
    log = log if main else (lambda _msg: None)
    run = Run(Path(rundir), cfg, progress=progress and main, log=log, stages=build_stages(cfg))
    if main:  # a variant's folder (Run.variant) first takes over its parent's unchanged stages
        run.link_parent()
    execute(run, run.stages, stages, force=force, progress=progress, log=log)
    # the process group stays up for later calls in this process (a second init on the same
    # MASTER_PORT would race); it is left at exit (qguide.core.distributed registers that)
    return run


__all__ = ["Run", "RunLayout", "STAGES", "STAGE_NAMES", "Stage", "fingerprints", "run_pipeline", "sigma_candidates",
           "stage_config", "stage_table", "with_overrides", "write_json_atomic", "write_text_atomic"]
