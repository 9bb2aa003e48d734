"""The fused CG (stickwarp.fem.cg) against a float64 PCG on the assembled system and against the
earlier CG (``cg_solver="warp"``), its no-op iterations past convergence, and its launch count."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import warp as wp

from stickwarp.fem import FemConfig, FemSolver, box_beam


def _bent_beam(device, **kw):
    L, w = 0.6, 0.03
    X, T = box_beam(L, w, 0.02, (2, 2, 30))
    s = np.linspace(0.0, L, 13)
    centre = np.stack([np.zeros_like(s), np.zeros_like(s), s], axis=1)
    off = np.array([w / 4, 0.0, 0.0])
    points = np.concatenate([centre, centre + off])  # the off-axis line holds the twist
    opts = dict(youngs_modulus_pa=1.5e10, coarse_slice_m=0.04, cg_tolerance=1e-6, cg_absolute_tolerance_n=0.0,
                cg_max_iterations=5000)
    opts.update(kw)
    solver = FemSolver(X, T, points, config=FemConfig(**opts), device=device)
    bend = np.zeros_like(centre)
    bend[:, 1] = 0.4 * s**2  # a bend in the y-z plane, ~ 25 deg at the tip
    return solver, np.concatenate([centre + bend, centre + off + bend])


def _reference_pcg(A, b, apply_m, tol, max_iterations):
    """Textbook PCG in float64 from x = 0, the fused CG's stopping rule."""
    x = np.zeros_like(b)
    r = b.copy()
    z = apply_m(r)
    p = z.copy()
    rz = r @ z
    tol_sq = tol**2 * (b @ b)
    it = 0
    if r @ r <= tol_sq:
        return x, 0
    while it < max_iterations:
        q = A @ p
        pAp = p @ q
        if pAp <= 0.0:
            break
        alpha = rz / pAp
        x += alpha * p
        r -= alpha * q
        it += 1
        if r @ r <= tol_sq:
            break
        z = apply_m(r)
        rz_new = r @ z
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, it


def _one_system(solver, targets):
    """A bent state, then the next frame's system (targets 1 % further) assembled and solved."""
    solver.step(targets)
    solver.set_targets(targets * 1.01)
    solver._prealign(solver.x)
    rhs, rot, dx = solver._rhs[0], solver._rot[0], solver._dx[0]
    solver._assemble(solver.x, rhs, rot)
    solver._solve(0, solver.x, rot, rhs, dx)
    return rhs.numpy().astype(np.float64).ravel(), dx.numpy().astype(np.float64).ravel()


@pytest.mark.parametrize("preconditioner", ["two_level", "jacobi"])
def test_fused_cg_matches_float64_pcg(device, preconditioner):
    # A proximal term makes the system well conditioned, so that the float32 operator's rounding
    # (assembled and matrix-free differ by ~1e-7 relative; a slender beam's conditioning amplifies
    # it to ~4e-4 in the solution) does not hide the comparison of the iterations themselves.
    solver, targets = _bent_beam(device, preconditioner=preconditioner, proximal_relative=1.0)
    b, dx = _one_system(solver, targets)
    A = solver.assembled_matrix()
    d_inv = sp.block_diag(list(solver.inv_diag.numpy().astype(np.float64))).tocsr()
    if preconditioner == "two_level":
        pc = solver._two_level
        P = pc.prolongation()
        ac_inv = np.linalg.inv(pc.coarse_matrix())

        def apply_m(r):
            return d_inv @ r + P @ (ac_inv @ (P.T @ r))
    else:
        def apply_m(r):
            return d_inv @ r

    ref, it_ref = _reference_pcg(A, b, apply_m, solver.config.cg_tolerance, solver.config.cg_max_iterations)
    (it,) = solver.last_cg_iterations()
    # measured on CPU: 14 and 14 iterations, 1.2e-7 (two-level) and 1.3e-7 (Jacobi) relative
    assert abs(it - it_ref) <= 1 and it > 5
    assert np.linalg.norm(dx - ref) <= 1e-6 * np.linalg.norm(ref)
    x = solver.x.numpy().astype(np.float64).ravel()
    assert np.linalg.norm(dx - ref) <= 1e-8 * np.linalg.norm(x + dx)  # the positions after the step
    assert np.linalg.norm(A @ dx - b) <= 2e-6 * np.linalg.norm(b)


