"""Warp kernels of issue 5: proximity pruning, the L1-medial skeleton, the shaft polyline and the
robust quadratic bend curve (orchestration in ``stickwarp.skeleton`` and ``stickwarp.curve``).

All kernels live in this one module so that Warp compiles them as a single module (cheap on a cold
kernel cache). Conventions: points are ``wp.vec3`` (float32, metres); per-frame scalars that later
kernels read live in small device arrays (``state_i`` / ``state_f``) so that no value has to come
back to the host inside the frame (the work is capturable in a CUDA graph); the ``SI_*`` / ``SF_*`` constants name
their slots.
"""

from __future__ import annotations

import warp as wp

# state_i (int32)
SI_COUNT = wp.constant(0)  # input points (kept by the mask) of this frame
SI_NSAMPLES = wp.constant(1)  # samples in use, min(I, count)
SI_ITER = wp.constant(2)  # iterations of the current stage
SI_TOTAL_ITER = wp.constant(3)  # iterations over all stages
SI_NMOVING = wp.constant(4)  # samples still free (not branch points) in the current stage
SI_NMOVING_NEXT = wp.constant(5)  # counted at the end of a stage for the next one
SI_STAGES = wp.constant(6)  # stages run
SI_NBRANCH = wp.constant(7)  # samples fixed as branch points
SI_SIZE = 8

# state_f (float32)
SF_H = wp.constant(0)  # current support radius h, metres
SF_H0 = wp.constant(1)  # initial support radius h0, metres
SF_DBB = wp.constant(2)  # bounding-box diagonal of the input, metres
# slot 3: free (it held the iteration's summed moves, now summed by l1_commit from moves[])
SF_MEAN_MOVE = wp.constant(4)  # mean move of the last iteration, metres
SF_LO = wp.constant(5)  # bounding box min (5, 6, 7) and max (8, 9, 10)
SF_HI = wp.constant(8)
SF_SIZE = 12

BIG = wp.constant(3.0e38)
vec8 = wp.types.vector(length=8, dtype=float)


# --------------------------------------------------------------------------------------------
# Proximity pruning (thesis 4.4.1) and re-centring of the kept points onto the template's axis
# --------------------------------------------------------------------------------------------


@wp.kernel
def template_normals_gather(
    vertices: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.int32, ndim=2),
    vertex_face_start: wp.array(dtype=wp.int32),
    vertex_faces: wp.array(dtype=wp.int32),
    normals: wp.array(dtype=wp.vec3),
):
    """Per vertex, the area-weighted normals of its faces (``vertex_faces[vertex_face_start[v]:
    vertex_face_start[v + 1]]``, in increasing face order) summed in that order: the same sum on
    every run and device layout (float atomics from the faces summed in the order the threads
    ran: on CUDA the re-centred points differed in their last bits between two runs)."""
    v = wp.tid()
    n = wp.vec3(0.0)
    for k in range(vertex_face_start[v], vertex_face_start[v + 1]):
        f = vertex_faces[k]
        a = faces[f, 0]
        n += wp.cross(vertices[faces[f, 1]] - vertices[a], vertices[faces[f, 2]] - vertices[a])
    normals[v] = n


@wp.kernel
def template_axis_shift(
    normals: wp.array(dtype=wp.vec3),
    support: wp.array(dtype=float),
    shift: wp.array(dtype=wp.vec3),
):
    """Per vertex, the move that takes a surface point at this vertex to the shaft's axis plane:
    ``-support * n`` (``support`` = distance of the vertex's tangent plane from the axis, rest frame)."""
    v = wp.tid()
    n = normals[v]
    ln = wp.length(n)
    if ln > 0.0:
        shift[v] = -support[v] / ln * n
    else:
        shift[v] = wp.vec3(0.0)


@wp.kernel
def prune_proximity(
    points: wp.array(dtype=wp.vec3),
    n_points: wp.array(dtype=wp.int32),
    grid: wp.uint64,
    vertices: wp.array(dtype=wp.vec3),
    radius: float,
    keep: wp.array(dtype=wp.int32),
    counters: wp.array(dtype=wp.int32),
):
    """Keeps point j when some template vertex lies within ``radius`` (|p - v| <= radius, exact).
    Points j >= n_points[0] (padding) are dropped; counters[0] counts the kept points."""
    j = wp.tid()
    keep[j] = 0
    if j >= n_points[0]:
        return
    p = points[j]
    r2 = radius * radius
    query = wp.hash_grid_query(grid, p, radius)
    v = int(0)
    while wp.hash_grid_query_next(query, v):
        if wp.length_sq(p - vertices[v]) <= r2:
            keep[j] = 1
            wp.atomic_add(counters, 0, 1)
            return


@wp.func
def facing_candidate(
    p: wp.vec3, v: int, vertices: wp.array(dtype=wp.vec3), normals: wp.array(dtype=wp.vec3), best: float, best_v: int,
    view: wp.vec4, station: wp.array(dtype=wp.int32), shaft_only: int,
) -> wp.bool:
    """Whether vertex ``v`` is nearer ``p`` than ``(best, best_v)`` (squared distance, index; -1:
    none, ``best`` the squared radius, which counts as within; equal distances: the lower index),
    faces the viewer (view = (origin, normal sign); w = 0: any vertex) and, with ``shaft_only``, is a
    shaft vertex (station >= 0)."""
    d2 = wp.length_sq(p - vertices[v])
    if d2 > best or (d2 == best and best_v >= 0 and v > best_v):
        return False
    if shaft_only != 0 and station[v] < 0:
        return False
    origin = wp.vec3(view[0], view[1], view[2])
    return view[3] == 0.0 or view[3] * wp.dot(normals[v], origin - vertices[v]) > 0.0


@wp.func
def nearest_facing_vertex(
    grid: wp.uint64, p: wp.vec3, vertices: wp.array(dtype=wp.vec3), normals: wp.array(dtype=wp.vec3),
    radius: float, view: wp.vec4, station: wp.array(dtype=wp.int32), shaft_only: int,
):
    """Nearest vertex within ``radius`` that faces the viewer (view = (origin, normal sign); w = 0:
    any vertex), optionally only shaft vertices (station >= 0); -1 if none. Equal distances: the
    lower index (whatever order the grid gives the candidates in)."""
    best = radius * radius
    best_v = int(-1)
    query = wp.hash_grid_query(grid, p, radius)
    v = int(0)
    while wp.hash_grid_query_next(query, v):
        if facing_candidate(p, v, vertices, normals, best, best_v, view, station, shaft_only):
            best = wp.length_sq(p - vertices[v])
            best_v = v
    return best_v


