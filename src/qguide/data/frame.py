"""The :class:`Frame`: one registered RGB-D frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qguide.core.errors import DataError


@dataclass(frozen=True)
class Frame:
    """One registered RGB-D frame.

    Attributes
    ----------
    rgb : ndarray, shape (H, W, 3), uint8
        Colour image.
    depth : ndarray, shape (H, W), float32
        Ground-truth depth in metres. 0 or NaN means "no ground truth" at that pixel.
    name : str
        Frame name, unique within its split (used for file names and seeds).
    """

    rgb: np.ndarray
    depth: np.ndarray
    name: str

    def __post_init__(self) -> None:
        rgb, depth = self.rgb, self.depth
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise DataError(f"frame {self.name}: RGB must be HxWx3 uint8, got {rgb.shape} {rgb.dtype}")
        if depth.ndim != 2 or depth.dtype != np.float32:
            raise DataError(f"frame {self.name}: depth must be HxW float32, got {depth.shape} {depth.dtype}")
        if rgb.shape[:2] != depth.shape:
            raise DataError(
                f"frame {self.name}: RGB is {rgb.shape[1]}x{rgb.shape[0]} but depth is "
                f"{depth.shape[1]}x{depth.shape[0]}"
            )

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the frame."""
        return self.depth.shape  # type: ignore[return-value]

    def valid_mask(self, depth_threshold: float = np.inf) -> np.ndarray:
        """Pixels with ground truth inside the sensor range, ``0 < y <= DT`` (paper Sec. 3.3)."""
        return valid_mask(self.depth, depth_threshold)


def valid_mask(depth: np.ndarray, depth_threshold: float = np.inf) -> np.ndarray:
    """Boolean mask of pixels with ``0 < y <= DT`` (NaN counts as invalid).

    Parameters
    ----------
    depth : ndarray
        Depth in metres, any shape.
    depth_threshold : float
        The sensor's maximum range DT in metres.
    """
    with np.errstate(invalid="ignore"):
        return (depth > 0) & (depth <= depth_threshold)