@pytest.mark.parametrize("preconditioner", ["two_level", "jacobi"])
def test_fused_cg_matches_the_earlier_cg(device, preconditioner):
    fused, targets = _bent_beam(device, preconditioner=preconditioner, cg_tolerance=1e-7)
    earlier, _ = _bent_beam(device, preconditioner=preconditioner, cg_tolerance=1e-7, cg_solver="warp")
    rest = fused.rest.numpy()
    for f in (1.0, 1.01):
        x_f = fused.step(targets * f).numpy()
        x_e = earlier.step(targets * f).numpy()
        it_f, it_e = sum(fused.last_cg_iterations()), sum(earlier.last_cg_iterations())
        # measured on CPU: 56/51 and 56/51 iterations (two-level), 581/512 and 583/513 (Jacobi); on
        # the H100 Jacobi's 500-odd float32 iterations drift with the atomics' order: 512 against
        # 536 in one run (4.5 %), within 2 % in the next
        assert abs(it_f - it_e) <= max(2, (0.02 if fused.device.is_cpu else 0.06) * it_e)
        # float32 CG vectors: both stop within the tolerance, at iterates that differ by float32
        # rounding amplified by the beam's conditioning. Measured on CPU, two steps: 1.4e-8 and
        # 3.8e-8 (two-level), 4.9e-8 and 1.9e-8 (Jacobi) of |x|; 0.8-3.3e-7 of the displacement
        assert np.linalg.norm(x_f - x_e) <= 1e-7 * np.linalg.norm(x_e)
        assert np.abs(x_f - x_e).max() <= 1e-6 * np.abs(x_e - rest).max()


def test_iterations_past_convergence_are_noops(device):
    """What the fixed schedule (no conditional graph nodes) and the host checks every
    ``cg_check_every`` iterations rely on: once converged, an iteration changes nothing."""
    solver, targets = _bent_beam(device)
    solver.step(targets)
    (solve,) = solver._cg_solves.values()
    dx = solver._dx[0].numpy().copy()
    its = solver.last_cg_iterations()
    assert int(solver._cg_work.condition.numpy()[0]) == 0
    for _ in range(3):
        solve._iteration()
    np.testing.assert_array_equal(solver._dx[0].numpy(), dx)
    assert solver.last_cg_iterations() == its
    # a loop of 4 iterations a trip (CUDA's choice) ends on the same solution and count: bit-equal on
    # the CPU; on CUDA a new solve sums its float64 block reductions by atomics in another order
    def same_solve():
        if solver.device.is_cpu:
            np.testing.assert_array_equal(solver._dx[0].numpy(), dx)
            assert solver.last_cg_iterations() == its
        else:
            np.testing.assert_allclose(solver._dx[0].numpy(), dx, rtol=0, atol=1e-5 * np.abs(dx).max())
            assert abs(solver.last_cg_iterations()[0] - its[0]) <= 1

    solve.unroll = 4
    solve()
    same_solve()
    # the same solve with the host test every 7 iterations (as on CUDA outside a graph) agrees
    w = solver._cg_work
    solve.start()
    done = 0
    while int(w.condition.numpy()[0]) and done < 1000:
        for _ in range(7):
            solve._iteration()
        done += 7
    same_solve()


def test_launches_per_cg_iteration(device):
    solver, targets = _bent_beam(device)
    solver.step(targets)  # records the solve's launches
    (solve,) = solver._cg_solves.values()
    count = [0]
    replay = wp.Launch.launch

    def counted(self, *a, **k):
        count[0] += 1
        return replay(self, *a, **k)

    wp.Launch.launch = counted
    try:
        solve._iteration()
    finally:
        wp.Launch.launch = replay
    # matvec, update, coarse solve + test; on CPU the search direction is a launch of its own; the
    # ordered sums (CUDA's default) restrict by a launch of their own
    assert count[0] == (4 if solver.device.is_cpu else 3) + int(solver.ordered_sums)


def test_coarse_solve_paths_agree(device, monkeypatch):
    """The CG's coarse solve by the explicit inverse (CUDA's default: one block of lanes a row) and
    by the factor's sweeps (CPU's) give the same iterations and solution."""
    import functools

    import stickwarp.fem.solver as solver_module
    from stickwarp.fem.precond import TwoLevelPreconditioner

    steps = {}
    for explicit in (False, True):
        monkeypatch.setattr(solver_module, "TwoLevelPreconditioner",
                            functools.partial(TwoLevelPreconditioner, explicit_inverse=explicit))
        solver, targets = _bent_beam(device, cg_tolerance=1e-7)
        assert solver._two_level.explicit_inverse is explicit
        steps[explicit] = [(solver.step(targets * f).numpy(), sum(solver.last_cg_iterations())) for f in (1.0, 1.01)]
    rest = solver.rest.numpy()
    for (x_s, it_s), (x_d, it_d) in zip(steps[False], steps[True]):
        # measured on CPU: 56 and 51 iterations from both, bit-equal (the float64 coarse solves
        # differ in the last bits, the float32 CG vectors round that away); on CUDA the lanes sum
        # in another order
        assert abs(it_s - it_d) <= 1
        assert np.linalg.norm(x_s - x_d) <= 1e-7 * np.linalg.norm(x_s)
        assert np.abs(x_s - x_d).max() <= 1e-6 * np.abs(x_s - rest).max()
