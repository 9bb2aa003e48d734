"""Warp kernels of the surface bend fit (``stickwarp.bendfit.surface``): each cloud point's camera
ray against the bent template's ``wp.Mesh`` (the first hit is the camera-facing surface, the
template's own occlusion included)."""

from __future__ import annotations

import warp as wp

# no adjoints (nothing here is differentiated: the fit's Jacobian is by forward differences) and no
# unrolled loops: the Gauss-Newton step's nested 14-loops unrolled made the CUDA build take ~3 min
# (H200, 2026-12-21)
wp.set_module_options({"enable_backward": False, "max_unroll": 1})

#: the centreline table's samples a block loads into shared memory at once (CUDA; a longer table
#: is summed from global memory)
SURFACE_TILE = wp.constant(256)


@wp.kernel
def surface_ray_hit_kernel(
    mesh: wp.uint64,
    eye: wp.vec3,
    points: wp.array(dtype=wp.vec3),
    max_t: float,
    faces: wp.array(dtype=wp.int32),
    hit_vertices: wp.array(dtype=wp.vec3i),
    hit_bary: wp.array(dtype=wp.vec3),
    hit_t: wp.array(dtype=float),
):
    """Per point: the hit face's vertex ids and barycentric weights (``-1`` ids: no hit) and the
    hit's distance from the eye along the unit ray toward the point (metres)."""
    tid = wp.tid()
    d = points[tid] - eye
    d = wp.normalize(d)
    q = wp.mesh_query_ray(mesh, eye, d, max_t)
    if q.result:
        f = q.face
        hit_vertices[tid] = wp.vec3i(faces[3 * f + 0], faces[3 * f + 1], faces[3 * f + 2])
        hit_bary[tid] = wp.vec3(q.u, q.v, 1.0 - q.u - q.v)
        hit_t[tid] = q.t
    else:
        hit_vertices[tid] = wp.vec3i(-1, -1, -1)
        hit_bary[tid] = wp.vec3(0.0, 0.0, 0.0)
        hit_t[tid] = -1.0


@wp.kernel
def surface_closest_point_kernel(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    max_dist: float,
    faces: wp.array(dtype=wp.int32),
    hit_vertices: wp.array(dtype=wp.vec3i),
    hit_bary: wp.array(dtype=wp.vec3),
):
    """Per point: the face's vertex ids and barycentric weights of the closest surface point within
    ``max_dist`` (metres; ``-1`` ids: none)."""
    tid = wp.tid()
    c = wp.mesh_query_point_no_sign(mesh, points[tid], max_dist)
    if c.result:
        f = c.face
        hit_vertices[tid] = wp.vec3i(faces[3 * f + 0], faces[3 * f + 1], faces[3 * f + 2])
        hit_bary[tid] = wp.vec3(c.u, c.v, 1.0 - c.u - c.v)
    else:
        hit_vertices[tid] = wp.vec3i(-1, -1, -1)
        hit_bary[tid] = wp.vec3(0.0, 0.0, 0.0)


# --- the bend model of ``stickwarp.bendfit.surface.deform_template``, fused (float64) -------------
# The torch version is ~90 small ops per call, and the surface fit calls it ~100 times a frame: on
# a GPU every op is a launch (H200, 2026-12-21: 1.7 ms of host time per call, the curve stage
# 400-500 ms a frame). Here: one launch for the centreline tables, one for the vertices.


@wp.func
def surface_curvature_integral(s: wp.float64, st: wp.float64, sb: wp.float64, a: wp.float64, b: wp.float64,
                               c: wp.float64, reference: wp.float64) -> wp.float64:
    """``w(s)`` of :func:`stickwarp.bendfit.model.curvature_integral` (one component)."""
    d = wp.max(s, st)
    hinge = wp.max(s - sb, wp.float64(0.0))
    half = wp.float64(0.5)
    return a * (d - st) + half * b * ((d - reference) * (d - reference) - (st - reference) * (st - reference)) \
        + half * c * hinge * hinge


@wp.func
def surface_rotation(w1: wp.float64, w2: wp.float64) -> wp.mat33d:
    """``Rot((w1, w2, 0))`` by Rodrigues, written as :func:`stickwarp.bendfit.model.rotation_vector_matrix`
    (``I + sinc(t) K + 0.5 sinc(t / 2)^2 K^2``, smooth at 0)."""
    return surface_rotation_vector(wp.vec3d(w1, w2, wp.float64(0.0)))


@wp.func
def surface_sinc(x: wp.float64) -> wp.float64:
    """``sin(x) / x``, 1 at 0 (two series terms below 1e-4: their error is under 1e-17)."""
    if wp.abs(x) < wp.float64(1.0e-4):
        return wp.float64(1.0) - x * x / wp.float64(6.0)
    return wp.sin(x) / x


@wp.func
def surface_rotation_vector(v: wp.vec3d) -> wp.mat33d:
    """Rotation matrix of a rotation vector ``v`` (radians), as ``rotation_vector_matrix``."""
    theta = wp.length(v)
    z = wp.float64(0.0)
    K = wp.mat33d(z, -v[2], v[1], v[2], z, -v[0], -v[1], v[0], z)
    a = surface_sinc(theta)
    h = surface_sinc(wp.float64(0.5) * theta)
    b = wp.float64(0.5) * h * h
    return wp.identity(n=3, dtype=wp.float64) + a * K + b * (K * K)


@wp.func
def surface_section(bends: wp.array2d(dtype=wp.float64), k: int, s: wp.float64, reference: wp.float64) -> wp.mat33d:
    """The section rotation at arc length ``s`` of bend ``k`` (its 8 parameters: ``a, b, c`` per
    component, then the knots ``s_t, s_b``)."""
    st = bends[k, 6]
    sb = bends[k, 7]
    w1 = surface_curvature_integral(s, st, sb, bends[k, 0], bends[k, 1], bends[k, 2], reference)
    w2 = surface_curvature_integral(s, st, sb, bends[k, 3], bends[k, 4], bends[k, 5], reference)
    return surface_rotation(w1, w2)


@wp.kernel
def surface_centreline_tangents_kernel(
    bends: wp.array2d(dtype=wp.float64),
    length: wp.float64,
    reference: wp.float64,
    tangents: wp.array2d(dtype=wp.vec3d),
):
    """Per bend ``k`` and sample ``j`` of ``T`` uniform ones from 0 to ``length`` (as ``torch.linspace``
    places them): the centreline's tangent ``Q(s_j) e_z``, for :func:`surface_centreline_table_kernel`
    (the sections in parallel; before, one thread a bend evaluated all ``T``: 80 us a launch on an H100)."""
    k, j = wp.tid()
    n = tangents.shape[1]
    step = length / wp.float64(n - 1)
    s = step * wp.float64(j)
    if j >= n / 2:
        s = length - step * wp.float64(n - 1 - j)
    tangents[k, j] = surface_section(bends, k, s, reference) * wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(1.0))