@wp.kernel
def register_accumulate(
    points: wp.array(dtype=wp.vec3),
    keep: wp.array(dtype=wp.int32),
    grid: wp.uint64,
    vertices: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    station: wp.array(dtype=wp.int32),
    view: wp.array(dtype=wp.vec4),
    radius: float,
    cap: float,
    st_a: wp.array(dtype=wp.mat33),
    st_g: wp.array(dtype=wp.vec3),
):
    """Point-to-plane residuals of the kept points against the nearest camera-facing shaft vertex,
    summed per station: A += n n^T, g += r n (|r| < cap)."""
    j = wp.tid()
    if keep[j] == 0:
        return
    p = points[j]
    k = nearest_facing_vertex(grid, p, vertices, normals, radius, view[0], station, 1)
    if k < 0:
        return
    n = wp.normalize(normals[k])
    r = wp.dot(p - vertices[k], n)
    if wp.abs(r) < cap:
        b = station[k]
        wp.atomic_add(st_a, b, wp.outer(n, n))
        wp.atomic_add(st_g, b, r * n)


@wp.kernel
def register_solve(st_a: wp.array(dtype=wp.mat33), st_g: wp.array(dtype=wp.vec3), damping: float,
                   st_t: wp.array(dtype=wp.vec3)):
    """Per station, the damped least-squares translation (A + damping I)^-1 g, A and g summed over
    the station and its two neighbours (a smooth correction along the shaft)."""
    b = wp.tid()
    ns = st_a.shape[0]
    a = wp.mat33(0.0)
    g = wp.vec3(0.0)
    for d in range(-1, 2):
        c = b + d
        if c >= 0 and c < ns:
            a += st_a[c]
            g += st_g[c]
    a += damping * wp.identity(n=3, dtype=float)
    st_t[b] = wp.inverse(a) * g


@wp.kernel
def register_apply(station_all: wp.array(dtype=wp.int32), st_t: wp.array(dtype=wp.vec3), corrected: wp.array(dtype=wp.vec3)):
    """Moves every template vertex by its station's translation (in place: the iterations add up)."""
    v = wp.tid()
    corrected[v] = corrected[v] + st_t[station_all[v]]


@wp.kernel
def recentre_points(
    points: wp.array(dtype=wp.vec3),
    keep: wp.array(dtype=wp.int32),
    grid: wp.uint64,
    vertices: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    shift: wp.array(dtype=wp.vec3),
    station: wp.array(dtype=wp.int32),
    recentre_radius: float,
    view: wp.array(dtype=wp.vec4),
    gate: int,
    skeleton_input: wp.array(dtype=wp.int32),
    recentred: wp.array(dtype=wp.vec3),
    counters: wp.array(dtype=wp.int32),
):
    """``recentred[j]``: kept point p moved by the axis shift of the nearest camera-facing vertex
    within ``recentre_radius`` (of the registered template), else p; ``skeleton_input[j]``: kept,
    and re-centred or ``gate`` off (counters[1] counts them)."""
    j = wp.tid()
    p = points[j]
    recentred[j] = p
    skeleton_input[j] = 0
    if keep[j] == 0:
        return
    k = int(-1)
    if recentre_radius > 0.0:
        k = nearest_facing_vertex(grid, p, vertices, normals, recentre_radius, view[0], station, 0)
    if k >= 0:
        recentred[j] = p + shift[k]
    if k >= 0 or gate == 0:
        skeleton_input[j] = 1
        wp.atomic_add(counters, 1, 1)


@wp.kernel
def section_offsets(
    vertices: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    ring_start: wp.array(dtype=wp.int32),
    ring_vertices: wp.array(dtype=wp.int32),
    view: wp.array(dtype=wp.vec4),
    iterations: int,
    offsets: wp.array(dtype=wp.vec3),
):
    """Per shaft ring (one section station of the template): ring centroid (the axis) minus the
    geometric median of the ring's vertices weighted by their area seen from the viewer
    (|n| max(0, cos)), by Weiszfeld's iteration. A cloud point moved by it has, on average, the
    L1-median offset of the visible surface removed, whatever the template's position error."""
    r = wp.tid()
    a = ring_start[r]
    b = ring_start[r + 1]
    vw = view[0]
    origin = wp.vec3(vw[0], vw[1], vw[2])
    c = wp.vec3(0.0)
    sw = float(0.0)
    xw = wp.vec3(0.0)
    for i in range(a, b):
        k = ring_vertices[i]
        v = vertices[k]
        c += v
        n = normals[k]
        w = wp.length(n)
        if vw[3] != 0.0:
            w = wp.max(0.0, vw[3] * wp.dot(n, wp.normalize(origin - v)))
        sw += w
        xw += w * v
    c = c / float(wp.max(b - a, 1))
    if sw <= 0.0:
        offsets[r] = wp.vec3(0.0)
        return
    x = xw / sw
    for it in range(iterations):
        num = wp.vec3(0.0)
        den = float(0.0)
        for i in range(a, b):
            k = ring_vertices[i]
            v = vertices[k]
            n = normals[k]
            w = wp.length(n)
            if vw[3] != 0.0:
                w = wp.max(0.0, vw[3] * wp.dot(n, wp.normalize(origin - v)))
            q = w / wp.max(wp.length(v - x), 1.0e-6)
            num += q * v
            den += q
        x = num / den
    offsets[r] = c - x


