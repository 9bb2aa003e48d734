"""The stereo reconstruction's geometry against analytic references.

The generated scene (``stickwarp.synth``) has the ice on the plane z = 0 and the wall on the plane
y = ``SynthConfig.wall_y_m``; every left pixel's object is known (truth labels). A disparity error
``e`` (pixels) moves a point off its plane by ``e`` times ``|n . ray| Z^2 / (f b cos)`` (helper
``plane_residuals``), so dividing each residual by that gives the disparity error it implies. The
generator's own clouds have ``sigma = 0.4 px`` of disparity noise: their implied errors have a median
of 0.27 px (0.6745 sigma), which checks the helper; SGBM on the rendered images measured 0.29 px on
the ice and 0.22 px on the wall (slap seed 0, frames 0-2, 10), with 1.4 % / 3.9 % of mismatches
(implied error over 3 px: mostly the untextured boards at the wall's foot).
"""

from __future__ import annotations

import numpy as np
import pytest

from stickwarp.stereo.evaluate import plane_residuals, point_labels

SIGMA_GIVEN_PX = 0.4  # the generator's disparity noise (SynthConfig.disparity_sigma_px)


@pytest.fixture(scope="module")
def frame1(stereo_shot, stereo_stage):
    from stickwarp.io import open_shot
    from stickwarp.synth import read_truth

    shot = open_shot(stereo_shot[0])
    truth = read_truth(stereo_shot[1])
    left, right = shot.frame_pair(1)
    cloud = stereo_stage(left, right)
    labels = point_labels(cloud.points, shot.rig.left, truth.labels(1).left)
    return shot, truth, cloud, labels


def test_cloud_like_the_given_clouds(frame1, stereo_stage) -> None:
    shot, _, cloud, _ = frame1
    assert cloud.points.dtype == np.float32 and cloud.points.ndim == 2 and cloud.points.shape[1] == 3
    assert cloud.colors.dtype == np.uint8 and cloud.colors.shape == cloud.points.shape
    assert np.isfinite(cloud.points).all()
    assert len(cloud.points) == stereo_stage.config.max_points < cloud.valid_pixels  # subsampled
    assert 0.6 < cloud.matched_fraction <= 1.0
    # deterministic: the same pair gives the same cloud
    again = stereo_stage(*shot.frame_pair(1))
    np.testing.assert_array_equal(again.points, cloud.points)
    np.testing.assert_array_equal(again.colors, cloud.colors)


def test_grey_images(frame1, stereo_stage) -> None:
    """A grey shot (SynthConfig.colour off, or a monochrome camera) reconstructs as its colour twin."""
    import cv2

    shot, _, cloud, _ = frame1
    left, right = (cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in shot.frame_pair(1))
    grey = stereo_stage(left, right)
    assert grey.colors.shape == grey.points.shape and (grey.colors[:, 0] == grey.colors[:, 2]).all()
    assert abs(grey.valid_pixels - cloud.valid_pixels) < 0.01 * cloud.valid_pixels


def test_implied_disparity_error_of_the_given_cloud(frame1, stereo_stage) -> None:
    """The reference check of the helper: the generator's cloud, noise ``z^2 sigma / (f b)`` along each
    ray at sigma = 0.4 px, implies disparity errors with the median of |N(0, sigma)|, 0.6745 sigma."""
    from stickwarp.synth import labels as L

    shot, truth, _, _ = frame1
    points, _ = shot.cloud(1)
    labels = truth.labels(1).cloud
    rect = stereo_stage.rect
    resid, per_px = plane_residuals(points[labels == L.FLOOR], np.array([0.0, 0.0, 1.0]), 0.0, shot.rig.left.center,
                                    rect.world_R[:, 2], rect.focal_px, rect.baseline_m)
    assert np.median(resid / per_px) == pytest.approx(0.6745 * SIGMA_GIVEN_PX, rel=0.05)


