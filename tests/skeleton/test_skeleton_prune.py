"""Proximity pruning (thesis 4.4.1): exact against a brute-force reference; re-centring onto the axis."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from stickwarp.skeleton import ProximityPruner, PruneConfig, proximity_prune, template_support


@pytest.fixture(scope="module")
def stick():
    from stickwarp.template import make_stick

    return make_stick()


def _brute_force_min_distance(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    p = points.astype(np.float64)
    v = vertices.astype(np.float64)
    out = np.empty(len(p))
    for i in range(0, len(p), 512):
        out[i:i + 512] = np.sqrt(((p[i:i + 512, None, :] - v[None]) ** 2).sum(-1)).min(1)
    return out


def test_prune_matches_brute_force(stick, device):
    rng = np.random.default_rng(0)
    verts = np.asarray(stick.surface_vertices, np.float32)
    # points around the stick (inside, at and beyond the radius) and far away
    base = verts[rng.integers(0, len(verts), 4000)]
    near = base + rng.normal(0.0, 0.04, base.shape)
    far = rng.uniform([-1, -1, -0.5], [1, 1, 2.2], (2000, 3))
    points = np.concatenate([near, far]).astype(np.float32)
    keep = proximity_prune(points, verts, radius_m=0.05, device=device)
    d = _brute_force_min_distance(points, verts)
    clear = np.abs(d - 0.05) > 1e-6  # leave float32 ties at the boundary out
    assert clear.sum() > 0.99 * len(points)
    np.testing.assert_array_equal(keep[clear], d[clear] <= 0.05)
    assert 0.2 * len(points) < keep.sum() < 0.9 * len(points)


def test_prune_keeps_stick_points_and_removes_far_ones(stick, device):
    rng = np.random.default_rng(1)
    verts = np.asarray(stick.surface_vertices, np.float32)
    faces = np.asarray(stick.surface_faces)
    # points on the surface (random barycentric), with 1 cm noise: all within 5 cm of a vertex
    f = faces[rng.integers(0, len(faces), 3000)]
    w = rng.dirichlet([1, 1, 1], len(f))
    on = (verts[f] * w[..., None]).sum(1) + rng.normal(0, 0.005, (len(f), 3))
    off = verts[rng.integers(0, len(verts), 500)] + np.array([0.0, 0.3, 0.0])  # 30 cm beside the stick
    keep = proximity_prune(np.concatenate([on, off]), verts, radius_m=0.05, device=device)
    assert keep[: len(on)].all()
    assert not keep[len(on):].any()


def test_recentring_moves_face_points_onto_the_axis(stick, device):
    """Points on the shaft's +y and +x faces land on the axis planes x = 0 / y = 0 respectively."""
    verts = np.asarray(stick.surface_vertices, np.float32)
    faces = np.asarray(stick.surface_faces, np.int32)
    support = template_support(verts, faces, np.asarray(stick.heel), heel_margin_m=0.10)
    mid = (verts[:, 2] > 0.2) & (verts[:, 2] < 1.0)
    assert np.isclose(support[mid & (verts[:, 1] > 0.0099)], 0.01, atol=1e-3).mean() > 0.5  # half depth
    rng = np.random.default_rng(2)
    z = rng.uniform(0.3, 1.0, 400)
    front = np.stack([rng.uniform(-0.008, 0.008, 400), np.full(400, 0.01), z], 1)  # the +y face (flat part)
    side = np.stack([np.full(400, 0.015), rng.uniform(-0.004, 0.004, 400), z], 1)  # the +x face
    pts = np.concatenate([front, side]).astype(np.float32)
    pr = ProximityPruner(verts, faces, np.asarray(stick.heel), capacity=len(pts), config=PruneConfig(), device=device)
    pr.set_view_origin(np.array([1.0, 3.0, 0.6]))  # a camera seeing both faces
    pr(wp.array(pts, dtype=wp.vec3, device=device), wp.array(verts, dtype=wp.vec3, device=device))
    out = pr.recentred.numpy()
    assert pr.keep.numpy().all() and pr.skeleton_input.numpy().all()
    np.testing.assert_allclose(out[:400, 1], 0.0, atol=1.5e-3)
    np.testing.assert_allclose(out[400:, 0], 0.0, atol=1.5e-3)
    np.testing.assert_allclose(out[:, 2], pts[:, 2], atol=2e-3)


