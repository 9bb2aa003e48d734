"""Quasi-static co-rotational FEM solve with point (centreline) constraints, in Warp.

Positions are float64 (differences of float32 coordinates a metre from the origin would carry
~1e-5 of rounding strain into a 5 mm element, i.e. newtons of noise force at a stick's modulus),
and so are the coarse level and the CG's dot products; everything else, the CG's vectors included,
is float32.

Per frame, ``step`` moves the warm start ``x`` rigidly onto the targets (weighted Kabsch, optional)
and runs ``outer_iterations`` co-rotational iterations:

1. per element: ``F = Ds Dm^-1``, ``R = polar(F)`` (stored), the elastic force
   ``-R K_e (R^T x_e - X_e)`` into the right-hand side and ``R K_aa R^T`` into the block diagonal;
2. per constrained point ``p = sum_a w_a x_a`` with target ``t``: penalty
   ``k/2 (p - t)^T P (p - t)`` (``P = I``, or ``n n^T`` for a twist constraint);
3. per node: the external load and an optional proximal term ``alpha/2 |x - x_k|^2``;
4. preconditioned CG on ``A dx = f(x_k)``, ``A = sum_e R K_e R^T + penalties`` applied
   matrix-free (the element strain is formed from differences, so rigid translations give exactly
   zero: an assembled float32 matrix does not, and that spoils the soft bending modes of a slender
   beam), then ``x_{k+1} = x_k + dx``. The preconditioner (``config.preconditioner``) is two-level
   by default: block Jacobi plus a Galerkin coarse correction on the rigid motions of slices
   across the mesh (:mod:`stickwarp.fem.precond`), rebuilt from ``x_k`` and the rotations every
   outer iteration by kernels (no host work); block Jacobi alone is the other choice.

On CUDA every sum is taken in a fixed order (``ordered_sums``): the nodes' forces, diagonal blocks
and matrix-vector products gathered per node from per-corner parts, the coarse matrix and the
restriction per slice, the dot products per block and then in block order, so that two runs of a
shot give the same bits (float atomics summed in whatever order the threads ran). The CPU, whose
atomics run in thread order, gives the same bits both ways.

The fixed point of this iteration is the exact equilibrium of the co-rotated energy plus penalties
(stiffness warping, Müller & Gross 2004, with the Newton-form residual). ``__init__`` allocates
everything; ``step`` allocates nothing and on CUDA replays one CUDA graph. The CG is the solver's
own (:mod:`stickwarp.fem.cg`, ``config.cg_solver = "fused"``): four launches per iteration on
CUDA (four on CPU), its convergence test on the device (a conditional while node in the graph; on
CPU a host loop reading the device-side condition in place), the same code on both. The earlier
CG (``"warp"``: Warp's ``cg`` on CUDA, ~14 graph nodes per iteration; a host CG on zero-copy numpy
views on CPU) is kept for comparison.

Differentiable mode (``requires_grad=True``): every outer iteration keeps its own rotations, rhs and
positions; :meth:`FemSolver.solve_with_tape` records the assembly kernels on a ``wp.Tape`` and each
CG solve with ``tape.record_func`` whose backward is the adjoint CG solve ``A lambda = dL/d(dx)``,
``dL/d rhs = lambda`` and ``dL/d theta = -lambda^T (dA/d theta) dx`` (the bilinear form
differentiated on a local tape, reaching the rotations, hence the positions, and the material and
constraint stiffness). The polar decomposition has an analytic adjoint (the SVD's own is singular
at the rest state). :func:`fem_bend_torch` exposes the solve to torch.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp
from stickwarp.device import cuda_graphs_allowed
import warp.optim.linear as wpl

from stickwarp import kernels  # noqa: F401  (makes stickwarp.kernels importable)
from stickwarp.fem.cg import CgWorkspace, FusedCG
from stickwarp.fem.config import FemConfig
from stickwarp.fem.mesh import locate_points, youngs_modulus_for_bending_stiffness
from stickwarp.fem.precond import TwoLevelPreconditioner
from stickwarp.kernels import fem as K

__all__ = ["FemSolver", "fem_bend_torch"]


def node_gather(num_nodes: int, nodes: np.ndarray, slots: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CSR of each node's contribution slots in a fixed order: ``(start (V + 1,), slot (K,))``, node
    ``i``'s slots being ``slot[start[i]:start[i + 1]]`` sorted by ``keys`` (contribution ``k`` goes
    to ``nodes[k]`` from ``slots[k]``). Summing them in that order replaces float atomics, whose
    order on CUDA changes from run to run; with the keys in the order of the CPU's launch (thread
    index, then the order inside a thread) the CPU's sums keep their bits."""
    nodes = np.asarray(nodes, np.int64).ravel()
    order = np.lexsort((np.asarray(keys, np.int64).ravel(), nodes))
    start = np.zeros(num_nodes + 1, np.int32)
    np.cumsum(np.bincount(nodes, minlength=num_nodes), out=start[1:])
    return start, np.asarray(slots, np.int32).ravel()[order]


