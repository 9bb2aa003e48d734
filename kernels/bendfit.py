"""Warp kernels of the physical bend fit (issue 8): device code only, orchestration in
:class:`stickwarp.bendfit.solver.BendFitSolver`.

The fit is the one of :mod:`stickwarp.bendfit.fit` (the torch reference), evaluated the same way
in float64: per Levenberg-Marquardt step of K knot candidates, the centreline tables of each
candidate's parameters and of their 14 finite-difference neighbours (``setup``: section base and
bend-plane angle per parameter set; ``tangents``: one thread per sample; ``prefix``: the
trapezoidal integral and the extra residual rows, a few lanes per parameter set), the foot points
and residuals (one thread per polyline point), the robust scale (a rank count instead of a sort:
the same lower median), the normal equations (CUDA: a block of lanes per entry and a tile sum; CPU:
a thread per row), the damped solve with the knots' bound handling (one thread per candidate,
Cholesky), the trial's tables and residuals, and the accept test (a block of lanes per
candidate). No launch depends on a value read back on the host: a fixed schedule that a CUDA graph
replays.

Layout: parameters ``(K, 14)`` float64 (:mod:`stickwarp.bendfit.model`); tables ``(K, Q, S)``
``vec3d`` with ``Q = 15`` (the parameters, then one neighbour per parameter) or 1; residuals
``(K, B)`` ``vec3d``; Jacobian ``(K, 14, B)`` ``vec3d``; extra rows ``(K, Q, R)``: the gauge, the
elastic energy's curvature samples (``2 Ne``, unscaled: the robust scale multiplies them where they
are used) and the sign rows. Contraction of multiply-adds is off (``fuse_fp``) so that CPU and
CUDA round as the torch reference does.
"""

from __future__ import annotations

from typing import Any

import warp as wp

wp.set_module_options({"fuse_fp": False, "enable_backward": False})

N_PARAMS = wp.constant(14)
#: the centreline table's samples that a block loads into shared memory at once (CUDA: the bend
#: fit's integral and foot points read it there; a longer table reads global memory)
BENDFIT_TILE = wp.constant(256)
# state_i slots
SI_NVALID = wp.constant(0)
SI_SIZE = 4

F64_0 = wp.constant(wp.float64(0.0))
F64_HALF = wp.constant(wp.float64(0.5))
F64_1 = wp.constant(wp.float64(1.0))

vec14d = wp.types.vector(length=14, dtype=wp.float64)


# --------------------------------------------------------------------------------------------
# small helpers (float64)


@wp.func
def sinc(x: wp.float64):
    """sin(x) / x, 1 at 0."""
    if x == wp.float64(0.0):
        return wp.float64(1.0)
    return wp.sin(x) / x


@wp.func
def rotation_vector_matrix(v: wp.vec3d):
    """Rodrigues' rotation of the rotation vector ``v`` (radians), as the reference's."""
    theta = wp.length(v)
    K = wp.mat33d(F64_0, -v[2], v[1], v[2], F64_0, -v[0], -v[1], v[0], F64_0)
    a = sinc(theta)
    s2 = sinc(theta * F64_HALF)
    b = F64_HALF * s2 * s2
    I = wp.identity(n=3, dtype=wp.float64)
    return I + a * K + b * (K * K)


@wp.func
def frame_col(F: wp.mat33d, j: int):
    return wp.vec3d(F[0, j], F[1, j], F[2, j])


@wp.func
def frame_from_cols(e1: wp.vec3d, e2: wp.vec3d, e3: wp.vec3d):
    return wp.mat33d(e1[0], e2[0], e3[0], e1[1], e2[1], e3[1], e1[2], e2[2], e3[2])


@wp.func
def safe_normalize(v: wp.vec3d, eps: wp.float64):
    return v / wp.max(wp.length(v), eps)


@wp.func
def param(theta: wp.array2d(dtype=wp.float64), k: int, q: int, j: int, fd_h: wp.array(dtype=wp.float64)):
    """Parameter ``j`` of candidate ``k``'s parameter set ``q`` (0: itself, q > 0: its neighbour
    with parameter ``q - 1`` moved by the finite-difference step)."""
    v = theta[k, j]
    if q == j + 1:
        v = v + fd_h[j]
    return v


@wp.func
def curvature_integral(s: wp.float64, st: wp.float64, sb: wp.float64, a: wp.float64, b: wp.float64,
                       c: wp.float64, r: wp.float64):
    """Integral from 0 to s of ``a + b (s - r) + c max(0, s - sb)`` above ``st`` (zero below)."""
    d = wp.max(s, st)
    hinge = wp.max(s - sb, F64_0)
    return a * (d - st) + F64_HALF * b * ((d - r) * (d - r) - (st - r) * (st - r)) + F64_HALF * c * hinge * hinge


@wp.func
def curvature_at(s: wp.float64, st: wp.float64, sb: wp.float64, a: wp.float64, b: wp.float64, c: wp.float64,
                 r: wp.float64):
    kap = a + b * (s - r) + c * wp.max(s - sb, F64_0)
    if s < st:
        kap = F64_0
    return kap


# --------------------------------------------------------------------------------------------
# input and start


@wp.kernel
def bendfit_bins_to_points(
    bin_sum: wp.array(dtype=wp.vec3),
    bin_count: wp.array(dtype=wp.int32),
    anchors: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3d),
    valid: wp.array(dtype=wp.int32),
    anchors_d: wp.array(dtype=wp.vec3d),
):
    """Bin means (float64) of the skeleton's bins, their validity, the anchors in float64."""
    j = wp.tid()
    n = bin_count[j]
    s = bin_sum[j]
    d = wp.float64(wp.max(n, 1))
    x[j] = wp.vec3d(wp.float64(s[0]) / d, wp.float64(s[1]) / d, wp.float64(s[2]) / d)
    if n > 0:
        valid[j] = 1
    else:
        valid[j] = 0
    if j < 2:
        a = anchors[j]
        anchors_d[j] = wp.vec3d(wp.float64(a[0]), wp.float64(a[1]), wp.float64(a[2]))


