"""The stage engine: named stages, fingerprints derived from what they read, resume, ranks, locking.

A :class:`Stage` names its upstream stages and the configuration keys (or whole sections) it
reads. Its fingerprint is a hash of the values of those keys (settings declared ``inert`` left
out) and of its upstream stages' fingerprints, so changing one key reruns exactly the stages
that read it and everything downstream of them. A stage body receives a :class:`StageContext`
whose configuration view refuses any key the stage did not declare: a key cannot be read
without being fingerprinted.

A stage is *done* when its ``stage.json`` (:class:`qguide.core.store.StageManifest`) holds the same
fingerprint, every output file it recorded is present with the recorded content, and its
upstream stages' output digests are those it was run on. Anything else reruns it: a changed
configuration, a deleted or edited artifact, an upstream stage that was redone with another
result. Per-frame outputs written under the same fingerprint are kept when an interrupted stage
resumes. One process at a time works in a run folder (:class:`qguide.core.store.RunLock`).
"""

from __future__ import annotations

import multiprocessing as mp
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from qguide.core.atomic import write_text_atomic
from qguide.core.config import KEYS, SECTIONS, Config, check_run_folder, inert_keys, to_toml
from qguide.core.errors import ConfigError, QGuideError
from qguide.core.store import LOCK_NAME, RunLock, StageManifest, fingerprint
from qguide.pipeline.upgrade import carry_over


class UndeclaredRead(RuntimeError):
    """A stage read a configuration key it does not declare (a programming error in qguide)."""


@dataclass(frozen=True)
class Stage:
    """One step of the pipeline.

    Attributes
    ----------
    name : str
        Folder name under the run folder.
    deps : tuple of str
        Upstream stages (their outputs are this stage's inputs).
    reads : tuple of str
        Configuration keys (``"sampling.budget"``), whole sections (``"gofer"``) or whole training
        recipes (``"train.recon"``, resolved) the body reads.
    body : callable
        ``body(ctx: StageContext) -> dict`` (the dict is stored as ``info`` in ``stage.json``).
    doc : str
        One line shown while it runs.
    main_only : bool
        Under torchrun: run on rank 0 while the other ranks wait (neither per-frame nor training).
    salt : tuple
        What else shapes the outputs besides configuration keys (for example the names of the
        pattern kinds a stage builds); hashed into the fingerprint.
    per_frame : bool
        Outputs are independent per-frame files: when some of a finished stage's files are
        missing or changed, only those are removed and recomputed (other stages start over).
    branch : str, optional
        The error measure of a metric branch (``qmaps@rel`` is stage ``qmaps`` of the M = REL
        branch, in ``RUNDIR/M_rel/qmaps``); None for the first branch and shared stages.
    overrides : tuple of (key, value)
        Configuration values the stage sees instead of the configuration's (a branch's
        ``sampling.metric``); part of its fingerprint.
    """

    name: str
    deps: tuple[str, ...]
    reads: tuple[str, ...]
    body: Callable[["StageContext"], dict]
    doc: str
    main_only: bool = False
    salt: tuple = ()
    per_frame: bool = False
    branch: str | None = None
    overrides: tuple = ()

    def keys(self) -> tuple[str, ...]:
        """Every configuration key the stage reads (sections expanded)."""
        out = []
        for r in self.reads:
            group = [r] if r in KEYS else [k for k in KEYS if k.startswith(r + ".")]
            if not group:
                raise ConfigError(f"stage {self.name}: reads unknown key, section or recipe {r!r}")
            out += group
        return tuple(dict.fromkeys(out))


INERT = inert_keys()


def stage_config(cfg: Config, stage: Stage) -> dict[str, Any]:
    """The values of the keys ``stage`` reads (its overrides applied, recipes resolved), inert
    ones left out: what its fingerprint hashes."""
    over = dict(stage.overrides)
    return {k: over.get(k, cfg[k]) for k in stage.keys() if k not in INERT}


def _fingerprint(st: Stage, config: dict[str, Any], deps: list[str]) -> str:
    spec = {"stage": st.name, "config": config, "deps": deps}
    if st.salt:
        spec["salt"] = list(st.salt)
    return fingerprint(spec)