@wp.func
def surface_trapezoid_store(table: wp.array2d(dtype=wp.vec3d), k: int, j: int, last: int, c: wp.vec3d,
                            increment: wp.vec3d) -> wp.vec3d:
    """``c + increment`` stored at sample ``j`` and returned; past the ``last`` sample ``c`` unchanged."""
    if j > last:
        return c
    c = c + increment
    table[k, j] = c
    return c


@wp.kernel
def surface_centreline_table_kernel(
    tangents: wp.array2d(dtype=wp.vec3d),
    length: wp.float64,
    lanes: int,
    table: wp.array2d(dtype=wp.vec3d),
):
    """Per bend: the centreline ``c(s) = integral_0^s Q(u) e_z du`` on the ``T`` samples of
    :func:`surface_centreline_tangents_kernel` by the trapezoid rule, summed in order. ``lanes``
    threads a bend (thread ``k lanes + lane``): 1 (CPU, or more than ``SURFACE_TILE`` samples) its
    thread sums from global memory; on CUDA 32, a block loads the bend's tangents into shared memory
    at once and its first lane sums them there (the same operations in the same order)."""
    tid = wp.tid()
    k = tid // lanes
    n = table.shape[1]
    h = wp.float64(0.5) * (length / wp.float64(n - 1))
    c = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    last = n - 1
    if lanes > 1:
        tt = wp.tile_load(tangents[k], shape=SURFACE_TILE, storage="shared")
        if tid - k * lanes != 0:
            return
        table[k, 0] = c
        prev_t = tt[0]
        for j in range(1, n):
            t = tt[j]
            c = surface_trapezoid_store(table, k, j, last, c, h * (t + prev_t))
            prev_t = t
        return
    table[k, 0] = c
    prev = tangents[k, 0]
    # eight loads before their eight stores: a load after a store to the table (which may alias the
    # tangents, for all the compiler knows) waits for it, one memory latency a sample (28 us a launch
    # of 129 samples on an H100); the sums are the same, in the same order
    for j in range(1, n, 8):
        t0 = tangents[k, j]
        t1 = tangents[k, wp.min(j + 1, last)]
        t2 = tangents[k, wp.min(j + 2, last)]
        t3 = tangents[k, wp.min(j + 3, last)]
        t4 = tangents[k, wp.min(j + 4, last)]
        t5 = tangents[k, wp.min(j + 5, last)]
        t6 = tangents[k, wp.min(j + 6, last)]
        t7 = tangents[k, wp.min(j + 7, last)]
        c = surface_trapezoid_store(table, k, j, last, c, h * (t0 + prev))
        c = surface_trapezoid_store(table, k, j + 1, last, c, h * (t1 + t0))
        c = surface_trapezoid_store(table, k, j + 2, last, c, h * (t2 + t1))
        c = surface_trapezoid_store(table, k, j + 3, last, c, h * (t3 + t2))
        c = surface_trapezoid_store(table, k, j + 4, last, c, h * (t4 + t3))
        c = surface_trapezoid_store(table, k, j + 5, last, c, h * (t5 + t4))
        c = surface_trapezoid_store(table, k, j + 6, last, c, h * (t6 + t5))
        c = surface_trapezoid_store(table, k, j + 7, last, c, h * (t7 + t6))
        prev = t7


@wp.func
def surface_bent_vertex(
    rest: wp.array(dtype=wp.vec3d),
    arc: wp.array(dtype=wp.float64),
    bends: wp.array2d(dtype=wp.float64),
    table: wp.array2d(dtype=wp.vec3d),
    reference: wp.float64,
    step: wp.float64,
    k: int,
    i: int,
) -> wp.vec3d:
    """Vertex ``i`` bent by bend ``k``, template frame: ``c(s) + Q(s) (x, y, z - s)`` with ``c`` from
    the bend's centreline table (linear between samples ``step`` apart)."""
    p = rest[i]
    s = arc[i]
    n = table.shape[1]
    f = s / step
    j = wp.clamp(int(wp.floor(f)), 0, n - 2)
    f = f - wp.float64(j)
    c0 = table[k, j]
    c = c0 + f * (table[k, j + 1] - c0)
    Q = surface_section(bends, k, s, reference)
    return c + Q * wp.vec3d(p[0], p[1], p[2] - s)


@wp.kernel
def surface_deform_kernel(
    rest: wp.array(dtype=wp.vec3d),
    arc: wp.array(dtype=wp.float64),
    bends: wp.array2d(dtype=wp.float64),
    table: wp.array2d(dtype=wp.vec3d),
    reference: wp.float64,
    step: wp.float64,
    posed: int,
    rotation: wp.array(dtype=wp.mat33d),
    translation: wp.array(dtype=wp.vec3d),
    centre: wp.array(dtype=wp.vec3d),
    deltas: wp.array2d(dtype=wp.float64),
    write_sections: int,
    vertices: wp.array2d(dtype=wp.vec3d),
    sections: wp.array2d(dtype=wp.mat33d),
):
    """Per (bend, vertex): the bent vertex ``c(s) + Q(s) (x, y, z - s)``, template frame; with
    ``posed``, then ``x -> rotation x + translation`` and the increment of ``deltas[k]`` (a rotation
    vector about ``centre``, then a translation: ``stickwarp.bendfit.surface._posed_batch``); the
    pose's values are one-element arrays, read on the device."""
    k, i = wp.tid()
    x = surface_bent_vertex(rest, arc, bends, table, reference, step, k, i)
    if posed != 0:
        x = rotation[0] * x + translation[0] - centre[0]
        dR = surface_rotation_vector(wp.vec3d(deltas[k, 0], deltas[k, 1], deltas[k, 2]))
        x = dR * x + centre[0] + wp.vec3d(deltas[k, 3], deltas[k, 4], deltas[k, 5])
    vertices[k, i] = x
    if write_sections != 0:
        sections[k, i] = surface_section(bends, k, arc[i], reference)


@wp.kernel
def surface_kabsch_kernel(
    covariance: wp.array(dtype=wp.mat33d),
    moved_centre: wp.array(dtype=wp.vec3d),
    target_centre: wp.array(dtype=wp.vec3d),
    rotation: wp.array(dtype=wp.mat33d),
    translation: wp.array(dtype=wp.vec3d),
):
    """Per pair of point sets: the rigid pose that best overlays one on the other (Kabsch), from their
    cross-covariance ``H = sum (a - ca)(b - cb)^T`` and centroids: ``R = V U^T``, ``t = cb - R ca``.
    ``wp.svd3``'s ``U`` and ``V`` are rotations, the sign on the smallest singular value, so ``R``
    is the determinant-corrected ``V diag(1, 1, det) U^T`` of an SVD with orthogonal factors. One
    thread a pair; torch's 3 x 3 SVD on CUDA waited for the host (the curve stage's top sync site,
    four a frame)."""
    i = wp.tid()
    U = wp.mat33d()
    sigma = wp.vec3d()
    V = wp.mat33d()
    wp.svd3(covariance[i], U, sigma, V)
    R = V * wp.transpose(U)
    rotation[i] = R
    translation[i] = target_centre[i] - R * moved_centre[i]