def test_recentring_ties_go_to_the_lower_index(device):
    """Among exactly equidistant vertices (every vertex twice, a shift of its own each) a point is
    moved by the lower index's shift, whatever order the grid walks them in."""
    from stickwarp.kernels import skeleton as K

    rng = np.random.default_rng(9)
    v = rng.uniform(0.0, 0.1, (300, 3)).astype(np.float32)
    verts = np.concatenate([v, v])
    n = len(verts)
    shift = np.zeros((n, 3), np.float32)
    shift[:, 0] = np.arange(n) * 1e-3
    pts = (v[rng.integers(0, 300, 500)] + rng.normal(0.0, 0.003, (500, 3))).astype(np.float32)

    def f(x, t=wp.vec3):
        return wp.array(x, dtype=t, device=device)

    grid = wp.HashGrid(16, 16, 16, device=device)
    grid.build(f(verts), 0.05)
    si = wp.zeros(len(pts), dtype=wp.int32, device=device)
    out = wp.zeros(len(pts), dtype=wp.vec3, device=device)
    wp.launch(K.recentre_points, dim=len(pts), device=device,
              inputs=[f(pts), wp.full(len(pts), 1, dtype=wp.int32, device=device), grid.id, f(verts),
                      f(np.ones((n, 3), np.float32)), f(shift), wp.zeros(n, dtype=wp.int32, device=device), 0.015,
                      wp.zeros(1, dtype=wp.vec4, device=device), 1],  # view w = 0: every vertex faces
              outputs=[si, out, wp.zeros(2, dtype=wp.int32, device=device)])
    k = np.rint((out.numpy()[:, 0] - pts[:, 0]) / 1e-3).astype(np.int64)
    moved = si.numpy() != 0
    assert moved.sum() > 400
    assert (k[moved] < 300).all()
    # the pick is the nearest of the lower copies (float32 distances, as the kernel)
    d2 = ((pts[:, None, :] - v[None]) ** 2).sum(-1)
    assert (d2[np.arange(len(pts)), k][moved] <= d2[moved].min(1) + 1e-9).all()


def test_pruning_is_the_same_on_every_run(stick, device):
    """The template's vertex normals (the re-centring's shifts) are summed per vertex in face order:
    two runs re-centre the same points to the last bit (CUDA's float atomics did not), and the
    normals are the faces' area-weighted sums."""
    verts = np.asarray(stick.surface_vertices, np.float32)
    faces = np.asarray(stick.surface_faces, np.int32)
    rng = np.random.default_rng(7)
    base = verts[rng.integers(0, len(verts), 3000)]
    pts = (base + rng.normal(0.0, 0.01, base.shape)).astype(np.float32)
    pr = ProximityPruner(verts, faces, np.asarray(stick.heel), capacity=len(pts), config=PruneConfig(), device=device)
    pr.set_view_origin(np.array([1.0, 3.0, 0.6]))
    runs = []
    for _ in range(2):
        pr(wp.array(pts, dtype=wp.vec3, device=device), wp.array(verts, dtype=wp.vec3, device=device))
        runs.append([pr.recentred.numpy().copy(), pr.skeleton_input.numpy().copy(), pr.normals.numpy().copy()])
    for x, y in zip(*runs):
        assert np.array_equal(x, y)
    assert runs[0][1].sum() > 1000
    ref = np.zeros((len(verts), 3))
    v64 = verts.astype(np.float64)
    fn = np.cross(v64[faces[:, 1]] - v64[faces[:, 0]], v64[faces[:, 2]] - v64[faces[:, 0]])
    for c in range(3):
        np.add.at(ref, faces[:, c], fn)
    np.testing.assert_allclose(runs[0][2], ref, rtol=1e-4, atol=1e-7)
