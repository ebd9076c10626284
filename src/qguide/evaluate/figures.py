"""Figures of a run: per-frame scatter (paper Fig. 5), qualitative crops (Fig. 6), Q vs Q-hat
(Fig. 4 style), the Q-map comparison over B, P and M, Q-hat and patterns per error measure, the
sigma sweep and the training curves. Each takes arrays and tables (no run folder) and writes one
PNG atomically; labels and colours come from the pattern-kind registry.

Every figure is drawn for the report's column (1100 CSS px): at most :data:`WIDTH` inches wide
at :data:`DPI`, so the report shows it at its natural size, where one point of text is one CSS
point; text is at least 10 pt. Depth maps carry a colour bar in metres, Q and Q-hat maps one in
the unit of the metric's pointwise error q (:func:`q_label`), drawn on a power scale
(``Q**0.25``) for viewing with the bar labelled in true values. Sample markers scale with the
panel and the budget (:func:`marker_size`) and have a contrasting edge. Figures are
deterministic: the same inputs give the same PNG bytes.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from qguide.core.atomic import atomic_path
from qguide.metrics import metric_or_default
from qguide.patterns.kinds import KINDS

#: dots per inch of the PNGs: at the natural size in a browser (96 CSS px per inch) one point
#: of matplotlib text is one CSS point
DPI = 96
#: widest figure in inches: 1056 px, inside the report's 1100 px column
WIDTH = 11.0
#: smallest text (ticks, legends, colour-bar labels) and panel titles, in points
FONT, TITLE = 10.0, 11.0
RC = {"font.size": FONT, "axes.titlesize": TITLE, "axes.labelsize": FONT, "xtick.labelsize": FONT,
      "ytick.labelsize": FONT, "legend.fontsize": FONT, "legend.title_fontsize": FONT,
      "figure.titlesize": 12.0, "figure.dpi": DPI, "savefig.dpi": DPI}
#: display gamma of Q and Q-hat maps (the paper's targets are Q**0.25 too)
Q_GAMMA = 0.25
#: sample markers: red with a white edge, readable on dark and bright RGB
MARK_FACE, MARK_EDGE = "#ff1f1f", "white"



def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _styled(fn):
    """Draw ``fn``'s figure under :data:`RC` (fonts are fixed when an artist is made)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with _plt().rc_context(RC):
            return fn(*args, **kwargs)

    return wrapper


def _save(fig, path):
    import warnings

    plt = _plt()
    with atomic_path(path) as tmp, warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Glyph .* missing from font")  # frame names in any script
        fig.savefig(tmp, format="png", dpi=DPI, bbox_inches="tight", pad_inches=0.05,
                    metadata={"Software": None})
    plt.close(fig)


def _label(kind: str) -> str:
    return KINDS[kind].label if kind in KINDS else kind


def _short(kind: str) -> str:
    return KINDS[kind].short if kind in KINDS else kind


def _header(metric: str) -> str:
    return metric_or_default(metric).header


def _colour(kind: str) -> str:
    return KINDS[kind].colour if kind in KINDS else "tab:olive"


# ------------------------------------------------------------------ units and scales
def q_label(metric: str) -> str:
    """Colour-bar label of a Q (or Q-hat) map of ``metric``: what q is, with its unit (the
    metric's :meth:`~qguide.metrics.Metric.q_label`).

    Examples
    --------
    >>> q_label("rmse")
    'Q: expected squared error [m²]'
    >>> q_label("rel")
    'Q: expected relative error |y − ŷ|/y'
    """
    return metric_or_default(metric).q_label()


def metric_label(metric: str, value: float | None = None) -> str:
    """``"RMSE [m]"`` (axis label), or ``"RMSE 1.23 m"`` with a value (:meth:`~qguide.metrics.Metric.label`)."""
    return metric_or_default(metric).label(value)


def robust_max(arrays: Sequence[np.ndarray], percentile: float = 99.5) -> float:
    """Top of a shared colour scale: the ``percentile`` of the positive finite values of all
    ``arrays`` (1.0 when there are none)."""
    vals = [a[np.isfinite(a) & (a > 0)] for a in (np.asarray(x, dtype=np.float64) for x in arrays)]
    vals = np.concatenate(vals) if vals else np.zeros(0)
    if vals.size == 0:
        return 1.0
    v = float(np.percentile(vals, percentile))
    return v if v > 0 else float(vals.max())


