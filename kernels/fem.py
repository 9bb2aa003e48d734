"""Co-rotational linear FEM on tetrahedra (Müller & Gross 2004): device code only.

All kernels of the FEM stage live in this one module so that Warp compiles one module for it.
Conventions: rest positions ``X`` and current positions ``x`` are ``vec3`` (metres); a tetrahedron
is a ``vec4i`` of node indices; ``material`` is a 2-array ``(E [Pa], nu [-])`` so that gradients
with respect to both reach the same array. The system matrix is applied matrix-free (per element
``R K_e R^T`` from the stored rotation); ``fem_assemble_bsr_kernel`` assembles it as BSR blocks for
export, ``block_index[e * 16 + a * 4 + b]`` naming the block of node pair ``(a, b)``.

The element model: ``F = Ds Dm^-1``, ``R = polar(F)`` (robust for inverted and degenerate
elements: the closest proper rotation), linear stress of the co-rotated strain
``eps = sym(R^T F) - I`` and the warped stiffness ``R K_e R^T``. The elastic force
``-R K_e (R^T x - X)`` is the exact gradient of the co-rotated energy
``V (mu eps:eps + lambda/2 tr(eps)^2)``, so energy and force pass a finite-difference check.
"""

from __future__ import annotations

import warp as wp

# ---------------------------------------------------------------------------------------------
# Rotation by polar decomposition, with an analytic adjoint (the SVD's own adjoint is singular at
# repeated singular values, i.e. exactly at the rest state).


@wp.func
def polar_rotation_svd(F: wp.mat33):
    """Closest proper rotation to ``F`` (det = +1 even for inverted / flat ``F``)."""
    U = wp.mat33()
    s = wp.vec3()
    V = wp.mat33()
    wp.svd3(F, U, s, V)
    R = U * wp.transpose(V)
    if wp.determinant(R) < 0.0:
        # flip the singular vector of the smallest singular value
        k = int(0)
        if s[1] < s[k]:
            k = 1
        if s[2] < s[k]:
            k = 2
        D = wp.identity(n=3, dtype=float)
        D[k, k] = -1.0
        R = U * D * wp.transpose(V)
    return R


@wp.func
def polar_rotation(F: wp.mat33):
    """``polar_rotation_svd(F)``, by Newton's iteration ``X <- (X + X^-T) / 2`` from ``F`` where
    ``det F`` is safely positive (quadratic convergence: the co-rotated elements' stretch is ~1e-3,
    so two or three iterations reach float32 precision, several times cheaper than the SVD); the
    SVD for inverted, flat or strongly compressed elements and if Newton has not converged."""
    det = wp.determinant(F)
    scale = wp.ddot(F, F) / 3.0  # ~ the squared singular values
    R = F
    done = int(0)
    if det > 0.1 * scale * wp.sqrt(scale):
        for it in range(8):
            # Higham's determinant scaling while far from orthogonal, none near it
            d = wp.determinant(R)
            g = wp.pow(wp.abs(d), -1.0 / 3.0)
            if wp.abs(d - 1.0) < 1.0e-2:
                g = 1.0
            Rn = 0.5 * (g * R + wp.transpose(wp.inverse(R)) / g)
            delta = wp.ddot(Rn - R, Rn - R)
            R = Rn
            if delta < 1.0e-12:
                done = 1
                break
    if done == 0:
        R = polar_rotation_svd(F)
    return R


@wp.func
def _axial(A: wp.mat33):
    return wp.vec3(A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1])


@wp.func_grad(polar_rotation)
def adj_polar_rotation(F: wp.mat33, adj_ret: wp.mat33):
    # dR = R [w]x with (tr(S) I - S) w = axial(R^T dF - dF^T R), S = R^T F; hence
    # adj_F = R [b]x with (tr(S) I - S) b = axial(R^T adj_R - adj_R^T R).
    R = polar_rotation_svd(F)
    S = wp.transpose(R) * F
    S = 0.5 * (S + wp.transpose(S))
    G = wp.trace(S) * wp.identity(n=3, dtype=float) - S
    M = wp.transpose(R) * adj_ret
    a = _axial(M)
    det = wp.determinant(G)
    scale = wp.max(wp.abs(wp.trace(G)), 1.0e-12)
    b = wp.vec3(0.0)
    if wp.abs(det) > 1.0e-9 * scale * scale * scale:
        b = wp.inverse(G) * a
    wp.adjoint[F] += R * wp.skew(b)


# ---------------------------------------------------------------------------------------------
# Element helpers


@wp.func
def lame_parameters(E: float, nu: float):
    mu = E / (2.0 * (1.0 + nu))
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    return wp.vec2(mu, lam)


@wp.func
def shape_gradient(Dm_inv: wp.mat33, a: int):
    """Gradient of the linear shape function of local node ``a`` (1/m)."""
    if a == 0:
        return -wp.vec3(Dm_inv[0, 0] + Dm_inv[1, 0] + Dm_inv[2, 0],
                        Dm_inv[0, 1] + Dm_inv[1, 1] + Dm_inv[2, 1],
                        Dm_inv[0, 2] + Dm_inv[1, 2] + Dm_inv[2, 2])
    return wp.vec3(Dm_inv[a - 1, 0], Dm_inv[a - 1, 1], Dm_inv[a - 1, 2])


@wp.func
def deformation_gradient(x: wp.array(dtype=wp.vec3), t: wp.vec4i, Dm_inv: wp.mat33):
    x0 = x[t[0]]
    Ds = wp.matrix_from_cols(x[t[1]] - x0, x[t[2]] - x0, x[t[3]] - x0)
    return Ds * Dm_inv


@wp.func
def edge_matrix_d(x: wp.array(dtype=wp.vec3d), t: wp.vec4i):
    """Edge vectors of a tet from float64 positions, differenced in float64 then rounded: float32
    coordinates a metre from the origin would put ~1e-5 of rounding strain into a 5 mm element."""
    x0 = x[t[0]]
    return wp.matrix_from_cols(wp.vec3(x[t[1]] - x0), wp.vec3(x[t[2]] - x0), wp.vec3(x[t[3]] - x0))


@wp.func
def embed_d(x: wp.array(dtype=wp.vec3d), n: wp.vec4i, w: wp.vec4):
    return (wp.float64(w[0]) * x[n[0]] + wp.float64(w[1]) * x[n[1]] + wp.float64(w[2]) * x[n[2]]
            + wp.float64(w[3]) * x[n[3]])


@wp.kernel
def fem_rest_kernel(
    X: wp.array(dtype=wp.vec3d),
    tets: wp.array(dtype=wp.vec4i),
    Dm_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
):
    e = wp.tid()
    t = tets[e]
    Dm = edge_matrix_d(X, t)
    det = wp.determinant(Dm)
    volume[e] = wp.abs(det) / 6.0
    if wp.abs(det) > 0.0:
        Dm_inv[e] = wp.inverse(Dm)
    else:
        Dm_inv[e] = wp.mat33(0.0)


@wp.func
def element_stress(G: wp.mat33, mu: float, lam: float):
    """Linear stress (Pa) of the (rotated) displacement gradient ``G``."""
    eps = 0.5 * (G + wp.transpose(G))
    return 2.0 * mu * eps + lam * wp.trace(eps) * wp.identity(n=3, dtype=float)


@wp.kernel
def fem_element_forces_kernel(
    x: wp.array(dtype=wp.vec3d),
    tets: wp.array(dtype=wp.vec4i),
    Dm_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    material: wp.array(dtype=float),
    rotation: wp.array(dtype=wp.mat33),
    rhs: wp.array(dtype=wp.vec3),
    diag: wp.array(dtype=wp.mat33),
    ordered: int,
    rhs_parts: wp.array(dtype=wp.vec3),
    diag_parts: wp.array(dtype=wp.mat33),
):
    """Per element at ``x``: ``R = polar(F)`` (stored), the elastic force
    ``-R K_e (R^T x_e - X_e) = -V R sigma(R^T F - I) g_a`` added to ``rhs`` (the Newton-form
    residual), and the diagonal blocks ``R K_aa R^T`` added to ``diag`` (block-Jacobi).
    ``ordered``: stored per corner in ``rhs_parts[4 e + a]``, ``diag_parts[4 e + a]`` instead, for
    :func:`fem_node_terms_kernel` to sum per node in a fixed order (float atomics on CUDA sum in
    the order the threads run: two runs differ in the last bits)."""
    e = wp.tid()
    t = tets[e]
    Di = Dm_inv[e]
    F = edge_matrix_d(x, t) * Di
    R = polar_rotation(F)
    rotation[e] = R
    lm = lame_parameters(material[0], material[1])
    mu = lm[0]
    lam = lm[1]
    V = volume[e]
    Rt = wp.transpose(R)
    I3 = wp.identity(n=3, dtype=float)
    P = R * element_stress(Rt * F - I3, mu, lam)
    for a in range(4):
        ga = shape_gradient(Di, a)
        Kaa = V * (mu * wp.dot(ga, ga) * I3 + mu * wp.outer(ga, ga) + lam * wp.outer(ga, ga))
        if ordered != 0:
            rhs_parts[4 * e + a] = -V * (P * ga)
            diag_parts[4 * e + a] = R * Kaa * Rt
        else:
            wp.atomic_add(rhs, t[a], -V * (P * ga))
            wp.atomic_add(diag, t[a], R * Kaa * Rt)