@pytest.mark.parametrize("plane", ["floor", "wall"])
def test_points_lie_on_the_scene_planes(frame1, stereo_stage, plane: str) -> None:
    from stickwarp.synth import SynthConfig
    from stickwarp.synth import labels as L

    shot, _, cloud, labels = frame1
    rect = stereo_stage.rect
    label, normal, offset, mismatch_max = {
        "floor": (L.FLOOR, (0.0, 0.0, 1.0), 0.0, 0.03),
        "wall": (L.WALL, (0.0, 1.0, 0.0), SynthConfig().wall_y_m, 0.08),
    }[plane]
    pts = cloud.points[labels == label]
    assert len(pts) > 20_000
    resid, per_px = plane_residuals(pts, np.array(normal), offset, shot.rig.left.center, rect.world_R[:, 2],
                                    rect.focal_px, rect.baseline_m)
    implied = resid / per_px
    # median implied disparity error within the generator's own noise (0.27 px median at 0.4 px sigma)
    assert np.median(implied) < SIGMA_GIVEN_PX
    # mismatches (over 3 px): the untextured boards at the wall's foot, the ice's faint patches
    assert np.mean(implied > 3.0) < mismatch_max


def test_stick_points_lie_on_the_true_stick(frame1) -> None:
    """Median distance of the stick's points to the nearest true surface vertex under 8 mm: points
    exactly on the surface are 3.3 mm from their nearest vertex (median, the vertex spacing of the
    2702-vertex template), and 0.4 px of disparity at 3.5 m is 6 mm along the ray; the given clouds
    (sigma 0.4 px) measured 5.0-5.9 mm on frames 0-2 and 10, SGBM 5.4-5.9 mm."""
    from scipy.spatial import cKDTree

    from stickwarp.synth import labels as L

    _, truth, cloud, labels = frame1
    stick = np.isin(labels, L.STICK_LABELS)
    assert stick.sum() > 200  # the given clouds hold 250-300 stick points per frame
    d = cKDTree(truth.vertices[1]).query(cloud.points[stick])[0]
    assert np.median(d) < 0.008
    assert np.mean(d > 0.03) < 0.10  # the background's disparity on the shaft's silhouette


def test_rectification_round_trip(stereo_shot, stereo_stage) -> None:
    """Rectified pixel + disparity -> world (Q, then rectified-left -> world) -> each camera's own
    projection with its distortion (cv2.projectPoints) -> the rectification maps lead back there."""
    import cv2

    from stickwarp.io import open_shot

    rig = open_shot(stereo_shot[0]).rig
    rect = stereo_stage.rect
    w, h = rect.size
    rng = np.random.default_rng(1)
    xs = rng.integers(rect.num_disparities + 40, w - 40, 200)
    ys = rng.integers(40, h - 40, 200)
    depth = rng.uniform(2.5, 7.5, 200)
    D = np.rint(rect.disparity_of_depth(depth))  # integer disparities: the right pixel is on the grid too
    xyz = cv2.perspectiveTransform(np.stack([xs, ys, D], 1).astype(np.float64)[None], rect.Q)[0]
    world = xyz @ rect.world_R.T + rect.world_t
    # back through the projection matrices
    pl, pr = rect.project(world)
    np.testing.assert_allclose(pl, np.stack([xs, ys], 1), atol=1e-6)
    np.testing.assert_allclose(pr, np.stack([xs - D, ys], 1), atol=1e-6)
    # the depth (rectified optical axis) is f b / (D - offset)
    np.testing.assert_allclose(xyz[:, 2], rect.focal_px * rect.baseline_m / (D - rect.offset_px), rtol=1e-9)
    for cam, maps, x in ((rig.left, rect.maps_left, xs), (rig.right, rect.maps_right, (xs - D).astype(int))):
        rvec, _ = cv2.Rodrigues(cam.R)
        uv, _ = cv2.projectPoints(world.reshape(-1, 1, 3), rvec, cam.t, cam.K, cam.dist)
        mx, my = cv2.convertMaps(maps[0], maps[1], cv2.CV_32FC1)
        seen = np.stack([mx[ys, x], my[ys, x]], 1)
        inside = (seen[:, 0] >= 0) & (seen[:, 0] < cam.image_size[0]) & (seen[:, 1] >= 0) & (seen[:, 1] < cam.image_size[1])
        assert inside.sum() > 150
        # the maps' fixed point has 1/32 px steps
        np.testing.assert_allclose(seen[inside], uv.reshape(-1, 2)[inside], atol=0.05)


