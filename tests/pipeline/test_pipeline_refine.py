"""The visible-surface pose refinement and the pipeline's stage diagnosis helpers (no pipeline run)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stickwarp.pipeline.diagnose import point_polyline_distance
from stickwarp.pipeline.refine import refine_visible
from stickwarp.pipeline.stages import vertex_normals


def _cylinder(radius: float = 0.015, length: float = 1.2, rings: int = 121, around: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A closed-ish tube along +z (vertices (V, 3), faces (F, 3)), outward winding."""
    z = np.linspace(0.0, length, rings)
    a = np.linspace(0.0, 2 * math.pi, around, endpoint=False)
    v = np.stack([np.repeat(z, around) * 0 + np.tile(radius * np.cos(a), rings),
                  np.tile(radius * np.sin(a), rings), np.repeat(z, around)], -1)
    faces = []
    for r in range(rings - 1):
        for k in range(around):
            i0, i1 = r * around + k, r * around + (k + 1) % around
            j0, j1 = i0 + around, i1 + around
            faces += [[i0, i1, j1], [i0, j1, j0]]
    return v, np.asarray(faces, np.int64)


def test_refine_visible_recovers_offset_and_ignores_an_occluder() -> None:
    rng = np.random.default_rng(0)
    v, f = _cylinder()
    eye = np.array([0.0, -3.0, 0.6])
    n = vertex_normals(v, f)
    # the cloud: the camera-facing half of the true tube, with depth noise along the rays
    facing = ((eye - v) * n).sum(-1) > 0.2 * np.linalg.norm(eye - v, axis=1)
    pts = v[facing][rng.choice(int(facing.sum()), 400, replace=False)]
    ray = pts - eye
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    pts = pts + ray * rng.normal(0.0, 0.002, (len(pts), 1))
    # an occluder (a glove) 4 cm in front of the tube around z = 0.3 m
    glove = np.stack([rng.uniform(-0.05, 0.05, 300), np.full(300, -0.055), rng.uniform(0.22, 0.38, 300)], -1)
    cloud = np.concatenate([pts, glove])
    # the template starts 8 mm off toward the camera and 6 mm sideways
    start = v + np.array([0.006, -0.008, 0.0])
    R, t, inliers = refine_visible(torch.as_tensor(cloud), torch.as_tensor(start),
                                   torch.as_tensor(vertex_normals(start, f)), torch.as_tensor(eye))
    moved = start @ R.numpy().T + t.numpy()
    mid = (v[:, 2] > 0.1) & (v[:, 2] < 1.1)  # the ends slide along the axis freely (no caps)
    off = (moved - v)[mid][:, :2].mean(0)
    assert np.abs(off).max() < 0.002, off
    assert float(inliers) > 100


def test_refine_visible_with_a_bend_mode_recovers_the_bend_and_the_pose() -> None:
    # a tube bent by a known mode (deflection toward -y growing as z^2), seen from its camera side;
    # the template starts straight and 5 mm off: the fitted amplitude and the pose come back
    rng = np.random.default_rng(1)
    v, f = _cylinder()
    eye = np.array([0.0, -3.0, 0.6])
    mode = np.zeros_like(v)
    mode[:, 1] = -(v[:, 2] / 1.2) ** 2 * 0.05  # 5 cm at the far end per unit amplitude
    truth = v + 0.8 * mode
    n = vertex_normals(truth, f)
    facing = ((eye - truth) * n).sum(-1) > 0.2 * np.linalg.norm(eye - truth, axis=1)
    pts = truth[facing][rng.choice(int(facing.sum()), 600, replace=False)]
    pts = pts + rng.normal(0.0, 0.001, pts.shape)
    start = v + np.array([0.004, 0.0, 0.0]) + np.array([0.0, -0.003, 0.0])
    R, t, inliers, a = refine_visible(torch.as_tensor(pts), torch.as_tensor(start),
                                      torch.as_tensor(vertex_normals(start, f)), torch.as_tensor(eye),
                                      radii_m=(0.05, 0.03, 0.02, 0.012), modes=torch.as_tensor(mode)[None],
                                      mode_range=(-2.0, 2.0))
    assert abs(float(a[0]) - 0.8) < 0.1, a
    moved = (start + float(a[0]) * mode) @ R.numpy().T + t.numpy()
    mid = (v[:, 2] > 0.1) & (v[:, 2] < 1.1)
    assert np.abs((moved - truth)[mid][:, :2]).mean(0).max() < 0.003
    # without the mode, the rigid pose cannot follow the bend
    R0, t0, _ = refine_visible(torch.as_tensor(pts), torch.as_tensor(start), torch.as_tensor(vertex_normals(start, f)),
                               torch.as_tensor(eye), radii_m=(0.05, 0.03, 0.02, 0.012))
    rigid = start @ R0.numpy().T + t0.numpy()
    assert np.abs((rigid - truth)[mid][:, :2]).mean(0).max() > np.abs((moved - truth)[mid][:, :2]).mean(0).max()


