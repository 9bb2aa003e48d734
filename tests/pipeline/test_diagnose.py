"""The diagnosis helpers against analytic geometry."""

import math

import numpy as np
import pytest

from stickwarp.pipeline.diagnose import _angle_deg, point_polyline_distance, tangent_at


def _arc(radius_m: float, length_m: float, samples: int) -> np.ndarray:
    phi = np.linspace(0.0, length_m / radius_m, samples)
    return np.stack([radius_m * (1 - np.cos(phi)), np.zeros_like(phi), radius_m * np.sin(phi)], axis=1)


def test_tangent_angle_on_an_arc_is_arc_length_over_radius():
    line = _arc(2.0, 1.45, 513)
    for s1, s2 in ((0.275, 0.725), (0.275, 1.125), (0.0, 1.4)):
        got = _angle_deg(tangent_at(line, s1), tangent_at(line, s2))
        assert abs(got - math.degrees((s2 - s1) / 2.0)) < 0.1  # one segment's chord: 0.08 deg here


def test_tangent_of_a_straight_line_and_past_its_end():
    line = np.stack([np.zeros(5), np.zeros(5), np.linspace(0, 1, 5)], axis=1)
    np.testing.assert_allclose(tangent_at(line, 0.3), [0, 0, 1])
    np.testing.assert_allclose(tangent_at(line, 5.0), [0, 0, 1])  # clamped to the last segment


def test_point_polyline_distance():
    line = np.array([[0.0, 0, 0], [0, 0, 1]])
    d, s = point_polyline_distance(np.array([[0.1, 0, 0.5], [0, 0.2, 2.0]]), line)
    np.testing.assert_allclose(d, [0.1, math.hypot(0.2, 1.0)])
    np.testing.assert_allclose(s, [0.5, 1.0])


def test_replay_refits_the_pipelines_own_frames(generated_shot, tmp_path, device):
    """Variants refit the same inputs: two identical variants agree exactly, the unfitted start
    (no iterations) differs, and the pipeline's own setting stays near the truth."""
    from stickwarp.pipeline.diagnose import replay_surface_fit

    shot_dir, truth_dir = generated_shot
    got = replay_surface_fit(shot_dir, truth_dir, tmp_path / "replay",
                             {"same": {}, "again": {}, "start": {"iterations_per_radius": 0}}, device=device,
                             frames=(0, 3))
    assert got["same"]["frames"] >= 2
    assert got["same"]["errors_deg"] == got["again"]["errors_deg"]
    assert got["start"]["errors_deg"] != got["same"]["errors_deg"]
    assert all(0.0 <= v < 3.0 for v in got["same"]["angle_rms_deg"].values()), got["same"]["angle_rms_deg"]


def test_vertex_error_parts_recover_a_known_slide_roll_and_bend():
    """A stick's vertices moved by a known slide along its shaft and roll about it (in its own frame,
    posed in the world) and bent a little: the parts give the slide, the roll and the shape's residual
    back; the shape's part alone when there is no motion."""
    from scipy.spatial.transform import Rotation

    from stickwarp.pipeline.diagnose import vertex_error_parts

    rng = np.random.default_rng(2)
    local = rng.uniform([-0.01, -0.15, 0.0], [0.01, 0.0, 1.5], size=(400, 3))  # a shaft along z, a blade
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec([0.4, -0.7, 1.1]).as_matrix()
    pose[:3, 3] = [0.2, 0.5, 1.0]
    world = lambda x: x @ pose[:3, :3].T + pose[:3, 3]  # noqa: E731
    true = world(local)
    c = local.mean(0)
    roll = Rotation.from_rotvec([0.0, 0.0, math.radians(-2.0)]).as_matrix()
    moved = world((local - c) @ roll.T + c + [0.0, 0.0, 0.03])  # measured: 3 cm along, -2 deg about the shaft
    p = vertex_error_parts(moved, true, pose)
    assert abs(p["axial_m"] + 0.03) < 1e-9 and abs(p["roll_deg"] - 2.0) < 1e-9, p
    assert abs(p["rot_x_deg"]) < 1e-9 and abs(p["shift_x_m"]) < 1e-9 and p["shape_m"] < 1e-12
    bent = true + np.outer((local[:, 2] - 0.75) ** 2, pose[:3, 0]) * 0.004  # a bow across the shaft
    q = vertex_error_parts(bent, true, pose)
    assert q["shape_m"] > 0.0005 and q["shape_m"] <= q["rms_m"]
    with pytest.raises(ValueError, match="vertex_error_parts"):
        vertex_error_parts(moved[:-1], true, pose)