@wp.kernel
def fem_element_matvec_kernel(
    p: wp.array(dtype=wp.vec3),
    tets: wp.array(dtype=wp.vec4i),
    Dm_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    material: wp.array(dtype=float),
    rotation: wp.array(dtype=wp.mat33),
    out: wp.array(dtype=wp.vec3),
):
    """Matrix-free warped stiffness: ``out += sum_e R K_e R^T p_e``. The element's strain is formed
    from differences of ``p``, so rigid translations give exactly zero (an assembled float32 matrix
    only approximately, which spoils the soft bending modes of a slender beam)."""
    e = wp.tid()
    t = tets[e]
    Di = Dm_inv[e]
    R = rotation[e]
    lm = lame_parameters(material[0], material[1])
    V = volume[e]
    G = wp.transpose(R) * deformation_gradient(p, t, Di)
    P = R * element_stress(G, lm[0], lm[1])
    for a in range(4):
        wp.atomic_add(out, t[a], V * (P * shape_gradient(Di, a)))


@wp.kernel
def fem_constraint_matvec_kernel(
    p: wp.array(dtype=wp.vec3),
    con_nodes: wp.array(dtype=wp.vec4i),
    con_bary: wp.array(dtype=wp.vec4),
    con_stiffness: wp.array(dtype=float),
    con_proj: wp.array(dtype=wp.mat33),
    out: wp.array(dtype=wp.vec3),
):
    """Penalty part of the matrix: ``out_a += k w_a P sum_b w_b p_b``."""
    s = wp.tid()
    n = con_nodes[s]
    w = con_bary[s]
    q = con_stiffness[s] * (con_proj[s] * (w[0] * p[n[0]] + w[1] * p[n[1]] + w[2] * p[n[2]] + w[3] * p[n[3]]))
    for a in range(4):
        wp.atomic_add(out, n[a], w[a] * q)


@wp.kernel
def fem_dot_kernel(a: wp.array(dtype=wp.vec3), b: wp.array(dtype=wp.vec3), out: wp.array(dtype=float)):
    i = wp.tid()
    wp.atomic_add(out, 0, wp.dot(a[i], b[i]))


@wp.kernel
def fem_assemble_bsr_kernel(
    x: wp.array(dtype=wp.vec3d),
    tets: wp.array(dtype=wp.vec4i),
    Dm_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    material: wp.array(dtype=float),
    rotation: wp.array(dtype=wp.mat33),
    block_index: wp.array(dtype=int),
    values: wp.array(dtype=wp.mat33),
):
    """Assembled warped stiffness blocks ``R K_ab R^T`` (export / comparison with scipy)."""
    e = wp.tid()
    t = tets[e]
    Di = Dm_inv[e]
    R = rotation[e]
    lm = lame_parameters(material[0], material[1])
    mu = lm[0]
    lam = lm[1]
    V = volume[e]
    Rt = wp.transpose(R)
    I3 = wp.identity(n=3, dtype=float)
    for a in range(4):
        ga = shape_gradient(Di, a)
        for b in range(4):
            gb = shape_gradient(Di, b)
            Kab = V * (mu * wp.dot(ga, gb) * I3 + mu * wp.outer(gb, ga) + lam * wp.outer(ga, gb))
            wp.atomic_add(values, block_index[e * 16 + a * 4 + b], R * Kab * Rt)


@wp.kernel
def fem_constraint_forces_kernel(
    x: wp.array(dtype=wp.vec3d),
    con_nodes: wp.array(dtype=wp.vec4i),
    con_bary: wp.array(dtype=wp.vec4),
    con_stiffness: wp.array(dtype=float),
    con_proj: wp.array(dtype=wp.mat33),
    targets: wp.array(dtype=wp.vec3),
    rhs: wp.array(dtype=wp.vec3),
    diag: wp.array(dtype=wp.mat33),
    ordered: int,
    part_base: int,
    rhs_parts: wp.array(dtype=wp.vec3),
    diag_parts: wp.array(dtype=wp.mat33),
):
    """Penalty ``k/2 (p - t)^T P (p - t)`` of one embedded point ``p = sum_a w_a x_a`` (``P = I``
    for a point, ``n n^T`` for a constraint along one direction only): force ``-k w_a P (p - t)``,
    diagonal blocks ``k w_a^2 P``; ``ordered``: stored at ``part_base + 4 s + a`` (as the elements')."""
    s = wp.tid()
    n = con_nodes[s]
    w = con_bary[s]
    k = con_stiffness[s]
    P = con_proj[s]
    d = P * wp.vec3(embed_d(x, n, w) - wp.vec3d(targets[s]))
    for a in range(4):
        if ordered != 0:
            rhs_parts[part_base + 4 * s + a] = -(k * w[a]) * d
            diag_parts[part_base + 4 * s + a] = (k * w[a] * w[a]) * P
        else:
            wp.atomic_add(rhs, n[a], -(k * w[a]) * d)
            wp.atomic_add(diag, n[a], (k * w[a] * w[a]) * P)


@wp.kernel
def fem_node_terms_kernel(
    proximal: wp.array(dtype=float),
    f_ext: wp.array(dtype=wp.vec3),
    ordered: int,
    gather_start: wp.array(dtype=int),
    gather_slot: wp.array(dtype=int),
    rhs_parts: wp.array(dtype=wp.vec3),
    diag_parts: wp.array(dtype=wp.mat33),
    rhs: wp.array(dtype=wp.vec3),
    diag: wp.array(dtype=wp.mat33),
):
    """Proximal term ``alpha/2 |x - x_k|^2`` (no force at ``x_k``: no bias at the solution) and the
    external loads; ``ordered``: first node ``i``'s element and constraint parts summed in the
    order ``gather_slot[gather_start[i]:gather_start[i + 1]]`` (the elements', then the
    constraints', each in index order: the order of the CPU's atomics, hence its bits)."""
    i = wp.tid()
    if ordered != 0:
        f = wp.vec3(0.0)
        D = wp.mat33(0.0)
        for m in range(gather_start[i], gather_start[i + 1]):
            j = gather_slot[m]
            f = f + rhs_parts[j]
            D = D + diag_parts[j]
        rhs[i] = f
        diag[i] = D
    diag[i] = diag[i] + proximal[i] * wp.identity(n=3, dtype=float)  # diag is not differentiated
    wp.atomic_add(rhs, i, f_ext[i])


@wp.kernel
def fem_add_kernel(x: wp.array(dtype=wp.vec3d), dx: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3d)):
    i = wp.tid()
    out[i] = x[i] + wp.vec3d(dx[i])


@wp.kernel
def fem_block_jacobi_kernel(diag: wp.array(dtype=wp.mat33), inv_diag: wp.array(dtype=wp.mat33)):
    i = wp.tid()
    D = diag[i]
    if wp.abs(wp.determinant(D)) > 0.0:
        inv_diag[i] = wp.inverse(D)
    else:
        inv_diag[i] = wp.identity(n=3, dtype=float)


@wp.kernel
def fem_block_diag_mv_kernel(
    inv_diag: wp.array(dtype=wp.mat33),
    x: wp.array(dtype=wp.vec3),
    y: wp.array(dtype=wp.vec3),
    z: wp.array(dtype=wp.vec3),
    alpha: float,
    beta: float,
):
    """``z = alpha * M x + beta * y`` with the block-Jacobi inverse ``M``."""
    i = wp.tid()
    mx = alpha * (inv_diag[i] * x[i])
    if beta != 0.0:
        mx = mx + beta * y[i]
    z[i] = mx