def depth_max(depth: np.ndarray) -> float:
    """Top of a depth colour scale: the 98th percentile of the measured depths (1.0 without any)."""
    d = np.asarray(depth, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    return float(np.percentile(d[ok], 98)) if ok.any() else 1.0


def marker_size(shape: tuple[int, int], n: int, panel_width: float) -> float:
    """Diameter in points of a sample marker on a panel ``panel_width`` inches wide.

    Half the mean spacing of ``n`` samples spread over a frame of ``shape``, at the panel's
    scale, kept between 1.5 pt (visible at the report's size) and 6 pt (sparse patterns on small
    frames).

    Examples
    --------
    >>> round(marker_size((760, 1280), 9728, 2.5), 2)  # the paper's frame: the 1.5 pt floor
    1.5
    >>> marker_size((48, 64), 61, 2.5)  # a tiny frame: the 6 pt ceiling
    6.0
    """
    h, w = (int(s) for s in shape)
    spacing_px = math.sqrt(h * w / max(int(n), 1))
    pt_per_px = panel_width * 72.0 / max(w, 1)
    return float(np.clip(0.5 * spacing_px * pt_per_px, 1.5, 6.0))


def _q_norm(vmax: float):
    from matplotlib.colors import PowerNorm

    return PowerNorm(Q_GAMMA, vmin=0.0, vmax=max(float(vmax), 1e-12))


def q_ticks(vmax: float, n: int = 4) -> list[float]:
    """Colour-bar ticks of a Q map on the :data:`Q_GAMMA` power scale: evenly spaced where the
    colours are (``vmax * (k / n) ** (1 / gamma)``), each rounded to 2 significant digits.

    Examples
    --------
    >>> q_ticks(2000.0)
    [0.0, 7.8, 120.0, 630.0, 2000.0]
    """
    out = []
    for k in range(n + 1):
        t = float(vmax) * (k / n) ** (1.0 / Q_GAMMA)
        out.append(0.0 if t <= 0 else float(f"{t:.2g}"))
    return list(dict.fromkeys(out))


def _depth_cmap():
    import matplotlib

    return matplotlib.colormaps["turbo"].with_extremes(bad="#404040")  # grey: no measurement


def _bare(ax) -> None:
    """An image panel: no ticks (pixel coordinates mean nothing here), no frame."""
    ax.set_xticks([])
    ax.set_yticks([])
    for s in ax.spines.values():
        s.set_visible(False)


def _show_rgb(ax, rgb, title: str | None = None, dim: float = 1.0):
    ax.imshow(np.asarray(rgb, dtype=np.float64) / 255.0 * dim)
    _bare(ax)
    if title:
        ax.set_title(title)


def _show_depth(ax, depth, vmax: float, title: str | None = None):
    d = np.ma.masked_where(~(np.asarray(depth) > 0), depth)
    im = ax.imshow(d, cmap=_depth_cmap(), vmin=0.0, vmax=vmax)
    _bare(ax)
    if title:
        ax.set_title(title)
    return im


def _q_cmap():
    import matplotlib

    return matplotlib.colormaps["magma"].with_extremes(bad="#7f7f7f")  # grey: no valid ground truth (Q = 0)


def _show_q(ax, q, norm, title: str | None = None, valid: np.ndarray | None = None):
    """A Q or Q-hat map; pixels outside ``valid`` (if given) are grey."""
    q = np.asarray(q, dtype=np.float64)
    if valid is not None:
        q = np.ma.masked_where(~np.asarray(valid, dtype=bool), q)
    im = ax.imshow(q, cmap=_q_cmap(), norm=norm)
    _bare(ax)
    if title:
        ax.set_title(title)
    return im


def _show_pattern(ax, rgb, mask, panel_width: float, title: str | None = None):
    """The pattern's samples as markers over the dimmed RGB image."""
    _show_rgb(ax, rgb, title, dim=0.6)
    yy, xx = np.nonzero(mask)
    d = marker_size(np.shape(mask), len(yy), panel_width)
    ax.scatter(xx, yy, s=d * d, c=MARK_FACE, edgecolors=MARK_EDGE, linewidths=max(0.3, 0.15 * d), marker="o")
    h, w = np.shape(mask)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)


