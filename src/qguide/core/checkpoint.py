"""Checkpoints without pickle: safetensors weights + a JSON sidecar.

``save_checkpoint(path, ...)`` writes

* ``path`` - the model weights (safetensors), atomically;
* ``path + ".json"`` - model name, constructor kwargs, qguide version and ``extra`` (training
  configuration, target scaling of RGB2Q, epoch, metrics ...);
* optionally, for resuming, ``<path without .safetensors>.train.safetensors`` and its ``.json``:
  the optimizer / scheduler state dicts and a free ``state`` dict, split into tensors
  (safetensors) and everything else (JSON).

``load_checkpoint(path)`` rebuilds the model from the files alone; every problem (missing file,
missing sidecar, corrupt file, weights of another architecture) raises :class:`QGuideError`
with one line naming the file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from qguide import __version__
from qguide.core.atomic import atomic_path, read_json, write_json_atomic
from qguide.core.errors import QGuideError

FORMAT = "qguide-checkpoint-1"
TRAIN_FORMAT = "qguide-train-state-1"


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``"auto"``: CUDA when available, else CPU; otherwise ``torch.device(device)``.

    Asking for CUDA on a machine without it raises :class:`QGuideError`.
    """
    if isinstance(device, torch.device):
        return device
    name = str(device or "auto").lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError as exc:
        raise QGuideError(f"unknown device {device!r} ({exc})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise QGuideError(f"device {device!r} requested but CUDA is not available (use --device cpu or auto)")
    return dev


def sidecar_path(path: str | os.PathLike) -> Path:
    """The JSON sidecar of a weights file: ``path + ".json"``."""
    return Path(str(path) + ".json")


def train_state_path(path: str | os.PathLike) -> Path:
    """The training-state file beside ``path``: ``X.safetensors`` -> ``X.train.safetensors``."""
    p = Path(path)
    stem = p.name[: -len(".safetensors")] if p.name.endswith(".safetensors") else p.name
    return p.with_name(stem + ".train.safetensors")


# ---------------------------------------------------------------- tensor/JSON splitting
def _split(obj: Any, prefix: str, tensors: dict[str, torch.Tensor]) -> Any:
    """Replace tensors in a nested structure by references, collecting them in ``tensors``."""
    if isinstance(obj, torch.Tensor):
        key = prefix or "_"
        tensors[key] = obj.detach().to("cpu").contiguous().clone()
        return {"__tensor__": key}
    if isinstance(obj, dict):
        if all(isinstance(k, str) for k in obj):
            return {k: _split(v, f"{prefix}.{k}" if prefix else k, tensors) for k, v in obj.items()}
        return {"__dict__": [[k, _split(v, f"{prefix}.{k}" if prefix else str(k), tensors)] for k, v in obj.items()]}
    if isinstance(obj, tuple):
        return {"__tuple__": [_split(v, f"{prefix}.{i}", tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_split(v, f"{prefix}.{i}", tensors) for i, v in enumerate(obj)]
    return obj


def _join(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, dict):
        if set(obj) == {"__tensor__"}:
            return tensors[obj["__tensor__"]]
        if set(obj) == {"__dict__"}:
            return {k: _join(v, tensors) for k, v in obj["__dict__"]}
        if set(obj) == {"__tuple__"}:
            return tuple(_join(v, tensors) for v in obj["__tuple__"])
        return {k: _join(v, tensors) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_join(v, tensors) for v in obj]
    return obj


def _write_safetensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    from safetensors.torch import save_file

    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"format": "pt"})


def _read_safetensors(path: Path, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    if not path.is_file():
        raise QGuideError(f"{path}: checkpoint file not found")
    try:
        return load_file(str(path), device=str(device))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise QGuideError(f"{path}: corrupt or unreadable safetensors file ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None


def _check_finite(path: Path, weights: dict[str, torch.Tensor]) -> None:
    """Refuse weights holding NaN or infinity (a diverged or damaged network), naming the tensor."""
    for key, t in weights.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            n = int((~torch.isfinite(t)).sum())
            raise QGuideError(f"{path}: tensor {key!r} holds {n} non-finite weight{'s' if n != 1 else ''} "
                              f"(NaN or infinity): a diverged or damaged checkpoint, not loaded")


def _state_of(obj):
    if obj is None:
        return None
    if isinstance(obj, dict):
        return {k: (v.state_dict() if hasattr(v, "state_dict") else v) for k, v in obj.items()}
    return obj.state_dict()


# ---------------------------------------------------------------- public API
def save_checkpoint(path: str | os.PathLike, model: nn.Module, model_name: str, model_kwargs: dict,
                    extra: dict | None = None, optimizer=None, scheduler=None, state: dict | None = None) -> Path:
    """Write the model weights to ``path`` (safetensors) and the sidecar ``path + ".json"``.

    Parameters
    ----------
    path : path
        Weights file (``*.safetensors``).
    model : nn.Module
    model_name, model_kwargs : str, dict
        Registry name and JSON-serialisable constructor kwargs (:func:`qguide.nets.create_model`).
    extra : dict, optional
        JSON-serialisable metadata stored in the sidecar under ``"extra"``.
    optimizer, scheduler : object or dict of objects with ``state_dict()``, optional
    state : dict, optional
        Other training state (epoch, RNG states, other networks' state dicts); tensors anywhere
        in it go to safetensors, the rest to JSON.

    When any of ``optimizer``, ``scheduler``, ``state`` is given, a training-state pair
    (:func:`train_state_path`) is written first, then the weights, then the sidecar.
    """
    path = Path(path)
    if not isinstance(model_name, str) or not model_name:
        raise QGuideError(f"{path}: model_name must be a non-empty string, got {model_name!r}")
    if not isinstance(model_kwargs, dict):
        raise QGuideError(f"{path}: model_kwargs must be a dict, got {type(model_kwargs).__name__}")
    try:
        json.dumps(model_kwargs)
    except TypeError as exc:
        raise QGuideError(f"model kwargs of {model_name!r} are not JSON-serialisable ({exc})") from None
    if optimizer is not None or scheduler is not None or state is not None:
        tensors: dict[str, torch.Tensor] = {}
        meta = _split({"optimizer": _state_of(optimizer), "scheduler": _state_of(scheduler), "state": state}, "", tensors)
        tp = train_state_path(path)
        _write_safetensors(tp, tensors if tensors else {"_empty": torch.zeros(1)})
        write_json_atomic(sidecar_path(tp), {"format": TRAIN_FORMAT, "qguide_version": __version__, "content": meta})
    weights = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    _write_safetensors(path, weights)
    write_json_atomic(sidecar_path(path), {
        "format": FORMAT,
        "qguide_version": __version__,
        "model_name": str(model_name),
        "model_kwargs": model_kwargs,
        "extra": extra or {},
    })
    return path


def read_checkpoint_meta(path: str | os.PathLike) -> dict:
    """The sidecar of ``path`` (model name, kwargs, version, extra); QGuideError if missing or bad.

    The sidecar's fields are type-checked here (``model_name`` a string, ``model_kwargs`` and
    ``extra`` mappings); the model arguments' values are checked against the model's declared
    ranges by :func:`load_checkpoint` (:func:`qguide.nets.check_model_kwargs`).
    """
    path = Path(path)
    side = sidecar_path(path)
    if not side.is_file():
        if not path.is_file():
            raise QGuideError(f"{path}: checkpoint file not found")
        raise QGuideError(f"{path}: checkpoint sidecar {side.name} is missing (it records the model architecture)")
    meta = read_json(side)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or "model_name" not in meta:
        raise QGuideError(f"{side}: not a qguide checkpoint sidecar")
    if not isinstance(meta["model_name"], str):
        raise QGuideError(f"{side}: model_name must be a string, got {type(meta['model_name']).__name__}")
    meta.setdefault("model_kwargs", {})
    meta.setdefault("extra", {})
    for key in ("model_kwargs", "extra"):
        if not isinstance(meta[key], dict):
            raise QGuideError(f"{side}: {key} must be a JSON object, got {_json_type(meta[key])}")
    return meta


def _json_type(v: Any) -> str:
    return {type(None): "null", list: "a list", str: "a string", bool: "a boolean",
            int: "a number", float: "a number"}.get(type(v), type(v).__name__)


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[nn.Module, dict]:
    """Rebuild the model stored at ``path`` and load its weights; returns ``(model in eval mode, meta)``.

    Nothing is built before the sidecar has been checked: the model name must be registered and
    every model argument must have its declared type and range (the ``params`` it registered with,
    :func:`qguide.nets.registry.register_model`) with a network of at most
    :data:`qguide.nets.MAX_PARAMETERS` weights. The weights are read
    with safetensors (no pickle, no code executed).

    Raises
    ------
    QGuideError
        The file or its sidecar is missing or corrupt, the sidecar names an unknown model or
        holds model arguments of the wrong type or out of range (one line naming the sidecar),
        or the weights belong to another architecture (missing / unexpected keys, shape
        mismatch) or hold NaN or infinite values.
    """
    from qguide.nets.registry import create_model, model_task

    path = Path(path)
    meta = read_checkpoint_meta(path)
    side = sidecar_path(path)
    name = meta["model_name"]
    if model_task(name) is None:
        raise QGuideError(f"{path}: unknown model {name!r} in the checkpoint sidecar")
    try:  # create_model checks every argument (and counts the weights on "meta") before building
        model = create_model(name, size=None, **meta["model_kwargs"])
    except QGuideError as exc:
        raise QGuideError(f"{side}: cannot rebuild model {name!r} ({exc})") from None
    _load_strict(path, model, f"the {name} architecture of its sidecar")
    dev = resolve_device(device)
    return model.to(dev).eval(), meta


def load_weights(path: str | os.PathLike, model: nn.Module) -> nn.Module:
    """Load the weights file ``path`` into an existing ``model`` (strict); QGuideError on mismatch."""
    path = Path(path)
    _load_strict(path, model, "the model")
    return model


def _load_strict(path: Path, model: nn.Module, what: str) -> None:
    """Read the finite weights of ``path`` into ``model`` (strict); a mismatch is one line naming ``what``."""
    weights = _read_safetensors(path)
    _check_finite(path, weights)
    try:
        model.load_state_dict(weights, strict=True)
    except RuntimeError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        detail = lines[1] if len(lines) > 1 else (lines[0] if lines else "mismatch")
        raise QGuideError(f"{path}: weights do not match {what} ({detail[:200]})") from None


def load_train_state(path: str | os.PathLike, device: str | torch.device = "cpu") -> dict:
    """The training state saved beside ``path``: ``{"optimizer", "scheduler", "state"}``."""
    tp = train_state_path(path)
    side = sidecar_path(tp)
    if not side.is_file():
        raise QGuideError(f"{tp}: training-state sidecar {side.name} is missing")
    meta = read_json(side)
    if not isinstance(meta, dict) or meta.get("format") != TRAIN_FORMAT:
        raise QGuideError(f"{side}: not a qguide training-state sidecar")
    tensors = _read_safetensors(tp, device)
    try:
        return _join(meta["content"], tensors)
    except KeyError as exc:
        raise QGuideError(f"{tp}: training state lacks tensor {exc}") from None


__all__ = [
    "load_checkpoint",
    "load_train_state",
    "load_weights",
    "read_checkpoint_meta",
    "resolve_device",
    "save_checkpoint",
    "sidecar_path",
    "train_state_path",
]
