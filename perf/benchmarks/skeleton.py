"""Benchmarks of issue 5: the L1-medial skeleton alone and the whole per-frame stage.

    python perf/run.py --device cuda skeleton
    python perf/run.py --device cpu --quick skeleton

``skeleton.l1``: L1-medial contraction of a pruned stick cloud (20k points, 1,000 samples; quick:
5k / 300) to convergence (all stages). ``skeleton.stage``: one frame of proximity pruning (100k-point
cloud: the stick's visible surface plus clutter; quick: 30k) + re-centring + L1-medial skeleton +
shaft polyline + robust curve, steady state (on CUDA one graph replay plus the curve's launch).
No peer: no package implements the L1-medial skeleton (tests/skeleton compares against a NumPy
transcription of the paper, too slow to time at these sizes: ~20M pair terms per iteration).
"""

from __future__ import annotations

import numpy as np

from harness import Case, Context, Value, benchmark, warp_kernel_profile


def _stick_cloud(n_stick: int, n_clutter: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, object]:
    """A stick-like cloud: the template's camera-facing surface (1.5 mm noise), plus clutter."""
    from stickwarp.template import make_stick

    tpl = make_stick()
    rng = np.random.default_rng(seed)
    v = np.asarray(tpl.surface_vertices, np.float64)
    f = np.asarray(tpl.surface_faces)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area = 0.5 * np.linalg.norm(n, axis=1)
    centroid = v[f].mean(1)
    facing = np.einsum("ij,ij->i", n, centroid - v.mean(0)) * np.sign(np.einsum("ij,j->i", n, [0.3, -1.0, 0.0])) > 0
    prob = np.where(facing, area, 0.0)
    pick = rng.choice(len(f), n_stick, p=prob / prob.sum())
    w = rng.dirichlet([1, 1, 1], n_stick)
    stick = (v[f[pick]] * w[..., None]).sum(1) + rng.normal(0, 0.0015, (n_stick, 3))
    clutter = rng.uniform([-1.5, 0.5, -0.5], [1.5, 4.0, 2.5], (n_clutter, 3))
    cloud = np.concatenate([stick, clutter]).astype(np.float32)
    rng.shuffle(cloud)
    return cloud, v.astype(np.float32), tpl


@benchmark("skeleton.l1")
def bench_l1(ctx: Context) -> Case:
    import warp as wp

    from stickwarp.skeleton import L1MedialConfig, L1MedialSolver

    n_points, n_samples = (5_000, 300) if ctx.quick else (20_000, 1_000)
    cloud, _, _ = _stick_cloud(n_points, 0)
    solver = L1MedialSolver(len(cloud), L1MedialConfig(n_samples=n_samples), ctx.device)
    pts = wp.array(cloud, dtype=wp.vec3, device=ctx.device)
    mask = wp.ones(len(cloud), dtype=wp.int32, device=ctx.device)
    axis = wp.array(np.array([[0.0, 0.0, 1.0]], np.float32), dtype=wp.vec3, device=ctx.device)
    graph = None
    if ctx.device.startswith("cuda"):
        solver(pts, mask, axis)
        with wp.ScopedCapture(device=ctx.device) as cap:
            solver(pts, mask, axis)
        graph = cap.graph

    def run() -> None:
        if graph is not None:
            wp.capture_launch(graph)
        else:
            solver(pts, mask, axis)

    def extra() -> dict:
        si, sf = solver.state_i.numpy(), solver.state_f.numpy()
        return {"iterations": int(si[3]), "stages": int(si[6]), "h0_m": round(float(sf[1]), 4), "cuda_graph": graph is not None}

    return Case(fn=run, size=f"{n_points} pruned points, {n_samples} samples", extra_fn=extra)


@benchmark("skeleton.stage")
def bench_stage(ctx: Context) -> Case:
    import torch

    from stickwarp.curve import CurveStage
    from stickwarp.skeleton import SkeletonConfig, SkeletonStage

    n_stick, n_clutter = (8_000, 22_000) if ctx.quick else (20_000, 80_000)
    cloud, verts, tpl = _stick_cloud(n_stick, n_clutter)
    sk = SkeletonStage(tpl, SkeletonConfig(), ctx.device, capacity=len(cloud), view_origin=np.array([1.0, -3.0, 0.7]))
    cs = CurveStage(sk.config.polyline.n_bins, device=ctx.device)
    c = torch.as_tensor(cloud, device=ctx.device)
    v = torch.as_tensor(verts, device=ctx.device)

    def run() -> None:
        cs.run(sk.run(c, v))

    def extra() -> dict:
        q = {k: float(x) for k, x in sk.quality().items()}
        q.update({k: float(x) for k, x in cs.quality().items()})
        return {"points_kept": int(q["points_kept"]), "iterations": int(q["skeleton_iterations"]),
                "curve_ok": bool(q["curve_ok"]), "cuda_graph": sk._graph is not None}

    return Case(fn=run, size=f"{len(cloud)} points ({n_stick} on the stick), {len(verts)} template vertices", extra_fn=extra)


@benchmark("skeleton.stage.kernels")
def bench_stage_kernels(ctx: Context) -> list[tuple[str, Value]]:
    """CUDA only: where ``skeleton.stage``'s time goes (:func:`harness.warp_kernel_profile`, the
    stage's launches run directly, no graph; the curve's torch ops are not seen)."""
    if not ctx.device.startswith("cuda"):
        return []
    import torch

    from stickwarp.curve import CurveStage
    from stickwarp.skeleton import SkeletonConfig, SkeletonStage

    cloud, verts, tpl = _stick_cloud(20_000, 80_000)
    sk = SkeletonStage(tpl, SkeletonConfig(), ctx.device, capacity=len(cloud), view_origin=np.array([1.0, -3.0, 0.7]),
                       use_graph=False)
    cs = CurveStage(sk.config.polyline.n_bins, device=ctx.device)
    c = torch.as_tensor(cloud, device=ctx.device)
    v = torch.as_tensor(verts, device=ctx.device)

    def run() -> None:
        cs.run(sk.run(c, v))

    for _ in range(3):
        run()
    prof = warp_kernel_profile(run, device=ctx.device)
    return [("skeleton.stage.kernels", Value(value=prof.pop("gpu_ms"), unit="ms of GPU time, one frame's Warp kernels",
                                             size=f"{len(cloud)} points (20000 on the stick), no graph", extra=prof))]
