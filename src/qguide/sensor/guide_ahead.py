"""The RGB-only part of the second pass, run while the sensor measures the first pass (issue #27).

A guided two-pass translator (``rgbd2q`` with ``guide``, :mod:`qguide.rgb2q.rgbd2q`) carries a
frozen RGB-only translator whose map ``g`` does not depend on the first pass. A scanning sensor
measures the first pass before the second can be placed, so ``g`` can be computed in that time:
:meth:`qguide.sensor.sampler.Sampler.first_pass`, given the frame itself, starts it here in a
worker thread, and :meth:`~qguide.sensor.sampler.Sampler.pattern` with ``first=`` takes it when
it is asked for the same frame. What is left after the returns arrive is the interpolation of the
first pass, the rule, the translator's body (its U-Net on the six channels and the guide's map)
and Gaussian sampling of the rest.

The map, and so the pattern, is the one computed without it, bit for bit: the guide runs the same
network on the same padded RGB channels (:meth:`~qguide.rgb2q.rgbd2q.RGBD2QPredictor.guide_map`).
A pattern asked for another frame (or for the same buffer refilled since) does not use it: the
frame is compared with a copy taken when the guide was started.

PyTorch releases the GIL in its kernels, so on two cores the guide and the caller's own work (the
sensor's driver, the first pass's checks) run side by side. With the onnxruntime backend the
translator is one graph, guide included, and nothing is started.

References
----------
Tcenov & Gilboa, "How to Guide Adaptive Depth Sampling?", CVPR 2022, Step 3 (the translator) and
Step 4 (the coarse grid, the first pass of the two-pass kinds).
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

__all__ = ["GuideAhead"]


class GuideAhead:
    """One pending guide map: started for a frame, taken by the second pass of the same frame.

    Examples
    --------
    >>> import numpy as np
    >>> from qguide.rgb2q.rgbd2q import untrained_rgbd2q
    >>> tr = untrained_rgbd2q("tiny")             # no guide: nothing to start
    >>> ahead = GuideAhead()
    >>> ahead.start("twopass", np.zeros((8, 8, 3), np.uint8), tr, lambda rgb: rgb)
    False
    >>> ahead.take("twopass", np.zeros((8, 8, 3), np.uint8)) is None
    True
    """

    def __init__(self):
        self._pool: ThreadPoolExecutor | None = None
        self._pending: tuple[str, np.ndarray, Future] | None = None
        #: seconds the last :meth:`take` waited for the map (0 when it was ready or not taken)
        self.waited = 0.0

    def start(self, kind: str, rgb: np.ndarray, translator, resize) -> bool:
        """Start the guide's map of frame ``rgb`` (H, W, 3) for the second pass of ``kind``.

        Parameters
        ----------
        kind : str
            The two-pass kind the map is for (a pattern of another kind does not take it).
        rgb : ndarray (H, W, 3) uint8
            The frame, at its own size; copied (a camera may refill its buffer).
        translator : RGBD2QPredictor
            The kind's loaded translator.
        resize : callable ``rgb -> rgb``
            What the second pass does to the frame before the translator sees it (to the
            training scale, :meth:`~qguide.sensor.sampler.Sampler.two_pass_size`).

        Returns
        -------
        bool
            Whether a guide was started (False: the translator has no guide, or runs outside PyTorch).
            A guide still pending from an earlier frame is dropped.
        """
        self._pending = None
        if not getattr(translator, "guided", False):
            return False
        frame = np.array(rgb, copy=True)
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="qguide-guide")
        self._pending = (str(kind), frame, self._pool.submit(lambda: translator.guide_map(resize(frame))))
        return True

    def take(self, kind: str, rgb: np.ndarray):
        """The guide's map started for this very frame and kind (waiting for it if need be), else None.

        The pending map is dropped either way: each one serves one second pass.
        """
        pending, self._pending = self._pending, None
        self.waited = 0.0
        if pending is None or pending[0] != str(kind):
            return None
        frame = np.asarray(rgb)
        if frame.shape != pending[1].shape or not np.array_equal(frame, pending[1]):
            return None
        t = time.perf_counter()
        g = pending[2].result()
        self.waited = time.perf_counter() - t
        return g

    @property
    def pending(self) -> bool:
        """Whether a guide map has been started and not taken."""
        return self._pending is not None