@wp.kernel
def fem_accumulate_vec3_kernel(src: wp.array(dtype=wp.vec3), dst: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    dst[i] = dst[i] + src[i]


# ---------------------------------------------------------------------------------------------
# Energy, forces, embedded points


@wp.kernel
def fem_energy_kernel(
    x: wp.array(dtype=wp.vec3d),
    tets: wp.array(dtype=wp.vec4i),
    Dm_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    material: wp.array(dtype=float),
    energy: wp.array(dtype=float),
    forces: wp.array(dtype=wp.vec3),
):
    """Co-rotated elastic energy (J, summed into ``energy[0]``) and nodal forces ``-dE/dx`` (N)."""
    e = wp.tid()
    t = tets[e]
    Di = Dm_inv[e]
    F = edge_matrix_d(x, t) * Di
    R = polar_rotation(F)
    S = wp.transpose(R) * F
    eps = 0.5 * (S + wp.transpose(S)) - wp.identity(n=3, dtype=float)
    lm = lame_parameters(material[0], material[1])
    tr = wp.trace(eps)
    V = volume[e]
    wp.atomic_add(energy, 0, V * (lm[0] * wp.ddot(eps, eps) + 0.5 * lm[1] * tr * tr))
    P = R * (2.0 * lm[0] * eps + lm[1] * tr * wp.identity(n=3, dtype=float))
    for a in range(4):
        wp.atomic_add(forces, t[a], -V * (P * shape_gradient(Di, a)))


@wp.kernel
def fem_embed_kernel(
    x: wp.array(dtype=wp.vec3d),
    nodes: wp.array(dtype=wp.vec4i),
    bary: wp.array(dtype=wp.vec4),
    out: wp.array(dtype=wp.vec3),
):
    """Points embedded in tetrahedra: ``out[p] = sum_a bary[p][a] x[nodes[p][a]]``."""
    p = wp.tid()
    out[p] = wp.vec3(embed_d(x, nodes[p], bary[p]))


@wp.kernel
def fem_rigid_transform_kernel(
    X: wp.array(dtype=wp.vec3d),
    R: wp.mat33d,
    t: wp.vec3d,
    out: wp.array(dtype=wp.vec3d),
):
    i = wp.tid()
    out[i] = R * X[i] + t


@wp.kernel
def fem_store_int_kernel(src: wp.array(dtype=int), index: int, dst: wp.array(dtype=int)):
    dst[index] = src[0]


@wp.func
def rigid_fit_weight(con_stiffness: wp.array(dtype=float), con_proj: wp.array(dtype=wp.mat33), s: int):
    k = con_stiffness[s]
    if wp.trace(con_proj[s]) < 2.5:
        k = 0.0  # directional constraints do not pin points
    return k


@wp.kernel
def fem_rigid_fit_kernel(
    x: wp.array(dtype=wp.vec3d),
    con_nodes: wp.array(dtype=wp.vec4i),
    con_bary: wp.array(dtype=wp.vec4),
    con_stiffness: wp.array(dtype=float),
    con_proj: wp.array(dtype=wp.mat33),
    targets: wp.array(dtype=wp.vec3),
    count: int,
    regularisation: float,
    lanes: int,
    transform: wp.array(dtype=wp.mat33),
    translation: wp.array(dtype=wp.vec3),
):
    """One block of ``lanes`` threads: the rigid motion (weighted Kabsch) taking the constrained
    points to their targets (lane ``l`` sums constraints ``l, l + lanes, ...``; one thread for all
    took 90 us on the H200 at the pipeline's 2k constraints).

    ``H + reg |H| I`` prefers the identity where the points leave a rotation undetermined (a straight
    shaft's twist), so the fit never spins the mesh about its axis.
    """
    lane = wp.tid()
    wsum = float(0.0)
    cp = wp.vec3(0.0)
    ct = wp.vec3(0.0)
    for s in range(lane, count, lanes):
        k = rigid_fit_weight(con_stiffness, con_proj, s)
        if k > 0.0:
            p = wp.vec3(embed_d(x, con_nodes[s], con_bary[s]))
            wsum += k
            cp += k * p
            ct += k * targets[s]
    if lanes > 1:
        wsum = wp.tile_sum(wp.tile(wsum))[0]
        cp = wp.tile_sum(wp.tile(cp, preserve_type=True))[0]
        ct = wp.tile_sum(wp.tile(ct, preserve_type=True))[0]
    R = wp.identity(n=3, dtype=float)
    shift = wp.vec3(0.0)
    if wsum > 0.0:  # the same on every lane: all or none reach the reduction below
        cp = cp / wsum
        ct = ct / wsum
        H = wp.mat33(0.0)
        for s in range(lane, count, lanes):
            k = rigid_fit_weight(con_stiffness, con_proj, s)
            if k > 0.0:
                p = wp.vec3(embed_d(x, con_nodes[s], con_bary[s]))
                H += (k / wsum) * wp.outer(p - cp, targets[s] - ct)
        if lanes > 1:
            H = wp.tile_sum(wp.tile(H, preserve_type=True))[0]
        H += regularisation * wp.sqrt(wp.ddot(H, H)) * wp.identity(n=3, dtype=float)
        # Kabsch: with H = U S V^T the rotation is V U^T, the polar rotation of H^T
        R = polar_rotation_svd(wp.transpose(H))
        shift = ct - R * cp
    if lane == 0:
        transform[0] = R
        translation[0] = shift


@wp.kernel
def fem_apply_rigid_kernel(transform: wp.array(dtype=wp.mat33), translation: wp.array(dtype=wp.vec3),
                           x: wp.array(dtype=wp.vec3d)):
    i = wp.tid()
    R = wp.mat33d(transform[0])
    x[i] = R * x[i] + wp.vec3d(translation[0])


@wp.func
def minimal_rotation(a: wp.vec3, b: wp.vec3):
    """The smallest rotation taking unit ``a`` to unit ``b`` (Rodrigues; ``a = -b`` not handled)."""
    v = wp.cross(a, b)
    c = wp.dot(a, b)
    K = wp.skew(v)
    return wp.identity(n=3, dtype=float) + K + (1.0 / wp.max(1.0 + c, 1.0e-6)) * (K * K)


@wp.kernel
def fem_curve_predictor_kernel(
    node_arc: wp.array(dtype=float),
    node_offset: wp.array(dtype=wp.vec3),
    curve: wp.array(dtype=wp.vec3),
    curve_s0: float,
    curve_ds: float,
    count: int,
    pose_rotation: wp.array(dtype=wp.mat33),
    x: wp.array(dtype=wp.vec3d),
):
    """Kinematic warm start: each node rides the curve, ``x = c(s) + Q(s) R o`` with ``s`` its arc
    length, ``o`` its rest offset from the shaft axis, ``R`` the template's rigid rotation and
    ``Q(s)`` the smallest rotation from the rigid shaft axis to the curve's tangent (plane sections,
    no twist). The FEM iterations then start next to their solution."""
    i = wp.tid()
    s = node_arc[i]
    f = (s - curve_s0) / curve_ds
    j = wp.clamp(int(wp.floor(f)), 0, count - 2)
    u = f - float(j)  # outside [0, 1] past the ends: linear extrapolation along the end segment
    c = wp.float64(1.0 - u) * wp.vec3d(curve[j]) + wp.float64(u) * wp.vec3d(curve[j + 1])
    # tangents at the two samples (one-sided at the ends)
    ja = wp.max(j - 1, 0)
    jb = wp.min(j + 2, count - 1)
    t0 = wp.normalize(curve[j + 1] - curve[ja])
    t1 = wp.normalize(curve[jb] - curve[j])
    uc = wp.clamp(u, 0.0, 1.0)
    t = wp.normalize((1.0 - uc) * t0 + uc * t1)
    R = pose_rotation[0]
    axis = R * wp.vec3(0.0, 0.0, 1.0)
    Q = minimal_rotation(axis, t)
    x[i] = c + wp.vec3d(Q * (R * node_offset[i]))


@wp.kernel
def fem_shift_by_prediction_kernel(now: wp.array(dtype=wp.vec3d), before: wp.array(dtype=wp.vec3d),
                                   x: wp.array(dtype=wp.vec3d)):
    """``x += now - before``: the last frame's solution moved by the change of the kinematic bend,
    so the FEM's own correction to the kinematics carries over from frame to frame."""
    i = wp.tid()
    x[i] = x[i] + (now[i] - before[i])
    before[i] = now[i]


@wp.kernel
def fem_curve_targets_kernel(
    curve: wp.array(dtype=wp.vec3),
    count: int,
    arc: wp.array(dtype=float),
    num_curve: int,
    twist_arc: wp.array(dtype=float),
    k_curve: float,
    k_twist: float,
    targets: wp.array(dtype=wp.vec3),
    stiffness: wp.array(dtype=float),
):
    """The constraints of a bend curve (``count`` samples from the butt), one thread each: curve
    point ``i < num_curve`` gets the curve at arc length ``arc[i]`` (``resample_curve``: linear
    between samples, extrapolated along the last segment) and ``k_curve`` if the curve reaches it,
    else 0; twist point ``j = i - num_curve`` gets ``k_twist`` if ``twist_arc[j]`` is at most the
    last reached curve point's arc length, else 0. (O(count) per thread: a few hundred samples.)"""
    i = wp.tid()
    total = float(0.0)
    for m in range(count - 1):
        total += wp.length(curve[m + 1] - curve[m])
    if i < num_curve:
        s = arc[i]
        cum = float(0.0)
        idx = int(0)
        start = float(0.0)
        for m in range(count - 1):
            if cum <= s:
                idx = m
                start = cum
            cum += wp.length(curve[m + 1] - curve[m])
        d = curve[idx + 1] - curve[idx]
        t = (s - start) / wp.max(wp.length(d), 1.0e-12)
        targets[i] = curve[idx] + t * d
        k = float(0.0)
        if s <= total + 1.0e-9:
            k = k_curve
        stiffness[i] = k
    else:
        end = float(0.0)
        for m in range(num_curve):
            if arc[m] <= total + 1.0e-9:
                end = wp.max(end, arc[m])
        k = float(0.0)
        if twist_arc[i - num_curve] <= end:
            k = k_twist
        stiffness[i] = k


@wp.kernel
def fem_twist_constraints_kernel(
    arc: wp.array(dtype=float),
    offset: wp.array(dtype=wp.vec3),
    curve: wp.array(dtype=wp.vec3),
    curve_s0: float,
    curve_ds: float,
    count: int,
    pose_rotation: wp.array(dtype=wp.mat33),
    targets: wp.array(dtype=wp.vec3),
    proj: wp.array(dtype=wp.mat33),
):
    """Twist constraints: an off-axis point of a section, held only along the direction a twist
    about the curve's tangent would move it, at the kinematic bend's position (the pose's twist)."""
    i = wp.tid()
    s = arc[i]
    f = (s - curve_s0) / curve_ds
    j = wp.clamp(int(wp.floor(f)), 0, count - 2)
    u = f - float(j)
    c = (1.0 - u) * curve[j] + u * curve[j + 1]
    ja = wp.max(j - 1, 0)
    jb = wp.min(j + 2, count - 1)
    uc = wp.clamp(u, 0.0, 1.0)
    t = wp.normalize((1.0 - uc) * wp.normalize(curve[j + 1] - curve[ja]) + uc * wp.normalize(curve[jb] - curve[j]))
    R = pose_rotation[0]
    r = minimal_rotation(R * wp.vec3(0.0, 0.0, 1.0), t) * (R * offset[i])
    targets[i] = c + r
    d = wp.normalize(wp.cross(t, r))
    proj[i] = wp.outer(d, d)


@wp.kernel
def fem_matvec_kernel(
    p: wp.array(dtype=wp.vec3),
    tets: wp.array(dtype=wp.vec4i),
    Dm_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    material: wp.array(dtype=float),
    rotation: wp.array(dtype=wp.mat33),
    num_tets: int,
    con_nodes: wp.array(dtype=wp.vec4i),
    con_bary: wp.array(dtype=wp.vec4),
    con_stiffness: wp.array(dtype=float),
    con_proj: wp.array(dtype=wp.mat33),
    num_constraints: int,
    out: wp.array(dtype=wp.vec3),
):
    """Fused matrix-free product (one launch): thread ``i`` adds element ``i``'s ``R K_e R^T p_e``
    and constraint ``i``'s ``k w P w^T p`` to ``out`` (launched over ``max(T, S)`` threads). Used in
    the CG loop only (not differentiated; the tape uses the two separate kernels)."""
    i = wp.tid()
    if i < num_tets:
        t = tets[i]
        Di = Dm_inv[i]
        R = rotation[i]
        lm = lame_parameters(material[0], material[1])
        G = wp.transpose(R) * deformation_gradient(p, t, Di)
        P = R * element_stress(G, lm[0], lm[1])
        V = volume[i]
        for a in range(4):
            wp.atomic_add(out, t[a], V * (P * shape_gradient(Di, a)))
    if i < num_constraints:
        n = con_nodes[i]
        w = con_bary[i]
        q = con_stiffness[i] * (con_proj[i] * (w[0] * p[n[0]] + w[1] * p[n[1]] + w[2] * p[n[2]] + w[3] * p[n[3]]))
        for a in range(4):
            wp.atomic_add(out, n[a], w[a] * q)


@wp.kernel
def fem_matvec_finish_reset_kernel(
    Ap: wp.array(dtype=wp.vec3),
    p: wp.array(dtype=wp.vec3),
    proximal: wp.array(dtype=float),
    y: wp.array(dtype=wp.vec3),
    z: wp.array(dtype=wp.vec3),
    alpha: float,
    beta: float,
):
    """``z = alpha (Ap + prox p) + beta y``, then ``Ap = 0`` for the next product (saves a memset)."""
    i = wp.tid()
    v = alpha * (Ap[i] + proximal[i] * p[i])
    if beta != 0.0:
        v = v + beta * y[i]
    Ap[i] = wp.vec3(0.0)
    z[i] = v


# ---------------------------------------------------------------------------------------------
# Two-level preconditioner: block Jacobi (3x3 node blocks) plus a coarse correction on the rigid
# modes of node aggregates (slices along the shaft and the blade), additive:
#     M^-1 r = D^-1 r + P Ac^-1 P^T r,   Ac = P^T A P,
# P's six columns per aggregate ``j`` are the translations and the infinitesimal rotations about
# its centroid ``c_j`` at the current positions: ``(P c)_i = t_j + w_j x (x_i - c_j)``. Aggregates
# are numbered so that every element (and every constraint tet) touches slices ``j`` and ``j + 1`` at
# most: ``Ac`` is block tridiagonal with 6x6 blocks ``D[j]`` (diagonal) and ``O[j]`` (block ``(j+1, j)``).
# The coarse problem is float64 (it carries the beam's ill-conditioned bending modes).

mat66d = wp.types.matrix(shape=(6, 6), dtype=wp.float64)
mat36d = wp.types.matrix(shape=(3, 6), dtype=wp.float64)
vec6d = wp.types.vector(length=6, dtype=wp.float64)


@wp.func
def rigid_basis(rho: wp.vec3d):
    """``Phi = [I | -[rho]x]`` (3x6): ``Phi (t, w) = t + w x rho``."""
    Phi = mat36d()
    one = wp.float64(1.0)
    Phi[0, 0] = one
    Phi[1, 1] = one
    Phi[2, 2] = one
    Phi[0, 4] = rho[2]
    Phi[0, 5] = -rho[1]
    Phi[1, 3] = -rho[2]
    Phi[1, 5] = rho[0]
    Phi[2, 3] = rho[1]
    Phi[2, 4] = -rho[0]
    return Phi


@wp.func
def strain_voigt(G: wp.mat33d):
    """``sym(G)`` as ``(e00, e11, e22, e01, e02, e12)``."""
    h = wp.float64(0.5)
    return vec6d(G[0, 0], G[1, 1], G[2, 2], h * (G[0, 1] + G[1, 0]), h * (G[0, 2] + G[2, 0]), h * (G[1, 2] + G[2, 1]))


@wp.func
def rigid_strains(Rt: wp.mat33d, s: wp.vec3d, M: wp.mat33d):
    """Rows: the rotated element strains of the six rigid modes of one aggregate, from
    ``s = sum_a g_a`` and ``M = sum_a rho_a g_a^T`` over the element's nodes in that aggregate
    (translation ``e_m``: ``G = e_m s^T``; rotation about ``e_m``: ``G = [e_m]x M``)."""
    e0 = wp.vec3d(wp.float64(1.0), wp.float64(0.0), wp.float64(0.0))
    e1 = wp.vec3d(wp.float64(0.0), wp.float64(1.0), wp.float64(0.0))
    e2 = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(1.0))
    return wp.matrix_from_rows(
        strain_voigt(Rt * wp.outer(e0, s)), strain_voigt(Rt * wp.outer(e1, s)), strain_voigt(Rt * wp.outer(e2, s)),
        strain_voigt(Rt * (wp.skew(e0) * M)), strain_voigt(Rt * (wp.skew(e1) * M)), strain_voigt(Rt * (wp.skew(e2) * M)))