def _colourbar(fig, im, axes, label: str, location: str = "right"):
    cb = fig.colorbar(im, ax=axes, location=location, shrink=0.9, fraction=0.05, pad=0.02)
    cb.set_label(label)
    norm = im.norm
    if getattr(norm, "gamma", None) is not None:  # a Q map: ticks evenly spaced in colour
        cb.set_ticks(q_ticks(norm.vmax))
        cb.ax.minorticks_off()
    cb.ax.tick_params(labelsize=FONT)
    return cb


def _image_height(shape, panel_width: float) -> float:
    h, w = (int(s) for s in shape)
    return panel_width * h / max(w, 1)


# ------------------------------------------------------------------ the figures
@_styled
def scatter_figure(rows: list[dict], path, kinds: Sequence[str], metrics: Sequence[str] | None = None) -> None:
    """Per-frame error of every pattern kind, frames sorted by the random pattern's error (Fig. 5);
    one panel per metric, by default the headline pair of the rows' metrics (RMSE and REL,
    :func:`qguide.metrics.headline_metrics`)."""
    from qguide.metrics import headline_metrics, table_metrics

    plt = _plt()
    own = [r for r in rows if r["network"] == "own"]
    if metrics is None:
        metrics = headline_metrics([m for m in table_metrics() if own and m in own[0]])
    frames = sorted({r["frame"] for r in own})
    by = {(r["pattern"], r["frame"]): r for r in own}
    order = sorted(frames, key=lambda f: by.get(("random", f), {}).get(metrics[0], 0))
    fig, axes = plt.subplots(1, len(metrics), figsize=(min(WIDTH, 5.5 * len(metrics)), 4.2), layout="constrained")
    for ax, m in zip(np.atleast_1d(axes), metrics):
        for p in kinds:
            ys = [by[(p, f)][m] for f in order if (p, f) in by]
            if ys:
                ax.plot(range(len(ys)), ys, "o", ms=5, color=_colour(p), label=_label(p), alpha=0.85,
                        markeredgecolor="white", markeredgewidth=0.4)
        ax.set_xlim(-0.5, max(len(order), 1) - 0.5)
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.set_xlabel("test frame (sorted by random-pattern error)")
        ax.set_ylabel(metric_label(m))
        ax.set_title(f"per-frame {_header(m)}")
    handles, labels = np.atleast_1d(axes)[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=min(4, len(labels)))
    _save(fig, path)


@dataclass
class FramePanel:
    """One test frame of the qualitative figure: its masks and reconstructions per kind."""

    frame: object  # qguide.data.Frame
    masks: dict = field(default_factory=dict)
    predictions: dict = field(default_factory=dict)
    errors: dict = field(default_factory=dict)


@_styled
def qualitative_figure(panels: Sequence[FramePanel], path, metric: str = "rmse", ncols: int = 4) -> None:
    """Per test frame: RGB and the ground truth, then per kind the pattern on RGB above its
    reconstruction, with the frame's error ``metric`` in the title (Fig. 6).

    Columns wrap after ``ncols`` panels; each frame's depth maps share one colour bar in metres.
    """
    plt = _plt()
    kinds = list(panels[0].masks) if panels else []
    items = [None] + kinds  # None: RGB / ground truth
    ncols = max(1, min(int(ncols), len(items)))
    chunks = [items[i:i + ncols] for i in range(0, len(items), ncols)]
    shape = panels[0].frame.shape if panels else (1, 1)
    pw = (WIDTH - 1.0) / ncols
    row_h = _image_height(shape, pw) + 0.75
    fig = plt.figure(figsize=(WIDTH, max(1, len(panels)) * (2 * len(chunks) * row_h + 0.4)), layout="constrained")
    subs = np.atleast_1d(fig.subfigures(max(1, len(panels)), 1))
    for sf, pan in zip(subs, panels):
        f = pan.frame
        vmax = depth_max(f.depth)
        sf.suptitle(f"test frame {f.name}")
        axes = sf.subplots(2 * len(chunks), ncols, squeeze=False)
        depth_axes, im = [], None
        for c_i, chunk in enumerate(chunks):
            top, bottom = axes[2 * c_i], axes[2 * c_i + 1]
            for j in range(ncols):
                if j >= len(chunk):
                    top[j].axis("off")
                    bottom[j].axis("off")
                    continue
                k = chunk[j]
                if k is None:
                    _show_rgb(top[j], f.rgb, "RGB\n ")
                    im = _show_depth(bottom[j], f.depth, vmax, "ground truth\n ")
                else:
                    _show_pattern(top[j], f.rgb, pan.masks[k], pw, f"{_short(k)}\n{int(pan.masks[k].sum())} samples")
                    im = _show_depth(bottom[j], pan.predictions[k], vmax,
                                     f"{_short(k)}\n{metric_label(metric, pan.errors[k])}")
                depth_axes.append(bottom[j])
        if im is not None:
            _colourbar(sf, im, list(axes.ravel()), "depth [m]")
    _save(fig, path)