@wp.func
def surface_profile_kappa(three_point: int, turn: wp.float64, st: wp.float64, sb: wp.float64, sl: wp.float64,
                          s0: wp.float64, length: wp.float64, reference: wp.float64) -> wp.vec3d:
    """``(a, b, c)`` of one bending component along one loading's profile whose turn from ``s0`` to
    the heel is ``turn`` (``stickwarp.bendfit.surface._profile_bend``, the same expressions)."""
    two = wp.float64(2.0)
    if three_point == 0:  # cantilever: largest at the top knot, zero at the load sl
        unit = ((sl - s0) * (sl - s0) - (sl - length) * (sl - length)) / (two * (sl - st))
        k0 = turn / unit
        slope = -k0 / (sl - st)
        return wp.vec3d(k0 + slope * (reference - st), slope, wp.float64(0.0))
    unit = wp.float64(0.0)
    if s0 < sb:
        unit = ((sb - st) * (sb - st) - (s0 - st) * (s0 - st)) / (two * (sb - st)) \
            + ((sl - sb) * (sl - sb) - (sl - length) * (sl - length)) / (two * (sl - sb))
    else:
        unit = ((sl - s0) * (sl - s0) - (sl - length) * (sl - length)) / (two * (sl - sb))
    kp = turn / unit
    slope = kp / (sb - st)
    return wp.vec3d(slope * (reference - st), slope, -slope - kp / (sl - sb))


@wp.kernel
def surface_profile_bends_kernel(
    start: wp.array(dtype=wp.float64),
    kinds: wp.array(dtype=wp.int32),
    turn_from: wp.float64,
    has_turn_from: int,
    length: wp.float64,
    load_arc: wp.float64,
    reference: wp.float64,
    bends: wp.array2d(dtype=wp.float64),
):
    """Per profile (``kinds``: 0 cantilever, 1 three-point, 2 their average): the bend parameters of
    ``stickwarp.bendfit.surface.profile_starts`` from the start's (8,), read on the device: the
    start's turn from ``turn_from`` (its top knot where that lies lower; the butt without one) to
    the heel, per component, along the profile's curvature, the knots kept."""
    p = wp.tid()
    st = start[6]
    sb = start[7]
    s_from = wp.float64(0.0)
    s0 = st
    if has_turn_from != 0:
        s_from = turn_from
        s0 = wp.max(turn_from, st)
    sl = wp.max(load_arc, sb + wp.float64(1.0e-3))
    kind = kinds[p]
    for comp in range(2):
        a = start[3 * comp]
        b = start[3 * comp + 1]
        c = start[3 * comp + 2]
        turn = surface_curvature_integral(length, st, sb, a, b, c, reference) \
            - surface_curvature_integral(s_from, st, sb, a, b, c, reference)
        k = wp.vec3d()
        if kind == 2:
            k = wp.float64(0.5) * (surface_profile_kappa(0, turn, st, sb, sl, s0, length, reference)
                                   + surface_profile_kappa(1, turn, st, sb, sl, s0, length, reference))
        else:
            k = surface_profile_kappa(kind, turn, st, sb, sl, s0, length, reference)
        bends[p, 3 * comp] = k[0]
        bends[p, 3 * comp + 1] = k[1]
        bends[p, 3 * comp + 2] = k[2]
    bends[p, 6] = st
    bends[p, 7] = sb


@wp.kernel
def surface_glove_distance_kernel(
    points: wp.array(dtype=wp.vec3d),
    lines: wp.array2d(dtype=wp.vec3d),
    arcs: wp.array(dtype=wp.float64),
    butt: int,
    reach: wp.float64,
    zone_lo: wp.float64,
    zone_hi: wp.float64,
    band_lo: wp.float64,
    band_hi: wp.float64,
    distances: wp.array2d(dtype=wp.float64),
):
    """Per cloud point: its distance from each of the K polylines ``lines`` (K, S) whose vertices lie at
    arc lengths ``arcs`` (S,), kept where its nearest point on the line lies in the zone and the
    distance in the band, -1 elsewhere (``stickwarp.bendfit.surface.glove_spread``: the same segment
    rule, the first of equal distances). A point farther than ``reach`` from every line's vertex
    ``butt`` is -1 for all (the torch path's cheap pass)."""
    i = wp.tid()
    p = points[i]
    K = lines.shape[0]
    S = lines.shape[1]
    near = int(0)
    for k in range(K):
        if wp.length(p - lines[k, butt]) < reach:
            near = 1
    for k in range(K):
        out = wp.float64(-1.0)
        if near != 0:
            best = wp.float64(1.0e300)
            best_s = wp.float64(0.0)
            for j in range(S - 1):
                a = lines[k, j]
                ab = lines[k, j + 1] - a
                seg = wp.length(ab)
                rel = p - a
                u = wp.clamp(wp.dot(rel, ab) / wp.max(seg * seg, wp.float64(1.0e-18)), wp.float64(0.0), wp.float64(1.0))
                d = wp.length(rel - u * ab)
                if d < best:
                    best = d
                    best_s = arcs[j] + u * seg
            if best_s > zone_lo and best_s < zone_hi and best > band_lo and best < band_hi:
                out = best
        distances[k, i] = out


# --- one damped Gauss-Newton step of ``fit_surface_bend`` after its normal equations -------------
# Priors, damping, the 14 x 14 solve, the pose's fold and the knots' clamp were ~70 small torch ops
# per iteration; here one single-thread launch that updates the fit's state in place.


@wp.func
def surface_log_rotation(R: wp.mat33d) -> wp.vec3d:
    """Rotation vector of a rotation matrix (angles below pi), as ``surface._log_so3``."""
    w = wp.vec3d(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]) * wp.float64(0.5)
    s = wp.length(w)
    c = wp.clamp((R[0, 0] + R[1, 1] + R[2, 2] - wp.float64(1.0)) * wp.float64(0.5), wp.float64(-1.0), wp.float64(1.0))
    angle = wp.atan2(s, c)
    if s > wp.float64(1.0e-12):
        return w * (angle / s)
    return w


surface_vec14d = wp.types.vector(length=14, dtype=wp.float64)
surface_mat14d = wp.types.matrix(shape=(14, 14), dtype=wp.float64)