@wp.func
def elastic_voigt_weights(mu: wp.float64, lam: wp.float64):
    """``W`` with ``eps_a^T W eps_b = 2 mu eps_a : eps_b + lam tr(eps_a) tr(eps_b)`` (Voigt rows)."""
    W = mat66d()
    for i in range(3):
        W[i, i] = wp.float64(2.0) * mu
        W[i + 3, i + 3] = wp.float64(4.0) * mu
        for j in range(3):
            W[i, j] = W[i, j] + lam
    return W


@wp.kernel
def fem_coarse_centroid_kernel(
    x: wp.array(dtype=wp.vec3d),
    agg_offsets: wp.array(dtype=int),
    agg_nodes: wp.array(dtype=int),
    lanes: int,
    centroid: wp.array(dtype=wp.vec3d),
    coarse_diag: wp.array(dtype=mat66d),
    coarse_off: wp.array(dtype=mat66d),
    coarse_rhs: wp.array(dtype=wp.float64),
):
    """Slice ``j``'s centroid, one block of ``lanes`` threads a slice (lane ``l`` sums its nodes
    ``l, l + lanes, ...``); also clears the slice's blocks of the coarse matrix (assembled next by
    atomics) and of the restriction buffer (three memsets fewer)."""
    t = wp.tid()
    j = t / lanes
    lane = t - j * lanes
    if lane == 0:
        coarse_diag[j] = mat66d()
        coarse_off[j] = mat66d()
        for m in range(6):
            coarse_rhs[6 * j + m] = wp.float64(0.0)
    c = wp.vec3d()
    start = agg_offsets[j]
    stop = agg_offsets[j + 1]
    for k in range(start + lane, stop, lanes):
        c += x[agg_nodes[k]]
    if lanes > 1:
        c = wp.tile_sum(wp.tile(c, preserve_type=True))[0]
    if lane == 0:
        centroid[j] = c / wp.float64(wp.max(stop - start, 1))


@wp.kernel
def fem_coarse_offset_kernel(
    x: wp.array(dtype=wp.vec3d),
    aggregate: wp.array(dtype=int),
    centroid: wp.array(dtype=wp.vec3d),
    offset: wp.array(dtype=wp.vec3d),
):
    i = wp.tid()
    offset[i] = x[i] - centroid[aggregate[i]]


@wp.kernel
def fem_coarse_element_kernel(
    tets: wp.array(dtype=wp.vec4i),
    Dm_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    material: wp.array(dtype=float),
    rotation: wp.array(dtype=wp.mat33),
    aggregate: wp.array(dtype=int),
    offset: wp.array(dtype=wp.vec3d),
    coarse_diag: wp.array(dtype=mat66d),
    coarse_off: wp.array(dtype=mat66d),
    ordered: int,
    parts: wp.array(dtype=mat66d),
):
    """Element ``e``'s part of ``P^T (R K_e R^T) P``: with ``eps_m`` the rotated strain of coarse mode
    ``m``, the bilinear form is ``V eps_m^T W eps_n`` (the same as ``fem_element_matvec_kernel``).
    ``ordered``: its three blocks (diagonal of its first slice, of the next, off-diagonal) stored
    in ``parts[3 e + 0..2]`` for :func:`fem_coarse_gather_kernel` instead of float atomics."""
    e = wp.tid()
    t = tets[e]
    Di = Dm_inv[e]
    j0 = wp.min(wp.min(aggregate[t[0]], aggregate[t[1]]), wp.min(aggregate[t[2]], aggregate[t[3]]))
    s0 = wp.vec3d()
    s1 = wp.vec3d()
    M0 = wp.mat33d()
    M1 = wp.mat33d()
    spans = int(0)
    for a in range(4):
        n = t[a]
        ga = wp.vec3d(shape_gradient(Di, a))
        G = wp.outer(offset[n], ga)
        if aggregate[n] == j0:
            s0 += ga
            M0 += G
        else:
            s1 += ga
            M1 += G
            spans = 1
    lm = lame_parameters(material[0], material[1])
    W = wp.float64(volume[e]) * elastic_voigt_weights(wp.float64(lm[0]), wp.float64(lm[1]))
    Rt = wp.transpose(wp.mat33d(rotation[e]))
    E0 = rigid_strains(Rt, s0, M0)
    WE0 = W * wp.transpose(E0)
    if ordered != 0:
        parts[3 * e] = E0 * WE0
    else:
        wp.atomic_add(coarse_diag, j0, E0 * WE0)
    if spans == 1:
        E1 = rigid_strains(Rt, s1, M1)
        if ordered != 0:
            parts[3 * e + 1] = E1 * (W * wp.transpose(E1))
            parts[3 * e + 2] = E1 * WE0
        else:
            wp.atomic_add(coarse_diag, j0 + 1, E1 * (W * wp.transpose(E1)))
            wp.atomic_add(coarse_off, j0, E1 * WE0)


