"""Success rate of the global alignment on the generator's first frames (the issue's check).

A case is one generated shot's first frame: the cloud pruned by the truth labels (stick points
only: a stand-in for the motion stage) and the shot's template placed at a random pose far away.
Global alignment + ICP succeeds when the recovered pose is within 2 degrees and 2 cm (at the
template's centroid) of the truth. Open3D's ``registration_ransac_based_on_feature_matching``
runs on the same downsampled points, normals and features with the same parameters, followed by
Open3D's ICP with the same schedule.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from stickwarp.align.config import AlignConfig

__all__ = ["Case", "load_case", "run_case", "rotation_error_deg"]

STICK_LABELS = (1, 2)  # stickwarp.synth.labels.SHAFT, BLADE


@dataclasses.dataclass
class Case:
    """One first frame: ``cloud`` (N, 3) float32 world metres, ``template`` (V, 3) and
    ``template_normals`` (V, 3) float32 placed by ``placement`` (4, 4), ``truth`` (4, 4) taking
    the placed template onto the cloud, ``viewpoint`` (3,) the left camera centre."""

    name: str
    cloud: np.ndarray
    template: np.ndarray
    template_normals: np.ndarray
    truth: np.ndarray
    viewpoint: np.ndarray


def rotation_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    """Angle of ``A[:3, :3]^T B[:3, :3]``, degrees."""
    R = A[:3, :3].T @ B[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _random_placement(rng: np.random.Generator) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    G = np.eye(4)
    G[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    G[:3, 3] = rng.uniform(-5.0, 5.0, 3) + np.array([10.0, 0.0, 0.0])
    return G


def load_case(shot_dir: str | Path, *, placement_seed: int = 0, truth_dir: str | Path | None = None) -> Case:
    """Reads a generated shot's frame 0 (``clouds/000000.ply``, ``template.obj``, ``cameras.json``)
    and its truth (``poses.npy``, ``frames/000000.npz`` labels)."""
    import open3d as o3d

    shot_dir = Path(shot_dir)
    truth_dir = Path(truth_dir) if truth_dir is not None else shot_dir.parent / (shot_dir.name + "_truth")
    mesh = o3d.io.read_triangle_mesh(str(shot_dir / "template.obj"))
    mesh.compute_vertex_normals()
    V, VN = np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals)
    points = np.asarray(o3d.io.read_point_cloud(str(shot_dir / "clouds" / "000000.ply")).points)
    labels = np.load(truth_dir / "frames" / "000000.npz")["labels"]
    cam = json.loads((shot_dir / "cameras.json").read_text())["left"]
    viewpoint = -np.asarray(cam["R"]).T @ np.asarray(cam["t"])
    pose = np.load(truth_dir / "poses.npy")[0]
    G = _random_placement(np.random.default_rng(placement_seed))
    return Case(name=shot_dir.name, cloud=points[np.isin(labels, STICK_LABELS)].astype(np.float32),
                template=(V @ G[:3, :3].T + G[:3, 3]).astype(np.float32),
                template_normals=(VN @ G[:3, :3].T).astype(np.float32),
                truth=pose @ np.linalg.inv(G), viewpoint=viewpoint)


def _errors(T: np.ndarray, case: Case) -> tuple[float, float]:
    c = case.template.mean(axis=0).astype(np.float64)
    dt = (T[:3, :3] @ c + T[:3, 3]) - (case.truth[:3, :3] @ c + case.truth[:3, 3])
    return rotation_error_deg(T, case.truth), float(np.linalg.norm(dt))


def run_case(case: Case, config: AlignConfig = AlignConfig(), *, seed: int = 0, device: str = "cpu",
             open3d: bool = True) -> dict:
    """Aligns one case with stickwarp (and Open3D); returns errors (degrees, metres) and success flags."""
    from stickwarp.align.global_align import global_registration, long_axis_flip, prepare_cloud
    from stickwarp.align.icp import icp

    src = prepare_cloud(case.template, config, reference_normals=case.template_normals, device=device)
    tgt = prepare_cloud(case.cloud, config, viewpoint=case.viewpoint, device=device)
    T, info = global_registration(src, tgt, config, seed=seed, device=device).fetch()
    cull = dict(viewpoint=case.viewpoint, source_normals=case.template_normals) if config.icp_cull_back_faces else {}
    def refine(T):
        for d in config.icp_refine_schedule_m:
            res = icp(case.template, case.cloud, max_distance_m=d, init=T, device=device, **cull)
            T = res.transformation
        return T, res.fitness

    T, fitness = refine(T)
    if config.global_flip_check:  # as the align stage does
        T_flip, fitness_flip = refine(T @ long_axis_flip(case.template))
        if fitness_flip > fitness:
            T = T_flip
    dr, dt = _errors(T, case)
    row = {"case": case.name, "rot_err_deg": dr, "trans_err_m": dt, "ok": dr < 2.0 and dt < 0.02,
           "n_cloud": int(len(case.cloud)), "n_source": int(src.points.shape[0]), "n_target": int(tgt.points.shape[0]),
           "ransac_valid": info["n_valid"], "transform": T}
    if open3d:
        import open3d as o3d

        reg = o3d.pipelines.registration

        def pcd(p, n=None):
            q = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(p, dtype=np.float64)))
            if n is not None:
                q.normals = o3d.utility.Vector3dVector(np.asarray(n, dtype=np.float64))
            return q

        def feat(f):
            out = reg.Feature()
            out.data = f.numpy().T.astype(np.float64)
            return out

        tau = config.max_correspondence_m
        checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(config.edge_similarity),
                    reg.CorrespondenceCheckerBasedOnDistance(tau)]
        res = reg.registration_ransac_based_on_feature_matching(
            pcd(src.points.numpy(), src.normals.numpy()), pcd(tgt.points.numpy(), tgt.normals.numpy()),
            feat(src.features), feat(tgt.features), config.mutual_filter, tau,
            reg.TransformationEstimationPointToPoint(False), config.ransac_n, checkers,
            reg.RANSACConvergenceCriteria(config.ransac_hypotheses, 1.0))
        T3 = np.asarray(res.transformation)
        for d in config.icp_refine_schedule_m:
            T3 = np.asarray(reg.registration_icp(pcd(case.template), pcd(case.cloud), d, T3).transformation)
        dr3, dt3 = _errors(T3, case)
        row.update({"o3d_rot_err_deg": dr3, "o3d_trans_err_m": dt3, "o3d_ok": dr3 < 2.0 and dt3 < 0.02})
    return row
