"""Two-level preconditioner: the slices, the Galerkin coarse matrix, both coarse solves, and fewer
CG iterations than block Jacobi to the same solution."""

from __future__ import annotations

import numpy as np
import pytest

from stickwarp.fem import FemConfig, FemSolver, box_beam
from stickwarp.fem.mesh import slice_aggregates
from stickwarp.fem.precond import TwoLevelPreconditioner


def _bent_beam(device, preconditioner="two_level", **kw):
    L, w = 0.6, 0.03
    X, T = box_beam(L, w, 0.02, (2, 2, 30))
    s = np.linspace(0.0, L, 13)
    centre = np.stack([np.zeros_like(s), np.zeros_like(s), s], axis=1)
    off = np.array([w / 4, 0.0, 0.0])
    points = np.concatenate([centre, centre + off])  # the off-axis line holds the twist
    cfg = FemConfig(youngs_modulus_pa=1.5e10, preconditioner=preconditioner, coarse_slice_m=0.04,
                    cg_tolerance=1e-7, cg_absolute_tolerance_n=0.0, cg_max_iterations=5000, **kw)
    solver = FemSolver(X, T, points, config=cfg, device=device)
    bend = np.zeros_like(centre)
    bend[:, 1] = 0.4 * s**2  # a bend in the y-z plane, ~ 25 deg at the tip
    targets = np.concatenate([centre + bend, centre + off + bend])
    return solver, targets


def test_slices_follow_the_shaft_and_the_blade():
    template = pytest.importorskip("stickwarp.template")
    from stickwarp.fem import RECOMMENDED_STICK_RESOLUTION

    stick = template.make_stick(resolution=template.StickResolution(**RECOMMENDED_STICK_RESOLUTION))
    X, T = np.asarray(stick.tet_vertices), np.asarray(stick.tets)
    agg, n = slice_aggregates(X, T, 0.02)
    spread = agg[T].max(axis=1) - agg[T].min(axis=1)
    assert spread.max() <= 1  # block tridiagonal
    assert np.all(np.bincount(agg) >= 8)
    heel = np.asarray(stick.heel)
    half_x = np.abs(X[(X[:, 2] > 0.2 * heel[2]) & (X[:, 2] < 0.7 * heel[2]), 0]).max()
    shaft = X[:, 2] < heel[2] - 0.05
    blade = X[:, 0] > half_x + 0.05  # the blade, a few cm past the heel
    edges = np.concatenate([T[:, [a, b]] for a in range(4) for b in range(a + 1, 4)])
    h = max(0.02, 1.01 * np.linalg.norm(X[edges[:, 0]] - X[edges[:, 1]], axis=1).max())  # slices touch 2 at most
    assert (heel[2] + 0.35) / h > n > (heel[2] + 0.15) / h  # along the shaft, then the blade
    zs = [X[shaft & (agg == j), 2].mean() for j in np.unique(agg[shaft])]
    assert np.all(np.diff(zs) > 0)  # from the butt up the shaft
    toe_dir = X[blade].mean(axis=0) - heel
    toe_dir /= np.linalg.norm(toe_dir)
    along = [((X[blade & (agg == j)] - heel) @ toe_dir).mean() for j in np.unique(agg[blade])]
    assert np.all(np.diff(along) > 0)  # on along the blade
    assert agg[blade].min() > agg[shaft].max()


def test_coarse_matrix_is_galerkin_and_solves(device):
    solver, targets = _bent_beam(device)
    solver.step(targets)
    pc = solver._two_level
    A = solver.assembled_matrix().toarray()
    P = pc.prolongation()
    Ac = P.T @ A @ P
    np.testing.assert_allclose(pc.coarse_matrix(), Ac, atol=1e-5 * np.abs(Ac).max())
    rhs = np.random.default_rng(0).standard_normal(Ac.shape[0])
    ref = np.linalg.solve(pc.coarse_matrix(), rhs)
    pc.coarse_rhs.assign(rhs)
    pc.coarse_solve(pc.coarse_rhs, pc.coarse_sol)
    sol = pc.coarse_sol.numpy()
    np.testing.assert_allclose(sol, ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
    # the other coarse solve path (explicit inverse on CPU, sweeps on CUDA) on the same matrix
    other = TwoLevelPreconditioner(solver, 0.04, explicit_inverse=not pc.explicit_inverse)
    wp_x = pc.solver.x
    other.update(wp_x, solver._rot[0])
    pc.update(wp_x, solver._rot[0])
    ref = np.linalg.solve(other.coarse_matrix(), rhs)
    other.coarse_rhs.assign(rhs)
    other.coarse_solve(other.coarse_rhs, other.coarse_sol)
    sol = other.coarse_sol.numpy()
    np.testing.assert_allclose(sol, ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
    # the preconditioner is symmetric positive definite: M = D^-1 + P Ac^-1 P^T
    rng = np.random.default_rng(1)
    u, v = (rng.standard_normal((solver.num_nodes, 3)).astype(np.float32) for _ in range(2))
    import warp as wp

    def M(a):
        src = wp.array(a, dtype=wp.vec3, device=solver.device)
        out = wp.zeros_like(src)
        pc.apply(src, out, out, 1.0, 0.0)
        return out.numpy().astype(np.float64)

    Mu, Mv = M(u), M(v)
    assert np.sum(v * Mu) == pytest.approx(np.sum(u * Mv), rel=1e-4)
    assert np.sum(u * Mu) > 0


def test_two_level_cuts_cg_iterations(device):
    two, targets = _bent_beam(device)
    jac, _ = _bent_beam(device, "jacobi")
    x_two = two.step(targets).numpy()
    x_jac = jac.step(targets).numpy()
    it_two, it_jac = sum(two.last_cg_iterations()), sum(jac.last_cg_iterations())
    # measured on CPU: 56 + 51 against 584 + 518 (two outer iterations, 15 slices)
    assert it_two * 4 < it_jac
    np.testing.assert_allclose(x_two, x_jac, atol=2e-6)
    # "step" refresh (the coarse matrix of the first outer iteration reused) reaches the same point
    lag, _ = _bent_beam(device, coarse_refresh="step")
    np.testing.assert_allclose(lag.step(targets).numpy(), x_two, atol=2e-6)