@wp.kernel
def fem_coarse_constraint_kernel(
    con_nodes: wp.array(dtype=wp.vec4i),
    con_bary: wp.array(dtype=wp.vec4),
    con_stiffness: wp.array(dtype=float),
    con_proj: wp.array(dtype=wp.mat33),
    aggregate: wp.array(dtype=int),
    offset: wp.array(dtype=wp.vec3d),
    coarse_diag: wp.array(dtype=mat66d),
    coarse_off: wp.array(dtype=mat66d),
    ordered: int,
    part_base: int,
    parts: wp.array(dtype=mat66d),
):
    """Penalty part ``k psi_J^T P psi_J'`` with ``psi_J = sum_{a in J} w_a Phi_a`` (``ordered``: in
    ``parts[part_base + 3 s + 0..2]``, as the elements')."""
    s = wp.tid()
    n = con_nodes[s]
    w = con_bary[s]
    j0 = wp.min(wp.min(aggregate[n[0]], aggregate[n[1]]), wp.min(aggregate[n[2]], aggregate[n[3]]))
    psi0 = mat36d()
    psi1 = mat36d()
    spans = int(0)
    for a in range(4):
        Phi = wp.float64(w[a]) * rigid_basis(offset[n[a]])
        if aggregate[n[a]] == j0:
            psi0 += Phi
        else:
            psi1 += Phi
            spans = 1
    P = wp.float64(con_stiffness[s]) * wp.mat33d(con_proj[s])
    Ppsi0 = P * psi0
    if ordered != 0:
        parts[part_base + 3 * s] = wp.transpose(psi0) * Ppsi0
    else:
        wp.atomic_add(coarse_diag, j0, wp.transpose(psi0) * Ppsi0)
    if spans == 1:
        if ordered != 0:
            parts[part_base + 3 * s + 1] = wp.transpose(psi1) * (P * psi1)
            parts[part_base + 3 * s + 2] = wp.transpose(psi1) * Ppsi0
        else:
            wp.atomic_add(coarse_diag, j0 + 1, wp.transpose(psi1) * (P * psi1))
            wp.atomic_add(coarse_off, j0, wp.transpose(psi1) * Ppsi0)


@wp.kernel
def fem_coarse_node_kernel(
    proximal: wp.array(dtype=float),
    aggregate: wp.array(dtype=int),
    offset: wp.array(dtype=wp.vec3d),
    coarse_diag: wp.array(dtype=mat66d),
    ordered: int,
    part_base: int,
    parts: wp.array(dtype=mat66d),
):
    """Proximal part ``alpha_i Phi_i^T Phi_i`` (``ordered``: in ``parts[part_base + i]``)."""
    i = wp.tid()
    a = proximal[i]
    if a != 0.0:
        Phi = rigid_basis(offset[i])
        if ordered != 0:
            parts[part_base + i] = wp.float64(a) * (wp.transpose(Phi) * Phi)
        else:
            wp.atomic_add(coarse_diag, aggregate[i], wp.float64(a) * (wp.transpose(Phi) * Phi))


@wp.kernel
def fem_coarse_gather_kernel(
    parts: wp.array(dtype=mat66d),
    start: wp.array(dtype=int),
    slot: wp.array(dtype=int),
    num_slices: int,
    lanes: int,
    coarse_diag: wp.array(dtype=mat66d),
    coarse_off: wp.array(dtype=mat66d),
):
    """The coarse matrix's blocks from the element, penalty and proximal kernels' ``parts`` in a fixed
    order: block ``b`` (diagonal block ``b``; from ``num_slices`` on, off-diagonal block
    ``b - num_slices``) sums the parts ``slot[start[b]:start[b + 1]]`` by a block of ``lanes`` threads
    (each its stride, then a tile sum) or one thread (the list's order: the CPU atomics', hence its
    bits)."""
    t = wp.tid()
    b = t / lanes
    lane = t - b * lanes
    acc = mat66d()
    for m in range(start[b] + lane, start[b + 1], lanes):
        acc = acc + parts[slot[m]]
    if lanes > 1:
        acc = wp.tile_sum(wp.tile(acc, preserve_type=True))[0]
    if lane == 0:
        if b >= num_slices:
            coarse_off[b - num_slices] = acc
        else:
            coarse_diag[b] = acc


