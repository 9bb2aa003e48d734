"""Benchmarks of issue 4: FPFH, global alignment (FPFH on both clouds + RANSAC), ICP.

    python perf/run.py --device cuda align
    python perf/run.py --device cpu --quick align

``align.fpfh``: FPFH of a 100k-point scene-like cloud (a bumpy closed surface of radius ~2 m,
~2 cm spacing, 0.1 m radius: ~60 neighbours; quick: 20k points), points and normals given.
``align.global``: the first frame's global step: FPFH of the downsampled template (0.02 m voxel)
and of a stick cloud seen from one side (~250 points, 3 mm noise, downsampled), feature matching
and RANSAC with 40,000 hypotheses (quick: 4,000). Peer: Open3D ``compute_fpfh_feature`` on both
+ ``registration_ransac_based_on_feature_matching`` (same radius, tau, ransac_n, checkers, as
many iterations, confidence 1 so that it runs them all).
``align.success``: the issue's check as a value: generates first frames (slap and wrist, 20
seeds each; quick: 2 each), prunes them by the truth labels, places the template at a random pose
far away, and reports the fraction aligned within 2 deg / 2 cm by stickwarp (global + ICP) and
by Open3D (its RANSAC on the same points, normals, features and parameters + its ICP).
``align.icp``: one frame's ICP, 30 point-to-point iterations forced (relative criteria 0) of the
template's vertices onto a 5k-point cloud, 0.05 m max distance; on CUDA a graph replay. Peer:
Open3D ``registration_icp`` with the same inputs and criteria.
"""

from __future__ import annotations

import statistics

import numpy as np

from harness import Case, Context, Value, benchmark, time_callable, warp_kernel_profile


def _o3d_cloud(points, normals=None):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pcd


