"""The run report: one self-contained HTML page (tables, figures, configuration, timings, versions).

Images are embedded as base64 data URIs so the page opens from disk anywhere; every string that
comes from data or configuration is HTML-escaped.
"""

from __future__ import annotations

import base64
import html
import json
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from qguide.core.atomic import read_json, write_text_atomic
from qguide.evaluate.protocol import columns_note, ordered, table_columns, table_comparisons
from qguide.metrics import headline_metrics, metric_or_default
from qguide.patterns.kinds import KINDS


def environment_info() -> dict[str, Any]:
    """Versions of qguide, Python and the numerical stack, and the CUDA device if any."""
    import numpy
    import scipy
    import skimage

    from qguide import __version__

    info = {"qguide": __version__, "python": platform.python_version(), "platform": platform.platform(),
            "numpy": numpy.__version__, "scipy": scipy.__version__, "scikit-image": skimage.__version__}
    try:
        import torch

        info["torch"] = torch.__version__
        info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    except ImportError:  # pragma: no cover
        pass
    return info


@dataclass
class ReportInputs:
    """Everything the report shows, gathered by the pipeline's ``report`` stage.

    Attributes
    ----------
    title : str
    table : dict
        Table 1 (``evaluate/table1.json``).
    layout : qguide.pipeline.layout.RunLayout
        Where the figures, ``sigma.json`` and ``fidelity.json`` are.
    stages : list of (name, state, seconds)
    skipped : dict
        Frames left out by the check stage, with their problem.
    config_toml : str
    random_patterns : int
        Random patterns per test frame.
    gofer : dict
        The gofer stage's record (``enabled``, times, ``K``, ``selection``), or empty.
    subtitle : str
        A bold line under the title (the data the run used).
    figures : list of (path, alt, caption)
        Figures drawn by the report stage itself (the metric-branch comparison, the training
        curves), shown after the evaluation's.
    """

    title: str
    table: dict
    layout: Any
    stages: list = field(default_factory=list)
    skipped: dict = field(default_factory=dict)
    config_toml: str = ""
    random_patterns: int = 0
    gofer: dict = field(default_factory=dict)
    subtitle: str = ""
    figures: list = field(default_factory=list)
    differences: list = field(default_factory=list)