def test_known_points_reconstruct_from_a_rendered_pair(stereo_stage) -> None:
    """A synthetic textured plane at a known depth, seen through the rectified cameras, comes back
    at that depth: a random-dot pattern shifted by the plane's disparity."""
    rect = stereo_stage.rect
    w, h = rect.size
    rng = np.random.default_rng(0)
    z = 4.0
    D = rect.disparity_of_depth(z)
    left = (rng.random((h, w)) * 255).astype(np.uint8)
    left = np.ascontiguousarray(np.repeat(np.repeat(left[::2, ::2], 2, 0), 2, 1)[:h, :w])
    import cv2

    M = np.float32([[1, 0, -D], [0, 1, 0]])
    right = cv2.warpAffine(left, M, (w, h), flags=cv2.INTER_LINEAR)
    from stickwarp.stereo import match_disparity

    d = match_disparity(left, right, rect, stereo_stage.config)
    ok = np.isfinite(d)
    assert ok.mean() > 0.3
    assert abs(np.median(d[ok]) - D) < 0.1


def test_errors_name_the_field(stereo_shot) -> None:
    import dataclasses

    from stickwarp.io import open_shot
    from stickwarp.stereo import StereoError, StereoStage, rectify_rig

    rig = open_shot(stereo_shot[0]).rig
    stage = StereoStage(rig)
    left, right = open_shot(stereo_shot[0]).frame_pair(0)
    with pytest.raises(StereoError, match=r"left: expected 672x608 pixels.*got 336x304"):
        stage(left[::2, ::2], right)
    with pytest.raises(StereoError, match=r"right: expected a uint8"):
        stage(left, right.astype(np.float32))
    same = dataclasses.replace(rig, right=rig.left)
    with pytest.raises(StereoError, match="baseline"):
        rectify_rig(same)
    # a camera 1 m above the left one: a vertical rig
    up = dataclasses.replace(rig.left, t=rig.left.t - rig.left.R @ np.array([0.0, 0.0, 1.0]))
    with pytest.raises(StereoError, match="vertical"):
        rectify_rig(dataclasses.replace(rig, right=up))
    with pytest.raises(StereoError, match="swap left and right"):
        rectify_rig(dataclasses.replace(rig, left=rig.right, right=rig.left))
    bad = dataclasses.replace(rig.left, image_size=(640, 480))
    with pytest.raises(StereoError, match=r"rig.right.image_size: expected \(640, 480\)"):
        rectify_rig(dataclasses.replace(rig, left=bad))


def test_config_checks_and_loads() -> None:
    from stickwarp.io import ShotFormatError
    from stickwarp.pipeline.config import config_from_dict, config_to_dict
    from stickwarp.stereo import StereoConfig

    with pytest.raises(ValueError, match="block_size_px"):
        StereoConfig(block_size_px=4)
    with pytest.raises(ValueError, match="min_depth_m"):
        StereoConfig(min_depth_m=9.0)
    cfg = config_from_dict({"stereo": {"enabled": False, "block_size_px": 5, "mode": "sgbm"}}, source="cfg.json")
    assert cfg.stereo == StereoConfig(enabled=False, block_size_px=5, mode="sgbm")
    assert config_to_dict(cfg)["stereo"]["block_size_px"] == 5
    with pytest.raises(ShotFormatError, match=r"stereo\.blocksize"):
        config_from_dict({"stereo": {"blocksize": 5}}, source="cfg.json")
    with pytest.raises(ShotFormatError, match=r"stereo\.mode"):
        config_from_dict({"stereo": {"mode": "fast"}}, source="cfg.json")