@wp.func
def cholesky66(M: mat66d):
    """Lower Cholesky factor of a symmetric 6x6 matrix, stored with the reciprocals of its diagonal
    (so that the sweeps multiply instead of dividing: float64 division is slow on a GPU thread). A
    non-positive pivot (a rigid mode that the aggregate's nodes do not span, e.g. collinear nodes)
    is replaced by a tiny one."""
    L = mat66d()
    scale = wp.float64(1.0e-300)
    for i in range(6):
        scale = wp.max(scale, wp.abs(M[i, i]))
    for j in range(6):
        s = M[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        r = wp.float64(1.0) / wp.sqrt(wp.max(s, wp.float64(1.0e-14) * scale))
        for i in range(j + 1, 6):
            v = M[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v * r
        L[j, j] = r
    return L


@wp.func
def forward66(L: mat66d, b: vec6d):
    """``L^-1 b`` for lower-triangular ``L`` stored as by :func:`cholesky66`."""
    y = vec6d()
    for i in range(6):
        v = b[i]
        for k in range(i):
            v -= L[i, k] * y[k]
        y[i] = v * L[i, i]
    return y


@wp.func
def backward66(L: mat66d, b: vec6d):
    """``L^-T b`` for lower-triangular ``L`` stored as by :func:`cholesky66`."""
    y = vec6d()
    for ii in range(6):
        i = 5 - ii
        v = b[i]
        for k in range(i + 1, 6):
            v -= L[k, i] * y[k]
        y[i] = v * L[i, i]
    return y


@wp.kernel
def fem_coarse_factor_kernel(
    coarse_diag: wp.array(dtype=mat66d),
    coarse_off: wp.array(dtype=mat66d),
    count: int,
    factor_diag: wp.array(dtype=mat66d),
    factor_off: wp.array(dtype=mat66d),
):
    """One thread: block Cholesky of the block-tridiagonal coarse matrix, ``Ac = L L^T`` with
    ``L`` block lower bidiagonal: ``B_j = O_{j-1} L_{j-1}^-T`` (``factor_off[j]``, block ``(j, j-1)``)
    and ``L_j L_j^T = D_j - B_j B_j^T`` (``factor_diag[j]``)."""
    for j in range(count):
        S = coarse_diag[j]
        if j > 0:
            O = coarse_off[j - 1]
            Lp = factor_diag[j - 1]
            B = wp.matrix_from_rows(forward66(Lp, O[0]), forward66(Lp, O[1]), forward66(Lp, O[2]),
                                    forward66(Lp, O[3]), forward66(Lp, O[4]), forward66(Lp, O[5]))
            factor_off[j] = B
            S = S - B * wp.transpose(B)
        factor_diag[j] = cholesky66(S)


@wp.func
def coarse_sweeps(factor_diag: wp.array(dtype=mat66d), factor_off: wp.array(dtype=mat66d), count: int,
                  y: wp.array(dtype=wp.float64), stride: int, offset: int, first: int):
    """In place ``y <- Ac^-1 y`` for the factor, ``y``'s block ``j`` at ``(6 j + m) * stride + offset``;
    ``y``'s blocks before ``first`` are zero (the forward sweep starts there)."""
    prev = vec6d()
    for j in range(first, count):
        r = vec6d()
        for m in range(6):
            r[m] = y[(6 * j + m) * stride + offset]
        if j > first:
            r = r - factor_off[j] * prev
        prev = forward66(factor_diag[j], r)
        for m in range(6):
            y[(6 * j + m) * stride + offset] = prev[m]
    nxt = vec6d()
    for jj in range(count):
        j = count - 1 - jj
        r = vec6d()
        for m in range(6):
            r[m] = y[(6 * j + m) * stride + offset]
        if jj > 0:
            r = r - wp.transpose(factor_off[j + 1]) * nxt
        nxt = backward66(factor_diag[j], r)
        for m in range(6):
            y[(6 * j + m) * stride + offset] = nxt[m]


@wp.kernel
def fem_coarse_solve_kernel(factor_diag: wp.array(dtype=mat66d), factor_off: wp.array(dtype=mat66d), count: int,
                            y: wp.array(dtype=wp.float64)):
    """One thread: ``y <- Ac^-1 y`` by the block forward and backward sweeps (CPU path)."""
    coarse_sweeps(factor_diag, factor_off, count, y, 1, 0, 0)


@wp.kernel
def fem_coarse_inverse_kernel(factor_diag: wp.array(dtype=mat66d), factor_off: wp.array(dtype=mat66d), count: int,
                              inverse: wp.array(dtype=wp.float64)):
    """Thread ``c``: column ``c`` of ``Ac^-1`` into ``inverse`` (n x n, row-major), by the sweeps on
    the unit vector (consecutive threads touch consecutive addresses). CUDA path: the coarse solve
    in the CG loop is then one parallel matrix-vector product."""
    c = wp.tid()
    n = 6 * count
    for i in range(n):
        inverse[i * n + c] = wp.float64(0.0)
    inverse[c * n + c] = wp.float64(1.0)
    coarse_sweeps(factor_diag, factor_off, count, inverse, n, c, c / 6)  # L^-1 e_c is zero above block c / 6


@wp.kernel
def fem_coarse_dense_mv_kernel(inverse: wp.array(dtype=wp.float64), rhs: wp.array(dtype=wp.float64),
                               n: int, out: wp.array(dtype=wp.float64)):
    """``out = Ac^-1 rhs`` with the explicit (symmetric) inverse: thread ``i`` reads column ``i``."""
    i = wp.tid()
    v = wp.float64(0.0)
    for k in range(n):
        v += inverse[k * n + i] * rhs[k]
    out[i] = v


@wp.kernel
def fem_coarse_restrict_kernel(
    r: wp.array(dtype=wp.vec3),
    aggregate: wp.array(dtype=int),
    offset: wp.array(dtype=wp.vec3d),
    out: wp.array(dtype=wp.float64),
):
    """``out += P^T r``: per aggregate the force ``sum r_i`` and moment ``sum rho_i x r_i``."""
    i = wp.tid()
    j = 6 * aggregate[i]
    f = wp.vec3d(r[i])
    q = wp.cross(offset[i], f)
    for m in range(3):
        wp.atomic_add(out, j + m, f[m])
        wp.atomic_add(out, j + 3 + m, q[m])


@wp.kernel
def fem_two_level_apply_kernel(
    inv_diag: wp.array(dtype=wp.mat33),
    x: wp.array(dtype=wp.vec3),
    y: wp.array(dtype=wp.vec3),
    z: wp.array(dtype=wp.vec3),
    alpha: float,
    beta: float,
    aggregate: wp.array(dtype=int),
    offset: wp.array(dtype=wp.vec3d),
    coarse: wp.array(dtype=wp.float64),
    num_nodes: int,
    coarse_rhs: wp.array(dtype=wp.float64),
):
    """``z = alpha (D^-1 x + P yc) + beta y`` with the coarse solution ``yc`` (``coarse``), then
    ``coarse_rhs = 0`` for the next restriction (saves a memset; launched over
    ``max(V, len(coarse_rhs))`` threads)."""
    i = wp.tid()
    if i < coarse_rhs.shape[0]:
        coarse_rhs[i] = wp.float64(0.0)
    if i < num_nodes:
        j = 6 * aggregate[i]
        t = wp.vec3d(coarse[j], coarse[j + 1], coarse[j + 2])
        w = wp.vec3d(coarse[j + 3], coarse[j + 4], coarse[j + 5])
        v = alpha * (inv_diag[i] * x[i] + wp.vec3(t + wp.cross(w, offset[i])))
        if beta != 0.0:
            v = v + beta * y[i]
        z[i] = v


# ---------------------------------------------------------------------------------------------
# Fused preconditioned CG (the solver's CG loop; three or four launches per iteration, no host sync).
#
# Iteration k is ``fem_cg_matvec_kernel`` (``q = A p'`` and ``p'^T A p'`` with the new search
# direction ``p' = z + beta p`` formed on the fly), ``fem_cg_update_kernel`` (``p = p'``,
# ``x += alpha p``, ``r -= alpha q``, the block-Jacobi part ``zj = D^-1 r``, ``r.r``, ``r.zj`` and the
# restriction ``P^T r``) and one of the coarse kernels (``yc = Ac^-1 P^T r``, ``(P^T r).yc``, and in
# thread 0 the convergence test). ``z = zj + P yc`` is never stored: the next iteration forms it
# where it reads it. The scalars are float64 (``CG_*`` slots of ``scalars``), reduced per block
# (``block_add``) and rotated over three slots by the iteration count, so that no launch is
# needed to clear or copy them: iteration k reads ``rz`` of slots k and k - 1 and accumulates
# slot k + 1, which its matvec clears first (that slot, as k - 2, was read last by the update of
# iteration k - 1). ``state`` is ``(iteration for matvec/update, iteration for the coarse kernel,
# condition)``: the coarse kernel writes the first, the matvec the second, so no kernel writes an
# index that its own threads read. Every kernel is a no-op once the condition is 0, so a fixed
# schedule of iterations (no conditional graph nodes) gives the same result.

CG_RR = wp.constant(0)  # r.r after k updates, slots 0-2
CG_RZJ = wp.constant(3)  # r.D^-1 r, slots 3-5
CG_RZC = wp.constant(6)  # (P^T r).Ac^-1 (P^T r), slots 6-8
CG_PAP = wp.constant(9)  # p^T A p of iteration k, slots 9-11
CG_TOL = wp.constant(12)  # squared stopping tolerance
CG_RR_LAST = wp.constant(13)  # r.r at the last test
CG_SCALARS = 16  # float64 slots ahead of the coarse right-hand side in the solver's work buffer


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    __threadfence();
#endif
""")
def thread_fence():
    """``__threadfence()`` on CUDA (this thread's global writes seen by every block before its
    later ones); nothing on CPU."""
    ...


@wp.func
def block_add2(out: wp.array(dtype=wp.float64), slot_a: int, va: wp.float64, slot_b: int, vb: wp.float64,
               block: int, t: int, parts: wp.array2d(dtype=wp.float64), counts: wp.array(dtype=wp.int32),
               nblocks: int):
    """``out[slot_a] += va`` and ``out[slot_b] += vb`` (``slot_b < 0``: the first only) over the
    launch's threads; ``block`` is the launch's block size (1 on CPU: plain atomics, in thread
    order), ``t`` the thread index. CUDA: summed over the block (a tile sum), then ``nblocks = 0``:
    one float atomic a block and sum (the blocks' order varies run to run, so do the last bits);
    ``nblocks > 0`` (the launch's block count): each block stores its sums in ``parts[slot, block
    index]`` and counts itself in ``counts[slot_a]``, and the block that counts last adds the parts
    in index order (the same bits on every run) and resets the count. Every thread of the launch
    must reach it."""
    two = slot_b >= 0
    if block == 1:
        wp.atomic_add(out, slot_a, va)
        if two:
            wp.atomic_add(out, slot_b, vb)
    elif nblocks == 0:
        wp.tile_atomic_add(out, wp.tile_sum(wp.tile(va)), offset=slot_a)
        if two:
            wp.tile_atomic_add(out, wp.tile_sum(wp.tile(vb)), offset=slot_b)
    else:
        s = wp.tile_sum(wp.tile(wp.vec2d(va, vb), preserve_type=True))[0]
        b = t / block
        lane = t - b * block
        last = int(0)
        if lane == 0:
            parts[slot_a, b] = s[0]
            if two:
                parts[slot_b, b] = s[1]
            thread_fence()  # the parts are visible before the count says so
            if wp.atomic_add(counts, slot_a, 1) == nblocks - 1:
                thread_fence()  # and the others' parts are read after the count
                last = 1
        if wp.tile_max(wp.tile(last))[0] != 0:
            acc = wp.vec2d()
            for m in range(lane, nblocks, block):
                acc += wp.vec2d(parts[slot_a, m], parts[wp.max(slot_b, 0), m])  # the second unused with one sum
            total = wp.tile_sum(wp.tile(acc, preserve_type=True))[0]
            if lane == 0:
                out[slot_a] = out[slot_a] + total[0]
                if two:
                    out[slot_b] = out[slot_b] + total[1]
                counts[slot_a] = 0


@wp.func
def block_add(out: wp.array(dtype=wp.float64), slot: int, v: wp.float64, block: int, t: int,
              parts: wp.array2d(dtype=wp.float64), counts: wp.array(dtype=wp.int32), nblocks: int):
    """``out[slot] += v`` over the launch's threads: :func:`block_add2` of one sum."""
    block_add2(out, slot, v, -1, wp.float64(0.0), block, t, parts, counts, nblocks)


@wp.func
def cg_rz(s: wp.array(dtype=wp.float64), k: int):
    j = k % 3
    return s[CG_RZJ + j] + s[CG_RZC + j]


@wp.func
def cg_beta(s: wp.array(dtype=wp.float64), k: int):
    beta = wp.float64(0.0)
    if k > 0:
        old = cg_rz(s, k - 1)
        if old != wp.float64(0.0):
            beta = cg_rz(s, k) / old
    return beta


@wp.func
def cg_direction(
    i: int,
    z: wp.array(dtype=wp.vec3),
    p: wp.array(dtype=wp.vec3),
    beta: float,
    coarse: wp.array(dtype=wp.float64),
    aggregate: wp.array(dtype=int),
    offset: wp.array(dtype=wp.vec3d),
    use_coarse: int,
):
    """The new search direction at node ``i``: ``z_i + beta p_i`` with ``z = D^-1 r + P yc``
    (the matvec and the update evaluate this same expression, bit for bit)."""
    zi = z[i]
    if use_coarse != 0:
        j = 6 * aggregate[i]
        t = wp.vec3d(coarse[j], coarse[j + 1], coarse[j + 2])
        w = wp.vec3d(coarse[j + 3], coarse[j + 4], coarse[j + 5])
        zi = zi + wp.vec3(t + wp.cross(w, offset[i]))
    return zi + beta * p[i]


@wp.func
def cg_search(
    i: int,
    stored: int,
    z: wp.array(dtype=wp.vec3),
    p: wp.array(dtype=wp.vec3),
    beta: float,
    coarse: wp.array(dtype=wp.float64),
    aggregate: wp.array(dtype=int),
    offset: wp.array(dtype=wp.vec3d),
    use_coarse: int,
):
    """``p'_i``: stored by ``fem_cg_direction_kernel`` (``stored``: the CPU's choice, where
    forming it four times per element costs more than the matvec itself), or formed here (CUDA:
    one launch fewer per iteration, the arithmetic is free next to a launch)."""
    d = p[i]
    if stored == 0:
        d = cg_direction(i, z, p, beta, coarse, aggregate, offset, use_coarse)
    return d


@wp.kernel
def fem_cg_direction_kernel(
    coarse: wp.array(dtype=wp.float64),
    aggregate: wp.array(dtype=int),
    offset: wp.array(dtype=wp.vec3d),
    use_coarse: int,
    z: wp.array(dtype=wp.vec3),
    p: wp.array(dtype=wp.vec3),
    scalars: wp.array(dtype=wp.float64),
    state: wp.array(dtype=wp.int32),
):
    """``p = z + beta p`` ahead of the matvec (the stored-direction variant)."""
    i = wp.tid()
    if state[2] != 0:
        beta = float(cg_beta(scalars, state[0]))
        p[i] = cg_direction(i, z, p, beta, coarse, aggregate, offset, use_coarse)


@wp.func
def cg_restrict(i: int, r: wp.vec3, aggregate: wp.array(dtype=int), offset: wp.array(dtype=wp.vec3d),
                out: wp.array(dtype=wp.float64)):
    j = 6 * aggregate[i]
    f = wp.vec3d(r)
    q = wp.cross(offset[i], f)
    for m in range(3):
        wp.atomic_add(out, j + m, f[m])
        wp.atomic_add(out, j + 3 + m, q[m])


@wp.kernel
def fem_cg_setup_kernel(
    b: wp.array(dtype=wp.vec3),
    inv_diag: wp.array(dtype=wp.mat33),
    aggregate: wp.array(dtype=int),
    offset: wp.array(dtype=wp.vec3d),
    use_coarse: int,
    num_nodes: int,
    block: int,
    x: wp.array(dtype=wp.vec3),
    r: wp.array(dtype=wp.vec3),
    z: wp.array(dtype=wp.vec3),
    p: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.vec3),
    coarse_rhs: wp.array(dtype=wp.float64),
    scalars: wp.array(dtype=wp.float64),
    state: wp.array(dtype=wp.int32),
    ordered: int,
    parts: wp.array2d(dtype=wp.float64),
    counts: wp.array(dtype=wp.int32),
    nblocks: int,
):
    """CG from ``x = 0``: ``r = b``, ``zj = D^-1 r``, ``r.r`` and ``r.zj`` into slot 0, ``P^T r``
    (``scalars`` and ``coarse_rhs`` cleared before; ``ordered``: ``P^T r`` is left to
    :func:`fem_cg_restrict_kernel`). ``ordered``, ``parts``, ``counts``, ``nblocks``: as in
    :func:`fem_cg_update_kernel`."""
    i = wp.tid()  # launched over a multiple of ``block`` threads (the tile reductions need whole blocks)
    rr = wp.float64(0.0)
    rz = wp.float64(0.0)
    if i < num_nodes:
        ri = b[i]
        zi = inv_diag[i] * ri
        x[i] = wp.vec3(0.0)
        r[i] = ri
        z[i] = zi
        p[i] = wp.vec3(0.0)
        q[i] = wp.vec3(0.0)
        rr = wp.float64(wp.dot(ri, ri))
        rz = wp.float64(wp.dot(ri, zi))
        if use_coarse != 0 and ordered == 0:
            cg_restrict(i, ri, aggregate, offset, coarse_rhs)
    if i == 0:
        state[0] = 0
        state[1] = -1
        state[2] = 1
    block_add2(scalars, CG_RR, rr, CG_RZJ, rz, block, i, parts, counts, nblocks)


@wp.kernel
def fem_cg_matvec_kernel(
    z: wp.array(dtype=wp.vec3),
    p: wp.array(dtype=wp.vec3),
    coarse: wp.array(dtype=wp.float64),
    aggregate: wp.array(dtype=int),
    offset: wp.array(dtype=wp.vec3d),
    use_coarse: int,
    stored: int,
    tets: wp.array(dtype=wp.vec4i),
    Dm_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    material: wp.array(dtype=float),
    rotation: wp.array(dtype=wp.mat33),
    num_tets: int,
    con_nodes: wp.array(dtype=wp.vec4i),
    con_bary: wp.array(dtype=wp.vec4),
    con_stiffness: wp.array(dtype=float),
    con_proj: wp.array(dtype=wp.mat33),
    num_constraints: int,
    proximal: wp.array(dtype=float),
    num_nodes: int,
    block: int,
    q: wp.array(dtype=wp.vec3),
    coarse_rhs: wp.array(dtype=wp.float64),
    scalars: wp.array(dtype=wp.float64),
    state: wp.array(dtype=wp.int32),
    ordered: int,
    q_pos: wp.array(dtype=int),
    q_parts: wp.array(dtype=wp.vec3),
    parts: wp.array2d(dtype=wp.float64),
    counts: wp.array(dtype=wp.int32),
    nblocks: int,
):
    """``ordered``: the element, penalty and proximal parts of ``A p'`` (entries ``4 e + a``,
    ``4 T + 4 s + a``, ``4 T + 4 S + i``) stored in ``q_parts[q_pos[entry]]``, each node's
    contiguous and in a fixed order, for :func:`fem_cg_update_kernel` to sum; otherwise:
    ``q += A p'`` (elements, penalties and the proximal term in one launch over
    ``max(T, S, V, len(coarse_rhs))`` threads) and ``p'^T A p'`` (summed per element as
    ``V sigma : eps``, non-negative by construction) for ``p' = z + beta p``; clears
    ``coarse_rhs`` (read by the last coarse solve) and the scalar slots of iteration k + 1."""
    i = wp.tid()  # launched over a multiple of ``block`` threads (the tile reductions need whole blocks)
    k = state[0]
    energy = wp.float64(0.0)
    if state[2] != 0:
        beta = float(cg_beta(scalars, k))
        if i == 0:
            state[1] = k
            j = (k + 1) % 3  # accumulated next; last read (as k - 2) by the update of iteration k - 1
            scalars[CG_RR + j] = wp.float64(0.0)
            scalars[CG_RZJ + j] = wp.float64(0.0)
            scalars[CG_RZC + j] = wp.float64(0.0)
            scalars[CG_PAP + j] = wp.float64(0.0)
        if i < coarse_rhs.shape[0]:
            coarse_rhs[i] = wp.float64(0.0)
        if i < num_tets:
            t = tets[i]
            Di = Dm_inv[i]
            R = rotation[i]
            lm = lame_parameters(material[0], material[1])
            p0 = cg_search(t[0], stored, z, p, beta, coarse, aggregate, offset, use_coarse)
            p1 = cg_search(t[1], stored, z, p, beta, coarse, aggregate, offset, use_coarse)
            p2 = cg_search(t[2], stored, z, p, beta, coarse, aggregate, offset, use_coarse)
            p3 = cg_search(t[3], stored, z, p, beta, coarse, aggregate, offset, use_coarse)
            G = wp.transpose(R) * (wp.matrix_from_cols(p1 - p0, p2 - p0, p3 - p0) * Di)
            sigma = element_stress(G, lm[0], lm[1])
            V = volume[i]
            P = R * sigma
            for a in range(4):
                if ordered != 0:
                    q_parts[q_pos[4 * i + a]] = V * (P * shape_gradient(Di, a))
                else:
                    wp.atomic_add(q, t[a], V * (P * shape_gradient(Di, a)))
            energy += wp.float64(V * wp.ddot(sigma, 0.5 * (G + wp.transpose(G))))
        if i < num_constraints:
            n = con_nodes[i]
            w = con_bary[i]
            u = (w[0] * cg_search(n[0], stored, z, p, beta, coarse, aggregate, offset, use_coarse)
                 + w[1] * cg_search(n[1], stored, z, p, beta, coarse, aggregate, offset, use_coarse)
                 + w[2] * cg_search(n[2], stored, z, p, beta, coarse, aggregate, offset, use_coarse)
                 + w[3] * cg_search(n[3], stored, z, p, beta, coarse, aggregate, offset, use_coarse))
            f = con_stiffness[i] * (con_proj[i] * u)
            for a in range(4):
                if ordered != 0:
                    q_parts[q_pos[4 * num_tets + 4 * i + a]] = w[a] * f
                else:
                    wp.atomic_add(q, n[a], w[a] * f)
            energy += wp.float64(wp.dot(u, f))
        if i < num_nodes:
            alpha = proximal[i]
            if alpha != 0.0:
                pi = cg_search(i, stored, z, p, beta, coarse, aggregate, offset, use_coarse)
                if ordered != 0:
                    j = q_pos[4 * num_tets + 4 * num_constraints + i]
                    if j >= 0:  # a node whose weight was 0 at construction has no place (the weights are fixed)
                        q_parts[j] = alpha * pi
                else:
                    wp.atomic_add(q, i, alpha * pi)
                energy += wp.float64(alpha * wp.dot(pi, pi))
    block_add(scalars, CG_PAP + k % 3, energy, block, i, parts, counts, nblocks)


@wp.kernel
def fem_cg_update_kernel(
    inv_diag: wp.array(dtype=wp.mat33),
    coarse: wp.array(dtype=wp.float64),
    aggregate: wp.array(dtype=int),
    offset: wp.array(dtype=wp.vec3d),
    use_coarse: int,
    stored: int,
    num_nodes: int,
    block: int,
    x: wp.array(dtype=wp.vec3),
    r: wp.array(dtype=wp.vec3),
    z: wp.array(dtype=wp.vec3),
    p: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.vec3),
    coarse_rhs: wp.array(dtype=wp.float64),
    scalars: wp.array(dtype=wp.float64),
    state: wp.array(dtype=wp.int32),
    ordered: int,
    gather_start: wp.array(dtype=int),
    q_parts: wp.array(dtype=wp.vec3),
    parts: wp.array2d(dtype=wp.float64),
    counts: wp.array(dtype=wp.int32),
    nblocks: int,
):
    """``p = p'``, ``alpha = rz / p^T A p``, ``x += alpha p``, ``r -= alpha q`` (then ``q = 0``),
    ``zj = D^-1 r``; ``r.r``, ``r.zj`` into slot k + 1 and ``P^T r`` into ``coarse_rhs``.

    ``ordered`` (CUDA's default: two runs give the same bits): ``q_i`` is summed here from the
    matvec's ``q_parts[gather_start[i]:gather_start[i + 1]]`` (ordered by matvec thread, then
    element / penalty / proximal: the order of the CPU's atomics, so the same bits there); ``P^T r`` is
    left to :func:`fem_cg_restrict_kernel`; ``parts``, ``counts``, ``nblocks``: the block sums'
    fixed order (:func:`block_add`)."""
    i = wp.tid()  # launched over a multiple of ``block`` threads (the tile reductions need whole blocks)
    k = state[0]
    rr = wp.float64(0.0)
    rz = wp.float64(0.0)
    if state[2] != 0 and i < num_nodes:
        beta = float(cg_beta(scalars, k))
        pAp = scalars[CG_PAP + k % 3]
        alpha = float(0.0)
        if pAp > wp.float64(0.0):
            alpha = float(cg_rz(scalars, k) / pAp)
        pi = cg_search(i, stored, z, p, beta, coarse, aggregate, offset, use_coarse)
        p[i] = pi
        x[i] = x[i] + alpha * pi
        qi = wp.vec3(0.0)
        if ordered != 0:
            for m in range(gather_start[i], gather_start[i + 1]):
                qi = qi + q_parts[m]
        else:
            qi = q[i]
            q[i] = wp.vec3(0.0)
        ri = r[i] - alpha * qi
        r[i] = ri
        zi = inv_diag[i] * ri
        z[i] = zi
        rr = wp.float64(wp.dot(ri, ri))
        rz = wp.float64(wp.dot(ri, zi))
        if use_coarse != 0 and ordered == 0:
            cg_restrict(i, ri, aggregate, offset, coarse_rhs)
    j = (k + 1) % 3
    block_add2(scalars, CG_RR + j, rr, CG_RZJ + j, rz, block, i, parts, counts, nblocks)


@wp.kernel
def fem_cg_restrict_kernel(
    r: wp.array(dtype=wp.vec3),
    agg_offsets: wp.array(dtype=int),
    agg_nodes: wp.array(dtype=int),
    offset: wp.array(dtype=wp.vec3d),
    lanes: int,
    state: wp.array(dtype=wp.int32),
    coarse_rhs: wp.array(dtype=wp.float64),
):
    """The restriction ``P^T r`` of the ordered CG (after the setup and each update): slice j's
    force ``sum r_i`` and moment ``sum rho_i x r_i`` over its nodes
    ``agg_nodes[agg_offsets[j]:agg_offsets[j + 1]]``, by a block of ``lanes`` threads (each its
    stride, then tile sums: a fixed order) or one thread (node order: the CPU atomics' bits).
    A no-op once the condition is 0."""
    t = wp.tid()
    j = t / lanes
    lane = t - j * lanes
    if state[2] == 0:
        return  # the condition is the same for every thread of the block
    f = wp.vec3d(0.0)
    q = wp.vec3d(0.0)
    for m in range(agg_offsets[j] + lane, agg_offsets[j + 1], lanes):
        i = agg_nodes[m]
        fi = wp.vec3d(r[i])
        f = f + fi
        q = q + wp.cross(offset[i], fi)
    if lanes > 1:
        f = wp.tile_sum(wp.tile(f, preserve_type=True))[0]
        q = wp.tile_sum(wp.tile(q, preserve_type=True))[0]
    if lane == 0:
        for c in range(3):
            coarse_rhs[6 * j + c] = f[c]
            coarse_rhs[6 * j + 3 + c] = q[c]


@wp.func
def cg_test(scalars: wp.array(dtype=wp.float64), state: wp.array(dtype=wp.int32), k: int, tol_rel_sq: wp.float64,
            tol_abs_sq: wp.float64, max_iterations: int, iterations: wp.array(dtype=int), outer: int):
    """Thread 0 of the coarse kernel, after the update of iteration ``k`` (``k = -1``: the setup):
    the iterations done, and whether to go on."""
    done = k + 1
    go = int(1)
    if k < 0:
        scalars[CG_TOL] = wp.max(tol_rel_sq * scalars[CG_RR], tol_abs_sq)
    elif scalars[CG_PAP + k % 3] <= wp.float64(0.0):
        done = k  # breakdown (p^T A p <= 0): the update was skipped
        go = 0
    rr = scalars[CG_RR + done % 3]
    scalars[CG_RR_LAST] = rr
    if rr <= scalars[CG_TOL] or done >= max_iterations:
        go = 0
    state[0] = done
    state[2] = go
    if outer >= 0:
        iterations[outer] = done


@wp.kernel
def fem_cg_coarse_dense_kernel(
    inverse: wp.array(dtype=wp.float64),
    coarse_rhs: wp.array(dtype=wp.float64),
    n: int,
    lanes: int,
    tol_rel_sq: wp.float64,
    tol_abs_sq: wp.float64,
    max_iterations: int,
    outer: int,
    coarse: wp.array(dtype=wp.float64),
    scalars: wp.array(dtype=wp.float64),
    state: wp.array(dtype=wp.int32),
    iterations: wp.array(dtype=int),
    parts: wp.array2d(dtype=wp.float64),
    counts: wp.array(dtype=wp.int32),
    nblocks: int,
):
    """``yc = Ac^-1 (P^T r)`` with the explicit inverse, ``(P^T r).yc`` into slot k + 1, and the
    convergence test (thread 0). One block of ``lanes`` threads a row: lane ``l`` sums the entries
    ``l, l + lanes, ...`` of row ``i`` (the inverse is symmetric: consecutive lanes read consecutive
    addresses), the block reduces. One thread a row (the earlier layout) left a 1.2k-row product to
    ~10 blocks: 84 us a launch on the H200 for the pipeline's template, half the step. Only thread 0
    reads the condition (it writes it)."""
    t = wp.tid()  # launched over n * lanes threads in blocks of ``lanes``
    i = t / lanes
    lane = t - i * lanes
    k = state[1]
    part = wp.float64(0.0)
    for m in range(lane, n, lanes):
        part += inverse[i * n + m] * coarse_rhs[m]
    y = part
    if lanes > 1:
        y = wp.tile_sum(wp.tile(part))[0]
    v = wp.float64(0.0)
    if lane == 0:
        coarse[i] = y
        v = coarse_rhs[i] * y
    block_add(scalars, CG_RZC + (k + 1) % 3, v, lanes, t, parts, counts, nblocks)
    if t == 0 and state[2] != 0:
        cg_test(scalars, state, k, tol_rel_sq, tol_abs_sq, max_iterations, iterations, outer)


@wp.kernel
def fem_cg_coarse_sweep_kernel(
    factor_diag: wp.array(dtype=mat66d),
    factor_off: wp.array(dtype=mat66d),
    count: int,
    coarse_rhs: wp.array(dtype=wp.float64),
    tol_rel_sq: wp.float64,
    tol_abs_sq: wp.float64,
    max_iterations: int,
    outer: int,
    coarse: wp.array(dtype=wp.float64),
    scalars: wp.array(dtype=wp.float64),
    state: wp.array(dtype=wp.int32),
    iterations: wp.array(dtype=int),
):
    """One thread: ``yc = Ac^-1 (P^T r)`` by the factor's sweeps (``count = 0``: block Jacobi alone,
    the convergence test only), ``(P^T r).yc``, the convergence test."""
    if state[2] != 0:
        k = state[1]
        if count > 0:
            for m in range(6 * count):
                coarse[m] = coarse_rhs[m]
            coarse_sweeps(factor_diag, factor_off, count, coarse, 1, 0, 0)
            v = wp.float64(0.0)
            for m in range(6 * count):
                v += coarse_rhs[m] * coarse[m]
            scalars[CG_RZC + (k + 1) % 3] = scalars[CG_RZC + (k + 1) % 3] + v
        cg_test(scalars, state, k, tol_rel_sq, tol_abs_sq, max_iterations, iterations, outer)