@wp.kernel
def bendfit_start(
    anchors: wp.array(dtype=wp.vec3d),
    valid: wp.array(dtype=wp.int32),
    n_points: int,
    warm: int,
    prev_params: wp.array(dtype=wp.float64),
    prev_frame: wp.array(dtype=wp.mat33d),
    prev_anchors: wp.array(dtype=wp.vec3d),
    prev_ok: wp.array(dtype=wp.int32),
    knot_start: wp.vec2d,
    grid: wp.array(dtype=wp.float64),
    n_candidates: int,
    damping: wp.float64,
    theta: wp.array2d(dtype=wp.float64),
    lam: wp.array(dtype=wp.float64),
    frame: wp.array(dtype=wp.mat33d),
    state_i: wp.array(dtype=wp.int32),
):
    """The start (one thread): the previous fit moved rigidly with the anchors when ``warm`` and it
    was ok, else straight from the butt; every candidate gets it with its grid knot."""
    butt = anchors[0]
    heel = anchors[1]
    nv = int(0)
    for j in range(n_points):
        nv += valid[j]
    state_i[SI_NVALID] = nv
    # cold: the base frame of the anchors (blend of world axes, as model.base_frame)
    e3 = safe_normalize(heel - butt, wp.float64(1.0e-12))
    ref = wp.vec3d((F64_1 - e3[0] * e3[0]), (F64_1 - e3[1] * e3[1]) * F64_HALF,
                   (F64_1 - e3[2] * e3[2]) * wp.float64(0.25))
    e1 = safe_normalize(ref - wp.dot(ref, e3) * e3, wp.float64(1.0e-12))
    e2 = wp.cross(e3, e1)
    F = frame_from_cols(e1, e2, e3)
    p = vec14d()
    p[0] = butt[0]
    p[1] = butt[1]
    p[2] = butt[2]
    p[11] = knot_start[0]
    p[12] = knot_start[1]
    if warm != 0 and prev_ok[0] != 0:
        b0 = prev_anchors[0]
        h0 = prev_anchors[1]
        a = safe_normalize(h0 - b0, wp.float64(1.0e-12))
        b = safe_normalize(heel - butt, wp.float64(1.0e-12))
        axis = wp.cross(a, b)
        ln = wp.length(axis)
        v = axis / wp.max(ln, wp.float64(1.0e-30)) * wp.atan2(ln, wp.dot(a, b))
        R = rotation_vector_matrix(v)
        Fp = prev_frame[0]
        base = rotation_vector_matrix(prev_params[3] * frame_col(Fp, 0) + prev_params[4] * frame_col(Fp, 1)) * Fp
        for j in range(14):
            p[j] = prev_params[j]
        p0 = R * (wp.vec3d(prev_params[0], prev_params[1], prev_params[2]) - b0) + butt
        p[0] = p0[0]
        p[1] = p0[1]
        p[2] = p0[2]
        p[3] = F64_0
        p[4] = F64_0
        F = R * base
    frame[0] = F
    for k in range(n_candidates):
        for j in range(14):
            theta[k, j] = p[j]
        theta[k, 12] = grid[k]
        lam[k] = damping


# --------------------------------------------------------------------------------------------
# centreline tables


@wp.func
def is_held(held: int, q: int):
    """Parameter set q (> 0) moves a held unknown: its Jacobian column is never used."""
    return q > 0 and ((held >> (q - 1)) & 1) != 0


@wp.func
def set_base(theta: wp.array2d(dtype=wp.float64), k: int, q: int, fd_h: wp.array(dtype=wp.float64), F: wp.mat33d):
    """Section base ``Rot(tilt) frame`` of parameter set (k, q)."""
    v = param(theta, k, q, 3, fd_h) * frame_col(F, 0) + param(theta, k, q, 4, fd_h) * frame_col(F, 1)
    return rotation_vector_matrix(v) * F


@wp.func
def set_plane(theta: wp.array2d(dtype=wp.float64), k: int, q: int, fd_h: wp.array(dtype=wp.float64)):
    """(cos, sin) of the bend plane's angle of parameter set (k, q)."""
    beta = param(theta, k, q, 13, fd_h)
    return wp.vec2d(wp.cos(beta), wp.sin(beta))


@wp.kernel
def bendfit_setup(
    theta: wp.array2d(dtype=wp.float64),
    fd_h: wp.array(dtype=wp.float64),
    held: int,
    frame: wp.array(dtype=wp.mat33d),
    base: wp.array2d(dtype=wp.mat33d),
    plane: wp.array2d(dtype=wp.vec2d),
):
    """Per parameter set (k, q): the section base and the bend plane (CPU layout; on CUDA
    :func:`bendfit_tangents` computes them in place)."""
    k, q = wp.tid()
    if is_held(held, q):
        return
    base[k, q] = set_base(theta, k, q, fd_h, frame[0])
    plane[k, q] = set_plane(theta, k, q, fd_h)


@wp.func
def reference_turn(theta: wp.array2d(dtype=wp.float64), k: int, q: int, fd_h: wp.array(dtype=wp.float64),
                   r: wp.float64):
    """The curvature integrals of parameter set (k, q) at the reference section (both components)."""
    st = param(theta, k, q, 11, fd_h)
    sb = param(theta, k, q, 12, fd_h)
    w0 = curvature_integral(r, st, sb, param(theta, k, q, 5, fd_h), param(theta, k, q, 6, fd_h),
                            param(theta, k, q, 7, fd_h), r)
    w1 = curvature_integral(r, st, sb, param(theta, k, q, 8, fd_h), param(theta, k, q, 9, fd_h),
                            param(theta, k, q, 10, fd_h), r)
    return wp.vec2d(w0, w1)


@wp.func
def local_tangent(theta: wp.array2d(dtype=wp.float64), k: int, q: int, fd_h: wp.array(dtype=wp.float64),
                  cs: wp.vec2d, wr: wp.vec2d, s: wp.float64, r: wp.float64):
    """``Rot((w1, w2, 0)) e_z`` of parameter set (k, q) at arc length s: ``w`` the curvature
    integral relative to the reference section's (``wr``, :func:`reference_turn`), turned into the
    bend plane (cos, sin) ``cs``."""
    st = param(theta, k, q, 11, fd_h)
    sb = param(theta, k, q, 12, fd_h)
    w0 = curvature_integral(s, st, sb, param(theta, k, q, 5, fd_h), param(theta, k, q, 6, fd_h),
                            param(theta, k, q, 7, fd_h), r) - wr[0]
    w1 = curvature_integral(s, st, sb, param(theta, k, q, 8, fd_h), param(theta, k, q, 9, fd_h),
                            param(theta, k, q, 10, fd_h), r) - wr[1]
    u1 = cs[0] * w0 - cs[1] * w1
    u2 = cs[1] * w0 + cs[0] * w1
    phi = wp.sqrt(u1 * u1 + u2 * u2)
    sc = sinc(phi)
    return wp.vec3d(u2 * sc, -u1 * sc, wp.cos(phi))


@wp.kernel
def bendfit_tangents(
    theta: wp.array2d(dtype=wp.float64),
    fd_h: wp.array(dtype=wp.float64),
    held: int,
    frame: wp.array(dtype=wp.mat33d),
    fused: int,
    base: wp.array2d(dtype=wp.mat33d),
    plane: wp.array2d(dtype=wp.vec2d),
    s_table: wp.array(dtype=wp.float64),
    n_samples: int,
    chunk: int,
    reference_m: wp.float64,
    tangents: wp.array3d(dtype=wp.vec3d),
):
    """Unit tangents ``base Rot((w1, w2, 0)) e_z`` at table samples ``c chunk .. (c + 1) chunk``.
    Thread (k, m, c): m = 0 the parameter set 0 and its neighbours in the butt point and the tilt
    (the same section turns, other bases), m = 1 .. 9 the neighbours in the curvature, the knots
    and the plane's angle (sets 6 .. 14); sets of held unknowns are skipped. ``chunk``: 1 on CUDA
    (a thread per sample), the whole table on CPU (one call per set). The bases and planes come
    from :func:`bendfit_setup`, or with ``fused`` (CUDA) are computed here."""
    k, m, c = wp.tid()
    i0 = c * chunk
    i1 = wp.min(i0 + chunk, n_samples)
    r = reference_m
    F = frame[0]
    if m == 0:
        cs = wp.vec2d()
        B0 = wp.mat33d()
        if fused != 0:
            cs = set_plane(theta, k, 0, fd_h)
            B0 = set_base(theta, k, 0, fd_h, F)
        else:
            cs = plane[k, 0]
            B0 = base[k, 0]
        wr = reference_turn(theta, k, 0, fd_h, r)
        for i in range(i0, i1):
            local = local_tangent(theta, k, 0, fd_h, cs, wr, s_table[i], r)
            tangents[k, 0, i] = B0 * local
            if tangents.shape[1] > 1:
                for q in range(1, 6):
                    if not is_held(held, q):
                        Bq = wp.mat33d()
                        if fused != 0:
                            Bq = set_base(theta, k, q, fd_h, F)
                        else:
                            Bq = base[k, q]
                        tangents[k, q, i] = Bq * local
    else:
        q = m + 5
        if is_held(held, q):
            return
        cs = wp.vec2d()
        Bq = wp.mat33d()
        if fused != 0:
            cs = set_plane(theta, k, q, fd_h)
            Bq = set_base(theta, k, q, fd_h, F)
        else:
            cs = plane[k, q]
            Bq = base[k, q]
        wr = reference_turn(theta, k, q, fd_h, r)
        for i in range(i0, i1):
            tangents[k, q, i] = Bq * local_tangent(theta, k, q, fd_h, cs, wr, s_table[i], r)


