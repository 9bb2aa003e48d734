"""ICP against Open3D's registration_icp on the same inputs and criteria."""

from __future__ import annotations

import numpy as np
import pytest

o3d = pytest.importorskip("open3d")

from align_testdata import blob_cloud, rotation_error_deg  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from stickwarp.align.icp import icp  # noqa: E402
from stickwarp.align.preprocess import estimate_normals  # noqa: E402


def _pcd(p, n=None):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.astype(np.float64)))
    if n is not None:
        pcd.normals = o3d.utility.Vector3dVector(n.astype(np.float64))
    return pcd


@pytest.mark.parametrize("method", ["point_to_point", "point_to_plane"])
def test_icp_matches_open3d(method, device):
    rng = np.random.default_rng(1)
    target = blob_cloud(3000, seed=2)
    source = blob_cloud(1500, seed=7)  # a different sampling of the same surface
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.05, -0.08, 0.04]).as_matrix()
    T[:3, 3] = [0.03, -0.02, 0.04]
    source = (source - T[:3, 3]) @ T[:3, :3]  # T maps this source onto the target
    source = (source + rng.normal(0, 0.002, source.shape)).astype(np.float32)
    normals = None
    if method == "point_to_plane":
        normals, _ = estimate_normals(target, 0.08, viewpoint=(0, 0, 0), device=device)
        normals = normals.numpy()
    init = np.eye(4)
    init[:3, 3] = [0.01, 0.0, -0.01]
    ours = icp(source, target, max_distance_m=0.1, init=init, method=method, target_normals=normals, device=device)
    est = (o3d.pipelines.registration.TransformationEstimationPointToPoint() if method == "point_to_point"
           else o3d.pipelines.registration.TransformationEstimationPointToPlane())
    ref = o3d.pipelines.registration.registration_icp(
        _pcd(source), _pcd(target, normals), 0.1, init, est,
        o3d.pipelines.registration.ICPConvergenceCriteria(1e-6, 1e-6, 30))
    R = np.asarray(ref.transformation)
    dt = np.linalg.norm(ours.transformation[:3, 3] - R[:3, 3])
    dr = rotation_error_deg(ours.transformation, R)
    print(f"{method}: |dt| = {dt:.2e} m, dR = {dr:.2e} deg, fitness {ours.fitness:.6f} vs {ref.fitness:.6f}, "
          f"rmse {ours.inlier_rmse:.6e} vs {ref.inlier_rmse:.6e}, iterations {ours.iterations}")
    assert dt < 1e-4 and dr < 0.01
    assert abs(ours.fitness - ref.fitness) < 1e-3
    assert abs(ours.inlier_rmse - ref.inlier_rmse) < 1e-5
    assert rotation_error_deg(ours.transformation, T) < 5.0  # a round blob: point-to-point creeps


@pytest.mark.parametrize("cells", [(0.5, 0.25, True), (1.0, 1.0, True), (0.25, 0.5, True), (1.0, 0.25, False)])
def test_grid_cells_change_no_correspondence(cells, device):
    """The target grids' cells only set a query's cost: the coarse grid's rings and the fine grid's
    search bounded by the last match visit every point as near as the nearest, whatever the cells,
    so the run is bit-identical to the defaults' (1, 0.25), and to the rings alone (no warm search)."""
    from stickwarp.align.icp import ICP

    rng = np.random.default_rng(4)
    target = blob_cloud(3000, seed=2)
    source = (blob_cloud(1500, seed=7) + rng.normal(0, 0.002, (1500, 3))).astype(np.float32)
    init = np.eye(4)
    init[:3, 3] = [0.02, -0.01, 0.015]
    out = []
    for coarse, fine, warm in ((1.0, 0.25, True), cells):
        solver = ICP(len(source), max_distance_m=0.1, device=device, cell_fraction=coarse, fine_cell_fraction=fine,
                     warm_search=warm)
        solver.run(source, target, init=init)
        out.append(solver.fetch())
    assert out[0].iterations > 3
    assert np.array_equal(out[0].transformation, out[1].transformation)
    assert out[0].fitness == out[1].fitness and out[0].iterations == out[1].iterations
    with pytest.raises(ValueError, match="cell_fraction"):
        ICP(10, max_distance_m=0.1, cell_fraction=0.0)
    with pytest.raises(ValueError, match="fine_cell_fraction"):
        ICP(10, max_distance_m=0.1, fine_cell_fraction=1.5)
