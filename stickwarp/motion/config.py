"""Configuration of the motion stage (thesis section 4.4.1, "Pruning: Based on Motion")."""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["FarnebackConfig", "MOG2Config", "MotionConfig"]


@dataclass(frozen=True)
class FarnebackConfig:
    """Dense Farnebäck optical flow, parameters as ``cv2.calcOpticalFlowFarneback``'s.

    Thesis defaults (section 4.4.1): a pyramid of "2 levels" at scale 0.5, an averaging window of
    15 pixels, 3 iterations per level, a polynomial neighbourhood of "size 8".

    Attributes:
        pyr_scale: image scale between pyramid levels (< 1).
        levels: OpenCV's ``levels`` argument. Passed as 2, as the thesis did with OpenCV; note that
            OpenCV builds ``levels + 1`` images (scales 1, 0.5, 0.25 at 672x608), fewer if a level
            would be under 32 pixels; we do exactly the same.
        winsize_px: averaging window, pixels (box filter, or Gaussian with ``gaussian_window``).
            For an even size OpenCV sums ``2 (winsize // 2) + 1`` pixels and divides by
            ``winsize^2``; so do we.
        iterations: flow updates per pyramid level.
        poly_n: half-width ``n`` of the polynomial-expansion neighbourhood (the kernel spans
            ``2 n + 1`` pixels, OpenCV's ``poly_n``). OpenCV documents 5 and 7 (its OpenCL and CUDA
            paths accept nothing else). The thesis's "size 8" is mapped to the nearest valid value,
            7 (a 15-pixel support, the closest to a neighbourhood of 8 pixels either side), with
            OpenCV's recommended ``poly_sigma`` for it. Any ``n >= 1`` works here, like OpenCV's CPU path.
        poly_sigma_px: standard deviation of the applicability Gaussian of the expansion, pixels
            (OpenCV recommends 1.1 for ``poly_n`` 5 and 1.5 for 7).
        gaussian_window: ``cv2.OPTFLOW_FARNEBACK_GAUSSIAN`` (Gaussian averaging window, sigma
            ``0.3 * (winsize // 2)``) instead of the box filter. OpenCV's default is off, as here.
    """

    pyr_scale: float = 0.5
    levels: int = 2
    winsize_px: int = 15
    iterations: int = 3
    poly_n: int = 7
    poly_sigma_px: float = 1.5
    gaussian_window: bool = False

    def opencv_args(self) -> tuple[float, int, int, int, int, float, int]:
        """The positional arguments of ``cv2.calcOpticalFlowFarneback`` after ``flow``."""
        flags = 256 if self.gaussian_window else 0  # cv2.OPTFLOW_FARNEBACK_GAUSSIAN
        return (self.pyr_scale, self.levels, self.winsize_px, self.iterations, self.poly_n,
                self.poly_sigma_px, flags)


@dataclass(frozen=True)
class MOG2Config:
    """Zivkovic's adaptive Gaussian-mixture background model, as ``cv2.createBackgroundSubtractorMOG2``.

    Attributes:
        history_frames: frames of history; learning rate ``1 / min(2 * nframes, history)``.
        var_threshold: squared Mahalanobis distance under which a pixel is background (Tb).
        var_threshold_gen: squared distance under which a sample updates a mode (Tg).
        n_mixtures: Gaussians per pixel.
        background_ratio: weight share of the modes that make the background (TB).
        var_init, var_min, var_max: initial and clamp variance of a mode, grey levels squared.
        complexity_reduction: Zivkovic's CT prior (mode pruning).
        detect_shadows: mark darker copies of the background as shadow (OpenCV's default is on).
            Off here: on grey images OpenCV's colour-distortion test is zero, so any pixel between
            ``shadow_threshold`` and 1 times a background mode becomes "shadow", which would throw
            away a stick that is darker than the floor behind it. Shadows that move are removed
            later by the proximity pruning; static ones are background anyway.
        shadow_threshold: tau, how much darker a shadow may be.
        learning_rate: fixed learning rate, or negative for OpenCV's automatic one.
        backend: ``"warp"``: one Warp kernel per frame (``kernels/motion.py``, a thread per pixel
            running OpenCV's loop: 20-30x faster than the tensor ops on a 2-core CPU, one launch on
            CUDA); ``"torch"``: the same update as batched torch tensor ops (per-mode masks and a
            gather). Both match OpenCV pixel for pixel in the tests.
    """

    history_frames: int = 500
    var_threshold: float = 16.0
    var_threshold_gen: float = 9.0
    n_mixtures: int = 5
    background_ratio: float = 0.9
    var_init: float = 15.0
    var_min: float = 4.0
    var_max: float = 75.0
    complexity_reduction: float = 0.05
    detect_shadows: bool = False
    shadow_threshold: float = 0.5
    learning_rate: float = -1.0
    backend: str = "warp"


