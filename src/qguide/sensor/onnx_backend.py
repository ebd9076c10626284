"""Tracing qguide networks to ONNX, and running them in onnxruntime (the Sampler's backend).

:func:`qguide.sensor.onnx_export.export_onnx` writes the files; this module holds what both the export and
:class:`~qguide.sensor.sampler.Sampler` (``backend="onnxruntime"``) need, and imports neither.

What is exported is each network's ``forward`` with the inputs it takes, read at export time:
the predictor (:class:`~qguide.rgb2q.RGB2QPredictor` or
:class:`~qguide.predictors.learned.NetworkPredictor`) is run once on a synthetic frame and the
arguments its code passes to the network's ``forward`` are recorded; their names come from
``forward``'s signature (``(rgb, sparse)`` for today's networks; a network that takes more, say
``(rgb, sparse, prior)``, exports with those inputs without a change here). Tensor arguments
become ONNX inputs with dynamic batch, height and width; other arguments are fixed at their
recorded values. The outputs are the network's: a tensor, or every entry of its output dict.

For inference, :class:`OnnxModule` stands in for the network inside the very same predictor
object, so every host-side step (converting and padding the frame, whatever inputs the
predictor derives from the samples) is the PyTorch predictor's own code; only ``forward`` runs
in onnxruntime. Attribute reads the predictor makes on its network (``pad_multiple``, ...) are
answered by the PyTorch module it replaced.

Tolerance: an export is checked against PyTorch on the recorded inputs; the largest absolute
difference of any output must be at most ``TOLERANCE * max(1, max |PyTorch output|)``
(``TOLERANCE = 1e-4``: float32 with convolutions summed in another order differ by about 1e-6
of the largest value). The graph is traced at one frame size (the model's training size):
shape-dependent Python branches of a network (the pyramid prior stops pooling at 1 px) follow
that size, so outputs at other sizes may differ from PyTorch where such a branch would go
another way (for the built-in networks only at frames smaller than 2^levels pixels).

Files written by :func:`export_onnx`: ``rgb2q.onnx``, ``recon_<kind>.onnx``, ``rgbd2q.onnx`` (the
two-pass translator, when the model has one: its forward with ``output="correction"``, traced
through ``predict_map`` on a synthetic first pass) and ``onnx.json``
(inputs, outputs, the SHA-256 of the checkpoint each file was exported from, the measured
difference), which ``Sampler(..., backend="onnxruntime", onnx_dir=DIR)`` reads.
"""

from __future__ import annotations

import inspect
import io
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np

from qguide.core.errors import ConfigError, QGuideError

__all__ = ["FORMAT", "MANIFEST", "OPSET", "TOLERANCE", "OnnxModule", "export_network", "export_rgb2q",
           "export_rgbd2q", "find_onnx", "onnx_network", "onnx_rgb2q", "onnx_rgbd2q", "record_forward",
           "require_onnxruntime"]

#: the manifest of an export folder
MANIFEST = "onnx.json"
#: ONNX opset of the exported graphs
OPSET = 17
#: allowed ``max |ONNX - PyTorch|`` relative to ``max(1, max |PyTorch output|)``
TOLERANCE = 1e-4
FORMAT = "qguide-onnx"


def require_onnxruntime():
    """The onnxruntime module, or a one-line ConfigError saying how to install it."""
    try:
        import onnxruntime
    except ImportError:
        raise ConfigError("the onnxruntime backend and ONNX export need onnx and onnxruntime: "
                          "pip install 'qguide[onnx]'") from None
    return onnxruntime


def _require_onnx():
    try:
        import onnx  # noqa: F401  (torch.onnx.export needs it)
    except ImportError:
        raise ConfigError("ONNX export needs onnx and onnxruntime: pip install 'qguide[onnx]'") from None


def _signature_names(module) -> list[str]:
    params = inspect.signature(module.forward).parameters.values()
    return [p.name for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]


def record_forward(module, call: Callable[[], Any]) -> tuple[dict[str, Any], Any]:
    """Run ``call()`` and return the arguments of ``module``'s first forward call, by name, and its output.

    Parameters
    ----------
    module : torch.nn.Module
    call : callable
        Code that calls the module (a predictor's ``predict``).

    Returns
    -------
    (dict name -> value, output)
        Names come from ``module.forward``'s signature.
    """
    import torch

    seen: dict[str, Any] = {}

    def pre(_mod, args, kwargs):
        if "args" not in seen:
            seen["args"], seen["kwargs"] = args, dict(kwargs)

    def post(_mod, _args, _kwargs, output):
        if "output" not in seen:
            seen["output"] = output

    h1 = module.register_forward_pre_hook(pre, with_kwargs=True)
    h2 = module.register_forward_hook(post, with_kwargs=True)
    try:
        with torch.inference_mode():
            call()
    finally:
        h1.remove()
        h2.remove()
    if "args" not in seen:
        raise QGuideError(f"{type(module).__name__}: the predictor never called the network's forward")
    bound = inspect.signature(module.forward).bind(*seen["args"], **seen["kwargs"])
    return dict(bound.arguments), seen["output"]


