"""Verified before use: what a run folder, a model folder or an ONNX folder holds, checked on load.

* **Run folders** already record, per stage, the SHA-256 of every output (``stage.json``, the
  manifest that ``qguide status`` reads). :func:`verify_run_files` checks the files a
  :class:`~qguide.sensor.sampler.Sampler` loads from a run against those records.
* **Model folders** (``src/qguide/sensor/models/<name>`` and ``QGUIDE_MODEL_PATH``) record in
  ``model.json`` under ``sha256`` the hash of every file the model holds and of ``model.json``'s
  own content without that key (:func:`model_hashes`, written by
  :func:`~qguide.sensor.models.package_run` and by :func:`write_model_hashes`);
  :func:`verify_model_folder` checks them.
* **ONNX folders** (``qguide export``) record each file's SHA-256 in ``onnx.json``, and each
  ONNX file carries in its metadata which network it is (``qguide_network``) and the SHA-256 of
  the checkpoint it was exported from (``qguide_checkpoint_sha256``);
  :func:`verify_onnx_entry` and :func:`check_onnx_identity` check both.

Every failure is a :class:`~qguide.core.errors.ConfigError` of one line naming the file that differs.
The weights themselves are checked finite by :mod:`qguide.core.checkpoint` when they are loaded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Mapping

from qguide.core.errors import ConfigError

__all__ = ["HASH_KEY", "ONNX_CHECKPOINT_KEY", "ONNX_NETWORK_KEY", "check_onnx_identity", "model_hashes",
           "verify_model_folder", "verify_onnx_entry", "verify_run_files", "write_model_hashes"]

#: the key of model.json holding the hashes
HASH_KEY = "sha256"
#: ONNX metadata keys naming the network and its checkpoint
ONNX_NETWORK_KEY = "qguide_network"
ONNX_CHECKPOINT_KEY = "qguide_checkpoint_sha256"
#: files of a model folder not covered by the hashes (the card is prose, edited by set_card_section)
_UNHASHED = ("model.json", "card.md")


# ------------------------------------------------------------------------- run folders
def _stage_folder(rundir: Path, path: Path) -> Path | None:
    for parent in path.parents:
        if parent != rundir and rundir not in parent.parents:
            return None  # outside the run folder
        if (parent / "stage.json").is_file():
            return parent
        if parent == rundir:
            return None
    return None


def verify_run_files(rundir, paths: Iterable[Path]) -> None:
    """Check files of a run folder against the hashes their stages recorded when they finished.

    Raises
    ------
    ConfigError
        A file's stage is not done, or the file is not among its recorded outputs, or it is
        missing or its content differs from the recorded hash (``qguide status`` then calls the
        stage stale).
    """
    from qguide.core.store import StageManifest, verify_outputs

    rundir = Path(rundir).resolve()
    for p in paths:
        p = Path(p).resolve()
        folder = _stage_folder(rundir, p)
        if folder is None:
            raise ConfigError(f"{p}: no stage of run {rundir} records this file (no stage.json above it)")
        man = StageManifest(folder).read() or {}
        if man.get("status") != "done":
            raise ConfigError(f"{p}: stage {folder.name} of run {rundir} has not finished (qguide status {rundir})")
        rel = p.relative_to(folder).as_posix()
        rec = man.get("outputs", {}).get(rel)
        if rec is None:
            raise ConfigError(f"{p}: not among the outputs stage {folder.name} recorded; it was added or replaced "
                              f"after the stage finished (qguide status {rundir})")
        problems = verify_outputs(folder, {rel: rec})
        if problems:
            raise ConfigError(f"{problems[0]} since stage {folder.name} finished: refusing to use it "
                              f"(qguide status {rundir} calls it stale; rerun qguide run to redo it)")


# ------------------------------------------------------------------------- model folders
def _doc_digest(doc: Mapping) -> str:
    import hashlib
    import json

    body = {k: v for k, v in doc.items() if k != HASH_KEY}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def model_hashes(folder, doc: Mapping) -> dict[str, str]:
    """``{file name: SHA-256}`` of every file of a model folder (but model.json and card.md), plus
    ``model.json`` -> the SHA-256 of ``doc`` without its ``sha256`` key (canonical JSON)."""
    from qguide.core.store import file_digest

    folder = Path(folder)
    out = {p.name: file_digest(p) for p in sorted(folder.iterdir())
           if p.is_file() and p.name not in _UNHASHED and not p.name.startswith(".")}
    out["model.json"] = _doc_digest(doc)
    return out


def write_model_hashes(folder) -> Path:
    """Record :func:`model_hashes` in ``folder/model.json`` (after a deliberate change); returns its path."""
    from qguide.core.atomic import read_json, write_json_atomic

    path = Path(folder) / "model.json"
    doc = read_json(path)
    doc[HASH_KEY] = model_hashes(folder, doc)
    write_json_atomic(path, doc)
    return path


def verify_model_folder(folder, doc: Mapping) -> None:
    """Check a model folder against the hashes its ``model.json`` records.

    Raises
    ------
    ConfigError
        No hashes recorded, a recorded file missing, a file whose content differs, a file the
        record does not list, or a ``model.json`` edited after the hashes were written.
    """
    from qguide.core.store import file_digest

    folder = Path(folder)
    rec = doc.get(HASH_KEY)
    fix = f"(qguide.sensor.verify.write_model_hashes('{folder}') records the folder as it is now, if that is intended)"
    if not isinstance(rec, dict) or not rec:
        raise ConfigError(f"{folder / 'model.json'}: records no file hashes ({HASH_KEY!r}), so the model cannot be "
                          f"verified; re-package it with scripts/make_pretrained.py {fix}")
    if rec.get("model.json") != _doc_digest(doc):
        raise ConfigError(f"{folder / 'model.json'}: changed after its hashes were recorded {fix}")
    for name, digest in rec.items():
        if name == "model.json":
            continue
        p = folder / name
        if not p.is_file():
            raise ConfigError(f"{p}: listed in model.json's hashes but missing")
        if file_digest(p) != digest:
            raise ConfigError(f"{p}: content differs from the hash model.json records {fix}")
    extra = sorted(p.name for p in folder.iterdir() if p.is_file() and p.name not in _UNHASHED
                   and not p.name.startswith(".") and p.name not in rec)
    if extra:
        raise ConfigError(f"{folder / extra[0]}: not listed in model.json's hashes (added after packaging) {fix}")


# ------------------------------------------------------------------------- ONNX folders
def verify_onnx_entry(path: Path, entry: Mapping, manifest: Path) -> None:
    """Check an ONNX file against the SHA-256 its manifest entry records."""
    from qguide.core.store import file_digest

    want = entry.get("sha256")
    if not want:
        raise ConfigError(f"{manifest}: records no sha256 for {path.name} (written by an older qguide export); "
                          f"export again: qguide export --model ... --out {path.parent}")
    if file_digest(path) != want:
        raise ConfigError(f"{path}: content differs from the sha256 {manifest.name} records (replaced or damaged "
                          f"after export); export again")


def check_onnx_identity(meta: Mapping[str, str], path, network: str, checkpoint_sha256: str) -> None:
    """Check an ONNX file's metadata names ``network`` exported from the checkpoint with that hash."""
    got_net, got_ck = meta.get(ONNX_NETWORK_KEY), meta.get(ONNX_CHECKPOINT_KEY)
    if got_net is None or got_ck is None:
        raise ConfigError(f"{path}: carries no qguide network identity ({ONNX_NETWORK_KEY}); export it again "
                          f"with qguide export")
    if got_net != network or got_ck != checkpoint_sha256:
        raise ConfigError(f"{path}: is the ONNX file of {got_net} (checkpoint sha256 {got_ck[:12]}...), not of "
                          f"{network} (checkpoint sha256 {checkpoint_sha256[:12]}...)")
