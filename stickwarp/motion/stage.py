"""The motion stage of the frame loop: flow + background mask -> back-projection pruning.

Per frame t (thesis 4.4.1): Farnebäck flow from t to t+1 in both cameras (the expansion of t+1 is
kept for the next frame), a MOG2 update with frame t, the mask ``normalised |flow| >= 0.05`` AND
MOG2 foreground (dilated by 3 px), and the points of frame t's cloud whose pixel lies on the
masks, the two cameras combined by ``MotionConfig.camera_rule`` (its docstring gives the default
and the figures behind it).

On CPU each camera runs in its own thread with torch's intra-op threads at 1 for the whole call
(:mod:`stickwarp.motion.threads` says why: OpenMP barriers on the busy 2-core box made the stage
~6x slower than its work, 1.25 s instead of 0.22 s per frame at load 4).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from stickwarp.device import cuda_graphs_allowed

from stickwarp.camera.model import StereoRig
from stickwarp.camera.projection import CameraTensors
from stickwarp.motion.background import FOREGROUND, MOG2
from stickwarp.motion.config import MotionConfig
from stickwarp.motion.flow import Farneback
from stickwarp.motion.mask import motion_mask
from stickwarp.motion.prune import RULES, points_on_masks
from stickwarp.motion.threads import ImagePool, single_threaded

__all__ = ["MotionStage", "MotionResult", "to_grey"]

_GREY = (0.299, 0.587, 0.114)  # cv2.COLOR_RGB2GRAY


def to_grey(image: torch.Tensor, device: torch.device) -> torch.Tensor:
    """(H, W) grey or (H, W, 3) RGB image (uint8 or real, 0-255) -> (H, W) float32 on ``device``."""
    image = image.to(device=device, dtype=torch.float32) if image.device != device or image.dtype != torch.float32 else image
    if image.dim() == 2:
        return image
    if image.dim() == 3 and image.shape[-1] == 3:
        return image[..., 0] * _GREY[0] + image[..., 1] * _GREY[1] + image[..., 2] * _GREY[2]
    raise ValueError(f"image: expected (H, W) grey or (H, W, 3) RGB, got {tuple(image.shape)}")


class MotionResult(NamedTuple):
    """What the stage returns for one frame.

    Attributes:
        keep: (N,) bool, the points of frame t's cloud on the motion mask (a view of a stage buffer).
        mask_left, mask_right: (H, W) bool motion masks of frame t (views of a stage buffer).
    """

    keep: torch.Tensor
    mask_left: torch.Tensor
    mask_right: torch.Tensor


class MotionStage:
    """Motion-based pruning for a streaming shot (thesis 4.4.1), state kept between frames.

    Args:
        rig: the calibrated stereo pair.
        image_size: ``(width, height)`` pixels of both cameras' images.
        config: stage parameters (thesis defaults).
        device: torch device (``"cpu"``, ``"cuda:0"``); all state and outputs live there.

    Call it once per frame, in order, with frame t's and t+1's images of both cameras and frame t's
    cloud. Images are (H, W) grey or (H, W, 3) RGB tensors (uint8 or float, 0-255); the points are
    (N, 3) metres, world frame, ``N <= config.max_points``. The call has no host synchronisation:
    the kept points themselves (a data-dependent size) come from :meth:`kept_points`.

    Inputs are first copied into the stage's buffers; the frame's work (:meth:`_step`) then reads
    and writes only those, so on CUDA it is recorded once as a CUDA graph (``config.cuda_graph``,
    after the background warm-up) and replayed each frame; in graph mode all ``max_points``
    slots are projected (the unused ones hold NaN), so size ``max_points`` to the clouds.

    Example:
        >>> stage = MotionStage(rig, (672, 608), MotionConfig(), "cuda:0")       # doctest: +SKIP
        >>> keep, mask_l, mask_r = stage(l0, l1, r0, r1, cloud)                    # doctest: +SKIP
    """

    def __init__(self, rig: StereoRig, image_size: tuple[int, int], config: MotionConfig = MotionConfig(),
                 device: str | torch.device = "cpu"):
        if config.camera_rule not in RULES:
            raise ValueError(f"camera_rule: expected one of {RULES}, got {config.camera_rule!r}")
        self.config = config
        self.device = torch.device(device)
        self.width, self.height = int(image_size[0]), int(image_size[1])
        if tuple(rig.image_size) != (self.width, self.height):
            raise ValueError(f"image_size {image_size} differs from the rig's {rig.image_size}")
        self.cameras = CameraTensors.stack([CameraTensors.from_model(rig.left, self.device),
                                            CameraTensors.from_model(rig.right, self.device)])
        self.farneback = Farneback((self.width, self.height), config.flow, self.device)
        self.background = MOG2((self.width, self.height), 2, 1, config.background, self.device)
        H, W = self.height, self.width
        self._frames_t = torch.zeros((2, H, W), device=self.device)
        self._frames_t1 = torch.zeros((2, H, W), device=self.device)
        self.masks = torch.zeros((2, H, W), device=self.device, dtype=torch.bool)
        self.keep = torch.zeros(config.max_points, device=self.device, dtype=torch.bool)
        self.flow = torch.zeros((2, 2, H, W), device=self.device)  # the last call's flow, pixels
        self._points = torch.zeros((config.max_points, 3), device=self.device)
        fmt = self.farneback.expansion_memory_format  # as expand makes them: copies keep the layout
        self._expansion_t = [torch.zeros((2, 5, lv.height, lv.width), device=self.device).contiguous(memory_format=fmt)
                             for lv in self.farneback.levels]
        # CPU: frame t+1's expansion goes straight into a second set, and the two swap roles
        # after each frame (no copy); the CUDA graph reads fixed buffers, so there t+1 is copied.
        self._expansion_t1 = [torch.zeros_like(b) for b in self._expansion_t] if self._cpu_threads(config) else None
        self._key_t1: tuple | None = None
        self._calls = 0
        self._pool = None
        if config.cpu_camera_threads and self.device.type == "cpu":
            self._pool = ImagePool(2, "stickwarp-motion")
        self._use_graph = bool(config.cuda_graph) and self.device.type == "cuda" and cuda_graphs_allowed()
        self._graph = None
        self.graph_error: str | None = None

    def _cpu_threads(self, config: MotionConfig) -> bool:
        return bool(config.cpu_camera_threads) and self.device.type == "cpu"

    @staticmethod
    def _key(a: torch.Tensor, b: torch.Tensor) -> tuple:
        return (a.data_ptr(), a._version, tuple(a.shape), b.data_ptr(), b._version, tuple(b.shape))

    def reset(self) -> None:
        """Start a new shot with the same cameras: forget the background model and the cache."""
        self.background.reset()
        self._key_t1 = None
        self._calls = 0

    def __call__(self, left_t: torch.Tensor, left_t1: torch.Tensor, right_t: torch.Tensor,
                 right_t1: torch.Tensor, points: torch.Tensor) -> MotionResult:
        """Prune frame t's cloud by the motion between frames t and t+1.

        Args:
            left_t, left_t1, right_t, right_t1: (H, W) or (H, W, 3) images, 0-255.
            points: frame t's cloud (N, 3), metres.

        Returns:
            :class:`MotionResult` ``(keep (N,), mask_left (H, W), mask_right (H, W))``.
        """
        cfg = self.config
        n = points.shape[0]
        if points.dim() != 2 or points.shape[1] != 3:
            raise ValueError(f"points: expected (N, 3), got {tuple(points.shape)}")
        if n > cfg.max_points:
            raise ValueError(f"points: {n} points exceed the stage's max_points={cfg.max_points}")
        for name, img in (("left_t", left_t), ("left_t1", left_t1), ("right_t", right_t), ("right_t1", right_t1)):
            if tuple(img.shape[:2]) != (self.height, self.width):
                raise ValueError(f"{name}: expected ({self.height}, {self.width}[, 3]), got {tuple(img.shape)}")

        key_t = self._key(left_t, right_t)
        cached = cfg.reuse_expansion and self._key_t1 is not None and key_t == self._key_t1
        use_background = cfg.use_background and self._calls >= cfg.background_warmup_frames
        if self._pool is not None and not self._use_graph:
            # CPU: one thread per camera, every op single-threaded (intra-op OpenMP off, restored
            # after). OpenMP's barriers are what made the stage 3-10x slower on the busy 2-core box
            # (a team waits for its descheduled thread at every op; see _step_threads).
            with single_threaded(self.device):
                self._copy_inputs(left_t, left_t1, right_t, right_t1)
                self._points[:n].copy_(points.to(self.device, torch.float32))
                self._step_threads(n, use_background, expand_t=not cached)
            self._calls += 1
            if cfg.reuse_expansion:
                self._key_t1 = self._key(left_t1, right_t1)
            return MotionResult(self.keep[:n], self.masks[0], self.masks[1])

        # Everything the step reads goes into the stage's own buffers first (eager copies).
        self._copy_inputs(left_t, left_t1, right_t, right_t1)
        if not cached:
            for buf, r in zip(self._expansion_t, self.farneback.expand(self._frames_t)):
                buf.copy_(r)
        if self._use_graph and use_background:
            self._points[:n].copy_(points.to(self.device, torch.float32))
            self._points[n:].fill_(float("nan"))  # not seen by any camera: never kept
            # The background update (one Warp launch) runs eagerly before the graph, which reads
            # its mask buffer: Warp needs no part in the torch capture.
            self.background(self._frames_t)
            if self._graph is None:
                self._capture()
            if self._graph is not None:
                self._graph.replay()
            else:
                self._step(None, True, update_background=False)
        else:
            self._points[:n].copy_(points.to(self.device, torch.float32))
            self._step(n, use_background)
        self._calls += 1
        if cfg.reuse_expansion:
            self._key_t1 = self._key(left_t1, right_t1)
        return MotionResult(self.keep[:n], self.masks[0], self.masks[1])

    def _copy_inputs(self, left_t: torch.Tensor, left_t1: torch.Tensor, right_t: torch.Tensor,
                     right_t1: torch.Tensor) -> None:
        for buf, img in ((self._frames_t[0], left_t), (self._frames_t[1], right_t),
                         (self._frames_t1[0], left_t1), (self._frames_t1[1], right_t1)):
            if img.dim() == 2:
                buf.copy_(img)  # the conversion to float32 and the device copy in one op
            else:
                buf.copy_(to_grey(img, self.device))

    def _step(self, n: int | None, use_background: bool, update_background: bool = True) -> None:
        """The frame's work on the stage's buffers only (capturable): n points, or all with None.
        With ``update_background=False`` the background model was updated for this frame already."""
        cfg, fb = self.config, self.farneback
        with_background = cfg.use_background and use_background
        R1 = fb.expand(self._frames_t1)
        self.flow.copy_(fb.flow_from_expansions(self._expansion_t, R1))
        foreground = None
        if cfg.use_background:
            bg_mask = self.background(self._frames_t) if update_background else self.background.mask
            foreground = bg_mask == FOREGROUND  # the model is updated in every frame
        self.masks.copy_(motion_mask(self.flow, foreground if with_background else None,
                                     threshold=cfg.flow_threshold, cap_px=cfg.flow_threshold_cap_px,
                                     dilate_px=cfg.dilate_px))
        rule = cfg.camera_rule if with_background else cfg.flow_only_camera_rule
        points = self._points if n is None else self._points[:n]
        keep = self.keep if n is None else self.keep[:n]
        keep.copy_(points_on_masks(points, self.cameras, self.masks, rule=rule))
        for buf, r in zip(self._expansion_t, R1):  # frame t+1 is the next call's frame t
            buf.copy_(r)

    def _step_threads(self, n: int, use_background: bool, expand_t: bool) -> None:
        """CPU: the frame's work with each camera in its own thread (torch single-threaded).

        Per camera: the expansion of frame t+1 (and of t after a cache miss), the flow, that
        camera's MOG2 update (one Warp launch, no GIL) and its mask; then each thread prunes half
        of the cloud against both masks. Every op runs on one core with no OpenMP team, so a
        thread that the busy machine deschedules delays only its own camera; with two OpenMP
        threads per op, as before, each of the few hundred ops per frame waited at a barrier for
        the slower thread: on the shared 2-core box under load that measured 1.3 s per frame
        (6.6 s batched) against 0.5 s single-threaded, for the same work.
        """
        cfg, fb = self.config, self.farneback
        with_background = cfg.use_background and use_background
        background = self.background
        split = cfg.use_background and background._warp is not None
        bg_mask = None
        if cfg.use_background:
            if split:
                background.prepare(self._frames_t)  # the frame counter advances once per frame
            else:
                bg_mask = background(self._frames_t)

        def camera(i: int) -> None:
            R0 = [r[i:i + 1] for r in self._expansion_t]
            if expand_t:
                fb.expand(self._frames_t[i:i + 1], out=R0)
            R1 = fb.expand(self._frames_t1[i:i + 1], out=[r[i:i + 1] for r in self._expansion_t1])
            flow = self.flow[i:i + 1]
            flow.copy_(fb.flow_from_expansions(R0, R1))
            fg = None
            if cfg.use_background:
                mask = background.update_streams(i, i + 1) if split else bg_mask
                fg = mask[i:i + 1] == FOREGROUND  # the model is updated in every frame
            self.masks[i:i + 1].copy_(motion_mask(flow, fg if with_background else None, threshold=cfg.flow_threshold,
                                                  cap_px=cfg.flow_threshold_cap_px, dilate_px=cfg.dilate_px))

        self._pool.map(camera, range(2))
        # frame t+1 is the next call's frame t
        self._expansion_t, self._expansion_t1 = self._expansion_t1, self._expansion_t
        rule = cfg.camera_rule if with_background else cfg.flow_only_camera_rule
        half = (n + 1) // 2

        def prune(part: int) -> None:
            a, b = (0, half) if part == 0 else (half, n)
            if b > a:
                self.keep[a:b].copy_(points_on_masks(self._points[a:b], self.cameras, self.masks, rule=rule))

        self._pool.map(prune, range(2))

    def _capture(self) -> None:
        """Record the steady-state step in a CUDA graph (the eager frames before it warmed it up).

        The capture records without running, so the background model is not advanced by it; if
        capture fails the stage stays eager.
        """
        graph = torch.cuda.CUDAGraph()
        stream = torch.cuda.Stream(self.device)
        try:
            with torch.cuda.stream(stream):
                self.farneback.wp_stream()  # its Warp twin, made outside the capture (Warp's recipe)
            stream.wait_stream(torch.cuda.current_stream(self.device))
            with torch.cuda.graph(graph, stream=stream):
                self._step(None, True, update_background=False)
            torch.cuda.current_stream(self.device).wait_stream(stream)
        except Exception as exc:  # noqa: BLE001 - an optimisation only: fall back to eager frames
            self._graph, self._use_graph = None, False
            self.graph_error = repr(exc)
            return
        self._graph = graph

    def kept_points(self, points: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        """``points[keep]``: the pruned cloud (M, 3). Synchronises (its size is data-dependent).

        On CPU single-threaded like the rest of the stage: the boolean index with two OpenMP
        threads took 40-50 ms on the loaded 2-core box (about 1 ms alone)."""
        with single_threaded(self.device):
            return points.to(self.device)[keep]