def paper_differences(cfg) -> list[str]:
    """What this run's configuration adds to (or changes from) the paper's method, one line each.

    Parameters
    ----------
    cfg : qguide.core.config.Config
        The run's configuration.

    Returns
    -------
    list of str
        Empty for the ``paper`` preset with its defaults: the paper's method (Steps 1-5 as
        published: no pre-blur, networks trained from scratch, oracle patterns fed to
        DepthReconQ, Pix2PixHD as RGB2Q, no augmentation beyond flips). The extra Table 1 rows
        that qguide always adds (random in the valid region, image edges, the linear and
        DepthReconRand columns) are evaluation, not method, and are named in the captions.
    """
    from qguide.nets import model_kwargs

    out = []
    s, p, r = cfg.sampling, cfg.predictor, cfg.rgb2q
    if s.smoothing == "auto" or float(s.smoothing or 0) > 0:
        out.append(f"Q and Q-hat are blurred before Gaussian sampling (sampling.smoothing = {s.smoothing!r}); "
                   "the paper samples the maps as they are")
    if s.grid_fraction == "auto":
        out.append("the coarse grid's share of B is chosen with sigma on the validation split by M "
                   f"(sampling.grid_fraction = 'auto', from {s.search['grid_fraction']}); the paper fixes it at 0.05")
    elif float(s.grid_fraction) != 0.05:
        out.append(f"the coarse grid takes {float(s.grid_fraction):g} of B (sampling.grid_fraction); the paper's "
                   "share is 0.05")
    if s.sigma == "auto" and [float(v) for v in (s.search['sigma'] or [])] != [1.0, 2.0, 3.0]:
        out.append("sigma of Gaussian sampling is chosen on the validation split by M from a grid that scales with "
                   "the mean sample spacing (sampling.search.sigma); the reference swept {1, 2, 3} px")
    from qguide.predictors import is_learned

    learned = is_learned(p.name)
    if learned:
        try:
            prior = model_kwargs(p.name, p.size).get("prior", "none") if p.prior == "auto" else p.prior
        except Exception:  # noqa: BLE001 - a registered predictor without size presets
            prior = "none"
        if prior == "linear":
            out.append(f"P ({p.name} '{p.size}') predicts a bounded relative correction of the linear interpolation "
                       "of the samples, starting at interpolation exactly; the paper's P is the plain network")
        elif prior == "pyramid":
            out.append(f"P ({p.name} '{p.size}') corrects a pyramid hole filling of the samples")
        if p.size != "paper":
            out.append(f"P is the small '{p.size}' size of {p.name}, not the paper's")
        if cfg["train.recon_finetune.from_rand"]:
            out.append("DepthReconGrid / SP / Q start from DepthReconRand's weights (train.recon_finetune.from_rand); "
                       "the paper trains each from scratch")
        if cfg["train.recon_branch.warm_start"] and len(list(dict.fromkeys([s.metric, *cfg.evaluation.metrics]))) > 1:
            n = cfg["train.recon_branch.epochs"]
            out.append(f"the networks of the further metric branches train {n} epochs with "
                       "their own M, DepthReconRand, DepthReconGrid and DepthReconSP from the first branch's "
                       "network of their kind, the importance networks from the branch's DepthReconRand "
                       "(train.recon_branch.warm_start); the paper trains them separately")
        if p.train_oracle:
            out.append("the oracle row has its own network trained on oracle patterns (predictor.train_oracle); the "
                       "paper feeds oracle patterns to DepthReconQ")
        aug = [n for n, on in (("zoom + crop", cfg["train.recon.scale_aug"] > 1),
                               ("colour jitter", cfg["train.recon.colour_aug"] > 0)) if on]
        if aug:
            out.append(f"depth-completion training augments the frames: {', '.join(aug)} "
                       "(train.recon.scale_aug, train.recon.colour_aug)")
    if r.name != "pix2pixhd":
        out.append(f"RGB2Q is the '{r.name}' translator; the paper's is Pix2PixHD")
    elif r.size != "paper":
        out.append(f"RGB2Q is Pix2PixHD at the small '{r.size}' size")
    if r.name == "pix2pixhd" and not cfg["train.rgb2q.adversarial"]:
        out.append("RGB2Q's generator is trained as a plain L1 regression onto Q (train.rgb2q.adversarial = false), "
                   "without Pix2PixHD's discriminators")
    if cfg["train.rgb2q_branch.warm_start"] and len(list(dict.fromkeys([s.metric, *cfg.evaluation.metrics]))) > 1:
        out.append("the translators of the further metric branches retrain on their branch's own Q maps from the "
                   f"first branch's (train.rgb2q_branch.warm_start): RGB2Q {cfg['train.rgb2q_branch.epochs']} epochs "
                   f"(train.rgb2q_branch), the two-pass translator {cfg['train.rgbd2q_branch.epochs']} "
                   "(train.rgbd2q_branch); the paper trains RGB2Q for each M from scratch")
    return out


CSS = """
*,*::before,*::after{box-sizing:border-box}
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1100px;margin:1.5em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em} h2{border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:1.6em}
h1,h2,h3,p,figcaption,li{overflow-wrap:anywhere}
.scroll{max-width:100%;overflow-x:auto;margin:.6em 0}
table{border-collapse:collapse;font-size:.92em} th,td{border:1px solid #ccc;padding:.3em .6em;
text-align:right} td{white-space:nowrap} th{background:#f3f3f3;vertical-align:bottom}
td:first-child,th:first-child{text-align:left}
tr.ours td{background:#fff2f0;font-weight:600}
figure{margin:1.2em 0} img{display:block;max-width:100%;height:auto;border:1px solid #eee}
figcaption{margin-top:.3em}
code,pre{background:#f6f6f6;border-radius:3px} pre{padding:.6em;overflow-x:auto;font-size:.85em;max-width:100%}
.muted{color:#666;font-size:.9em} .warn{background:#fff7e0;border-left:4px solid #e0a000;padding:.3em .6em}
"""


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _img(path: Path, alt: str, caption: str | None = None) -> str:
    """A figure embedded as a data URI (nothing when the file is missing); ``caption`` defaults
    to ``alt``."""
    if not path.is_file():
        return ""
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return (f'<figure><img alt="{_e(alt)}" src="data:image/png;base64,{data}">'
            f'<figcaption class="muted">{_e(caption or alt)}</figcaption></figure>')


def _scroll(table_html: str) -> str:
    """A table in a horizontally scrollable box: a wide table never widens the page."""
    return f"<div class='scroll'>{table_html}</div>"