@wp.kernel
def surface_gn_step_kernel(
    normal: wp.array2d(dtype=wp.float64),
    gradient: wp.array(dtype=wp.float64),
    weight_sum: wp.array(dtype=wp.float64),
    inv_var: wp.array(dtype=wp.float64),
    mean: wp.array(dtype=wp.float64),
    prior_scale_sq: wp.float64,
    use_load: int,
    load_arc: wp.float64,
    load_inv_var: wp.float64,
    reference: wp.float64,
    use_pose: int,
    pose_inv_var: wp.array(dtype=wp.float64),
    rotation_start: wp.array(dtype=wp.mat33d),
    translation_start: wp.array(dtype=wp.vec3d),
    rest_centroid: wp.array(dtype=wp.vec3d),
    damping: wp.float64,
    relative_damping: int,
    length: wp.float64,
    min_gap: wp.float64,
    lanes: int,
    centre: wp.array(dtype=wp.vec3d),
    rotation: wp.array(dtype=wp.mat33d),
    translation: wp.array(dtype=wp.vec3d),
    bend: wp.array(dtype=wp.float64),
):
    """The step ``delta = -(A + diag(prior + lm))^-1 g`` of ``stickwarp.bendfit.surface.fit_surface_bend``
    (unknowns: rotation vector 3, translation 3, bend 8), then ``R, t`` folded and the knots clamped,
    in place. ``A, g``: the weighted normal equations of the data; the priors (bend toward ``mean``,
    the blade load point's curvature toward zero, the pose toward its start) scaled by
    ``k = sum(w) * prior_scale^2``; Levenberg-Marquardt damping relative to ``A``'s diagonal
    (``relative_damping``: ``damping`` times each diagonal entry, as ``fit_to_vertices``). The
    matrix is symmetric positive definite (damping > 0): a Cholesky solve; a failed one (NaN input)
    leaves the state unchanged. ``lanes``: 1 (CPU) one thread; CUDA one block of 16, the factor's
    rows in parallel (the same bits), lane 0 writes the state."""
    lane = wp.tid()
    n = 14
    # the system in registers / local memory: in global scratch arrays every load after a store to
    # them waited for it (54 us a launch on an H100); the same operations in the same order
    W = surface_mat14d()
    x = surface_vec14d()
    zero = wp.float64(0.0)
    k = weight_sum[0] * prior_scale_sq
    for i in range(n):
        x[i] = gradient[i]
        for j in range(n):
            W[i, j] = normal[i, j]
    for i in range(8):
        x[6 + i] = x[6 + i] + k * inv_var[i] * (bend[i] - mean[i])
    if use_load != 0:
        hinge = wp.max(load_arc - bend[7], zero)
        jk1 = load_arc - reference
        kl = k * load_inv_var
        for comp in range(2):  # per component, in order (as the torch step)
            o = 6 + 3 * comp
            ka = bend[3 * comp + 0]
            kb = bend[3 * comp + 1]
            kc = bend[3 * comp + 2]
            e_l = ka + kb * jk1 + kc * hinge
            j13 = zero
            if hinge > zero:
                j13 = -kc
            # the prior's Jacobian row: 1, jk1, hinge at o..o+2 (a, b, c) and j13 at 13 (the knot s_b)
            cols = wp.vec4i(o, o + 1, o + 2, 13)
            vals = wp.vec4d(wp.float64(1.0), jk1, hinge, j13)
            for a in range(4):
                for b in range(4):
                    W[cols[a], cols[b]] = W[cols[a], cols[b]] + kl * vals[a] * vals[b]
                x[cols[a]] = x[cols[a]] + kl * e_l * vals[a]
    R = rotation[0]
    t = translation[0]
    if use_pose != 0:
        R0 = rotation_start[0]
        e_r = surface_log_rotation(R * wp.transpose(R0))
        e_t = (R - R0) * rest_centroid[0] + t - translation_start[0]
        for i in range(3):
            x[i] = x[i] + k * pose_inv_var[i] * e_r[i]
            x[3 + i] = x[3 + i] + k * pose_inv_var[3 + i] * e_t[i]
    # damping from the diagonal after the load prior, as the torch step
    trace6 = zero
    for i in range(6):
        trace6 = trace6 + W[i, i]
    lam = damping * wp.max(trace6, wp.float64(1.0e-12)) / wp.float64(6.0) + wp.float64(1.0e-12)
    for i in range(n):
        d = W[i, i]
        p = zero
        if relative_damping != 0:  # fit_to_vertices: damping times each diagonal entry
            if i >= 6:
                p = k * inv_var[i - 6]
            p = p + damping * wp.max(d, wp.float64(1.0e-12))
        elif i < 6:
            p = lam
            if use_pose != 0:
                p = p + k * pose_inv_var[i]
        else:
            p = k * inv_var[i - 6] + damping * d + wp.float64(1.0e-12)
        W[i, i] = d + p
    # Cholesky, lower triangle in place
    ok = int(1)
    if lanes > 1:
        # CUDA: lane i computes row i's entries column by column (the same operations in the same
        # order as one thread); column j's diagonal is lane j's, then row j is broadcast through a
        # tile and every lane keeps it (all end with the whole factor). One thread's factor, ~500
        # dependent local-memory updates, took 34 us on the H100.
        for j in range(n):
            if lane == j:
                s = W[j, j]
                for m in range(j):
                    s = s - W[j, m] * W[j, m]
                if s > zero:
                    s = wp.sqrt(s)
                W[j, j] = s  # not positive (or NaN): the test below fails on every lane
            mine = surface_vec14d()  # lanes past the 14 rows: zeros
            if lane < n:
                mine = W[lane]
            rj = wp.tile_extract(wp.tile(mine, preserve_type=True), j)
            for m in range(j + 1):
                W[j, m] = rj[m]
            if not (rj[j] > zero):
                ok = 0
            elif lane > j and lane < n:
                v = W[lane, j]
                for m in range(j):
                    v = v - W[lane, m] * W[j, m]
                W[lane, j] = v / rj[j]
        if ok == 0 or lane != 0:
            return
    else:
        for j in range(n):
            s = W[j, j]
            for m in range(j):
                s = s - W[j, m] * W[j, m]
            if not (s > zero):
                ok = 0
            else:
                s = wp.sqrt(s)
                W[j, j] = s
                for i in range(j + 1, n):
                    v = W[i, j]
                    for m in range(j):
                        v = v - W[i, m] * W[j, m]
                    W[i, j] = v / s
        if ok == 0:
            return
    for i in range(n):  # L y = g
        v = x[i]
        for m in range(i):
            v = v - W[i, m] * x[m]
        x[i] = v / W[i, i]
    for ii in range(n):  # L^T x = y
        i = n - 1 - ii
        v = x[i]
        for m in range(i + 1, n):
            v = v - W[m, i] * x[m]
        x[i] = v / W[i, i]
    # delta = -x: fold the pose, then the bend and its knots
    dR = surface_rotation_vector(wp.vec3d(-x[0], -x[1], -x[2]))
    c = centre[0]
    rotation[0] = dR * R
    translation[0] = dR * (t - c) + c + wp.vec3d(-x[3], -x[4], -x[5])
    for i in range(8):
        bend[i] = bend[i] - x[6 + i]
    st = wp.clamp(bend[6], zero, length - wp.float64(2.0) * min_gap)
    sb = wp.min(wp.max(bend[7], st + min_gap), length)
    bend[6] = st
    bend[7] = sb


