"""Writing a synthetic dataset in the reference layout, and a preview sheet of frames."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from qguide.data.frame import Frame
from qguide.data.synthetic.generator import SEED_STRIDE, _SPLITS, _check_int, synthesize_frame, synthesize_split_names
from qguide.core.errors import ConfigError


def write_synthetic_dataset(
    out_dir: str | os.PathLike,
    n_frames: int,
    width: int = 320,
    height: int = 192,
    seed: int = 0,
    progress: bool = False,
    workers: int = 0,
) -> dict[str, int]:
    """Write a synthetic dataset in the reference layout ``out_dir/SPLIT/{RGB,GT}/<name>.png``.

    Frame ``i`` is rendered with seed ``seed * 100003 + i`` and named ``synth_{i:06d}``; RGB is
    an 8-bit PNG, GT a uint16 PNG of metres x 256 (0 = sky, no return). Frames whose RGB and GT
    files both exist are skipped, so an interrupted run resumes where it stopped.

    Parameters
    ----------
    out_dir : path-like
        Dataset root (created if missing).
    n_frames : int
        Number of frames, at least 3; split 70 / 15 / 15 % by :func:`synthesize_split_names`.
    width, height : int
        Frame size, at least 16x16.
    seed : int
        Non-negative dataset seed.
    progress : bool
        Show a tqdm progress bar.
    workers : int
        Worker processes (0 = all cores); the files do not depend on it.

    Returns
    -------
    dict
        Number of frames in each split (written now or already present).

    Raises
    ------
    ConfigError
        A bad argument.
    """
    n = _check_int(n_frames, "n_frames", 3)
    width = _check_int(width, "width", 16)
    height = _check_int(height, "height", 16)
    seed = _check_int(seed, "seed", 0)
    root = Path(out_dir)
    if root.exists() and not root.is_dir():
        raise ConfigError(f"{root}: output path exists and is not a folder")
    splits = synthesize_split_names(n)
    jobs = [(str(root), split, i, width, height, seed) for split in _SPLITS for i in splits[split]
            if not ((root / split / "RGB" / f"synth_{i:06d}.png").is_file()
                    and (root / split / "GT" / f"synth_{i:06d}.png").is_file())]
    from qguide.data.encoding import begin_encoding, finish_encoding
    from qguide.data.io import DEFAULT_DEPTH_SCALE
    from qguide.core.parallel import map_frames

    record = begin_encoding(root, DEFAULT_DEPTH_SCALE, (0,), "synth")  # readers refuse it until finished
    # per-frame seeds: the same files whatever the number of workers
    map_frames(_write_one, jobs, workers=workers if len(jobs) > 4 else 1, desc="synthetic frames", progress=progress)
    finish_encoding(root, record)
    return {split: len(splits[split]) for split in _SPLITS}


def _write_one(job) -> str:
    """Render and write one frame (GT first, RGB last: a frame counts as present only when both are)."""
    return write_synthetic_frame(*job)


def write_synthetic_frame(root, split: str, i: int, width: int, height: int, seed: int) -> str:
    """Frame ``i`` of :func:`write_synthetic_dataset` (dataset seed ``seed``) written into
    ``root/split/{GT,RGB}/synth_{i:06d}.png``, GT first; returns its name."""
    from qguide.data.io import write_depth, write_rgb

    name = f"synth_{i:06d}"
    frame = synthesize_frame(width, height, seed * SEED_STRIDE + i, name=name)
    write_depth(Path(root) / split / "GT" / f"{name}.png", frame.depth)
    write_rgb(Path(root) / split / "RGB" / f"{name}.png", frame.rgb)
    return name


def render_preview(frames: list[Frame], path: str | os.PathLike, depth_max: float = 120.0) -> None:
    """Save a figure with one row per frame: RGB beside colour-mapped depth (no return = black).

    Parameters
    ----------
    frames : list of Frame
        Frames to show (at least one).
    path : path-like
        Output image (PNG); written atomically via a temporary file in the same folder.
    depth_max : float
        Depth in metres at the top of the colour scale; deeper pixels saturate.

    Raises
    ------
    ConfigError
        No frames, or a non-positive ``depth_max``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if not frames:
        raise ConfigError("render_preview: no frames given")
    if not depth_max > 0:
        raise ConfigError(f"depth_max: must be positive, got {depth_max}")
    path = Path(path)
    h, w = frames[0].shape
    aspect = h / w
    fig_w = 9.0
    fig, axes = plt.subplots(len(frames), 2, figsize=(fig_w, fig_w / 2.15 * aspect * len(frames) + 0.3),
                             squeeze=False, gridspec_kw={"wspace": 0.03, "hspace": 0.08})
    cmap = plt.get_cmap("turbo").with_extremes(bad="black")
    im = None
    for row, fr in zip(axes, frames):
        row[0].imshow(fr.rgb, interpolation="nearest")
        dm = np.ma.masked_where(~(fr.depth > 0), fr.depth)
        im = row[1].imshow(dm, cmap=cmap, vmin=0.0, vmax=depth_max, interpolation="nearest")
        row[0].set_ylabel(fr.name, fontsize=8)
        for ax in row:
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0, 0].set_title("RGB", fontsize=9)
    axes[0, 1].set_title(f"depth (m, black = no return, >{depth_max:g} m saturates)", fontsize=9)
    cb = fig.colorbar(im, ax=axes[:, 1].tolist(), fraction=0.04, pad=0.02)
    cb.set_label("depth [m]", fontsize=8)
    cb.ax.tick_params(labelsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", pad_inches=0.05)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