def test_point_polyline_distance() -> None:
    line = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 1.0]])
    d, s = point_polyline_distance(np.array([[0.1, 0.0, 0.5], [0.0, 0.5, 1.2]]), line)
    assert np.allclose(d, [0.1, 0.2])
    assert np.allclose(s, [0.25, 0.75])


def _bent_cylinder_view(rng: np.random.Generator):
    """The test cylinder bent by half of a bend mode, seen from 3 m: ``(v, f, eye, mode, truth, facing,
    points)`` with 600 camera-facing points of the bent surface, 1 mm noise."""
    v, f = _cylinder()
    eye = np.array([0.0, -3.0, 0.6])
    mode = np.zeros_like(v)
    mode[:, 1] = -(v[:, 2] / 1.2) ** 2 * 0.05
    truth = v + 0.5 * mode
    n = vertex_normals(truth, f)
    facing = ((eye - truth) * n).sum(-1) > 0.2 * np.linalg.norm(eye - truth, axis=1)
    pts = truth[facing][rng.choice(int(facing.sum()), 600, replace=False)] + rng.normal(0.0, 0.001, (600, 3))
    return v, f, eye, mode, truth, facing, pts


def test_refine_visible_cpu_tree_matches_device_path(monkeypatch) -> None:
    """On CPU the refinement pairs by k-d trees; the device path (the distance matrices, no host
    read in the iterations) gives the same correction, mode amplitude and inlier count."""
    import stickwarp.pipeline.refine as refine

    rng = np.random.default_rng(2)
    v, f, eye, mode, truth, facing, pts = _bent_cylinder_view(rng)
    clutter = rng.uniform([-0.3, -0.3, -0.1], [0.3, 0.3, 1.3], (400, 3))  # some inside the crop, most out
    cloud = torch.as_tensor(np.concatenate([pts, clutter]))
    start = v + np.array([0.004, -0.003, 0.0])
    args = (cloud, torch.as_tensor(start), torch.as_tensor(vertex_normals(start, f)), torch.as_tensor(eye))
    kwargs = dict(radii_m=(0.05, 0.03, 0.02, 0.012), modes=torch.as_tensor(mode)[None], mode_range=(-2.0, 2.0))
    tree = refine_visible(*args, **kwargs)
    rigid_tree = refine_visible(*args)
    monkeypatch.setattr(refine, "_CPU_TREE", False)
    dense = refine_visible(*args, **kwargs)
    rigid_dense = refine_visible(*args)
    for a, b in zip(tree + rigid_tree, dense + rigid_dense):
        assert torch.allclose(a, b, rtol=0.0, atol=1e-12), (a, b)
    assert float(tree[2]) > 100


def test_within_radius_paths_agree(monkeypatch, device) -> None:
    """The crop ``_within`` (points with a vertex closer than the radius) three ways: the Warp
    hash-grid launch (CUDA's default, forced here), the k-d tree (CPU's) and the cell-candidate
    distance matrices; the same points, a far cloud and an empty one included. A point within
    1e-9 m of the radius may differ (cdist's rounding): none is that close here."""
    import stickwarp.pipeline.refine as refine

    rng = np.random.default_rng(4)
    vertices = rng.uniform([-0.02, -0.02, 0.0], [0.02, 0.02, 1.4], (3000, 3))
    points = np.concatenate([rng.uniform([-0.3, -0.3, -0.1], [0.3, 0.3, 1.5], (5000, 3)),
                             vertices[::7] + rng.normal(scale=0.01, size=(429, 3)),
                             [[50.0, -20.0, 3.0]]])  # far beyond the grid's cells: a hashed bucket
    gap = np.min(np.abs(np.linalg.norm(points[:, None] - vertices[None], axis=-1) - 0.03))
    assert gap > 1e-9
    truth = torch.as_tensor((np.linalg.norm(points[:, None] - vertices[None], axis=-1) < 0.03).any(1))
    P = torch.as_tensor(points, device=device)
    V = torch.as_tensor(vertices, device=device)
    got = {}
    for name, kernel, tree in (("kernel", True, True), ("tree", False, True), ("cdist", False, False)):
        monkeypatch.setattr(refine, "_WITHIN_KERNEL", kernel)
        monkeypatch.setattr(refine, "_CPU_TREE", tree)
        if name == "tree" and device != "cpu":
            continue
        got[name] = refine._within(P, V, 0.03, 4096)
        assert got[name].dtype == torch.bool and got[name].device == P.device
        assert torch.equal(got[name].cpu(), truth), name
        assert not refine._within(P[:0], V, 0.03, 4096).numel()
        assert not refine._within(P, V[:0], 0.03, 4096).any()
        assert not refine._within(P, V, 0.0, 4096).any()  # nothing is closer than no distance
    assert 400 < int(truth.sum()) < 5000


