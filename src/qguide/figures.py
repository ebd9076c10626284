"""Figures of a run: per-frame scatter (paper Fig. 5), qualitative crops (Fig. 6), Q vs Q-hat
(Fig. 4 style) and the sigma sweep. Each takes arrays and tables (no run folder) and writes one
PNG atomically; labels and colours come from the pattern-kind registry."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from qguide._io import atomic_path
from qguide.patterns.kinds import KINDS


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path):
    import warnings

    plt = _plt()
    with atomic_path(path) as tmp, warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Glyph .* missing from font")  # frame names in any script
        fig.savefig(tmp, format="png", dpi=80, bbox_inches="tight")
    plt.close(fig)


def _tight(fig) -> None:
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Glyph .* missing from font")
        fig.tight_layout()


def _label(kind: str) -> str:
    return KINDS[kind].label if kind in KINDS else kind


def _short(kind: str) -> str:
    return KINDS[kind].short if kind in KINDS else kind


def _colour(kind: str) -> str:
    return KINDS[kind].colour if kind in KINDS else "tab:olive"


def scatter_figure(rows: list[dict], path, kinds: Sequence[str], metrics=("rmse", "rel")) -> None:
    """Per-frame error of every pattern kind, frames sorted by the random pattern's error (Fig. 5)."""
    plt = _plt()
    own = [r for r in rows if r["network"] == "own"]
    frames = sorted({r["frame"] for r in own})
    by = {(r["pattern"], r["frame"]): r for r in own}
    order = sorted(frames, key=lambda f: by.get(("random", f), {}).get(metrics[0], 0))
    fig, axes = plt.subplots(1, len(metrics), figsize=(6 * len(metrics), 3.8))
    for ax, m in zip(np.atleast_1d(axes), metrics):
        for p in kinds:
            ys = [by[(p, f)][m] for f in order if (p, f) in by]
            if ys:
                ax.plot(range(len(ys)), ys, "o", ms=3.5, color=_colour(p), label=_label(p), alpha=0.85)
        ax.set_xlabel("test frame (sorted by random-pattern error)")
        ax.set_ylabel(m.upper())
        ax.set_title(f"per-frame {m.upper()}")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    _save(fig, path)


@dataclass
class FramePanel:
    """One test frame of the qualitative figure: its masks and reconstructions per kind."""

    frame: object  # qguide.data.Frame
    masks: dict = field(default_factory=dict)
    predictions: dict = field(default_factory=dict)
    errors: dict = field(default_factory=dict)


def qualitative_figure(panels: Sequence[FramePanel], path, metric: str = "rmse") -> None:
    """RGB / GT, then per kind the pattern on RGB (red dots) over the reconstruction (Fig. 6)."""
    plt = _plt()
    kinds = list(panels[0].masks) if panels else []
    fig, axes = plt.subplots(len(panels), len(kinds) + 1, figsize=(2.6 * (len(kinds) + 1), 1.9 * len(panels) * 2),
                             squeeze=False)
    for r, pan in enumerate(panels):
        f = pan.frame
        vmax = float(np.nanpercentile(f.depth[f.depth > 0], 98)) if (f.depth > 0).any() else 1.0
        ax = axes[r, 0]
        ax.imshow(np.concatenate([f.rgb.astype(float) / 255, plt.cm.turbo(np.clip(f.depth / vmax, 0, 1))[..., :3]
                                  * (f.depth > 0)[..., None]], axis=0))
        ax.set_title(f"{f.name}\nRGB / GT", fontsize=7)
        for c, k in enumerate(kinds):
            m, pred = pan.masks[k], pan.predictions[k]
            over = f.rgb.astype(float) / 255 * 0.6
            yy, xx = np.nonzero(m)
            over[yy, xx] = [1, 0.1, 0.1]
            ax = axes[r, c + 1]
            ax.imshow(np.concatenate([over, plt.cm.turbo(np.clip(pred / vmax, 0, 1))[..., :3]], axis=0))
            ax.set_title(f"{_short(k)}\n{metric.upper()} {pan.errors[k]:.3f}", fontsize=7)
    for ax in axes.ravel():
        ax.axis("off")
    _tight(fig)
    _save(fig, path)


def q_figure(items: Sequence[tuple], path) -> None:
    """RGB, true Q and Q-hat (both ``^0.25``) per frame: ``items`` of ``(frame, q, qhat)``."""
    plt = _plt()
    fig, axes = plt.subplots(len(items), 3, figsize=(9, 2.1 * len(items)), squeeze=False)
    for r, (f, q, qh) in enumerate(items):
        for c, (img, title) in enumerate(((f.rgb, "RGB"), (q ** 0.25, "true Q (^0.25)"), (qh ** 0.25, "Q-hat (^0.25)"))):
            axes[r, c].imshow(img, cmap=None if c == 0 else "magma")
            axes[r, c].set_title(f"{f.name}: {title}", fontsize=7)
            axes[r, c].axis("off")
    _tight(fig)
    _save(fig, path)


def sigma_figure(sweep: dict, path) -> bool:
    """Validation error against sigma per blur, for each importance kind (``sigma.json``)."""
    if not sweep.get("sweep"):
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    blurs = sorted({r["smoothing"] for r in sweep["sweep"]})
    kinds = sweep.get("kinds") or [k for k in ("importance", "oracle") if k in sweep["sweep"][0]]
    styles = ("o-", "s--", "^-.", "v:")
    for j, b in enumerate(blurs):
        rows = [r for r in sweep["sweep"] if r["smoothing"] == b]
        xs = [r["sigma"] for r in rows]
        a = 0.35 + 0.65 * (j + 1) / len(blurs)
        for i, k in enumerate(kinds):
            ax.plot(xs, [r[k] for r in rows], styles[i % len(styles)], color=_colour(k), alpha=a,
                    label=f"{_short(k)}, blur {b:g}")
    if "random" in sweep:
        ax.axhline(sweep["random"], color=_colour("random"), ls=":", label="random")
    ax.set_xlabel("sigma [px]")
    ax.set_ylabel(f"validation {sweep['metric'].upper()} (DepthReconRand)")
    ax.legend(fontsize=6, ncol=2)
    _save(fig, path)
    return True
