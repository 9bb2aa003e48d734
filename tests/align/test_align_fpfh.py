"""FPFH and normals against Open3D on the same points, normals and radius."""

from __future__ import annotations

import math

import numpy as np
import pytest

o3d = pytest.importorskip("open3d")

from stickwarp.align.fpfh import compute_fpfh  # noqa: E402
from stickwarp.align.preprocess import estimate_normals, voxel_downsample  # noqa: E402
from align_testdata import blob_cloud, torus_vertices  # noqa: E402


def open3d_fpfh(points: np.ndarray, normals: np.ndarray, radius: float) -> np.ndarray:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pcd.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    f = o3d.pipelines.registration.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamRadius(radius))
    return np.asarray(f.data).T


def _stick_vertices():
    """The project's stick template: vertices and area-weighted vertex normals (flat faces: many
    exactly equal normals, the ties that Open3D's pair-feature source choice must agree on)."""
    from stickwarp.template import make_stick

    tpl = make_stick()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(tpl.surface_vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(tpl.surface_faces, np.int32)))
    mesh.compute_vertex_normals()
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.vertex_normals, np.float32)


def _cases():
    v, n = torus_vertices()
    yield "torus-mesh", v, n, 0.06
    v, n = _stick_vertices()
    yield "stick-mesh", v, n, 0.05
    p = blob_cloud(2000)
    yield "blob", p, None, 0.12


def _case(name, device):
    _, points, normals, radius = next(c for c in _cases() if c[0] == name)
    if normals is None:
        nrm, _ = estimate_normals(points, radius * 0.5, viewpoint=(0.0, 0.0, 0.0), device=device)
        normals = nrm.numpy()
    return points, normals, radius


def _pair_bins(p1, n1, p2, n2, swap: bool) -> tuple[int, int, int]:
    """Open3D's ComputePairFeatures and bins, with the source choice forced (float64, no FMA)."""
    dp = p2 - p1
    dist = math.sqrt(dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2])
    ns, nt, f2 = n1, n2, (n1[0] * dp[0] + n1[1] * dp[1] + n1[2] * dp[2]) / dist
    if swap:
        ns, nt, dp, f2 = n2, n1, -dp, -(n2[0] * dp[0] + n2[1] * dp[1] + n2[2] * dp[2]) / dist
    v = np.cross(dp, ns)
    v = v / math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    w = np.cross(ns, v)
    f1 = v[0] * nt[0] + v[1] * nt[1] + v[2] * nt[2]
    f0 = math.atan2(w[0] * nt[0] + w[1] * nt[1] + w[2] * nt[2], ns[0] * nt[0] + ns[1] * nt[1] + ns[2] * nt[2])
    return tuple(min(max(int(math.floor(x)), 0), 10)
                 for x in (11 * (f0 + math.pi) / (2 * math.pi), 11 * (f1 + 1) * 0.5, 11 * (f2 + 1) * 0.5))


def _acos_tie_pairs(points: np.ndarray, normals: np.ndarray, radius: float):
    """Neighbour pairs (i, j) whose pair-feature source choice hangs on the last bit and changes a
    bin: |cos| of the two normals to the line differ, but libm's acos rounds both to one double (or
    out of order). Open3D <= 0.19 compares acos(|a1|) > acos(|a2|): no swap from either end, so i's
    and j's SPFH see mirrored f2 (bins 4 and 6 on the torus). Open3D 0.20 and our kernel compare
    |a1| < |a2|: the same source from both ends, as for any other pair. Arithmetic as Open3D's
    (float64, no FMA). Returns the pairs, (M, 2), and the larger |cos| of each."""
    from scipy.spatial import cKDTree

    p = points.astype(np.float64)
    n = normals.astype(np.float64)
    pairs = np.array(sorted(cKDTree(p).query_pairs(radius * (1 + 1e-9))), dtype=np.int64).reshape(-1, 2)
    i, j = pairs.T
    dp = p[j] - p[i]
    d2 = dp[:, 0] * dp[:, 0] + dp[:, 1] * dp[:, 1] + dp[:, 2] * dp[:, 2]
    dist = np.sqrt(d2)
    ok = (d2 < radius * radius) & (dist > 0)
    a1 = np.abs((n[i, 0] * dp[:, 0] + n[i, 1] * dp[:, 1] + n[i, 2] * dp[:, 2]) / np.where(ok, dist, 1.0))
    a2 = np.abs((n[j, 0] * dp[:, 0] + n[j, 1] * dp[:, 1] + n[j, 2] * dp[:, 2]) / np.where(ok, dist, 1.0))
    keep = []
    for k in np.where(ok & (np.abs(a1 - a2) < 1e-12))[0]:
        for s, t, cs, ct in ((i[k], j[k], a1[k], a2[k]), (j[k], i[k], a2[k], a1[k])):  # seen from either end
            ours, old = bool(cs < ct), bool(math.acos(cs) > math.acos(ct))
            if ours != old and _pair_bins(p[s], n[s], p[t], n[t], ours) != _pair_bins(p[s], n[s], p[t], n[t], old):
                keep.append(k)
                break
    return pairs[keep], np.maximum(a1, a2)[keep]


def _open3d_breaks_acos_ties_by_order(points, normals, radius, pairs, cos1) -> bool:
    """Whether the installed Open3D takes the acos (<= 0.19) side of such a tie: probed on a cloud of
    the one pair whose f2 bins differ most between the two choices."""
    if len(pairs) == 0:
        return False
    k = int(np.argmax(cos1))
    idx = list(pairs[k])
    ref = open3d_fpfh(points[idx], normals[idx], radius)
    return bool(np.abs(ref[:, 22:33]).max() < 150.0)  # split 100 / 100, not 200 in one bin