def _table1_html(table: dict, metrics: list[str] | None = None) -> str:
    """Table 1 as HTML: the columns and comparisons of :func:`qguide.evaluate.protocol.table_markdown`."""
    metrics = table_columns(table) if metrics is None else list(metrics)
    spec = {m: metric_or_default(m) for m in metrics}
    shown = table_comparisons(table, metrics)
    m0 = metrics[0]
    lin = table.get("linear_column", {}).get("patterns", {})
    rows = ["<table id='table1'><thead><tr><th>pattern</th>"
            + "".join(f"<th>{_e(spec[m].header)}</th><th>95% CI</th>" for m in metrics)
            + "".join(f"<th>{_e(spec[m].header)} vs random</th>" for m in shown)
            + "".join(f"<th>importance wins ({_e(spec[m].header)})</th>" for m in shown)
            + (f"<th>linear interp., same samples ({_e(spec[m0].header)})</th><th>network vs linear</th>"
               if lin else "") + "</tr></thead><tbody>"]
    for p in ordered(table["patterns"]):
        v = table["patterns"][p]
        cls = " class='ours'" if p in KINDS and KINDS[p].ours else ""
        cells = "".join(f"<td>{spec[m].format(v[m])}</td><td>[{spec[m].format(table['ci95'][p][m][0])}, "
                        f"{spec[m].format(table['ci95'][p][m][1])}]</td>" for m in metrics)
        rel = table.get("relative_to_random", {}).get(p, {m: float("nan") for m in metrics})
        wins = table.get("win_rate", {}).get(p, {})
        cells += "".join(f"<td>{rel.get(m, float('nan')) * 100:+.1f}%</td>" for m in shown)
        cells += "".join(f"<td>{'-' if wins.get(m) is None else f'{wins[m] * 100:.0f}%'}</td>" for m in shown)
        rows.append(f"<tr{cls}><td>{_e(KINDS[p].label if p in KINDS else p)}</td>{cells}"
                    + (_linear_cells(v[m0], lin.get(p, {}).get(m0), spec[m0].format) if lin else "") + "</tr>")
    rows.append("</tbody></table>")
    return _scroll("".join(rows))


def column_captions(table: dict) -> str:
    """What each Table 1 column measures, from the metrics' own captions.

    For example ``"RMSE: root mean squared error ... (Eq. 2); REL: ..."``.
    """
    return "; ".join(f"{metric_or_default(m).header}: {metric_or_default(m).caption}"
                     for m in table_columns(table)) + "."


def _sampling_text(chosen: dict, kind: str | None = None) -> str:
    """``sigma 2.4 px, blur 0 px, grid share 0.3`` of a chosen sampling record (a two-pass
    ``kind``'s share is its first pass's: ``first-pass share 0.5``)."""
    two_pass = kind in KINDS and KINDS[kind].two_pass
    rule = ", the rule's map (the learned one did not beat it on validation)" if chosen.get("map") == "rule" else ""
    return (f"sigma {chosen['sigma']:g} px, blur {chosen.get('smoothing', 0.0):g} px, "
            f"{'first-pass' if two_pass else 'grid'} share {chosen.get('grid_fraction', 0.05):g}{rule}")


def _chosen_sampling(table: dict, lay, sig: dict, skinds) -> str:
    """The chosen sampling of every importance kind of the run: those of ``sigma/sigma.json``
    (``skinds``), then those whose map needs a translator (``twopass``: stage ``sigma_rgbd2q``)."""
    chosen = {k: sig[k] for k in skinds}
    for name, k in KINDS.items():
        path = lay.sigma_file_of(name) if k.learned_map else None
        if path is not None and name in table.get("patterns", {}) and path.is_file():
            rec = read_json(path).get(name)
            if isinstance(rec, dict) and "sigma" in rec:
                chosen[name] = rec
    return "; ".join(f"{_e(KINDS[k].short if k in KINDS else k)}: <b>{_sampling_text(v, k)}</b>"
                     for k, v in chosen.items())


