"""Warp kernels of the rigid alignment (issue 4): voxel downsampling, PCA normals, FPFH,
feature matching, RANSAC and ICP.

All kernels live in this one module so that Warp compiles one module (CPU compilation is slow).
Orchestration (allocation, launch order, graphs) is in ``stickwarp/align``.

Determinism: no floating-point atomics. Reductions are either per-thread loops in a fixed order,
integer sums (associative, hence order-independent: atomics, or FPFH's fixed-point neighbour sums,
whose order is the hash grid's) or arg-minima that break ties on the index.
"""

from __future__ import annotations

import warp as wp

from .grid import octant_box, octant_share
from .surface import surface_nearer

# No FMA contraction: the FPFH bin decisions (pair-feature source choice on exactly equal
# normals, bin edges) must round as Open3D's double code does, on CPU and CUDA alike.
wp.set_module_options({"fuse_fp": False})

PI = wp.constant(3.14159265358979323846)
FEATURE_DIM = wp.constant(33)
ICP_WIDTH = wp.constant(29)  # per-correspondence sums of ICP, see icp_correspond
RANSAC_SCORE_SCALE = wp.constant(65536.0)  # fixed-point unit of a truncated squared distance / tau^2
RANSAC_INDEX_BITS = wp.constant(wp.int64(20))  # hypotheses per run < 2^20
MAX_SAMPLE = 8  # largest RANSAC sample

mat66d = wp.types.matrix(shape=(6, 6), dtype=wp.float64)
vec6d = wp.types.vector(length=6, dtype=wp.float64)
vec8i = wp.types.vector(length=MAX_SAMPLE, dtype=wp.int32)
vec4i = wp.types.vector(length=4, dtype=wp.int32)
vec33d = wp.types.vector(length=33, dtype=wp.float64)
vec33l = wp.types.vector(length=33, dtype=wp.int64)
# fixed-point unit of FPFH's weighted neighbour sums (terms <= 100 after scaling by the nearest
# neighbour's weight: 2^40 keeps 1e-12 of a percent and room for 80,000 neighbours in an int64)
FPFH_FIXED_SCALE = wp.constant(wp.float64(1099511627776.0))
vec29d = wp.types.vector(length=29, dtype=wp.float64)


# ---------------------------------------------------------------------------------------------
# voxel downsampling: key per point, radix sort (wp.utils), segment, average
# ---------------------------------------------------------------------------------------------


@wp.kernel
def bounds_min(points: wp.array[wp.vec3], out_min: wp.array[wp.float32]):
    """Componentwise minimum of the points (float atomic min is exact, hence order-free)."""
    i = wp.tid()
    p = points[i]
    wp.atomic_min(out_min, 0, p[0])
    wp.atomic_min(out_min, 1, p[1])
    wp.atomic_min(out_min, 2, p[2])


@wp.kernel
def voxel_keys(
    points: wp.array[wp.vec3],
    bound_min: wp.array[wp.float32],
    voxel: wp.float64,
    keys: wp.array[wp.int64],
    order: wp.array[wp.int32],
):
    """Open3D's voxel index floor((p - (min - voxel / 2)) / voxel), packed 21 bits per axis."""
    i = wp.tid()
    p = points[i]
    key = wp.int64(0)
    for c in range(3):
        origin = wp.float64(bound_min[c]) - voxel * wp.float64(0.5)
        idx = wp.int64(wp.floor((wp.float64(p[c]) - origin) / voxel))
        idx = wp.clamp(idx, wp.int64(0), wp.int64(2097151))
        key = key | (idx << wp.int64(21 * c))
    keys[i] = key
    order[i] = i


@wp.kernel
def segment_flags(keys: wp.array[wp.int64], flags: wp.array[wp.int32]):
    i = wp.tid()
    if i == 0:
        flags[i] = 1
    elif keys[i] != keys[i - 1]:
        flags[i] = 1
    else:
        flags[i] = 0


@wp.kernel
def segment_starts(flags: wp.array[wp.int32], scan: wp.array[wp.int32], starts: wp.array[wp.int32]):
    i = wp.tid()
    if flags[i] == 1:
        starts[scan[i] - 1] = i


