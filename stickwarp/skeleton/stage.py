"""The skeleton stage of the frame loop: proximity pruning, L1-medial skeleton, shaft polyline.

:class:`SkeletonStage` allocates everything in ``__init__`` (once per shot) and launches a fixed
sequence of Warp kernels per frame, with no device-to-host copy: the quality figures are device
tensors, read when the frame's results are written.

Frame fields (duck-typed; names settable in ``__init__``):

- reads ``frame.cloud`` (N, 3) float32 tensor (the motion-pruned cloud, world metres) and
  ``frame.aligned_vertices`` (V, 3) float32 tensor: the template's surface vertices, aligned to this
  frame (first frame: the global alignment; later: the previous frame's *bent* template, ICP-aligned
  to this cloud, thesis 4.4.1 adaptive variant);
- writes ``frame.pruned`` (:class:`PrunedCloud`), ``frame.skeleton`` (:class:`Skeleton`) and
  ``frame.quality[...]`` (0-d device tensors, :data:`QUALITY_KEYS`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
import warp as wp
from stickwarp.device import cuda_graphs_allowed, torch_waits_for_warp, warp_waits_for_torch

from stickwarp.kernels import skeleton as K
from stickwarp.skeleton.config import SkeletonConfig
from stickwarp.skeleton.l1medial import L1MedialSolver
from stickwarp.skeleton.prune import ProximityPruner, anchor_weights

__all__ = ["SkeletonStage", "PrunedCloud", "Skeleton", "QUALITY_KEYS"]

#: quality figures the stage writes into ``frame.quality`` (0-d device tensors): points kept by
#: proximity pruning; of them, the skeleton's input (re-centred, through the gate); samples used;
#: samples that became branch points; fixed-point iterations over all stages; h0 (m); the
#: skeleton residual (m): RMS distance of the shaft polyline's samples to their bin's mean, across
#: the chord; the mean sample move of the last iteration (m).
QUALITY_KEYS = ("points_kept", "skeleton_input_points", "skeleton_samples", "skeleton_branch", "skeleton_iterations", "skeleton_h0_m",
                "skeleton_residual_m", "skeleton_mean_move_m")


@dataclasses.dataclass
class PrunedCloud:
    """Views of the stage's buffers (valid until its next call).

    Attributes:
        keep: (N,) int32 (bool in ``frame.pruned``), points kept by proximity pruning (the stage's
            own views are padded to its capacity: the first N rows are the frame's).
        recentred: (N, 3) the points moved onto the shaft's axis plane (what the skeleton used).
        count: 0-d int32 tensor, kept points.
    """

    keep: torch.Tensor
    recentred: torch.Tensor
    count: torch.Tensor


@dataclasses.dataclass
class Skeleton:
    """The L1-medial skeleton and the ordered shaft polyline (views of the stage's buffers).

    Attributes:
        samples: (I, 3) contracted samples, metres; ``active`` (I,) bool; ``branch`` (I,) bool.
        bin_sum, bin_u, bin_count: warp arrays of the polyline bins (sums of positions and chord
            parameters, sample counts; B bins along the butt -> heel chord, the blade left out) -
            the curve stage's input.
        anchors: (2,) warp vec3 array, the aligned template's butt and heel; ``butt``, ``heel``
            their (3,) torch views.
    """

    samples: torch.Tensor
    active: torch.Tensor
    branch: torch.Tensor
    bin_sum: wp.array
    bin_u: wp.array
    bin_count: wp.array
    anchors: wp.array
    butt: torch.Tensor
    heel: torch.Tensor


class SkeletonStage:
    """Proximity pruning + L1-medial skeleton + shaft polyline, one frame per call.

    Args:
        template: the stick template (``surface_vertices`` (V, 3), ``surface_faces`` (F, 3),
            ``butt`` (3,), ``heel`` (3,), template frame), e.g. ``stickwarp.template.make_stick()``.
        config: :class:`SkeletonConfig`.
        device: ``"cpu"`` or ``"cuda:N"``.
        capacity: most cloud points per frame (clouds beyond it raise).
        view_origin: (3,) world centre of the camera the cloud was reconstructed from (the left
            camera), or ``None``; see :meth:`ProximityPruner.set_view_origin`.
        cloud_field, vertices_field: the frame attributes read.
    """

    def __init__(self, template: Any, config: SkeletonConfig | None = None, device: str = "cpu", *,
                 capacity: int = 100_000, view_origin: np.ndarray | None = None, use_graph: bool = True,
                 cloud_field: str = "cloud", vertices_field: str = "aligned_vertices") -> None:
        self.config = cfg = config or SkeletonConfig()
        self.device = device
        self.capacity = int(capacity)
        # the registration caps rebuild a hash grid between the kernels, which a graph does not replay
        self.use_graph = (bool(use_graph) and wp.get_device(device).is_cuda and cuda_graphs_allowed()
                          and not cfg.prune.register_caps_m)
        self._graph = None
        self.points_buf = wp.zeros(self.capacity, dtype=wp.vec3, device=device)
        self.vertices_buf = wp.zeros(len(template.surface_vertices), dtype=wp.vec3, device=device)
        self._points_t = wp.to_torch(self.points_buf)
        self._vertices_t = wp.to_torch(self.vertices_buf)
        self.cloud_field, self.vertices_field = cloud_field, vertices_field
        rest = np.asarray(template.surface_vertices, np.float64)
        faces = np.asarray(template.surface_faces, np.int32)
        butt = np.asarray(template.butt, np.float64)
        heel = np.asarray(template.heel, np.float64)
        self.n_vertices = len(rest)
        self._rest, self._faces, self._heel = rest, faces, heel
        self.pruner = ProximityPruner(rest, faces, heel, capacity=self.capacity, config=cfg.prune, device=device)
        self.pruner.set_view_origin(view_origin)
        self.solver = L1MedialSolver(self.capacity, cfg.l1, device)
        ib, wb = anchor_weights(rest, butt)
        ih, wh = anchor_weights(rest, heel)
        self.anchor_index = wp.array(np.stack([ib, ih]), dtype=wp.int32, device=device)
        self.anchor_weight = wp.array(np.stack([wb, wh]), dtype=float, device=device)
        self.anchors = wp.zeros(2, dtype=wp.vec3, device=device)
        self.axis = wp.zeros(1, dtype=wp.vec3, device=device)
        nb = cfg.polyline.n_bins
        self.bin_sum = wp.zeros(nb, dtype=wp.vec3, device=device)
        self.bin_u = wp.zeros(nb, dtype=float, device=device)
        self.bin_count = wp.zeros(nb, dtype=wp.int32, device=device)
        self.sample_bin = wp.zeros(cfg.l1.n_samples, dtype=wp.int32, device=device)
        self.sample_u = wp.zeros(cfg.l1.n_samples, dtype=float, device=device)
        self.bin_spread = wp.zeros(nb, dtype=wp.vec2, device=device)
        # CUDA: a block of 64 threads sums a bin (tile sums); CPU: one thread a bin, in sample order
        self.bin_lanes = 1 if wp.get_device(device).is_cpu else 64
        self.spread = wp.zeros(3, dtype=float, device=device)
        self._make_views()

    def _make_views(self) -> None:
        """Torch views of the buffers, made once (again after a reallocation)."""
        si, sf = wp.to_torch(self.solver.state_i), wp.to_torch(self.solver.state_f)
        spread = wp.to_torch(self.spread)
        self.pruned = PrunedCloud(keep=wp.to_torch(self.pruner.keep), recentred=wp.to_torch(self.pruner.recentred),
                                  count=wp.to_torch(self.pruner.counters)[0])
        anchors_t = wp.to_torch(self.anchors)
        self.skeleton = Skeleton(
            samples=wp.to_torch(self.solver.x), active=wp.to_torch(self.solver.active), branch=wp.to_torch(self.solver.branch),
            bin_sum=self.bin_sum, bin_u=self.bin_u, bin_count=self.bin_count, anchors=self.anchors,
            butt=anchors_t[0], heel=anchors_t[1],
        )
        self._quality_views = {
            "points_kept": self.pruned.count,
            "skeleton_input_points": wp.to_torch(self.pruner.counters)[1],
            "skeleton_samples": si[K.SI_NSAMPLES],
            "skeleton_branch": si[K.SI_NBRANCH],
            "skeleton_iterations": si[K.SI_TOTAL_ITER],
            "skeleton_h0_m": sf[K.SF_H0],
            "skeleton_residual_m": spread[2],
            "skeleton_mean_move_m": sf[K.SF_MEAN_MOVE],
        }

    def quality(self) -> dict[str, torch.Tensor]:
        """This frame's quality figures as 0-d device tensors (:data:`QUALITY_KEYS`; no sync)."""
        return dict(self._quality_views)

    def run(self, cloud: torch.Tensor | np.ndarray, aligned_vertices: torch.Tensor | np.ndarray) -> Skeleton:
        """Prunes ``cloud`` (N, 3) against ``aligned_vertices`` (V, 3) and skeletonises it (device work only).

        The inputs are copied into this stage's fixed-size buffers (the cloud padded to
        ``capacity``), so the same work runs every frame; on CUDA it is captured once in a graph
        (with the L1 stages' on-device loops as conditional nodes) and replayed.

        Returns:
            :attr:`skeleton` (views of this stage's buffers).
        """
        c = _as_tensor(cloud, self.device, "cloud")
        v = _as_tensor(aligned_vertices, self.device, "aligned_vertices")
        n = c.shape[0]
        if v.shape[0] != self.n_vertices:
            raise ValueError(f"aligned_vertices: expected ({self.n_vertices}, 3) template vertices, got {tuple(v.shape)}")
        if n > self.capacity:
            self._grow(n)
        self._points_t[:n].copy_(c)
        self._vertices_t.copy_(v)
        # the copies are torch's; a graph replay is issued at once and must not overtake them
        warp_waits_for_torch(self.device)
        self.pruner.set_count(n)
        if not self.use_graph:
            self._launch()
        else:
            self.pruner.build_grid(self.vertices_buf)  # outside the graph, which would not rebuild it
            if self._graph is None:
                self._launch(build_grid=False)  # loads the modules; the capture must not compile
                try:
                    with wp.ScopedCapture(device=self.device) as capture:
                        self._launch(build_grid=False)
                    self._graph = capture.graph
                except Exception as exc:  # noqa: BLE001 - e.g. a driver without conditional graph nodes
                    import warnings

                    warnings.warn(f"SkeletonStage: CUDA graph capture failed ({exc}); launching kernels directly",
                                  stacklevel=2)
                    self.use_graph = False
            else:
                wp.capture_launch(self._graph)
        torch_waits_for_warp(self.device)  # the views are read by torch next
        return self.skeleton

    def _grow(self, n: int) -> None:
        """A cloud beyond the capacity: reallocate (and recapture) once, with some headroom."""
        import warnings

        warnings.warn(f"SkeletonStage: cloud of {n} points exceeds the capacity {self.capacity}; reallocating", stacklevel=3)
        self.capacity = int(n * 1.25)
        self.points_buf = wp.zeros(self.capacity, dtype=wp.vec3, device=self.device)
        self._points_t = wp.to_torch(self.points_buf)
        old = self.pruner
        self.pruner = ProximityPruner(self._rest, self._faces, self._heel, capacity=self.capacity, config=self.config.prune,
                                      device=self.device)
        wp.copy(self.pruner.view, old.view)
        self.solver = L1MedialSolver(self.capacity, self.config.l1, self.device)
        self._graph = None
        self._make_views()

    def _launch(self, *, build_grid: bool = True) -> None:
        cfg, d = self.config, self.device
        vertices = self.vertices_buf
        wp.launch(K.anchor_points, dim=2, inputs=[vertices, self.anchor_index, self.anchor_weight], outputs=[self.anchors, self.axis], device=d)
        self.pruner.launch(self.points_buf, vertices, build_grid=build_grid)
        self.solver(self.pruner.recentred, self.pruner.skeleton_input, self.axis)
        pl = cfg.polyline
        wp.launch(
            K.polyline_bins, dim=cfg.l1.n_samples,
            inputs=[self.solver.x, self.solver.active, self.solver.branch, self.anchors, int(pl.branch_only),
                    pl.heel_margin_m, pl.max_lateral_m, pl.n_bins],
            outputs=[self.sample_bin, self.sample_u], device=d,
        )
        lanes = self.bin_lanes
        wp.launch(K.polyline_bin_sums, dim=pl.n_bins * lanes, block_dim=lanes if lanes > 1 else None,
                  inputs=[self.solver.x, self.sample_bin, self.sample_u, self.anchors, lanes],
                  outputs=[self.bin_sum, self.bin_u, self.bin_count, self.bin_spread], device=d)
        wp.launch(K.polyline_residual, dim=1, inputs=[self.bin_spread], outputs=[self.spread], device=d)

    def __call__(self, frame: Any) -> Any:
        """Fills ``frame.pruned``, ``frame.skeleton`` and ``frame.quality`` from ``frame.cloud`` and
        ``frame.aligned_vertices`` (attribute names as configured); returns the frame."""
        if getattr(frame, "status", None) not in (None, "ok"):
            return frame  # an earlier stage failed: pass through
        cloud = getattr(frame, self.cloud_field)
        self.run(cloud, getattr(frame, self.vertices_field))
        n = cloud.shape[0]
        frame.pruned = PrunedCloud(keep=self.pruned.keep[:n].bool(), recentred=self.pruned.recentred[:n], count=self.pruned.count)
        frame.skeleton = self.skeleton
        quality = getattr(frame, "quality", None)
        if quality is None:
            quality = {}
            frame.quality = quality
        quality.update(self.quality())
        return frame


def _as_tensor(x: torch.Tensor | np.ndarray, device: str, name: str) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    if t.ndim != 2 or t.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array, got shape {tuple(t.shape)}")
    dev = torch.device(device)
    if t.dtype == torch.float32 and t.device.type == dev.type and (dev.index is None or t.device.index == dev.index):
        return t  # as it is: a no-op cast is still a dispatch (12 a frame)
    return t.to(device=dev, dtype=torch.float32)
