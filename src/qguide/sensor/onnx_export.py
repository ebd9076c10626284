"""``qguide export``: ONNX files of a model's RGB2Q and completion networks, checked against PyTorch.

The tracing and the onnxruntime execution live in :mod:`qguide.sensor.onnx_backend` (re-exported here);
see there for what is exported, the tolerance and the files written.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Callable

from qguide.core.errors import ConfigError
from qguide.sensor.onnx_backend import (
    FORMAT,
    MANIFEST,
    OPSET,
    TOLERANCE,
    OnnxModule,
    _require_onnx,
    export_module,
    export_network,
    export_rgb2q,
    export_rgbd2q,
    find_onnx,
    onnx_network,
    onnx_rgb2q,
    onnx_rgbd2q,
    record_forward,
    require_onnxruntime,
)

__all__ = ["MANIFEST", "OPSET", "TOLERANCE", "OnnxModule", "export_module", "export_network", "export_onnx", "export_rgb2q",
           "export_rgbd2q", "find_onnx", "onnx_network", "onnx_rgb2q", "onnx_rgbd2q", "record_forward",
           "require_onnxruntime"]


def _with_identity(data: bytes, network: str, checkpoint_sha256: str) -> bytes:
    """The ONNX model ``data`` with metadata naming its network and checkpoint (checked on load)."""
    import onnx

    from qguide.sensor.verify import ONNX_CHECKPOINT_KEY, ONNX_NETWORK_KEY

    m = onnx.load_from_string(data)
    for k, v in ((ONNX_NETWORK_KEY, network), (ONNX_CHECKPOINT_KEY, checkpoint_sha256)):
        entry = m.metadata_props.add()
        entry.key, entry.value = k, v
    return m.SerializeToString()


def export_onnx(model, out, shape: tuple[int, int] | None = None, opset: int = OPSET) -> dict[str, Path]:
    """Write ONNX files of a model's RGB2Q, completion networks and two-pass translators, checked
    against PyTorch.

    Parameters
    ----------
    model : Sampler, str or path
        A :class:`~qguide.sensor.sampler.Sampler`, a pretrained model name, a model folder or a run
        folder.
    out : path
        Output folder: ``rgb2q.onnx``, ``recon_<kind>.onnx``, ``rgbd2q.onnx`` (a two-pass
        translator), ``onnx.json`` (with each file's
        SHA-256; each file's metadata names its network and checkpoint, checked when the
        onnxruntime backend loads it).
    shape : (int, int), optional
        (H, W) to trace at; default the model's training size.
    opset : int
        ONNX opset.

    Returns
    -------
    dict name -> Path
        The files written (``rgb2q``, ``recon_<kind>``, ``rgbd2q``, ``manifest``).

    Raises
    ------
    ConfigError
        onnx / onnxruntime missing, a bad model, a model with nothing to export.
    QGuideError
        The export fails or differs from PyTorch beyond :data:`TOLERANCE`.
    """
    from qguide.core.atomic import write_bytes_atomic, write_json_atomic
    from qguide.sensor.sampler import Sampler, load_sampler
    from qguide.core.store import file_digest

    _require_onnx()
    require_onnxruntime()
    if isinstance(model, Sampler):
        sampler = Sampler(model.spec, device="cpu", backend="torch", verbose=False)
    else:
        sampler = load_sampler(str(model), device="cpu", backend="torch", verbose=False)
    shape = tuple(int(v) for v in (shape or sampler._trace_shape()))
    if len(shape) != 2 or min(shape) < 8:
        raise ConfigError(f"trace shape must be (H, W) of at least 8x8 pixels, got {shape}")
    out = Path(out)
    jobs: list[tuple[str, Path, Callable[[], tuple[bytes, dict]]]] = []
    if sampler.spec.rgb2q is not None:
        jobs.append(("rgb2q", sampler.spec.rgb2q, lambda: export_rgb2q(sampler._load_rgb2q(), shape, opset)))
    for kind, path in sampler.spec.networks.items():
        jobs.append((f"recon_{kind}", path, lambda k=kind: export_network(sampler.predictor(k), shape,
                                                                           sampler.spec.depth_threshold, opset)))
    for name, path in sampler.spec.translators.items():  # two-pass translators (rgbd2q): their first-pass input
        jobs.append((name, path, lambda n=name: export_rgbd2q(sampler._translator_named(n), shape, opset)))
    if not jobs:
        raise ConfigError(f"model {sampler.name}: no RGB2Q and no completion network to export")
    files, written = {}, {}
    for key, ckpt, job in jobs:
        data, info = job()
        path = out / f"{key}.onnx"
        digest = file_digest(ckpt)
        data = _with_identity(data, key, digest)
        write_bytes_atomic(path, data)
        files[key] = {"file": path.name, "checkpoint": Path(ckpt).name, "checkpoint_sha256": digest,
                      "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data), **info}
        written[key] = path
    doc = {"format": FORMAT, "version": 1, "model": sampler.name, "opset": int(opset), "trace_shape": list(shape),
           "tolerance": TOLERANCE, "files": files}
    write_json_atomic(out / MANIFEST, doc)
    written["manifest"] = out / MANIFEST
    return written
