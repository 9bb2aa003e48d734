"""The roll taken from the surface fit (``run.surface_fit_roll``): the swing-twist split of poses."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from stickwarp.pipeline.stages import _roll_between, pose_with_roll_of


def _pose(rotvec, t) -> np.ndarray:
    p = np.eye(4)
    p[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    p[:3, 3] = t
    return p


def test_the_roll_of_another_pose_about_this_ones_shaft():
    """``other`` = ``pose`` turned by a twist about its shaft (its z, through its origin), then by a
    swing about an axis across the shaft, and moved: the result has the twist only (its shaft where
    ``pose``'s is, its origin unchanged), and the twist is measured back."""
    pose = _pose([0.3, -1.1, 0.7], [0.1, -0.2, 1.3])
    axis = pose[:3, 2]
    across = np.cross(axis, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    for twist in (math.radians(2.0), math.radians(-7.5), 0.0):
        turn = Rotation.from_rotvec(twist * axis).as_matrix()
        swing = Rotation.from_rotvec(math.radians(3.0) * across).as_matrix()
        other = np.eye(4)
        other[:3, :3] = swing @ turn @ pose[:3, :3]
        other[:3, 3] = pose[:3, 3] + [0.01, 0.02, -0.03]
        # a swing about an axis across the shaft after the twist: the swing-twist split gives the twist
        got = pose_with_roll_of(pose, other)
        assert abs(_roll_between(pose, other) - twist) < 2e-3, (_roll_between(pose, other), twist)
        assert np.allclose(got[:3, 3], pose[:3, 3]) and np.allclose(got[:3, 2], axis)  # shaft and origin kept
        assert abs(_roll_between(pose, got) - _roll_between(pose, other)) < 1e-12
        assert np.allclose(got[:3, :3] @ got[:3, :3].T, np.eye(3), atol=1e-12)
    # a pure twist is taken over exactly
    other = pose.copy()
    other[:3, :3] = Rotation.from_rotvec(0.05 * axis).as_matrix() @ pose[:3, :3]
    assert np.allclose(pose_with_roll_of(pose, other), other, atol=1e-12)


def test_the_pipeline_takes_the_fits_roll_when_asked(generated_shot, tmp_path, device):
    """``run.surface_fit_roll``: a frame whose surface fit is used gets the alignment's pose turned
    about its shaft by the fit's twist (``surface_roll_deg``); off (the default), the alignment's."""
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    shot_dir, _ = generated_shot
    runs = {}
    for roll in (True, False):
        seen = []

        def on_frame(f, seen=seen):
            seen.append((f.status, dict(f.quality), None if f.data.get("pose") is None else np.array(f.data["pose"])))

        # the tracked pose written (not the butt's frame, nor moved onto the fit: run.pose_butt_section_m, output_fit_roll)
        config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, surface_fit_roll=roll,
                                              pose_butt_section_m=None, output_fit_roll=False))
        run_shot(shot_dir, tmp_path / str(roll), device=device, frames=(0, 2), config=config, on_frame=on_frame)
        runs[roll] = seen
    used = [(q, p) for s, q, p in runs[True] if s == "ok" and q.get("surface_fit_used") == 1.0]
    assert used and all("surface_roll_deg" in q for q, _ in used)
    assert all("surface_roll_deg" not in q for _, q, _ in runs[False])
    # the first frame: the same alignment in both runs, the pose turned about its shaft by the twist
    (s1, q1, p1), (s0, q0, p0) = runs[True][0], runs[False][0]
    assert s1 == s0 == "ok" and q1.get("surface_fit_used") == 1.0
    assert np.allclose(p1[:3, 3], p0[:3, 3]) and np.allclose(p1[:3, 2], p0[:3, 2], atol=1e-9)
    # (the twist is read back from two poses: 5e-6 deg apart on an H100 when CUDA's sums were
    # unordered, before c8633fd; the tolerance stays for the read-back's rounding)
    assert abs(math.degrees(_roll_between(p0, p1)) - q1["surface_roll_deg"]) < 1e-4