@wp.kernel
def voxel_average(
    order: wp.array[wp.int32],
    starts: wp.array[wp.int32],
    n_points: wp.int32,
    n_voxels: wp.int32,
    points: wp.array[wp.vec3],
    normals: wp.array[wp.vec3],
    has_normals: wp.int32,
    out_points: wp.array[wp.vec3],
    out_normals: wp.array[wp.vec3],
):
    """Mean point (and mean normal, renormalised) of each voxel, summed in float64 in input order."""
    v = wp.tid()
    begin = starts[v]
    end = n_points
    if v + 1 < n_voxels:
        end = starts[v + 1]
    sp = wp.vec3d()
    sn = wp.vec3d()
    for k in range(begin, end):
        j = order[k]
        sp += wp.vec3d(points[j])
        if has_normals != 0:
            sn += wp.vec3d(normals[j])
    count = wp.float64(end - begin)
    out_points[v] = wp.vec3(sp / count)
    if has_normals != 0:
        ln = wp.length(sn)
        if ln > wp.float64(0.0):
            out_normals[v] = wp.vec3(sn / ln)
        else:
            out_normals[v] = wp.vec3(0.0, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------
# normals: PCA over a radius, oriented towards a viewpoint or along reference normals
# ---------------------------------------------------------------------------------------------

ORIENT_NONE = wp.constant(0)
ORIENT_VIEWPOINT = wp.constant(1)
ORIENT_REFERENCE = wp.constant(2)


@wp.kernel
def estimate_normals(
    grid: wp.uint64,
    points: wp.array[wp.vec3],
    radius: wp.float64,
    orient: wp.int32,
    viewpoint: wp.vec3,
    reference: wp.array[wp.vec3],
    normals: wp.array[wp.vec3],
    curvature: wp.array[wp.float32],
):
    """Smallest-eigenvalue eigenvector of the neighbourhood covariance (float64, two passes)."""
    i = wp.tid()
    p = points[i]
    pd = wp.vec3d(p)
    r2 = radius * radius
    qr = wp.float32(radius) * 1.0001
    mean = wp.vec3d()
    count = int(0)
    query = wp.hash_grid_query(grid, p, qr)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        d = wp.vec3d(points[j]) - pd
        if wp.dot(d, d) <= r2:
            mean += d
            count += 1
    n = wp.vec3(0.0, 0.0, 1.0)
    curv = wp.float32(0.0)
    if count >= 3:
        mean = mean / wp.float64(count)
        cov = wp.mat33d()
        query = wp.hash_grid_query(grid, p, qr)
        while wp.hash_grid_query_next(query, j):
            d = wp.vec3d(points[j]) - pd
            if wp.dot(d, d) <= r2:
                e = d - mean
                cov += wp.outer(e, e)
        cov = cov / wp.float64(count)
        Q, ev = wp.eig3(cov)
        k = int(0)
        if ev[1] < ev[k]:
            k = 1
        if ev[2] < ev[k]:
            k = 2
        nd = wp.vec3d(Q[0, k], Q[1, k], Q[2, k])
        nd = wp.normalize(nd)
        n = wp.vec3(nd)
        total = ev[0] + ev[1] + ev[2]
        if total > wp.float64(0.0):
            curv = wp.float32(ev[k] / total)
    if orient == ORIENT_VIEWPOINT:
        if wp.dot(n, viewpoint - p) < 0.0:
            n = -n
    elif orient == ORIENT_REFERENCE:
        if wp.dot(n, reference[i]) < 0.0:
            n = -n
    normals[i] = n
    curvature[i] = curv


# ---------------------------------------------------------------------------------------------
# FPFH, exactly as Open3D's ComputePairFeatures / ComputeSPFHFeature / ComputeFPFHFeature
# (pair features and weights in float64 so bin decisions agree with Open3D's double code)
# ---------------------------------------------------------------------------------------------


@wp.func
def fpfh_bin(value: wp.float64, lo: wp.float64, scale: wp.float64) -> int:
    h = int(wp.floor(wp.float64(11.0) * (value + lo) * scale))
    return wp.clamp(h, 0, 10)


@wp.kernel
def compute_spfh(
    grid: wp.uint64,
    points: wp.array[wp.vec3],
    normals: wp.array[wp.vec3],
    radius: wp.float64,
    spfh: wp.array2d[wp.float64],
    neighbours: wp.array[wp.int32],
    nearest_d2: wp.array[wp.float64],
):
    """Simplified point feature histogram of point i over its radius neighbours (itself excluded);
    also the squared distance to its nearest neighbour at a nonzero distance (r^2 if none), the
    weight scale of the FPFH's fixed-point sums."""
    i = wp.tid()
    p = points[i]
    p1 = wp.vec3d(p)
    n1 = wp.vec3d(normals[i])
    r2 = radius * radius
    qr = wp.float32(radius) * 1.0001
    count = int(0)
    dmin2 = r2
    query = wp.hash_grid_query(grid, p, qr)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j != i:
            d = wp.vec3d(points[j]) - p1
            d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            if d2 < r2:
                count += 1
                if d2 != wp.float64(0.0):
                    dmin2 = wp.min(dmin2, d2)
    for b in range(33):
        spfh[i, b] = wp.float64(0.0)
    neighbours[i] = count
    nearest_d2[i] = dmin2
    if count == 0:
        return
    incr = wp.float64(100.0) / wp.float64(count)
    two_pi_inv = wp.float64(1.0) / (wp.float64(2.0) * wp.float64(PI))
    query = wp.hash_grid_query(grid, p, qr)
    while wp.hash_grid_query_next(query, j):
        if j != i:
            p2 = wp.vec3d(points[j])
            dp = p2 - p1
            if dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2] < r2:
                n2 = wp.vec3d(normals[j])
                f0 = wp.float64(0.0)
                f1 = wp.float64(0.0)
                f2 = wp.float64(0.0)
                dist = wp.length(dp)
                if dist != wp.float64(0.0):
                    a1 = wp.dot(n1, dp) / dist
                    a2 = wp.dot(n2, dp) / dist
                    ns = n1
                    nt = n2
                    dpp = dp
                    f2c = a1
                    # Open3D's source: acos(|a1|) > acos(|a2|). Cosines a last bit apart that libm's acos
                    # merges are where Open3D builds disagree: 0.19.0 keeps each end as its own source
                    # (mirrored f2 in the two SPFH), 0.20.0 swaps as the cosines say, i.e. the same
                    # source from both ends. We compare the cosines: 0.20's choice, the same on every
                    # device (no acos, whose last bit differs between libm and CUDA)
                    if wp.abs(a1) < wp.abs(a2):
                        ns = n2
                        nt = n1
                        dpp = -dp
                        f2c = -a2
                    v = wp.cross(dpp, ns)
                    vn = wp.length(v)
                    if vn != wp.float64(0.0):
                        v = v / vn
                        w = wp.cross(ns, v)
                        f2 = f2c
                        f1 = wp.dot(v, nt)
                        f0 = wp.atan2(wp.dot(w, nt), wp.dot(ns, nt))
                h0 = fpfh_bin(f0, wp.float64(PI), two_pi_inv)
                h1 = fpfh_bin(f1, wp.float64(1.0), wp.float64(0.5))
                h2 = fpfh_bin(f2, wp.float64(1.0), wp.float64(0.5))
                spfh[i, h0] = spfh[i, h0] + incr
                spfh[i, h1 + 11] = spfh[i, h1 + 11] + incr
                spfh[i, h2 + 22] = spfh[i, h2 + 22] + incr