@wp.kernel
def surface_ray_pairs_kernel(
    mesh: wp.uint64,
    eye: wp.array(dtype=wp.vec3d),
    points: wp.array(dtype=wp.vec3),
    points64: wp.array(dtype=wp.vec3d),
    max_t: float,
    faces: wp.array(dtype=wp.int32),
    vertices: wp.array(dtype=wp.vec3d),
    usable: wp.array(dtype=wp.int32),
    radius: wp.float64,
    occluder: wp.float64,
    misses: int,
    count: wp.array(dtype=wp.int32),
    hit_vertices: wp.array(dtype=wp.vec3i),
    hit_bary: wp.array(dtype=wp.vec3d),
    normals: wp.array(dtype=wp.vec3d),
    residuals: wp.array(dtype=wp.float64),
    weights: wp.array(dtype=wp.float64),
    used: wp.array(dtype=wp.int32),
):
    """Per cloud point, the ray pairing of ``fit_surface_bend`` (``raycast``) in one pass: the hit
    face's vertices (clamped to 0 on a miss) and barycentric weights, its unit normal toward the
    camera, the point-to-plane residual (metres) and its Tukey weight: positive for a pair within
    the cut-off (hit, not in front of the hit by more than ``occluder``, a face with a usable vertex
    (``usable`` bit 1), residual under ``radius``), 0 outside; the vertices of a pair inside are
    marked in ``used`` (zeroed by the caller).

    ``misses`` non-zero: a point whose ray misses pairs with the closest surface point within
    ``radius`` when that face has a vertex with ``usable`` bit 2 (the blade), along the unit
    direction from the point to it (its residual the distance, metres).

    ``count[0]``: the live points; a thread past it (a padded buffer's tail) writes a pair of weight
    0 and no mark."""
    tid = wp.tid()
    zero = wp.float64(0.0)
    if tid >= count[0]:
        hit_vertices[tid] = wp.vec3i(0, 0, 0)
        hit_bary[tid] = wp.vec3d(zero, zero, zero)
        normals[tid] = wp.vec3d(zero, zero, zero)
        residuals[tid] = zero
        weights[tid] = zero
        return
    e = eye[0]
    ef = wp.vec3(float(e[0]), float(e[1]), float(e[2]))
    d = wp.normalize(points[tid] - ef)
    q = wp.mesh_query_ray(mesh, ef, d, max_t)
    hv = wp.vec3i(0, 0, 0)
    hb = wp.vec3d(zero, zero, zero)
    ht = wp.float64(-1.0)
    hit = int(0)
    if q.result:
        f = q.face
        hv = wp.vec3i(faces[3 * f + 0], faces[3 * f + 1], faces[3 * f + 2])
        hb = wp.vec3d(wp.float64(q.u), wp.float64(q.v), wp.float64(1.0 - q.u - q.v))
        ht = wp.float64(q.t)
        hit = 1
    p = points64[tid]
    v0 = vertices[hv[0]]
    v1 = vertices[hv[1]]
    v2 = vertices[hv[2]]
    x_hit = hb[0] * v0 + hb[1] * v1 + hb[2] * v2
    nf = wp.cross(v1 - v0, v2 - v0)
    nf = nf / wp.max(wp.length(nf), wp.float64(1.0e-18))
    rp = p - e
    dist = wp.length(rp)
    if wp.dot(nf, rp / dist) > zero:  # toward the camera
        nf = -nf
    front = dist < ht - occluder
    r = wp.dot(x_hit - p, nf)
    u = r / radius
    use = (usable[hv[0]] & 1) != 0 or (usable[hv[1]] & 1) != 0 or (usable[hv[2]] & 1) != 0
    ok = hit != 0 and not front and wp.abs(u) < wp.float64(1.0) and use
    if hit == 0 and misses != 0:
        # a point beyond the template's outline: the edge it lies past is the only axial hold on
        # the blade (a plate parallel to the shaft, whose faces' residuals do not see a slide)
        c = wp.mesh_query_point_no_sign(mesh, points[tid], float(radius))
        if c.result:
            f = c.face
            hv = wp.vec3i(faces[3 * f + 0], faces[3 * f + 1], faces[3 * f + 2])
            hb = wp.vec3d(wp.float64(c.u), wp.float64(c.v), wp.float64(1.0 - c.u - c.v))
            x_c = hb[0] * vertices[hv[0]] + hb[1] * vertices[hv[1]] + hb[2] * vertices[hv[2]]
            r = wp.length(x_c - p)
            nf = (x_c - p) / wp.max(r, wp.float64(1.0e-18))
            u = r / radius
            use = (usable[hv[0]] & 2) != 0 or (usable[hv[1]] & 2) != 0 or (usable[hv[2]] & 2) != 0
            ok = use and u < wp.float64(1.0) and r > wp.float64(1.0e-12)
    hit_vertices[tid] = hv
    hit_bary[tid] = hb
    normals[tid] = nf
    residuals[tid] = r
    w = zero
    if ok:
        w = (wp.float64(1.0) - u * u) * (wp.float64(1.0) - u * u)
        if hb[0] != zero:
            used[hv[0]] = 1
        if hb[1] != zero:
            used[hv[1]] = 1
        if hb[2] != zero:
            used[hv[2]] = 1
    weights[tid] = w


@wp.func
def surface_nearer(a: wp.vec2d, b: wp.vec2d) -> wp.vec2d:
    """Of two ``(squared distance, index)`` candidates the nearer; equal distances: the lower index."""
    if b[0] < a[0] or (b[0] == a[0] and b[1] < a[1]):
        return b
    return a


@wp.func
def surface_nearest_index_lanes(points: wp.array(dtype=wp.vec3d), n: int, v: wp.vec3d, lane: int,
                                lanes: int) -> int:
    """Index of the point nearest ``v`` among the first ``n`` (ties: the lower index; -1: none), by
    the ``lanes`` threads of a block (every lane must call it; the result on every lane): lane ``l``
    scans points ``l, l + lanes, ...``, a tile reduction picks the nearest: the same point as one
    thread's scan (``lanes = 1``). One thread per vertex scanning thousands of points waited on
    each load in turn (the surface fit's ``nearest`` pairing: 117 us a launch on the H100)."""
    best = wp.float64(1.0e300)
    best_j = int(-1)
    for j in range(lane, n, lanes):
        d = points[j] - v
        d2 = wp.dot(d, d)
        if d2 < best:
            best = d2
            best_j = j
    if lanes > 1:
        pick = wp.tile_reduce(surface_nearer, wp.tile(wp.vec2d(best, wp.float64(best_j)), preserve_type=True))[0]
        best_j = int(pick[1])
    return best_j


