"""The stereo stage: a shot's rectification computed once, then one cloud per frame."""

from __future__ import annotations

import time

import numpy as np

from stickwarp.camera.model import StereoRig
from stickwarp.stereo.config import StereoConfig
from stickwarp.stereo.reconstruct import StereoCloud, make_matcher, reconstruct_pair, rectify_rig

__all__ = ["StereoStage"]


class StereoStage:
    """Reconstructs frames of one rig.

    ``__init__`` rectifies the rig and builds the matcher (maps of ~10 MB, allocated once per
    shot); :meth:`__call__` turns a stereo pair into a cloud. CPU work in OpenCV, which releases
    the GIL: the frame loop runs it in a thread beside the GPU stages. One call at a time per
    instance (the matcher keeps its buffers).

    Args:
        rig: the shot's cameras.
        config: the stage's settings.

    Raises:
        StereoError: a rig that cannot be rectified for side-by-side matching.
    """

    def __init__(self, rig: StereoRig, config: StereoConfig | None = None) -> None:
        self.config = config or StereoConfig()
        self.rect = rectify_rig(rig, min_depth_m=self.config.min_depth_m, max_depth_m=self.config.max_depth_m,
                                block_size_px=self.config.block_size_px)
        self._matchers: dict[int, object] = {}
        self.last_ms = 0.0

    def __call__(self, left: np.ndarray, right: np.ndarray) -> StereoCloud:
        """``left``, ``right``: uint8 (H, W) or (H, W, 3) images -> :class:`StereoCloud` (world metres)."""
        t0 = time.perf_counter()
        channels = 3 if (self.config.colour_matching and np.ndim(left) == 3) else 1
        matcher = self._matchers.get(channels)
        if matcher is None:
            matcher = self._matchers[channels] = make_matcher(self.rect, self.config, channels)
        cloud = reconstruct_pair(left, right, self.rect, self.config, matcher)
        self.last_ms = (time.perf_counter() - t0) * 1e3
        return cloud