@wp.kernel
def compute_fpfh(
    grid: wp.uint64,
    points: wp.array[wp.vec3],
    radius: wp.float64,
    spfh: wp.array2d[wp.float64],
    neighbours: wp.array[wp.int32],
    nearest_d2: wp.array[wp.float64],
    fpfh: wp.array2d[wp.float32],
):
    """FPFH(i) = SPFH(i) + per-block normalised sum of SPFH(j) / |p_i - p_j|^2 (Open3D's weights).

    The neighbour sums are exact integer sums of fixed-point terms SPFH(j) * d_min^2 / d^2 (the
    common factor d_min^2 cancels in the normalisation): the result does not depend on the order
    in which the hash grid returns the neighbours (a build, a device, a permutation of the input).
    Absolute error against the float64 sum: at most neighbours x 1e-12 percent."""
    i = wp.tid()
    if neighbours[i] == 0:
        for b in range(33):
            fpfh[i, b] = 0.0
        return
    p = points[i]
    p1 = wp.vec3d(p)
    r2 = radius * radius
    qr = wp.float32(radius) * 1.0001
    scale = nearest_d2[i] * FPFH_FIXED_SCALE
    acc = vec33l()
    t0 = wp.int64(0)
    t1 = wp.int64(0)
    t2 = wp.int64(0)
    query = wp.hash_grid_query(grid, p, qr)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j != i:
            d = wp.vec3d(points[j]) - p1
            d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            if d2 < r2 and d2 != wp.float64(0.0):
                wgt = scale / d2  # <= 2^40: d2 >= the nearest nonzero d^2
                for b in range(33):
                    q = wp.int64(spfh[j, b] * wgt)
                    acc[b] = acc[b] + q
                    if b < 11:
                        t0 += q
                    elif b < 22:
                        t1 += q
                    else:
                        t2 += q
    s0 = wp.float64(0.0)
    s1 = wp.float64(0.0)
    s2 = wp.float64(0.0)
    if t0 != wp.int64(0):
        s0 = wp.float64(100.0) / wp.float64(t0)
    if t1 != wp.int64(0):
        s1 = wp.float64(100.0) / wp.float64(t1)
    if t2 != wp.int64(0):
        s2 = wp.float64(100.0) / wp.float64(t2)
    for b in range(33):
        s = s2
        if b < 11:
            s = s0
        elif b < 22:
            s = s1
        fpfh[i, b] = wp.float32(wp.float64(acc[b]) * s + spfh[i, b])


# ---------------------------------------------------------------------------------------------
# feature matching: brute-force nearest neighbours in feature space (ties to the lower index)
# ---------------------------------------------------------------------------------------------


@wp.kernel
def feature_knn(
    query: wp.array2d[wp.float32],
    base: wp.array2d[wp.float32],
    k: wp.int32,
    out_index: wp.array2d[wp.int32],
    out_dist2: wp.array2d[wp.float32],
):
    """The k (<= 4) nearest rows of ``base`` to each row of ``query`` (L2), nearest first."""
    i = wp.tid()
    best_d = wp.vec4(1.0e30, 1.0e30, 1.0e30, 1.0e30)
    best_i = vec4i(-1, -1, -1, -1)
    n_base = base.shape[0]
    for j in range(n_base):
        d2 = float(0.0)
        for b in range(33):
            e = query[i, b] - base[j, b]
            d2 += e * e
        if d2 < best_d[k - 1]:
            # insertion: shift larger entries right
            pos = k - 1
            while pos > 0:
                if best_d[pos - 1] > d2:
                    best_d[pos] = best_d[pos - 1]
                    best_i[pos] = best_i[pos - 1]
                    pos -= 1
                else:
                    break
            best_d[pos] = d2
            best_i[pos] = j
    for c in range(k):
        out_index[i, c] = best_i[c]
        out_dist2[i, c] = best_d[c]


