"""Middlebury 2014 "Motorcycle" as five test frames of a scene no shipped model saw (transfer studies).

The left image of "Motorcycle" (Scharstein et al., GCPR 2014; structured-light stereo) as
scikit-image ships it (741x500, ground-truth disparity, its calibration), turned into metric depth
``Z = f * b / (d + doffs)``, cut at a model's aspect ratio into the centred full-height crop and
the four non-overlapping quadrants of the largest centred crop, each resized to the model's
frame size with :func:`qguide.data.resize.resize_frame`. Five views of one scene, not five scenes.
"""

from __future__ import annotations

import numpy as np

#: Middlebury 2014 Motorcycle at scikit-image's 4x down-sampling (its docstring's calibration)
MOTORCYCLE_CALIB = {"focal_px": 994.978, "baseline_mm": 193.001, "doffs_px": 31.086}


def depth_from_disparity(disp: np.ndarray, focal_px: float, baseline_mm: float, doffs_px: float) -> np.ndarray:
    """Metric depth of a rectified stereo pair: ``Z = f b / (d + doffs)`` in metres, 0 = no ground truth.

    Non-finite or non-positive disparities (Middlebury's unknowns) get depth 0.
    """
    d = np.asarray(disp, dtype=np.float64)
    ok = np.isfinite(d) & (d + doffs_px > 0) & (d > 0)
    z = np.zeros(d.shape, dtype=np.float32)
    z[ok] = (focal_px * baseline_mm / (d[ok] + doffs_px) / 1000.0).astype(np.float32)
    return z


def crop_boxes(shape: tuple[int, int], aspect: float) -> list[tuple[str, int, int, int, int]]:
    """(name, y0, x0, h, w) of the centred full-height crop and the four quadrants of the
    largest centred crop, all of width/height ``aspect``."""
    H, W = shape
    h = H if H * aspect <= W else int(round(W / aspect))
    w = int(round(h * aspect))
    y0, x0 = (H - h) // 2, (W - w) // 2
    boxes = [("full", y0, x0, h, w)]
    hh, hw = h // 2, w // 2
    for name, dy, dx in (("top-left", 0, 0), ("top-right", 0, hw), ("bottom-left", hh, 0), ("bottom-right", hh, hw)):
        boxes.append((name, y0 + dy, x0 + dx, hh, hw))
    return boxes


def motorcycle_frames(size: tuple[int, int]):
    """The five frames of Middlebury "Motorcycle" at ``size = (W, H)`` (see the module docstring).

    Raises
    ------
    ConfigError
        scikit-image, which carries the frame, is not installed.
    """
    from qguide.data.frame import Frame
    from qguide.data.resize import resize_frame
    from qguide.core.errors import ConfigError

    try:
        from skimage.data import stereo_motorcycle
    except ImportError:
        raise ConfigError("the transfer frames come from scikit-image: pip install scikit-image") from None
    left, _right, disp = stereo_motorcycle()
    depth = depth_from_disparity(disp, **MOTORCYCLE_CALIB)
    frames = []
    for name, y0, x0, h, w in crop_boxes(depth.shape, size[0] / size[1]):
        f = Frame(rgb=np.ascontiguousarray(left[y0:y0 + h, x0:x0 + w, :3]),
                  depth=np.ascontiguousarray(depth[y0:y0 + h, x0:x0 + w]), name=f"motorcycle-{name}")
        frames.append(resize_frame(f, size))
    return frames