def report_warnings(table: dict, sigma: dict) -> list[str]:
    """What a careful reader should know before trusting the table: too few test frames for the
    intervals to mean anything, a sigma or blur chosen at the edge of its search grid."""
    out = []
    n = int(table.get("frames", 0))
    if n < 5:
        out.append(f"only {n} test frame{'s' if n != 1 else ''}: the 95% intervals and win rates rest on too few "
                   "frames to mean much (use more test frames)")
    sweep = sigma.get("sweep") or []
    if sweep:
        sig_grid = sorted({r["sigma"] for r in sweep})
        blur_grid = sorted({r["smoothing"] for r in sweep})
        share_grid = sorted({r.get("grid_fraction", 0.05) for r in sweep})
        for k in sigma.get("kinds") or []:
            ch = sigma.get(k, {})
            if len(sig_grid) > 1 and ch.get("sigma") in (sig_grid[0], sig_grid[-1]):
                out.append(f"{k}: sigma {ch['sigma']:g} px is at the edge of the searched grid "
                           f"({', '.join(f'{x:g}' for x in sig_grid)}); the best value may lie outside it "
                           "(sampling.search.sigma)")
            if len(share_grid) > 1 and ch.get("grid_fraction") == share_grid[-1]:
                out.append(f"{k}: grid share {ch['grid_fraction']:g} is the largest searched "
                           f"({', '.join(f'{x:g}' for x in share_grid)}); the best value may lie above it "
                           "(sampling.search.grid_fraction)")
            if len(blur_grid) > 1 and ch.get("smoothing") == blur_grid[-1] and blur_grid[-1] > 0:
                out.append(f"{k}: blur {ch['smoothing']:g} px is the largest searched "
                           "(sampling.search.smoothing)")
    return out


def _linear_cells(own: float, linear: float | None, fmt=lambda v: f"{v:.4f}") -> str:
    if linear is None:
        return "<td>-</td><td>-</td>"
    return f"<td>{fmt(linear)}</td><td>{(own / linear - 1) * 100:+.1f}%</td>"