def fingerprints(cfg: Config, stages: Sequence[Stage]) -> dict[str, str]:
    """Fingerprint of every stage: its own keys' values plus its upstream stages' fingerprints."""
    fps: dict[str, str] = {}
    for st in stages:
        fps[st.name] = _fingerprint(st, stage_config(cfg, st), [fps[d] for d in st.deps])
    return fps


class _SectionView:
    __slots__ = ("_sec", "_name", "_allowed", "_stage", "_over")

    def __init__(self, sec, name, allowed, stage, over=None):
        object.__setattr__(self, "_sec", sec)
        object.__setattr__(self, "_name", name)
        object.__setattr__(self, "_allowed", allowed)
        object.__setattr__(self, "_stage", stage)
        object.__setattr__(self, "_over", over or {})

    def __getattr__(self, item):
        key = f"{self._name}.{item}"
        if key not in self._allowed:
            raise UndeclaredRead(f"stage {self._stage} reads {key}, which it does not declare in Stage.reads")
        if key in self._over:
            return self._over[key]
        return getattr(self._sec, item)

    def __setattr__(self, key, value):
        raise AttributeError("a stage's configuration is read-only")


class ConfigView:
    """A read-only view of a :class:`Config` that admits only the keys a stage declares."""

    def __init__(self, cfg: Config, allowed: set[str], stage: str, overrides: tuple | dict = ()):
        self._cfg, self._allowed, self._stage = cfg, frozenset(allowed), stage
        self._over = dict(overrides)

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        if name not in SECTIONS:
            raise AttributeError(f"configuration has no section {name!r}")
        return _SectionView(getattr(self._cfg, name), name, self._allowed, self._stage, self._over)

    def __getitem__(self, key: str):
        if key not in self._allowed:
            raise UndeclaredRead(f"stage {self._stage} reads {key}, which it does not declare in Stage.reads")
        return self._over.get(key, self._cfg[key])


@dataclass
class StageContext:
    """What a stage body gets: its configuration view, the run's layout and services."""

    stage: Stage
    cfg: ConfigView
    run: Any  # qguide.pipeline.run.Run (the run folder's services)
    log: Callable[[str], None]
    progress: bool

    @property
    def layout(self):
        """The run's layout as this stage sees it (a branch stage sees its branch's folders)."""
        return self.run.layout_for(self.stage.branch)

    @property
    def out(self) -> Path:
        return self.run.layout.stage_dir(self.stage.name)


def _clear_stage(folder: Path, keep: set[str]) -> None:
    if not folder.is_dir():
        return
    for p in folder.iterdir():
        if p.name in keep or p.name == LOCK_NAME:  # the lock of the process working here
            continue
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()


def _refuse_bootstrap_child() -> None:
    """A worker process re-importing a script without a main guard must not start a run."""
    proc = mp.current_process()
    if mp.parent_process() is not None and getattr(proc, "_inheriting", False):
        raise QGuideError("run_pipeline was called while a worker process was starting: call it under "
                          "`if __name__ == \"__main__\":` in your script, or set run.workers = 1")


def execute(run, stages: Sequence[Stage], selected: Sequence[str] | None = None, force: bool = False,
            progress: bool = True, log: Callable[[str], None] = print) -> None:
    """Run (or resume) ``selected`` stages of ``run`` (a :class:`qguide.pipeline.run.Run`).

    The run folder is locked for the whole call; a second process on the same folder gets a
    one-line :class:`QGuideError` naming the holder. Under torchrun every rank takes part; rank 0
    holds the lock, writes ``config.toml`` and every ``stage.json``.
    """
    from qguide.core import distributed as qdist
    _refuse_bootstrap_child()
    ctx = qdist.get_context()
    main = ctx.is_main
    by_name = {s.name: s for s in stages}
    chosen = [s.name for s in stages] if not selected else list(selected)
    for s in chosen:
        if s not in by_name:
            raise ConfigError(f"unknown stage {s!r}; stages: {', '.join(by_name)}")
    check_run_folder(run.rundir)  # every rank: none waits for a rank that refused
    lock = RunLock(run.rundir).acquire() if main else None
    try:
        if main:
            carry_over(run, stage_config, log)  # before config.toml is rewritten: it reads the folder's schema
            write_text_atomic(run.rundir / "config.toml", to_toml(run.cfg))
        ctx.barrier()
        for st in stages:
            if st.name not in chosen:
                continue
            for d in st.deps:
                if d not in chosen and not run.manifest(d).is_done(run.fps[d], run.inputs_of(by_name[d])):
                    raise ConfigError(f"stage {st.name} needs stage {d}, which is not done for this configuration "
                                      f"(run it first: qguide run CONFIG --stage {d})")
            _run_stage(run, st, force, ctx, log)
    finally:
        if lock is not None:
            lock.release()