def _as_points(name: str, a, n: int | None = None) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and a.shape[0] != n):
        want = f"({n}, 3)" if n is not None else "(N, 3)"
        raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    return a


class FemSolver:
    """Co-rotational linear FEM of a tet mesh pulled towards target points.

    Args:
        rest_vertices: (V, 3) rest positions (m).
        tets: (T, 4) int node indices (positively oriented or not; volumes are taken absolute).
        constraint_points: (S, 3) rest positions (m) of the constrained points (e.g. shaft centreline
            samples), embedded in the tets here. Or give ``constraint_embedding``.
        constraint_embedding: ``(tet (S,), bary (S, 4))`` instead of ``constraint_points``.
        config: :class:`FemConfig`.
        device: ``"cpu"`` or ``"cuda:N"``.
        requires_grad: keep per-iteration buffers for :meth:`solve_with_tape`.
        ordered_sums: sum every node's and every dot product's parts in a fixed order, so that two
            runs give the same bits (default on CUDA, where float atomics sum in the order the
            threads run; off in differentiable mode, whose tape records the atomic assembly). The CPU
            runs its threads in order: there the atomics are already deterministic, and the
            ordered sums give the same bits (``True`` forces them, for tests).
        constraint_stiffness: (S,) N/m per constraint (default ``config.constraint_stiffness_n_per_m``).
        external_forces: (V, 3) N nodal loads (default none).

    The constraints must hold every rigid motion (the default ``proximal_relative`` is 0): e.g. a
    centreline alone leaves the twist about it free; add an off-axis point (or a twist
    constraint, as :class:`~stickwarp.fem.TemplateBender` does), or set ``proximal_relative``.

    Attributes:
        x: (V,) vec3 current positions (warm start of the next ``step``, result of the last one).
        targets: (S,) vec3 target positions of the constrained points (m).
        constraint_stiffness: (S,) float penalty stiffness (N/m); 0 switches a constraint off.
        constraint_projection: (S,) mat33 ``P`` of each penalty ``k/2 (p - t)^T P (p - t)``:
            identity (default) for a point, ``n n^T`` to hold a point along ``n`` only.
        material: (2,) float ``(E [Pa], nu)``.
        external_forces: (V,) vec3 nodal loads (N).
    """

    def __init__(
        self,
        rest_vertices: np.ndarray,
        tets: np.ndarray,
        constraint_points: np.ndarray | None = None,
        *,
        constraint_embedding: tuple[np.ndarray, np.ndarray] | None = None,
        config: FemConfig | None = None,
        device: str = "cpu",
        requires_grad: bool = False,
        constraint_stiffness: np.ndarray | None = None,
        external_forces: np.ndarray | None = None,
        ordered_sums: bool | None = None,
    ) -> None:
        self.config = cfg = config or FemConfig()
        self.device = wp.get_device(device)
        self.requires_grad = requires_grad
        self.ordered_sums = (self.device.is_cuda if ordered_sums is None else bool(ordered_sums)) and not requires_grad
        X = _as_points("rest_vertices", rest_vertices)
        tets = np.asarray(tets)
        if tets.ndim != 2 or tets.shape[1] != 4:
            raise ValueError(f"tets: expected shape (T, 4), got {tets.shape}")
        if tets.min() < 0 or tets.max() >= len(X):
            raise ValueError(f"tets: node indices must lie in [0, {len(X)}), got [{tets.min()}, {tets.max()}]")
        tets = tets.astype(np.int32)
        V, T = len(X), len(tets)
        self.num_nodes, self.num_tets = V, T

        if constraint_embedding is None:
            if constraint_points is None:
                raise ValueError("give constraint_points (S, 3) or constraint_embedding")
            con_tet, con_bary = locate_points(X, tets, _as_points("constraint_points", constraint_points))
        else:
            con_tet, con_bary = (np.asarray(a) for a in constraint_embedding)
        con_nodes = tets[con_tet.astype(np.int64)]
        S = len(con_nodes)
        self.num_constraints = S
        self.constraint_nodes_np, self.constraint_bary_np = con_nodes, np.asarray(con_bary, dtype=np.float64)

        E = cfg.youngs_modulus_pa
        if E is None:
            E = youngs_modulus_for_bending_stiffness(X, tets, cfg.bending_stiffness_nm2)
        dev = self.device
        self.rest = wp.array(X, dtype=wp.vec3d, device=dev)
        self.tets = wp.array(tets, dtype=wp.vec4i, device=dev)
        self.material = wp.array([E, cfg.poisson_ratio], dtype=float, device=dev, requires_grad=requires_grad)
        self.Dm_inv = wp.zeros(T, dtype=wp.mat33, device=dev)
        self.volume = wp.zeros(T, dtype=float, device=dev)
        wp.launch(K.fem_rest_kernel, dim=T, inputs=[self.rest, self.tets], outputs=[self.Dm_inv, self.volume], device=dev)

        self.con_nodes = wp.array(con_nodes, dtype=wp.vec4i, device=dev)
        self.con_bary = wp.array(self.constraint_bary_np, dtype=wp.vec4, device=dev)
        k = np.full(S, cfg.constraint_stiffness_n_per_m) if constraint_stiffness is None else np.asarray(constraint_stiffness)
        if k.shape != (S,):
            raise ValueError(f"constraint_stiffness: expected shape ({S},), got {k.shape}")
        self.constraint_stiffness = wp.array(k, dtype=float, device=dev, requires_grad=requires_grad)
        self.constraint_projection = wp.array(np.tile(np.eye(3), (S, 1, 1)), dtype=wp.mat33, device=dev)
        self.targets = wp.array(self.rest_constraint_points(), dtype=wp.vec3, device=dev, requires_grad=requires_grad)
        f = np.zeros((V, 3)) if external_forces is None else _as_points("external_forces", external_forces, V)
        self.external_forces = wp.array(f, dtype=wp.vec3, device=dev)
        # the contributions' slots: element e's corner a at 4 e + a, then constraint s's at 4 T + 4 s + a
        n_parts = 4 * T + 4 * S if self.ordered_sums else 1
        part_nodes = np.concatenate([tets.ravel(), con_nodes.ravel()]).astype(np.int64)
        part_slots = np.arange(4 * T + 4 * S)
        # assembly: the element kernel's atomics, then the constraint kernel's, each in index order
        start, slot = node_gather(V, part_nodes, part_slots, part_slots) if self.ordered_sums else ([0], [0])
        self.assembly_start = wp.array(start, dtype=int, device=dev)
        self.assembly_slot = wp.array(slot, dtype=int, device=dev)
        self.rhs_parts = wp.zeros(n_parts, dtype=wp.vec3, device=dev)
        self.diag_parts = wp.zeros(n_parts, dtype=wp.mat33, device=dev)
        n_it = cfg.outer_iterations if requires_grad else 1
        self._rot = [wp.zeros(T, dtype=wp.mat33, device=dev, requires_grad=requires_grad) for _ in range(n_it)]
        self._rhs = [wp.zeros(V, dtype=wp.vec3, device=dev, requires_grad=requires_grad) for _ in range(n_it)]
        self._dx = [wp.zeros(V, dtype=wp.vec3, device=dev, requires_grad=requires_grad) for _ in range(n_it)]
        self.x = wp.array(X, dtype=wp.vec3d, device=dev)
        if requires_grad:
            self._xs = [wp.array(X, dtype=wp.vec3d, device=dev, requires_grad=True) for _ in range(n_it + 1)]
        self.diag = wp.zeros(V, dtype=wp.mat33, device=dev)
        self.inv_diag = wp.zeros(V, dtype=wp.mat33, device=dev)
        self._Ap = wp.zeros(V, dtype=wp.vec3, device=dev)
        self._op_rot = self._rot[0]  # the rotations the operator applies (set per outer iteration)

        # proximal weight: a fraction of each node's rest stiffness diagonal (fixed, not differentiated)
        self.proximal = wp.zeros(V, dtype=float, device=dev)
        if cfg.proximal_relative > 0:
            self._rhs[0].zero_()
            wp.launch(K.fem_element_forces_kernel, dim=T, device=dev,
                      inputs=[self.rest, self.tets, self.Dm_inv, self.volume, self.material],
                      outputs=[self._rot[0], self._rhs[0], self.diag, 0, self.rhs_parts, self.diag_parts])
            D = self.diag.numpy()
            self.proximal.assign(cfg.proximal_relative * np.trace(D, axis1=1, axis2=2) / 3.0)

        # the CG's matvec: thread i does element i, then constraint i, then node i's proximal part
        # (where the proximal weight is not 0: fixed from here on), each corner in order; each part is
        # stored at its place in the nodes' lists (matvec_pos), which the update sums contiguously
        start, pos = [0], [0]
        if self.ordered_sums:
            prox = np.flatnonzero(self.proximal.numpy() != 0.0)
            thread = np.concatenate([np.repeat(np.arange(T), 4), np.repeat(np.arange(S), 4), prox])
            kind = np.concatenate([np.zeros(4 * T, np.int64), np.ones(4 * S, np.int64), np.full(len(prox), 2)])
            corner = np.concatenate([np.tile(np.arange(4), T + S), np.zeros(len(prox), np.int64)])
            entry = np.concatenate([np.arange(4 * T + 4 * S), 4 * T + 4 * S + prox])
            start, order = node_gather(V, np.concatenate([part_nodes, prox]), entry, thread * 12 + kind * 4 + corner)
            pos = np.full(4 * T + 4 * S + V, -1, np.int32)
            pos[order] = np.arange(len(order))
        self.matvec_start = wp.array(start, dtype=int, device=dev)
        self.matvec_pos = wp.array(pos, dtype=int, device=dev)
        self.matvec_parts = int(start[-1]) if self.ordered_sums else 1

        # two-level preconditioner (block Jacobi + rigid slices); None: block Jacobi alone
        self._two_level = (TwoLevelPreconditioner(self, cfg.coarse_slice_m) if cfg.preconditioner == "two_level"
                           else None)

        self._graph_ok = dev.is_cuda and cfg.use_cuda_graph and cuda_graphs_allowed()
        self.cg_iterations = wp.zeros(max(1, cfg.outer_iterations), dtype=int, device=dev)
        self._fused_cg = cfg.cg_solver == "fused"
        if requires_grad:
            self._lam = wp.zeros(V, dtype=wp.vec3, device=dev)
            self._adj_rhs = wp.zeros(V, dtype=wp.vec3, device=dev)
            self._bil_dx = wp.zeros(V, dtype=wp.vec3, device=dev)
            self._bil_tmp = wp.zeros(V, dtype=wp.vec3, device=dev, requires_grad=True)
            self._bil_out = wp.zeros(1, dtype=float, device=dev, requires_grad=True)
            self._minus_one = wp.array([-1.0], dtype=float, device=dev)
            self._rot_tmp = wp.zeros(T, dtype=wp.mat33, device=dev)
            self._scratch_rhs = wp.zeros(V, dtype=wp.vec3, device=dev)
        if self._fused_cg:
            # the solver's own CG (stickwarp.fem.cg), its launches recorded per (b, x, rotations)
            self._cg_work = CgWorkspace(self)
            self._cg_dummy66 = wp.zeros(1, dtype=K.mat66d, device=dev)
            self._adj_iterations = wp.zeros(1, dtype=int, device=dev)
            self._cg_solves: dict[tuple, FusedCG] = {}
            self._cg_on_device = True
        else:
            self._init_warp_cg()
        self._rigid_R = wp.zeros(1, dtype=wp.mat33, device=dev)
        self._rigid_t = wp.zeros(1, dtype=wp.vec3, device=dev)
        self._cg_iters_host = [0] * cfg.outer_iterations
        self._graph = None

    def _init_warp_cg(self) -> None:
        """The earlier CG (``config.cg_solver == "warp"``): Warp's ``cg`` on CUDA, a host CG on CPU."""
        cfg, dev, V = self.config, self.device, self.num_nodes
        n = 3 * V
        self.operator = wpl.LinearOperator((n, n), wp.float32, dev, self._matvec)
        self.preconditioner = wpl.LinearOperator((n, n), wp.float32, dev, self._precond_mv)
        check_every = 0 if self._graph_ok else max(1, cfg.cg_check_every)
        use_cond = self._graph_ok and wp.is_conditional_graph_supported()
        self._cg_on_device = self._graph_ok
        if dev.is_cuda:
            # Warp's CG: tiled dot products, device-side convergence test in a conditional graph node
            self._cg = wpl.cg(self.operator, self._rhs[0], self._dx[0], tol=cfg.cg_tolerance, atol=cfg.cg_absolute_tolerance_n,
                              maxiter=cfg.cg_max_iterations, M=self.preconditioner, check_every=check_every,
                              use_cuda_graph=use_cond, run=False)
        else:
            # On CPU Warp's tiled dot costs ~5 ms a call; a host CG on zero-copy numpy views of the same
            # arrays, with the Warp operator and preconditioner, is an order of magnitude faster.
            self._cg_r, self._cg_z, self._cg_p, self._cg_Ap = (wp.zeros(V, dtype=wp.vec3, device=dev) for _ in range(4))
            self._cg = self._cg_host
        if self.requires_grad:
            if dev.is_cuda:
                self._cg_adj = wpl.cg(self.operator, self._adj_rhs, self._lam, tol=cfg.cg_tolerance, atol=0.0,
                                      maxiter=cfg.cg_max_iterations, M=self.preconditioner,
                                      check_every=max(1, cfg.cg_check_every), use_cuda_graph=False, run=False)
            else:
                self._cg_adj = self._cg_host

    # ------------------------------------------------------------------------------------------
    def _matvec(self, x, y, z, alpha, beta):
        """``z = alpha A x + beta y`` with ``A = sum_e R K_e R^T + penalties + prox`` (matrix-free,
        two launches; ``_Ap`` is kept zero between products)."""
        dev = self.device
        wp.launch(K.fem_matvec_kernel, dim=max(self.num_tets, self.num_constraints), device=dev,
                  inputs=[x, self.tets, self.Dm_inv, self.volume, self.material, self._op_rot, self.num_tets,
                          self.con_nodes, self.con_bary, self.constraint_stiffness, self.constraint_projection,
                          self.num_constraints],
                  outputs=[self._Ap], record_tape=False)
        wp.launch(K.fem_matvec_finish_reset_kernel, dim=self.num_nodes, device=dev,
                  inputs=[self._Ap, x, self.proximal, y, z, float(alpha), float(beta)], record_tape=False)

    def _cg_host(self, b: wp.array, x: wp.array) -> tuple[int, float, float]:
        """Block-Jacobi preconditioned CG for CPU devices; ``x`` is the initial guess and the result.
        Returns ``(iterations, |r|, tolerance)`` like Warp's ``cg``."""
        cfg = self.config
        r, z, p, Ap = self._cg_r, self._cg_z, self._cg_p, self._cg_Ap
        rn, zn, pn, Apn, xn = (a.numpy().reshape(-1) for a in (r, z, p, Ap, x))
        self._matvec(x, b, r, -1.0, 1.0)
        bn = b.numpy().reshape(-1)
        atol = 0.0 if x is getattr(self, "_lam", None) else cfg.cg_absolute_tolerance_n
        tol_sq = max(cfg.cg_tolerance**2 * float(np.dot(bn, bn)), atol**2)
        rr = float(np.dot(rn, rn))
        if rr <= tol_sq:
            return 0, rr**0.5, tol_sq**0.5
        self._precond_mv(r, z, z, 1.0, 0.0)
        pn[:] = zn
        rz = float(np.dot(rn, zn))
        it = 0
        while it < cfg.cg_max_iterations:
            self._matvec(p, Ap, Ap, 1.0, 0.0)
            pAp = float(np.dot(pn, Apn))
            if pAp <= 0.0:
                break
            step = rz / pAp
            xn += step * pn
            rn -= step * Apn
            it += 1
            rr = float(np.dot(rn, rn))
            if rr <= tol_sq:
                break
            self._precond_mv(r, z, z, 1.0, 0.0)
            rz_new = float(np.dot(rn, zn))
            pn *= rz_new / rz
            pn += zn
            rz = rz_new
        return it, rr**0.5, tol_sq**0.5

    def _precond_mv(self, x, y, z, alpha, beta):
        if self._two_level is not None:
            self._two_level.apply(x, y, z, alpha, beta)
            return
        wp.launch(K.fem_block_diag_mv_kernel, dim=self.num_nodes, device=self.device,
                  inputs=[self.inv_diag, x, y, z, float(alpha), float(beta)], record_tape=False)

    def assembled_matrix(self, rotations: wp.array | None = None):
        """The system matrix ``sum_e R K_e R^T + penalties + prox`` as a scipy CSR matrix (3V, 3V)
        in float64, for the rotations of the last solve (or ``rotations``). Allocates; for checks
        and the scipy peer, not for the frame loop."""
        import scipy.sparse as sp

        tets = self.tets.numpy()
        V = self.num_nodes
        con_nodes = self.constraint_nodes_np
        pairs = np.stack([tets[:, a].astype(np.int64) * V + tets[:, b] for a in range(4) for b in range(4)], axis=1)
        keys = np.unique(np.concatenate([pairs.ravel(), np.arange(V, dtype=np.int64) * (V + 1)]))
        block_index = wp.array(np.searchsorted(keys, pairs).astype(np.int32).ravel(), dtype=int, device=self.device)
        values = wp.zeros(len(keys), dtype=wp.mat33, device=self.device)
        rot = self._op_rot if rotations is None else rotations
        wp.launch(K.fem_assemble_bsr_kernel, dim=self.num_tets, device=self.device,
                  inputs=[self.x, self.tets, self.Dm_inv, self.volume, self.material, rot, block_index], outputs=[values])
        rows, cols = keys // V, keys % V
        A = sp.bsr_matrix((values.numpy().astype(np.float64), cols, np.searchsorted(rows, np.arange(V + 1))),
                          shape=(3 * V, 3 * V)).tocsr()
        k = self.constraint_stiffness.numpy().astype(np.float64)
        w = self.constraint_bary_np
        # penalty k w_a w_b P: entries (3 n_a + i, 3 n_b + j)
        Pm = self.constraint_projection.numpy().astype(np.float64)  # (S, 3, 3)
        S = len(k)
        ra = 3 * con_nodes[:, :, None] + np.arange(3)[None, None, :]  # (S, 4, 3)
        rr = np.broadcast_to(ra[:, :, None, :, None], (S, 4, 4, 3, 3))
        cc = np.broadcast_to(ra[:, None, :, None, :], (S, 4, 4, 3, 3))
        vv = (k[:, None, None, None, None] * w[:, :, None, None, None] * w[:, None, :, None, None]
              * Pm[:, None, None, :, :])
        P = sp.coo_matrix((vv.ravel(), (rr.ravel(), cc.ravel())), shape=A.shape).tocsr()
        prox = sp.diags(np.repeat(self.proximal.numpy().astype(np.float64), 3))
        return A + P + prox

    def rest_constraint_points(self) -> np.ndarray:
        """(S, 3) rest positions of the constrained points (m)."""
        X = self.rest.numpy().astype(np.float64)
        nodes, bary = self.constraint_nodes_np, self.constraint_bary_np
        return np.einsum("sa,sai->si", bary, X[nodes])

    @property
    def positions(self) -> wp.array:
        """(V,) vec3 result of the last solve (in differentiable mode: the last iterate on the tape)."""
        return self._xs[-1] if self.requires_grad else self.x

    def reset(self, positions: np.ndarray | None = None) -> None:
        """Sets the warm start: ``positions`` (V, 3) m, or the rest shape."""
        if positions is None:
            wp.copy(self.x, self.rest)
        else:
            self.x.assign(_as_points("positions", positions, self.num_nodes))

    # ------------------------------------------------------------------------------------------
    def _assemble(self, x_in: wp.array, rhs: wp.array, rot: wp.array) -> None:
        """Rotations, force residual ``rhs`` and the block diagonal at ``x_in``."""
        dev = self.device
        ordered = int(self.ordered_sums)
        if not ordered:  # the ordered sums write every node
            rhs.zero_()
            self.diag.zero_()
        wp.launch(K.fem_element_forces_kernel, dim=self.num_tets, device=dev,
                  inputs=[x_in, self.tets, self.Dm_inv, self.volume, self.material],
                  outputs=[rot, rhs, self.diag, ordered, self.rhs_parts, self.diag_parts])
        if self.num_constraints:
            wp.launch(K.fem_constraint_forces_kernel, dim=self.num_constraints, device=dev,
                      inputs=[x_in, self.con_nodes, self.con_bary, self.constraint_stiffness, self.constraint_projection,
                              self.targets],
                      outputs=[rhs, self.diag, ordered, 4 * self.num_tets, self.rhs_parts, self.diag_parts])
        wp.launch(K.fem_node_terms_kernel, dim=self.num_nodes, device=dev,
                  inputs=[self.proximal, self.external_forces, ordered, self.assembly_start, self.assembly_slot,
                          self.rhs_parts, self.diag_parts], outputs=[rhs, self.diag])

    def _update_preconditioner(self, k: int, x_in: wp.array, rot: wp.array) -> None:
        wp.launch(K.fem_block_jacobi_kernel, dim=self.num_nodes, device=self.device,
                  inputs=[self.diag], outputs=[self.inv_diag], record_tape=False)
        if self._two_level is not None and (k == 0 or self.config.coarse_refresh == "outer"):
            self._two_level.update(x_in, rot)

    def _fused_solve(self, b: wp.array, x: wp.array, rot: wp.array, *, adjoint: bool, outer: int) -> FusedCG:
        """The fused CG solve ``A(rot) x = b`` (launches recorded once per combination of arrays)."""
        cfg = self.config
        key = (b.ptr, x.ptr, rot.ptr, adjoint, outer)
        solve = self._cg_solves.get(key)
        if solve is None:
            solve = FusedCG(self, b, x, rot, tol=cfg.cg_tolerance,
                            atol=0.0 if adjoint else cfg.cg_absolute_tolerance_n,
                            max_iterations=cfg.cg_max_iterations, check_every=cfg.cg_check_every,
                            iterations=self._adj_iterations if adjoint else self.cg_iterations,
                            outer=0 if adjoint else outer)
            self._cg_solves[key] = solve
        return solve

    def _solve(self, k: int, x_in: wp.array, rot: wp.array, rhs: wp.array, dx: wp.array) -> None:
        self._update_preconditioner(k, x_in, rot)
        self._op_rot = rot
        if self._fused_cg:
            self._fused_solve(rhs, dx, rot, adjoint=False, outer=k)()  # starts from dx = 0
            return
        dx.zero_()
        result = self._cg(b=rhs, x=dx)
        if self._cg_on_device:
            wp.launch(K.fem_store_int_kernel, dim=1, device=self.device, inputs=[result[0], k],
                      outputs=[self.cg_iterations], record_tape=False)
        else:
            self._cg_iters_host[k] = int(result[0])

    def _prealign(self, x: wp.array) -> None:
        if not (self.config.rigid_prealign and self.num_constraints):
            return
        lanes = 256 if self.device.is_cuda else 1
        wp.launch(K.fem_rigid_fit_kernel, dim=lanes, block_dim=lanes, device=self.device,
                  inputs=[x, self.con_nodes, self.con_bary, self.constraint_stiffness, self.constraint_projection,
                          self.targets, self.num_constraints,
                          float(self.config.rigid_prealign_regularisation), lanes],
                  outputs=[self._rigid_R, self._rigid_t], record_tape=False)
        wp.launch(K.fem_apply_rigid_kernel, dim=self.num_nodes, device=self.device,
                  inputs=[self._rigid_R, self._rigid_t], outputs=[x], record_tape=False)

    def _step_body(self) -> None:
        rhs, rot, dx = self._rhs[0], self._rot[0], self._dx[0]
        self._prealign(self.x)
        for k in range(self.config.outer_iterations):
            self._assemble(self.x, rhs, rot)
            self._solve(k, self.x, rot, rhs, dx)
            wp.launch(K.fem_add_kernel, dim=self.num_nodes, device=self.device, inputs=[self.x, dx], outputs=[self.x])

    def step(self, targets: wp.array | np.ndarray | torch.Tensor | None = None) -> wp.array:
        """One frame: bends the mesh so that the constrained points follow ``targets``.

        Args:
            targets: (S, 3) target positions (m) in the frame of ``x`` (world, if the warm start is
                posed); ``None`` keeps :attr:`targets` (write into it directly to avoid a copy).

        Returns:
            :attr:`x`, (V,) vec3 positions (m), also the warm start of the next call.
        """
        if targets is not None:
            self.set_targets(targets)
        if self._graph_ok:
            if self._graph is None:
                self._step_body()  # loads the modules; the capture below then records launches only
                with wp.ScopedCapture(device=self.device, force_module_load=False) as capture:
                    self._step_body()
                self._graph = capture.graph
            wp.capture_launch(self._graph)
        else:
            self._step_body()
        return self.x

    def set_targets(self, targets) -> None:
        """Copies (S, 3) targets (numpy, torch or Warp, on any device) into :attr:`targets`."""
        if isinstance(targets, torch.Tensor):
            if tuple(targets.shape) != (self.num_constraints, 3):
                raise ValueError(f"targets: expected shape ({self.num_constraints}, 3), got {tuple(targets.shape)}")
            targets = wp.from_torch(targets.detach().to(torch.float32).contiguous(), dtype=wp.vec3)
        elif isinstance(targets, np.ndarray):
            targets = wp.array(_as_points("targets", targets, self.num_constraints), dtype=wp.vec3, device=self.device)
        if targets.shape != (self.num_constraints,):
            raise ValueError(f"targets: expected {self.num_constraints} points, got shape {targets.shape}")
        wp.copy(self.targets, targets)

    def last_cg_iterations(self) -> list[int]:
        """CG iterations of each outer iteration of the last solve (reads the device on CUDA)."""
        if self._cg_on_device:
            return [int(v) for v in self.cg_iterations.numpy()]
        return list(self._cg_iters_host)

    # ------------------------------------------------------------------------------------------
    def solve_with_tape(self) -> wp.Tape:
        """The differentiable solve (``requires_grad=True``): the same iterations as ``step``, from
        the warm start :attr:`x`, recorded on a new tape; the result is :attr:`positions`."""
        if not self.requires_grad:
            raise RuntimeError("construct FemSolver(..., requires_grad=True) to record a tape")
        tape = wp.Tape()
        self._prealign(self.x)
        wp.copy(self._xs[0], self.x)
        for k in range(self.config.outer_iterations):
            rhs, rot, dx = self._rhs[k], self._rot[k], self._dx[k]
            x_in, x_out = self._xs[k], self._xs[k + 1]
            with tape:
                self._assemble(x_in, rhs, rot)
            self._solve(k, x_in, rot, rhs, dx)
            tape.record_func(self._make_adjoint(x_in, rot, rhs, dx), arrays=[rhs, rot, dx])
            with tape:
                wp.launch(K.fem_add_kernel, dim=self.num_nodes, device=self.device, inputs=[x_in, dx], outputs=[x_out])
        wp.copy(self.x, self._xs[-1])
        return tape

    def _make_adjoint(self, x_in: wp.array, rot: wp.array, rhs: wp.array, dx: wp.array):
        """Backward of ``dx = A(R, E, nu, k)^-1 rhs``: ``lambda = A^-1 dL/d(dx)``, ``dL/d rhs = lambda``,
        and ``dL/d theta = -lambda^T (dA/d theta) dx`` for the operator's inputs (rotations,
        material, constraint stiffness), taken by differentiating the bilinear form
        ``lambda^T A dx`` on a local tape."""

        def adjoint() -> None:
            dev = self.device
            # block-Jacobi diagonal of this iteration's matrix (the shared buffer holds the last one)
            self._assemble_diag_only(x_in, rot)
            wp.copy(self._adj_rhs, dx.grad)
            self._op_rot = rot
            if self._fused_cg:
                self._fused_solve(self._adj_rhs, self._lam, rot, adjoint=True, outer=0)()
            else:
                self._lam.zero_()
                self._cg_adj(b=self._adj_rhs, x=self._lam)
            wp.launch(K.fem_accumulate_vec3_kernel, dim=self.num_nodes, device=dev, inputs=[self._lam],
                      outputs=[rhs.grad], record_tape=False)
            wp.copy(self._bil_dx, dx)
            self._bil_tmp.zero_()
            self._bil_tmp.grad.zero_()
            self._bil_out.zero_()
            self._bil_out.grad.zero_()
            local = wp.Tape()
            with local:
                wp.launch(K.fem_element_matvec_kernel, dim=self.num_tets, device=dev,
                          inputs=[self._bil_dx, self.tets, self.Dm_inv, self.volume, self.material, rot],
                          outputs=[self._bil_tmp])
                if self.num_constraints:
                    wp.launch(K.fem_constraint_matvec_kernel, dim=self.num_constraints, device=dev,
                              inputs=[self._bil_dx, self.con_nodes, self.con_bary, self.constraint_stiffness,
                                      self.constraint_projection],
                              outputs=[self._bil_tmp])
                wp.launch(K.fem_dot_kernel, dim=self.num_nodes, device=dev, inputs=[self._lam, self._bil_tmp],
                          outputs=[self._bil_out])
            local.backward(grads={self._bil_out: self._minus_one})

        return adjoint

    def _assemble_diag_only(self, x_in: wp.array, rot: wp.array) -> None:
        scratch_rhs = self._scratch_rhs  # forces are not needed here
        scratch_rhs.zero_()
        self.diag.zero_()
        rot_tmp = self._rot_scratch()
        wp.launch(K.fem_element_forces_kernel, dim=self.num_tets, device=self.device,
                  inputs=[x_in, self.tets, self.Dm_inv, self.volume, self.material],
                  outputs=[rot_tmp, scratch_rhs, self.diag, 0, self.rhs_parts, self.diag_parts], record_tape=False)
        if self.num_constraints:
            wp.launch(K.fem_constraint_forces_kernel, dim=self.num_constraints, device=self.device,
                      inputs=[x_in, self.con_nodes, self.con_bary, self.constraint_stiffness, self.constraint_projection,
                              self.targets],
                      outputs=[scratch_rhs, self.diag, 0, 0, self.rhs_parts, self.diag_parts], record_tape=False)
        wp.launch(K.fem_node_terms_kernel, dim=self.num_nodes, device=self.device,
                  inputs=[self.proximal, self.external_forces, 0, self.assembly_start, self.assembly_slot,
                          self.rhs_parts, self.diag_parts], outputs=[scratch_rhs, self.diag], record_tape=False)
        self._update_preconditioner(0, x_in, rot)

    def _rot_scratch(self) -> wp.array:
        return self._rot_tmp

    # ------------------------------------------------------------------------------------------
    def elastic_energy_and_forces(self, positions: np.ndarray | None = None) -> tuple[float, np.ndarray]:
        """Co-rotated elastic energy (J) and nodal forces ``-dE/dx`` (V, 3) N at ``positions`` (V, 3) m
        (default :attr:`x`). Allocates: for checks, not for the frame loop."""
        x = self.x if positions is None else wp.array(_as_points("positions", positions, self.num_nodes), dtype=wp.vec3d, device=self.device)
        energy = wp.zeros(1, dtype=float, device=self.device)
        forces = wp.zeros(self.num_nodes, dtype=wp.vec3, device=self.device)
        wp.launch(K.fem_energy_kernel, dim=self.num_tets, device=self.device,
                  inputs=[x, self.tets, self.Dm_inv, self.volume, self.material], outputs=[energy, forces])
        return float(energy.numpy()[0]), forces.numpy().astype(np.float64)