@wp.kernel
def surface_nearest_pairs_kernel(
    vertices: wp.array2d(dtype=wp.vec3d),
    sections: wp.array2d(dtype=wp.mat33d),
    rotation: wp.array(dtype=wp.mat33d),
    rest_normals: wp.array(dtype=wp.vec3d),
    usable: wp.array(dtype=wp.int32),
    points: wp.array(dtype=wp.vec3d),
    count: wp.array(dtype=wp.int32),
    eye: wp.array(dtype=wp.vec3d),
    radius: wp.float64,
    occluder: wp.float64,
    lanes: int,
    targets: wp.array(dtype=wp.vec3d),
    normals: wp.array(dtype=wp.vec3d),
    residuals: wp.array(dtype=wp.float64),
    weights: wp.array(dtype=wp.float64),
    used: wp.array(dtype=wp.int32),
):
    """Per template vertex (a block of ``lanes`` threads: CUDA 32, CPU 1), the ``nearest`` pairing of ``fit_surface_bend``
    (``stickwarp.bendfit.surface._nearest_pairs``) at fixed shapes: a usable (``usable`` bit 1)
    camera-facing vertex (normal ``R Q n0``) pairs with its nearest cloud point (brute force; ties:
    the lower index); the point-to-plane residual along the vertex normal and its Tukey weight (0:
    not facing, further than ``radius``, an occluder more than ``occluder`` in front along the ray,
    ``|r| >= radius``); ``used`` marks the facing vertices (the Jacobian's posed ones). No host
    read (the torch pairing selects the facing vertices with a boolean index). ``count[0]``: the
    live points (the first of ``points``)."""
    tid = wp.tid()
    i = tid / lanes
    lane = tid - i * lanes
    zero = wp.float64(0.0)
    v = vertices[0, i]
    n = rotation[0] * (sections[0, i] * rest_normals[i])
    e = eye[0]
    ray = v - e
    ray = ray / wp.max(wp.length(ray), wp.float64(1.0e-12))
    if lane == 0:
        targets[i] = v
        normals[i] = n
        residuals[i] = zero
        weights[i] = zero
        used[i] = 0
    if (usable[i] & 1) == 0 or wp.dot(n, ray) >= zero:  # the whole block returns
        return
    best_j = surface_nearest_index_lanes(points, count[0], v, lane, lanes)
    if lane != 0:
        return
    used[i] = 1
    if best_j < 0:
        return
    dq = points[best_j] - v
    best = wp.dot(dq, dq)
    q = points[best_j]
    targets[i] = q
    r = wp.dot(v - q, n)
    residuals[i] = r
    u = r / radius
    front = wp.dot(q - v, ray) < -occluder
    if not front and wp.sqrt(best) < radius and wp.abs(u) < wp.float64(1.0):
        weights[i] = (wp.float64(1.0) - u * u) * (wp.float64(1.0) - u * u)


@wp.func
def surface_upper_entry(e: int) -> wp.vec2i:
    """Row and column ``(a, b)``, ``a <= b``, of entry ``e`` (< 105) of a 14 x 14 upper triangle
    stored row by row (row ``a`` starts at ``14 a - a (a - 1) / 2``)."""
    a = int(0)
    while (a + 1) * 14 - (a + 1) * a / 2 <= e:
        a += 1
    return wp.vec2i(a, e - (a * 14 - a * (a - 1) / 2) + a)


@wp.kernel
def surface_normal_equations_kernel(
    residuals: wp.array2d(dtype=wp.float64),
    values: wp.array(dtype=wp.float64),
    weights: wp.array(dtype=wp.float64),
    steps: wp.array(dtype=wp.float64),
    lanes: int,
    partial: wp.array2d(dtype=wp.float64),
):
    """Blocks of ``lanes`` threads (CUDA: 32; CPU: one thread, the pairs in order), block
    ``(part, e)`` the partial sum ``partial[part, e]`` of one of the 122 entries: ``J^T W J`` (its
    upper triangle, row by row), ``J^T W r``, ``sum w``, the pairs with ``w > 0`` and ``sum w r^2``,
    from the 15 evaluations' residuals (row 0 at the state, row ``k + 1`` after forward step
    ``steps[k]``: ``J[m, k] = (r_{k+1} - r_0) / h_k``; ``r``: ``values``). Lane ``l`` of part ``p``
    sums pairs ``p lanes + l`` in strides of ``lanes x parts``, then a tile sum;
    :func:`surface_normal_equations_sum_kernel` adds the parts in order (no atomics: the same sums
    every run). A block per entry reads two residual rows, coalesced; a thread for all 122 sums
    (a local vector, its tile sum through shared memory) took 55 us a launch on the H100. Replaces
    ~12 torch ops an iteration."""
    tid = wp.tid()
    block = tid / lanes
    lane = tid - block * lanes
    n_parts = partial.shape[0]
    e = block % 122
    part = block / 122
    zero = wp.float64(0.0)
    ab = wp.vec2i(0, 0)
    if e < 105:
        ab = surface_upper_entry(e)
    elif e < 119:
        ab = wp.vec2i(e - 105, 0)
    ia = ab[0]
    ib = ab[1]
    acc = zero
    for m in range(part * lanes + lane, weights.shape[0], lanes * n_parts):
        wm = weights[m]
        if wm != zero:
            if e < 105:
                r0 = residuals[0, m]
                ja = (residuals[ia + 1, m] - r0) / steps[ia]
                jb = (residuals[ib + 1, m] - r0) / steps[ib]
                acc = acc + (ja * wm) * jb
            elif e < 119:
                ja = (residuals[ia + 1, m] - residuals[0, m]) / steps[ia]
                acc = acc + (ja * wm) * values[m]
            elif e == 119:
                acc = acc + wm
            elif e == 120:
                if wm > zero:
                    acc = acc + wp.float64(1.0)
            else:
                acc = acc + wm * values[m] * values[m]
    if lanes > 1:
        acc = wp.tile_sum(wp.tile(acc))[0]
    if lane == 0:
        partial[part, e] = acc


@wp.func
def surface_column_sum(a: wp.array2d(dtype=wp.float64), c: int, i0: int, i1: int, start: wp.float64):
    """``start`` plus column ``c`` of rows ``i0 .. i1 - 1`` of ``a``, added in row order, eight
    rows' loads in flight at a time (one at a time, each waited for the last)."""
    acc = start
    i = i0
    while i + 8 <= i1:
        r0 = a[i, c]
        r1 = a[i + 1, c]
        r2 = a[i + 2, c]
        r3 = a[i + 3, c]
        r4 = a[i + 4, c]
        r5 = a[i + 5, c]
        r6 = a[i + 6, c]
        r7 = a[i + 7, c]
        acc = acc + r0
        acc = acc + r1
        acc = acc + r2
        acc = acc + r3
        acc = acc + r4
        acc = acc + r5
        acc = acc + r6
        acc = acc + r7
        i += 8
    while i < i1:
        acc = acc + a[i, c]
        i += 1
    return acc