@wp.kernel
def recentre_section(
    points: wp.array(dtype=wp.vec3),
    keep: wp.array(dtype=wp.int32),
    grid: wp.uint64,
    vertices: wp.array(dtype=wp.vec3),
    ring_of: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.vec3),
    recentre_radius: float,
    gate: int,
    skeleton_input: wp.array(dtype=wp.int32),
    recentred: wp.array(dtype=wp.vec3),
    counters: wp.array(dtype=wp.int32),
):
    """``recentred[j]``: kept point p moved by the section offset of its nearest vertex's ring (when
    that vertex is within ``recentre_radius`` and on the shaft), else p; ``skeleton_input`` as in
    :func:`recentre_points`."""
    j = wp.tid()
    p = points[j]
    recentred[j] = p
    skeleton_input[j] = 0
    if keep[j] == 0:
        return
    best = recentre_radius * recentre_radius
    best_v = int(-1)
    if recentre_radius > 0.0:
        query = wp.hash_grid_query(grid, p, recentre_radius)
        v = int(0)
        while wp.hash_grid_query_next(query, v):
            d2 = wp.length_sq(p - vertices[v])
            if d2 <= best:
                best = d2
                best_v = v
    if best_v >= 0:
        ring = ring_of[best_v]
        if ring >= 0:
            recentred[j] = p + offsets[ring]
    if best_v >= 0 or gate == 0:
        skeleton_input[j] = 1
        wp.atomic_add(counters, 1, 1)


# --------------------------------------------------------------------------------------------
# L1-medial skeleton (Huang et al. 2013)
# --------------------------------------------------------------------------------------------


@wp.kernel
def l1_reset(state_i: wp.array(dtype=wp.int32), state_f: wp.array(dtype=float)):
    """Zeroes the counters and opens the bounding box before :func:`l1_keys`."""
    state_i[SI_COUNT] = 0
    for c in range(3):
        state_f[SF_LO + c] = BIG
        state_f[SF_HI + c] = -BIG


@wp.kernel
def l1_keys(
    points: wp.array(dtype=wp.vec3),
    mask: wp.array(dtype=wp.int32),
    axis: wp.array(dtype=wp.vec3),
    keys: wp.array(dtype=float),
    values: wp.array(dtype=wp.int32),
    state_i: wp.array(dtype=wp.int32),
    state_f: wp.array(dtype=float),
):
    """Sweep key (projection on the sweep axis) of every input point, +BIG for masked-out points
    (they sort to the end); counts the input and takes its bounding box (order-free atomics)."""
    j = wp.tid()
    values[j] = j
    if mask[j] != 0:
        p = points[j]
        keys[j] = wp.dot(p, axis[0])
        wp.atomic_add(state_i, SI_COUNT, 1)
        for c in range(3):
            wp.atomic_min(state_f, SF_LO + c, p[c])
            wp.atomic_max(state_f, SF_HI + c, p[c])
    else:
        keys[j] = BIG


@wp.kernel
def l1_gather(points: wp.array(dtype=wp.vec3), values: wp.array(dtype=wp.int32), sorted_points: wp.array(dtype=wp.vec3)):
    k = wp.tid()
    sorted_points[k] = points[values[k]]


@wp.kernel
def l1_params(
    state_i: wp.array(dtype=wp.int32),
    state_f: wp.array(dtype=float),
    n_samples_max: int,
    h0_override: float,
    h0_max: float,
    min_points: int,
    cond: wp.array(dtype=wp.int32),
):
    """h0 = 2 d_bb / cbrt(|J|) (Huang et al. 2013, section 4.2), the sample count and the first
    stage's loop condition."""
    n = state_i[SI_COUNT]
    lo = wp.vec3(state_f[SF_LO], state_f[SF_LO + 1], state_f[SF_LO + 2])
    hi = wp.vec3(state_f[SF_HI], state_f[SF_HI + 1], state_f[SF_HI + 2])
    dbb = float(0.0)
    h0 = float(0.0)
    if n > 0:
        dbb = wp.length(hi - lo)
        h0 = 2.0 * dbb / wp.pow(float(n), 1.0 / 3.0)
    if h0_max > 0.0:
        h0 = wp.min(h0, h0_max)
    if h0_override > 0.0:
        h0 = h0_override
    state_f[SF_DBB] = dbb
    state_f[SF_H0] = h0
    state_f[SF_H] = h0
    state_f[SF_MEAN_MOVE] = 0.0
    ns = wp.min(n_samples_max, n)
    if n < min_points:
        ns = 0
    state_i[SI_NSAMPLES] = ns
    state_i[SI_ITER] = 0
    state_i[SI_TOTAL_ITER] = 0
    state_i[SI_NMOVING] = ns
    state_i[SI_NMOVING_NEXT] = 0
    state_i[SI_STAGES] = 0
    state_i[SI_NBRANCH] = 0
    if ns > 0 and h0 > 0.0:
        cond[0] = 1
    else:
        cond[0] = 0


@wp.kernel
def l1_init_samples(
    sorted_points: wp.array(dtype=wp.vec3),
    jitter: wp.array(dtype=float),
    state_i: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    x_init: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
    fixed: wp.array(dtype=wp.int32),
    sigma: wp.array(dtype=float),
):
    """Sample k takes the input point at sweep rank floor((k + u_k) n / I) (a stratified random
    subset along the sweep order; u_k is the shot's fixed jitter in [0, 1))."""
    k = wp.tid()
    ns = state_i[SI_NSAMPLES]
    n = state_i[SI_COUNT]
    fixed[k] = 0
    sigma[k] = 0.0
    if k < ns:
        idx = int(wp.floor((float(k) + jitter[k]) * float(n) / float(ns)))
        idx = wp.clamp(idx, 0, n - 1)
        x[k] = sorted_points[idx]
        active[k] = 1
    else:
        x[k] = wp.vec3(0.0)
        active[k] = 0
    x_init[k] = x[k]


@wp.func
def lower_bound(keys: wp.array(dtype=float), n: int, value: float):
    lo = int(0)
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[mid] < value:
            lo = mid + 1
        else:
            hi = mid
    return lo


@wp.func
def directionality(cov: wp.mat33):
    """sigma = lambda_max / (lambda_0 + lambda_1 + lambda_2) (Huang et al. 2013, eq. 2); 0 without neighbours."""
    tr = cov[0, 0] + cov[1, 1] + cov[2, 2]
    s = float(0.0)
    if tr > 0.0:
        qm, d = wp.eig3(cov)
        lmax = wp.max(wp.max(d[0], d[1]), d[2])
        s = lmax / (d[0] + d[1] + d[2])
    return s


#: samples per block of :func:`l1_sample_bounds` (the repulsion's skip test on the CPU)
L1_BOUND_BLOCK = wp.constant(32)


