"""Dense stereo reconstruction of one frame: rectify, match (OpenCV SGBM), triangulate to the world.

Geometry (OpenCV conventions throughout). The left camera maps world points ``X`` to
``x_l = R_l X + t_l``; ``cv2.stereoRectify`` gives rotations ``R1``, ``R2`` to two rectified
cameras of a common orientation, ``x_r1 = R1 x_l``, the right one displaced by ``(T_x, 0, 0)``
(``T_x = -b``, b the baseline). A rectified pixel is ``(f X/Z + c_x, f Y/Z + c_y)`` per camera
and the disparity ``D = x_left - x_right = f b / Z + (c_x1 - c_x2)``; ``cv2.reprojectImageTo3D``
with ``Q`` inverts it to ``x_r1``, and ``X = R_l^T (R1^T x_r1 - t_l)``.

The rectified image layout is ours, not stereoRectify's: both cameras keep the mean focal length,
the rows cover what both cameras see, and the principal points are placed so that the disparity
search starts at 0 for the far end of the depth range and every left pixel can search the whole
range. (SGBM leaves the first ``minDisparity + numDisparities - 1`` columns of its left image
without disparity; with 272 disparities that would be the left 40 % of a 672-pixel image, so the
layout pads the left image by the search width instead.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from stickwarp.camera.model import CameraModel, StereoRig
from stickwarp.stereo.config import StereoConfig

__all__ = ["StereoError", "Rectification", "StereoCloud", "rectify_rig", "rectify_images", "match_disparity",
           "disparity_to_points", "reconstruct_pair"]

_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
          "hh": cv2.STEREO_SGBM_MODE_HH, "hh4": cv2.STEREO_SGBM_MODE_HH4}


class StereoError(ValueError):
    """The rig or the images cannot be reconstructed; the message names the field and what was expected."""


@dataclass(frozen=True)
class Rectification:
    """A rig's rectification and disparity search, computed once per shot (:func:`rectify_rig`).

    Attributes:
        image_size: the cameras' ``(width, height)``, pixels.
        size: the rectified images' ``(width, height)``, pixels.
        R1, R2: (3, 3) left / right camera -> rectified camera rotations (``cv2.stereoRectify``).
        P1, P2: (3, 4) rectified projection matrices (rectified-left coordinates -> pixels).
        Q: (4, 4) disparity-to-depth matrix: ``(x, y, D, 1) -> (X, Y, Z, W)`` rectified-left metres.
        focal_px: rectified focal length, pixels. baseline_m: ``|T_x|``, metres.
        min_disparity, num_disparities: SGBM's search ``[min, min + num)``, pixels.
        offset_px: ``c_x1 - c_x2``: pixel disparity ``D = f b / Z + offset_px``.
        world_R, world_t: rectified-left -> world, ``X = world_R @ x_r1 + world_t`` (metres).
        maps_left, maps_right: ``cv2.initUndistortRectifyMap`` maps (CV_16SC2 + CV_16UC1).
        valid_left, valid_right: (H', W') bool, rectified pixels that see inside the camera's image.
        right_columns: first and last column of the rectified right image that see its camera's image.
    """

    image_size: tuple[int, int]
    size: tuple[int, int]
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    focal_px: float
    baseline_m: float
    min_disparity: int
    num_disparities: int
    offset_px: float
    world_R: np.ndarray
    world_t: np.ndarray
    maps_left: tuple[np.ndarray, np.ndarray]
    maps_right: tuple[np.ndarray, np.ndarray]
    valid_left: np.ndarray
    valid_right: np.ndarray
    right_columns: tuple[int, int]

    def disparity_of_depth(self, z_m: np.ndarray | float) -> np.ndarray | float:
        """Pixel disparity of rectified depth ``z_m`` (metres): ``f b / z + offset``."""
        return self.focal_px * self.baseline_m / np.asarray(z_m, dtype=np.float64) + self.offset_px

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) metres -> rectified pixels of the left and right images, each (N, 2)."""
        X = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        xr = (X - self.world_t) @ self.world_R  # world_R^T (X - t): rectified-left coordinates
        h = np.concatenate([xr, np.ones((len(xr), 1))], axis=1)
        out = []
        for P in (self.P1, self.P2):
            p = h @ P.T
            out.append(p[:, :2] / p[:, 2:3])
        return out[0], out[1]


