"""ICP in Warp (thesis 3.4), the semantics of Open3D's ``registration_icp``.

Per iteration: nearest target within ``max_distance`` of each transformed source point (hash
grid), per-point sums, fixed-order partial sums, and a one-thread solve that computes fitness
and inlier RMSE, applies Open3D's convergence test and composes the update. All iterations are
launched up front; a device flag makes the kernels after convergence return at once, so there is
no host synchronisation inside a run and the launch sequence can be captured in a CUDA graph.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp
from stickwarp.device import cuda_graphs_allowed

from stickwarp.align._arrays import as_points, grid_dims
from stickwarp.kernels import align as K

__all__ = ["ICP", "ICPResult", "icp"]

# CUDA block size of the solve.
ICP_SOLVE_LANES = 256
# Threads per correspondence search on CUDA (see kernels.align.icp_nearest): 8, an octant of the
# search's box each, which splits the grid walk itself. (32 threads each testing a share of the
# candidates of one walk made it slower on the H200, 4.4 -> 5.9 ms a 30-iteration run, 2026-12-21;
# the octants: the pipeline's icp_correspond 77 -> 36 us a launch on the H100, 8 octants x 4 shares
# slower again, 2026-12-25.)
ICP_SEARCH_LANES = 8

_METHODS = {"point_to_point": K.ICP_POINT_TO_POINT, "point_to_plane": K.ICP_POINT_TO_PLANE}


@dataclasses.dataclass
class ICPResult:
    """Host copy of an ICP run: ``transformation`` (4, 4) float64 taking source to target, metres;
    ``fitness`` (inlier fraction of the source), ``inlier_rmse`` (metres), ``iterations`` (updates
    applied), ``converged`` (stopped on the relative criteria rather than the iteration cap)."""

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float
    iterations: int
    converged: bool


class ICP:
    """A reusable ICP solver for a source of fixed size (the template's vertices).

    ``__init__`` allocates everything; :meth:`run` copies the inputs into its buffers, rebuilds the
    target hash grid and launches the iterations, allocating nothing once the target buffer is
    large enough. On CUDA the launches are captured once into a CUDA graph and replayed.

    Args:
        n_source: number of source points.
        max_distance_m: max correspondence distance, metres.
        method: ``"point_to_point"`` or ``"point_to_plane"`` (target normals needed).
        max_iteration: updates at most (Open3D's default 30).
        relative_fitness, relative_rmse: Open3D's convergence thresholds (rmse in metres).
        target_capacity: initial size of the target buffer (grows if needed).
        device: Warp device.
        cell_fraction, fine_cell_fraction: the cells of the target's two grids as fractions of
            ``max_distance_m``: the coarse grid's for a search without a match from the last
            iteration, the fine grid's for a search bounded by it (``icp_correspond``). The same
            correspondences whatever they are (see :meth:`run`), only the cost of a query changes.
        warm_search: bound each search by the last iteration's match (``False``: the coarse grid's
            rings alone; the same correspondences, for comparison).
        search_lanes: threads per source point's search (1, or a multiple of 8: each queries an
            octant of the search's box; the same correspondences); ``None``: ``ICP_SEARCH_LANES``
            on CUDA, 1 on CPU (whose blocks are one thread unless ``wp.config.enable_cpu_blocks``).
    """

    def __init__(self, n_source: int, *, max_distance_m: float, method: str = "point_to_point",
                 max_iteration: int = 30, relative_fitness: float = 1e-6, relative_rmse: float = 1e-6,
                 target_capacity: int = 1 << 14, device: str = "cpu", use_graph: bool = True,
                 cell_fraction: float = 1.0, fine_cell_fraction: float = 0.5, warm_search: bool = True,
                 search_lanes: int | None = None) -> None:
        if method not in _METHODS:
            raise ValueError(f"method: expected one of {sorted(_METHODS)}, got {method!r}")
        if n_source < 1:
            raise ValueError(f"n_source: expected at least 1 point, got {n_source}")
        self.n_source = int(n_source)
        self.max_distance_m = float(max_distance_m)
        self.method = method
        self.max_iteration = int(max_iteration)
        self.relative_fitness = float(relative_fitness)
        self.relative_rmse = float(relative_rmse)
        for name, value in (("cell_fraction", cell_fraction), ("fine_cell_fraction", fine_cell_fraction)):
            if not 0.0 < value <= 1.0:
                raise ValueError(f"{name}: expected a fraction in (0, 1], got {value!r}")
        self.cell_fraction = float(cell_fraction)
        self.fine_cell_fraction = float(fine_cell_fraction)
        self.warm_search = bool(warm_search)
        self.device = str(wp.get_device(device))
        d = self.device
        self.n_parts = max(1, min(256, self.n_source // 16))
        self.source = wp.zeros(self.n_source, dtype=wp.vec3, device=d)
        self.source_normals = wp.zeros(self.n_source, dtype=wp.vec3, device=d)
        self.viewpoint = wp.vec3d(0.0, 0.0, 0.0)
        self._cull = False
        self.sums = wp.zeros((self.n_source, 29), dtype=wp.float64, device=d)
        self.partial = wp.zeros((self.n_parts, 29), dtype=wp.float64, device=d)
        self.done = wp.zeros(1, dtype=wp.int32, device=d)
        self.transform = wp.zeros(1, dtype=wp.mat44d, device=d)
        self.init = wp.array([np.eye(4)], dtype=wp.mat44d, device=d)
        self.history = wp.zeros((self.max_iteration + 1, 2), dtype=wp.float64, device=d)
        self.result = wp.zeros(4, dtype=wp.float64, device=d)
        self._use_graph = use_graph and wp.get_device(d).is_cuda and cuda_graphs_allowed()
        # threads of the solve (see the kernel); 1 on CPU, where a block's tile reductions do not
        # span its threads
        self.solve_lanes = ICP_SOLVE_LANES if wp.get_device(d).is_cuda else 1
        if search_lanes is None:
            search_lanes = ICP_SEARCH_LANES if wp.get_device(d).is_cuda else 1
        if not (search_lanes == 1 or (search_lanes >= 8 and search_lanes % 8 == 0 and search_lanes <= 256)):
            raise ValueError(f"search_lanes: expected 1 or a multiple of 8 up to 256, got {search_lanes!r}")
        self.search_lanes = int(search_lanes)
        self.match = wp.full(self.n_source, -1, dtype=wp.int32, device=d)  # each point's last match (-1: none)
        self._graph = None
        self._alloc_target(int(target_capacity))

    def _alloc_target(self, capacity: int) -> None:
        d = self.device
        self.capacity = capacity
        self.target = wp.zeros(capacity, dtype=wp.vec3, device=d)
        self.target_normals = wp.zeros(capacity, dtype=wp.vec3, device=d)
        side = grid_dims(capacity)
        self.grid = wp.HashGrid(side, side, side, device=d)
        self.grid.reserve(capacity)
        self.fine_grid = wp.HashGrid(side, side, side, device=d)
        self.fine_grid.reserve(capacity)
        self._graph = None

    def _launch_all(self) -> None:
        d = self.device
        wp.copy(self.transform, self.init)
        self.done.zero_()
        self.result.zero_()
        self.match.fill_(-1)
        method = int(_METHODS[self.method])
        vl = self.solve_lanes
        for k in range(self.max_iteration + 1):
            sl = self.search_lanes
            wp.launch(K.icp_correspond, dim=self.n_source * sl, block_dim=sl if sl > 1 else None,
                      inputs=[self.done, self.transform, self.source, self.grid.id, self.fine_grid.id, self.target,
                              self.target_normals, self.max_distance_m, method, int(self._cull),
                              self.source_normals, self.viewpoint, int(self.warm_search), sl],
                      outputs=[self.match, self.sums], device=d)
            wp.launch(K.icp_partial, dim=(self.n_parts, 29), inputs=[self.done, self.sums], outputs=[self.partial], device=d)
            wp.launch(K.icp_solve, dim=vl, block_dim=vl if vl > 1 else None,
                      inputs=[self.done, self.partial, self.n_source, k, self.max_iteration,
                              self.relative_fitness, self.relative_rmse, method, vl],
                      outputs=[self.transform, self.history, self.result], device=d)

    def set_viewpoint(self, viewpoint, source_normals) -> None:
        """Cull back-facing source points from now on: a source point takes part only while its
        transformed normal faces ``viewpoint`` (``(3,)`` metres, target frame); ``source_normals``
        ``(n_source, 3)`` are the source's outward normals. ``None`` switches culling off.
        (Not Open3D's ICP: for a complete template against a one-sided cloud.)"""
        if viewpoint is None:
            self._cull = False
        else:
            wp.copy(self.source_normals, as_points(source_normals, self.device, "source_normals"))
            self.viewpoint = wp.vec3d(*np.asarray(viewpoint, dtype=np.float64).reshape(3))
            self._cull = True
        self._graph = None

    def run(self, source, target, *, target_normals=None, init=None, n_target: int | None = None) -> None:
        """Aligns ``source`` onto ``target``; results stay on the device (:attr:`transform`,
        :attr:`result`), read them with :meth:`fetch`.

        Args:
            source: ``(n_source, 3)`` metres.
            target: ``(M, 3)`` metres (a Warp vec3 array avoids a conversion).
            target_normals: ``(M, 3)`` unit normals (point-to-plane only).
            init: initial source-to-target transform: ``(4, 4)`` host matrix or a Warp mat44d
                array of one element (stays on the device), or ``None`` for the identity.
            n_target: use only the first ``n_target`` target points (default: all).
        """
        d = self.device
        src = as_points(source, d, "source")
        if src.shape[0] != self.n_source:
            raise ValueError(f"source: expected {self.n_source} points, got {src.shape[0]}")
        tgt = as_points(target, d, "target")
        m = tgt.shape[0] if n_target is None else int(n_target)
        if self.method == "point_to_plane" and target_normals is None:
            raise ValueError("target_normals: point_to_plane needs the target's normals")
        if m > self.capacity:
            self._alloc_target(max(m, 2 * self.capacity))
        wp.copy(self.source, src)
        if m:
            wp.copy(self.target, tgt, count=m)
            if target_normals is not None:
                wp.copy(self.target_normals, as_points(target_normals, d, "target_normals"), count=m)
        if init is None:
            self.init.assign(np.eye(4)[None])
        elif isinstance(init, wp.array):
            wp.copy(self.init, init)
        else:
            self.init.assign(np.asarray(init, dtype=np.float64).reshape(1, 4, 4))
        if m == 0:  # nothing to align to: the initial transform, fitness 0
            wp.copy(self.transform, self.init)
            self.result.zero_()
            return
        # the grid is built over the first m points of the fixed buffer, so captured kernels stay valid.
        # Cells of max_distance: the search visits every point within its radius whatever the cell
        # (ties go to the lower index), so the cell only sets the cost; on CPU, on captured pipeline
        # runs, a whole max_distance took 2/3 of the time of half of it (1/4: 5x, more cells to walk)
        self.grid.build(self.target[:m], self.max_distance_m * self.cell_fraction)
        self.fine_grid.build(self.target[:m], self.max_distance_m * self.fine_cell_fraction)
        if self._use_graph:
            if self._graph is None:
                with wp.ScopedCapture(device=d) as capture:
                    self._launch_all()
                self._graph = capture.graph
            wp.capture_launch(self._graph)
        else:
            self._launch_all()

    def fetch(self) -> ICPResult:
        """Copies the last run's result to the host (synchronises)."""
        r = self.result.numpy()
        return ICPResult(transformation=self.transform.numpy()[0].astype(np.float64), fitness=float(r[0]),
                         inlier_rmse=float(r[1]), iterations=int(r[2]), converged=bool(r[3]))


def icp(source, target, *, max_distance_m: float, init=None, method: str = "point_to_point",
        target_normals=None, max_iteration: int = 30, relative_fitness: float = 1e-6,
        relative_rmse: float = 1e-6, viewpoint=None, source_normals=None, device: str = "cpu") -> ICPResult:
    """One ICP run (allocates a solver; use :class:`ICP` in a frame loop).

    Args:
        source: ``(N, 3)`` metres; target: ``(M, 3)`` metres; target_normals: ``(M, 3)``.
        max_distance_m: max correspondence distance, metres.
        init: ``(4, 4)`` initial source-to-target transform, or ``None``.
        viewpoint, source_normals: cull back-facing source points (see :meth:`ICP.set_viewpoint`).

    Returns:
        :class:`ICPResult`, as Open3D's ``registration_icp`` with
        ``ICPConvergenceCriteria(relative_fitness, relative_rmse, max_iteration)``.
    """
    src = as_points(source, device, "source")
    tgt = as_points(target, device, "target")
    solver = ICP(src.shape[0], max_distance_m=max_distance_m, method=method, max_iteration=max_iteration,
                 relative_fitness=relative_fitness, relative_rmse=relative_rmse,
                 target_capacity=max(1, tgt.shape[0]), device=device, use_graph=False)
    if viewpoint is not None:
        solver.set_viewpoint(viewpoint, source_normals)
    solver.run(src, tgt, target_normals=target_normals, init=init)
    return solver.fetch()
