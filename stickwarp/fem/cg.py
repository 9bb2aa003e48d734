"""The FEM's preconditioned CG, fused: four launches per iteration on CUDA (three without the
ordered sums; four on CPU) and no host sync.

Per iteration (kernels in :mod:`stickwarp.kernels.fem`, "Fused preconditioned CG"):

1. ``fem_cg_matvec_kernel``: ``q = A p'`` matrix-free (elements, penalties, proximal term in one
   launch) and ``p'^T A p'``, with the new search direction ``p' = z + beta p`` formed where it is
   read (``z = D^-1 r + P yc``: the block-Jacobi part stored, the coarse part from ``yc``);
2. ``fem_cg_update_kernel``: ``p = p'``, ``x += alpha p``, ``r -= alpha q``, the block-Jacobi part of
   ``z``, ``r.r``, ``r.z`` and the coarse restriction ``P^T r`` (block Jacobi folded in);
2b. with the ordered sums (``FemSolver.ordered_sums``, CUDA's default) ``fem_cg_restrict_kernel``:
   ``P^T r`` per slice in a fixed order (the update's float atomics summed in the order the threads
   ran, so two CUDA runs parted in the last bits), and the update sums each node's ``q`` from the
   matvec's per-corner parts (a gather in the CPU atomics' order) instead of atomics;
3. the coarse kernel: ``yc = Ac^-1 P^T r`` (on CUDA the product with the explicit inverse, 6n
   threads; on CPU one thread's sweeps; block Jacobi alone: none), ``(P^T r).yc`` (the coarse part
   of ``r.z``), and in its thread 0 the convergence test, which sets the loop's condition.

On CPU a per-node launch stores ``p'`` ahead of the matvec instead (forming it four times a node
in the matvec cost more than the matvec; on CUDA the arithmetic is free and a launch is not).
Dot products are float64, summed per block (on CUDA one atomic a block, or with the ordered sums
each block's sum kept and the last block to finish adding them in block order), in rotating slots
so that nothing is cleared or copied between iterations. A solve is one memset and two launches (the setup:
``r = b``, ``x = 0``; the first coarse solve and test), then the loop: ``wp.capture_while`` on the
condition, i.e. a conditional while node when captured in a CUDA graph (plus Warp's one
condition-setting kernel per trip, and a trip is 4 iterations on CUDA) and a host loop that
reads the condition in place on CPU (no copy, CPU launches are synchronous). Outside a capture
on CUDA (the differentiable mode's solves) the host tests every ``cg_check_every`` iterations;
the kernels are no-ops once the condition is 0, so the extra iterations cost launches only, as
does the fixed schedule of ``cg_max_iterations`` iterations captured where conditional graph
nodes are not supported (~2-3 us a no-op node on a GPU: for 300 iterations at ~40 needed,
~2 ms a step).

The iteration is textbook PCG from ``x = 0`` with the stopping rule of :meth:`FemSolver._cg_host`
(``|r| <= max(tol |b|, atol)`` after an update, at most ``maxiter`` updates, stop when
``p^T A p <= 0``); ``p^T A p`` is summed as the elements' ``V sigma : eps`` (non-negative).
"""

from __future__ import annotations

import warp as wp

from stickwarp.kernels import fem as K

__all__ = ["FusedCG", "CgWorkspace"]

#: Tests only: lay the CG and the preconditioner out as on CUDA (blocks of lanes, tile sums, the
#: block sums' fixed order, the explicit coarse inverse) on a CPU device run with Warp's CPU blocks.
CUDA_LAYOUT_ON_CPU = False


def cuda_layout(device) -> bool:
    """Whether the FEM's kernels on ``device`` take CUDA's layout (see :data:`CUDA_LAYOUT_ON_CPU`)."""
    return device.is_cuda or CUDA_LAYOUT_ON_CPU