@wp.kernel
def surface_normal_equations_sum_kernel(
    partial: wp.array2d(dtype=wp.float64),
    normal: wp.array2d(dtype=wp.float64),
    gradient: wp.array(dtype=wp.float64),
    weight_sum: wp.array(dtype=wp.float64),
    stats: wp.array(dtype=wp.float64),
):
    """One thread per entry ``e`` (122) of :func:`surface_normal_equations_kernel`'s partial sums:
    the blocks added in order, then ``A`` (both triangles), ``g``, ``[sum w]`` and ``stats = [pairs
    with w > 0, sum w r^2]``."""
    e = wp.tid()
    total = surface_column_sum(partial, e, 1, partial.shape[0], partial[0, e])
    if e < 105:
        ab = surface_upper_entry(e)
        a = ab[0]
        b = ab[1]
        normal[a, b] = total
        normal[b, a] = total
    elif e < 119:
        gradient[e - 105] = total
    elif e == 119:
        weight_sum[0] = total
    else:
        stats[e - 120] = total


@wp.kernel
def surface_ray_cost_kernel(weights: wp.array(dtype=wp.float64), count: wp.array(dtype=wp.int32), lanes: int,
                            cost: wp.array(dtype=wp.float64)):
    """One block of ``lanes`` threads: ``fit_surface_bend``'s robust cost from the ray pairs' Tukey
    weights ``w = (1 - u^2)^2`` (0 off the cut-off or the surface): the sum over the live points
    (the first ``count[0]``) of Tukey's rho in units of its ceiling, ``1 - (1 - u^2)^3 = 1 - w^(3/2)``
    (1 for a point unpaired)."""
    lane = wp.tid()
    acc = wp.float64(0.0)
    for m in range(lane, count[0], lanes):
        w = weights[m]
        acc += wp.float64(1.0) - w * wp.sqrt(w)
    if lanes > 1:
        acc = wp.tile_sum(wp.tile(acc))[0]
    if lane == 0:
        cost[0] = acc


@wp.kernel
def surface_fit_figures_kernel(weight_sum: wp.array(dtype=wp.float64), stats: wp.array(dtype=wp.float64),
                               inliers: wp.array(dtype=wp.float64), rms: wp.array(dtype=wp.float64)):
    """After an iteration with a pair (``weight_sum > 0``): the fit's inlier count and weighted RMS
    residual (metres) from ``surface_normal_equations_kernel``'s ``stats``; else left as they are."""
    ws = weight_sum[0]
    if ws > wp.float64(0.0):
        inliers[0] = stats[0]
        rms[0] = wp.sqrt(stats[1] / wp.max(ws, wp.float64(1.0e-12)))


@wp.func
def surface_posed_vertex(
    rest: wp.array(dtype=wp.vec3d),
    arc: wp.array(dtype=wp.float64),
    bends: wp.array2d(dtype=wp.float64),
    table: wp.array2d(dtype=wp.vec3d),
    reference: wp.float64,
    step: wp.float64,
    rotation: wp.mat33d,
    translation: wp.vec3d,
    centre: wp.vec3d,
    deltas: wp.array2d(dtype=wp.float64),
    k: int,
    i: int,
) -> wp.vec3d:
    """Vertex ``i`` bent by bend ``k``, posed, then moved by increment ``k`` (``surface_deform_kernel``)."""
    x = surface_bent_vertex(rest, arc, bends, table, reference, step, k, i)
    x = rotation * x + translation - centre
    dR = surface_rotation_vector(wp.vec3d(deltas[k, 0], deltas[k, 1], deltas[k, 2]))
    return dR * x + centre + wp.vec3d(deltas[k, 3], deltas[k, 4], deltas[k, 5])


@wp.kernel
def surface_vertex_candidate_kernel(
    mode: int,
    k: int,
    start_pose: wp.array(dtype=wp.float64),
    starts: wp.array2d(dtype=wp.float64),
    means: wp.array2d(dtype=wp.float64),
    stats: wp.array(dtype=wp.float64),
    state: wp.array(dtype=wp.float64),
    mean: wp.array(dtype=wp.float64),
    results: wp.array2d(dtype=wp.float64),
):
    """One thread between the bottom-knot candidates of ``fit_to_vertices`` in one replay (the
    plan's state: R 9, t 3, bend 8). ``mode`` 0: candidate ``k``'s start (the start pose, its bend
    and prior mean) into the state; 1: the state and its cost (``stats[2]``) into ``results[k]``;
    2: the candidate of lowest cost (the first of equal ones, a NaN cost never; all NaN: the first)
    back into the state, its prior mean the knots it reached (as a fresh call from it)."""
    if mode == 0:
        for i in range(12):
            state[i] = start_pose[i]
        for i in range(8):
            state[12 + i] = starts[k, i]
            mean[i] = means[k, i]
    elif mode == 1:
        for i in range(20):
            results[k, i] = state[i]
        results[k, 20] = stats[2]
    else:
        best = int(0)
        best_cost = wp.float64(0.0)
        found = int(0)
        for j in range(results.shape[0]):
            c = results[j, 20]
            if not wp.isnan(c):
                if found == 0 or c < best_cost:
                    best = j
                    best_cost = c
                    found = 1
        for i in range(20):
            state[i] = results[best, i]
        for i in range(6):
            mean[i] = wp.float64(0.0)
        mean[6] = state[18]
        mean[7] = state[19]


@wp.kernel
def surface_vertex_prepare_kernel(
    bend: wp.array(dtype=wp.float64),
    deltas: wp.array2d(dtype=wp.float64),
    rest_mean: wp.array(dtype=wp.vec3d),
    rotation: wp.array(dtype=wp.mat33d),
    translation: wp.array(dtype=wp.vec3d),
    bends15: wp.array2d(dtype=wp.float64),
    centre: wp.array(dtype=wp.vec3d),
):
    """Per (evaluation ``k``, bend parameter ``j``): ``bends15[k, j] = bend[j] + deltas[k, 6 + j]``
    (the state's bend and each forward-difference step's); thread (0, 0) also the rotation centre,
    the posed rest template's centroid ``R mean(rest) + t``. The vertex fit's iteration set-up in
    one launch instead of four torch ops (CUDA; the CPU keeps the torch ops' rounding)."""
    k, j = wp.tid()
    bends15[k, j] = bend[j] + deltas[k, 6 + j]
    if k == 0 and j == 0:
        centre[0] = rotation[0] * rest_mean[0] + translation[0]