@pytest.mark.parametrize("name", ["torus-mesh", "stick-mesh", "blob"])
def test_fpfh_matches_open3d(name, device):
    points, normals, radius = _case(name, device)
    ours = compute_fpfh(points, normals, radius, device=device).numpy()
    ref = open3d_fpfh(points, normals, radius)
    assert ours.shape == ref.shape == (len(points), 33)
    err = np.abs(ours - ref).max(axis=1)
    compared = np.ones(len(points), bool)
    pairs, cos1 = _acos_tie_pairs(points, normals, radius)
    if _open3d_breaks_acos_ties_by_order(points, normals, radius, pairs, cos1):
        # Open3D <= 0.19 disagrees with Open3D 0.20 (and us) on these last-bit ties; the FPFH of
        # both ends and of all their neighbours depends on them (test_fpfh_near_tie_source_choice)
        from scipy.spatial import cKDTree

        tree = cKDTree(points.astype(np.float64))
        for i in np.unique(pairs):
            compared[tree.query_ball_point(points[i].astype(np.float64), radius)] = False
        assert compared.mean() > 0.95, f"{name}: {np.sum(~compared)} of {len(points)} points on last-bit ties"
    print(f"{name}: {len(points)} points, open3d {o3d.__version__}, {len(pairs)} acos ties, "
          f"{np.sum(~compared)} points left out, max |FPFH - Open3D| = {err[compared].max():.2e}")
    assert err[compared].max() < 1e-3, (
        f"{name}: max |FPFH - Open3D| = {err[compared].max():.3g} at point {np.flatnonzero(compared)[err[compared].argmax()]}")


def test_fpfh_near_tie_source_choice(device):
    """A pair whose |cos| differ in the last bit (torus vertices where the mesh normals are
    (0, 0, -1) up to 1e-17 components, e.g. points 1345 and 1285): the pair feature takes the same
    source from both ends, so both SPFH put their f2 count in the same bin (Open3D 0.20's choice,
    reproducible on every device). Open3D 0.19.0 splits it (bins 4 and 6): 3.27 at point 1345 in
    test_fpfh_matches_open3d before that test learnt to leave such ties out."""
    points, normals, radius = _case("torus-mesh", device)
    pairs, cos1 = _acos_tie_pairs(points, normals, radius)
    assert len(pairs) > 0  # the data keeps such ties
    idx = list(pairs[int(np.argmax(cos1))])
    ours = compute_fpfh(points[idx], normals[idx], radius, device=device).numpy()
    assert np.abs(ours[:, 22:33]).max() == pytest.approx(200.0, abs=1e-4), ours[:, 22:33]
    ref = open3d_fpfh(points[idx], normals[idx], radius)
    if _open3d_breaks_acos_ties_by_order(points, normals, radius, pairs, cos1):
        pytest.xfail(f"open3d {o3d.__version__} breaks last-bit ties by acos order (<= 0.19): f2 {ref[0, 22:33].round()}")
    assert np.abs(ours - ref).max() < 1e-3


@pytest.mark.parametrize("name", ["torus-mesh", "blob"])
def test_fpfh_independent_of_point_order(name, device):
    """The same cloud in another order (other neighbour orders in every hash-grid cell, as a
    different build or device could give): bit-identical histograms, row for row."""
    points, normals, radius = _case(name, device)
    ours = compute_fpfh(points, normals, radius, device=device).numpy()
    for seed in range(2):
        perm = np.random.default_rng(seed).permutation(len(points))
        shuffled = compute_fpfh(points[perm], normals[perm], radius, device=device).numpy()
        np.testing.assert_array_equal(shuffled, ours[perm])


@pytest.mark.parametrize("name", ["torus-mesh", "stick-mesh", "blob"])
def test_fpfh_device_matches_cpu(name, device):
    """The device's histograms against the CPU kernel's (independent of the installed Open3D)."""
    if device == "cpu":
        pytest.skip("compares another device with the CPU")
    points, normals, radius = _case(name, "cpu")
    cpu = compute_fpfh(points, normals, radius, device="cpu").numpy()
    dev = compute_fpfh(points, normals, radius, device=device).numpy()
    err = np.abs(dev - cpu)
    print(f"{name}: {device} vs cpu: max {err.max():.2e}, {int(np.sum(err > 0))} values differ")
    assert err.max() < 1e-5, f"{name}: max |FPFH {device} - cpu| = {err.max():.3g} at point {err.max(axis=1).argmax()}"


def test_normals_match_open3d_up_to_sign(device):
    p = blob_cloud(1500, seed=3)
    ours, _ = estimate_normals(p, 0.08, viewpoint=(0.0, 0.0, 0.0), device=device)
    ours = ours.numpy()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.astype(np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamRadius(0.08))
    ref = np.asarray(pcd.normals)
    dots = np.abs(np.sum(ours * ref, axis=1))
    assert np.percentile(dots, 1) > 0.999
    # oriented towards the viewpoint (inside this closed surface): normals point inwards
    assert np.all(np.sum(ours * -p, axis=1) >= 0)


def test_voxel_downsample_matches_open3d(device):
    p = blob_cloud(3000, seed=5)
    ours, _ = voxel_downsample(p, 0.05, device=device)
    ours = ours.numpy()
    ref = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.astype(np.float64))).voxel_down_sample(0.05).points)
    assert len(ours) == len(ref)
    a = ours[np.lexsort(ours.T)]
    b = ref[np.lexsort(ref.T)]
    assert np.abs(a - b).max() < 1e-5