def _run_stage(run, st: Stage, force: bool, ctx, log) -> None:
    from qguide.core import distributed as qdist
    main = ctx.is_main
    man, fp = run.manifest(st.name), run.fps[st.name]
    inputs = run.inputs_of(st)
    scfg = stage_config(run.cfg, st)
    if qdist.broadcast_object(man.is_done(fp, inputs) and not force):  # rank 0 decides for all
        log(f"[{st.name}] up to date, skipped")
        return
    if main:
        old = man.read()
        if old and old.get("status") == "done" and old.get("fingerprint") == fp and not force:
            problems = man.problems()
            why = problems or ["an upstream stage was redone with other outputs"]
            log(f"[{st.name}] outputs changed since it finished ({why[0]}{' ...' if len(why) > 1 else ''}); redoing")
            keep = st.per_frame and bool(problems) and old.get("inputs", inputs) in (inputs, {})
            if keep:  # drop just the damaged per-frame files; the body recomputes what is missing
                for rel in man.changed_files():
                    (man.folder / rel).unlink(missing_ok=True)
                man.start(fp, scfg)
        else:
            keep = man.start(fp, scfg) and not force
        if not keep:
            _clear_stage(man.folder, keep={"stage.json"})
            man.start(fp, scfg)
        else:  # resuming: temporary files of writes that an interruption cut short
            for tmp in man.folder.rglob(".*.tmp"):
                tmp.unlink(missing_ok=True)
    ctx.barrier()
    log(f"[{st.name}] {st.doc} ..." + (f" [{ctx.world_size} ranks]" if ctx.world_size > 1 and not st.main_only
                                       else ""))
    t = time.time()
    err, info = None, {}
    try:
        if main or not st.main_only:
            sctx = run.context(st, ConfigView(run.cfg, set(st.keys()), st.name, st.overrides), log,
                               run.progress and main)
            info = st.body(sctx) or {}
    except Exception as exc:  # fail every rank together instead of leaving them waiting
        err = exc
    if qdist.any_rank(err is not None):
        if err is not None:
            raise err
        raise QGuideError(f"stage {st.name} failed on another rank")
    el = time.time() - t
    if main:
        man.finish(fp, scfg, info, el, inputs=inputs)
    ctx.barrier()
    run.forget_cache()
    log(f"[{st.name}] done in {el:.1f} s")


class _FolderRun:
    """The services :func:`_run_stage` needs, for one stage whose folder is ``folder`` itself."""

    def __init__(self, folder: Path, stage: Stage, cfg: Config, progress: bool):
        if stage.deps:
            raise ValueError(f"stage {stage.name}: a stage run in a folder of its own has no upstream stages")
        self.rundir, self.cfg, self.progress = Path(folder), cfg, progress
        self.fps = fingerprints(cfg, [stage])

    def manifest(self, stage: str) -> StageManifest:
        return StageManifest(self.rundir)

    def inputs_of(self, stage: Stage) -> dict[str, str]:
        return {}

    def context(self, stage: Stage, view, log, progress) -> StageContext:
        return StageContext(stage, view, self, log, progress)

    def forget_cache(self) -> None:
        pass