@wp.kernel
def mutual_flags(
    src_nn: wp.array2d[wp.int32], tgt_nn: wp.array2d[wp.int32], flags: wp.array[wp.int32]
):
    i = wp.tid()
    j = src_nn[i, 0]
    if j >= 0 and tgt_nn[j, 0] == i:
        flags[i] = 1
    else:
        flags[i] = 0


@wp.kernel
def build_correspondences(
    src_nn: wp.array2d[wp.int32],
    flags: wp.array[wp.int32],
    scan: wp.array[wp.int32],
    min_mutual: wp.int32,
    offset: wp.int32,
    swap: wp.int32,
    corr_src: wp.array[wp.int32],
    corr_tgt: wp.array[wp.int32],
    corr_count: wp.array[wp.int32],
):
    """Candidate pairs (i, k-th feature neighbour of i), written from ``offset`` on. With the
    mutual filter (flags), keep the mutual pairs only, unless fewer than ``min_mutual`` survive
    (Open3D's fallback)."""
    i = wp.tid()
    n = src_nn.shape[0]
    k = src_nn.shape[1]
    use_mutual = int(0)
    if min_mutual > 0:
        if scan[n - 1] >= min_mutual:
            use_mutual = 1
    if use_mutual == 1:
        if flags[i] == 1:
            slot = scan[i] - 1
            corr_src[slot] = i
            corr_tgt[slot] = src_nn[i, 0]
        if i == 0:
            corr_count[0] = scan[n - 1]
    else:
        # swap: the query side is the target (pairs written as (source, target) all the same)
        for c in range(k):
            if swap == 0:
                corr_src[offset + i * k + c] = i
                corr_tgt[offset + i * k + c] = src_nn[i, c]
            else:
                corr_src[offset + i * k + c] = src_nn[i, c]
                corr_tgt[offset + i * k + c] = i
        if i == 0:
            corr_count[0] = offset + n * k


# ---------------------------------------------------------------------------------------------
# RANSAC: one hypothesis per thread, scored by a truncated squared distance (MSAC) in fixed point
# ---------------------------------------------------------------------------------------------


@wp.func
def kabsch(src: wp.array[wp.vec3], tgt: wp.array[wp.vec3], cs: vec8i, ct: vec8i, n: int) -> wp.mat44:
    """Least-squares rigid transform taking the sampled source points onto the target points."""
    ms = wp.vec3()
    mt = wp.vec3()
    for a in range(n):
        ms += src[cs[a]]
        mt += tgt[ct[a]]
    ms = ms / float(n)
    mt = mt / float(n)
    H = wp.mat33()
    for a in range(n):
        H += wp.outer(src[cs[a]] - ms, tgt[ct[a]] - mt)
    U, sigma, V = wp.svd3(H)
    R = V * wp.transpose(U)
    if wp.determinant(R) < 0.0:
        D = wp.mat33(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0)
        R = V * D * wp.transpose(U)
    t = mt - R * ms
    return wp.mat44(
        R[0, 0], R[0, 1], R[0, 2], t[0],
        R[1, 0], R[1, 1], R[1, 2], t[1],
        R[2, 0], R[2, 1], R[2, 2], t[2],
        0.0, 0.0, 0.0, 1.0,
    )  # fmt: skip


@wp.kernel
def ransac_hypotheses(
    seed: wp.int32,
    src_points: wp.array[wp.vec3],
    tgt_points: wp.array[wp.vec3],
    corr_src: wp.array[wp.int32],
    corr_tgt: wp.array[wp.int32],
    corr_count: wp.array[wp.int32],
    n_sample: wp.int32,
    min_separation: wp.float32,
    edge_similarity: wp.float32,
    max_distance: wp.float32,
    max_tries: wp.int32,
    transforms: wp.array[wp.mat44],
    valid: wp.array[wp.int32],
    scores: wp.array[wp.int64],
    inliers: wp.array[wp.int32],
):
    """Hypothesis h: draw n_sample correspondences (its own RNG stream, seed + h), reject samples
    whose source points are closer than min_separation or whose edge lengths disagree, fit Kabsch,
    reject fits that leave a sample pair farther than max_distance."""
    h = wp.tid()
    scores[h] = wp.int64(0)
    inliers[h] = 0
    valid[h] = 0
    transforms[h] = wp.identity(n=4, dtype=wp.float32)
    m = corr_count[0]
    if m < n_sample:
        return
    state = wp.rand_init(seed, h)
    cs = vec8i()
    ct = vec8i()
    sep2 = min_separation * min_separation
    for attempt in range(max_tries):
        ok = int(1)
        for a in range(n_sample):
            c = wp.randi(state, 0, m)
            cs[a] = corr_src[c]
            ct[a] = corr_tgt[c]
        for a in range(n_sample):
            for b in range(a + 1, n_sample):
                ds = wp.length(src_points[cs[a]] - src_points[cs[b]])
                dt = wp.length(tgt_points[ct[a]] - tgt_points[ct[b]])
                if ds * ds < sep2:
                    ok = 0
                if ds < dt * edge_similarity or dt < ds * edge_similarity:
                    ok = 0
        if ok == 1:
            T = kabsch(src_points, tgt_points, cs, ct, n_sample)
            for a in range(n_sample):
                q = wp.transform_point(T, src_points[cs[a]])
                if wp.length(q - tgt_points[ct[a]]) > max_distance:
                    ok = 0
            if ok == 1:
                transforms[h] = T
                valid[h] = 1
                return