class CgWorkspace:
    """The buffers that the solver's fused CG solves share (allocated once per solver)."""

    def __init__(self, solver) -> None:
        s = solver
        dev = s.device
        V = s.num_nodes
        self.device = dev
        gpu = cuda_layout(dev)
        self.block = 256 if gpu else 1  # CPU "blocks" hold one thread (plain atomics)
        # threads per row of the dense coarse product (a warp pair: the rows are ~1k long)
        self.coarse_lanes = 64 if gpu else 1
        # CPU: p' = z + beta p stored by a per-node launch before the matvec (forming it per element,
        # four times a node, made the matvec 2.2x slower: 2.4 against 1.1 ms at 25.9k tets); CUDA:
        # formed per element (one launch fewer per iteration; the arithmetic is hidden by latency)
        self.stored_direction = int(dev.is_cpu)
        # CG iterations per trip of the loop: Warp's while node adds a condition-setting kernel per
        # trip, so on CUDA 4 iterations a trip give 3.25 nodes an iteration instead of 4, for at
        # most 3 no-op iterations (early-exiting kernels) at the end; on CPU the test is free
        self.unroll = 4 if dev.is_cuda else 1
        pc = s._two_level
        self.use_coarse = int(pc is not None)
        m = 6 * pc.num_slices if pc is not None else 1
        self.coarse_size = m
        self.r, self.z, self.p, self.q = (wp.zeros(V, dtype=wp.vec3, device=dev) for _ in range(4))
        # scalars and the coarse right-hand side in one buffer: one memset clears both
        self.work = wp.zeros(K.CG_SCALARS + m, dtype=wp.float64, device=dev)
        self.scalars = self.work[: K.CG_SCALARS]
        self.coarse_rhs = self.work[K.CG_SCALARS:]
        self.coarse = wp.zeros(m, dtype=wp.float64, device=dev)
        self.state = wp.zeros(3, dtype=wp.int32, device=dev)
        self.condition = self.state[2:3]
        if pc is not None:
            self.aggregate, self.offset = pc.aggregate, pc.offset
        else:
            self.aggregate = wp.zeros(1, dtype=int, device=dev)
            self.offset = wp.zeros(1, dtype=wp.vec3d, device=dev)
        self.conditional = dev.is_cuda and wp.is_conditional_graph_supported()
        # ordered sums (solver.ordered_sums): the matvec's per-corner parts, summed per node by the
        # update; the dot products' block sums kept per block and summed in block order by the
        # block that finishes last (CUDA; CPU's one-thread blocks add in thread order)
        self.ordered = int(s.ordered_sums)
        T, S = s.num_tets, s.num_constraints
        self.q_parts = wp.zeros(s.matvec_parts, dtype=wp.vec3, device=dev)
        rows = 6 * pc.num_slices if pc is not None and pc.explicit_inverse else 0
        max_blocks = max(-(-max(V, T, S, m) // self.block), rows)
        self.sum_ordered = bool(self.ordered and gpu)
        self.parts = wp.zeros((K.CG_SCALARS, max_blocks if self.sum_ordered else 1), dtype=wp.float64, device=dev)
        self.counts = wp.zeros(K.CG_SCALARS, dtype=wp.int32, device=dev)
        # the ordered restriction P^T r: a block of 32 threads a slice (~70 nodes) on CUDA
        self.restrict_lanes = 32 if gpu else 1


class FusedCG:
    """One configured solve ``A x = b`` of a :class:`~stickwarp.fem.FemSolver` (from ``x = 0``),
    its launches recorded once; ``__call__`` runs it (capturable in a CUDA graph).

    Args:
        solver: the solver (operator arrays, block-Jacobi inverse ``inv_diag``, two-level
            preconditioner) and its :class:`CgWorkspace` ``solver._cg_work``.
        b: (V,) vec3 right-hand side. x: (V,) vec3 solution (overwritten).
        rotation: (T,) mat33 element rotations of the operator.
        atol: absolute tolerance (N) on ``|r|``; ``tol`` relative to ``|b|``.
        iterations: (n,) int array receiving the iteration count at ``outer`` (``outer < 0``: none).
    """

    def __init__(self, solver, b: wp.array, x: wp.array, rotation: wp.array, *, tol: float, atol: float,
                 max_iterations: int, check_every: int, iterations: wp.array, outer: int) -> None:
        s, w = solver, solver._cg_work
        dev = s.device
        self.work = w
        self.max_iterations = int(max_iterations)
        self.check_every = max(1, int(check_every))
        self.unroll = w.unroll
        B = w.block
        V, T, S = s.num_nodes, s.num_tets, s.num_constraints

        def tiled(kernel, n, inputs):
            # 1-D over whole blocks (a 2-D launch_tiled grid cost the CPU ~11 ns a thread: 0.3 ms a
            # matvec at 25.9k tets); the block sums' fixed order needs the launch's block count
            blocks = (n + B - 1) // B
            return wp.launch(kernel, dim=blocks * B, block_dim=B, device=dev,
                             inputs=[*inputs, w.parts, w.counts, blocks if w.sum_ordered else 0],
                             record_cmd=True, record_tape=False)

        self._setup = tiled(K.fem_cg_setup_kernel, V,
                            [b, s.inv_diag, w.aggregate, w.offset, w.use_coarse, V, B,
                             x, w.r, w.z, w.p, w.q, w.coarse_rhs, w.scalars, w.state, w.ordered])
        self._direction = (wp.launch(K.fem_cg_direction_kernel, dim=V, device=dev,
                                     inputs=[w.coarse, w.aggregate, w.offset, w.use_coarse, w.z, w.p, w.scalars,
                                             w.state], record_cmd=True, record_tape=False)
                           if w.stored_direction else None)
        self._matvec = tiled(K.fem_cg_matvec_kernel, max(V, T, S, w.coarse_size),
                             [w.z, w.p, w.coarse, w.aggregate, w.offset, w.use_coarse, w.stored_direction,
                              s.tets, s.Dm_inv, s.volume, s.material, rotation, T,
                              s.con_nodes, s.con_bary, s.constraint_stiffness, s.constraint_projection, S,
                              s.proximal, V, B, w.q, w.coarse_rhs, w.scalars, w.state, w.ordered, s.matvec_pos,
                              w.q_parts])
        self._update = tiled(K.fem_cg_update_kernel, V,
                             [s.inv_diag, w.coarse, w.aggregate, w.offset, w.use_coarse, w.stored_direction, V, B,
                              x, w.r, w.z, w.p, w.q, w.coarse_rhs, w.scalars, w.state, w.ordered,
                              s.matvec_start, w.q_parts])
        pc = s._two_level
        # the ordered restriction, after the setup and each update (else the update's atomics)
        self._restrict = None
        if w.ordered and pc is not None:
            L = w.restrict_lanes
            self._restrict = wp.launch(K.fem_cg_restrict_kernel, dim=pc.num_slices * L, block_dim=L if L > 1 else None,
                                       device=dev, inputs=[w.r, pc.agg_offsets, pc.agg_nodes, w.offset, L, w.state],
                                       outputs=[w.coarse_rhs], record_cmd=True, record_tape=False)
        test = [wp.float64(tol * tol), wp.float64(atol * atol), self.max_iterations, int(outer)]
        if pc is not None and pc.explicit_inverse:
            n = 6 * pc.num_slices
            lanes = w.coarse_lanes
            self._coarse = wp.launch(K.fem_cg_coarse_dense_kernel, dim=n * lanes, block_dim=lanes, device=dev,
                                     inputs=[pc.inverse, w.coarse_rhs, n, lanes, *test, w.coarse, w.scalars, w.state,
                                             iterations, w.parts, w.counts, n if w.sum_ordered and lanes > 1 else 0],
                                     record_cmd=True, record_tape=False)
        else:
            count = pc.num_slices if pc is not None else 0
            fd, fo = (pc.factor_diag, pc.factor_off) if pc is not None else (s._cg_dummy66, s._cg_dummy66)
            self._coarse = wp.launch(K.fem_cg_coarse_sweep_kernel, dim=1, device=dev,
                                     inputs=[fd, fo, count, w.coarse_rhs, *test, w.coarse, w.scalars, w.state,
                                             iterations], record_cmd=True, record_tape=False)

    def _iteration(self) -> None:
        if self._direction is not None:
            self._direction.launch()
        self._matvec.launch()
        self._update.launch()
        if self._restrict is not None:
            self._restrict.launch()
        self._coarse.launch()

    def _body(self) -> None:
        """One trip of the loop: ``unroll`` iterations (no-ops once converged)."""
        for _ in range(self.unroll):
            self._iteration()

    def start(self) -> None:
        """The solve's set-up: one memset, ``r = b``, ``x = 0``, the first coarse solve and test."""
        self.work.work.zero_()
        self._setup.launch()
        if self._restrict is not None:
            self._restrict.launch()
        self._coarse.launch()

    def __call__(self) -> None:
        w = self.work
        self.start()
        dev = w.device
        if dev.is_cpu:
            wp.capture_while(w.condition, self._body)  # a host loop reading the condition in place
        elif dev.is_capturing:
            if w.conditional:
                wp.capture_while(w.condition, self._body)
            else:  # a fixed schedule; the iterations past convergence are no-ops
                for _ in range(self.max_iterations):
                    self._iteration()
        else:
            done = 0
            while done < self.max_iterations:
                for _ in range(min(self.check_every, self.max_iterations - done)):
                    self._iteration()
                done += self.check_every
                if not int(w.condition.numpy()[0]):
                    break