def execute_in_folder(folder: str | Path, stage: Stage, cfg: Config, progress: bool = True,
                      log: Callable[[str], None] = print, resumable: Sequence[str] = (),
                      adopt: Callable[[Path], bool] | None = None) -> bool:
    """Run (or resume) one stage without upstream stages whose outputs and ``stage.json`` are
    ``folder`` itself: a command's output folder (``qguide qmaps --out``, ``qguide train recon --out``).

    Done, resumed and verified as a stage of a run is: the fingerprint is derived from the keys
    ``stage`` reads and its ``salt`` (what else shapes the outputs, e.g. the input folder), a
    finished folder whose outputs are intact is skipped, damaged per-frame files are recomputed,
    an interrupted one resumes. A folder that holds the outputs of another fingerprint, or
    files without a ``stage.json``, is refused rather than cleared (the user named it). A
    folder this call created is removed again when the stage fails before writing any output
    (no partial output). The folder is locked for the whole call (``FOLDER/.lock``,
    :class:`~qguide.core.store.RunLock`: ``flock``, dropped by the kernel when the process exits
    or is killed): a second command writing into it at the same time fails at once, writing
    nothing. Returns whether the stage ran.

    Parameters
    ----------
    folder : path
        The stage's folder (created if missing).
    stage : Stage
        A stage without upstream stages.
    cfg : Config
        The configuration it reads (only the keys ``stage`` declares).
    progress : bool
        Progress bars.
    log : callable
        Receives the engine's one-line messages.
    resumable : sequence of str
        Keys whose change continues the stage's outputs instead of being refused: a folder
        whose ``stage.json`` differs from this configuration in these keys alone is run again
        with its files kept (a training run raising ``epochs`` continues from its last epoch;
        the body must accept its earlier outputs).
    adopt : callable, optional
        ``adopt(folder) -> bool`` for a folder that holds files but no ``stage.json``: True when
        they are this command's outputs of an older qguide that the body checks and resumes
        itself (a training run's own fingerprint); they are kept and the stage runs on them.
        If it then fails, the folder is left without a ``stage.json`` as it was found.

    Raises
    ------
    ConfigError
        ``folder`` holds outputs made with other parameters, or files this stage did not write,
        or another process works in it.
    """
    from qguide.core import distributed as qdist
    run = _FolderRun(Path(folder), stage, cfg, progress)
    ctx = qdist.get_context()
    fresh, had_lock = not run.rundir.exists(), (run.rundir / LOCK_NAME).exists()
    lock = RunLock(run.rundir).acquire() if ctx.is_main else None  # held by another: refused, nothing written
    try:
        return _execute_locked(run, stage, cfg, log, resumable, adopt, fresh, ctx)
    except BaseException:
        if fresh and lock is not None and not any(p.is_file() and p.name not in ("stage.json", LOCK_NAME)
                                             for p in run.rundir.rglob("*")):
            shutil.rmtree(run.rundir, ignore_errors=True)  # nothing was computed: leave nothing behind
        elif lock is not None and not had_lock:
            lock.path.unlink(missing_ok=True)  # refused or failed: not even the lock file stays
        raise
    finally:
        if lock is not None:
            lock.release()


def _execute_locked(run, stage: Stage, cfg: Config, log, resumable, adopt, fresh: bool, ctx) -> bool:
    """:func:`execute_in_folder` once the folder is locked."""
    man, fp = run.manifest(stage.name), run.fps[stage.name]
    old = man.read()
    adopted = old is None and not fresh and any(p.name != LOCK_NAME for p in run.rundir.iterdir())
    if adopted and not (adopt is not None and adopt(run.rundir)):  # never clear what it did not write
        raise ConfigError(f"{run.rundir}: holds files but no stage.json (not written by this command); "
                          "use a new or empty folder")
    moved = bool(old) and old.get("fingerprint") != fp
    if moved and not _continues(old.get("config", {}), stage, cfg, resumable, fp):
        raise ConfigError(f"{man.path}: its outputs were made with other parameters; use another folder")
    if man.is_done(fp):
        log(f"[{stage.name}] up to date, skipped")
        return False
    if (adopted or moved) and ctx.is_main:  # running under this fingerprint: _run_stage keeps the files
        man.start(fp, stage_config(cfg, stage))
    try:
        _run_stage(run, stage, False, ctx, log)
    except BaseException:
        if ctx.is_main and adopted:
            man.path.unlink(missing_ok=True)
        raise
    return True


def _continues(recorded: dict[str, Any], stage: Stage, cfg: Config, resumable: Sequence[str], fp: str) -> bool:
    """Whether a folder stage recorded with configuration ``recorded`` differs from ``cfg`` in
    ``resumable`` keys alone (``fp``: ``stage``'s fingerprint under ``cfg``)."""
    if not resumable:
        return False
    now = stage_config(cfg, stage)
    return _fingerprint(stage, {**recorded, **{k: now[k] for k in resumable if k in now}}, []) == fp