@wp.kernel
def ransac_refine(
    src_grid: wp.uint64,
    src_points: wp.array[wp.vec3],
    tgt_points: wp.array[wp.vec3],
    valid: wp.array[wp.int32],
    radius: wp.float32,
    n_iter: wp.int32,
    n_sub: wp.int32,
    lanes: wp.int32,
    transforms: wp.array[wp.mat44],
):
    """Local optimisation of hypothesis h: a few point-to-point ICP steps that pair every
    ``m / n_sub``-th target point with its nearest source point within ``radius`` (sums in
    float64, Kabsch). A sample that is right but coarse then scores as it deserves, rather than
    below a wrong hypothesis that happens to fit the long featureless shaft.

    A block of ``lanes`` threads per hypothesis (CUDA: 32; CPU: 1, the points in order): lane
    ``l`` takes the ``l``-th, ``l + lanes``-th ... of those points, and tile sums join the sums.
    One thread a hypothesis took 15.8 ms of the global step's 23 on the H200 (2026-12-21)."""
    tid = wp.tid()
    h = tid / lanes
    lane = tid - h * lanes
    if valid[h] == 0:
        return
    T = wp.mat44d(transforms[h])
    m = tgt_points.shape[0]
    stride = wp.max(1, m / n_sub)
    r2 = radius * radius
    for it in range(n_iter):
        Ti = wp.inverse(T)
        n = wp.float64(0.0)
        ss = wp.vec3d()
        st = wp.vec3d()
        sst = wp.mat33d()
        j = lane * stride
        while j < m:
            t = wp.vec3d(tgt_points[j])
            q = wp.vec3(wp.transform_point(Ti, t))
            best = r2
            best_k = int(-1)
            query = wp.hash_grid_query(src_grid, q, radius)
            k = int(0)
            while wp.hash_grid_query_next(query, k):
                d = src_points[k] - q
                d2 = wp.dot(d, d)
                if d2 < best:
                    best = d2
                    best_k = k
            if best_k >= 0:
                sp = wp.vec3d(src_points[best_k])
                n += wp.float64(1.0)
                ss += sp
                st += t
                sst += wp.outer(t, sp)
            j += stride * lanes
        if lanes > 1:
            n = wp.tile_sum(wp.tile(n))[0]
            ss = wp.tile_sum(wp.tile(ss, preserve_type=True))[0]
            st = wp.tile_sum(wp.tile(st, preserve_type=True))[0]
            sst = wp.tile_sum(wp.tile(sst, preserve_type=True))[0]
        if n < wp.float64(3.0):
            break
        ms = ss / n
        mt = st / n
        S = sst / n - wp.outer(mt, ms)
        U, sig, V = wp.svd3(S)
        R = U * wp.transpose(V)
        if wp.determinant(R) < wp.float64(0.0):
            one = wp.float64(1.0)
            zero = wp.float64(0.0)
            R = U * wp.mat33d(one, zero, zero, zero, one, zero, zero, zero, -one) * wp.transpose(V)
        tt = mt - R * ms
        one = wp.float64(1.0)
        zero = wp.float64(0.0)
        T = wp.mat44d(
            R[0, 0], R[0, 1], R[0, 2], tt[0],
            R[1, 0], R[1, 1], R[1, 2], tt[1],
            R[2, 0], R[2, 1], R[2, 2], tt[2],
            zero, zero, zero, one,
        )  # fmt: skip
    if lane == 0:
        transforms[h] = wp.mat44(T)


@wp.kernel
def ransac_score(
    grid: wp.uint64,
    tgt_points: wp.array[wp.vec3],
    src_points: wp.array[wp.vec3],
    transforms: wp.array[wp.mat44],
    valid: wp.array[wp.int32],
    max_distance: wp.float32,
    n_chunks: wp.int32,
    invert: wp.int32,
    scores: wp.array[wp.int64],
    inliers: wp.array[wp.int32],
):
    """Thread (h, c) scores points c, c + n_chunks, ... of ``src_points`` under hypothesis h
    against the grid over ``tgt_points``: the sum of min(d^2, tau^2) / tau^2 in fixed point
    (integer atomics: the total is order-independent). With ``invert`` the hypothesis is applied
    inverted (scoring the target cloud against the source)."""
    h, c = wp.tid()
    if valid[h] == 0:
        return
    T = transforms[h]
    if invert != 0:
        T = wp.inverse(T)
    tau2 = max_distance * max_distance
    n = src_points.shape[0]
    cost = wp.int64(0)
    count = int(0)
    i = c
    while i < n:
        q = wp.transform_point(T, src_points[i])
        best = tau2
        query = wp.hash_grid_query(grid, q, max_distance)
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            d = tgt_points[j] - q
            d2 = wp.dot(d, d)
            if d2 < best:
                best = d2
        if best < tau2:
            count += 1
        cost += wp.int64(best / tau2 * RANSAC_SCORE_SCALE)
        i += n_chunks
    wp.atomic_add(scores, h, cost)
    wp.atomic_add(inliers, h, count)