@wp.kernel
def l1_sample_bounds(x: wp.array(dtype=wp.vec3), axis: wp.array(dtype=wp.vec3), state_i: wp.array(dtype=wp.int32),
                     bounds: wp.array(dtype=wp.vec2)):
    """Block b's smallest and largest key ``x_k . axis`` over its samples ``32 b .. 32 b + 31`` (of
    the ``SI_NSAMPLES`` in use; an empty block gets an empty range): :func:`l1_step` skips a block
    whose range lies beyond ``h`` of a sample's key, as its samples lie beyond ``h`` of it."""
    b = wp.tid()
    ns = state_i[SI_NSAMPLES]
    lo = float(1.0e30)
    hi = float(-1.0e30)
    for k in range(b * L1_BOUND_BLOCK, wp.min(b * L1_BOUND_BLOCK + L1_BOUND_BLOCK, ns)):
        t = wp.dot(x[k], axis[0])
        lo = wp.min(lo, t)
        hi = wp.max(hi, t)
    bounds[b] = wp.vec2(lo, hi)


@wp.func
def l1_repulsion(xi: wp.vec3, xk: wp.vec3, h2: float, md2: float, inv: float, sb: float, sx: wp.vec3, cov: wp.mat33):
    """One sample's part of the repulsion sums of :func:`l1_step` (nothing beyond ``h`` or within
    ``min_dist``)."""
    d = xi - xk
    r2 = wp.dot(d, d)
    if r2 < h2 and r2 > md2:
        th = wp.exp(-r2 * inv)
        beta = th / r2
        sb += beta
        sx += beta * d
        cov += th * wp.outer(d, d)
    return sb, sx, cov


@wp.kernel
def l1_step(
    x: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
    fixed: wp.array(dtype=wp.int32),
    q: wp.array(dtype=wp.vec3),
    qkeys: wp.array(dtype=float),
    axis: wp.array(dtype=wp.vec3),
    state_i: wp.array(dtype=wp.int32),
    state_f: wp.array(dtype=float),
    lanes: int,
    min_dist: float,
    mu: float,
    bounds: wp.array(dtype=wp.vec2),
    x_new: wp.array(dtype=wp.vec3),
    sigma: wp.array(dtype=float),
    moves: wp.array(dtype=float),
):
    """The fixed-point step of sample i (Huang et al. 2013, eq. 4):
    x_i <- sum_j q_j alpha_ij / sum_j alpha_ij + mu sigma_i sum_i' (x_i - x_i') beta_ii' / sum_i' beta_ii',
    the first term written as x_i + sum_j alpha_ij (q_j - x_i) / sum_j alpha_ij (same value, better rounding),
    from the sums over its neighbours within h: attraction sum_j alpha_ij (q_j - x_i), sum_j alpha_ij;
    repulsion sum_i' beta_ii' (x_i - x_i'), sum_i' beta_ii'; weighted covariance
    sum_i' theta_ii' (x_i - x_i')(x_i - x_i')^T (sigma_i, eq. 2).

    A block of ``lanes`` threads per sample (CUDA; 1 on the CPU): lane ``l`` takes every
    ``lanes``-th neighbour from its ``l``-th, tile sums join the lanes' sums, lane 0 steps. (The
    lanes' partial sums went through memory to a second kernel before: 1.4 ms of the H200's 5 ms
    stage, 2026-12-21.) With one lane the repulsion skips the blocks of 32 samples whose keys
    (:func:`l1_sample_bounds`) lie beyond ``h`` of the sample's: the same sums in the same order (a
    skipped sample adds nothing); on the 2-core CPU skeleton.l1 189 -> 168 ms, the pipeline's
    skeleton stage 32-36 -> 28-29 ms (2026-12-25)."""
    tid = wp.tid()
    i = tid / lanes
    lane = tid - i * lanes
    sq = wp.vec3(0.0)
    sa = float(0.0)
    sx = wp.vec3(0.0)
    sb = float(0.0)
    cov = wp.mat33(0.0)
    xi = x[i]
    moving = active[i] != 0 and fixed[i] == 0
    if moving:
        h = state_f[SF_H]
        h2 = h * h
        inv = 4.0 / h2  # theta(r) = exp(-r^2 / (h/2)^2)
        md2 = min_dist * min_dist
        n = state_i[SI_COUNT]
        ns = state_i[SI_NSAMPLES]
        t = wp.dot(xi, axis[0])
        pad = h * 1.0e-3 + 1.0e-6  # keys are rounded; the distance test below is exact
        lo = lower_bound(qkeys, n, t - h - pad)
        hi = lower_bound(qkeys, n, t + h + pad)
        j = lo + lane
        while j < hi:
            d = q[j] - xi
            r2 = wp.dot(d, d)
            if r2 < h2 and r2 > md2:
                r = wp.sqrt(r2)
                alpha = wp.exp(-r2 * inv) / r
                sa += alpha
                sq += alpha * d
            j += lanes
        if lanes == 1:
            for blk in range((ns + L1_BOUND_BLOCK - 1) / L1_BOUND_BLOCK):
                bb = bounds[blk]
                if bb[1] >= t - h - pad and bb[0] <= t + h + pad:
                    for k in range(blk * L1_BOUND_BLOCK, wp.min(blk * L1_BOUND_BLOCK + L1_BOUND_BLOCK, ns)):
                        if k != i:
                            sb, sx, cov = l1_repulsion(xi, x[k], h2, md2, inv, sb, sx, cov)
        else:
            k = lane
            while k < ns:
                if k != i:
                    sb, sx, cov = l1_repulsion(xi, x[k], h2, md2, inv, sb, sx, cov)
                k += lanes
    if lanes > 1:  # every lane of the block gets here: ``moving`` is the sample's
        sq = wp.tile_sum(wp.tile(sq, preserve_type=True))[0]
        sa = wp.tile_sum(wp.tile(sa))[0]
        sx = wp.tile_sum(wp.tile(sx, preserve_type=True))[0]
        sb = wp.tile_sum(wp.tile(sb))[0]
        cov = wp.tile_sum(wp.tile(cov, preserve_type=True))[0]
    if lane != 0:
        return
    if not moving:
        x_new[i] = xi
        moves[i] = 0.0
        return
    s = directionality(cov)
    sigma[i] = s
    xn = xi
    if sa > 0.0:
        xn = xi + sq / sa
    if sb > 0.0:
        xn = xn + (mu * s / sb) * sx
    x_new[i] = xn
    moves[i] = wp.length(xn - xi)  # summed by l1_commit in a fixed order