@_styled
def q_figure(items: Sequence[tuple], path, metric: str = "rmse", dt: float | None = None) -> None:
    """RGB, true Q and Q-hat per frame: ``items`` of ``(frame, q, qhat)``; Q and Q-hat share a
    colour bar in the unit of ``metric``'s q (power scale for viewing). With ``dt`` the pixels
    without valid ground truth (``0 < y <= DT``) are grey in the true Q."""
    plt = _plt()
    shape = items[0][0].shape if items else (1, 1)
    pw = (WIDTH - 1.2) / 3
    fig = plt.figure(figsize=(WIDTH, max(1, len(items)) * (_image_height(shape, pw) + 0.9)), layout="constrained")
    subs = np.atleast_1d(fig.subfigures(max(1, len(items)), 1))
    for sf, (f, q, qh) in zip(subs, items):
        axes = sf.subplots(1, 3)
        norm = _q_norm(robust_max([q, qh]))
        _show_rgb(axes[0], f.rgb, f"{f.name}: RGB")
        im = _show_q(axes[1], q, norm, f"true Q (M = {_header(metric)})", valid=f.valid_mask(dt) if dt else None)
        _show_q(axes[2], qh, norm, f"Q-hat (RGB2Q, M = {_header(metric)})")
        _colourbar(sf, im, list(axes[1:]), q_label(metric))
    _save(fig, path)


@_styled
def sigma_figure(sweep: dict, path, predictor: str = "DepthReconRand") -> bool:
    """Validation error against sigma per blur and grid share, for each importance kind
    (``sigma.json``); ``predictor`` names the P that reconstructed the validation patterns. With
    several grid shares the chosen (blur, share) curve of each kind is drawn dark and labelled."""
    allrows = list(sweep.get("sweep") or []) + list(sweep.get("sweep_shares") or [])  # two-pass kinds: own shares
    if not allrows:
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9.0, 4.6), layout="constrained")
    kinds = sweep.get("kinds") or [k for k in ("importance", "oracle") if k in allrows[0]]
    styles = ("o-", "s--", "^-.", "v:")
    # one curve per kind and (blur, grid share) pair; with several shares only each kind's best
    # pair is drawn dark, the others light, so the figure stays readable
    groups = sorted({(r["smoothing"], r.get("grid_fraction", 0.05)) for r in allrows})
    several = len({g[1] for g in groups}) > 1
    for j, (b, alpha) in enumerate(groups):
        group = [r for r in allrows if (r["smoothing"], r.get("grid_fraction", 0.05)) == (b, alpha)]
        for i, k in enumerate(kinds):
            rows = [r for r in group if k in r]
            if not rows:
                continue
            xs = [r["sigma"] for r in rows]
            ch = sweep.get(k, {})
            best = (ch.get("smoothing"), ch.get("grid_fraction", 0.05)) == (b, alpha)
            a = (1.0 if best else 0.25) if several else 0.35 + 0.65 * (j + 1) / len(groups)
            label = f"{_short(k)}, blur {b:g} px" + (f", grid share {alpha:g}" if several else "")
            ax.plot(xs, [r[k] for r in rows], styles[i % len(styles)], color=_colour(k), alpha=a,
                    label=label if (best or not several) else None)
    if "random" in sweep:
        ax.axhline(sweep["random"], color=_colour("random"), ls=":", label="random")
    ax.set_xlabel("sigma [px]")
    ax.set_ylabel(f"validation {metric_label(sweep['metric'])}")
    ax.set_title(f"Gaussian sampling on the validation split\nreconstructed by {predictor}")
    fig.legend(loc="outside right upper")
    _save(fig, path)
    return True