@wp.kernel
def ransac_select(
    valid: wp.array[wp.int32], scores: wp.array[wp.int64], n_src: wp.int32, best_key: wp.array[wp.int64]
):
    """best_key = min over h of (score << 20 | h): the lowest cost, ties to the lowest index."""
    h = wp.tid()
    cost = wp.int64(n_src + 1) * wp.int64(RANSAC_SCORE_SCALE)  # worse than any valid hypothesis (n_src: all scored points)
    if valid[h] != 0:
        cost = scores[h]
    wp.atomic_min(best_key, 0, (cost << RANSAC_INDEX_BITS) | wp.int64(h))


@wp.kernel
def ransac_best(
    best_key: wp.array[wp.int64],
    transforms: wp.array[wp.mat44],
    valid: wp.array[wp.int32],
    inliers: wp.array[wp.int32],
    n_src: wp.int32,
    out_transform: wp.array[wp.mat44d],
    out_info: wp.array[wp.float64],
):
    """Copies the winner out; info = (hypothesis index, fitness, valid, number of valid hypotheses)."""
    h = int(best_key[0] & ((wp.int64(1) << RANSAC_INDEX_BITS) - wp.int64(1)))
    T = transforms[h]
    M = wp.mat44d()
    for a in range(4):
        for b in range(4):
            M[a, b] = wp.float64(T[a, b])
    out_transform[0] = M
    out_info[0] = wp.float64(h)
    out_info[1] = wp.float64(inliers[h]) / wp.float64(n_src)
    out_info[2] = wp.float64(valid[h])


# ---------------------------------------------------------------------------------------------
# ICP (Open3D's registration_icp): per-point sums, fixed-order partial sums, one-thread solve
# ---------------------------------------------------------------------------------------------

ICP_POINT_TO_POINT = wp.constant(0)
ICP_POINT_TO_PLANE = wp.constant(1)


@wp.func
def icp_nearest(grid: wp.uint64, tgt_points: wp.array[wp.vec3], q: wp.vec3, radius: wp.float32,
                best: wp.float32, best_j: wp.int32, lane: wp.int32, lanes: wp.int32) -> wp.int32:
    """The nearest of ``grid``'s points to ``q`` nearer than ``(best, best_j)`` (squared distance,
    index; ``best_j`` -1: none yet, ``best`` the squared radius) among those within ``radius``:
    the lower index on equal distances; ``best_j`` when none is nearer.

    By the ``lanes`` threads of a block (every lane calls it; the result on every lane): 1, or a
    multiple of 8 that splits the box into octants (:func:`octant_box`) and, with more than 8, each
    octant's candidates (:func:`octant_share`); a tile reduction then picks the nearest: one
    thread's pick."""
    octants = int(1)
    if lanes >= 8:
        octants = 8
    box = octant_box(q, radius, lane, octants)
    query = wp.hash_grid_query(grid, wp.vec3(box[0], box[1], box[2]), box[3])
    near = float(best)
    near_j = int(best_j)
    j = int(0)
    c = int(0)
    while wp.hash_grid_query_next(query, j):
        if octant_share(c, lane, lanes, octants):
            d = tgt_points[j] - q
            d2 = wp.dot(d, d)
            if d2 < near or (d2 == near and near_j >= 0 and j < near_j):
                near = d2
                near_j = j
        c += 1
    if lanes > 1:
        # a lane without a point nearer than the start reports the start (all lanes share it)
        pick = wp.tile_reduce(surface_nearer, wp.tile(wp.vec2d(wp.float64(near), wp.float64(near_j)),
                                                     preserve_type=True))[0]
        near_j = int(pick[1])
    return near_j


