"""Back-projection pruning and the motion mask, against cv2.projectPoints and kornia."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from stickwarp.camera import CameraModel, StereoRig
from stickwarp.camera.projection import CameraTensors
from stickwarp.motion.mask import dilate, flow_mask, motion_mask
from stickwarp.motion.prune import points_on_masks

W, H = 160, 120


def _rig() -> StereoRig:
    K = [[150.0, 0, 81.3], [0, 152.0, 58.9], [0, 0, 1]]
    dist = [-0.21, 0.09, 0.001, -0.0015, -0.02]
    R2, _ = cv2.Rodrigues(np.array([0.0, -0.12, 0.01]))
    left = CameraModel(K=K, dist=dist, R=np.eye(3), t=[0, 0, 0], image_size=(W, H))
    right = CameraModel(K=K, dist=dist, R=R2, t=[-0.3, 0.0, 0.02], image_size=(W, H))
    return StereoRig(left, right)


def _points(rng: np.random.Generator, n: int) -> np.ndarray:
    p = np.stack([rng.uniform(-1.6, 1.6, n), rng.uniform(-1.2, 1.2, n), rng.uniform(-0.5, 4.0, n)], axis=1)
    p[:5] = np.nan  # not finite: seen by no camera
    p[5:10, 2] = -2.0  # behind both cameras
    return p.astype(np.float32)


def _reference(points: np.ndarray, cams: list[CameraModel], masks: np.ndarray, rule: str) -> np.ndarray:
    on_all, seen_all = [], []
    for cam, mask in zip(cams, masks):
        ok = np.isfinite(points).all(1)
        px = np.full((len(points), 2), np.nan)
        rvec, _ = cv2.Rodrigues(cam.R)
        px[ok] = cv2.projectPoints(points[ok].astype(np.float64), rvec, cam.t, cam.K, cam.dist)[0][:, 0]
        depth = np.where(ok, (points.astype(np.float64) @ cam.R.T + cam.t)[:, 2], np.nan)
        u, v = np.floor(px[:, 0] + 0.5), np.floor(px[:, 1] + 0.5)
        with np.errstate(invalid="ignore"):
            seen = (depth > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        on = np.zeros(len(points), bool)
        on[seen] = mask[v[seen].astype(int), u[seen].astype(int)]
        on_all.append(on)
        seen_all.append(seen)
    on, seen = np.array(on_all), np.array(seen_all)
    return on.any(0) if rule == "any" else (on | ~seen).all(0) & seen.any(0)


@pytest.mark.parametrize("rule", ["any", "all"])
def test_points_on_masks_matches_opencv_projection(rule, device):
    rng = np.random.default_rng(0)
    rig = _rig()
    points = _points(rng, 20000)
    masks = rng.random((2, H, W)) < 0.3
    cams = CameraTensors.stack([CameraTensors.from_model(rig.left, device), CameraTensors.from_model(rig.right, device)])
    keep = points_on_masks(torch.from_numpy(points).to(device), cams, torch.from_numpy(masks).to(device), rule=rule).cpu().numpy()
    ref = _reference(points, [rig.left, rig.right], masks, rule)
    # Points within float rounding of a pixel boundary may fall either way.
    assert np.mean(keep == ref) > 0.999
    assert not keep[:10].any()


def test_full_mask_keeps_exactly_the_visible_points(device):
    rng = np.random.default_rng(1)
    rig = _rig()
    points = _points(rng, 5000)
    cams = CameraTensors.stack([CameraTensors.from_model(rig.left, device), CameraTensors.from_model(rig.right, device)])
    full = torch.ones((2, H, W), dtype=torch.bool, device=device)
    keep = points_on_masks(torch.from_numpy(points).to(device), cams, full).cpu().numpy()
    ref = _reference(points, [rig.left, rig.right], np.ones((2, H, W), bool), "any")
    assert np.mean(keep == ref) > 0.999 and 0.2 < keep.mean() < 0.95
    none = points_on_masks(torch.from_numpy(points).to(device), cams, torch.zeros_like(full))
    assert not none.any()


def test_points_on_masks_rejects_bad_input():
    rig = _rig()
    cams = CameraTensors.stack([CameraTensors.from_model(rig.left), CameraTensors.from_model(rig.right)])
    with pytest.raises(ValueError, match="masks"):
        points_on_masks(torch.zeros(4, 3), cams, torch.zeros(2, H + 1, W, dtype=torch.bool))
    with pytest.raises(ValueError, match="rule"):
        points_on_masks(torch.zeros(4, 3), cams, torch.zeros(2, H, W, dtype=torch.bool), rule="most")


def test_flow_mask_min_max_threshold_and_cap():
    flow = torch.zeros(2, 2, 8, 10)
    flow[0, 0] = torch.linspace(0, 10, 10)  # magnitudes 0..10 along x
    m = flow_mask(flow, 0.05)
    assert m[0].sum() == 9 * 8  # everything but the zero column (>= 0.5 px)
    assert not m[1].any()  # no motion at all: empty, not everything
    flow[0, 0, 0, 0] = 1000.0  # a puck: 5% of its 1000 px drops the rest ...
    assert flow_mask(flow, 0.05)[0].sum() == 1
    assert flow_mask(flow, 0.05, cap_px=1.5)[0].sum() == 1 + 8 * 8  # ... unless the threshold is capped


def test_motion_mask_and_dilation_match_kornia():
    kornia = pytest.importorskip("kornia")
    rng = np.random.default_rng(2)
    mask = torch.from_numpy(rng.random((2, 40, 50)) < 0.02)
    for r in (1, 2, 3, 5):  # 3: the stage's default
        ref = kornia.morphology.dilation(mask[:, None].float(), torch.ones(2 * r + 1, 2 * r + 1), border_type="constant",
                                         border_value=0.0)[:, 0] > 0
        assert torch.equal(dilate(mask, r), ref)
    flow = torch.randn(2, 2, 40, 50)
    fg = torch.from_numpy(rng.random((2, 40, 50)) < 0.5)
    assert torch.equal(motion_mask(flow, fg), flow_mask(flow) & fg)