def _blob(n: int, radius_m: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    x, y, z = d.T
    r = 1.0 + 0.16 * np.sin(3 * x + 0.3) * np.cos(2 * y + 0.7) + 0.1 * z**2 + 0.12 * x * y
    return (d * (radius_m * r)[:, None] + rng.normal(0, 0.003, (n, 3))).astype(np.float32)


def _stick_view(n_points: int, seed: int = 0):
    """The default template (vertices, outward normals) and a one-sided, noisy, posed view of it."""
    from scipy.spatial.transform import Rotation

    from stickwarp.template import make_stick

    tpl = make_stick()
    rng = np.random.default_rng(seed)
    v, f = np.asarray(tpl.surface_vertices, np.float64), np.asarray(tpl.surface_faces, np.int64)
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    # area-weighted vertex normals (as Open3D's compute_vertex_normals; no Open3D needed here)
    vertex_normals = np.zeros_like(v)
    for c in range(3):
        np.add.at(vertex_normals, f[:, c], cross)
    vertex_normals /= np.linalg.norm(vertex_normals, axis=1, keepdims=True)
    area = np.linalg.norm(cross, axis=1)
    pick = rng.choice(len(f), 20 * n_points, p=area / area.sum())
    w = rng.dirichlet([1.0, 1.0, 1.0], len(pick))
    p = (v[f[pick]] * w[..., None]).sum(axis=1)
    n = cross[pick] / area[pick, None]
    viewpoint_template = np.array([0.0, -3.5, 0.8])
    visible = np.einsum("ij,ij->i", n, viewpoint_template - p) > 0
    p = p[visible]
    p = p[rng.choice(len(p), min(n_points, len(p)), replace=False)] + rng.normal(0, 0.003, (min(n_points, len(p)), 3))
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [0.4, -0.3, 1.1]).as_matrix()
    T[:3, 3] = [0.5, 1.0, 0.3]
    cloud = (p @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    viewpoint = T[:3, :3] @ viewpoint_template + T[:3, 3]
    return v.astype(np.float32), vertex_normals.astype(np.float32), cloud, viewpoint


@benchmark("align.fpfh")
def bench_fpfh(ctx: Context) -> Case:
    import open3d as o3d

    from stickwarp.align.fpfh import compute_fpfh
    from stickwarp.align.preprocess import estimate_normals

    n = 20_000 if ctx.quick else 100_000
    radius = 0.1
    pts = _blob(n, 2.0 * np.sqrt(n / 100_000))  # same density at every size
    normals, _ = estimate_normals(pts, 0.06, viewpoint=(0.0, 0.0, 0.0), device=ctx.device)
    import warp as wp

    wpts = wp.array(pts, dtype=wp.vec3, device=ctx.device)
    pcd = _o3d_cloud(pts, normals.numpy())
    param = o3d.geometry.KDTreeSearchParamRadius(radius)
    return Case(fn=lambda: compute_fpfh(wpts, normals, radius, device=ctx.device), size=f"{n // 1000}k points, r 0.1 m",
                peer_fn=lambda: o3d.pipelines.registration.compute_fpfh_feature(pcd, param),
                peer="open3d compute_fpfh_feature (cpu, KDTreeSearchParamRadius)")


@benchmark("align.global")
def bench_global(ctx: Context) -> Case:
    import open3d as o3d

    from stickwarp.align.config import AlignConfig
    from stickwarp.align.global_align import global_registration, prepare_cloud, prepare_downsampled

    hypotheses = 4_000 if ctx.quick else 40_000
    cfg = AlignConfig(ransac_hypotheses=hypotheses)
    V, VN, cloud, viewpoint = _stick_view(250)
    src0 = prepare_cloud(V, cfg, reference_normals=VN, device=ctx.device)
    tgt0 = prepare_cloud(cloud, cfg, viewpoint=viewpoint, device=ctx.device)
    sp, sn, tp, tn = (a.numpy() for a in (src0.points, src0.normals, tgt0.points, tgt0.normals))
    import warp as wp

    w = [wp.array(a, dtype=wp.vec3, device=ctx.device) for a in (sp, sn, tp, tn)]

    def ours():
        s = prepare_downsampled(w[0], w[1], cfg, device=ctx.device, scratch="bench_source")
        t = prepare_downsampled(w[2], w[3], cfg, device=ctx.device, scratch="bench_target")
        return global_registration(s, t, cfg, seed=0, device=ctx.device)

    reg = o3d.pipelines.registration
    spcd, tpcd = _o3d_cloud(sp, sn), _o3d_cloud(tp, tn)
    param = o3d.geometry.KDTreeSearchParamRadius(cfg.feature_radius_m)
    tau = cfg.max_correspondence_m
    checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(cfg.edge_similarity), reg.CorrespondenceCheckerBasedOnDistance(tau)]

    def peer():
        fs = reg.compute_fpfh_feature(spcd, param)
        ft = reg.compute_fpfh_feature(tpcd, param)
        return reg.registration_ransac_based_on_feature_matching(
            spcd, tpcd, fs, ft, False, tau, reg.TransformationEstimationPointToPoint(False), cfg.ransac_n, checkers,
            reg.RANSACConvergenceCriteria(hypotheses, 1.0))

    def profile() -> dict:
        if not ctx.device.startswith("cuda"):
            return {}
        prof = warp_kernel_profile(ours, device=ctx.device)
        return {f"profile_{k}": v for k, v in prof.items()}

    return Case(fn=ours, extra_fn=profile, size=f"template {len(sp)} + cloud {len(tp)} points, {hypotheses // 1000}k hypotheses",
                peer_fn=peer, peer="open3d fpfh x2 + registration_ransac_based_on_feature_matching (cpu)",
                peer_runs=3, extra={"ransac_n": cfg.ransac_n, "max_sample_tries": cfg.max_sample_tries,
                                    "match_direction": cfg.match_direction})


@benchmark("align.icp")
def bench_icp(ctx: Context) -> Case:
    import open3d as o3d

    from stickwarp.align.icp import ICP

    V, _, cloud, _ = _stick_view(5_000, seed=1)
    from scipy.spatial.transform import Rotation

    init = np.eye(4)
    init[:3, :3] = Rotation.from_euler("xyz", [0.4, -0.3, 1.1]).as_matrix() @ Rotation.from_rotvec([0.02, 0.01, -0.02]).as_matrix()
    init[:3, 3] = [0.51, 1.01, 0.29]
    solver = ICP(len(V), max_distance_m=0.05, max_iteration=30, relative_fitness=0.0, relative_rmse=0.0,
                 target_capacity=len(cloud), device=ctx.device)
    import warp as wp

    wv = wp.array(V, dtype=wp.vec3, device=ctx.device)
    wc = wp.array(cloud, dtype=wp.vec3, device=ctx.device)
    reg = o3d.pipelines.registration
    spcd, tpcd = _o3d_cloud(V), _o3d_cloud(cloud)
    crit = reg.ICPConvergenceCriteria(0.0, 0.0, 30)

    def peer():
        return reg.registration_icp(spcd, tpcd, 0.05, init, reg.TransformationEstimationPointToPoint(), crit)

    def check():
        solver.run(wv, wc, init=init)
        ours = solver.fetch().transformation
        ref = np.asarray(peer().transformation)
        return {"max_abs_diff_vs_peer": float(np.abs(ours - ref).max())}

    return Case(fn=lambda: solver.run(wv, wc, init=init), size=f"{len(V)} template vertices onto {len(cloud)} points, 30 iterations",
                peer_fn=peer, peer="open3d registration_icp point-to-point (cpu)", extra_fn=check)