@wp.kernel
def surface_gn_prepare_kernel(
    vertices: wp.array(dtype=wp.vec3d),
    bend: wp.array(dtype=wp.float64),
    deltas: wp.array2d(dtype=wp.float64),
    lanes: int,
    refit_mesh: int,
    centre: wp.array(dtype=wp.vec3d),
    bends15: wp.array2d(dtype=wp.float64),
    mesh_points: wp.array(dtype=wp.vec3),
    used: wp.array(dtype=wp.int32),
):
    """One block of ``lanes`` threads, a surface fit iteration's set-up after the deform: the
    rotation centre (the posed vertices' centroid, a tile sum), the 15 evaluations' bends
    (``bend + deltas[:, 6:]``) and, with ``refit_mesh``, the ray mesh's float32 points and the
    pairs' vertex marks cleared. One launch instead of four torch ops (CUDA)."""
    lane = wp.tid()
    acc = wp.vec3d()
    for i in range(lane, vertices.shape[0], lanes):
        v = vertices[i]
        acc += v
        if refit_mesh != 0:
            mesh_points[i] = wp.vec3(wp.float32(v[0]), wp.float32(v[1]), wp.float32(v[2]))
            used[i] = 0
    for m in range(lane, 15 * 8, lanes):
        k = m // 8
        j = m - 8 * k
        bends15[k, j] = bend[j] + deltas[k, 6 + j]
    if lanes > 1:
        acc = wp.tile_sum(wp.tile(acc, preserve_type=True))[0]
    if lane == 0:
        centre[0] = acc / wp.float64(vertices.shape[0])


@wp.kernel
def surface_vertex_residual_kernel(posed: wp.array2d(dtype=wp.vec3d), target: wp.array(dtype=wp.vec3d),
                                   residual: wp.array2d(dtype=wp.vec3d)):
    """Per (evaluation, vertex): the posed vertex's offset from its target."""
    k, i = wp.tid()
    residual[k, i] = posed[k, i] - target[i]


@wp.kernel
def surface_posed_used_kernel(
    rest: wp.array(dtype=wp.vec3d),
    arc: wp.array(dtype=wp.float64),
    bends: wp.array2d(dtype=wp.float64),
    table: wp.array2d(dtype=wp.vec3d),
    reference: wp.float64,
    step: wp.float64,
    rotation: wp.array(dtype=wp.mat33d),
    translation: wp.array(dtype=wp.vec3d),
    centre: wp.array(dtype=wp.vec3d),
    deltas: wp.array2d(dtype=wp.float64),
    used: wp.array(dtype=wp.int32),
    posed: wp.array2d(dtype=wp.vec3d),
):
    """Per (increment, vertex) of the vertices a pair uses (``used``): the posed vertex of
    ``surface_posed_vertex``; the others are left as they are (the pairs do not read them)."""
    k, i = wp.tid()
    if used[i] == 0:
        return
    posed[k, i] = surface_posed_vertex(rest, arc, bends, table, reference, step, rotation[0], translation[0],
                                       centre[0], deltas, k, i)


@wp.kernel
def surface_pair_residual_kernel(
    posed: wp.array2d(dtype=wp.vec3d),
    pair_vertices: wp.array(dtype=wp.vec3i),
    pair_bary: wp.array(dtype=wp.vec3d),
    targets: wp.array(dtype=wp.vec3d),
    normals: wp.array(dtype=wp.vec3d),
    weights: wp.array(dtype=wp.float64),
    residuals: wp.array2d(dtype=wp.float64),
):
    """Per (increment, pair): the point-to-plane residual ``(sum_j b_j x_j - q) . n`` of a pair whose
    surface point is the barycentric blend of three posed vertices (a ray hit; a vertex pair is
    ``(i, i, i)`` with weights ``(1, 0, 0)``); 0 for a pair of weight 0 (its vertices may not be
    posed: ``surface_posed_used_kernel``)."""
    k, m = wp.tid()
    hv = pair_vertices[m]
    hb = pair_bary[m]
    zero = wp.float64(0.0)
    if weights[m] == zero:
        residuals[k, m] = zero
        return
    x = wp.vec3d(zero, zero, zero)
    if hb[0] != zero:
        x = x + hb[0] * posed[k, hv[0]]
    if hb[1] != zero:
        x = x + hb[1] * posed[k, hv[1]]
    if hb[2] != zero:
        x = x + hb[2] * posed[k, hv[2]]
    residuals[k, m] = wp.dot(x - targets[m], normals[m])


@wp.func
def seen_through(mesh: wp.uint64, origin: wp.vec3d, eye: wp.vec3d, point: wp.vec3, margin: float) -> int:
    """1 where the ray from ``origin`` along the direction from ``eye`` to ``point`` meets ``mesh``
    nearer than the point's distance from ``eye`` less ``margin`` metres (the camera saw the point
    through the surface), else 0."""
    ef = wp.vec3(float(eye[0]), float(eye[1]), float(eye[2]))
    of = wp.vec3(float(origin[0]), float(origin[1]), float(origin[2]))
    rp = point - ef
    dist = wp.length(rp)
    if dist <= margin:
        return 0
    q = wp.mesh_query_ray(mesh, of, rp / dist, dist - margin)
    if q.result:
        return 1
    return 0


@wp.kernel
def surface_seen_through_kernel(
    mesh: wp.uint64,
    eye: wp.array(dtype=wp.vec3d),
    points: wp.array(dtype=wp.vec3),
    margin: float,
    slot: int,
    count: wp.array(dtype=wp.int32),
):
    """Per cloud point, whether the posed surface ``mesh`` lies on its camera ray in front of it by
    more than ``margin`` metres: the camera saw the point through the surface, so the surface is
    not there. ``count[slot]`` gains one per such point (integer atomics: deterministic)."""
    tid = wp.tid()
    if seen_through(mesh, eye[0], eye[0], points[tid], margin) != 0:
        wp.atomic_add(count, slot, 1)


@wp.kernel
def surface_seen_through_slides_kernel(
    mesh: wp.uint64,
    eye: wp.array(dtype=wp.vec3d),
    points: wp.array(dtype=wp.vec3),
    offsets: wp.array(dtype=wp.vec3d),
    margin: float,
    count: wp.array(dtype=wp.int32),
):
    """``surface_seen_through_kernel`` for the surface moved by each of ``offsets`` (metres), one
    mesh: moving the surface by ``o`` is moving the camera by ``-o`` (a point's ray keeps its
    direction and length). Thread ``(s, i)``: slide ``s``, point ``i``; ``count[s]`` per slide."""
    s, tid = wp.tid()
    if seen_through(mesh, eye[0] - offsets[s], eye[0], points[tid], margin) != 0:
        wp.atomic_add(count, s, 1)