@dataclass
class QMapComparison:
    """True Q maps of some frames for several budgets B, predictors P and error measures M.

    Attributes
    ----------
    frames : list of qguide.data.Frame
    predictors : list of str
        Row labels of P, in order.
    budgets : list of int
        B values, in order.
    metrics : list of str
        M values (columns), in order.
    maps : dict
        ``maps[(frame name, predictor, budget, metric)]``: the Q map.
    J : int
        Random patterns per map.
    dt : float, optional
        DT: pixels without valid ground truth are drawn grey.
    """

    frames: list
    predictors: list
    budgets: list
    metrics: list
    maps: dict
    J: int = 0
    dt: float | None = None


@_styled
def qmap_comparison_figure(cmp: QMapComparison, path) -> None:
    """Q maps over B, P and M (the paper's comparison): per frame, one row per (P, B), one
    column per M; a column shares its colour scale (and bar, in the unit of q) so that budgets
    and predictors compare at a glance."""
    plt = _plt()
    rows = [(p, b) for p in cmp.predictors for b in cmp.budgets]
    ncols = max(1, len(cmp.metrics))
    shape = cmp.frames[0].shape if cmp.frames else (1, 1)
    n_px = shape[0] * shape[1]
    pw = min(3.2, (WIDTH - 1.4) / ncols)
    frame_h = len(rows) * (_image_height(shape, pw) + 0.35) + 1.3
    fig = plt.figure(figsize=(min(WIDTH, ncols * pw + 1.4), max(1, len(cmp.frames)) * frame_h), layout="constrained")
    subs = np.atleast_1d(fig.subfigures(max(1, len(cmp.frames)), 1))
    for sf, f in zip(subs, cmp.frames):
        sf.suptitle(f"test frame {f.name}: Q maps, J = {cmp.J} random patterns each")
        axes = sf.subplots(len(rows), ncols, squeeze=False)
        for c, m in enumerate(cmp.metrics):
            col = [cmp.maps[(f.name, p, b, m)] for p, b in rows]
            norm = _q_norm(robust_max(col))
            im = None
            for r, ((p, b), q) in enumerate(zip(rows, col)):
                ax = axes[r, c]
                im = _show_q(ax, q, norm, f"M = {_header(m)}" if r == 0 else None,
                             valid=f.valid_mask(cmp.dt) if cmp.dt else None)
                if c == 0:
                    ax.set_ylabel(f"{p}\nB = {b} ({100 * b / n_px:.2g}%)")
            _colourbar(sf, im, list(axes[:, c]), q_label(m), location="bottom")
    _save(fig, path)


@dataclass
class BranchView:
    """What one metric branch did with a frame: its Q-hat and its importance pattern."""

    metric: str
    qhat: np.ndarray
    mask: np.ndarray
    sigma: float | None = None
    smoothing: float | None = None