@pytest.mark.parametrize("prior", [None, 0.5])
def test_refine_visible_kernels_match_the_torch_ops(prior, device) -> None:
    """``refine_visible``'s iterations as Warp launches (pairing, normal equations, damped solve and
    update on the device) against its torch ops, rigid and with a bend mode (its prior on and off),
    on a one-sided cloud with clutter and a slab in front (an occluder): the same correction,
    amplitude and inlier count to float rounding."""
    rng = np.random.default_rng(3)
    v, f, eye, mode, truth, facing, pts = _bent_cylinder_view(rng)
    mid = truth[facing & (np.abs(v[:, 2] - 0.6) < 0.1)]
    slab = mid + 0.02 * (eye - mid) / np.linalg.norm(eye - mid, axis=1, keepdims=True)  # 2 cm toward the camera
    clutter = rng.uniform([-0.3, -0.3, -0.1], [0.3, 0.3, 1.3], (400, 3))
    cloud = torch.as_tensor(np.concatenate([pts, slab, clutter]), device=device)
    start = v + np.array([0.004, -0.003, 0.0])
    args = (cloud, torch.as_tensor(start, device=device), torch.as_tensor(vertex_normals(start, f), device=device),
            torch.as_tensor(eye, device=device))
    for kwargs in (dict(), dict(modes=torch.as_tensor(mode, device=device)[None], mode_range=(-2.0, 2.0),
                                mode_prior=prior)):
        kwargs["radii_m"] = (0.05, 0.03, 0.02, 0.012)
        fused = refine_visible(*args, use_kernels=True, **kwargs)
        ref = refine_visible(*args, use_kernels=False, **kwargs)
        assert len(fused) == len(ref)
        for a, b in zip(fused, ref):
            assert a.shape == b.shape and a.device == b.device
            assert torch.allclose(a, b, rtol=0.0, atol=1e-10), (a, b)
        assert float(fused[2]) > 100
        assert float((fused[1]).norm()) > 1e-3  # it moved: the start is 5 mm off


def test_miss_vertices_keep_the_blade_off_its_bottom_edge() -> None:
    """The surface fit's miss mask (``run.surface_fit_miss_bottom_margin_m``): blade vertices only
    (rest z from the heel on), none within the margin of the bottom edge of their 1 cm column."""
    from types import SimpleNamespace

    from stickwarp.pipeline.config import RunConfig
    from stickwarp.pipeline.stages import Pipeline
    from stickwarp.synth.scene import stick_geometry

    g = stick_geometry()
    rest = torch.as_tensor(np.asarray(g.vertices, np.float64))
    run = RunConfig(surface_fit_miss_from_heel_m=0.0, surface_fit_miss_bottom_margin_m=0.03)
    fake = SimpleNamespace(config=SimpleNamespace(run=run), _rest_surface64=rest, shaft_length=1.45, _miss_mask=None)
    mask = Pipeline._miss_vertices(fake)
    z, x = rest[:, 2], rest[:, 0]
    assert mask.shape == (rest.shape[0],) and 0 < int(mask.sum()) < int((z >= 1.45).sum())
    assert bool((z[mask] >= 1.45).all())
    col = torch.floor(x / 0.01).long()
    for c in torch.unique(col[mask]):
        blade_col = (col == c) & (z >= 1.45)
        assert float(z[blade_col].max() - z[mask & (col == c)].max()) >= 0.03 - 1e-12
    fake.config.run = RunConfig(surface_fit_miss_from_heel_m=0.0)
    fake._miss_mask = None
    assert Pipeline._miss_vertices(fake) is None