@dataclass(frozen=True)
class StereoCloud:
    """One frame's reconstructed cloud, like :meth:`stickwarp.io.Shot.cloud`'s.

    Attributes:
        points: (N, 3) float32 world coordinates, metres.
        colors: (N, 3) uint8, from the left image.
        valid_pixels: valid disparities before subsampling (N <= valid_pixels).
        matched_fraction: ``valid_pixels`` over the rectified left pixels that see the image.
    """

    points: np.ndarray
    colors: np.ndarray
    valid_pixels: int
    matched_fraction: float


def _check_camera(cam: CameraModel, side: str) -> None:
    K = np.asarray(cam.K)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise StereoError(f"rig.{side}.K: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
    R = np.asarray(cam.R)
    if not np.isfinite(R).all() or np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or np.linalg.det(R) <= 0:
        raise StereoError(f"rig.{side}.R: expected a rotation matrix, got {R.tolist()}")
    if not np.isfinite(cam.t).all() or not np.isfinite(cam.dist).all():
        raise StereoError(f"rig.{side}: expected finite t and dist")


def _content_box(cam: CameraModel, R_rect: np.ndarray, focal: float) -> tuple[float, float, float, float]:
    """(u0, u1, v0, v1): the camera's image border in rectified coordinates ``f X/Z, f Y/Z``."""
    w, h = cam.image_size
    xs = np.linspace(-0.5, w - 0.5, 65)
    ys = np.linspace(-0.5, h - 0.5, 65)
    border = np.concatenate([np.stack([xs, np.full_like(xs, -0.5)], 1), np.stack([xs, np.full_like(xs, h - 0.5)], 1),
                             np.stack([np.full_like(ys, -0.5), ys], 1), np.stack([np.full_like(ys, w - 0.5), ys], 1)])
    P = np.array([[focal, 0.0, 0.0], [0.0, focal, 0.0], [0.0, 0.0, 1.0]])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-6)
    uv = cv2.undistortPoints(border.reshape(-1, 1, 2), cam.K, cam.dist, R=R_rect, P=P, criteria=crit).reshape(-1, 2)
    return float(uv[:, 0].min()), float(uv[:, 0].max()), float(uv[:, 1].min()), float(uv[:, 1].max())