@_styled
def metric_comparison_figure(items: Sequence[tuple], path) -> None:
    """Q-hat and the importance pattern per error measure (the paper's RMSE vs REL comparison):
    ``items`` of ``(frame, [BranchView, ...])``; per frame a row of (Q-hat, pattern) pairs, two
    pairs to a row. Each Q-hat has its own colour bar in its metric's unit."""
    plt = _plt()
    if not items:
        return
    shape = items[0][0].shape
    npairs = max(len(v) for _, v in items)
    per_row = min(2, npairs)
    ncols = 2 * per_row
    nrows = math.ceil(npairs / per_row)
    pw = (WIDTH - 0.4) / ncols
    frame_h = nrows * (_image_height(shape, pw) + 1.3) + 0.4
    fig = plt.figure(figsize=(WIDTH, len(items) * frame_h), layout="constrained")
    subs = np.atleast_1d(fig.subfigures(len(items), 1))
    for sf, (f, views) in zip(subs, items):
        sf.suptitle(f"test frame {f.name}")
        axes = sf.subplots(nrows, ncols, squeeze=False)
        for ax in axes.ravel()[2 * len(views):]:
            ax.axis("off")
        for i, v in enumerate(views):
            aq, ap = axes[i // per_row, 2 * (i % per_row)], axes[i // per_row, 2 * (i % per_row) + 1]
            im = _show_q(aq, v.qhat, _q_norm(robust_max([v.qhat])), f"Q-hat, M = {_header(v.metric)}")
            _colourbar(sf, im, [aq], q_label(v.metric).replace("Q:", "Q-hat:"), location="bottom")
            sig = "" if v.sigma is None else f", sigma {v.sigma:g} px"
            _show_pattern(ap, f.rgb, v.mask, pw, f"importance pattern, M = {_header(v.metric)}\n"
                                                  f"{int(np.sum(v.mask))} samples{sig}")
    _save(fig, path)


@dataclass
class TwoPassView:
    """What a two-pass kind did with one frame (paper Step 4, split in two passes).

    Attributes
    ----------
    kind : str
        The pattern kind (``twopass_rule``, ``twopass``, ...).
    first : ndarray of bool (H, W)
        The first pass: the coarse grid of its share, measured before anything else.
    returns : ndarray (H, W)
        Metres the first pass returned (0: no return, e.g. beyond DT).
    qmap : ndarray (H, W)
        The second pass's map, as Gaussian sampling saw it (after its pre-blur).
    mask : ndarray of bool (H, W)
        The full pattern: exactly B samples, the first pass among them.
    share, sigma : float, optional
        The first pass's share of B and the second pass's sigma (px), for the titles.
    """

    kind: str
    first: np.ndarray
    returns: np.ndarray
    qmap: np.ndarray
    mask: np.ndarray
    share: float | None = None
    sigma: float | None = None


#: first-pass markers: white with a blue edge (the second pass's are :data:`MARK_FACE`)
FIRST_FACE, FIRST_EDGE = "white", "#1f3fff"


def _markers(ax, mask, panel_width: float, n_scale: int, face: str, edge: str, label: str | None = None):
    yy, xx = np.nonzero(mask)
    d = marker_size(np.shape(mask), n_scale, panel_width)
    ax.scatter(xx, yy, s=d * d, c=face, edgecolors=edge, linewidths=max(0.3, 0.15 * d), marker="o", label=label)
    h, w = np.shape(mask)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)


def _first_pass_dense(returns: np.ndarray) -> np.ndarray:
    """The first pass's interpolated depth in metres (0 where it returned nothing at all)."""
    from qguide.patterns.twopass import first_pass_depth

    logd = first_pass_depth(returns)
    return np.zeros(np.shape(returns)) if logd is None else np.exp(logd)


@_styled
def two_pass_figure(items: Sequence[tuple], path) -> None:
    """The two passes of each two-pass kind (issue 27): ``items`` of ``(frame, [TwoPassView, ...])``.

    Per frame and kind a row of four panels: the first pass on the RGB image (the coarse grid,
    measured first); the depth it returns, interpolated (what the second pass knows, metres);
    the map the second pass samples (drawn on a power scale; its unit is the kind's own, so the
    colour bar is relative); and the full pattern, the first pass in white and the second pass
    in red. Every panel of a row shares the frame's pixel grid.
    """
    plt = _plt()
    if not items:
        return
    shape = items[0][0].shape
    rows = [(f, v) for f, views in items for v in views]
    pw = (WIDTH - 0.6) / 4
    fig = plt.figure(figsize=(WIDTH, len(rows) * (_image_height(shape, pw) + 1.5) + 0.3), layout="constrained")
    subs = np.atleast_1d(fig.subfigures(len(rows), 1))
    for sf, (f, v) in zip(subs, rows):
        n_all, n_first = int(np.sum(v.mask)), int(np.sum(v.first))
        share = "" if v.share is None else f" (share {v.share:g})"
        sf.suptitle(f"{_label(v.kind)}, test frame {f.name}")
        a0, a1, a2, a3 = sf.subplots(1, 4, squeeze=True)
        _show_rgb(a0, f.rgb, f"first pass: {n_first} samples\non the coarse grid{share}", dim=0.6)
        _markers(a0, v.first, pw, n_all, FIRST_FACE, FIRST_EDGE)
        dense = _first_pass_dense(v.returns)
        im = _show_depth(a1, dense, depth_max(dense),
                         f"its depth, interpolated\n({int(np.sum(v.returns > 0))} returns)")
        _colourbar(sf, im, [a1], "depth [m]", location="bottom")
        qm = np.asarray(v.qmap, dtype=np.float64)
        top = robust_max([qm])
        im = _show_q(a2, qm / top if top > 0 else qm, _q_norm(1.0), "the map it gives\n(second pass)")
        _colourbar(sf, im, [a2], "map / its 99.5th percentile", location="bottom")
        second = np.asarray(v.mask, dtype=bool) & ~np.asarray(v.first, dtype=bool)
        sig = "" if v.sigma is None else f", sigma {v.sigma:g} px"
        _show_rgb(a3, f.rgb, f"full pattern: {n_all} samples\n{int(second.sum())} in the second pass{sig}", dim=0.6)
        _markers(a3, v.first, pw, n_all, FIRST_FACE, FIRST_EDGE, "first pass")
        _markers(a3, second, pw, n_all, MARK_FACE, MARK_EDGE, "second pass")
        a3.legend(loc="upper center", bbox_to_anchor=(0.5, -0.01), ncols=2, frameon=False, markerscale=1.5)
    _save(fig, path)


