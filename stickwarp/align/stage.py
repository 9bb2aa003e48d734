"""The alignment stage of the frame loop (thesis 4.4.2): global alignment on the first frame and
after a loss of tracking, ICP propagation from the previous frame's pose otherwise."""

from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp

from stickwarp.align._arrays import as_points
from stickwarp.align.config import AlignConfig
from stickwarp.align.global_align import PreparedCloud, global_registration, long_axis_flip, prepare_cloud
from stickwarp.align.icp import ICP

__all__ = ["AlignStage", "AlignResult"]

RING = 8  # frames whose results stay valid while the loop writes them out


@dataclasses.dataclass
class AlignResult:
    """One frame's alignment, on the device (views into the stage's ring buffers).

    Attributes:
        pose: Warp ``mat44d`` array of one element: template frame -> world, metres.
        quality: float64 ``(4,)``: ICP fitness, inlier RMSE (metres), iterations, converged.
        mode: ``"global"`` (FPFH + RANSAC + ICP), ``"track"`` (ICP from the previous pose) or
            ``"failed"`` (fewer than ``config.min_points`` points: the previous pose is kept).
        ransac: host dict of the global step (hypothesis, fitness, valid, n_valid), or ``None``.
    """

    pose: wp.array
    quality: wp.array
    mode: str
    ransac: dict | None = None

    def pose_numpy(self) -> np.ndarray:
        """(4, 4) float64 host copy (synchronises)."""
        return self.pose.numpy()[0].astype(np.float64)


