"""Figures of a run: per-frame scatter (paper Fig. 5), qualitative crops (Fig. 6), Q vs Q-hat
(Fig. 4 style) and the sigma sweep. Each is written atomically as PNG under ``evaluate/``."""

from __future__ import annotations

import numpy as np

from qguide._io import atomic_path, read_json
from qguide.evaluate import LABELS

COLORS = {"random": "tab:gray", "random_valid": "tab:purple", "grid": "tab:blue", "superpixel": "tab:green",
          "importance": "tab:red", "oracle": "black"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path):
    plt = _plt()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=80, bbox_inches="tight")
    plt.close(fig)


def scatter_figure(rows, path, metrics=("rmse", "rel")):
    plt = _plt()
    own = [r for r in rows if r["network"] == "own"]
    frames = sorted({r["frame"] for r in own})
    by = {(r["pattern"], r["frame"]): r for r in own}
    order = sorted(frames, key=lambda f: by.get(("random", f), {}).get(metrics[0], 0))
    fig, axes = plt.subplots(1, len(metrics), figsize=(6 * len(metrics), 3.8))
    for ax, m in zip(np.atleast_1d(axes), metrics):
        for p in ("random", "grid", "superpixel", "importance", "oracle"):
            ys = [by[(p, f)][m] for f in order if (p, f) in by]
            if ys:
                ax.plot(range(len(ys)), ys, "o", ms=3.5, color=COLORS[p], label=LABELS[p], alpha=0.85)
        ax.set_xlabel("test frame (sorted by random-pattern error)")
        ax.set_ylabel(m.upper())
        ax.set_title(f"per-frame {m.upper()}")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    _save(fig, path)


def qualitative_figure(run, path, n_frames=3):
    from qguide.qmaps import sparse_from_mask

    plt = _plt()
    test = run.split("test")
    idx = np.linspace(0, len(test) - 1, min(n_frames, len(test))).round().astype(int)
    kinds = ("random", "grid", "superpixel", "importance", "oracle")
    fig, axes = plt.subplots(len(idx), len(kinds) + 1, figsize=(2.6 * (len(kinds) + 1), 1.9 * len(idx) * 2),
                             squeeze=False)
    budget = run.budget()
    for r, i in enumerate(idx):
        f = test[int(i)]
        vmax = float(np.nanpercentile(f.depth[f.depth > 0], 98)) if (f.depth > 0).any() else 1.0
        ax = axes[r, 0]
        ax.imshow(np.concatenate([f.rgb.astype(float) / 255, plt.cm.turbo(np.clip(f.depth / vmax, 0, 1))[..., :3]
                                  * (f.depth > 0)[..., None]], axis=0))
        ax.set_title(f"{f.name}\nRGB / GT", fontsize=7)
        for c, k in enumerate(kinds):
            if k == "random":
                from qguide.patterns import random_pattern
                from qguide.seeding import derive_rng

                m = random_pattern(f.shape, budget, derive_rng(run.seed, "eval-random", f.name, 0))
            else:
                m = run.patterns(k).load_mask("test", f.name, f.shape)
            pred = run.predictor_for(k).predict(f.rgb[None], sparse_from_mask(f.depth, m, run.dt)[None])[0]
            over = f.rgb.astype(float) / 255 * 0.6
            yy, xx = np.nonzero(m)
            over[yy, xx] = [1, 0.1, 0.1]
            err = np.sqrt(np.mean((pred[f.valid_mask(run.dt)] - f.depth[f.valid_mask(run.dt)]) ** 2))
            ax = axes[r, c + 1]
            ax.imshow(np.concatenate([over, plt.cm.turbo(np.clip(pred / vmax, 0, 1))[..., :3]], axis=0))
            ax.set_title(f"{LABELS[k].split(' (')[0]}\nRMSE {err:.3f}", fontsize=7)
    for ax in axes.ravel():
        ax.axis("off")
    fig.tight_layout()
    _save(fig, path)


def q_figure(run, path, n_frames=3):
    plt = _plt()
    test = run.split("test")
    idx = np.linspace(0, len(test) - 1, min(n_frames, len(test))).round().astype(int)
    fig, axes = plt.subplots(len(idx), 3, figsize=(9, 2.1 * len(idx)), squeeze=False)
    for r, i in enumerate(idx):
        f = test[int(i)]
        q = run.qmaps().load("test", f.name, f.shape)
        qh = run.qhats().load("test", f.name, f.shape)
        for c, (img, title) in enumerate(((f.rgb, "RGB"), (q ** 0.25, "true Q (^0.25)"), (qh ** 0.25, "Q-hat (^0.25)"))):
            axes[r, c].imshow(img, cmap=None if c == 0 else "magma")
            axes[r, c].set_title(f"{f.name}: {title}", fontsize=7)
            axes[r, c].axis("off")
    fig.tight_layout()
    _save(fig, path)


def sigma_figure(run, path):
    s = read_json(run.dir("sigma") / "sigma.json")
    if not s.get("sweep"):
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    blurs = sorted({r["smoothing"] for r in s["sweep"]})
    for j, b in enumerate(blurs):
        rows = [r for r in s["sweep"] if r["smoothing"] == b]
        xs = [r["sigma"] for r in rows]
        a = 0.35 + 0.65 * (j + 1) / len(blurs)
        ax.plot(xs, [r["importance"] for r in rows], "o-", color="tab:red", alpha=a, label=f"Q-hat, blur {b:g}")
        ax.plot(xs, [r["oracle"] for r in rows], "s--", color="black", alpha=a, label=f"true Q, blur {b:g}")
    ax.axhline(s["random"], color="tab:gray", ls=":", label="random")
    ax.set_xlabel("sigma [px]")
    ax.set_ylabel(f"validation {s['metric'].upper()} (DepthReconRand)")
    ax.legend(fontsize=6, ncol=2)
    _save(fig, path)
    return True


def make_figures(run, rows) -> list[str]:
    out = run.dir("evaluate")
    n = int(run.cfg["evaluation.figures"])
    made = []
    scatter_figure(rows, out / "fig_scatter.png")
    made.append("fig_scatter.png")
    if n > 0:
        qualitative_figure(run, out / "fig_qualitative.png", n_frames=min(n, 3))
        q_figure(run, out / "fig_q.png", n_frames=min(n, 3))
        made += ["fig_qualitative.png", "fig_q.png"]
    if sigma_figure(run, out / "fig_sigma.png"):
        made.append("fig_sigma.png")
    return made