def _outputs(output) -> tuple[list[str], str]:
    import torch

    if isinstance(output, torch.Tensor):
        return ["output"], "tensor"
    if isinstance(output, dict) and output and all(isinstance(v, torch.Tensor) for v in output.values()):
        return [str(k) for k in output], "dict"
    raise QGuideError(f"cannot export a network whose forward returns {type(output).__name__} "
                      "(a tensor or a dict of tensors is needed)")


def _flat_module(module, tensor_names, constants, out_names, kind):
    import torch
    from torch import nn

    class _Flat(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = module

        def forward(self, *tensors):
            out = self.net(**dict(zip(tensor_names, tensors)), **constants)
            return out if kind == "tensor" else tuple(out[k] for k in out_names)

    return _Flat().eval()


def _dynamic_axes(names, tensors) -> dict:
    axes = {}
    for n, t in zip(names, tensors):
        if t.ndim >= 3:
            axes[n] = {0: "batch", t.ndim - 2: "height", t.ndim - 1: "width"}
        elif t.ndim >= 1:
            axes[n] = {0: "batch"}
    return axes


def export_module(module, call: Callable[[], Any], opset: int = OPSET) -> tuple[bytes, dict]:
    """ONNX bytes of ``module``'s forward as ``call()`` uses it (see the module docstring).

    Returns
    -------
    (bytes, dict)
        The model and its description: ``inputs``, ``outputs``, ``output_kind``,
        ``constants``, ``dtypes``, ``trace_shapes``, ``max_abs_diff``, ``reference_max``.

    Raises
    ------
    QGuideError
        The export fails, or the ONNX graph differs from PyTorch by more than the tolerance.
    """
    import torch

    _require_onnx()
    ort = require_onnxruntime()
    args, output = record_forward(module, call)
    names = [n for n, v in args.items() if isinstance(v, torch.Tensor)]
    constants = {n: v for n, v in args.items() if not isinstance(v, torch.Tensor)}
    tensors = tuple(args[n].detach().clone().contiguous() for n in names)
    out_names, kind = _outputs(output)
    flat = _flat_module(module, names, constants, out_names, kind)
    all_tensors = [*tensors, *(_as_tuple(output, out_names, kind))]
    buf = io.BytesIO()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tracer and deprecation warnings of the TorchScript exporter
            with torch.no_grad():
                torch.onnx.export(flat, tensors, buf, input_names=names, output_names=out_names,
                                  dynamic_axes=_dynamic_axes([*names, *out_names], all_tensors),
                                  opset_version=int(opset), do_constant_folding=True, dynamo=False)
    except Exception as exc:  # noqa: BLE001 - any exporter failure is one line
        raise QGuideError(f"ONNX export of {type(module).__name__} failed ({str(exc).splitlines()[0][:200]})") from None
    data = buf.getvalue()
    info = {"inputs": names, "outputs": out_names, "output_kind": kind,
            "constants": {k: _jsonable(v) for k, v in constants.items()},
            "dtypes": {n: str(t.dtype).replace("torch.", "") for n, t in zip(names, tensors)},
            "trace_shapes": {n: list(t.shape) for n, t in zip(names, tensors)}}
    sess = _session(ort, data, torch.device("cpu"))
    feeds = {n: t.cpu().numpy() for n, t in zip(names, tensors)}
    got = sess.run(out_names, feeds)
    with torch.no_grad():
        ref = [r.detach().float().cpu().numpy() for r in _as_tuple(flat(*tensors), out_names, kind)]
    diff = max(float(np.max(np.abs(g - r))) for g, r in zip(got, ref))
    peak = max(float(np.max(np.abs(r))) for r in ref)
    info.update(max_abs_diff=diff, reference_max=peak, tolerance=TOLERANCE)
    if not diff <= TOLERANCE * max(1.0, peak):
        raise QGuideError(f"ONNX export of {type(module).__name__}: onnxruntime differs from PyTorch by {diff:.3g} "
                          f"(tolerance {TOLERANCE:g} x max(1, {peak:.3g}))")
    return data, info


def _as_tuple(output, names, kind):
    if kind == "tensor":
        return (output,)
    return tuple(output[k] for k in names) if isinstance(output, dict) else tuple(output)


def _jsonable(v):
    return v if isinstance(v, (bool, int, float, str, type(None))) else repr(v)


def _dummy_frame(shape, depth_threshold=None, seed: int = 0):
    """A synthetic (1, H, W, 3) uint8 image and (1, H, W) sparse depth (1% of the pixels) to trace with."""
    h, w = (int(v) for v in shape)
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (1, h, w, 3), dtype=np.uint8)
    sp = np.zeros((1, h, w), np.float32)
    n = max(8, h * w // 100)
    idx = rng.choice(h * w, size=min(n, h * w), replace=False)
    top = min(50.0, float(depth_threshold)) if depth_threshold else 50.0
    sp.reshape(-1)[idx] = rng.uniform(0.1 * top, top, idx.size).astype(np.float32)
    return rgb, sp


def export_rgb2q(predictor, shape, opset: int = OPSET) -> tuple[bytes, dict]:
    """ONNX of an RGB2Q predictor's network, traced on an (H, W) frame through ``predict_q``."""
    rgb, _ = _dummy_frame(shape)
    return export_module(predictor.model, lambda: predictor.predict_q(rgb), opset)


def _dummy_first_pass(shape, seed: int = 0):
    """A synthetic (H, W, 3) uint8 image and the returns (metres) of a first pass on the coarse grid
    of half of a 2% budget (:func:`qguide.patterns.twopass.first_pass`), to trace a two-pass
    translator with."""
    from qguide.patterns.twopass import first_pass

    rgb, _ = _dummy_frame(shape, seed=seed)
    h, w = rgb.shape[1:3]
    grid = first_pass((h, w), max(8, h * w // 50), 0.5)
    depth = np.random.default_rng(seed + 1).uniform(0.5, 10.0, (h, w)).astype(np.float32)
    return rgb[0], np.where(grid, depth, 0.0).astype(np.float32)


def export_rgbd2q(predictor, shape, opset: int = OPSET) -> tuple[bytes, dict]:
    """ONNX of a two-pass translator's network (:class:`~qguide.rgb2q.rgbd2q.RGBD2Q`), traced on an
    (H, W) frame and a first pass through ``predict_map``: its input is the 6-channel stack of
    :func:`~qguide.rgb2q.rgbd2q.rgbd2q_inputs` (RGB, the first pass's normalised log depth, its
    mask, the rule's map), its output the correction of the rule (``output="correction"``)."""
    rgb, first = _dummy_first_pass(shape)
    return export_module(predictor.model, lambda: predictor.predict_map(rgb, first), opset)


def export_network(predictor, shape, depth_threshold=None, opset: int = OPSET) -> tuple[bytes, dict]:
    """ONNX of a depth-completion predictor's network, traced on an (H, W) frame through ``predict``."""
    rgb, sp = _dummy_frame(shape, depth_threshold)
    return export_module(predictor.model, lambda: predictor.predict(rgb, sp), opset)


# ------------------------------------------------------------------------- inference
def _session(ort, model, device):
    import torch

    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, torch.get_num_threads())
    so.inter_op_num_threads = 1
    # Its worker threads wait asleep, not spinning: between two runs the Sampler's own PyTorch ops
    # (resizing, padding, the Q scaling) need those cores, and a spinning pool took them (the shipped
    # translator's predict_q at 160x120 on 2 cores: 20-31 ms spinning, 13-16 ms not; docs/results/online.md)
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    providers = ["CPUExecutionProvider"]
    if getattr(device, "type", "cpu") == "cuda" and "CUDAExecutionProvider" in ort.get_available_providers():
        providers.insert(0, "CUDAExecutionProvider")
    try:
        return ort.InferenceSession(model if isinstance(model, bytes) else str(model), sess_options=so,
                                    providers=providers)
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own exception types
        where = "in-memory ONNX model" if isinstance(model, bytes) else str(model)
        raise QGuideError(f"{where}: onnxruntime cannot load it ({str(exc).splitlines()[0][:200]})") from None


def _make_onnx_module():
    from torch import nn

    class OnnxModuleImpl(nn.Module):
        """An onnxruntime session standing in for a network's ``forward`` (module docstring)."""

        def __init__(self, session, info: dict, like):
            super().__init__()
            object.__setattr__(self, "_like", like)  # not a submodule: its weights are not used
            self.session = session
            self.info = info
            self._names = _signature_names(like)

        def forward(self, *args, **kwargs):
            import torch

            given = dict(zip(self._names, args))
            given.update(kwargs)
            for n, v in self.info["constants"].items():
                if n in given and _jsonable(given[n]) != v:
                    raise QGuideError(f"ONNX model was exported with {n}={v!r}, called with {given[n]!r}")
            missing = [n for n in self.info["inputs"] if n not in given]
            if missing:
                raise QGuideError(f"ONNX model needs the inputs {', '.join(missing)}")
            first = given[self.info["inputs"][0]]
            feeds = {n: given[n].detach().to("cpu", getattr(torch, self.info["dtypes"][n])).contiguous().numpy()
                     for n in self.info["inputs"]}
            outs = [torch.from_numpy(o).to(first.device) for o in self.session.run(self.info["outputs"], feeds)]
            if self.info["output_kind"] == "tensor":
                return outs[0]
            return dict(zip(self.info["outputs"], outs))

        def __getattr__(self, name):
            try:
                return super().__getattr__(name)
            except AttributeError:
                return getattr(object.__getattribute__(self, "_like"), name)

    return OnnxModuleImpl


_ONNX_MODULE = None


def OnnxModule(session, info: dict, like):  # noqa: N802 - a class built on first use (torch is imported lazily)
    """An ``nn.Module`` whose forward runs ``session``; attributes not its own come from ``like``."""
    global _ONNX_MODULE
    if _ONNX_MODULE is None:
        _ONNX_MODULE = _make_onnx_module()
    return _ONNX_MODULE(session, info, like)


def _install(predictor, found, export: Callable[[], tuple[bytes, dict]]):
    ort = require_onnxruntime()
    if found is None:
        data, info = export()
        model = data
    else:
        model, info = found
    sess = _session(ort, model, predictor.device)
    if found is not None:  # the file says which network it is: the one the manifest lists for this checkpoint
        from qguide.sensor.verify import check_onnx_identity

        check_onnx_identity(sess.get_modelmeta().custom_metadata_map, model, info["network"],
                            info["checkpoint_sha256"])
    predictor.model = OnnxModule(sess, info, predictor.model)
    return predictor


def onnx_rgb2q(predictor, found=None, shape=(64, 64)):
    """Run an RGB2Q predictor's network in onnxruntime (``found``: ``(path, info)`` from
    :func:`find_onnx`, or None to export in memory at ``shape``). Returns the predictor."""
    return _install(predictor, found, lambda: export_rgb2q(predictor, shape))


def onnx_rgbd2q(predictor, found=None, shape=(64, 64)):
    """Run a two-pass translator's network in onnxruntime (see :func:`onnx_rgb2q`)."""
    return _install(predictor, found, lambda: export_rgbd2q(predictor, shape))


def onnx_network(predictor, found=None, shape=(64, 64), depth_threshold=None):
    """Run a completion predictor's network in onnxruntime (see :func:`onnx_rgb2q`)."""
    return _install(predictor, found, lambda: export_network(predictor, shape, depth_threshold))


def find_onnx(folder, checkpoint) -> tuple[Path, dict] | None:
    """The ONNX file of ``folder``'s manifest exported from ``checkpoint`` (same SHA-256), or None.

    The file is checked against the SHA-256 the manifest records for it
    (:func:`qguide.sensor.verify.verify_onnx_entry`); the entry returned names its ``network``.

    Raises
    ------
    ConfigError
        ``folder`` holds no readable manifest; the file is missing or differs from its record.
    """
    from qguide.core.atomic import read_json
    from qguide.core.store import file_digest

    folder = Path(folder)
    man = folder / MANIFEST
    if not man.is_file():
        raise ConfigError(f"{folder}: no {MANIFEST} (write ONNX files with: qguide export --model ... --out {folder})")
    doc = read_json(man)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("files"), dict):
        raise ConfigError(f"{man}: not a qguide ONNX manifest")
    from qguide.sensor.verify import verify_onnx_entry

    digest = file_digest(checkpoint)
    for key, entry in doc["files"].items():
        if isinstance(entry, dict) and entry.get("checkpoint_sha256") == digest:
            path = folder / str(entry["file"])
            if not path.is_file():
                raise ConfigError(f"{path}: listed in {man} but missing")
            verify_onnx_entry(path, entry, man)  # the file as exported
            return path, {**entry, "network": str(key)}
    return None