@wp.kernel
def l1_commit(
    x: wp.array(dtype=wp.vec3),
    x_new: wp.array(dtype=wp.vec3),
    moves: wp.array(dtype=float),
    state_i: wp.array(dtype=wp.int32),
    state_f: wp.array(dtype=float),
    tolerance: float,
    max_iterations: int,
    lanes: int,
    cond: wp.array(dtype=wp.int32),
):
    """x <- x_new; the iteration closed: the mean move (the samples' moves summed in a fixed order:
    one thread in sample order, or the first block's ``lanes`` threads each its stride and a tile
    sum; float atomics summed them in the order the threads ran, and a mean at the tolerance could
    end a stage on one run and not on the next), the stage's loop condition. The launch covers
    at least one block of ``lanes``."""
    i = wp.tid()
    n = x.shape[0]
    if i < n:
        x[i] = x_new[i]
    if i >= lanes:  # not the first block (every thread of it reaches the tile sum)
        return
    total = float(0.0)
    for k in range(i, n, lanes):
        total += moves[k]
    if lanes > 1:
        total = wp.tile_sum(wp.tile(total))[0]
    if i == 0:
        it = state_i[SI_ITER] + 1
        state_i[SI_ITER] = it
        if it == 1:
            state_i[SI_STAGES] = state_i[SI_STAGES] + 1
        state_i[SI_TOTAL_ITER] = state_i[SI_TOTAL_ITER] + 1
        nm = wp.max(state_i[SI_NMOVING], 1)
        mean = total / float(nm)
        state_f[SF_MEAN_MOVE] = mean
        if mean > tolerance and it < max_iterations:
            cond[0] = 1
        else:
            cond[0] = 0


@wp.func
def _insert_nearest(dist: vec8, val: vec8, kk: int, d2: float, v: float):
    """(dist, val) with (d2, v) inserted into the first ``kk`` slots kept in increasing distance
    (after the equal ones already there)."""
    if d2 < dist[kk - 1]:
        m = kk - 1
        while m > 0 and dist[m - 1] > d2:
            dist[m] = dist[m - 1]
            val[m] = val[m - 1]
            m -= 1
        dist[m] = d2
        val[m] = v
    return dist, val


@wp.kernel
def l1_stage_end(
    x: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
    fixed: wp.array(dtype=wp.int32),
    sigma: wp.array(dtype=float),
    state_i: wp.array(dtype=wp.int32),
    knn: int,
    branch_sigma: float,
    lanes: int,
    fixed_next: wp.array(dtype=wp.int32),
    sigma_smooth: wp.array(dtype=float),
):
    """Branch points (section 4.2): sigma averaged over the sample's k nearest free samples
    (itself included); above ``branch_sigma`` the sample becomes a branch point and stays fixed.
    The paper's tracing of candidates along the PCA direction (>= 5 per trace) is not done.

    A block of ``lanes`` threads per sample (CUDA; 1 on the CPU): lane ``l`` keeps the k nearest of
    samples ``l, l + lanes, ...``, the lanes' lists are merged (ties between lanes: in lane order).
    (One thread scanning every
    sample took 170 us a launch on the H200, 2026-12-21.)"""
    tid = wp.tid()
    i = tid / lanes
    lane = tid - i * lanes
    if active[i] == 0 or fixed[i] != 0:
        if lane == 0:
            fixed_next[i] = fixed[i]
        return
    ns = state_i[SI_NSAMPLES]
    xi = x[i]
    # k smallest distances by insertion into a small sorted list (knn <= 8)
    dist = vec8(BIG)
    val = vec8(0.0)
    kk = wp.min(knn, 8)
    for k in range(lane, ns, lanes):
        if active[k] != 0 and fixed[k] == 0:
            dist, val = _insert_nearest(dist, val, kk, wp.length_sq(x[k] - xi), sigma[k])
    if lanes > 1:  # every lane merges (a tile element is read by the whole block), lane 0 writes
        all_dist = wp.tile(dist, preserve_type=True)
        all_val = wp.tile(val, preserve_type=True)
        dist = vec8(BIG)
        val = vec8(0.0)
        for l in range(lanes):
            dl = all_dist[l]
            vl = all_val[l]
            for m in range(kk):
                if dl[m] < BIG:
                    dist, val = _insert_nearest(dist, val, kk, dl[m], vl[m])
    if lane != 0:
        return
    fixed_next[i] = fixed[i]
    total = float(0.0)
    cnt = int(0)
    for m in range(kk):
        if dist[m] < BIG:
            total += val[m]
            cnt += 1
    s = total / float(wp.max(cnt, 1))
    sigma_smooth[i] = s
    if s > branch_sigma:
        fixed_next[i] = 1
        wp.atomic_add(state_i, SI_NBRANCH, 1)
    else:
        wp.atomic_add(state_i, SI_NMOVING_NEXT, 1)


@wp.kernel
def l1_stage_begin(
    fixed: wp.array(dtype=wp.int32),
    fixed_next: wp.array(dtype=wp.int32),
    state_i: wp.array(dtype=wp.int32),
    state_f: wp.array(dtype=float),
    h_step_fraction: float,
    cond: wp.array(dtype=wp.int32),
):
    """Next stage: branch points fixed, h_i = h_{i-1} + step h0 (section 4.2: step 1/2)."""
    i = wp.tid()
    fixed[i] = fixed_next[i]
    if i == 0:
        nm = state_i[SI_NMOVING_NEXT]
        state_i[SI_NMOVING] = nm
        state_i[SI_NMOVING_NEXT] = 0
        state_i[SI_ITER] = 0
        if nm > 0:
            state_f[SF_H] = state_f[SF_H] + h_step_fraction * state_f[SF_H0]
            cond[0] = 1
        else:
            cond[0] = 0


# --------------------------------------------------------------------------------------------
# Shaft polyline (ordered skeleton) and the robust quadratic bend curve
# --------------------------------------------------------------------------------------------


