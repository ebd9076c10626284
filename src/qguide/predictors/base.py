"""The predictor interface P of the paper: sparse depth (+ RGB) -> dense depth."""

from __future__ import annotations

import abc

import numpy as np

from qguide.core.errors import ConfigError


class Predictor(abc.ABC):
    """A depth-completion predictor P (paper Eq. 8: ``y_hat = P(RGB, s)``).

    Subclasses implement :meth:`predict` on a batch. ``sparse`` holds the measured depths in
    metres at the sampled pixels and 0 elsewhere (a sample beyond DT returns nothing, so it is 0
    too). Predictions are float32 metres.
    """

    #: registry name
    name: str = "predictor"
    #: whether :meth:`predict` uses the RGB image
    uses_rgb: bool = False

    @abc.abstractmethod
    def predict(self, rgb: np.ndarray, sparse: np.ndarray) -> np.ndarray:
        """Predict dense depth.

        Parameters
        ----------
        rgb : ndarray, shape (N, H, W, 3), uint8
        sparse : ndarray, shape (N, H, W), float32
            Metres at sampled pixels, 0 elsewhere.

        Returns
        -------
        ndarray, shape (N, H, W), float32
        """

    def __call__(self, rgb, sparse):
        return self.predict(rgb, sparse)

    @staticmethod
    def check_batch(rgb: np.ndarray, sparse: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Validate and normalise a batch: (N,H,W,3) uint8 and (N,H,W) float32; single frames are batched."""
        rgb = np.asarray(rgb)
        sparse = np.asarray(sparse, dtype=np.float32)
        if rgb.ndim == 3:
            rgb = rgb[None]
        if sparse.ndim == 2:
            sparse = sparse[None]
        if rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ConfigError(f"rgb batch must be (N, H, W, 3), got {rgb.shape}")
        if sparse.ndim != 3 or sparse.shape != rgb.shape[:3]:
            raise ConfigError(f"sparse batch {sparse.shape} does not match rgb batch {rgb.shape}")
        return rgb, sparse