class AlignStage:
    """Rigid alignment of the stick template to each frame's pruned cloud.

    ``__init__`` prepares the template (downsampling, normals, FPFH) and allocates the ICP
    solvers once per shot. A call on frame t:

    * first frame, or tracking lost: global alignment (the cloud's downsampling, normals, FPFH,
      matching, RANSAC: a few host reads), then ICP passes of ``config.icp_refine_schedule_m``;
    * otherwise: ICP of ``source`` (the previous frame's bent template, template frame; default
      the rest template) onto the cloud from the previous pose, passes of ``icp_track_schedule_m``.
      No host synchronisation.

    Loss of tracking is read from the previous frame's ICP fitness at the start of the next call
    (on CUDA from a pinned copy, without blocking: if it has not landed yet, the frame before's):
    below ``config.lost_fitness`` times the fitness right after the last global alignment, the
    frame is re-aligned globally. :meth:`lose` forces it.

    Args:
        template_vertices: ``(V, 3)`` metres, template frame.
        template_normals: ``(V, 3)`` outward unit vertex normals (orient the template's FPFH normals).
        viewpoint: ``(3,)`` world metres the clouds are seen from (the left camera centre).
        config: :class:`AlignConfig`.
        device: Warp device.
    """

    def __init__(self, template_vertices, template_normals, viewpoint, config: AlignConfig = AlignConfig(),
                 device: str = "cpu") -> None:
        self.config = config
        self.device = str(wp.get_device(device))
        self.viewpoint = np.asarray(viewpoint, dtype=np.float64).reshape(3)
        self.template = as_points(template_vertices, self.device, "template_vertices")
        self.template_normals = as_points(template_normals, self.device, "template_normals")
        n = self.template.shape[0]
        self.prepared: PreparedCloud = prepare_cloud(self.template, config, reference_normals=self.template_normals,
                                                     device=self.device)
        kw = dict(method="point_to_point", max_iteration=config.icp_max_iteration,
                  relative_fitness=config.icp_relative_fitness, relative_rmse=config.icp_relative_rmse, device=self.device)
        self.icp: dict[float, ICP] = {d: ICP(n, max_distance_m=d, **kw)
                                      for d in sorted(set(config.icp_refine_schedule_m) | set(config.icp_track_schedule_m))}
        if config.icp_cull_back_faces:
            for solver in self.icp.values():
                solver.set_viewpoint(self.viewpoint, self.template_normals)
        self._flip = long_axis_flip(self.template)  # the global step's turned-over candidate
        self.poses = wp.zeros(RING, dtype=wp.mat44d, device=self.device)
        self.quality = wp.zeros((RING, 4), dtype=wp.float64, device=self.device)
        self.frame = 0
        self._lost = True
        self._reference_fitness: float | None = None
        self._last_slot: int | None = None
        self._global_frame = 0
        self._checked = -1  # last frame whose fitness was checked
        self._prepared_cache: dict[str, tuple] = {}  # name -> (key, inputs, PreparedCloud), see _cached
        self._cuda = wp.get_device(self.device).is_cuda
        if self._cuda:  # fitness read back without blocking: pinned copies and events
            self._fitness_host = wp.zeros(RING, dtype=wp.float64, device="cpu", pinned=True)
            self._events = [wp.Event(self.device) for _ in range(RING)]

    def _cached(self, name: str, inputs: tuple, prepare) -> PreparedCloud:
        """``prepare()``, or its result for the same input tensors (the same objects, not modified
        in place since: torch's version counter) from the last call for ``name``: a lost frame's
        global step runs on the same cloud and recovery template once per candidate and confirming
        seed, and their downsampling, normals and FPFH are the same each time. Non-torch inputs
        are not cached."""
        import torch

        if not all(isinstance(x, torch.Tensor) for x in inputs):
            return prepare()
        key = tuple((id(x), x._version) for x in inputs)
        hit = self._prepared_cache.get(name)
        if hit is not None and hit[0] == key and all(a is b for a, b in zip(hit[1], inputs)):
            return hit[2]
        prepared = prepare()
        self._prepared_cache[name] = (key, inputs, prepared)  # holds the inputs: their ids stay theirs
        return prepared

    def _run_schedule(self, schedule, source: wp.array, cloud: wp.array, init: wp.array) -> ICP:
        solver = None
        for d in schedule:
            solver = self.icp[d]
            solver.run(source, cloud, init=init)
            init = solver.transform
        return solver

    def lose(self) -> None:
        """Force a global alignment on the next call."""
        self._lost = True

    def resume(self, pose: np.ndarray) -> None:
        """Track from ``pose`` (4, 4) template -> world on the next call instead of aligning
        globally: after a few lost frames the stick is usually still near its last measured pose,
        where tracking finds it more reliably than a global step on a cloud that holds the body.
        The fitness reference of the last global alignment is kept (the loss test stays as it was)."""
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise ValueError(f"resume: expected a finite (4, 4) pose, got shape {pose.shape}")
        if self._reference_fitness is None:
            raise ValueError("resume: no global alignment yet (nothing to compare the tracking's fitness with)")
        # a slot of its own (earlier results stay valid), as a call that tracked to ``pose``
        slot = self.frame % RING
        self.poses[slot : slot + 1].assign(pose[None])
        self.quality[slot].zero_()
        self._last_slot = slot
        self._lost = False
        self.frame += 1
        # the loss test looks at the calls after this one only
        self._global_frame = self.frame
        self._checked = self.frame - 1

    @property
    def last_slot(self) -> int | None:
        """The ring slot of the last call (what the next call tracks from), or ``None``."""
        return self._last_slot

    def slot_pose(self, slot: int) -> np.ndarray:
        """(4, 4) float64 host copy of the pose in ring ``slot`` (valid for ``RING - 1`` calls after
        its own; synchronises): with :meth:`resume`, a call tried again from where it started."""
        return self.poses[slot : slot + 1].numpy()[0].astype(np.float64)

    def adopt(self, result: AlignResult) -> AlignResult:
        """Makes ``result``, a global alignment of one of the last ``RING - 1`` calls, the stage's
        last call again, as a call with the same cloud, template and seed would (the next call
        tracks from it; its pose and quality are copied into this call's ring slot): after a loss,
        the pipeline tries several templates and goes on from the best, without aligning it twice.

        Returns:
            :class:`AlignResult` of this call's slot, mode ``"global"``.
        """
        if result.mode != "global":
            raise ValueError(f"adopt: expected a global alignment, got mode {result.mode!r}")
        slot = self.frame % RING
        wp.copy(self.poses, result.pose, dest_offset=slot, count=1)
        wp.copy(self.quality[slot], result.quality)
        if self._cuda:
            wp.copy(self._fitness_host, self.quality[slot], dest_offset=slot, count=1)
            wp.record_event(self._events[slot])
        self._reference_fitness = float(self.quality[slot].numpy()[0])
        self._lost = False
        self._global_frame = self.frame
        self._checked = self.frame
        self._last_slot = slot
        self.frame += 1
        return AlignResult(self.poses[slot : slot + 1], self.quality[slot], "global", result.ransac)

    def _check_tracking(self) -> None:
        """Loss test on the newest finished frame: on CUDA the previous frame's fitness if its
        copy has landed, else the one before (never blocks); on CPU the previous frame's."""
        if self._lost or self._reference_fitness is None:
            return
        for back in (1, 2):
            f = self.frame - back
            if f <= self._checked or f < self._global_frame:
                return
            slot = f % RING
            if self._cuda:
                if not self._events[slot].is_complete:
                    continue
                fitness = float(self._fitness_host.numpy()[slot])
            else:
                fitness = float(self.quality.numpy()[slot, 0])
            self._checked = f
            if fitness < self.config.lost_fitness * self._reference_fitness:
                self._lost = True
            return

    def __call__(self, points, *, source=None, seed: int | None = None, global_source=None,
                 global_normals=None) -> AlignResult:
        """Aligns the template to one frame's pruned cloud.

        Args:
            points: ``(N, 3)`` world metres, the pruned cloud (numpy, torch or Warp vec3).
            source: ``(V, 3)`` template-frame vertices to track with (the previous frame's bent
                template), or ``None`` for the rest template. Ignored by the global step.
            seed: RANSAC seed (default ``config.seed + frame index``).
            global_source, global_normals: ``(V, 3)`` template-frame vertices and their outward
                normals the *global* step aligns instead of the rest template (e.g. the last
                measured frame's bent template, after a loss while the stick is bent); its FPFH is
                computed on this call. ``None``: the rest template (prepared once).

        Returns:
            :class:`AlignResult` (valid for the next ``RING`` frames).
        """
        cfg = self.config
        cloud = as_points(points, self.device, "points")
        slot = self.frame % RING
        self._check_tracking()
        ransac_info = None
        if cloud.shape[0] < cfg.min_points:
            # nothing to align: keep the last pose, report the frame as failed, re-align next time
            if self._last_slot is not None:
                wp.copy(self.poses, self.poses, dest_offset=slot, src_offset=self._last_slot, count=1)
            else:
                self.poses[slot : slot + 1].assign(np.eye(4)[None])
            self.quality[slot].zero_()
            self._lost = True
            self._last_slot = slot
            self.frame += 1
            return AlignResult(self.poses[slot : slot + 1], self.quality[slot], "failed", None)
        if self._lost:
            target = self._cached("target", (points,),
                                  lambda: prepare_cloud(cloud, cfg, viewpoint=self.viewpoint, device=self.device))
            prepared, template = self.prepared, self.template
            if global_source is not None:
                template = as_points(global_source, self.device, "global_source")
                if template.shape[0] != self.template.shape[0]:
                    raise ValueError(f"global_source: expected {self.template.shape[0]} vertices, got {template.shape[0]}")
                prepared = self._cached("source", (global_source, global_normals), lambda: prepare_cloud(
                    template, cfg, device=self.device, reference_normals=as_points(global_normals, self.device, "global_normals")))
            result = global_registration(prepared, target, cfg,
                                         seed=cfg.seed + self.frame if seed is None else seed, device=self.device)
            _, ransac_info = result.fetch()
            last = self._run_schedule(cfg.icp_refine_schedule_m, template, cloud, result.transform)
            mode = "global"
            if cfg.global_flip_check:
                # the pose turned over about the long axis, refined the same way; the better fitness wins
                # (kept in this call's slot: the ICP solvers' buffers take the flipped run)
                wp.copy(self.poses, last.transform, dest_offset=slot, count=1)
                wp.copy(self.quality[slot], last.result)
                first = float(last.result.numpy()[0])
                start = (last.transform.numpy()[0] @ self._flip)[None]
                flipped = self._run_schedule(cfg.icp_refine_schedule_m, template, cloud,
                                             wp.array(start, dtype=wp.mat44d, device=self.device))
                last = flipped if float(flipped.result.numpy()[0]) > first else None  # None: the slot's
        else:
            src = self.template if source is None else as_points(source, self.device, "source")
            prev = self.poses[self._last_slot : self._last_slot + 1]
            last = self._run_schedule(cfg.icp_track_schedule_m, src, cloud, prev)
            mode = "track"
        if last is not None:
            wp.copy(self.poses, last.transform, dest_offset=slot, count=1)
            wp.copy(self.quality[slot], last.result)
        if self._cuda:
            wp.copy(self._fitness_host, self.quality[slot], dest_offset=slot, count=1)
            wp.record_event(self._events[slot])
        if mode == "global":
            self._reference_fitness = float(self.quality.numpy()[slot, 0])
            self._lost = False
            self._global_frame = self.frame
            self._checked = self.frame
        self._last_slot = slot
        self.frame += 1
        return AlignResult(self.poses[slot : slot + 1], self.quality[slot], mode, ransac_info)
