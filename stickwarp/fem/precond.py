"""The two-level preconditioner of the FEM's CG: block Jacobi plus a rigid-slice coarse correction.

A slender beam's stiffness matrix has its small eigenvalues in the smooth bending and twisting modes
of the whole shaft; block-Jacobi CG needs hundreds of iterations to resolve them. The coarse space
holds exactly those modes: the six rigid motions (three translations, three infinitesimal rotations
about the centroid at the current positions) of each slice across the mesh (``slice_aggregates``:
slices along the shaft and, around the heel, along the blade). The preconditioner is additive,

    M^-1 r = D^-1 r + P Ac^-1 P^T r,    Ac = P^T A P  (Galerkin, with the penalties and the proximal term),

symmetric positive definite, so plain CG applies (forward and adjoint alike). ``Ac`` is block
tridiagonal (6x6 blocks, a few hundred unknowns), assembled in float64 from the rotated element
stiffnesses and the penalties by three kernels, factorised by one thread (block Cholesky) after
each update. The coarse solve in the CG loop is, on CPU, the block forward and backward sweeps (one
thread), and on CUDA a parallel product with the explicit inverse (its columns computed in parallel
after the factorisation). Everything is allocated here; ``update`` and ``apply`` only launch kernels
and are capturable in a CUDA graph.

Measured (pipeline template, 25.9k tets, the slap shot's peak frame, first outer iteration, same
tolerance, prototype in scipy): block Jacobi 580 CG iterations, two-level 91 (2 cm slices); exact
per-slice solves would give 43, a symmetric multiplicative variant 86 at two products per iteration.
Thinner slices or twelve (affine) modes per slice gave no fewer iterations. On box beams of 2k to
200k tets the iterations per frame barely grow with the mesh (perf/results/2026-12-12-cpu-fem.json).

Cost on CPU (2 cores, shared): an application 0.15 ms against 1.0 ms for the matrix-free product
(25.9k tets), an update 4-6 ms. On CUDA (not yet measured): the factorisation is one thread over
the slices (~600 dependent float64 operations a slice: an estimated 0.05-0.15 ms for 88 slices),
then the explicit inverse by 6 n threads; ``coarse_slice_m`` trades slices (their cost) for CG
iterations (4 cm: 44 slices, ~20 % more iterations on the slap shot).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from stickwarp.fem.mesh import slice_aggregates
from stickwarp.kernels import fem as K

__all__ = ["TwoLevelPreconditioner"]


class TwoLevelPreconditioner:
    """Block-Jacobi + rigid-slice coarse correction for :class:`stickwarp.fem.FemSolver`'s system.

    Args:
        solver: the solver whose arrays (tets, rest matrices, material, constraints, proximal
            weights, block-Jacobi inverse) it reads.
        slice_m: slice thickness (m) of the aggregates.
        explicit_inverse: apply ``Ac^-1`` as a dense product with the explicit inverse (default on
            CUDA) instead of the sweeps of one thread (default on CPU).

    Attributes:
        aggregate: (V,) int slice of each node; ``num_slices``.
    """

    def __init__(self, solver, slice_m: float, *, explicit_inverse: bool | None = None) -> None:
        self.solver = s = solver
        dev = s.device
        self.device = dev
        agg, n = slice_aggregates(s.rest.numpy(), s.tets.numpy(), slice_m)
        self.aggregate_np, self.num_slices = agg, n
        order = np.argsort(agg, kind="stable").astype(np.int32)
        offsets = np.concatenate([[0], np.cumsum(np.bincount(agg, minlength=n))]).astype(np.int32)
        self.aggregate = wp.array(agg, dtype=int, device=dev)
        self.agg_nodes = wp.array(order, dtype=int, device=dev)
        self.agg_offsets = wp.array(offsets, dtype=int, device=dev)
        self.centroid = wp.zeros(n, dtype=wp.vec3d, device=dev)
        self.offset = wp.zeros(s.num_nodes, dtype=wp.vec3d, device=dev)
        self.coarse_diag = wp.zeros(n, dtype=K.mat66d, device=dev)
        self.coarse_off = wp.zeros(n, dtype=K.mat66d, device=dev)
        self.factor_diag = wp.zeros(n, dtype=K.mat66d, device=dev)
        self.factor_off = wp.zeros(n, dtype=K.mat66d, device=dev)
        self.coarse_rhs = wp.zeros(6 * n, dtype=wp.float64, device=dev)
        self.coarse_sol = wp.zeros(6 * n, dtype=wp.float64, device=dev)
        from stickwarp.fem.cg import cuda_layout

        self.explicit_inverse = cuda_layout(dev) if explicit_inverse is None else bool(explicit_inverse)
        self.inverse = wp.zeros(36 * n * n if self.explicit_inverse else 1, dtype=wp.float64, device=dev)
        # ordered sums (the solver's ordered_sums): the kernels store their blocks' parts, and
        # fem_coarse_gather_kernel sums each block's in the order of the CPU's atomics
        self.ordered = int(s.ordered_sums)
        self.gather_lanes = 32 if cuda_layout(dev) else 1
        T, S, V = s.num_tets, s.num_constraints, s.num_nodes
        self.parts = wp.zeros(3 * T + 3 * S + V if self.ordered else 1, dtype=K.mat66d, device=dev)
        start, slot = self._gather_lists() if self.ordered else ([0], [0])
        self.gather_start = wp.array(start, dtype=int, device=dev)
        self.gather_slot = wp.array(slot, dtype=int, device=dev)

    def _gather_lists(self) -> tuple[np.ndarray, np.ndarray]:
        """Each coarse block's parts (diagonal blocks 0..n-1, then the off-diagonal ones), in the
        order the CPU's atomics add them: the element kernel's, the penalties', the proximal terms'."""
        from stickwarp.fem.solver import node_gather

        s, n, agg = self.solver, self.num_slices, self.aggregate_np
        T, S = s.num_tets, s.num_constraints
        blocks, slots, keys = [], [], []

        def add(kind, base, nodes):
            ag = agg[nodes]
            j0 = ag.min(axis=1)
            spans = (ag != j0[:, None]).any(axis=1)
            idx = np.arange(len(nodes))
            sp = idx[spans]
            for block, slot, key in ((j0, base + 3 * idx, idx * 3), (j0[sp] + 1, base + 3 * sp + 1, sp * 3 + 1),
                                     (n + j0[sp], base + 3 * sp + 2, sp * 3 + 2)):
                blocks.append(block), slots.append(slot), keys.append(kind * 10**9 + key)

        add(0, 0, s.tets.numpy())
        if S:
            add(1, 3 * T, s.constraint_nodes_np)
        prox = np.flatnonzero(s.proximal.numpy() != 0.0)
        blocks.append(agg[prox]), slots.append(3 * T + 3 * S + prox), keys.append(2 * 10**9 + prox)
        return node_gather(2 * n, np.concatenate(blocks), np.concatenate(slots), np.concatenate(keys))

    def update(self, x: wp.array, rotation: wp.array) -> None:
        """Rebuilds the coarse matrix and its factor at positions ``x`` (V,) vec3d with the element
        rotations ``rotation`` (T,) (the block-Jacobi inverse is the solver's ``inv_diag``)."""
        s, dev, n = self.solver, self.device, self.num_slices
        # the centroids; the coarse matrix and ``coarse_rhs`` (kept zero between applications by
        # ``apply``) cleared by the same launch
        lanes = 32 if dev.is_cuda else 1  # ~70 nodes a slice at the pipeline's template
        wp.launch(K.fem_coarse_centroid_kernel, dim=n * lanes, block_dim=lanes, device=dev,
                  inputs=[x, self.agg_offsets, self.agg_nodes, lanes],
                  outputs=[self.centroid, self.coarse_diag, self.coarse_off, self.coarse_rhs], record_tape=False)
        wp.launch(K.fem_coarse_offset_kernel, dim=s.num_nodes, device=dev,
                  inputs=[x, self.aggregate, self.centroid], outputs=[self.offset], record_tape=False)
        T, S, o = s.num_tets, s.num_constraints, self.ordered
        wp.launch(K.fem_coarse_element_kernel, dim=T, device=dev,
                  inputs=[s.tets, s.Dm_inv, s.volume, s.material, rotation, self.aggregate, self.offset],
                  outputs=[self.coarse_diag, self.coarse_off, o, self.parts], record_tape=False)
        if S:
            wp.launch(K.fem_coarse_constraint_kernel, dim=S, device=dev,
                      inputs=[s.con_nodes, s.con_bary, s.constraint_stiffness, s.constraint_projection, self.aggregate,
                              self.offset], outputs=[self.coarse_diag, self.coarse_off, o, 3 * T, self.parts],
                      record_tape=False)
        wp.launch(K.fem_coarse_node_kernel, dim=s.num_nodes, device=dev,
                  inputs=[s.proximal, self.aggregate, self.offset],
                  outputs=[self.coarse_diag, o, 3 * T + 3 * S, self.parts], record_tape=False)
        if o:
            L = self.gather_lanes
            wp.launch(K.fem_coarse_gather_kernel, dim=2 * n * L, block_dim=L if L > 1 else None, device=dev,
                      inputs=[self.parts, self.gather_start, self.gather_slot, n, L],
                      outputs=[self.coarse_diag, self.coarse_off], record_tape=False)
        wp.launch(K.fem_coarse_factor_kernel, dim=1, device=dev, inputs=[self.coarse_diag, self.coarse_off, n],
                  outputs=[self.factor_diag, self.factor_off], record_tape=False)
        if self.explicit_inverse:
            wp.launch(K.fem_coarse_inverse_kernel, dim=6 * n, device=dev, inputs=[self.factor_diag, self.factor_off, n],
                      outputs=[self.inverse], record_tape=False)

    def coarse_solve(self, rhs: wp.array, out: wp.array) -> None:
        """``out = Ac^-1 rhs`` (both (6 n,) float64, distinct)."""
        n, dev = self.num_slices, self.device
        if self.explicit_inverse:
            wp.launch(K.fem_coarse_dense_mv_kernel, dim=6 * n, device=dev, inputs=[self.inverse, rhs, 6 * n],
                      outputs=[out], record_tape=False)
        else:
            wp.copy(out, rhs)
            wp.launch(K.fem_coarse_solve_kernel, dim=1, device=dev, inputs=[self.factor_diag, self.factor_off, n],
                      outputs=[out], record_tape=False)

    def apply(self, x: wp.array, y: wp.array, z: wp.array, alpha: float, beta: float) -> None:
        """``z = alpha M^-1 x + beta y`` ((V,) vec3; ``z`` may be ``y``). Three launches: the
        restriction, the coarse solve, the prolongation with block Jacobi (which also zeroes the
        restriction's buffer for the next call)."""
        s, dev = self.solver, self.device
        wp.launch(K.fem_coarse_restrict_kernel, dim=s.num_nodes, device=dev,
                  inputs=[x, self.aggregate, self.offset], outputs=[self.coarse_rhs], record_tape=False)
        self.coarse_solve(self.coarse_rhs, self.coarse_sol)
        wp.launch(K.fem_two_level_apply_kernel, dim=max(s.num_nodes, 6 * self.num_slices), device=dev,
                  inputs=[s.inv_diag, x, y, z, float(alpha), float(beta), self.aggregate, self.offset,
                          self.coarse_sol, s.num_nodes], outputs=[self.coarse_rhs], record_tape=False)

    def coarse_matrix(self) -> np.ndarray:
        """The assembled coarse matrix ``Ac`` (6n, 6n) float64, dense (for checks)."""
        n = self.num_slices
        D, O = self.coarse_diag.numpy(), self.coarse_off.numpy()
        A = np.zeros((6 * n, 6 * n))
        for j in range(n):
            A[6 * j:6 * j + 6, 6 * j:6 * j + 6] = D[j]
            if j + 1 < n:
                A[6 * j + 6:6 * j + 12, 6 * j:6 * j + 6] = O[j]
                A[6 * j:6 * j + 6, 6 * j + 6:6 * j + 12] = O[j].T
        return A

    def prolongation(self) -> np.ndarray:
        """``P`` (3V, 6n) float64, dense, at the offsets of the last update (for checks; small meshes)."""
        V, n = self.solver.num_nodes, self.num_slices
        rho = self.offset.numpy()
        P = np.zeros((3 * V, 6 * n))
        for i, j in enumerate(self.aggregate_np):
            r = rho[i]
            P[3 * i:3 * i + 3, 6 * j:6 * j + 3] = np.eye(3)
            P[3 * i:3 * i + 3, 6 * j + 3:6 * j + 6] = -np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
        return P
