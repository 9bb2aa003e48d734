"""Proximity pruning (thesis 4.4.1): exact against a brute-force reference; re-centring onto the axis."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
import warp as wp
from cpu_blocks import run_on_cpu_blocks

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


_LANES_RUNS = textwrap.dedent('''
    import numpy as np
    import warp as wp
    from stickwarp.skeleton import ProximityPruner, PruneConfig
    from stickwarp.template import make_stick

    def runs(device, lanes):
        """keep, skeleton input, re-centred points and counters of two prunings through one padded
        buffer (the second with fewer points), one thread a point (lanes 1) or a block of lanes,
        with exact ties: some vertices moved onto others (a point as near to both; the lower index)."""
        stick = make_stick()
        verts = np.asarray(stick.surface_vertices, np.float32).copy()
        faces = np.asarray(stick.surface_faces, np.int32)
        rng = np.random.default_rng(7)
        base = verts[rng.integers(0, len(verts), 3000)]
        pts = np.concatenate([base + rng.normal(0.0, 0.02, base.shape),
                              rng.uniform([-0.5, -0.5, -0.2], [0.5, 0.5, 1.8], (1000, 3))]).astype(np.float32)
        moved = verts.copy()
        a = rng.choice(len(verts), 200, replace=False)
        moved[a[100:]] = moved[a[:100]]  # exact duplicates: ties
        pr = ProximityPruner(verts, faces, np.asarray(stick.heel), capacity=len(pts), config=PruneConfig(),
                             device=device)
        pr.lanes = lanes
        pr.slots = 512  # several rounds
        pr.set_view_origin(np.array([1.0, 3.0, 0.6]))
        out = []
        for n in (len(pts), 2500):
            pr(wp.array(pts, dtype=wp.vec3, device=device), wp.array(moved, dtype=wp.vec3, device=device), n)
            si = pr.skeleton_input.numpy().copy()  # (CPU arrays' numpy() is a view)
            out.append((pr.keep.numpy().copy(), si, np.where(si[:, None] != 0, pr.recentred.numpy(), 0.0),
                        pr.counters.numpy().copy()))
        return out

    def ties(device, lanes):
        """The re-centring kernel's pick among exactly equidistant vertices (every vertex twice, a
        shift of its own each): the lower index, by one thread or a block of lanes."""
        from stickwarp.kernels import skeleton as K

        rng = np.random.default_rng(9)
        v = rng.uniform(0.0, 0.1, (300, 3)).astype(np.float32)
        verts = np.concatenate([v, v])
        n = len(verts)
        shift = np.zeros((n, 3), np.float32)
        shift[:, 0] = np.arange(n) * 1e-3
        pts = (v[rng.integers(0, 300, 500)] + rng.normal(0.0, 0.003, (500, 3))).astype(np.float32)
        f = lambda x, t=wp.vec3: wp.array(x, dtype=t, device=device)
        grid = wp.HashGrid(16, 16, 16, device=device)
        grid.build(f(verts), 0.05)
        keep = wp.full(len(pts), 1, dtype=wp.int32, device=device)
        count = wp.array([len(pts)], dtype=wp.int32, device=device)
        station = wp.zeros(n, dtype=wp.int32, device=device)
        view = wp.zeros(1, dtype=wp.vec4, device=device)  # any vertex faces
        si = wp.zeros(len(pts), dtype=wp.int32, device=device)
        out = wp.zeros(len(pts), dtype=wp.vec3, device=device)
        counters = wp.zeros(2, dtype=wp.int32, device=device)
        common = [f(pts), keep]
        rest = [grid.id, f(verts), f(np.ones((n, 3), np.float32)), f(shift), station, 0.015, view, 1]
        if lanes == 1:
            wp.launch(K.recentre_points, dim=len(pts), inputs=common + rest, outputs=[si, out, counters], device=device)
        else:
            wp.launch(K.recentre_points_lanes, dim=128 * lanes, block_dim=lanes, inputs=common + [count] + rest + [lanes, 128],
                      outputs=[si, out, counters], device=device)
        k = np.rint((out.numpy()[:, 0] - pts[:, 0]) / 1e-3).astype(np.int64)
        moved = si.numpy() != 0
        assert moved.sum() > 400
        assert (k[moved] < 300).all(), "a tie went to the higher index"
        return [si.numpy().copy(), out.numpy().copy()]

    def compare(one, other):
        assert one[0][3][0] > 1000 and one[0][3][1] > 500 and one[1][3][0] < one[0][3][0]
        assert not one[1][0][2500:].any() and not one[1][1][2500:].any()
        for x, y in zip(one, other):
            for u, v in zip(x, y):
                assert np.array_equal(u, v)
''')

def test_lanes_prune_and_recentre_as_one_thread(device, tmp_path):
    """CUDA's layout (a block of 8 lanes per point, the points in rounds) keeps and moves the same
    points as one thread a point, ties included; on CPU through CPU blocks in a process of its own
    (the flag changes how modules are built)."""
    if device.startswith("cuda"):
        ns: dict = {}
        exec(_LANES_RUNS, ns)
        one = ns["runs"](device, 1)
        for lanes in (8, 32):
            ns["compare"](one, ns["runs"](device, lanes))
            for x, y in zip(ns["ties"](device, 1), ns["ties"](device, lanes)):
                assert np.array_equal(x, y)
        return
    run_on_cpu_blocks(_LANES_RUNS + textwrap.dedent('''
        one = runs("cpu", 1)
        for lanes in (8, 16):
            compare(one, runs("cpu", lanes))
            for x, y in zip(ties("cpu", 1), ties("cpu", lanes)):
                assert np.array_equal(x, y)
        print("ok")
    '''), tmp_path)