def rectify_rig(rig: StereoRig, *, min_depth_m: float = 2.2, max_depth_m: float = 8.0, block_size_px: int = 3) -> Rectification:
    """The rectification of a side-by-side rig and its disparity search for a depth range.

    Args:
        rig: the calibrated cameras (world -> camera ``x = R X + t``, metres); the right camera must
            sit beside the left one (horizontal baseline after rectification).
        min_depth_m, max_depth_m: the scene's depth range (rectified optical axis), metres.
        block_size_px: the matcher's block (the valid region keeps half a block clear).

    Returns:
        The :class:`Rectification` (maps included: ~10 MB for 672x608 images).

    Raises:
        StereoError: a camera that is not a valid pinhole model, cameras of different image
            sizes, coincident camera centres or a vertical baseline.
    """
    if not 0 < min_depth_m < max_depth_m:
        raise StereoError(f"min_depth_m, max_depth_m: expected 0 < min < max, got {min_depth_m}, {max_depth_m}")
    L, Rc = rig.left, rig.right
    _check_camera(L, "left")
    _check_camera(Rc, "right")
    if L.image_size != Rc.image_size:
        raise StereoError(f"rig.right.image_size: expected {L.image_size} like the left camera, got {Rc.image_size}")
    size = L.image_size
    R = Rc.R @ L.R.T  # left camera -> right camera: x_r = R x_l + T
    T = Rc.t - R @ L.t
    b = float(np.linalg.norm(T))
    if not b > 1e-6:
        raise StereoError(f"rig: expected two camera centres apart (a baseline), got {b:.3g} m between them")
    R1, R2, _, _, _, _, _ = cv2.stereoRectify(L.K, L.dist, Rc.K, Rc.dist, size, R, T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    tr = R2 @ T  # the right rectified camera in rectified-left coordinates (times -1)
    if abs(tr[0]) < 0.9 * b:
        raise StereoError(f"rig: expected the right camera beside the left one (horizontal baseline), got the offset "
                          f"{np.round(tr, 4).tolist()} m in rectified coordinates: a vertical rig is not supported")
    if tr[0] > 0:
        raise StereoError("rig: expected the 'right' camera to the right of the 'left' one (swap left and right in the shot)")
    f = float(np.mean([L.K[0, 0], L.K[1, 1], Rc.K[0, 0], Rc.K[1, 1]]))
    baseline = float(-tr[0])

    uL0, uL1, vL0, vL1 = _content_box(L, R1, f)
    uR0, uR1, vR0, vR1 = _content_box(Rc, R2, f)
    v0, v1 = max(vL0, vR0), min(vL1, vR1)
    dmin, dmax = f * baseline / max_depth_m, f * baseline / min_depth_m
    a, bb = max(uL0, uR0 + dmin), min(uL1, uR1 + dmax)  # left columns the right camera can see in range
    if v1 - v0 < 16 or bb - a < 16:
        raise StereoError("rig: expected cameras that see a common part of the scene between min_depth_m and "
                          f"max_depth_m ({min_depth_m}-{max_depth_m} m); the rectified views overlap by "
                          f"{max(v1 - v0, 0):.0f} rows x {max(bb - a, 0):.0f} columns")
    off = math.floor(dmin)
    num = 16 * math.ceil((dmax - off + 2) / 16)
    half = block_size_px // 2
    cy = -math.floor(v0)
    height = math.ceil(v1) - math.floor(v0) + 1
    cxl = float(num + half - math.floor(a))  # the leftmost useful left pixel can search the whole range
    cxr = cxl + off  # D = f b / Z + cxl - cxr = f b / Z - off in [0, num)
    width = math.ceil(bb + cxl) + half + 1
    P1 = np.array([[f, 0.0, cxl, 0.0], [0.0, f, cy, 0.0], [0.0, 0.0, 1.0, 0.0]])
    P2 = np.array([[f, 0.0, cxr, -f * baseline], [0.0, f, cy, 0.0], [0.0, 0.0, 1.0, 0.0]])
    Tx = -baseline
    Q = np.array([[1.0, 0.0, 0.0, -cxl], [0.0, 1.0, 0.0, -cy], [0.0, 0.0, 0.0, f], [0.0, 0.0, -1.0 / Tx, (cxl - cxr) / Tx]])
    rsize = (int(width), int(height))
    maps_l = cv2.initUndistortRectifyMap(L.K, L.dist, R1, P1[:, :3], rsize, cv2.CV_16SC2)
    maps_r = cv2.initUndistortRectifyMap(Rc.K, Rc.dist, R2, P2[:, :3], rsize, cv2.CV_16SC2)
    ones = np.full((size[1], size[0]), 255, np.uint8)
    valid_l = cv2.remap(ones, *maps_l, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    valid_r = cv2.remap(ones, *maps_r, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    world_R = (R1 @ L.R).T
    world_t = L.center
    cols = np.flatnonzero(valid_r.any(axis=0))
    return Rectification(size, rsize, R1, R2, P1, P2, Q, f, baseline, 0, int(num), float(cxl - cxr), world_R, world_t,
                         maps_l, maps_r, valid_l, valid_r, (int(cols[0]), int(cols[-1])))


def _check_image(img: np.ndarray, side: str, size: tuple[int, int]) -> np.ndarray:
    a = np.asarray(img)
    w, h = size
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3)):
        raise StereoError(f"{side}: expected a uint8 (H, W) grey or (H, W, 3) RGB image, got {a.dtype} {a.shape}")
    if a.shape[0] != h or a.shape[1] != w:
        raise StereoError(f"{side}: expected {w}x{h} pixels as the cameras' image_size, got {a.shape[1]}x{a.shape[0]}")
    return a[:, :, 0] if a.ndim == 3 and a.shape[2] == 1 else a


def rectify_images(left: np.ndarray, right: np.ndarray, rect: Rectification) -> tuple[np.ndarray, np.ndarray]:
    """Undistort and rectify a stereo pair: uint8 (H, W[, 3]) each -> uint8 (H', W'[, 3]) each (bilinear)."""
    left = _check_image(left, "left", rect.image_size)
    right = _check_image(right, "right", rect.image_size)
    lr = cv2.remap(left, *rect.maps_left, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    rr = cv2.remap(right, *rect.maps_right, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return lr, rr


def _grey(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img


def make_matcher(rect: Rectification, config: StereoConfig, channels: int = 1) -> cv2.StereoSGBM:
    """OpenCV's semi-global matcher for ``rect``'s disparity search and ``config``'s settings."""
    bs = config.block_size_px
    return cv2.StereoSGBM_create(
        minDisparity=rect.min_disparity, numDisparities=rect.num_disparities, blockSize=bs,
        P1=int(round(config.p1_per_px2 * channels * bs * bs)), P2=int(round(config.p2_per_px2 * channels * bs * bs)),
        disp12MaxDiff=-1, preFilterCap=int(config.pre_filter_cap),
        uniquenessRatio=int(config.uniqueness_pct), speckleWindowSize=int(config.speckle_window_px),
        speckleRange=int(config.speckle_range_px), mode=_MODES[config.mode])


def _right_disparity(l8: np.ndarray, r8: np.ndarray, rect: Rectification, config: StereoConfig,
                     matcher: cv2.StereoSGBM) -> np.ndarray:
    """The right image's disparities (H', W') float32 (-1 where none): the mirrored pair, matched the same way.

    Mirrored, the right image comes first and SGBM leaves its first ``num_disparities`` columns
    (the right image's last ones) without disparity: the window of columns the right camera sees
    is padded by what it lacks of that margin, and the columns left of it are not matched at all.
    """
    h, w = r8.shape[:2]
    c0, c_last = rect.right_columns
    c1 = w - 1  # a right column's match lies at or to the right of it
    pad = max(0, rect.num_disparities + config.block_size_px // 2 - (c1 - c_last))
    widths = ((0, 0), (pad, 0)) + (((0, 0),) if r8.ndim == 3 else ())
    rm = np.ascontiguousarray(np.pad(r8[:, c0:c1 + 1][:, ::-1], widths))
    lm = np.ascontiguousarray(np.pad(l8[:, c0:c1 + 1][:, ::-1], widths))
    window = matcher.compute(rm, lm)[:, pad:][:, ::-1].astype(np.float32) * (1.0 / 16.0)
    out = np.full((h, w), -1.0, np.float32)
    out[:, c0:c1 + 1] = window
    return out


def match_disparity(left_rect: np.ndarray, right_rect: np.ndarray, rect: Rectification, config: StereoConfig,
                    matcher: cv2.StereoSGBM | None = None) -> np.ndarray:
    """Dense disparity of a rectified pair: (H', W') float32 pixels, NaN where there is none.

    Kept: matched pixels strictly inside the search range (a match at its ends is the range
    clipping something nearer or farther) whose left and right pixels both see their image.
    """
    if config.colour_matching and left_rect.ndim == 3:
        l8, r8 = cv2.cvtColor(left_rect, cv2.COLOR_RGB2BGR), cv2.cvtColor(right_rect, cv2.COLOR_RGB2BGR)
    else:
        l8, r8 = _grey(left_rect), _grey(right_rect)
    matcher = matcher or make_matcher(rect, config, 3 if l8.ndim == 3 else 1)
    raw = matcher.compute(l8, r8)  # int16, 16 x disparity; (min - 1) * 16 where none
    d = raw.astype(np.float32) * (1.0 / 16.0)
    lo, hi = rect.min_disparity, rect.min_disparity + rect.num_disparities - 1
    ok = (d > lo) & (d < hi) & rect.valid_left
    h, w = d.shape
    xs = np.arange(w, dtype=np.float32)[None, :]
    xr = np.rint(xs - np.where(ok, d, 0.0)).astype(np.int32)
    inside = (xr >= 0) & (xr < w)
    xr = np.clip(xr, 0, w - 1)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    ok &= inside & rect.valid_right[rows, xr]
    if config.lr_max_diff_px >= 0:
        dr = _right_disparity(l8, r8, rect, config, matcher)
        d_back = dr[rows, xr]
        ok &= (d_back > lo) & (np.abs(d_back - d) <= config.lr_max_diff_px)
    d[~ok] = np.nan
    if config.edge_band_px > 0:
        d = _drop_edges(d, config.edge_band_px, config.edge_jump_px)
    return d


def _drop_edges(d: np.ndarray, band_px: int, jump_px: float) -> np.ndarray:
    """``d`` with NaN wherever a disparity within ``band_px`` pixels is lower by more than ``jump_px``.

    Block matching fattens a near object: background pixels beside its silhouette take its
    disparity. Those pixels, and the object's own outermost ones, lie on the high side of a
    disparity step; the background beyond the step keeps its points.
    """
    k = np.ones((2 * band_px + 1, 2 * band_px + 1), np.uint8)
    ok = np.isfinite(d)
    lo = cv2.erode(np.where(ok, d, 1e6).astype(np.float32), k)
    d = d.copy()
    d[ok & (d - lo > jump_px)] = np.nan
    return d


def disparity_to_points(disparity: np.ndarray, rect: Rectification, *, min_depth_m: float, max_depth_m: float
                        ) -> tuple[np.ndarray, np.ndarray]:
    """World points of a disparity map (``cv2.reprojectImageTo3D`` with ``rect.Q``).

    Args:
        disparity: (H', W') float32 pixels, NaN where there is none.
        rect: the rectification it was matched in.
        min_depth_m, max_depth_m: points outside this rectified depth range are dropped, metres.

    Returns:
        ``points`` (N, 3) float64 world metres and ``pixels`` (N,) int64 row-major indices of the
        rectified left image they come from, in row-major order.
    """
    ok = np.isfinite(disparity)
    disp = np.where(ok, disparity, 0).astype(np.float32)
    xyz = cv2.reprojectImageTo3D(disp, rect.Q, handleMissingValues=False)  # rectified-left metres
    flat = ok.reshape(-1)
    pix = np.flatnonzero(flat)
    xr = xyz.reshape(-1, 3)[pix].astype(np.float64)
    z = xr[:, 2]
    keep = (z >= min_depth_m) & (z <= max_depth_m) & np.isfinite(xr).all(axis=1)
    xr, pix = xr[keep], pix[keep]
    return xr @ rect.world_R.T + rect.world_t, pix


def reconstruct_pair(left: np.ndarray, right: np.ndarray, rect: Rectification, config: StereoConfig,
                     matcher: cv2.StereoSGBM | None = None) -> StereoCloud:
    """One frame's cloud from its stereo pair.

    Args:
        left, right: uint8 (H, W) grey or (H, W, 3) RGB images of the rig's cameras (``rect.image_size``).
        rect: :func:`rectify_rig` of the shot's rig.
        config: matching, filtering and subsampling settings.
        matcher: a reusable :func:`make_matcher` (made here if ``None``).

    Returns:
        A :class:`StereoCloud`: world points (N, 3) float32 metres, N <= ``config.max_points``,
        colours (N, 3) uint8 from the left image.

    Raises:
        StereoError: images of the wrong size or type (naming ``left`` / ``right``).
    """
    lr, rr = rectify_images(left, right, rect)
    disp = match_disparity(lr, rr, rect, config, matcher)
    points, pix = disparity_to_points(disp, rect, min_depth_m=config.min_depth_m, max_depth_m=config.max_depth_m)
    n_valid = len(points)
    if n_valid > config.max_points:
        rng = np.random.default_rng(config.seed)
        pick = np.sort(rng.choice(n_valid, size=config.max_points, replace=False))
        points, pix = points[pick], pix[pick]
    colours = lr.reshape(-1, lr.shape[2]) if lr.ndim == 3 else lr.reshape(-1, 1)
    colours = colours[pix]
    if colours.shape[1] == 1:
        colours = np.repeat(colours, 3, axis=1)
    seen = int(rect.valid_left.sum())
    return StereoCloud(points.astype(np.float32), np.ascontiguousarray(colours, dtype=np.uint8), n_valid,
                       n_valid / max(seen, 1))