class _FemBendFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, solver: FemSolver, targets: torch.Tensor, material: torch.Tensor, stiffness: torch.Tensor):
        solver.set_targets(targets)
        wp.copy(solver.material, wp.from_torch(material.detach().to(torch.float32).contiguous()))
        wp.copy(solver.constraint_stiffness, wp.from_torch(stiffness.detach().to(torch.float32).contiguous()))
        ctx.solver = solver
        ctx.tape = solver.solve_with_tape()
        # results come back on the caller's devices and dtypes (the solver may live elsewhere)
        ctx.dtypes = [(t.device, t.dtype) for t in (targets, material, stiffness)]
        return wp.to_torch(solver.positions).clone().to(device=targets.device, dtype=targets.dtype)

    @staticmethod
    def backward(ctx, grad_x: torch.Tensor):
        solver, tape = ctx.solver, ctx.tape
        tape.zero()
        for a in (solver.targets, solver.material, solver.constraint_stiffness):
            a.grad.zero_()
        g = wp.from_torch(grad_x.detach().to(device=wp.device_to_torch(solver.device), dtype=torch.float64).contiguous(),
                          dtype=wp.vec3d)
        tape.backward(grads={solver.positions: g})
        out = (wp.to_torch(solver.targets.grad).clone(), wp.to_torch(solver.material.grad).clone(),
               wp.to_torch(solver.constraint_stiffness.grad).clone())
        tape.zero()
        return None, *(o.to(device=dev, dtype=dt) for o, (dev, dt) in zip(out, ctx.dtypes))


def fem_bend_torch(solver: FemSolver, targets: torch.Tensor, material: torch.Tensor | None = None,
                   stiffness: torch.Tensor | None = None) -> torch.Tensor:
    """Differentiable FEM bend for torch: node positions (V, 3) m from targets (S, 3) m.

    Args:
        solver: a :class:`FemSolver` built with ``requires_grad=True`` on the tensors' device.
        targets: (S, 3) target positions of the constrained points (m).
        material: (2,) ``(E [Pa], nu)``; default the solver's current values.
        stiffness: (S,) constraint stiffness (N/m); default the solver's current values.

    The solve starts from the solver's warm start ``x`` and leaves its result there.
    """
    if material is None:
        material = wp.to_torch(solver.material).detach().clone()
    if stiffness is None:
        stiffness = wp.to_torch(solver.constraint_stiffness).detach().clone()
    return _FemBendFunction.apply(solver, targets, material, stiffness)