def _simple_table(rows: list[list], head: list[str]) -> str:
    h = "".join(f"<th>{_e(x)}</th>" for x in head)
    body = "".join("<tr>" + "".join(f"<td>{_e(x)}</td>" for x in r) + "</tr>" for r in rows)
    return _scroll(f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>")


def reconstructed_by(table: dict) -> str:
    """How Table 1's patterns were reconstructed: by the network trained on each pattern type,
    or by the untrained P."""
    if table.get("learned", bool(table.get("linear_column"))):
        return "each pattern reconstructed by the network trained on that pattern type"
    return f"every pattern reconstructed by {table['predictor']} (no training)"


def _h(metric: str) -> str:
    """The column header of ``metric`` (``"RMSE"``)."""
    return metric_or_default(metric).header


def _q_term(metric: str) -> str:
    from qguide.evaluate.figures import q_label

    return q_label(metric).replace("Q: expected ", "")


def _frames_word(frames) -> str:
    return "frames" if len(frames) > 1 else "frame"


def _fmt_list(xs) -> str:
    xs = [str(x) for x in xs]
    return xs[0] if len(xs) == 1 else ", ".join(xs[:-1]) + " and " + xs[-1]


def figure_captions(table: dict, qmap_info: dict | None = None) -> dict[str, tuple[str, str]]:
    """``name -> (alt, caption)`` of the evaluation's figures (``evaluate/fig_<name>.png``): what
    each shows, for this run's metric M and predictor P."""
    m = _h(table.get("metric", "rmse"))
    learned = table.get("learned", bool(table.get("linear_column")))
    p_sweep = "DepthReconRand" if learned else str(table["predictor"])
    fed = reconstructed_by(table)
    caps = {
        "scatter": ("Per-frame error of every pattern (paper Fig. 5)",
                    f"Per-frame {_fmt_list(_h(x) for x in headline_metrics(table_columns(table)))} of every "
                    f"pattern (paper Fig. 5), {fed}; test frames sorted by the random pattern's error."),
        "qualitative": ("Patterns and reconstructions (paper Fig. 6)",
                        f"Patterns on RGB (red markers) above their reconstructions (paper Fig. 6), {fed}; panel "
                        f"titles give the frame's {m}; depth colour bar in metres, grey = no ground truth."),
        "q": ("True Q and Q-hat for test frames (paper Fig. 4 style)",
              f"True Q (Algorithm 1 with P = {p_sweep}) and Q-hat (RGB2Q from "
              f"RGB alone) for test frames, M = {m}: expected {_q_term(table.get('metric', 'rmse'))} per pixel, "
              "drawn on a power scale (Q^0.25) for viewing, colour bar in true values; grey: no valid ground truth "
              "(0 < y <= DT), where Q is 0 by definition."),
        "sigma": ("Sigma sweep on the validation split",
                  f"Sigma sweep on the validation split: validation {m} of the Gaussian-sampling patterns, "
                  f"reconstructed by {p_sweep}."),
    }
    if qmap_info:
        caps["qmaps_bpm"] = ("Q maps over budget B, predictor P and error measure M",
                             qmap_comparison_caption(qmap_info))
    return caps


def qmap_comparison_caption(info: dict) -> str:
    """Caption of the Q-map comparison over B, P and M (``evaluate/qmaps_bpm.json``)."""
    h, w = info["frame_shape"]
    bs = _fmt_list(f"B = {b} ({100 * b / (h * w):.2g}%)" for b in info["budgets"])
    ms = _fmt_list(f"{_h(x)} (q = {_q_term(x)})" for x in info["metrics"])
    ps = _fmt_list(f"{p} (this run's trained network)" if p in info.get("trained", []) else p
                   for p in info["predictors"])
    frames = _fmt_list(info["frames"])
    region = "inside 0 < y <= DT" if info.get("region", "valid") == "valid" else "over the whole frame"
    return (f"Q maps for different B, P and M (the paper's comparison), computed for this report with Algorithm 1 "
            f"(J = {info['J']} random patterns per map, drawn {region}) on test {_frames_word(info['frames'])} "
            f"{frames}: budgets {bs}; predictors {ps}; error measures {ms}. At one budget every P and M sees the "
            "same random patterns. Each column shares a colour scale (power scale Q^0.25 for viewing, colour bar "
            "in true values), so brighter means harder to reconstruct for that P and M; grey: no valid ground truth.")


def metric_comparison_caption(branches, frames, budget: int, sigmas: dict) -> str:
    """Caption of the Q-hat / importance-pattern comparison across metric branches."""
    per = _fmt_list(f"M = {_h(b)} ({_sampling_text(sigmas[b])})"
                    if sigmas.get(b, {}).get("sigma") is not None else f"M = {_h(b)}" for b in branches)
    return (f"Q-hat and the importance pattern for {_fmt_list(f'M = {_h(b)}' for b in branches)} side by side "
            f"(the paper's comparison of Q-hat and s* across error measures), test {_frames_word(frames)} "
            f"{_fmt_list(frames)}: each branch's own RGB2Q predicts Q-hat from RGB, and Gaussian sampling with the "
            f"sigma (blur, grid share) chosen for that branch places B = {budget} samples: {per}. Q-hat colour bars in the unit of "
            "each metric's q (power scale Q^0.25).")


def two_pass_caption(kinds, frames, budget: int, depth_threshold: float) -> str:
    """Caption of the two-pass figure: what each of its four panels shows."""
    from qguide.patterns.kinds import KINDS

    named = _fmt_list(f"{KINDS[k].label if k in KINDS else k}" for k in kinds)
    return (f"The two passes of {named}, test {_frames_word(frames)} {_fmt_list(frames)}. Left to right: the first "
            f"pass, the coarse grid of the kind's share of B = {budget}, measured before anything else; the depth "
            f"it returned (nothing beyond DT = {depth_threshold:g} m), interpolated, which is all the second pass "
            "knows of the frame's depth; the map the second pass samples, made from that depth (and, for a learned "
            "kind, from the RGB image), after its pre-blur, drawn on a power scale relative to its 99.5th "
            "percentile; the full pattern: the first pass (white) and the samples Gaussian sampling placed on the "
            "map (red), exactly B together.")


def training_caption(curves) -> str:
    """Caption of the training curves: which networks trained, from which log files."""
    fams: dict[str, list[str]] = {}
    for c in curves:
        fams.setdefault(c.family, []).append(c.label)
    what = "; ".join(f"{fam}: {_fmt_list(labels)}" for fam, labels in fams.items())
    return (f"Training curves from each training folder's log.csv: the mean training loss and the validation "
            f"metric per epoch ({what}). With train.base.tensorboard = true and the tensorboard "
            "package installed, the same curves are also written as TensorBoard event files in each folder's tb/.")


def _table1_section(table: dict, inp: ReportInputs, learned: bool) -> list[str]:
    """The report's Table 1: how it was made, what each column measures (the metrics' captions,
    :func:`column_captions`), which branch each column comes from, and the tables."""
    fed = ("each pattern fed to the network trained on that pattern type" if learned else
           f"every pattern reconstructed by {_e(table['predictor'])} (no training)")
    parts = ["<h2>Table 1: reconstruction error per sampling pattern</h2>",
             "<p class='muted'>Mean over test frames (random rows: mean of the per-frame means of "
             f"{_e(inp.random_patterns)} patterns), {fed}; 95% bootstrap confidence intervals over frames; "
             "win rate = share of test frames where the importance pattern has the lower error, per column.</p>",
             f"<p class='muted' id='columns'>{_e(column_captions(table))}</p>",
             f"<p>{_e(columns_note(table))}</p>"]
    if inp.differences:
        parts.append("<p><b>This run's method differs from the paper's:</b></p><ul>"
                     + "".join(f"<li>{_e(d)}</li>" for d in inp.differences) + "</ul>")
    else:
        parts.append("<p><b>This run is the paper's method</b> (no qguide addition switched on).</p>")
    parts.append(_table1_html(table))
    if table.get("depthreconrand_column") and learned:
        parts.append("<h3>Every pattern fed to DepthReconRand</h3>")
        parts.append(_table1_html({"relative_to_random": {}, **table["depthreconrand_column"], "win_rate": {}}))
    return parts


def write_report(path: str | Path, inp: ReportInputs) -> Path:
    """Write the self-contained HTML report of a run to ``path``; return ``path``."""
    table, lay = inp.table, inp.layout
    parts = [f"<!doctype html><html lang='en'><head><meta charset='utf-8'>"
             f"<meta name='viewport' content='width=device-width,initial-scale=1'>"
             f"<title>qguide report: {_e(inp.title)}</title><style>{CSS}</style></head><body>"]
    parts.append(f"<h1>qguide report: {_e(inp.title)}</h1>")
    if inp.subtitle:
        parts.append(f"<p><b>{_e(inp.subtitle)}</b></p>")
    h, w = table["frame_shape"]
    parts.append(f"<p class='muted'>RGB-guided adaptive depth sampling (Tcenov &amp; Gilboa, CVPR 2022). "
                 f"{table['frames']} test frames of {w}x{h} px, budget B = {table['budget']} samples "
                 f"({100 * table['budget'] / (w * h):.2f}% of the frame), DT = {table['depth_threshold']:g} m, "
                 f"metric M = {_e(', '.join(_h(c) for c in dict.fromkeys((table.get('columns') or {'m': table['metric']}).values())))}, predictor P = {_e(table['predictor'])}, "
                 f"Gaussian sampling: Q-hat {_sampling_text(table['sampling']['importance'])}; true Q "
                 f"{_sampling_text(table['sampling']['oracle'])}. Generated {_e(time.strftime('%Y-%m-%d %H:%M:%S'))}.</p>")
    for w_ in report_warnings(table, read_json(lay.sigma_file) if lay.sigma_file.is_file() else {}):
        parts.append(f"<p class='warn'>&#9888; {_e(w_)}</p>")
    learned = bool(table.get("learned", bool(table.get("linear_column"))))
    parts += _table1_section(table, inp, learned)
    parts += _fidelity_section(table, lay)
    parts += _gofer_section(inp.gofer)
    parts += _sigma_section(table, lay, learned)
    parts += _figures_section(table, inp)
    parts.append("<h2>Stages</h2>")
    rows = [[name, state, f"{el:.1f}"] for name, state, el in inp.stages]
    parts.append(_simple_table(rows, ["stage", "status", "seconds"]))
    skipped = inp.skipped
    parts.append("<h3>Skipped frames</h3>")
    if skipped:
        parts.append(_simple_table([[k, v] for k, v in skipped.items()], ["frame", "problem"]))
    else:
        parts.append("<p class='muted'>None: every frame passed the check stage.</p>")
    parts.append("<h2>Configuration</h2>")
    parts.append(f"<pre>{_e(inp.config_toml)}</pre>")
    parts.append("<h2>Versions</h2>")
    parts.append(f"<pre>{_e(json.dumps(environment_info(), indent=2))}</pre>")
    parts.append("</body></html>")
    path = Path(path)
    write_text_atomic(path, "\n".join(parts))
    return path


def _fidelity_section(table: dict, lay) -> list[str]:
    """The Q-hat fidelity section (when the run recorded it): correlations and the share of the oracle gain kept."""
    parts: list[str] = []
    fid_path = lay.fidelity_file
    if fid_path.is_file():
        import numpy as np

        fid = read_json(fid_path)
        rows = [[sp, len(v), f"{np.nanmean([r['pearson'] for r in v]):.3f}",
                 f"{np.nanmean([r['spearman'] for r in v]):.3f}"] for sp, v in fid.items()]
        parts.append("<h2>Q-hat fidelity (RGB2Q vs true Q)</h2>")
        parts.append(_simple_table(rows, ["split", "frames", "mean Pearson", "mean Spearman"]))
        t = table["patterns"]
        if all(k in t for k in ("random", "importance", "oracle")):
            m = table["metric"]
            gain_o = t["random"][m] - t["oracle"][m]
            kept = (t["random"][m] - t["importance"][m]) / gain_o if gain_o else float("nan")
            parts.append(f"<p>The Q-hat pattern keeps {kept * 100:.0f}% of the oracle pattern's "
                         f"{_e(_h(m))} gain over random.</p>")
    return parts


def _gofer_section(gof: dict) -> list[str]:
    """The cost of Gofer et al.'s closed-loop baseline (when the run trained it)."""
    parts: list[str] = []
    if gof.get("enabled"):
        parts.append("<h2>Gofer et al. 2021: cost</h2>")
        parts.append(f"<p>Ensemble of {gof['members']} networks trained in {gof['ensemble_seconds']:.0f} s, "
                     f"closed-loop patterns ({_e(gof.get('K', '?'))} phases, {_e(gof.get('selection', '?'))} selection) for "
                     f"every frame in {gof['pattern_seconds']:.0f} s, final network in {gof['final_seconds']:.0f} s. "
                     "Unlike the importance pattern it needs the depths measured in earlier phases of the same "
                     "frame, so it cannot plan a frame's pattern before the sensor scans it.</p>")
    return parts


def _sigma_section(table: dict, lay, learned: bool) -> list[str]:
    """The sigma and blur of Gaussian sampling: the validation sweep and the choice, or the fixed values."""
    parts: list[str] = []
    sig = read_json(lay.sigma_file)
    p_sweep = "DepthReconRand" if learned else str(table["predictor"])
    parts.append("<h2>Sigma and blur of Gaussian sampling</h2>")
    skinds = sig.get("kinds") or [k for k in ("importance", "oracle") if k in sig]
    if sig.get("sweep") or sig.get("sweep_shares"):  # two-pass kinds sweep shares of their own ("-": not swept)
        rows = [[f"{r['sigma']:g}", f"{r['smoothing']:g}", f"{r.get('grid_fraction', 0.05):g}"]
                + [f"{r[k]:.4f}" if k in r else "-" for k in skinds]
                for r in list(sig.get("sweep") or []) + list(sig.get("sweep_shares") or [])]
        chosen = _chosen_sampling(table, lay, sig, skinds)
        parts.append(f"<p>Chosen on the validation split by {_e(_h(sig['metric']))} with {_e(p_sweep)} "
                     f"(mean sample spacing {sig['spacing']:.1f} px; random patterns give {sig['random']:.4f}): "
                     f"{chosen}. Blur 0 is the paper's method.</p>")
        parts.append(_simple_table(rows, ["sigma [px]", "blur [px]", "grid share"]
                                   + [KINDS[k].short if k in KINDS else k for k in skinds]))
    else:
        k0 = skinds[0]
        parts.append(f"<p>Fixed by the configuration: {_sampling_text(sig[k0])}.</p>")
    return parts


def _figures_section(table: dict, inp: ReportInputs) -> list[str]:
    """The figures: the evaluation's, the caller's, and the sigma sweep's."""
    lay = inp.layout
    parts: list[str] = []
    parts.append("<h2>Figures</h2>")
    qinfo_path = lay.evaluate_dir / "qmaps_bpm.json"  # the Q-map comparison's record (evaluate stage)
    caps = figure_captions(table, read_json(qinfo_path) if qinfo_path.is_file() else None)
    for name in ("scatter", "qualitative", "q", "qmaps_bpm"):
        if name in caps:
            parts.append(_img(lay.figure(name), *caps[name]))
    for fig_path, alt, caption in inp.figures:
        parts.append(_img(Path(fig_path), alt, caption))
    parts.append(_img(lay.figure("sigma"), *caps["sigma"]))
    return parts