@wp.kernel
def anchor_points(
    vertices: wp.array(dtype=wp.vec3),
    anchor_index: wp.array(dtype=wp.int32, ndim=2),
    anchor_weight: wp.array(dtype=float, ndim=2),
    anchors: wp.array(dtype=wp.vec3),
    axis: wp.array(dtype=wp.vec3),
):
    """World anchors (butt, heel) as fixed affine combinations of template vertices; axis[0] is the
    unit butt -> heel direction."""
    a = wp.tid()
    p = wp.vec3(0.0)
    for k in range(anchor_index.shape[1]):
        p += anchor_weight[a, k] * vertices[anchor_index[a, k]]
    anchors[a] = p
    if a == 0:
        pb = wp.vec3(0.0)
        ph = wp.vec3(0.0)
        for k in range(anchor_index.shape[1]):
            pb += anchor_weight[0, k] * vertices[anchor_index[0, k]]
            ph += anchor_weight[1, k] * vertices[anchor_index[1, k]]
        axis[0] = wp.normalize(ph - pb)


@wp.kernel
def polyline_bins(
    x: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
    fixed: wp.array(dtype=wp.int32),
    anchors: wp.array(dtype=wp.vec3),
    branch_only: int,
    heel_margin: float,
    max_lateral: float,
    n_bins: int,
    sample_bin: wp.array(dtype=wp.int32),
    sample_u: wp.array(dtype=float),
):
    """Orders the shaft's skeleton samples along the butt -> heel chord: each sample's bin b of
    n_bins over u = (x - butt).d / L in [0, (L - heel_margin) / L] (-1: the blade beyond, or far) and
    its u; :func:`polyline_bin_sums` sums the bins."""
    i = wp.tid()
    sample_bin[i] = -1
    sample_u[i] = 0.0
    if active[i] == 0:
        return
    if branch_only != 0 and fixed[i] == 0:
        return
    butt = anchors[0]
    c = anchors[1] - butt
    length = wp.length(c)
    if length <= heel_margin:
        return
    d = c / length
    rel = x[i] - butt
    along = wp.dot(rel, d)
    lateral = wp.length(rel - along * d)
    umax = (length - heel_margin) / length
    u = along / length
    if u < 0.0 or u >= umax or lateral > max_lateral:
        return
    sample_bin[i] = wp.min(int(u / umax * float(n_bins)), n_bins - 1)
    sample_u[i] = u


@wp.kernel
def polyline_bin_sums(
    x: wp.array(dtype=wp.vec3),
    sample_bin: wp.array(dtype=wp.int32),
    sample_u: wp.array(dtype=float),
    anchors: wp.array(dtype=wp.vec3),
    lanes: int,
    bin_sum: wp.array(dtype=wp.vec3),
    bin_u: wp.array(dtype=float),
    bin_count: wp.array(dtype=wp.int32),
    bin_spread: wp.array(dtype=wp.vec2),
):
    """Bin b's sums of positions and chord parameters, its count, and the squared distances of its
    samples to its mean across the chord (the skeleton residual's parts), summed in a fixed order:
    a block of ``lanes`` threads a bin, each its stride of the samples, and tile sums (one thread
    a bin: sample order). Float atomics summed them in the order the threads ran, so two CUDA runs
    parted in the last bits here."""
    t = wp.tid()
    b = t / lanes
    lane = t - b * lanes
    n = x.shape[0]
    s = wp.vec4(0.0)
    cnt = int(0)
    for k in range(lane, n, lanes):
        if sample_bin[k] == b:
            p = x[k]
            s += wp.vec4(p[0], p[1], p[2], sample_u[k])
            cnt += 1
    if lanes > 1:
        s = wp.tile_sum(wp.tile(s, preserve_type=True))[0]
        cnt = wp.tile_sum(wp.tile(cnt))[0]
    total = wp.vec3(s[0], s[1], s[2])
    d = wp.normalize(anchors[1] - anchors[0])
    spread = float(0.0)
    if cnt > 0:
        mean = total / float(cnt)
        for k in range(lane, n, lanes):
            if sample_bin[k] == b:
                dv = x[k] - mean
                dv = dv - wp.dot(dv, d) * d
                spread += wp.length_sq(dv)
    if lanes > 1:
        spread = wp.tile_sum(wp.tile(spread))[0]
    if lane == 0:
        bin_sum[b] = total
        bin_u[b] = s[3]
        bin_count[b] = cnt
        bin_spread[b] = wp.vec2(spread, float(cnt))


@wp.kernel
def polyline_residual(bin_spread: wp.array(dtype=wp.vec2), spread: wp.array(dtype=float)):
    """spread = (sum of squares, count, RMS) over the bins' :func:`polyline_bin_sums` parts, in bin order."""
    total = wp.vec2(0.0)
    for b in range(bin_spread.shape[0]):
        total += bin_spread[b]
    spread[0] = total[0]
    spread[1] = total[1]
    spread[2] = wp.sqrt(total[0] / wp.max(total[1], 1.0))


@wp.func
def poly_eval(a0: wp.vec3, a1: wp.vec3, a2: wp.vec3, a3: wp.vec3, u: float):
    return a0 + u * (a1 + u * (a2 + u * a3))


@wp.func
def poly_d1(a1: wp.vec3, a2: wp.vec3, a3: wp.vec3, u: float):
    return a1 + u * (2.0 * a2 + (3.0 * u) * a3)


@wp.func
def poly_project(a0: wp.vec3, a1: wp.vec3, a2: wp.vec3, a3: wp.vec3, p: wp.vec3, u0: float, steps: int):
    """Curve parameter of p's foot point: Newton on |c(u) - p|^2 from u0."""
    u = u0
    for k in range(steps):
        f = poly_eval(a0, a1, a2, a3, u) - p
        d1 = poly_d1(a1, a2, a3, u)
        d2 = 2.0 * a2 + (6.0 * u) * a3
        g = wp.dot(f, d1)
        hh = wp.dot(d1, d1) + wp.dot(f, d2)
        if hh > 1.0e-12:
            u = u - g / hh
    return u


@wp.func
def basis(u: float, cubic: float):
    """(1, u, u^2, u^3) with the cubic term switched off for a quadratic."""
    return wp.vec4(1.0, u, u * u, cubic * u * u * u)


@wp.func
def bin_weight(count: int, count_weights: int):
    """A bin's prior weight: its sample count (each skeleton sample counts once) or 1."""
    w = float(1.0)
    if count_weights != 0:
        w = float(count)
    return w


