"""Points seen through a posed surface (stickwarp.bendfit.visibility) against Open3D's ray casting."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stickwarp.bendfit.visibility import SeenThrough


def _box(centre, size) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(*size)
    v = np.asarray(m.vertices, np.float64) - np.asarray(size) / 2 + np.asarray(centre)
    return v, np.asarray(m.triangles, np.int64)


def _reference(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, eye: np.ndarray, margin: float) -> int:
    """Open3D: the points whose ray from ``eye`` hits the mesh nearer than the point by ``margin``."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    d = points - eye
    dist = np.linalg.norm(d, axis=1)
    rays = np.concatenate([np.broadcast_to(eye, d.shape), d / dist[:, None]], 1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return int(np.sum(t < dist - margin))


def test_counts_match_open3d_for_each_surface_of_a_call(device):
    """Two boxes (a shaft-like bar, the same bar moved) against a cloud of points before, inside and
    behind them: each surface's count equals Open3D's ray casting, per margin; a second call (the
    mesh refitted, not rebuilt) counts as a fresh instance does."""
    rng = np.random.default_rng(3)
    eye = np.array([0.0, -2.0, 0.3])
    v0, f = _box([0.0, 0.0, 0.0], [0.03, 0.02, 1.2])
    v1 = v0 + [0.05, 0.01, 0.1]
    # points around the bars, on a plane behind them, and in front (between the camera and them)
    pts = np.concatenate([rng.uniform([-0.1, -0.1, -0.7], [0.15, 0.1, 0.8], (3000, 3)),
                          np.c_[rng.uniform(-0.2, 0.2, 2000), np.full(2000, 0.5), rng.uniform(-0.7, 0.8, 2000)],
                          rng.uniform([-0.1, -1.0, -0.7], [0.15, -0.5, 0.8], (500, 3))])
    dev = torch.device(device)
    st = SeenThrough(torch.as_tensor(f), v0.shape[0], dev)
    P = torch.as_tensor(pts, dtype=torch.float32, device=dev)
    surfaces = [torch.as_tensor(v, device=dev) for v in (v0, v1)]
    E = torch.as_tensor(eye, device=dev)
    for margin in (0.0, 0.02, 0.1):
        got = st.count(P, surfaces, E, margin_m=margin).cpu().tolist()
        want = [_reference(pts.astype(np.float32).astype(np.float64), v, f, eye, margin) for v in (v0, v1)]
        # float32 rays: a point within rounding of the margin may fall either side
        assert all(abs(g - w) <= 2 for g, w in zip(got, want)), (margin, got, want)
        assert got[0] > 100 and got[1] > 100
    fresh = SeenThrough(torch.as_tensor(f), v0.shape[0], dev).count(P, surfaces[::-1], E).cpu().tolist()
    assert fresh == st.count(P, surfaces[::-1], E).cpu().tolist()


def test_nothing_is_seen_through_a_surface_the_cloud_lies_on():
    """Points on the camera-facing side of a bar and in front of it: none seen through it, at any
    margin above zero; points behind it along its rays: all of them."""
    eye = np.array([0.0, -2.0, 0.0])
    v, f = _box([0.0, 0.0, 0.0], [0.04, 0.04, 1.0])
    z = np.linspace(-0.45, 0.45, 50)
    front = np.c_[np.zeros(50), np.full(50, -0.0199), z]  # just in front of the face at y = -0.02
    ahead = np.c_[np.zeros(50), np.full(50, -0.5), z]
    behind = eye + (np.c_[np.zeros(50), np.full(50, 0.3), z] - eye) * 1.0
    st = SeenThrough(torch.as_tensor(f), v.shape[0], torch.device("cpu"))
    E = torch.as_tensor(eye)
    for pts, want in ((front, 0), (ahead, 0), (behind, 50)):
        got = st.count(torch.as_tensor(pts, dtype=torch.float32), [torch.as_tensor(v)], E, margin_m=0.005)
        assert got.tolist() == [want]


def test_bad_inputs_are_named():
    v, f = _box([0.0, 0.0, 0.0], [0.04, 0.04, 1.0])
    st = SeenThrough(torch.as_tensor(f), v.shape[0], torch.device("cpu"), slots=2)
    P = torch.zeros((4, 3))
    with pytest.raises(ValueError, match="surface 0 must be"):
        st.count(P, [torch.zeros((3, 3))], torch.zeros(3))
    with pytest.raises(ValueError, match="at most 2 surfaces"):
        st.count(P, [torch.as_tensor(v)] * 3, torch.zeros(3))
    with pytest.raises(ValueError, match=r"points must be \(N, 3\)"):
        st.count(torch.zeros(4, 2), [torch.as_tensor(v)], torch.zeros(3))
    with pytest.raises(ValueError, match=r"faces must be \(F, 3\)"):
        SeenThrough(torch.zeros((4, 2), dtype=torch.int64), 8, torch.device("cpu"))


def test_the_cull_keeps_every_point_a_surface_is_seen_through(device):
    """:meth:`SeenThrough.near` on a bent, posed template surface slid along its shaft: the counts on
    the kept points equal the counts on the whole cloud, and most of a wide cloud is culled."""
    from stickwarp.synth import ShotModel, SynthConfig

    m = ShotModel("slap", 0, config=SynthConfig())
    state = m.state(10)
    dev = torch.device(device)
    v = torch.as_tensor(np.asarray(state.stick_vertices), dtype=torch.float64, device=dev)
    faces = torch.as_tensor(np.asarray(m.stick.faces))
    eye = torch.tensor([-0.5, -3.4, 1.4], dtype=torch.float64, device=dev)  # the generator's left camera
    rng = np.random.default_rng(0)
    lo, hi = v.min(0).values.cpu().numpy() - 0.5, v.max(0).values.cpu().numpy() + 0.5
    pts = torch.as_tensor(rng.uniform(lo, hi, (40000, 3)), dtype=torch.float32, device=dev)
    axis = v[-1] - v[0]
    axis = axis / axis.norm()
    surfaces = [v + s * axis for s in (-0.06, 0.0, 0.03)]
    st = SeenThrough(faces, v.shape[0], dev)
    kept = st.near(pts, surfaces, eye)
    assert 0 < kept.shape[0] < pts.shape[0] // 4
    assert st.count(kept, surfaces, eye).tolist() == st.count(pts, surfaces, eye).tolist()


@pytest.mark.parametrize("moved_m", [0.03, -0.02, 0.0])
def test_best_slide_takes_a_surface_moved_along_its_axis_back(moved_m, device):
    """A bar in front of a wall whose points it hides: the bar's surface moved along its length
    covers wall points the camera saw; the slide with the fewest seen through is the move back
    (5 mm steps), none where it is unmoved, and none where ``min_drop`` asks for more than the drop."""
    import open3d as o3d

    dev = torch.device(device)
    box = o3d.geometry.TriangleMesh.create_box(0.03, 0.03, 0.5)
    v = torch.as_tensor(np.asarray(box.vertices) - [0.015, 0.015, 0.25], device=dev)
    st = SeenThrough(torch.as_tensor(np.asarray(box.triangles)), 8, dev, slots=8)
    y, z = np.meshgrid(np.linspace(-0.3, 0.3, 121), np.linspace(-0.6, 0.6, 241))
    wall = np.c_[np.full(y.size, 0.5), y.ravel(), z.ravel()]
    wall = wall[(np.abs(wall[:, 1]) > 0.018) | (np.abs(wall[:, 2]) > 0.292)]  # the bar's shadow (eye 3 m away)
    wall = torch.as_tensor(wall, dtype=torch.float32, device=dev)
    eye = torch.tensor([-3.0, 0.0, 0.0], dtype=torch.float64, device=dev)
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64, device=dev)
    slide, slides, counts = st.best_slide(wall, v + moved_m * axis, axis, eye, reach_m=0.05, step_m=0.005, min_drop=5)
    assert abs(slide + moved_m) < 1e-9
    assert slides.shape == counts.shape == (21,) and float(slides[0]) == 0.0
    assert int(counts.min()) == 0
    if moved_m:
        assert int(counts[0]) >= 20
        never, _, _ = st.best_slide(wall, v + moved_m * axis, axis, eye, reach_m=0.05, step_m=0.005,
                                    min_drop=int(counts[0]) + 1)
        assert never == 0.0


def test_count_cloud_is_count_of_the_whole_cloud(device):
    """:meth:`SeenThrough.count_cloud` (culled on the CPU, not on CUDA) gives :meth:`count`'s figures."""
    rng = np.random.default_rng(5)
    v, f = _box([0.0, 0.0, 0.0], [0.03, 0.02, 1.2])
    dev = torch.device(device)
    st = SeenThrough(torch.as_tensor(f), v.shape[0], dev)
    pts = torch.as_tensor(rng.uniform([-0.3, -0.2, -0.8], [0.3, 0.6, 0.8], (20000, 3)), dtype=torch.float32, device=dev)
    surfaces = [torch.as_tensor(v, device=dev), torch.as_tensor(v + [0.02, 0.0, 0.05], device=dev)]
    eye = torch.tensor([0.0, -2.0, 0.3], dtype=torch.float64, device=dev)
    assert st.count_cloud(pts, surfaces, eye).tolist() == st.count(pts, surfaces, eye).tolist()
