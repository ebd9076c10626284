"""Keep a run folder's finished stages across an upgrade of qguide's configuration schema.

A stage is done when its fingerprint (the hash of the keys it reads and of its upstream stages'
fingerprints) matches the one recorded in its ``stage.json``. When a new schema renames or drops
keys (schema 3 -> 4: the single-source ``data.*`` keys dropped beside ``data.sources``), every
fingerprint of an old folder changes although no setting did, and a rerun would redo hours of
work (the ``indoor`` preset's Q maps alone: 7845 s on 2 cores). :func:`carry_over` upgrades what
each stage recorded to the current schema and, where it is the current configuration of that
stage and every upstream stage is current too, records the stage under its new fingerprint; its
outputs, their hashes and its upstream digests are untouched, so every other check of the engine
(outputs intact, upstream outputs unchanged) still applies. A stage whose settings really differ
stays stale and is redone, as before.
"""

from __future__ import annotations

from typing import Any, Callable

from qguide.core.atomic import write_json_atomic
from qguide.core.config import SCHEMA, folder_schema, migrate_recorded

__all__ = ["folder_schema", "carry_over"]


def carry_over(run, settings: Callable[[Any, Any], dict], log: Callable[[str], None] = print) -> list[str]:
    """Record under their current fingerprints the stages of ``run``'s folder that an older schema
    made with the settings the current configuration gives them.

    Call it before the folder's ``config.toml`` is rewritten (it reads that file's schema). Stages
    are taken in pipeline order; one is carried when its ``stage.json`` has another fingerprint,
    the keys it recorded, upgraded (:func:`qguide.core.config.migrate_recorded`), equal the ones
    it reads now, and all its upstream stages are current. A stage left running by an
    interruption is carried as running (its partial outputs then resume).

    Parameters
    ----------
    run : qguide.pipeline.run.Run
        The run whose folder to look at.
    settings : callable
        ``settings(cfg, stage)``: the keys a stage reads and their values under ``cfg``, as its
        fingerprint hashes them (:func:`qguide.pipeline.engine.stage_config`).
    log : callable
        Receives one line naming the carried stages, when there are any.

    Returns
    -------
    list of str
        The stages carried.
    """
    schema = folder_schema(run.rundir)
    if not isinstance(schema, int) or isinstance(schema, bool) or schema >= SCHEMA:
        return []  # a new folder, a current one, or one that check_run_folder refuses
    current: set[str] = set()
    carried: list[str] = []
    for st in run.stages:
        man = run.manifest(st.name)
        m = man.read()
        if m is None:
            continue
        fp = run.fps[st.name]
        if m.get("fingerprint") == fp:
            current.add(st.name)
            continue
        if m.get("status") not in ("done", "running") or not all(d in current for d in st.deps):
            continue
        now = settings(run.cfg, st)
        then = migrate_recorded(m.get("config", {}), schema, str(man.path))
        # the current keys through the same nest-and-flatten, so that the two compare alike
        if then is None or then != migrate_recorded(now, SCHEMA, str(man.path)):
            continue
        write_json_atomic(man.path, {**m, "fingerprint": fp, "config": now, "carried_from_schema": schema})
        current.add(st.name)
        carried.append(st.name)
    if carried:
        log(f"[upgrade] {run.rundir}: made under configuration schema {schema}, now {SCHEMA}: "
            f"{len(carried)} stage(s) with unchanged settings kept ({', '.join(carried)})")
    return carried