@dataclass(frozen=True)
class MotionConfig:
    """The motion stage: flow + background mask -> back-projection pruning.

    Attributes:
        flow: Farnebäck parameters.
        background: MOG2 parameters.
        flow_threshold: threshold on the flow magnitude normalised to [0, 1] per frame pair and
            camera (min-max, as ``cv2.normalize(..., NORM_MINMAX)``); thesis value 0.05.
        flow_threshold_cap_px: ceiling on that threshold in pixels of flow (None: the thesis's
            plain rule). A puck crossing the image at 20 px per frame sets the maximum, and 5% of it
            would drop a shaft moving at 0.8 px per frame; with the stick's blade setting the
            maximum (5-10 px per frame) the cap changes nothing.
        use_background: AND the flow mask with the MOG2 foreground (thesis: yes).
        background_warmup_frames: frames at the start of a shot whose mask is the flow mask alone
            (the background model is still updated). OpenCV's MOG2 learns at ``1 / (2 n)`` for the
            first frames, so a stick that swept a pixel a few frames ago is "background" there
            until the weights settle (at 275 fps a shot starts moving within a few frames). 10 by
            default (0 is the thesis's behaviour); see ``flow_only_camera_rule``.
        dilate_px: radius of a square dilation of the final mask (0: none). The shaft is 2-4 pixels
            wide at 672x608, MOG2 only sees the parts that differ from the background behind them
            (a white stripe on white ice does not) and the reconstructed points scatter around the
            surface, so the AND of the two masks is fragmented along the stick; 3 pixels keep
            94-96% of the stick points of the synthetic shots (68% undilated) and still remove
            96-97% of the static points.
        camera_rule: how the two cameras' masks combine per point: ``"any"`` keeps a point that
            lies on the mask of at least one camera that sees it, ``"all"`` one that lies on the
            mask of every camera that sees it. Default ``"all"`` (the thesis compares the projections
            with "the masked images" and leaves the rule open): with ``"any"`` the floor and wall that leak through one camera's mask add
            ~3,300 static points to the ~250 of the stick on generated slap frames (floor points
            within 3 cm of the blade among them); ``"all"`` keeps ~200 of them, and 86-96% of the
            stick points against 99-100% (a part that one camera sees still or hidden is lost; the
            proximity pruning and skeleton need the stick's shape, not every point).
        flow_only_camera_rule: ``camera_rule`` for the frames whose mask is the flow mask alone
            (warm-up, or ``use_background`` off). ``"all"``: without the background AND, the flow
            mask also holds the smear around every moving object, and asking both cameras removes
            most of it (on the synthetic shots 99% of the static points instead of 92%, keeping
            93% of the stick points instead of 97-99%).
        max_points: capacity of the stage's point buffers (points per cloud).
        cpu_camera_threads: on CPU, run the two cameras' flow in two threads with torch's
            intra-op threads set to 1 for that part (restored after): 2x faster on a busy 2-core
            machine than one batched call with two OpenMP threads per op.
        cuda_graph: on CUDA, record the steady-state frame in a CUDA graph and replay it
            (launch overhead dominates the stage's few hundred small kernels).
        reuse_expansion: reuse the polynomial expansion of the previous call's t+1 images when
            this call's t images are the same tensors (same storage and version counter), which
            halves the expansion work of a streaming loop. Write new frames with torch ops or pass
            new tensors (a write through a numpy view does not bump the version).
    """

    flow: FarnebackConfig = field(default_factory=FarnebackConfig)
    background: MOG2Config = field(default_factory=MOG2Config)
    flow_threshold: float = 0.05
    flow_threshold_cap_px: float | None = 0.5
    use_background: bool = True
    background_warmup_frames: int = 10
    dilate_px: int = 3
    camera_rule: str = "all"
    flow_only_camera_rule: str = "all"
    reuse_expansion: bool = True
    max_points: int = 200_000
    cpu_camera_threads: bool = True
    cuda_graph: bool = True