@wp.kernel
def icp_correspond(
    done: wp.array[wp.int32],
    transform: wp.array[wp.mat44d],
    src_points: wp.array[wp.vec3],
    grid: wp.uint64,
    fine_grid: wp.uint64,
    tgt_points: wp.array[wp.vec3],
    tgt_normals: wp.array[wp.vec3],
    max_distance: wp.float32,
    method: wp.int32,
    cull: wp.int32,
    src_normals: wp.array[wp.vec3],
    viewpoint: wp.vec3d,
    warm: wp.int32,
    lanes: wp.int32,
    match: wp.array[wp.int32],
    sums: wp.array2d[wp.float64],
):
    """Row i: nearest target within max_distance of T s_i and its contribution to the sums:
    [1, d^2, then point-to-point: q(3), t(3), t q^T(9) | point-to-plane: J r(6), J J^T upper(21)].
    With ``cull``, a source point whose transformed normal faces away from ``viewpoint`` takes no
    part (a one-sided cloud sees only the template's front: its back would pull it half a
    thickness towards the camera).

    The nearest target (ties: the lower index) is found exactly, at the cost of what each search
    visits: from the second iteration on, the last iteration's match ``match[i]`` bounds it (no
    point nearer than the match lies outside the ball through it), so a query of that radius on
    ``fine_grid`` (small cells) finds it; without a match within ``max_distance``, two rings on
    ``grid`` (cells of ``max_distance``): half the distance, then all of it. Every correspondence
    is the same as the rings alone (the run is bit-identical); a search walks ~10x fewer
    candidates once the iterations settle. ``warm`` 0: the rings alone (the reference of the
    benchmarks).

    A block of ``lanes`` threads per row (``block_dim = lanes``: 1, or a multiple of 8 that splits
    each search, see :func:`icp_nearest`); lane 0 writes the row."""
    tid = wp.tid()
    i = tid / lanes
    lane = tid - i * lanes
    if done[0] != 0:
        return
    T = transform[0]
    qd = wp.transform_point(T, wp.vec3d(src_points[i]))
    if cull != 0:
        nq = wp.transform_vector(T, wp.vec3d(src_normals[i]))
        if wp.dot(nq, viewpoint - qd) <= wp.float64(0.0):  # the whole block
            if lane == 0:
                for c in range(29):
                    sums[i, c] = wp.float64(0.0)
                match[i] = -1
            return
    q = wp.vec3(qd)
    best_j = int(-1)
    prev = match[i]  # read by every lane before the first reduction, written by lane 0 after the last
    if prev >= 0 and warm != 0:
        d = tgt_points[prev] - q
        d2 = wp.dot(d, d)
        if d2 < max_distance * max_distance:
            # padded: a point as near as the match is visited despite the root's rounding
            radius = wp.sqrt(d2) * 1.0001 + 1.0e-7
            best_j = icp_nearest(fine_grid, tgt_points, q, radius, d2, prev, lane, lanes)
    # two rings: a neighbour found within half the distance is the nearest (every closer point
    # was visited), else search the whole distance
    half = max_distance * 0.5
    for ring in range(2):
        if best_j < 0:
            radius = half
            if ring == 1:
                radius = max_distance
            best_j = icp_nearest(grid, tgt_points, q, radius, radius * radius, -1, lane, lanes)
    if lane != 0:
        return
    match[i] = best_j
    for c in range(29):
        sums[i, c] = wp.float64(0.0)
    if best_j < 0:
        return
    td = wp.vec3d(tgt_points[best_j])
    e = qd - td
    sums[i, 0] = wp.float64(1.0)
    sums[i, 1] = wp.dot(e, e)
    if method == ICP_POINT_TO_POINT:
        for a in range(3):
            sums[i, 2 + a] = qd[a]
            sums[i, 5 + a] = td[a]
            for b in range(3):
                sums[i, 8 + 3 * a + b] = td[a] * qd[b]
    else:
        nt = wp.vec3d(tgt_normals[best_j])
        r = wp.dot(e, nt)
        cr = wp.cross(qd, nt)
        J = vec6d(cr[0], cr[1], cr[2], nt[0], nt[1], nt[2])
        for a in range(6):
            sums[i, 2 + a] = J[a] * r
        k = int(8)
        for a in range(6):
            for b in range(a, 6):
                sums[i, k] = J[a] * J[b]
                k += 1


@wp.kernel
def icp_partial(done: wp.array[wp.int32], sums: wp.array2d[wp.float64], partial: wp.array2d[wp.float64]):
    """partial[p, c] = sum of sums[rows of block p, c], rows in increasing order."""
    p, c = wp.tid()
    if done[0] != 0:
        return
    n = sums.shape[0]
    n_parts = partial.shape[0]
    block = (n + n_parts - 1) / n_parts
    begin = p * block
    end = wp.min(begin + block, n)
    s = wp.float64(0.0)
    for i in range(begin, end):
        s += sums[i, c]
    partial[p, c] = s


@wp.func
def rotation_zyx(a: wp.float64, b: wp.float64, g: wp.float64) -> wp.mat33d:
    """Rz(g) Ry(b) Rx(a), as Open3D's TransformVector6dToMatrix4d."""
    ca = wp.cos(a)
    sa = wp.sin(a)
    cb = wp.cos(b)
    sb = wp.sin(b)
    cg = wp.cos(g)
    sg = wp.sin(g)
    one = wp.float64(1.0)
    zero = wp.float64(0.0)
    rx = wp.mat33d(one, zero, zero, zero, ca, -sa, zero, sa, ca)
    ry = wp.mat33d(cb, zero, sb, zero, one, zero, -sb, zero, cb)
    rz = wp.mat33d(cg, -sg, zero, sg, cg, zero, zero, zero, one)
    return rz * ry * rx