@wp.func
def integrate_run(table: Any, i0: int, i1: int, h2: wp.float64, p0: wp.vec3d, lane: int,
                  points: wp.array3d(dtype=wp.vec3d), k: int, q: int):
    """One lane's run of the centreline ``p0 + trapezoidal integral of the tangents`` (``table``:
    the set's tangents, a 1-D array or a shared-memory tile): the sum of the increments before
    sample ``i0`` in the sequential order from the butt (the bits of one thread's integral), then
    samples ``i0 .. i1 - 1`` stored (lane 0 also the butt point). The sum reads eight samples at a
    time with no store in between: all in flight together (one at a time, each waited for the
    last: 26 us a launch on the H100 from global memory)."""
    acc = wp.vec3d(F64_0, F64_0, F64_0)
    prev = table[0]
    i = int(1)
    while i + 8 <= i0:
        t0 = table[i]
        t1 = table[i + 1]
        t2 = table[i + 2]
        t3 = table[i + 3]
        t4 = table[i + 4]
        t5 = table[i + 5]
        t6 = table[i + 6]
        t7 = table[i + 7]
        acc = acc + h2 * (t0 + prev)
        acc = acc + h2 * (t1 + t0)
        acc = acc + h2 * (t2 + t1)
        acc = acc + h2 * (t3 + t2)
        acc = acc + h2 * (t4 + t3)
        acc = acc + h2 * (t5 + t4)
        acc = acc + h2 * (t6 + t5)
        acc = acc + h2 * (t7 + t6)
        prev = t7
        i += 8
    while i < i0:
        t = table[i]
        acc = acc + h2 * (t + prev)
        prev = t
        i += 1
    if lane == 0:
        points[k, q, 0] = p0 + wp.vec3d(F64_0, F64_0, F64_0)
    for ii in range(i0, i1):
        t = table[ii]
        acc = acc + h2 * (t + prev)
        points[k, q, ii] = acc + p0
        prev = t