@wp.kernel
def curve_prepare(
    bin_sum: wp.array(dtype=wp.vec3),
    bin_u: wp.array(dtype=float),
    bin_count: wp.array(dtype=wp.int32),
    n_bins: int,
    order: wp.array(dtype=wp.int32),
    poly: wp.array(dtype=wp.vec3),
    poly_valid: wp.array(dtype=wp.int32),
    u_bin: wp.array(dtype=float),
    weight: wp.array(dtype=float),
    resid: wp.array(dtype=float),
    quality: wp.array(dtype=float),
):
    """Polyline points (bin means, butt first), their chord parameters and the list of valid bins
    (one thread); quality[4] = valid bins."""
    n_valid = int(0)
    for b in range(n_bins):
        cnt = bin_count[b]
        if cnt > 0:
            poly[b] = bin_sum[b] / float(cnt)
            u_bin[b] = bin_u[b] / float(cnt)
            poly_valid[b] = 1
            weight[b] = 1.0
            order[n_valid] = b
            n_valid += 1
        else:
            poly[b] = wp.vec3(0.0)
            u_bin[b] = 0.0
            poly_valid[b] = 0
            weight[b] = 0.0
        resid[b] = 0.0
    quality[4] = float(n_valid)


@wp.kernel
def curve_msac(
    poly: wp.array(dtype=wp.vec3),
    u_bin: wp.array(dtype=float),
    bin_count: wp.array(dtype=wp.int32),
    order: wp.array(dtype=wp.int32),
    quality: wp.array(dtype=float),
    degree: int,
    threshold: float,
    count_weights: int,
    trial_coef: wp.array2d(dtype=wp.vec3),
    trial_score: wp.array(dtype=float),
):
    """One RANSAC-style trial per thread: the curve through degree + 1 polyline points drawn one from
    each of degree + 1 consecutive parts of the ordered valid bins, scored by MSAC
    (sum of min(r^2, threshold^2)); BIG when degenerate."""
    trial = wp.tid()
    n_valid = int(quality[4])
    cubic = float(0.0)
    npar = int(3)
    if degree == 3:
        cubic = 1.0
        npar = 4
    trial_score[trial] = BIG
    if n_valid < npar + 1:
        return
    rng = wp.rand_init(12345, trial)
    part = float(n_valid) / float(npar)
    m = wp.mat44(0.0)
    r0 = wp.vec3(0.0)
    r1 = wp.vec3(0.0)
    r2 = wp.vec3(0.0)
    r3 = wp.vec3(0.0)
    for k in range(npar):
        lo = int(float(k) * part)
        hi = wp.max(int(float(k + 1) * part), lo + 1)
        b = order[wp.randi(rng, lo, hi)]
        bv = basis(u_bin[b], cubic)
        m += wp.outer(bv, bv)
        p = poly[b]
        r0 += p
        r1 += bv[1] * p
        r2 += bv[2] * p
        r3 += bv[3] * p
    if degree != 3:
        m[3, 3] = 1.0
    if wp.abs(wp.determinant(m)) <= 1.0e-12:
        return
    mi = wp.inverse(m)
    c0 = mi[0, 0] * r0 + mi[0, 1] * r1 + mi[0, 2] * r2 + mi[0, 3] * r3
    c1 = mi[1, 0] * r0 + mi[1, 1] * r1 + mi[1, 2] * r2 + mi[1, 3] * r3
    c2 = mi[2, 0] * r0 + mi[2, 1] * r1 + mi[2, 2] * r2 + mi[2, 3] * r3
    c3 = mi[3, 0] * r0 + mi[3, 1] * r1 + mi[3, 2] * r2 + mi[3, 3] * r3
    if degree != 3:
        c3 = wp.vec3(0.0)
    t2 = threshold * threshold
    score = float(0.0)
    for k in range(n_valid):
        b = order[k]
        e2 = wp.length_sq(poly_eval(c0, c1, c2, c3, u_bin[b]) - poly[b])
        score += bin_weight(bin_count[b], count_weights) * wp.min(e2, t2)
    trial_score[trial] = score
    trial_coef[trial, 0] = c0
    trial_coef[trial, 1] = c1
    trial_coef[trial, 2] = c2
    trial_coef[trial, 3] = c3


