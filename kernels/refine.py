"""Warp kernels of the pose refinement against a one-sided cloud (``stickwarp.pipeline.refine``):
one Gauss-Newton iteration of ``refine_visible`` as three launches, the state (pose, mode
amplitudes) updated in place on the device. The torch version is ~25 small ops an iteration and
12 iterations a call, 2-3 calls a frame: on a GPU every op is a launch (H200, 2026-12-21: ~22 ms
of host time a call)."""

from __future__ import annotations

import warp as wp

from .surface import surface_column_sum, surface_nearest_index_lanes, surface_rotation_vector

# nothing here is differentiated; the solve's small fixed loops stay loops (build time)
wp.set_module_options({"enable_backward": False, "max_unroll": 1})

#: unknowns at most: the pose's 6 and up to 3 mode amplitudes
REFINE_MAX_UNKNOWNS = wp.constant(9)
#: per vertex: [paired, weight, J^T W J (upper triangle, 45), J^T W r (9)]
REFINE_ROW = wp.constant(56)

vec56d = wp.types.vector(length=56, dtype=wp.float64)
vec9d = wp.types.vector(length=9, dtype=wp.float64)
mat99d = wp.types.matrix(shape=(9, 9), dtype=wp.float64)


@wp.kernel
def refine_pairs_kernel(
    rest: wp.array(dtype=wp.vec3d),
    rest_normals: wp.array(dtype=wp.vec3d),
    modes: wp.array2d(dtype=wp.vec3d),
    n_modes: int,
    amplitudes: wp.array(dtype=wp.float64),
    rotation: wp.array(dtype=wp.mat33d),
    translation: wp.array(dtype=wp.vec3d),
    centre_of: wp.array(dtype=wp.vec3d),
    eye_of: wp.array(dtype=wp.vec3d),
    points: wp.array(dtype=wp.vec3d),
    radius: wp.float64,
    occluder: wp.float64,
    lanes: int,
    rows: wp.array2d(dtype=wp.float64),
):
    """Per template vertex, a block of ``lanes`` threads (CUDA 32, CPU 1; ``refine_visible``'s pairing): the moved and posed vertex
    ``R (v0 + sum_k a_k m_k) + t`` and normal ``R n0``; a camera-facing one pairs with its nearest
    cloud point (brute force; ties: the lower index), the point-to-plane residual along the
    template's normal, its Tukey weight (0: back-facing, further than ``radius``, an occluder more
    than ``occluder`` in front along the ray, or ``|r| >= radius``), and its terms of the normal
    equations in ``rows[i]``: ``[w > 0, w, w J_a J_b (a <= b, row-major upper triangle of the 9
    unknowns), w J_a r]``, ``J = [(v - c) x n, n, n . (R m_k)]``."""
    tid = wp.tid()
    i = tid / lanes
    lane = tid - i * lanes
    zero = wp.float64(0.0)
    if lane == 0:
        for c in range(REFINE_ROW):
            rows[i, c] = zero
    centre = centre_of[0]
    eye = eye_of[0]
    R = rotation[0]
    vm = rest[i]
    for k in range(n_modes):
        vm = vm + amplitudes[k] * modes[k, i]
    v = R * vm + translation[0]
    n = R * rest_normals[i]
    if wp.dot(eye - v, n) <= zero:  # back-facing: the cloud sees the other side (the whole block)
        return
    best_j = surface_nearest_index_lanes(points, points.shape[0], v, lane, lanes)
    if lane != 0 or best_j < 0:
        return
    dq = points[best_j] - v
    best = wp.dot(dq, dq)
    q = points[best_j]
    ray = v - eye
    ray = ray / wp.max(wp.length(ray), wp.float64(1.0e-12))
    if wp.dot(q - v, ray) < -occluder:  # a glove or arm in front of the shaft
        return
    if wp.sqrt(best) >= radius:
        return
    r = wp.dot(v - q, n)
    u = r / radius
    if wp.abs(u) >= wp.float64(1.0):
        return
    w = (wp.float64(1.0) - u * u) * (wp.float64(1.0) - u * u)
    J = vec9d()
    cr = wp.cross(v - centre, n)
    J[0] = cr[0]
    J[1] = cr[1]
    J[2] = cr[2]
    J[3] = n[0]
    J[4] = n[1]
    J[5] = n[2]
    for k in range(n_modes):
        J[6 + k] = wp.dot(n, R * modes[k, i])
    nx = 6 + n_modes
    rows[i, 0] = wp.float64(1.0)
    rows[i, 1] = w
    for a in range(nx):
        for b in range(a, nx):
            rows[i, 2 + a * 9 + b - a * (a + 1) // 2] = w * J[a] * J[b]
        rows[i, 47 + a] = w * J[a] * r


@wp.func
def refine_column_total(partial: wp.array2d(dtype=wp.float64), c: int):
    """Column ``c`` of the blocks' partial sums added in block order, from the first block's (one
    block: its sum unchanged)."""
    return surface_column_sum(partial, c, 1, partial.shape[0], partial[0, c])


@wp.kernel
def refine_sums_kernel(rows: wp.array2d(dtype=wp.float64), blocks: int, partial: wp.array2d(dtype=wp.float64)):
    """Thread ``(b, c)``: column ``c`` of ``rows`` summed over the ``b``-th of ``blocks`` contiguous
    runs of rows, in row order from zero (CPU: one block, the rows in order: one thread's bits).
    A warp's threads read neighbouring columns of a row (one transaction)."""
    tid = wp.tid()
    b = tid // REFINE_ROW
    c = tid - b * REFINE_ROW
    n = rows.shape[0]
    per = (n + blocks - 1) // blocks
    i0 = wp.min(b * per, n)
    partial[b, c] = surface_column_sum(rows, c, i0, wp.min(i0 + per, n), wp.float64(0.0))


@wp.kernel
def refine_solve_kernel(
    partial: wp.array2d(dtype=wp.float64),
    n_modes: int,
    lanes: int,
    damping: wp.float64,
    use_prior: int,
    prior_factor: wp.float64,
    mode_min: wp.float64,
    mode_max: wp.float64,
    centre_of: wp.array(dtype=wp.vec3d),
    rotation: wp.array(dtype=wp.mat33d),
    translation: wp.array(dtype=wp.vec3d),
    amplitudes: wp.array(dtype=wp.float64),
    inliers: wp.array(dtype=wp.float64),
):
    """The normal equations' totals, the column sums of :func:`refine_sums_kernel`'s blocks, then
    on lane 0 the damped step of ``refine_visible`` (the pose's damping ``damping`` times the mean
    of its diagonal, a mode's relative to its own; the amplitudes' zero-mean prior
    ``k = sum(w) prior_factor`` where ``use_prior``), solved by Gaussian elimination with partial
    pivoting, and the update of the pose (a rotation about ``centre``) and the clamped amplitudes,
    in place. ``lanes``: CUDA 64, a block whose lane ``c`` adds up column ``c`` (gathered through
    a tile); CPU 1, one thread adds up every column. One block of 256 lanes summing the rows
    itself, then a tile sum of 56-vectors, took 90 us on the H100 (24 launches a frame)."""
    lane = wp.tid()
    s = vec56d()
    if lanes > 1:
        total = wp.float64(0.0)
        if lane < REFINE_ROW:
            total = refine_column_total(partial, lane)
        gathered = wp.tile(total)
        for c in range(REFINE_ROW):
            s[c] = wp.tile_extract(gathered, c)
    else:
        for c in range(REFINE_ROW):
            s[c] = refine_column_total(partial, c)
    if lane != 0:
        return
    nx = 6 + n_modes
    A = mat99d()
    b = vec9d()
    for a in range(nx):
        for c in range(a, nx):
            A[a, c] = s[2 + a * 9 + c - a * (a + 1) // 2]
            A[c, a] = A[a, c]
        b[a] = -s[47 + a]
    trace = wp.float64(0.0)
    for a in range(6):
        trace += A[a, a]
    lam = damping * wp.max(trace, wp.float64(1.0e-12)) / wp.float64(6.0) + wp.float64(1.0e-12)
    k = s[1] * prior_factor
    for a in range(nx):
        if a < 6:
            A[a, a] = A[a, a] + lam
        else:
            A[a, a] = A[a, a] + damping * A[a, a] + wp.float64(1.0e-12)
            if use_prior != 0:
                A[a, a] = A[a, a] + k
                b[a] = b[a] - k * amplitudes[a - 6]
    # Gaussian elimination with partial pivoting
    for col in range(nx):
        piv = col
        for r in range(col + 1, nx):
            if wp.abs(A[r, col]) > wp.abs(A[piv, col]):
                piv = r
        if piv != col:
            for c in range(nx):
                tmp = A[col, c]
                A[col, c] = A[piv, c]
                A[piv, c] = tmp
            tmp = b[col]
            b[col] = b[piv]
            b[piv] = tmp
        for r in range(col + 1, nx):
            f = A[r, col] / A[col, col]
            for c in range(col, nx):
                A[r, c] = A[r, c] - f * A[col, c]
            b[r] = b[r] - f * b[col]
    x = vec9d()
    for rr in range(nx):
        r = nx - 1 - rr
        acc = b[r]
        for c in range(r + 1, nx):
            acc -= A[r, c] * x[c]
        x[r] = acc / A[r, r]
    centre = centre_of[0]
    dR = surface_rotation_vector(wp.vec3d(x[0], x[1], x[2]))
    rotation[0] = dR * rotation[0]
    translation[0] = dR * (translation[0] - centre) + centre + wp.vec3d(x[3], x[4], x[5])
    for m in range(n_modes):
        amplitudes[m] = wp.clamp(amplitudes[m] + x[6 + m], mode_min, mode_max)
    inliers[0] = s[0]


@wp.kernel
def within_radius_kernel(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3d),
    vertices: wp.array(dtype=wp.vec3d),
    radius: wp.float64,
    keep: wp.array(dtype=wp.bool),
):
    """Point ``i``: whether some vertex lies closer than ``radius`` (its exact distance, float64),
    the candidates from a hash grid over the vertices with cells of ``radius`` (every vertex of the
    sphere's bounding box is visited; far cells that share a hash bucket are only extra candidates)."""
    i = wp.tid()
    p = points[i]
    query = wp.hash_grid_query(grid, p, radius)
    j = int(0)
    found = int(0)
    while wp.hash_grid_query_next(query, j):
        d = vertices[j] - p
        if wp.sqrt(wp.dot(d, d)) < radius:
            found = 1
            break
    keep[i] = found != 0