@wp.func
def solve6(A: mat66d, b: vec6d) -> vec6d:
    """Gaussian elimination with partial pivoting; a zero vector if A is singular."""
    M = A
    y = b
    for col in range(6):
        piv = col
        for r in range(col + 1, 6):
            if wp.abs(M[r, col]) > wp.abs(M[piv, col]):
                piv = r
        if M[piv, col] == wp.float64(0.0):
            return vec6d()
        if piv != col:
            for c in range(6):
                tmp = M[col, c]
                M[col, c] = M[piv, c]
                M[piv, c] = tmp
            tmp = y[col]
            y[col] = y[piv]
            y[piv] = tmp
        for r in range(col + 1, 6):
            f = M[r, col] / M[col, col]
            for c in range(col, 6):
                M[r, c] = M[r, c] - f * M[col, c]
            y[r] = y[r] - f * y[col]
    x = vec6d()
    for rr in range(6):
        r = 5 - rr
        s = y[r]
        for c in range(r + 1, 6):
            s -= M[r, c] * x[c]
        x[r] = s / M[r, r]
    return x


@wp.kernel
def icp_solve(
    done: wp.array[wp.int32],
    partial: wp.array2d[wp.float64],
    n_src: wp.int32,
    iteration: wp.int32,
    max_iteration: wp.int32,
    relative_fitness: wp.float64,
    relative_rmse: wp.float64,
    method: wp.int32,
    lanes: wp.int32,
    transform: wp.array[wp.mat44d],
    history: wp.array2d[wp.float64],
    result: wp.array[wp.float64],
):
    """One block of ``lanes`` threads (CUDA: 256; CPU: 1, the partials in order): totals (lane
    ``l`` sums partials ``l, l + lanes, ...``, then a tile sum; one thread for all took 62 us a
    launch on the H200), then on lane 0 fitness / rmse at the current transform, convergence test
    (Open3D's), and the update (Umeyama or the linearised point-to-plane system) composed onto the
    transform. result = (fitness, inlier_rmse, updates applied, converged)."""
    lane = wp.tid()
    if done[0] != 0:
        return
    s = vec29d()
    n_parts = partial.shape[0]
    for p in range(lane, n_parts, lanes):
        for c in range(29):
            s[c] = s[c] + partial[p, c]
    if lanes > 1:
        s = wp.tile_sum(wp.tile(s, preserve_type=True))[0]
    if lane != 0:
        return
    count = s[0]
    fitness = count / wp.float64(n_src)
    rmse = wp.float64(0.0)
    if count > wp.float64(0.0):
        rmse = wp.sqrt(s[1] / count)
    history[iteration, 0] = fitness
    history[iteration, 1] = rmse
    result[0] = fitness
    result[1] = rmse
    result[2] = wp.float64(iteration)
    if iteration > 0:
        df = wp.abs(history[iteration - 1, 0] - fitness)
        dr = wp.abs(history[iteration - 1, 1] - rmse)
        if df < relative_fitness and dr < relative_rmse:
            done[0] = 1
            result[3] = wp.float64(1.0)
            return
    if iteration >= max_iteration:
        done[0] = 1
        return
    if count < wp.float64(3.0):
        done[0] = 1
        return
    R = wp.identity(n=3, dtype=wp.float64)
    t = wp.vec3d()
    if method == ICP_POINT_TO_POINT:
        mq = wp.vec3d(s[2], s[3], s[4]) / count
        mt = wp.vec3d(s[5], s[6], s[7]) / count
        # sigma = (1/n) sum (t - mt)(q - mq)^T, as Eigen::umeyama(src=q, dst=t)
        S = wp.mat33d()
        for a in range(3):
            for b in range(3):
                S[a, b] = s[8 + 3 * a + b] / count - mt[a] * mq[b]
        U, sig, V = wp.svd3(S)
        R = U * wp.transpose(V)
        if wp.determinant(R) < wp.float64(0.0):
            one = wp.float64(1.0)
            zero = wp.float64(0.0)
            D = wp.mat33d(one, zero, zero, zero, one, zero, zero, zero, -one)
            R = U * D * wp.transpose(V)
        t = mt - R * mq
    else:
        A = mat66d()
        rhs = vec6d()
        k = int(8)
        for a in range(6):
            rhs[a] = -s[2 + a]
            for c in range(a, 6):
                A[a, c] = s[k]
                A[c, a] = s[k]
                k += 1
        x = solve6(A, rhs)
        R = rotation_zyx(x[0], x[1], x[2])
        t = wp.vec3d(x[3], x[4], x[5])
    one = wp.float64(1.0)
    zero = wp.float64(0.0)
    update = wp.mat44d(
        R[0, 0], R[0, 1], R[0, 2], t[0],
        R[1, 0], R[1, 1], R[1, 2], t[1],
        R[2, 0], R[2, 1], R[2, 2], t[2],
        zero, zero, zero, one,
    )  # fmt: skip
    transform[0] = update * transform[0]


@wp.kernel
def transform_points(transform: wp.array[wp.mat44d], points: wp.array[wp.vec3], out: wp.array[wp.vec3]):
    i = wp.tid()
    out[i] = wp.vec3(wp.transform_point(transform[0], wp.vec3d(points[i])))