@wp.kernel
def curve_fit(
    bin_count: wp.array(dtype=wp.int32),
    anchors: wp.array(dtype=wp.vec3),
    n_bins: int,
    degree: int,
    min_bins: int,
    iterations: int,
    newton_steps: int,
    tukey_c: float,
    min_scale: float,
    count_weights: int,
    nthreads: int,
    trial_coef: wp.array2d(dtype=wp.vec3),
    trial_score: wp.array(dtype=float),
    poly: wp.array(dtype=wp.vec3),
    poly_valid: wp.array(dtype=wp.int32),
    u_bin: wp.array(dtype=float),
    weight: wp.array(dtype=float),
    resid: wp.array(dtype=float),
    coef: wp.array(dtype=wp.vec3),
    u_table: wp.array(dtype=float),
    s_table: wp.array(dtype=float),
    s_range: wp.array(dtype=float),
    quality: wp.array(dtype=float),
):
    """Robust polynomial space curve c(u) = a0 + a1 u + a2 u^2 (+ a3 u^3 when degree = 3) through
    the shaft polyline, after :func:`curve_prepare` and :func:`curve_msac`. One block (launch_tiled,
    dim 1): thread ``lane`` of ``nthreads`` owns bins lane, lane + nthreads, ...; sums are block
    reductions (on the CPU the block is one thread owning every bin).

    The best MSAC trial (least score, first on ties) gives the first weights. Then iteratively
    reweighted least squares with Tukey's biweight (c = tukey_c x scale, scale =
    max(min_scale, 1.4826 median |r|), the lower median), the residual r being the distance to the
    curve: each iteration solves the weighted normal equations for the coefficients, then moves every
    point's parameter to its foot point on the curve (Newton). With ``count_weights`` a bin's squared
    residual counts once per skeleton sample in it. Then the arc-length table s(u) from the butt's
    foot point. quality = [ok, weighted RMS residual, inlier fraction, scale, bins used].
    """
    blk, lane = wp.tid()
    n_valid = int(quality[4])
    cubic = float(0.0)
    npar = int(3)
    if degree == 3:
        cubic = 1.0
        npar = 4
    if n_valid < wp.max(min_bins, npar + 1):  # the same for every thread of the block
        if lane == 0:
            quality[0] = 0.0
            quality[1] = 0.0
            quality[2] = 0.0
            quality[3] = 0.0
        return
    a0 = wp.vec3(0.0)
    a1 = wp.vec3(0.0)
    a2 = wp.vec3(0.0)
    a3 = wp.vec3(0.0)
    best = int(-1)
    best_score = float(BIG)
    for t in range(trial_score.shape[0]):
        if trial_score[t] < best_score:
            best_score = trial_score[t]
            best = t
    if best >= 0:
        a0 = trial_coef[best, 0]
        a1 = trial_coef[best, 1]
        a2 = trial_coef[best, 2]
        a3 = trial_coef[best, 3]
    use_start = int(0)
    if best >= 0:
        use_start = 1
    scale = float(0.0)
    target = (n_valid - 1) // 2
    for it in range(iterations + 2):
        if it > 0 or use_start == 0:
            # weighted normal equations: M c = R, rows of R the right-hand sides of a0..a3
            m = wp.mat44(0.0)
            rr = wp.mat44(0.0)
            b = lane
            while b < n_bins:
                w = weight[b] * bin_weight(bin_count[b], count_weights)
                if poly_valid[b] != 0 and w > 0.0:
                    bv = basis(u_bin[b], cubic)
                    m += w * wp.outer(bv, bv)
                    p = poly[b]
                    rr += w * wp.outer(bv, wp.vec4(p[0], p[1], p[2], 0.0))
                b += nthreads
            msum = wp.tile_sum(wp.tile(m, preserve_type=True))[0]
            rsum = wp.tile_sum(wp.tile(rr, preserve_type=True))[0]
            if degree != 3:
                msum[3, 3] = 1.0
            sol = wp.inverse(msum) * rsum
            a0 = wp.vec3(sol[0, 0], sol[0, 1], sol[0, 2])
            a1 = wp.vec3(sol[1, 0], sol[1, 1], sol[1, 2])
            a2 = wp.vec3(sol[2, 0], sol[2, 1], sol[2, 2])
            a3 = wp.vec3(sol[3, 0], sol[3, 1], sol[3, 2])
            if degree != 3:
                a3 = wp.vec3(0.0)
        b = lane
        while b < n_bins:
            if poly_valid[b] != 0:
                u = u_bin[b]
                if it > 0 or use_start == 0:
                    u = poly_project(a0, a1, a2, a3, poly[b], u, newton_steps)
                    u_bin[b] = u
                resid[b] = wp.length(poly_eval(a0, a1, a2, a3, u) - poly[b])
            b += nthreads
        if it <= iterations:
            # Tukey weights; the block reduction is the barrier before reading the others' residuals
            nv = wp.tile_sum(wp.tile(float(0.0)))[0]
            med_mine = float(0.0)
            b = lane
            while b < n_bins:
                if poly_valid[b] != 0:
                    vb = resid[b]
                    rank = int(0)
                    for j in range(n_bins):
                        if poly_valid[j] != 0:
                            vj = resid[j]
                            if vj < vb or (vj == vb and j < b):
                                rank += 1
                    if rank == target:
                        med_mine = vb
                b += nthreads
            med = wp.tile_sum(wp.tile(med_mine + nv))[0]
            scale = wp.max(min_scale, 1.4826 * med)
            cut = tukey_c * scale
            n_in_mine = int(0)
            b = lane
            while b < n_bins:
                if poly_valid[b] != 0:
                    z = resid[b] / cut
                    if z < 1.0:
                        weight[b] = (1.0 - z * z) * (1.0 - z * z)
                        n_in_mine += 1
                    else:
                        weight[b] = 0.0
                b += nthreads
            n_in_all = wp.tile_sum(wp.tile(n_in_mine))[0]
            if n_in_all < min_bins:  # too few inliers: plain least squares this round
                b = lane
                while b < n_bins:
                    if poly_valid[b] != 0:
                        weight[b] = 1.0
                    b += nthreads
    sw = float(0.0)
    swr = float(0.0)
    n_in = int(0)
    umin = float(1.0e30)
    umax = float(-1.0e30)
    b = lane
    while b < n_bins:
        if poly_valid[b] != 0 and weight[b] > 0.0:
            wb = weight[b] * bin_weight(bin_count[b], count_weights)
            sw += wb
            swr += wb * resid[b] * resid[b]
            n_in += 1
            umin = wp.min(umin, u_bin[b])
            umax = wp.max(umax, u_bin[b])
        b += nthreads
    sw = wp.tile_sum(wp.tile(sw))[0]
    swr = wp.tile_sum(wp.tile(swr))[0]
    n_in = wp.tile_sum(wp.tile(n_in))[0]
    umin = wp.tile_min(wp.tile(umin))[0]
    umax = wp.tile_max(wp.tile(umax))[0]
    if lane != 0:
        return
    coef[0] = a0
    coef[1] = a1
    coef[2] = a2
    coef[3] = a3
    # arc length s(u) from the butt's foot point to past the last bin (Simpson's rule per cell)
    ub = poly_project(a0, a1, a2, a3, anchors[0], 0.0, newton_steps + 4)
    n_tab = u_table.shape[0]
    uend = wp.max(umax, 1.0)
    du = (uend - ub) / float(n_tab - 1)
    s = float(0.0)
    u_table[0] = ub
    s_table[0] = 0.0
    for k in range(1, n_tab):
        ua = ub + float(k - 1) * du
        uc = ua + du
        um = 0.5 * (ua + uc)
        fa = wp.length(poly_d1(a1, a2, a3, ua))
        fm = wp.length(poly_d1(a1, a2, a3, um))
        fc = wp.length(poly_d1(a1, a2, a3, uc))
        s += du * (fa + 4.0 * fm + fc) / 6.0
        u_table[k] = uc
        s_table[k] = s
    # valid range: arc lengths of the first and last inlier bins (linear in the table)
    fu0 = (wp.max(umin, ub) - ub) / du
    fu1 = (wp.min(umax, uend) - ub) / du
    k0 = wp.clamp(int(fu0), 0, n_tab - 2)
    k1 = wp.clamp(int(fu1), 0, n_tab - 2)
    s_range[0] = s_table[k0] + (fu0 - float(k0)) * (s_table[k0 + 1] - s_table[k0])
    s_range[1] = s_table[k1] + (fu1 - float(k1)) * (s_table[k1 + 1] - s_table[k1])
    quality[0] = 1.0
    quality[1] = wp.sqrt(swr / wp.max(sw, 1.0e-12))
    quality[2] = float(n_in) / float(n_valid)
    quality[3] = scale
