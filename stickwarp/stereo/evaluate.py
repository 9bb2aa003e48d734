"""Accuracy of a cloud against a generated shot's truth: the scene's planes and the true stick.

The generated scene (:mod:`stickwarp.synth`) has the ice on the plane z = 0 and the wall on the
plane y = ``SynthConfig.wall_y_m``, and every left pixel's object is known. A disparity error ``e``
(pixels) moves a point off its plane by ``e |n . ray| Z^2 / (f b cos)`` (:func:`plane_residuals`),
so residual over that factor is the disparity error a point implies: the figure that compares a
reconstruction with the generator's own clouds (``SynthConfig.disparity_sigma_px`` of noise) at
any depth.
"""

from __future__ import annotations

import cv2
import numpy as np

from stickwarp.camera.model import CameraModel

__all__ = ["point_labels", "plane_residuals", "cloud_accuracy"]


def point_labels(points: np.ndarray, cam: CameraModel, label_image: np.ndarray) -> np.ndarray:
    """(N,) uint8: the label of the left-image pixel each world point (N, 3, metres) projects to.

    A point reconstructed from the left camera lies on its pixel's ray whatever its depth, so
    projecting it back (OpenCV's distortion model) finds its source pixel; 0 outside the image.
    """
    rvec, _ = cv2.Rodrigues(cam.R)
    uv, _ = cv2.projectPoints(np.asarray(points, np.float64).reshape(-1, 1, 3), rvec, cam.t, cam.K, cam.dist)
    uv = np.rint(uv.reshape(-1, 2)).astype(np.int64)
    h, w = label_image.shape
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    out = np.zeros(len(uv), np.uint8)
    out[ok] = label_image[uv[ok, 1], uv[ok, 0]]
    return out


def plane_residuals(points: np.ndarray, normal: np.ndarray, offset: float, centre: np.ndarray, axis: np.ndarray,
                    focal_px: float, baseline_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Distances of points (N, 3) to the plane ``n . X = offset`` (metres), and how far one pixel of
    disparity error moves each point off the plane along its ray (metres per pixel), both (N,).

    Depth along the optical ``axis`` (unit, world) of a camera at ``centre`` is ``Z = f b / d``: one
    pixel moves a point ``Z^2 / (f b)`` in depth, ``Z^2 / (f b cos)`` along its ray (cos: the ray's
    angle to the axis) and ``|n . ray| Z^2 / (f b cos)`` off the plane.
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    resid = np.abs(p @ n - offset)
    rays = p - np.asarray(centre, np.float64)
    dist = np.linalg.norm(rays, axis=1)
    rays = rays / dist[:, None]
    cos = rays @ np.asarray(axis, np.float64)
    z = dist * cos
    per_px = np.abs(rays @ n) * z * z / (focal_px * baseline_m * cos)
    return resid, per_px


def cloud_accuracy(points: np.ndarray, labels: np.ndarray, stick_vertices: np.ndarray, *, centre: np.ndarray,
                   axis: np.ndarray, focal_px: float, baseline_m: float, wall_y_m: float) -> dict[str, float]:
    """A cloud's figures against the truth (plain floats; lengths in mm, disparities in px).

    Args:
        points: (N, 3) world metres. labels: (N,) uint8 per point (:mod:`stickwarp.synth.labels`).
        stick_vertices: (V, 3) the true deformed stick surface's vertices, world metres.
        centre, axis: the left camera's centre and the (rectified) optical axis, world.
        focal_px, baseline_m: the stereo geometry. wall_y_m: the wall's plane.

    Returns:
        per plane (``floor``, ``wall``): points, median implied disparity error (px), RMS distance
        of the points within 5 cm of the plane (mm), RMS of all (mm), mismatch fraction (implied
        error over 3 px); stick: points, median / 90th percentile distance to the nearest true
        vertex (mm), fraction farther than 3 cm.
    """
    from scipy.spatial import cKDTree

    from stickwarp.synth import labels as L

    p = np.asarray(points, np.float64)
    out: dict[str, float] = {"points": float(len(p))}
    for name, label, normal, offset in (("floor", L.FLOOR, (0.0, 0.0, 1.0), 0.0), ("wall", L.WALL, (0.0, 1.0, 0.0), wall_y_m)):
        resid, per_px = plane_residuals(p[labels == label], np.array(normal), offset, centre, axis, focal_px, baseline_m)
        implied = resid / per_px
        near = resid[resid < 0.05]
        out[f"{name}_points"] = float(len(resid))
        out[f"{name}_median_disparity_error_px"] = float(np.median(implied)) if len(resid) else float("nan")
        out[f"{name}_rms_within_5cm_mm"] = float(np.sqrt(np.mean(near**2)) * 1e3) if len(near) else float("nan")
        out[f"{name}_rms_mm"] = float(np.sqrt(np.mean(resid**2)) * 1e3) if len(resid) else float("nan")
        out[f"{name}_mismatch_fraction"] = float(np.mean(implied > 3.0)) if len(resid) else float("nan")
    stick = np.isin(labels, L.STICK_LABELS)
    d = cKDTree(np.asarray(stick_vertices, np.float64)).query(p[stick])[0] if stick.any() else np.array([np.nan])
    out["stick_points"] = float(stick.sum())
    out["stick_median_mm"] = float(np.median(d) * 1e3)
    out["stick_p90_mm"] = float(np.percentile(d, 90) * 1e3)
    out["stick_beyond_3cm_fraction"] = float(np.mean(d > 0.03))
    return out
