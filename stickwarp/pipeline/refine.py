"""Pose refinement against a one-sided cloud: cloud points onto the camera-facing template surface.

The alignment stage's ICP pairs every template vertex with its nearest cloud point. A stereo cloud
sees one side of the stick only, so the back vertices pull the template toward the camera by about
half the shaft's depth (15-30 mm measured on generated shots), and glove or body points near the
stick pull it further. The skeleton's re-centring and the curve need the template within a few
millimetres. This refinement runs the other way round and robustly:

* only cloud points within ``radius`` of the posed template take part (the stick region), each
  paired with its nearest *camera-facing* template vertex (normal toward the viewpoint);
* point-to-plane residuals ``n . (R v + t - p)`` with Tukey-biweight weights (scale shrinking over
  the passes), so glove, arm and floor points off the surface get weight zero;
* a damped Gauss-Newton step on the 6 pose parameters per iteration (the damping keeps the
  directions the cloud does not fix, e.g. a slide along a straight shaft, where they are).

Tensor ops (torch, on the run's device) or, for :func:`refine_visible` on CUDA, Warp kernels
(:mod:`stickwarp.kernels.refine`, two launches an iteration); a fixed number of iterations and no
host reads in them.
"""

from __future__ import annotations

import contextlib

import torch

__all__ = ["refine_pose", "camera_facing"]

_CPU_TREE = True  # CPU tensors: nearest neighbours by a k-d tree (False: the device path, for tests)
#: CUDA: blocks of rows whose column sums ``refine_sums_kernel`` forms (a thread per block and column)
_SUM_BLOCKS = 64
#: :func:`_within` as a Warp hash-grid launch: None = on CUDA only, True forces it (tests), False never
_WITHIN_KERNEL: bool | None = None
_WITHIN_GRIDS: dict[str, object] = {}  # the launch's hash grid per Warp device