@dataclass
class TrainingCurve:
    """One training folder's ``log.csv``: the mean training loss and the validation metric per
    epoch (epochs numbered from 1)."""

    label: str
    family: str
    val_name: str
    epochs: list
    train_loss: list
    val: list

    @classmethod
    def from_csv(cls, text: str, label: str, family: str) -> "TrainingCurve | None":
        """Parse the text of a ``log.csv`` (``epoch, train_loss, val_<metric>, lr, seconds``).

        Returns None for a log without epochs or without a ``val_`` column.

        Examples
        --------
        >>> c = TrainingCurve.from_csv("epoch,train_loss,val_rmse,lr,seconds\\n1,2.5,1.5,0.001,0.2\\n", "r", "f")
        >>> c.val_name, c.epochs, c.train_loss, c.val
        ('rmse', [1], [2.5], [1.5])
        """
        import csv
        import io

        rows = list(csv.DictReader(io.StringIO(text)))
        if not rows:
            return None
        val_cols = [k for k in rows[0] if k and k.startswith("val_")]
        if not val_cols or "epoch" not in rows[0] or "train_loss" not in rows[0]:
            return None
        vc = val_cols[0]

        def num(x):
            try:
                return float(x)
            except (TypeError, ValueError):
                return float("nan")

        return cls(label, family, vc[len("val_"):], [int(num(r["epoch"])) for r in rows],
                   [num(r["train_loss"]) for r in rows], [num(r[vc]) for r in rows])


@_styled
def training_figure(curves: Sequence[TrainingCurve], path) -> bool:
    """Training curves of every network: per family and validation metric a row with the training
    loss (left) and the validation metric (right) per epoch. Returns False (no file) without
    curves."""
    if not curves:
        return False
    plt = _plt()
    groups: dict[tuple[str, str], list[TrainingCurve]] = {}
    for c in curves:
        groups.setdefault((c.family, c.val_name), []).append(c)
    fig = plt.figure(figsize=(WIDTH, 4.6 * len(groups)), layout="constrained")
    subs = np.atleast_1d(fig.subfigures(len(groups), 1))
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ("-", "--", ":", "-.")
    for sf, ((family, val_name), cs) in zip(subs, groups.items()):
        sf.suptitle(f"{family}, validated by {val_name}: {len(cs)} network{'s' if len(cs) != 1 else ''}")
        a_loss, a_val = sf.subplots(1, 2)
        for i, c in enumerate(cs):
            kw = dict(color=cycle[i % len(cycle)], ls=styles[(i // len(cycle)) % len(styles)], marker="o", ms=3.5)
            a_loss.plot(c.epochs, c.train_loss, label=c.label, **kw)
            a_val.plot(c.epochs, c.val, **kw)
        pos = [v for c in cs for v in c.train_loss if np.isfinite(v)]
        if pos and min(pos) > 0 and max(pos) > 10 * min(pos):
            a_loss.set_yscale("log")
        a_loss.set_title("training loss (mean per epoch)")
        a_val.set_title(f"validation {val_name}")
        for ax in (a_loss, a_val):
            ax.set_xlabel("epoch")
            ax.grid(alpha=0.3)
            ax.xaxis.get_major_locator().set_params(integer=True)
        a_val.set_ylabel(val_name)
        a_loss.set_ylabel("loss")
        sf.legend(loc="outside lower center", ncol=min(4, len(cs)))
    _save(fig, path)
    return True
