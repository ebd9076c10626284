"""Pretrained models: the registry of shipped names and the model-folder format.

A model is a folder ``<name>/`` holding what :class:`qguide.Sampler` needs to sample and
complete depth from RGB alone, copied out of a finished run folder by
``scripts/make_pretrained.py`` (:func:`package_run`):

::

    model.json                    format, name, description, predictor, files, sampling
                                  parameters, training size and budget, DT, metric, licences
    sigma.json                    the run's sigma/sigma.json (chosen sigma and blur)
    config.toml                   the run's configuration (retrains it: qguide run config.toml)
    table1.json                   the run's Table 1
    rgb2q.safetensors(.json)      RGB2Q (paper Step 3)
    recon_<kind>.safetensors(.json)  the network trained on patterns of <kind> (Steps 1, 5)
    rgbd2q.safetensors(.json)     the two-pass translator of kind ``twopass`` (when shipped)
    sigma_rgbd2q.json             its sigma stage's sigma.json (the chosen sigma, blur and
                                  first-pass share, also in model.json's ``kind_sampling``)
    card.md                       the model card

Every file is at most :data:`MAX_FILE_BYTES`; weights are safetensors with JSON sidecars (no
pickle). Models are found, without any network access, in this package's folder (the shipped
ones) and in the folders listed in the environment variable ``QGUIDE_MODEL_PATH``
(``os.pathsep``-separated; each entry a model folder or a folder of model folders); a shipped
name wins over the same name found there.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import shutil
from pathlib import Path
from typing import Any

from qguide.core.errors import ConfigError

__all__ = ["ENV_PATH", "MAX_FILE_BYTES", "MODELS_DIR", "NATIVE_FILE", "add_native_network", "available_models",
           "model_dir", "model_info", "package_run", "read_model", "set_card_section", "spec_from_model_dir", "VALIDITY_TITLE"]

#: the folder of the shipped models
MODELS_DIR = Path(__file__).resolve().parent
#: environment variable listing more model folders
ENV_PATH = "QGUIDE_MODEL_PATH"
#: the largest file a model folder may hold (keeps the package small)
MAX_FILE_BYTES = 5 * 1024 * 1024
#: the file name of a model's native-resolution completion network (:func:`add_native_network`)
NATIVE_FILE = "recon_native.safetensors"
FORMAT = "qguide-model"
VERSION = 1

WEIGHTS_LICENCE = "MIT (the licence of qguide)"
#: data licence statements by the ``format`` of a configuration's ``data.sources``
DATA_LICENCES = {
    "7scenes": "trained on 7-Scenes (Microsoft Research licence terms apply to the data)",
    "synthetic": "trained on qguide's embedded synthetic street generator (no third-party data)",
    "tum": "trained on TUM RGB-D (Creative Commons Attribution 4.0; Sturm et al., IROS 2012)",
}


def _data_licence(source: str) -> str:
    return DATA_LICENCES.get(source, f"trained on {source} data (that dataset's licence terms apply to the data)")


def _candidates() -> list[Path]:
    """Model folders: shipped ones first, then those of ``QGUIDE_MODEL_PATH`` in order."""
    out = sorted(p for p in MODELS_DIR.iterdir() if (p / "model.json").is_file())
    for entry in os.environ.get(ENV_PATH, "").split(os.pathsep):
        if not entry.strip():
            continue
        root = Path(entry).expanduser()
        if (root / "model.json").is_file():
            out.append(root)
        elif root.is_dir():
            out.extend(sorted(p for p in root.iterdir() if (p / "model.json").is_file()))
    return out


def _registry() -> dict[str, Path]:
    reg: dict[str, Path] = {}
    for p in _candidates():
        reg.setdefault(p.name, p)
    return reg


def available_models() -> list[str]:
    """Names of the installed pretrained models (sorted): what ``qguide models`` lists and
    :class:`qguide.Sampler` loads by name. The network architectures they are built from are
    :func:`qguide.nets.available_networks`."""
    return sorted(_registry())


def model_dir(name: str) -> Path:
    """The folder of the pretrained model ``name``.

    Raises
    ------
    ConfigError
        No such model: one line with a "did you mean" and the installed names.
    """
    reg = _registry()
    if name in reg:
        return reg[name]
    names = sorted(reg)
    hint = difflib.get_close_matches(str(name), names, n=1, cutoff=0.5)
    msg = f"unknown model {name!r}"
    if hint:
        msg += f" (did you mean {hint[0]!r}?)"
    msg += f"; installed: {', '.join(names)}" if names else "; no pretrained models are installed"
    raise ConfigError(msg + " (or pass a run folder)")


def _file_in(folder: Path, rel: Any, what: str) -> Path:
    rel = str(rel)
    if not rel or "/" in rel or "\\" in rel or rel in (".", ".."):
        raise ConfigError(f"{folder / 'model.json'}: {what} must be a file name inside the model folder, got {rel!r}")
    p = folder / rel
    if not p.is_file():
        raise ConfigError(f"{p}: {what} listed in model.json is missing")
    return p


def read_model(folder) -> dict:
    """The checked ``model.json`` of a model folder.

    Raises
    ------
    ConfigError
        Missing, unreadable or malformed.
    """
    from qguide.core.atomic import read_json
    from qguide.core.errors import QGuideError

    folder = Path(folder)
    path = folder / "model.json"
    try:
        doc = read_json(path)
    except QGuideError as exc:
        raise ConfigError(str(exc)) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ConfigError(f"{path}: not a qguide model description (format {FORMAT!r})")
    for key, typ in (("name", str), ("predictor", str), ("networks", dict), ("sampling", dict)):
        if not isinstance(doc.get(key), typ):
            raise ConfigError(f"{path}: {key!r} must be a {'string' if typ is str else 'JSON object'}")
    return doc


def model_info(name: str) -> dict:
    """``model.json`` of the pretrained model ``name``."""
    return read_model(model_dir(name))


def _native_entry(folder: Path, entry) -> dict:
    """``model.json``'s ``native_network`` as ``SamplerSpec.native``: ``{}`` when absent, else
    ``{"file": Path, "shape": (H, W), "budget": B}`` (:func:`add_native_network`)."""
    from qguide.sensor.spec import check_train_shape_budget

    if entry is None:
        return {}
    where = f"{folder / 'model.json'}: native_network"
    if not isinstance(entry, dict) or set(entry) != {"file", "shape", "budget"}:
        raise ConfigError(f"{where} must be an object with file, shape and budget, got {entry!r}")
    shape, budget = check_train_shape_budget(entry["shape"], entry["budget"], where)
    return {"file": _file_in(folder, entry["file"], "native network"), "shape": shape, "budget": budget}


def spec_from_model_dir(folder):
    """The :class:`~qguide.sensor.sampler.SamplerSpec` of a model folder."""
    from qguide.sensor.spec import SamplerSpec
    from qguide.sensor.spec import check_kind_sampling, check_train_shape_budget
    from qguide.sensor.spec import check_sampling as _check_sampling

    from qguide.sensor.verify import verify_model_folder

    folder = Path(folder)
    doc = read_model(folder)
    verify_model_folder(folder, doc)  # every file as packaged, or one line naming the one that differs
    rgb2q = _file_in(folder, doc["rgb2q"], "rgb2q") if doc.get("rgb2q") else None
    nets = {str(k): _file_in(folder, v, f"network {k!r}") for k, v in doc["networks"].items()}
    translators = doc.get("translators") or {}
    if not isinstance(translators, dict):
        raise ConfigError(f"{folder / 'model.json'}: 'translators' must be a JSON object")
    translators = {str(k): _file_in(folder, v, f"translator {k!r}") for k, v in translators.items()}
    shape, budget = check_train_shape_budget(doc.get("train_shape"), doc.get("train_budget"), str(folder / "model.json"))
    onnx = folder / "onnx"
    return SamplerSpec(rgb2q, nets, _check_sampling(doc["sampling"]), str(doc["predictor"]).lower(), shape, budget,
                       float(doc["depth_threshold"]) if doc.get("depth_threshold") else None,
                       doc.get("metric"), float(doc.get("qhat_scale", 1.0)), name=str(doc["name"]),
                       source=str(folder), onnx_dir=onnx if (onnx / "onnx.json").is_file() else None,
                       extra={"description": doc.get("description", "")},
                       kind_sampling=check_kind_sampling(doc.get("kind_sampling")), translators=translators,
                       native=_native_entry(folder, doc.get("native_network")))


# ------------------------------------------------------------------------- packaging
def add_native_network(model_folder, checkpoint, shape, budget: int | None = None) -> Path:
    """Add a completion network trained at a camera's own resolution to a model folder.

    The checkpoint (a depth network of the model's predictor, for example the U-Net with
    ``unshuffle=4`` that ``scripts/native_completion_study.py`` trains on 640x480 frames) and its
    sidecar are copied in as :data:`NATIVE_FILE`; ``model.json`` records it as ``native_network``
    with the frame size and budget it was trained on, and the folder's hashes are rewritten.
    :meth:`qguide.Sampler.complete` then uses it on frames of that size at that density, for every
    pattern kind (the self-check still weighs it against interpolation).

    Parameters
    ----------
    model_folder : path
        A model folder (``model.json``); it is changed in place.
    checkpoint : path
        ``.safetensors`` with its ``.json`` sidecar.
    shape : (int, int)
        (H, W) of the frames it was trained on.
    budget : int, optional
        Samples per frame it was trained with; default the sidecar's ``budget``.

    Returns
    -------
    Path
        ``model.json``.

    Raises
    ------
    ConfigError
        Not a model folder, a checkpoint that is not a depth network of the model's predictor,
        a file over :data:`MAX_FILE_BYTES`, or a bad shape or budget.
    QGuideError
        A missing checkpoint or sidecar.
    """
    from qguide.core.atomic import atomic_path, read_json, write_json_atomic
    from qguide.core.checkpoint import read_checkpoint_meta, sidecar_path
    from qguide.sensor.spec import check_train_shape_budget
    from qguide.sensor.verify import write_model_hashes

    folder, ck = Path(model_folder), Path(checkpoint)
    doc = read_model(folder)
    meta = read_checkpoint_meta(ck)  # QGuideError, one line, for a missing or bad sidecar
    if str(meta.get("model_name", "")).lower() != str(doc["predictor"]).lower():
        raise ConfigError(f"{ck}: a {meta.get('model_name')!r} network, the model's predictor is {doc['predictor']!r}")
    size = ck.stat().st_size
    if size > MAX_FILE_BYTES:
        raise ConfigError(f"{ck}: {_size_mb(size)}, more than {_size_mb(MAX_FILE_BYTES)} per file of a model")
    budget = (meta.get("extra") or {}).get("budget") if budget is None else budget
    shape, budget = check_train_shape_budget(shape, budget, f"{ck}")
    for src, dst in ((ck, folder / NATIVE_FILE), (sidecar_path(ck), sidecar_path(folder / NATIVE_FILE))):
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)
    doc = read_json(folder / "model.json")
    doc["native_network"] = {"file": NATIVE_FILE, "shape": list(shape), "budget": int(budget)}
    write_json_atomic(folder / "model.json", doc)
    return write_model_hashes(folder)


def _size_mb(n: int) -> str:
    return f"{n / 1024 / 1024:.2f} MB" if n >= 1024 * 1024 else f"{n / 1024:.1f} kB"


def _model_files(rundir: Path, spec, table_path: Path, max_file_bytes: int) -> dict[str, Path]:
    """Model-folder name -> run file of everything a packaged model holds (checkpoints with
    their sidecars); ConfigError for a file over ``max_file_bytes``."""
    files: dict[str, Path] = {"sigma.json": rundir / "sigma" / "sigma.json", "config.toml": rundir / "config.toml",
                              "table1.json": table_path}
    if spec.rgb2q is not None:
        files["rgb2q.safetensors"] = spec.rgb2q
    for kind, p in spec.networks.items():
        files[f"recon_{kind}.safetensors"] = p
    for name, p in spec.translators.items():  # two-pass translators: weights, then their sigma stage's choice
        files[f"{name}.safetensors"] = p
        files[f"sigma_{name}.json"] = p.parent.parent / f"sigma_{name}" / "sigma.json"
    for dst in [k for k in files if k.endswith(".safetensors")]:
        files[dst + ".json"] = Path(str(files[dst]) + ".json")
    for dst, src in files.items():
        size = src.stat().st_size
        if size > max_file_bytes:
            raise ConfigError(f"{src}: {_size_mb(size)}, more than {_size_mb(max_file_bytes)} per file of a shipped "
                              "model (train a smaller network size)")
    return files


def _select_kinds(spec, kinds, rundir: Path):
    """``spec`` with only the networks of ``kinds`` (and ``random``) and the two-pass translators
    they need (``twopass``: ``rgbd2q``; ``twopass_rule`` needs none); ConfigError for a kind the
    run lacks a network or translator for."""
    from qguide.patterns.kinds import get_kind

    if kinds is None:
        return spec
    want = {"random", *map(str, kinds)}
    missing = sorted(want - set(spec.networks))
    if missing:
        raise ConfigError(f"{rundir}: has no network for {', '.join(missing)} (networks: "
                          f"{', '.join(sorted(spec.networks))})")
    need = {str(get_kind(k).translator): k for k in sorted(want) if get_kind(k).learned_map}
    lacking = sorted(t for t in need if t not in spec.translators)
    if lacking:
        raise ConfigError(f"{rundir}: has no {lacking[0]} network, which the {need[lacking[0]]!r} pattern needs "
                          f"(stage {lacking[0]} has not run)")
    return dataclasses.replace(spec, networks={k: v for k, v in spec.networks.items() if k in want},
                               translators={t: p for t, p in spec.translators.items() if t in need})


def _run_sources(cfg: dict) -> list[dict]:
    """The ``data.sources`` of a run's configuration as TOML reads it (schema 3 and older: its
    ``data.source`` / ``root`` / ``max_frames`` as one source)."""
    data = cfg.get("data", {})
    return data.get("sources") or [{"format": data.get("source", "synthetic"), "root": data.get("root", ""),
                                    "max_frames": data.get("max_frames", [])}]


def _model_doc(rundir: Path, spec, cfg: dict, name: str, description: str, qhat_scale: float,
               kinds_selected: bool) -> dict:
    """The ``model.json`` of a packaged run (without its hashes); the description derived when empty."""
    sources = [str(x.get("format", "?")) for x in _run_sources(cfg)]
    source = "+".join(sources)
    data_licence = "; ".join(_data_licence(x) for x in dict.fromkeys(sources))
    h, w = spec.train_shape
    pred = cfg.get("predictor", {})
    r2q = cfg.get("rgb2q", {})
    if not description:
        description = (f"{pred.get('name', spec.predictor)} ({pred.get('size', '?')}) + RGB2Q "
                       f"{r2q.get('name', '?')} ({r2q.get('size', '?')}), {w}x{h} frames of {source}, "
                       f"B = {spec.train_budget}, DT = {spec.depth_threshold:g} m, M = {spec.metric}")
    return {"format": FORMAT, "version": VERSION, "name": name, "description": description,
            "predictor": spec.predictor, "rgb2q": "rgb2q.safetensors" if spec.rgb2q is not None else None,
            "networks": {k: f"recon_{k}.safetensors" for k in spec.networks}, "sampling": dict(spec.sampling),
            "translators": {t: f"{t}.safetensors" for t in spec.translators},
            "kind_sampling": {k: dict(v) for k, v in spec.kind_sampling.items()},
            "train_shape": [h, w], "train_budget": spec.train_budget, "depth_threshold": spec.depth_threshold,
            "metric": spec.metric, "qhat_scale": qhat_scale, "licence": WEIGHTS_LICENCE,
            "data_licence": data_licence, "source_run": str(rundir), "kinds_selected": kinds_selected}


def package_run(rundir, out, name: str, description: str = "", card_from=None, qhat_scale: float = 1.0,
                retrain: str | None = None, comparison: dict | None = None,
                max_file_bytes: int = MAX_FILE_BYTES, kinds=None, validity=None) -> Path:
    """Copy a finished run's model into a model folder and write its card.

    Parameters
    ----------
    rundir : path
        A run folder whose ``evaluate`` stage is done (Table 1 goes into the card).
    out : path
        The model folder to write (``src/qguide/sensor/models/<name>`` to ship it); must not exist
        or be empty.
    name : str
        The model's name (a plain identifier-like name: letters, digits, ``-``, ``_``).
    description : str
        One line for ``qguide models``; default derived from the configuration.
    card_from : path, optional
        A Markdown file whose text goes into the card under "About" (data, intended use).
    qhat_scale : float
        The model's default RGB2Q resolution factor (see :mod:`qguide.sensor.sampler`).
    retrain : str, optional
        The command that made the run, recorded verbatim (default ``qguide run config.toml``).
    comparison : dict, optional
        :func:`qguide.sensor.simulate.compare_qhat_scales` result, shown in the card.
    max_file_bytes : int
        Refuse files larger than this.
    kinds : sequence of str, optional
        Ship only the completion networks of these pattern kinds (``random`` always: it is
        the fallback of every kind without its own network); default every network of the run.
    validity : path, optional
        A Markdown file for the card's section :data:`VALIDITY_TITLE`: the data the model was
        measured on beyond its own test split, where it beat the grid and where it did not
        (see :func:`set_card_section`).

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    ConfigError
        Not a finished run, a file over the size limit, a bad name, ``out`` not empty.
    """
    import re
    import tomllib

    from qguide.core.atomic import read_json, write_json_atomic, write_text_atomic
    from qguide.sensor.spec import check_qhat_scale as _check_qhat_scale
    from qguide.sensor.spec import spec_from_run
    from qguide.sensor.verify import HASH_KEY, model_hashes

    rundir, out = Path(rundir), Path(out)
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]*", name or ""):
        raise ConfigError(f"model name must be letters, digits, '-' and '_', got {name!r}")
    qhat_scale = _check_qhat_scale(qhat_scale)
    spec = _select_kinds(spec_from_run(rundir), kinds, rundir)
    table_path = rundir / "evaluate" / "table1.json"
    if not table_path.is_file():
        raise ConfigError(f"{rundir}: not evaluated (no evaluate/table1.json); finish the run with qguide run first")
    if spec.train_shape is None or spec.train_budget is None:
        raise ConfigError(f"{rundir}: cannot tell the training frame size and budget")
    cfg_text = (rundir / "config.toml").read_text(encoding="utf-8")
    cfg = tomllib.loads(cfg_text)
    files = _model_files(rundir, spec, table_path, max_file_bytes)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"{out}: exists and is not an empty folder")
    doc = _model_doc(rundir, spec, cfg, name, description, qhat_scale, kinds is not None)
    table = read_json(table_path)
    card = _card(name, doc["description"], doc, cfg, table, files, card_from, retrain, comparison,
                 doc["data_licence"])
    if validity is not None:
        card = _with_section(card, VALIDITY_TITLE, _read_section(validity))
    out.mkdir(parents=True, exist_ok=True)
    for dst, src in files.items():
        shutil.copyfile(src, out / dst)
    doc[HASH_KEY] = model_hashes(out, doc)  # verified on every load (qguide.sensor.verify)
    write_json_atomic(out / "model.json", doc)
    write_text_atomic(out / "card.md", card)
    return out


#: the card section on where a model was shown to work and where it was not
VALIDITY_TITLE = "Where it was shown to work, and where it was not"


def _read_section(path) -> str:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: card section file not found")
    text = p.read_text(encoding="utf-8").strip()
    if not text:
        raise ConfigError(f"{p}: card section file is empty")
    return text


def _with_section(card: str, title: str, text: str) -> str:
    """``card`` with section ``## title`` holding ``text``: replaced where it exists, else put
    before "## Retraining" (or at the end)."""
    lines = card.rstrip("\n").split("\n")
    head = f"## {title}"
    body = ["", text.strip(), ""]
    if head in lines:
        i = lines.index(head)
        j = next((k for k in range(i + 1, len(lines)) if lines[k].startswith("## ")), len(lines))
        lines[i + 1:j] = body
    else:
        j = lines.index("## Retraining") if "## Retraining" in lines else len(lines)
        lines[j:j] = [head] + body
    return "\n".join(lines) + "\n"


def set_card_section(model_folder, validity, title: str = VALIDITY_TITLE) -> Path:
    """Write the card section ``title`` of a packaged model from a Markdown file (atomically).

    For a model already shipped: its measurements on other data are added without repackaging
    the weights. Returns the card's path.

    Raises
    ------
    ConfigError
        Not a model folder (no ``model.json`` and ``card.md``), or a missing or empty file.
    """
    from qguide.core.atomic import write_text_atomic

    folder = Path(model_folder)
    card = folder / "card.md"
    if not (folder / "model.json").is_file() or not card.is_file():
        raise ConfigError(f"{folder}: not a model folder (needs model.json and card.md)")
    write_text_atomic(card, _with_section(card.read_text(encoding="utf-8"), title, _read_section(validity)))
    return card


def _card(name, description, doc, cfg, table, files, card_from, retrain, comparison, data_licence) -> str:
    from qguide.evaluate.protocol import table_markdown

    data, samp = cfg.get("data", {}), cfg.get("sampling", {})
    pred, r2q = cfg.get("predictor", {}), cfg.get("rgb2q", {})
    h, w = doc["train_shape"]
    lines = [f"# qguide model `{name}`", "", description, ""]
    if card_from:
        p = Path(card_from)
        if not p.is_file():
            raise ConfigError(f"{p}: --card-from file not found")
        lines += ["## About", "", p.read_text(encoding="utf-8").strip(), ""]
    srcs = _run_sources(cfg)
    one = srcs[0] if len(srcs) == 1 and not srcs[0].get("name") else None
    lines += ["## Training data", "",
              (f"- source: `{one.get('format')}`, root `{one.get('root') or '(embedded generator)'}`" if one else
               "- sources: " + "; ".join(f"`{x.get('format')}` at `{x.get('root')}`" for x in srcs)) + (
                  f", resized to {data['resize'][0]}x{data['resize'][1]}" if data.get("resize") else ""),
              f"- frames of {w}x{h} pixels; caps per split (train, validation, test): "
              f"{(one or {}).get('max_frames') or 'none'}",
              f"- {data_licence}", "",
              "## Configuration", "",
              f"- completion networks: `{pred.get('name', doc['predictor'])}` size `{pred.get('size', '?')}`, "
              f"trained per pattern kind: {', '.join(doc['networks']) or 'none'}",
              f"- RGB2Q: `{r2q.get('name', '?')}` size `{r2q.get('size', '?')}`",
              *_translator_lines(doc, cfg),
              f"- budget B = {doc['train_budget']} samples ({samp.get('budget')} of the frame), "
              f"DT = {doc['depth_threshold']:g} m, metric M = {doc['metric']}, J = {samp.get('J')}",
              "- Gaussian sampling (chosen on the validation split): "
              + ", ".join(f"{k} = {v:g}" for k, v in doc["sampling"].items()),
              f"- default Q-hat resolution factor `qhat_scale` = {doc['qhat_scale']:g}",
              "", "Files:", ""]
    for dst, src in files.items():
        lines.append(f"- `{dst}` ({_size_mb(src.stat().st_size)})")
    lines += ["", "## Table 1 (test split of the run, 95% bootstrap intervals)", "", table_markdown(table).strip(), ""]
    if comparison:
        lines += ["## Reduced-resolution Q-hat (test split)", "", comparison_markdown(comparison).strip(), ""]
    cmd = retrain or f"qguide run config.toml --out runs/{name}"
    lines += ["## Retraining", "",
              "From the folder where the configuration's `data.sources` roots resolve, with this model's `config.toml`:", "",
              "```bash", cmd,
              f"python scripts/make_pretrained.py runs/{name} {name}" + (" --card-from CARD.md" if card_from else "")
              + (f" --qhat-scale {doc['qhat_scale']:g}" if doc["qhat_scale"] != 1 else "")
              + (f" --kinds {','.join(k for k in doc['networks'] if k != 'random')}" if doc.get("kinds_selected")
                 else ""),
              "```", "",
              "## Licence", "",
              f"- weights: {WEIGHTS_LICENCE}",
              f"- data: {data_licence}", ""]
    return "\n".join(lines)


def _translator_lines(doc: dict, cfg: dict) -> list[str]:
    """The card's lines on the two-pass translators a model ships and their kinds' chosen sampling."""
    from qguide.patterns.kinds import KINDS, rule_kind

    out = []
    for t in doc.get("translators") or {}:
        for name, k in KINDS.items():
            chosen = doc.get("kind_sampling", {}).get(name)
            if k.translator == t and chosen:
                out.append(f"- two-pass translator `{t}` size `{cfg.get('rgb2q', {}).get('size', '?')}` (kind "
                           f"`{name}`): sigma = {chosen['sigma']:g}, smoothing = {chosen.get('smoothing', 0.0):g}, "
                           f"first-pass share = {chosen.get('grid_fraction', k.shares[0]):g} (chosen on the "
                           "validation split)" + (f"; it maps with the rule `{rule_kind(name)}`, whose sampling these "
                                                  "are: on the validation split the learned map did not beat it"
                                                  if chosen.get("map") == "rule" else ""))
    return out


def comparison_markdown(cmp: dict) -> str:
    """The full- vs reduced-resolution Q-hat comparison as a Markdown table."""
    from qguide.metrics import metric_or_default, table_metrics

    m = cmp.get("metric", "rmse")
    ci = cmp.get("table1_ci95")
    first = cmp["rows"][0] if cmp.get("rows") else {}
    cols = [c for c in cmp.get("metrics", table_metrics()) if c != m and c in first]
    spec = {c: metric_or_default(c) for c in [m, *cols]}
    fm = spec[m].format
    head = (f"| qhat_scale | {spec[m].header} (M) | " + " | ".join(spec[c].header for c in cols)
            + " | samples at the same pixel as full res. | distance to nearest full-res sample [px] | "
            "RGB2Q + resampling [ms/frame] | "
            f"M inside Table 1's 95% interval{f' [{fm(ci[0])}, {fm(ci[1])}]' if ci else ''} |")
    lines = [head, "|" + "---|" * (7 + len(cols) - 1)]
    for r in cmp["rows"]:
        lines.append(f"| {r['qhat_scale']:g} | {fm(r[m])} | " + " | ".join(spec[c].format(r[c]) for c in cols)
                     + f" | {r['overlap'] * 100:.1f}% | {r['distance_px']:.2f} | {r['rgb2q_ms']:.1f} | "
                     + ("yes" if r["inside"] else "NO") + " |")
    tail = (f"\n{cmp['frames']} {cmp['split']} frames, B = {cmp['budget']}, mean sample spacing "
            f"{cmp['spacing_px']:.1f} px; Table 1's mean {spec[m].header} of the importance row: "
            f"{fm(cmp['table1_mean'])}\n" if cmp.get("table1_mean") is not None else "")
    return "\n".join(lines) + "\n" + tail