@benchmark("align.success")
def bench_success(ctx: Context):
    import tempfile
    from pathlib import Path

    from harness import Value

    from stickwarp.align.config import AlignConfig
    from stickwarp.align.evaluate import load_case, run_case
    from stickwarp.synth.shot import generate_shot

    seeds = range(2) if ctx.quick else range(20)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for shot in ("slap", "wrist"):
            for seed in seeds:
                out = Path(tmp) / f"{shot}{seed}"
                generate_shot(out, shot=shot, seed=seed, frames=1, device=ctx.device)
                case = load_case(out, placement_seed=1000 + seed)
                row = run_case(case, AlignConfig(), seed=seed, device=ctx.device)
                # the same without the turned-over candidate (AlignConfig.global_flip_check), for the ratio
                row["no_flip_ok"] = run_case(case, AlignConfig(global_flip_check=False), seed=seed, device=ctx.device,
                                             open3d=False)["ok"]
                rows.append((shot, row))
    ok = [r["ok"] for _, r in rows]
    o3d_ok = [r["o3d_ok"] for _, r in rows]
    per_shot = {f"{s}_rate": float(np.mean([r["ok"] for t, r in rows if t == s])) for s in ("slap", "wrist")}
    return Value(value=float(np.mean(ok)), unit="fraction within 2 deg and 2 cm", size=f"{len(rows)} first frames",
                 extra={"open3d_rate": float(np.mean(o3d_ok)), **per_shot,
                        "no_flip_check_rate": float(np.mean([r["no_flip_ok"] for _, r in rows])),
                        "failures": [r["case"] for _, r in rows if not r["ok"]],
                        "pruning": "truth labels (shaft, blade): stand-in for the motion stage"})


@benchmark("align.icp.kernels")
def bench_icp_kernels(ctx: Context) -> list[tuple[str, Value]]:
    """CUDA only: where ``align.icp``'s time goes (:func:`harness.warp_kernel_profile`, the launches
    run directly), for the default search (each bounded by the last iteration's match on the fine
    grid, cells of half the max distance, split between ``ICP_SEARCH_LANES`` lanes a point), the
    same with one thread a point (the layout before 2026-12-25) and with 32 lanes, a fine
    grid of a quarter of the distance, and the coarse grid's rings alone (no warm search, the search
    before 2026-12-21): the same correspondences, a different number of candidates per query and
    thread. ``graph_median_ms``: the whole run replayed as a CUDA graph (``align.icp``'s figure)."""
    if not ctx.device.startswith("cuda"):
        return []
    import warp as wp

    from stickwarp.align.icp import ICP

    V, _, cloud, _ = _stick_view(5_000, seed=1)
    init = np.eye(4)
    init[:3, 3] = [0.51, 1.01, 0.29]
    wv = wp.array(V, dtype=wp.vec3, device=ctx.device)
    wc = wp.array(cloud, dtype=wp.vec3, device=ctx.device)
    rows = []
    from stickwarp.align.icp import ICP_SEARCH_LANES

    for label, kw in ((f"warm search, fine cells 0.5 x max distance, {ICP_SEARCH_LANES} lanes a point", {}),
                      ("warm search, fine cells 0.5 x max distance, one thread a point", {"search_lanes": 1}),
                      ("warm search, fine cells 0.5 x max distance, 32 lanes a point", {"search_lanes": 32}),
                      ("warm search, fine cells 0.25 x max distance", {"fine_cell_fraction": 0.25}),
                      ("rings alone (cells of the max distance)", {"warm_search": False})):
        solver = ICP(len(V), max_distance_m=0.05, max_iteration=30, relative_fitness=0.0, relative_rmse=0.0,
                     target_capacity=len(cloud), device=ctx.device, use_graph=False, **kw)

        def call(solver=solver) -> None:
            solver.run(wv, wc, init=init)

        for _ in range(3):
            call()
        prof = warp_kernel_profile(call, device=ctx.device)
        graphed = ICP(len(V), max_distance_m=0.05, max_iteration=30, relative_fitness=0.0, relative_rmse=0.0,
                      target_capacity=len(cloud), device=ctx.device, **kw)
        times = time_callable(lambda: graphed.run(wv, wc, init=init), device=ctx.device, runs=ctx.runs, warmup=3)
        rows.append(("align.icp.kernels", Value(
            value=prof.pop("gpu_ms"), unit="ms of GPU time, one 30-iteration run's Warp kernels",
            size=f"{len(V)} template vertices onto {len(cloud)} points, {label}",
            extra={"graph_median_ms": round(statistics.median(times), 4), **kw, **prof})))
    return rows