def _skew(w: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(w[..., 0])
    return torch.stack([torch.stack([z, -w[..., 2], w[..., 1]], -1),
                        torch.stack([w[..., 2], z, -w[..., 0]], -1),
                        torch.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def _exp_so3(w: torch.Tensor) -> torch.Tensor:
    theta = w.norm().clamp_min(1e-12)
    K = _skew(w / theta)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + torch.sin(theta) * K + (1 - torch.cos(theta)) * (K @ K)


def camera_facing(vertices: torch.Tensor, normals: torch.Tensor, viewpoint: torch.Tensor) -> torch.Tensor:
    """(V,) bool: vertices (V, 3) whose outward normals (V, 3) face ``viewpoint`` (3,), world metres."""
    return ((viewpoint - vertices) * normals).sum(-1) > 0


def refine_pose(
    points: torch.Tensor,
    vertices: torch.Tensor,
    normals: torch.Tensor,
    viewpoint: torch.Tensor,
    *,
    radii_m: tuple[float, ...] = (0.03, 0.02, 0.012, 0.008),
    iterations_per_radius: int = 3,
    damping: float = 1e-3,
    chunk: int = 8192,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rigid correction of an aligned template against a one-sided cloud.

    Args:
        points: (N, 3) cloud, world metres.
        vertices: (V, 3) the aligned template's surface vertices, world metres.
        normals: (V, 3) their outward unit normals (world).
        viewpoint: (3,) the camera centre the cloud was seen from, world metres.
        radii_m: per pass, the Tukey cut-off (metres): residuals beyond it get weight 0; points
            further than twice it from every camera-facing vertex are left out.
        iterations_per_radius: Gauss-Newton steps per pass.
        damping: Levenberg damping relative to the normal matrix's trace.
        chunk: points per nearest-vertex block (memory of the distance matrix).

    Returns:
        ``(R (3, 3), t (3,), inliers ())``: the correction ``x -> R x + t`` to apply to the aligned
        template (world frame, float64), and the number of points with positive weight in the
        last step (0-d tensor, on the device).
    """
    if points.ndim != 2 or points.shape[-1] != 3 or vertices.ndim != 2 or vertices.shape[-1] != 3:
        raise ValueError(f"refine_pose: expected (N, 3) points and (V, 3) vertices, got {tuple(points.shape)}, {tuple(vertices.shape)}")
    dev = vertices.device
    p = points.to(dev, torch.float64)
    v0 = vertices.to(torch.float64)
    n0 = normals.to(dev, torch.float64)
    eye = viewpoint.to(dev, torch.float64).reshape(3)
    R = torch.eye(3, dtype=torch.float64, device=dev)
    t = torch.zeros(3, dtype=torch.float64, device=dev)
    inliers = torch.zeros((), dtype=torch.float64, device=dev)
    big = torch.tensor(1e6, dtype=torch.float64, device=dev)
    c = v0.mean(0)  # rotations about the template's centroid (conditioning)
    for radius in radii_m:
        for _ in range(iterations_per_radius):
            v = v0 @ R.T + t
            n = n0 @ R.T
            facing = camera_facing(v, n, eye)
            # nearest camera-facing vertex per point (back-facing ones pushed out of reach)
            penalty = torch.where(facing, torch.zeros_like(v[:, 0]), big)
            idx_parts, d_parts = [], []
            for k in range(0, p.shape[0], chunk):
                d2 = torch.cdist(p[k:k + chunk], v) ** 2 + penalty[None]
                d, i = d2.min(dim=1)
                idx_parts.append(i)
                d_parts.append(d)
            idx = torch.cat(idx_parts)
            dist = torch.cat(d_parts).clamp_min(0).sqrt()
            q, nq = v[idx], n[idx]
            r = ((q - p) * nq).sum(-1)  # signed point-to-plane residual
            u = r / radius
            w = torch.where((u.abs() < 1) & (dist < 2 * radius), (1 - u * u) ** 2, torch.zeros_like(u))
            # residual after a small motion (w, dt) about c: r + ((q - c) x n) . w + n . dt
            J = torch.cat([torch.cross(q - c, nq, dim=-1), nq], dim=-1)  # (N, 6)
            A = (J * w[:, None]).T @ J
            b = -(J * (w * r)[:, None]).sum(0)
            lam = damping * torch.diagonal(A).sum().clamp_min(1e-12) / 6 + 1e-12
            x = torch.linalg.solve(A + lam * torch.eye(6, dtype=A.dtype, device=dev), b)
            dR = _exp_so3(x[:3])
            R = dR @ R
            t = dR @ (t - c) + c + x[3:]
            inliers = (w > 0).sum().to(torch.float64)
    return R, t, inliers


def refine_visible(
    points: torch.Tensor,
    vertices: torch.Tensor,
    normals: torch.Tensor,
    viewpoint: torch.Tensor,
    *,
    radii_m: tuple[float, ...] = (0.02, 0.015, 0.012, 0.01),
    iterations_per_radius: int = 3,
    occluder_m: float = 0.008,
    damping: float = 1e-3,
    crop_m: float = 0.06,
    chunk: int = 4096,
    modes: torch.Tensor | None = None,
    mode_range: tuple[float, float] = (-1.0, 3.0),
    mode_prior: float | None = None,
    mode_prior_scale_m: float = 0.002,
    use_kernels: bool | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rigid correction of an aligned template against a one-sided, cluttered cloud: template to cloud.

    Each camera-facing template vertex pairs with its nearest cloud point within ``radius``; the
    point-to-plane residual ``n . (R v + t - p)`` along the *template's* normal enters with a
    Tukey weight (cut-off ``radius``). A pair whose cloud point lies more than ``occluder_m`` in
    front of the vertex along the camera ray is left out: a glove or arm between the camera and
    the shaft, not the shaft (the template->cloud ICP pairs the hidden shaft with the glove in
    front and lands 5-10 mm toward the camera, 1-1.5 deg turned; measured on generated slap shots).
    Back-facing vertices take no part (the cloud sees one side). Damped Gauss-Newton on the six
    pose parameters about the template's centroid.

    Args:
        points: (N, 3) cloud, world metres. vertices: (V, 3) aligned template vertices, world metres;
        normals: (V, 3) their outward unit normals. viewpoint: (3,) camera centre, world metres.
        radii_m: per pass, the pairing distance and Tukey cut-off, metres.
        occluder_m: a cloud point this far or further in front of its vertex (along the ray) is an
            occluder, metres.
        crop_m: only cloud points within this of some template vertex take part (once, at the start).
        modes: optional (K, V, 3) displacement fields, world metres: the template becomes
            ``vertices + sum_k a_k modes[k]`` and the amplitudes ``a`` (K,) are estimated with the
            pose (joint pose + shape Gauss-Newton; e.g. the last frame's bend as its one mode, so
            that a bend that grew or shrank since is followed instead of turning the rigid pose).
        mode_range: bounds of each amplitude (clamped after every step).
        mode_prior: standard deviation of a zero-mean Gaussian prior on each amplitude (mode units),
            weighted so that one standard deviation costs as much as every weighted pair off by
            ``mode_prior_scale_m``; ``None``: no prior.
        use_kernels: each Gauss-Newton iteration as two Warp launches (:mod:`stickwarp.kernels.refine`:
            pairing, residuals and the normal equations' terms per vertex; the totals, the damped
            solve and the update on the device), recorded once and replayed, instead of ~25 torch
            ops; ``None`` (default): on CUDA (the torch ops' launches were ~22 ms of host time a
            call on the H200), the torch ops on the CPU (a k-d tree there). The two agree to float
            rounding (tests); at most 3 modes.

    Returns:
        ``(R (3, 3), t (3,), inliers ())`` float64: the correction ``x -> R x + t`` (applied to the
        moved vertices ``vertices + sum a_k modes[k]``) and the number of vertices with positive
        weight in the last step; with ``modes``, ``(R, t, inliers, a (K,))``.
    """
    if points.ndim != 2 or points.shape[-1] != 3 or vertices.ndim != 2 or vertices.shape[-1] != 3:
        raise ValueError(f"refine_visible: expected (N, 3) points and (V, 3) vertices, got {tuple(points.shape)}, {tuple(vertices.shape)}")
    dev = vertices.device
    p = points.to(dev, torch.float64)
    v0 = vertices.to(torch.float64)
    n0 = normals.to(dev, torch.float64)
    eye = viewpoint.to(dev, torch.float64).reshape(3)
    m = None if modes is None else modes.to(dev, torch.float64).reshape(-1, v0.shape[0], 3)
    K = 0 if m is None else m.shape[0]
    a = torch.zeros(K, dtype=torch.float64, device=dev)
    if p.shape[0]:
        reach = v0 if m is None else torch.cat([v0, v0 + mode_range[1] * m.sum(0)])  # the bent-on template too
        p = p[_within(p, reach, crop_m, chunk)]
    R = torch.eye(3, dtype=torch.float64, device=dev)
    t = torch.zeros(3, dtype=torch.float64, device=dev)
    inliers = torch.zeros((), dtype=torch.float64, device=dev)
    if p.shape[0] < 10:
        return (R, t, inliers) if m is None else (R, t, inliers, a)
    c = v0.mean(0)
    if use_kernels is None:
        use_kernels = dev.type == "cuda"
    if use_kernels:
        if K > 3:
            raise ValueError(f"refine_visible: the kernels take at most 3 modes, got {K}")
        R, t, inliers, a = _refine_visible_kernels(
            p, v0, n0, eye, m, c, radii_m=radii_m, iterations_per_radius=iterations_per_radius, occluder_m=occluder_m,
            damping=damping, mode_range=mode_range,
            prior_factor=None if m is None or mode_prior is None else (mode_prior_scale_m / mode_prior) ** 2)
        return (R, t, inliers) if m is None else (R, t, inliers, a)
    nearest = _nearest_of(p)
    for radius in radii_m:
        for _ in range(iterations_per_radius):
            vm = v0 if m is None else v0 + (a[:, None, None] * m).sum(0)
            v = vm @ R.T + t
            n = n0 @ R.T
            facing = camera_facing(v, n, eye)
            # nearest cloud point of the camera-facing vertices only: a back-facing one gets weight 0
            # whatever its pair (about half the distance matrix was for them)
            dist, j = nearest(v, facing)
            q = p[j]
            ray = v - eye
            ray = ray / ray.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            front = ((q - v) * ray).sum(-1) < -occluder_m
            r = ((v - q) * n).sum(-1)
            u = r / radius
            ok = facing & ~front & (dist < radius) & (u.abs() < 1)
            w = torch.where(ok, (1 - u * u) ** 2, torch.zeros_like(u))
            J = torch.cat([torch.cross(v - c, n, dim=-1), n], dim=-1)
            if m is not None:  # d r / d a_k = n . (R m_k)
                J = torch.cat([J, ((m @ R.T) * n[None]).sum(-1).T], dim=-1)
            A = (J * w[:, None]).T @ J
            b = -(J * (w * r)[:, None]).sum(0)
            nx = 6 + K
            lam = damping * torch.diagonal(A)[:6].sum().clamp_min(1e-12) / 6 + 1e-12
            # the pose's damping from its own scale; a mode's relative to its own diagonal (a mode is
            # a displacement of centimetres at most: the pose's damping would freeze it)
            diag = torch.cat([lam.expand(6), damping * torch.diagonal(A)[6:] + 1e-12])
            if m is not None and mode_prior is not None:
                # a Gaussian prior on each amplitude (sd mode_prior): a change of one sd costs as much
                # as every weighted pair moving by mode_prior_scale_m
                k = w.sum() * (mode_prior_scale_m / mode_prior) ** 2
                diag = diag + torch.cat([torch.zeros(6, dtype=A.dtype, device=dev), k.expand(K)])
                b = b - torch.cat([torch.zeros(6, dtype=A.dtype, device=dev), k * a])
            x = torch.linalg.solve(A + torch.diag(diag), b)
            # the rotation about c is applied to the moved template: fold the old pose's move of
            # the mode step in through t (v = R vm + t; vm changes by sum dx_k m_k)
            dR = _exp_so3(x[:3])
            R = dR @ R
            t = dR @ (t - c) + c + x[3:6]
            if m is not None:
                a = (a + x[6:]).clamp(mode_range[0], mode_range[1])
            inliers = (w > 0).sum().to(torch.float64)
    return (R, t, inliers) if m is None else (R, t, inliers, a)


def _refine_visible_kernels(p: torch.Tensor, v0: torch.Tensor, n0: torch.Tensor, eye: torch.Tensor,
                            m: torch.Tensor | None, c: torch.Tensor, *, radii_m: tuple[float, ...],
                            iterations_per_radius: int, occluder_m: float, damping: float,
                            mode_range: tuple[float, float], prior_factor: float | None
                            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`refine_visible`'s iterations as Warp launches (float64), the state (pose, amplitudes,
    inliers) updated in place on the device: no host read. Returns ``(R, t, inliers, a)``."""
    import warp as wp

    from stickwarp.bendfit.surface import _warp_target
    from stickwarp.kernels import refine as KR

    dt, dev = torch.float64, v0.device
    wdev, stream = _warp_target(dev)
    V, K = v0.shape[0], 0 if m is None else m.shape[0]
    R = torch.eye(3, dtype=dt, device=dev).reshape(1, 3, 3).contiguous()
    t = torch.zeros((1, 3), dtype=dt, device=dev)
    a = torch.zeros(max(K, 1), dtype=dt, device=dev)
    inliers = torch.zeros(1, dtype=dt, device=dev)
    rows = torch.empty((V, int(KR.REFINE_ROW)), dtype=dt, device=dev)
    partial = torch.empty((_SUM_BLOCKS if dev.type == "cuda" else 1, int(KR.REFINE_ROW)), dtype=dt, device=dev)
    keep = [v0.contiguous(), n0.contiguous(), p.contiguous(),
            (m if m is not None else torch.zeros((1, V, 3), dtype=dt, device=dev)).contiguous(),
            c.reshape(1, 3).contiguous(), eye.reshape(1, 3).contiguous()]
    f64 = wp.float64
    W = {name: wp.from_torch(x, dtype=dtype) for name, x, dtype in (
        ("R", R, wp.mat33d), ("t", t, wp.vec3d), ("a", a, wp.float64), ("inliers", inliers, wp.float64),
        ("rows", rows, wp.float64), ("partial", partial, wp.float64),
        ("v0", keep[0], wp.vec3d), ("n0", keep[1], wp.vec3d), ("p", keep[2], wp.vec3d),
        ("m", keep[3], wp.vec3d), ("c", keep[4], wp.vec3d), ("eye", keep[5], wp.vec3d))}
    # a block of 32 per vertex scans the cloud for its nearest point (CUDA; CPU: one thread)
    pair_lanes = 32 if dev.type == "cuda" else 1
    pairs = wp.launch(KR.refine_pairs_kernel, dim=V * pair_lanes, block_dim=pair_lanes if pair_lanes > 1 else None,
                      device=wdev, record_cmd=True,
                      inputs=[W["v0"], W["n0"], W["m"], K, W["a"], W["R"], W["t"], W["c"], W["eye"], W["p"],
                              f64(radii_m[0]), f64(occluder_m), pair_lanes], outputs=[W["rows"]])
    # the rows' column sums over blocks of rows, then a block of lanes adds up each column's blocks
    # (CPU: one block and one lane, the rows in order)
    blocks, lanes = (_SUM_BLOCKS, 64) if dev.type == "cuda" else (1, 1)
    sums = wp.launch(KR.refine_sums_kernel, dim=blocks * int(KR.REFINE_ROW), device=wdev, record_cmd=True,
                     inputs=[W["rows"], blocks], outputs=[W["partial"]])
    solve = wp.launch(KR.refine_solve_kernel, dim=lanes, block_dim=lanes if lanes > 1 else None, device=wdev,
                      record_cmd=True,
                      inputs=[W["partial"], K, lanes, f64(damping), int(prior_factor is not None),
                              f64(0.0 if prior_factor is None else prior_factor), f64(mode_range[0]),
                              f64(mode_range[1]), W["c"]],
                      outputs=[W["R"], W["t"], W["a"], W["inliers"]])
    with wp.ScopedStream(stream, sync_enter=False):
        for radius in radii_m:
            pairs.set_param_by_name("radius", f64(radius))
            for _ in range(iterations_per_radius):
                pairs.launch()
                sums.launch()
                solve.launch()
    return R[0], t[0], inliers[0], a[:K]


def _nearest_of(points: torch.Tensor):
    """``nearest(v (V, 3), facing (V,) bool) -> (dist (V,), j (V,) long)``: each facing vertex's
    nearest of ``points`` (M, 3) float64 and its distance (metres); ``inf`` and 0 for the others.

    On CPU a k-d tree over the points, built once for the Gauss-Newton's iterations (the full
    distance matrix per iteration was half of the refinement's time); its exact distances differ
    from ``torch.cdist``'s (``|x|^2 + |y|^2 - 2 x.y``) in the last bits only, which changes a pair
    only at a near-tie. Elsewhere the distance matrix of every vertex, the back-facing ones masked
    after: no host read (a boolean index synchronises), the matrix is small for a GPU."""
    if points.device.type == "cpu" and _CPU_TREE:
        from scipy.spatial import cKDTree

        tree = cKDTree(points.numpy())

        def nearest(v: torch.Tensor, facing: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            dist = torch.full_like(v[:, 0], float("inf"))
            j = torch.zeros(v.shape[0], dtype=torch.long)
            fi = facing.nonzero()[:, 0]
            if fi.numel():
                d, k = tree.query(v[fi].numpy(), k=1)
                dist[fi], j[fi] = torch.from_numpy(d), torch.from_numpy(k).long()
            return dist, j

        return nearest

    def nearest_dense(v: torch.Tensor, facing: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        d, j = torch.cdist(v, points).min(dim=1)
        return torch.where(facing, d, torch.full_like(d, float("inf"))), torch.where(facing, j, torch.zeros_like(j))

    return nearest_dense


def _within_kernel(points: torch.Tensor, vertices: torch.Tensor, radius: float) -> torch.Tensor:
    """:func:`_within` as one Warp launch (``kernels/refine.py``: ``within_radius_kernel``) over a
    hash grid of the vertices with cells of ``radius``, built on torch's stream (one grid per
    device, rebuilt per call: its launches are ordered on that stream)."""
    import warp as wp

    from stickwarp.bendfit.surface import _warp_target
    from stickwarp.kernels import refine as KR

    dev = points.device
    wdev, stream = _warp_target(dev)
    p = points.to(torch.float64).contiguous()
    v = vertices.to(dev, torch.float64).contiguous()
    grid = _WITHIN_GRIDS.get(str(wdev))
    if grid is None:
        grid = _WITHIN_GRIDS[str(wdev)] = wp.HashGrid(128, 128, 128, device=wdev, dtype=wp.float64)
    keep = torch.empty(p.shape[0], dtype=torch.bool, device=dev)
    v_w = wp.from_torch(v, dtype=wp.vec3d)
    with wp.ScopedStream(stream, sync_enter=False) if stream is not None else contextlib.nullcontext():
        grid.build(v_w, float(radius))
        wp.launch(KR.within_radius_kernel, dim=p.shape[0], device=wdev,
                  inputs=[grid.id, wp.from_torch(p, dtype=wp.vec3d), v_w, wp.float64(radius)],
                  outputs=[wp.from_torch(keep, dtype=wp.bool)])
    return keep


def _within(points: torch.Tensor, vertices: torch.Tensor, radius: float, chunk: int) -> torch.Tensor:
    """(N,) bool: points (N, 3) whose nearest of vertices (V, 3) is closer than ``radius`` (metres).

    On CUDA one Warp launch over a hash grid of the vertices (:func:`_within_kernel`: exact
    distances, no host read). On CPU by a k-d tree over the vertices (exact distances;
    ``torch.cdist``'s differ in the last bits, which moves a point at ``radius`` only: the
    cropping's edge, never paired within the refinement's smaller radii). Elsewhere (``_WITHIN_KERNEL
    = False`` on CUDA, or no k-d tree) by ``torch.cdist`` over the points that can be that close
    only: a point further than one cell (of 1.25 ``radius``) in some axis from every vertex's cell
    is more than ``radius`` from every vertex (the full distance matrix of the cropping was 2/3 of
    the refinement's time); it reads the grid's size and the candidates back to the host (two
    synchronisations a call, 3-4 calls a frame)."""
    keep = torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
    if points.shape[0] == 0 or vertices.shape[0] == 0 or not radius > 0.0:  # nothing is closer than 0
        return keep
    if points.device.type == "cuda" if _WITHIN_KERNEL is None else _WITHIN_KERNEL:
        return _within_kernel(points, vertices, radius)
    if points.device.type == "cpu" and _CPU_TREE:
        from scipy.spatial import cKDTree

        d, _ = cKDTree(vertices.numpy()).query(points.numpy(), k=1, distance_upper_bound=radius)
        return torch.from_numpy(d < radius)
    cell = 1.25 * radius
    vc = torch.floor(vertices / cell).long()
    pc = torch.floor(points / cell).long()
    lo = torch.minimum(vc.min(0).values, pc.min(0).values) - 1
    vc, pc = vc - lo, pc - lo
    size = torch.maximum(vc.max(0).values, pc.max(0).values) + 2
    sx, sy, sz = size.tolist()  # one host read
    if sx * sy * sz <= 1 << 18:  # a dense occupancy grid (cells of centimetres: a few metres), dilated by one cell
        grid = torch.zeros((sx, sy, sz), dtype=torch.float32, device=points.device)
        grid[vc[:, 0], vc[:, 1], vc[:, 2]] = 1.0
        grid = torch.nn.functional.max_pool3d(grid[None, None], 3, stride=1, padding=1)[0, 0]
        cand = grid[pc[:, 0], pc[:, 1], pc[:, 2]] > 0
    else:  # a cloud spread far: the occupied cells' keys
        occupied = torch.unique(((vc[:, 0] * sy + vc[:, 1]) * sz + vc[:, 2]))
        cand = torch.zeros_like(keep)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    key = ((pc[:, 0] + dx) * sy + (pc[:, 1] + dy)) * sz + (pc[:, 2] + dz)
                    cand |= torch.isin(key, occupied)
    idx = cand.nonzero()[:, 0]
    if idx.numel():
        q = points[idx]
        near = torch.cat([torch.cdist(q[k:k + chunk], vertices).min(dim=1).values for k in range(0, q.shape[0], chunk)])
        keep[idx] = near < radius
    return keep