@wp.kernel
def bendfit_prefix(
    theta: wp.array2d(dtype=wp.float64),
    fd_h: wp.array(dtype=wp.float64),
    tangents: wp.array3d(dtype=wp.vec3d),
    held: int,
    s_table: wp.array(dtype=wp.float64),
    n_samples: int,
    anchors: wp.array(dtype=wp.vec3d),
    energy_s: wp.array(dtype=wp.float64),
    n_energy: int,
    energy_w: wp.float64,
    sign_rows: int,
    sign_w: wp.float64,
    gauge_w: wp.float64,
    reference_m: wp.float64,
    length_m: wp.float64,
    n_sets: int,
    lanes: int,
    tiled: int,
    points: wp.array3d(dtype=wp.vec3d),
    extra: wp.array3d(dtype=wp.float64),
):
    """Per parameter set (k, q), ``lanes`` threads (thread ``(k n_sets + q) lanes + lane``; on
    CUDA a block of ``lanes``): the centreline (butt point plus the trapezoidal integral of the
    tangents) and the extra residual rows: gauge, energy (unscaled), sign. ``tiled`` (CUDA, a table
    of at most ``BENDFIT_TILE`` samples): the lanes read the set's tangents from shared memory.

    Lane ``l`` stores the ``l``-th contiguous run of samples. It first sums the increments before
    its run itself, in the sequential order from the butt, so every lane's running sum has the
    bits of the one-thread integral (and of the CPU's, ``lanes = 1``). One thread per set kept the
    launch on one SM and took 37 us on the H100 (136 launches a frame, 5.1 ms); the lanes' prefix
    reads are the same addresses across a warp (one broadcast load each) and store nothing."""
    tid = wp.tid()
    k = tid // (n_sets * lanes)
    q = (tid // lanes) % n_sets
    lane = tid % lanes
    if is_held(held, q):  # uniform over the block (a block is one set)
        return
    p0 = wp.vec3d(param(theta, k, q, 0, fd_h), param(theta, k, q, 1, fd_h), param(theta, k, q, 2, fd_h))
    h2 = F64_HALF * (s_table[1] - s_table[0])
    last = n_samples - 1
    per = (last + lanes - 1) // lanes
    i0 = wp.min(1 + lane * per, n_samples)
    i1 = wp.min(i0 + per, n_samples)
    if tiled != 0:
        # CUDA: the set's table in shared memory, loaded by the block at once; the lanes read it
        # there (the same values in the same order)
        integrate_run(wp.tile_load(tangents[k, q], shape=BENDFIT_TILE, storage="shared"), i0, i1, h2, p0, lane,
                      points, k, q)
    else:
        integrate_run(tangents[k, q], i0, i1, h2, p0, lane, points, k, q)
    r = reference_m
    st = param(theta, k, q, 11, fd_h)
    sb = param(theta, k, q, 12, fd_h)
    if n_energy > 0:
        for c in range(2):
            a = param(theta, k, q, 5 + 3 * c, fd_h)
            b = param(theta, k, q, 6 + 3 * c, fd_h)
            cc = param(theta, k, q, 7 + 3 * c, fd_h)
            for e in range(lane, n_energy, lanes):
                extra[k, q, 1 + c * n_energy + e] = energy_w * curvature_at(energy_s[e], st, sb, a, b, cc, r)
    if lane != 0:
        return
    butt = anchors[0]
    extra[k, q, 0] = gauge_w * wp.dot(p0 - butt, tangents[k, q, 0])
    row = 1 + 2 * n_energy
    if sign_rows != 0:
        a = param(theta, k, q, 5, fd_h)
        b = param(theta, k, q, 6, fd_h)
        cc = param(theta, k, q, 7, fd_h)
        L = length_m
        extra[k, q, row] = sign_w * wp.min(a + b * (st - r), F64_0)
        extra[k, q, row + 1] = sign_w * wp.min(a + b * (sb - r), F64_0)
        extra[k, q, row + 2] = sign_w * wp.min(a + b * (L - r) + cc * (L - sb), F64_0)


# --------------------------------------------------------------------------------------------
# foot points, residuals, Jacobian, robust scale


@wp.func
def foot_nearest(table: Any, p: wp.vec3d, S: int, s_table: wp.array(dtype=wp.float64)):
    """Index of the table sample nearest ``p`` (exact argmin, first of ties), the scan skipping
    samples that the step bound ``|c_i - c_m| <= |i - m| ds`` proves farther than the best so far.
    ``table``: a candidate's centreline samples, a 1-D array or a shared-memory tile."""
    ds = s_table[1] - s_table[0]
    bound = ds * wp.float64(1.000001)
    # a first guess: the point's position along the chord
    c_first = table[0]
    chord = table[S - 1] - c_first
    cc = wp.dot(chord, chord)
    m = int(0)
    if cc > F64_0:
        u = wp.dot(p - c_first, chord) / cc * wp.float64(S - 1)
        u = wp.clamp(u, F64_0, wp.float64(S - 1))
        m = int(u + F64_HALF)
        m = wp.clamp(m, 0, S - 1)
    dm = p - table[m]
    best = m
    d2b = wp.dot(dm, dm)
    db = wp.sqrt(d2b)
    i = int(0)
    while i < S:
        di = p - table[i]
        d2 = wp.dot(di, di)
        if d2 < d2b or (d2 == d2b and i < best):
            best = i
            d2b = d2
            db = wp.sqrt(d2b)
        jump = (wp.sqrt(d2) - db) / bound
        step = int(1)
        if jump >= wp.float64(S):
            step = S
        elif jump > F64_1:
            step = int(jump)
        i += step
    return best


@wp.func
def foot_skipped(x: wp.array(dtype=wp.vec3d), valid: wp.array(dtype=wp.int32), k: int, j: int,
                 r0: wp.array2d(dtype=wp.vec3d), mag: wp.array2d(dtype=wp.float64),
                 s_foot: wp.array2d(dtype=wp.float64)) -> bool:
    """Whether thread ``j`` has no foot point to find: past the points (a block's padding), or an
    invalid point, whose residual, magnitude and foot are zeroed (masked everywhere downstream)."""
    if j >= x.shape[0]:
        return True
    if valid[j] == 0:
        r0[k, j] = wp.vec3d(F64_0, F64_0, F64_0)
        mag[k, j] = F64_0
        s_foot[k, j] = F64_0
        return True
    return False


@wp.kernel
def bendfit_foot(
    points: wp.array3d(dtype=wp.vec3d),
    tangents: wp.array3d(dtype=wp.vec3d),
    n_sets: int,
    s_table: wp.array(dtype=wp.float64),
    n_samples: int,
    length_m: wp.float64,
    x: wp.array(dtype=wp.vec3d),
    valid: wp.array(dtype=wp.int32),
    fd_h: wp.array(dtype=wp.float64),
    held: int,
    lanes: int,
    tiled: int,
    r0: wp.array2d(dtype=wp.vec3d),
    mag: wp.array2d(dtype=wp.float64),
    s_foot: wp.array2d(dtype=wp.float64),
    jac: wp.array3d(dtype=wp.vec3d),
):
    """Per candidate and polyline point: the nearest table sample of the candidate's curve (exact
    argmin, first of ties; samples that the step bound ``|c_i - c_m| <= |i - m| ds`` proves farther
    than the best so far are skipped), the foot point along its tangent, the orthogonal residual of
    every parameter set at that foot point and the finite-difference Jacobian. Thread
    ``k lanes + j`` (``lanes`` >= the points; on CUDA a block per candidate); ``tiled`` (CUDA, a
    table of at most ``BENDFIT_TILE`` samples): the block loads the candidate's centreline into
    shared memory at once and the scans read it there (each step's load waited on the last's jump:
    ~14 us a launch from global memory on the H100)."""
    tid = wp.tid()
    k = tid // lanes
    j = tid - k * lanes
    S = n_samples
    best = int(0)
    if tiled != 0:  # the whole block loads the table before any lane leaves
        pts = wp.tile_load(points[k, 0], shape=BENDFIT_TILE, storage="shared")
        if foot_skipped(x, valid, k, j, r0, mag, s_foot):
            return
        best = foot_nearest(pts, x[j], S, s_table)
    else:
        if foot_skipped(x, valid, k, j, r0, mag, s_foot):
            return
        best = foot_nearest(points[k, 0], x[j], S, s_table)
    p = x[j]
    ds = s_table[1] - s_table[0]
    ck = points[k, 0, best]
    tk = tangents[k, 0, best]
    sj = wp.clamp(s_table[best] + wp.dot(p - ck, tk), F64_0, length_m)
    idx = int(wp.floor(sj / ds))
    idx = wp.clamp(idx, 0, S - 2)
    f = (sj - s_table[idx]) / ds
    ta = tangents[k, 0, idx]
    tj = ta + f * (tangents[k, 0, idx + 1] - ta)
    tj = tj / wp.length(tj)
    s_foot[k, j] = sj
    ca = points[k, 0, idx]
    e = p - (ca + f * (points[k, 0, idx + 1] - ca))
    res0 = e - wp.dot(e, tj) * tj
    r0[k, j] = res0
    mag[k, j] = wp.length(res0)
    for q in range(1, n_sets):
        if is_held(held, q):
            continue
        ca = points[k, q, idx]
        e = p - (ca + f * (points[k, q, idx + 1] - ca))
        res = e - wp.dot(e, tj) * tj
        jac[k, q - 1, j] = (res - res0) / fd_h[q - 1]


@wp.kernel
def bendfit_scale(
    mag: wp.array2d(dtype=wp.float64),
    valid: wp.array(dtype=wp.int32),
    n_points: int,
    state_i: wp.array(dtype=wp.int32),
    min_scale_m: wp.float64,
    scale: wp.array(dtype=wp.float64),
):
    """Robust scale ``max(1.4826 x lower median of the valid residuals, floor)`` per candidate: the
    point whose rank (ties by index) is the median's writes it."""
    k, j = wp.tid()
    nv = wp.max(state_i[SI_NVALID], 1)
    target = (nv - 1) // 2
    if state_i[SI_NVALID] == 0:
        if j == 0:
            scale[k] = wp.float64(wp.inf)
        return
    if valid[j] == 0:
        return
    mj = mag[k, j]
    rank = int(0)
    for i in range(n_points):
        if valid[i] != 0:
            mi = mag[k, i]
            if mi < mj or (mi == mj and i < j):
                rank += 1
    if rank == target:
        scale[k] = wp.max(wp.float64(1.4826) * mj, min_scale_m)


@wp.kernel
def bendfit_scale_select(
    mag: wp.array2d(dtype=wp.float64),
    valid: wp.array(dtype=wp.int32),
    n_points: int,
    state_i: wp.array(dtype=wp.int32),
    min_scale_m: wp.float64,
    work: wp.array2d(dtype=wp.float64),
    scale: wp.array(dtype=wp.float64),
):
    """The robust scale of :func:`bendfit_scale` by selection (Hoare's quickselect in ``work[k]``),
    one thread per candidate: the same value in O(B) instead of O(B^2) (the CPU's layout)."""
    k = wp.tid()
    n = int(0)
    for j in range(n_points):
        if valid[j] != 0:
            work[k, n] = mag[k, j]
            n += 1
    if n == 0:
        scale[k] = wp.float64(wp.inf)
        return
    target = (n - 1) // 2
    lo = int(0)
    hi = n - 1
    while lo < hi:
        pivot = work[k, (lo + hi) // 2]
        i = lo
        j = hi
        while i <= j:
            while work[k, i] < pivot:
                i += 1
            while work[k, j] > pivot:
                j -= 1
            if i <= j:
                t = work[k, i]
                work[k, i] = work[k, j]
                work[k, j] = t
                i += 1
                j -= 1
        if target <= j:
            hi = j
        elif target >= i:
            lo = i
        else:
            break
    scale[k] = wp.max(wp.float64(1.4826) * work[k, target], min_scale_m)


@wp.func
def robust_weight(m: wp.float64, scale: wp.float64, ls: int, c: wp.float64):
    if ls != 0:
        return F64_1
    x = wp.min(m / scale / c, F64_1)
    y = F64_1 - x * x
    return y * y


@wp.func
def robust_rho(m: wp.float64, scale: wp.float64, ls: int, c: wp.float64):
    u = m / scale
    if ls != 0:
        return F64_HALF * u * u
    x = wp.min(u / c, F64_1)
    y = F64_1 - x * x
    return (c * c / wp.float64(6.0)) * (F64_1 - y * y * y)


@wp.func
def extra_factor(row: int, n_energy: int, scale: wp.float64):
    """The energy rows (1 .. 2 Ne) are weighted by the robust scale (a MAP prior's weight)."""
    if row >= 1 and row <= 2 * n_energy:
        return scale
    return F64_1


# --------------------------------------------------------------------------------------------
# normal equations, solve, accept


@wp.kernel
def bendfit_weights(
    mag: wp.array2d(dtype=wp.float64),
    extra: wp.array3d(dtype=wp.float64),
    n_rows: int,
    n_energy: int,
    scale: wp.array(dtype=wp.float64),
    valid: wp.array(dtype=wp.int32),
    n_points: int,
    ls: int,
    tukey_c: wp.float64,
    fd_h: wp.array(dtype=wp.float64),
    held: int,
    weights: wp.array2d(dtype=wp.float64),
    extra_jac: wp.array3d(dtype=wp.float64),
):
    """Thread (k, p < 14): the finite-difference Jacobian row p of the extra rows (energy rows at
    the robust scale); thread (k, 14): the robust weights of the points (0 for invalid ones)."""
    k, p = wp.tid()
    sc = scale[k]
    if p == N_PARAMS:
        for j in range(n_points):
            w = F64_0
            if valid[j] != 0:
                w = robust_weight(mag[k, j], sc, ls, tukey_c)
            weights[k, j] = w
        return
    if is_held(held, p + 1):
        return
    for rr in range(n_rows):
        f = extra_factor(rr, n_energy, sc)
        extra_jac[k, p, rr] = (extra[k, p + 1, rr] * f - extra[k, 0, rr] * f) / fd_h[p]


@wp.func
def point_weight(weights: wp.array2d(dtype=wp.float64), mag: wp.array2d(dtype=wp.float64), k: int, j: int,
                 sc: wp.float64, ls: int, tukey_c: wp.float64, fused: int):
    if fused != 0:
        return robust_weight(mag[k, j], sc, ls, tukey_c)
    return weights[k, j]


@wp.func
def extra_jac_at(extra_jac: wp.array3d(dtype=wp.float64), extra: wp.array3d(dtype=wp.float64), k: int, p: int,
                 rr: int, f: wp.float64, fd_h: wp.array(dtype=wp.float64), fused: int):
    if fused != 0:
        return (extra[k, p + 1, rr] * f - extra[k, 0, rr] * f) / fd_h[p]
    return extra_jac[k, p, rr]


@wp.func
def normal_entry(
    jac: wp.array3d(dtype=wp.vec3d),
    r0: wp.array2d(dtype=wp.vec3d),
    weights: wp.array2d(dtype=wp.float64),
    mag: wp.array2d(dtype=wp.float64),
    extra: wp.array3d(dtype=wp.float64),
    extra_jac: wp.array3d(dtype=wp.float64),
    n_rows: int,
    n_energy: int,
    sc: wp.float64,
    valid: wp.array(dtype=wp.int32),
    n_points: int,
    ls: int,
    tukey_c: wp.float64,
    fd_h: wp.array(dtype=wp.float64),
    fused: int,
    theta: wp.array2d(dtype=wp.float64),
    prior_w: wp.array(dtype=wp.float64),
    prior_mean: wp.array(dtype=wp.float64),
    lam: wp.array(dtype=wp.float64),
    k: int,
    p: int,
    q: int,
    A: wp.array3d(dtype=wp.float64),
    g: wp.array2d(dtype=wp.float64),
):
    acc = F64_0
    if q < N_PARAMS:
        for j in range(n_points):
            if valid[j] != 0:
                acc += point_weight(weights, mag, k, j, sc, ls, tukey_c, fused) * wp.dot(jac[k, p, j], jac[k, q, j])
        ext = F64_0
        for rr in range(n_rows):
            f = extra_factor(rr, n_energy, sc)
            ext += extra_jac_at(extra_jac, extra, k, p, rr, f, fd_h, fused) * extra_jac_at(extra_jac, extra, k, q, rr, f,
                                                                                             fd_h, fused)
        a = acc + ext
        if p == q:
            a = a + prior_w[p]
            a = a + (lam[k] * a + wp.float64(1.0e-12))
        A[k, p, q] = a
        A[k, q, p] = a
    else:
        for j in range(n_points):
            if valid[j] != 0:
                acc += point_weight(weights, mag, k, j, sc, ls, tukey_c, fused) * wp.dot(jac[k, p, j], r0[k, j])
        ext = F64_0
        for rr in range(n_rows):
            f = extra_factor(rr, n_energy, sc)
            ext += extra_jac_at(extra_jac, extra, k, p, rr, f, fd_h, fused) * (extra[k, 0, rr] * f)
        g[k, p] = acc + ext + prior_w[p] * (theta[k, p] - prior_mean[p])


@wp.kernel
def bendfit_normal(
    jac: wp.array3d(dtype=wp.vec3d),
    r0: wp.array2d(dtype=wp.vec3d),
    weights: wp.array2d(dtype=wp.float64),
    mag: wp.array2d(dtype=wp.float64),
    extra: wp.array3d(dtype=wp.float64),
    extra_jac: wp.array3d(dtype=wp.float64),
    n_rows: int,
    n_energy: int,
    scale: wp.array(dtype=wp.float64),
    valid: wp.array(dtype=wp.int32),
    n_points: int,
    ls: int,
    tukey_c: wp.float64,
    fd_h: wp.array(dtype=wp.float64),
    fused: int,
    theta: wp.array2d(dtype=wp.float64),
    prior_w: wp.array(dtype=wp.float64),
    prior_mean: wp.array(dtype=wp.float64),
    lam: wp.array(dtype=wp.float64),
    held: int,
    chunk: int,
    A: wp.array3d(dtype=wp.float64),
    g: wp.array2d(dtype=wp.float64),
):
    """Entries (p, q) of the damped normal matrix (q = 14: the gradient's entry p) of candidate k,
    q from ``c chunk`` to ``(c + 1) chunk`` (1 on CUDA, the whole row on CPU): robustly weighted
    point rows, the extra rows (energy rows at the robust scale), the knots' prior,
    Levenberg-Marquardt damping of the diagonal. The weights and the extra rows' Jacobian come
    from :func:`bendfit_weights` (CPU), or are computed in place (``fused``, CUDA: one launch
    less, the repetition is parallel). Held rows are not written (the solve replaces them)."""
    k, p, c = wp.tid()
    if is_held(held, p + 1):
        return
    sc = scale[k]
    q0 = wp.max(c * chunk, p)
    q1 = wp.min(c * chunk + chunk, N_PARAMS + 1)
    for q in range(q0, q1):
        if q == N_PARAMS or not is_held(held, q + 1):
            normal_entry(jac, r0, weights, mag, extra, extra_jac, n_rows, n_energy, sc, valid, n_points, ls, tukey_c,
                         fd_h, fused, theta, prior_w, prior_mean, lam, k, p, q, A, g)


@wp.kernel
def bendfit_normal_lanes(
    jac: wp.array3d(dtype=wp.vec3d),
    r0: wp.array2d(dtype=wp.vec3d),
    mag: wp.array2d(dtype=wp.float64),
    extra: wp.array3d(dtype=wp.float64),
    n_rows: int,
    n_energy: int,
    scale: wp.array(dtype=wp.float64),
    valid: wp.array(dtype=wp.int32),
    n_points: int,
    ls: int,
    tukey_c: wp.float64,
    fd_h: wp.array(dtype=wp.float64),
    theta: wp.array2d(dtype=wp.float64),
    prior_w: wp.array(dtype=wp.float64),
    prior_mean: wp.array(dtype=wp.float64),
    lam: wp.array(dtype=wp.float64),
    held: int,
    lanes: int,
    A: wp.array3d(dtype=wp.float64),
    g: wp.array2d(dtype=wp.float64),
):
    """The entries of :func:`bendfit_normal` in its fused (CUDA) layout, one block of ``lanes``
    threads per entry ``(k, p, q)`` (launched ``K x 14 x 15 x lanes`` with ``block_dim = lanes``):
    lane ``l`` sums points ``l, l + lanes, ...`` and the extra rows likewise, a tile sum adds the
    lanes, lane 0 writes. One thread per entry, each looping over every point, took 62 us a launch
    on the H100 (64 a frame). ``lanes = 1``: the sums of :func:`normal_entry`, in its order."""
    tid = wp.tid()
    e = tid // lanes
    lane = tid - e * lanes
    q = e % (N_PARAMS + 1)
    kp = e // (N_PARAMS + 1)
    p = kp % N_PARAMS
    k = kp // N_PARAMS
    # whole blocks return together: the tile sum below is reached by every lane of the others
    if is_held(held, p + 1) or q < p:
        return
    if q < N_PARAMS:
        if is_held(held, q + 1):
            return
    sc = scale[k]
    acc = F64_0
    ext = F64_0
    if q < N_PARAMS:
        for j in range(lane, n_points, lanes):
            if valid[j] != 0:
                acc += robust_weight(mag[k, j], sc, ls, tukey_c) * wp.dot(jac[k, p, j], jac[k, q, j])
        for rr in range(lane, n_rows, lanes):
            f = extra_factor(rr, n_energy, sc)
            ext += ((extra[k, p + 1, rr] * f - extra[k, 0, rr] * f) / fd_h[p]) * (
                (extra[k, q + 1, rr] * f - extra[k, 0, rr] * f) / fd_h[q])
    else:
        for j in range(lane, n_points, lanes):
            if valid[j] != 0:
                acc += robust_weight(mag[k, j], sc, ls, tukey_c) * wp.dot(jac[k, p, j], r0[k, j])
        for rr in range(lane, n_rows, lanes):
            f = extra_factor(rr, n_energy, sc)
            ext += ((extra[k, p + 1, rr] * f - extra[k, 0, rr] * f) / fd_h[p]) * (extra[k, 0, rr] * f)
    if lanes > 1:
        s = wp.tile_sum(wp.tile(wp.vec2d(acc, ext), preserve_type=True))[0]
        acc = s[0]
        ext = s[1]
    if lane != 0:
        return
    if q < N_PARAMS:
        a = acc + ext
        if p == q:
            a = a + prior_w[p]
            a = a + (lam[k] * a + wp.float64(1.0e-12))
        A[k, p, q] = a
        A[k, q, p] = a
    else:
        g[k, p] = acc + ext + prior_w[p] * (theta[k, p] - prior_mean[p])


bendfit_vec14i = wp.types.vector(length=N_PARAMS, dtype=wp.int32)
bendfit_vec14d = wp.types.vector(length=N_PARAMS, dtype=wp.float64)
bendfit_mat14d = wp.types.matrix(shape=(N_PARAMS, N_PARAMS), dtype=wp.float64)


@wp.func
def factored_solve(Lm: bendfit_mat14d, g: wp.array2d(dtype=wp.float64), k: int, fi: bendfit_vec14i, n: int):
    """``x = -A^-1 g`` over the free unknowns ``fi[:n]`` from the Cholesky factor ``Lm`` of their block."""
    yv = bendfit_vec14d()
    # forward: L y = -g
    for i in range(n):
        v = -g[k, fi[i]]
        for m in range(i):
            v = v - Lm[i, m] * yv[m]
        yv[i] = v / Lm[i, i]
    # backward: L^T x = y
    for ii in range(n):
        i = n - 1 - ii
        v = yv[i]
        for m in range(i + 1, n):
            v = v - Lm[m, i] * yv[m]
        yv[i] = v / Lm[i, i]
    return yv


@wp.func
def solve_free(
    A: wp.array3d(dtype=wp.float64),
    g: wp.array2d(dtype=wp.float64),
    k: int,
    held: int,
    delta: wp.array2d(dtype=wp.float64),
):
    """``delta = -A^-1 g`` over the free unknowns (held ones: 0), by Cholesky of the free block
    only. The held rows and columns of the reference's system are diagonal-only with a zero
    right-hand side: they decouple exactly. The factor and the solve live in local memory: in
    global scratch arrays every load after a store to them waited for it (42 us a launch on an
    H100); the same operations in the same order."""
    n = int(0)
    fi = bendfit_vec14i()
    Lm = bendfit_mat14d()
    for i in range(N_PARAMS):
        delta[k, i] = F64_0
        if ((held >> i) & 1) == 0:
            fi[n] = i
            n += 1
    for r in range(n):
        ir = fi[r]
        for c in range(r + 1):
            Lm[r, c] = A[k, ir, fi[c]]
    for j in range(n):
        d = Lm[j, j]
        for m in range(j):
            d = d - Lm[j, m] * Lm[j, m]
        d = wp.sqrt(d)
        Lm[j, j] = d
        for i in range(j + 1, n):
            v = Lm[i, j]
            for m in range(j):
                v = v - Lm[i, m] * Lm[j, m]
            Lm[i, j] = v / d
    yv = factored_solve(Lm, g, k, fi, n)
    for i in range(n):
        delta[k, fi[i]] = yv[i]


@wp.func
def solve_free_lanes(
    A: wp.array3d(dtype=wp.float64),
    g: wp.array2d(dtype=wp.float64),
    k: int,
    held: int,
    lane: int,
):
    """:func:`solve_free` by a block of at least ``N_PARAMS`` lanes, the same operations in the same
    order (the bits of one thread): lane ``r`` holds row ``r`` of the free block's factor and
    computes its entries column by column; column ``j``'s diagonal is lane ``j``'s, then its row is
    broadcast through a tile to the lanes below, which keep it. Every lane ends with the whole
    factor and solves the triangular systems itself. Returns the step (held unknowns: 0). One
    thread's factor, a chain of ~500 dependent local-memory updates, took 35 us on the H100."""
    n = int(0)
    fi = bendfit_vec14i()
    for i in range(N_PARAMS):
        if ((held >> i) & 1) == 0:
            fi[n] = i
            n += 1
    Lm = bendfit_mat14d()
    row = bendfit_vec14d()
    if lane < n:
        ir = fi[lane]
        for c in range(lane + 1):
            row[c] = A[k, ir, fi[c]]
    for j in range(n):
        if lane == j:
            d = row[j]
            for m in range(j):
                d = d - row[m] * row[m]
            row[j] = wp.sqrt(d)
        rj = wp.tile_extract(wp.tile(row, preserve_type=True), j)
        for m in range(j + 1):
            Lm[j, m] = rj[m]
        if lane > j and lane < n:
            v = row[j]
            for m in range(j):
                v = v - row[m] * rj[m]
            row[j] = v / rj[j]
    yv = factored_solve(Lm, g, k, fi, n)
    delta = bendfit_vec14d()
    for i in range(n):
        delta[fi[i]] = yv[i]
    return delta


@wp.func
def knot_holds(theta: wp.array2d(dtype=wp.float64), k: int, step_top: wp.float64, step_bottom: wp.float64,
               knot_lo: wp.vec2d, knot_hi: wp.vec2d, held: int) -> int:
    """``held`` plus the knots (unknowns 11, 12) of candidate k that sit at a bound and whose step
    points outward."""
    more = held
    for c in range(2):
        kn = theta[k, 11 + c]
        dk = step_top
        if c == 1:
            dk = step_bottom
        if (kn <= knot_lo[c] + wp.float64(1.0e-9) and dk < F64_0) or (kn >= knot_hi[c] - wp.float64(1.0e-9) and dk > F64_0):
            more = more | (1 << (11 + c))
    return more


@wp.kernel
def bendfit_solve(
    A: wp.array3d(dtype=wp.float64),
    g: wp.array2d(dtype=wp.float64),
    theta: wp.array2d(dtype=wp.float64),
    held_bits: int,
    knot_lo: wp.vec2d,
    knot_hi: wp.vec2d,
    frame: wp.array(dtype=wp.mat33d),
    fd_h: wp.array(dtype=wp.float64),
    fused: int,
    delta: wp.array2d(dtype=wp.float64),
    cand: wp.array2d(dtype=wp.float64),
    cand_base: wp.array2d(dtype=wp.mat33d),
    cand_plane: wp.array2d(dtype=wp.vec2d),
    lanes: int,
):
    """Per candidate: the damped step over the free unknowns; a knot at its bound stepping outward
    is held and the step solved again without it; the trial (knots clamped, non-finite entries
    kept from the current parameters) and its section base. ``lanes``: 1 (CPU) a thread per
    candidate; CUDA a block of 16 per candidate, :func:`solve_free_lanes` (the same bits)."""
    tid = wp.tid()
    k = tid // lanes
    held = held_bits
    # the same hold gives the same step: solve again only when it changed
    if lanes > 1:
        lane = tid - k * lanes
        step = solve_free_lanes(A, g, k, held, lane)
        more = knot_holds(theta, k, step[11], step[12], knot_lo, knot_hi, held)
        if more != held:  # uniform over the block: every lane has the step
            step = solve_free_lanes(A, g, k, more, lane)
        if lane != 0:
            return
        for i in range(N_PARAMS):
            delta[k, i] = step[i]
    else:
        solve_free(A, g, k, held, delta)
        more = knot_holds(theta, k, delta[k, 11], delta[k, 12], knot_lo, knot_hi, held)
        if more != held:
            solve_free(A, g, k, more, delta)
    for j in range(14):
        t = theta[k, j]
        v = t + delta[k, j]
        if j == 11 or j == 12:
            if wp.isnan(v):
                v = t
            else:
                v = wp.min(wp.max(v, knot_lo[j - 11]), knot_hi[j - 11])
        elif not wp.isfinite(v):
            v = t
        cand[k, j] = v
    if fused == 0:  # CUDA: the trial's tangents compute them
        cand_base[k, 0] = set_base(cand, k, 0, fd_h, frame[0])
        cand_plane[k, 0] = set_plane(cand, k, 0, fd_h)


@wp.func
def cost_total(data: wp.float64, ext: wp.float64, theta: wp.array2d(dtype=wp.float64), k: int, sc: wp.float64,
               prior_w: wp.array(dtype=wp.float64), prior_mean: wp.array(dtype=wp.float64)):
    """The robust cost from its sums: rho over the points (``data``) times the scale squared, plus
    the squared extra rows (``ext``) and the knots' prior of candidate k."""
    pr = F64_0
    for j in range(14):
        d = theta[k, j] - prior_mean[j]
        pr += prior_w[j] * d * d
    return data * (sc * sc) + ext + pr


@wp.func
def robust_cost(
    r: wp.array2d(dtype=wp.vec3d),
    extra: wp.array3d(dtype=wp.float64),
    theta: wp.array2d(dtype=wp.float64),
    k: int,
    valid: wp.array(dtype=wp.int32),
    n_points: int,
    n_rows: int,
    n_energy: int,
    sc: wp.float64,
    ls: int,
    tukey_c: wp.float64,
    prior_w: wp.array(dtype=wp.float64),
    prior_mean: wp.array(dtype=wp.float64),
):
    """Robust cost of candidate k: sum of rho over the valid points times the scale squared, plus
    the squared extra rows (energy rows at the scale) and the knots' prior."""
    data = F64_0
    for j in range(n_points):
        if valid[j] != 0:
            data += robust_rho(wp.length(r[k, j]), sc, ls, tukey_c)
    ext = F64_0
    for rr in range(n_rows):
        e = extra[k, 0, rr] * extra_factor(rr, n_energy, sc)
        ext += e * e
    return cost_total(data, ext, theta, k, sc, prior_w, prior_mean)


@wp.kernel
def bendfit_candidate_cost(
    theta: wp.array2d(dtype=wp.float64),
    n_candidates: int,
    r0: wp.array2d(dtype=wp.vec3d),
    extra: wp.array3d(dtype=wp.float64),
    scale: wp.array(dtype=wp.float64),
    valid: wp.array(dtype=wp.int32),
    n_points: int,
    n_rows: int,
    n_energy: int,
    tukey_c: wp.float64,
    prior_w: wp.array(dtype=wp.float64),
    prior_mean: wp.array(dtype=wp.float64),
    cost: wp.array(dtype=wp.float64),
):
    """Robust cost of candidate k at the candidates' smallest scale (Tukey)."""
    k = wp.tid()
    common = scale[0]
    for m in range(1, n_candidates):
        common = wp.min(common, scale[m])
    cost[k] = robust_cost(r0, extra, theta, k, valid, n_points, n_rows, n_energy, common, 0, tukey_c, prior_w,
                          prior_mean)


@wp.kernel
def bendfit_accept(
    r0: wp.array2d(dtype=wp.vec3d),
    extra: wp.array3d(dtype=wp.float64),
    trial_r: wp.array2d(dtype=wp.vec3d),
    trial_extra: wp.array3d(dtype=wp.float64),
    cand: wp.array2d(dtype=wp.float64),
    scale: wp.array(dtype=wp.float64),
    valid: wp.array(dtype=wp.int32),
    n_points: int,
    n_rows: int,
    n_energy: int,
    ls: int,
    tukey_c: wp.float64,
    prior_w: wp.array(dtype=wp.float64),
    prior_mean: wp.array(dtype=wp.float64),
    lanes: int,
    theta: wp.array2d(dtype=wp.float64),
    lam: wp.array(dtype=wp.float64),
    taken: wp.array(dtype=wp.float64),
):
    """The trial replaces the parameters if it does not raise the robust cost (damping x 0.3,
    floored at 1e-7), else the damping grows x 10. One block of ``lanes`` threads per candidate
    (``block_dim = lanes``): lane ``l`` sums points and extra rows ``l, l + lanes, ...`` of both
    costs, a tile sum adds the lanes (one thread per candidate took 41 us a launch on the H100);
    ``lanes = 1``: :func:`robust_cost`'s sums in its order."""
    tid = wp.tid()
    k = tid // lanes
    lane = tid - k * lanes
    sc = scale[k]
    d0 = F64_0
    d1 = F64_0
    for j in range(lane, n_points, lanes):
        if valid[j] != 0:
            d0 += robust_rho(wp.length(r0[k, j]), sc, ls, tukey_c)
            d1 += robust_rho(wp.length(trial_r[k, j]), sc, ls, tukey_c)
    e0 = F64_0
    e1 = F64_0
    for rr in range(lane, n_rows, lanes):
        f = extra_factor(rr, n_energy, sc)
        x0 = extra[k, 0, rr] * f
        x1 = trial_extra[k, 0, rr] * f
        e0 += x0 * x0
        e1 += x1 * x1
    if lanes > 1:
        s = wp.tile_sum(wp.tile(wp.vec4d(d0, d1, e0, e1), preserve_type=True))[0]
        d0 = s[0]
        d1 = s[1]
        e0 = s[2]
        e1 = s[3]
    if lane != 0:
        return
    c0 = cost_total(d0, e0, theta, k, sc, prior_w, prior_mean)
    c1 = cost_total(d1, e1, cand, k, sc, prior_w, prior_mean)
    if c1 <= c0:
        for j in range(14):
            theta[k, j] = cand[k, j]
        lam[k] = wp.max(lam[k] * wp.float64(0.3), wp.float64(1.0e-7))
        taken[k] = taken[k] + F64_1
    else:
        lam[k] = lam[k] * wp.float64(10.0)


@wp.kernel
def bendfit_to_plane(theta: wp.array2d(dtype=wp.float64)):
    """Candidates turned planar: the bend plane is the one of the two components' net turn, the
    in-plane curvature their projection on it."""
    k = wp.tid()
    u1 = theta[k, 5] + wp.float64(0.1) * theta[k, 6]
    u2 = theta[k, 8] + wp.float64(0.1) * theta[k, 9]
    gamma = wp.atan2(u2, u1)
    c = wp.cos(gamma)
    s = wp.sin(gamma)
    for j in range(3):
        theta[k, 5 + j] = c * theta[k, 5 + j] + s * theta[k, 8 + j]
        theta[k, 8 + j] = F64_0
    theta[k, 13] = theta[k, 13] + gamma


@wp.kernel
def bendfit_select(
    theta: wp.array2d(dtype=wp.float64),
    n_candidates: int,
    grid: wp.array(dtype=wp.float64),
    damping: wp.float64,
    cost: wp.array(dtype=wp.float64),
    best_theta: wp.array2d(dtype=wp.float64),
    lam: wp.array(dtype=wp.float64),
    taken: wp.array(dtype=wp.float64),
):
    """The best candidate by robust cost (:func:`bendfit_candidate_cost`), its knot refined by a
    parabola through its neighbours' costs; the start of the refinement (one thread)."""
    K = n_candidates
    best = int(0)
    for k in range(1, K):
        if cost[k] < cost[best]:
            best = k
    i = wp.clamp(best, 1, K - 2)
    cm = cost[i - 1]
    c0 = cost[i]
    cp = cost[i + 1]
    h = grid[1] - grid[0]
    curv = cp - wp.float64(2.0) * c0 + cm
    shift = F64_0
    if curv > F64_0:
        shift = F64_HALF * h * (cm - cp) / wp.max(curv, wp.float64(1.0e-30))
    shift = wp.clamp(shift, -h, h)
    for j in range(14):
        best_theta[0, j] = theta[best, j]
    if best == i:
        best_theta[0, 12] = grid[i] + shift
    lam[0] = damping
    taken[0] = F64_0


@wp.kernel
def bendfit_finish(
    theta: wp.array2d(dtype=wp.float64),
    frame_work: wp.array(dtype=wp.mat33d),
    points: wp.array3d(dtype=wp.vec3d),
    tangents: wp.array3d(dtype=wp.vec3d),
    n_samples: int,
    s_table: wp.array(dtype=wp.float64),
    r0: wp.array2d(dtype=wp.vec3d),
    mag: wp.array2d(dtype=wp.float64),
    s_foot: wp.array2d(dtype=wp.float64),
    scale: wp.array(dtype=wp.float64),
    x: wp.array(dtype=wp.vec3d),
    valid: wp.array(dtype=wp.int32),
    n_points: int,
    state_i: wp.array(dtype=wp.int32),
    anchors: wp.array(dtype=wp.vec3d),
    tukey_c: wp.float64,
    min_bins: int,
    reference_m: wp.float64,
    taken: wp.array(dtype=wp.float64),
    out_params: wp.array(dtype=wp.float64),
    out_frame: wp.array(dtype=wp.mat33d),
    out_points: wp.array(dtype=wp.vec3d),
    out_tangents: wp.array(dtype=wp.vec3d),
    out_s_range: wp.array(dtype=wp.float32),
    out_quality: wp.array(dtype=wp.float32),
    out_polyline: wp.array(dtype=wp.vec3),
    out_valid: wp.array(dtype=wp.int32),
    out_weights: wp.array(dtype=wp.float32),
    prev_anchors: wp.array(dtype=wp.vec3d),
    prev_ok: wp.array(dtype=wp.int32),
):
    """The fit's outputs (thread i: table row i, polyline row i; thread 0 also the parameters,
    quality and the warm start's state)."""
    i = wp.tid()
    if i < n_samples:
        out_points[i] = points[0, 0, i]
        out_tangents[i] = tangents[0, 0, i]
    sc = scale[0]
    if i < n_points:
        p = x[i]
        out_polyline[i] = wp.vec3(wp.float32(p[0]), wp.float32(p[1]), wp.float32(p[2]))
        out_valid[i] = valid[i]
        w = F64_0
        if valid[i] != 0:
            w = robust_weight(mag[0, i], sc, 0, tukey_c)
        out_weights[i] = wp.float32(w)
    if i != 0:
        return
    n_in = int(0)
    ss = F64_0
    s_lo = wp.float64(wp.inf)
    s_hi = wp.float64(-wp.inf)
    for j in range(n_points):
        if valid[j] != 0:
            if robust_weight(mag[0, j], sc, 0, tukey_c) > F64_0:
                n_in += 1
                rj = r0[0, j]
                ss += wp.dot(rj, rj)
                s_lo = wp.min(s_lo, s_foot[0, j])
                s_hi = wp.max(s_hi, s_foot[0, j])
    rms = wp.sqrt(ss / wp.float64(wp.max(n_in, 1)))
    finite = int(1)
    for j in range(14):
        out_params[j] = theta[0, j]
        if not wp.isfinite(theta[0, j]):
            finite = 0
    st = theta[0, 11]
    sb = theta[0, 12]
    kmax = F64_0
    for m in range(n_samples):
        s = s_table[m]
        k1 = curvature_at(s, st, sb, theta[0, 5], theta[0, 6], theta[0, 7], reference_m)
        k2 = curvature_at(s, st, sb, theta[0, 8], theta[0, 9], theta[0, 10], reference_m)
        kmax = wp.max(kmax, wp.sqrt(k1 * k1 + k2 * k2))
    nv = state_i[SI_NVALID]
    ok = int(0)
    if nv >= min_bins and n_in >= min_bins and finite != 0 and wp.isfinite(rms):
        ok = 1
    out_frame[0] = frame_work[0]
    out_s_range[0] = wp.float32(s_lo)
    out_s_range[1] = wp.float32(s_hi)
    out_quality[0] = wp.float32(ok)
    out_quality[1] = wp.float32(rms)
    out_quality[2] = wp.float32(wp.float64(n_in) / wp.float64(wp.max(nv, 1)))
    out_quality[3] = wp.float32(sc)
    out_quality[4] = wp.float32(nv)
    out_quality[5] = wp.float32(st)
    out_quality[6] = wp.float32(sb)
    out_quality[7] = wp.float32(kmax)
    out_quality[8] = wp.float32(taken[0])
    prev_anchors[0] = anchors[0]
    prev_anchors[1] = anchors[1]
    prev_ok[0] = ok
