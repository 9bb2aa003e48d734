"""Free-space evidence against a posed surface: the cloud's points the camera saw *through* it.

Every point of a stereo cloud was seen along its camera ray, so nothing opaque lies on that ray in
front of it. A bent, posed template whose surface crosses such a ray in front of the point (by more
than a margin, for the depth noise) claims space the camera saw empty. The surface fit's robust
cost (:func:`stickwarp.bendfit.surface.fit_surface_bend`) counts the points *on* the surface only;
a wrong bend that tilts the shaft onto glove and arm points can score as well as the true one
there, while the floor, the body and the wall seen through it tell the two apart. Measured on
generated three-point wrist and slap shots (seeds 6 and 9; frames where the pipeline's fit was
6-15 deg off): 100-230 points seen through the chosen fit, 15-40 through the true surface, 20-90
through a fit started from the truth, whose robust cost was lower on most of those frames but not
on all.

:class:`SeenThrough` counts them with one ray query per point (``kernels/surface.py``,
``surface_seen_through_kernel``), a ``wp.Mesh`` allocated once and refitted per surface.
"""

from __future__ import annotations

import contextlib
import math

import torch
import warp as wp

__all__ = ["SeenThrough"]


class SeenThrough:
    """Counts, per posed surface, the cloud points seen through it from a viewpoint.

    Args:
        faces: (F, 3) int triangle indices of the template surface.
        n_vertices: V, the surface's vertex count.
        device: torch device of the inputs (the Warp kernels run there).
        slots: the most surfaces one :meth:`count` call compares.

    Example:
        >>> import torch, warp as wp
        >>> wp.config.log_level = wp.LOG_WARNING
        >>> v = torch.tensor([[-1.0, -1.0, 1.0], [1.0, -1.0, 1.0], [0.0, 1.0, 1.0]], dtype=torch.float64)
        >>> f = torch.tensor([[0, 1, 2]])
        >>> st = SeenThrough(f, 3, torch.device("cpu"))
        >>> pts = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 0.5], [5.0, 5.0, 2.0]])
        >>> st.count(pts, [v], torch.zeros(3, dtype=torch.float64), margin_m=0.02).tolist()
        [1]
    """

    def __init__(self, faces: torch.Tensor, n_vertices: int, device: torch.device, *, slots: int = 8) -> None:
        faces = torch.as_tensor(faces)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"SeenThrough: faces must be (F, 3), got {tuple(faces.shape)}")
        self.device = torch.device(device)
        self.n_vertices = int(n_vertices)
        self.slots = int(slots)
        self._faces = faces.to(device=self.device, dtype=torch.int32).reshape(-1).contiguous()
        self._points = torch.zeros((self.n_vertices, 3), dtype=torch.float32, device=self.device)
        self._eye = torch.zeros((1, 3), dtype=torch.float64, device=self.device)
        self._count = torch.zeros(self.slots, dtype=torch.int32, device=self.device)
        self._mesh = None
        self._slide_count: torch.Tensor | None = None  # best_slide's counts, sized on first use
        self._slide_table: tuple[list[float], torch.Tensor] | None = None  # best_slide's slides, on the device

    def _set_surface(self, v: torch.Tensor) -> None:
        """The mesh takes surface ``v`` (V, 3): built on the first call, its hierarchy refitted in
        place after (on the caller's stream)."""
        if v.shape != (self.n_vertices, 3):
            raise ValueError(f"SeenThrough: a surface must be ({self.n_vertices}, 3), got {tuple(v.shape)}")
        self._points.copy_(v)
        if self._mesh is None:
            self._mesh = wp.Mesh(points=wp.from_torch(self._points, dtype=wp.vec3), indices=wp.from_torch(self._faces))
        else:
            self._mesh.refit()

    def near(self, points: torch.Tensor, surfaces: list[torch.Tensor], viewpoint: torch.Tensor) -> torch.Tensor:
        """The points whose camera ray may cross one of ``surfaces``: a cull before :meth:`count`
        (a frame's cloud holds ~100k points, the stick covers a few thousand of their rays).

        Directions from ``viewpoint`` are binned on a plane across the mean view direction, in cells
        of 1.5 times the longest surface edge over the nearest vertex's distance; a point is kept
        where its cell or a neighbour holds a vertex. Every point of a triangle lies within its
        longest edge of a vertex, so no ray that meets a surface is culled: :meth:`count` gives the
        same numbers on the kept points as on all.

        Args:
            points: (N, 3) world metres. surfaces: posed (V, 3) surfaces. viewpoint: (3,) metres.

        Returns:
            (M, 3) the kept points (a copy), float32.
        """
        p = points.to(device=self.device, dtype=torch.float32)
        if not surfaces or p.shape[0] == 0:
            return p[:0].clone()
        o = viewpoint.to(device=self.device, dtype=torch.float32).reshape(3)
        v = torch.cat([x.to(device=self.device, dtype=torch.float32) for x in surfaces]) - o
        f = self._faces.reshape(-1, 3).long()
        s0 = surfaces[0].to(device=self.device, dtype=torch.float32)
        edge = (s0[f] - s0[f.roll(1, dims=1)]).norm(dim=-1).max()
        dist = v.norm(dim=1)
        ez = v.mean(0)
        ez = ez / ez.norm()
        helper = torch.tensor([1.0, 0.0, 0.0], device=self.device) if abs(float(ez[0])) < 0.9 else \
            torch.tensor([0.0, 1.0, 0.0], device=self.device)
        ex = torch.linalg.cross(ez, helper)
        ex = ex / ex.norm()
        ey = torch.linalg.cross(ez, ex)
        cell = 1.5 * edge / dist.min().clamp_min(1e-6)

        def cells(d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            z = d @ ez
            zc = z.clamp_min(1e-6)
            limit = 1 << 30  # rays nearly across the view: out of every grid
            iu = torch.floor(((d @ ex) / zc / cell).clamp(-limit, limit)).long()
            iv = torch.floor(((d @ ey) / zc / cell).clamp(-limit, limit)).long()
            return iu, iv, z > 1e-6

        iu, iv, front = cells(v)
        iu, iv = iu[front], iv[front]
        if iu.numel() == 0:
            return p[:0].clone()
        # an occupancy grid over the surfaces' cells, one cell of margin (the neighbours) around
        u0, v0 = iu.min() - 1, iv.min() - 1
        if int(iu.max() - u0) * int(iv.max() - v0) > 1 << 24:  # surfaces across most of the view: no cull
            return p.contiguous().clone()
        grid = torch.zeros((int(iu.max() - u0) + 2, int(iv.max() - v0) + 2), dtype=torch.bool, device=self.device)
        for du in (0, 1, 2):
            for dv in (0, 1, 2):
                grid[iu - u0 - 1 + du, iv - v0 - 1 + dv] = True
        pu, pv, pfront = cells(p - o)
        pu, pv = pu - u0, pv - v0
        inside = pfront & (pu >= 0) & (pu < grid.shape[0]) & (pv >= 0) & (pv < grid.shape[1])
        keep = torch.zeros_like(inside)
        keep[inside] = grid[pu[inside], pv[inside]]
        return p[keep].contiguous()

    def count_cloud(self, points: torch.Tensor, surfaces: list[torch.Tensor], viewpoint: torch.Tensor, *,
                    margin_m: float = 0.02) -> torch.Tensor:
        """:meth:`count` of a whole cloud: culled by :meth:`near` first on the CPU (~10 ms less per
        frame's cloud and surface there), not on CUDA, where the ray queries of ~100k points cost less
        than the cull's host reads. Same arguments and result as :meth:`count`."""
        if self.device.type != "cuda":
            points = self.near(points, surfaces, viewpoint)
        return self.count(points, surfaces, viewpoint, margin_m=margin_m)

    def count(self, points: torch.Tensor, surfaces: list[torch.Tensor], viewpoint: torch.Tensor, *,
              margin_m: float = 0.02) -> torch.Tensor:
        """Points seen through each surface.

        Args:
            points: (N, 3) the frame's whole cloud (not only the stick's points: the free space
                behind the stick is the evidence), world metres.
            surfaces: up to ``slots`` posed surfaces, each (V, 3) world metres.
            viewpoint: (3,) the camera centre the cloud's rays start from, metres.
            margin_m: how far in front of a point the surface must cross its ray, metres (above
                the cloud's depth noise).

        Returns:
            (len(surfaces),) int32 counts, on the device (no host synchronisation).
        """
        from stickwarp.bendfit.surface import _warp_target
        from stickwarp.kernels import surface as KS

        if len(surfaces) > self.slots:
            raise ValueError(f"SeenThrough.count: at most {self.slots} surfaces, got {len(surfaces)}")
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"SeenThrough.count: points must be (N, 3), got {tuple(points.shape)}")
        wdev, stream = _warp_target(self.device)
        p = points.to(device=self.device, dtype=torch.float32).contiguous()
        self._eye[0].copy_(viewpoint.reshape(3))
        self._count.zero_()
        for k, v in enumerate(surfaces):
            if v.shape != (self.n_vertices, 3):
                raise ValueError(f"SeenThrough.count: surface {k} must be ({self.n_vertices}, 3), got {tuple(v.shape)}")
        # on CUDA the hierarchy's build and refits on torch's stream, after its copies
        with wp.ScopedStream(stream, sync_enter=False) if stream is not None else contextlib.nullcontext():
            for k, v in enumerate(surfaces):
                self._set_surface(v)
                if p.shape[0]:
                    wp.launch(KS.surface_seen_through_kernel, dim=p.shape[0], device=wdev, stream=stream,
                              inputs=[self._mesh.id, wp.from_torch(self._eye, dtype=wp.vec3d),
                                      wp.from_torch(p, dtype=wp.vec3), float(margin_m), k],
                              outputs=[wp.from_torch(self._count)])
        return self._count[: len(surfaces)].clone()

    def best_slide(self, points: torch.Tensor, surface: torch.Tensor, axis: torch.Tensor, viewpoint: torch.Tensor, *,
                   reach_m: float, step_m: float, margin_m: float = 0.02, min_drop: int = 10
                   ) -> tuple[float, torch.Tensor, torch.Tensor]:
        """The move of ``surface`` along ``axis`` that the fewest points are seen through.

        Slides of ``step_m`` up to ``reach_m`` each way are tried, nearest first; the first of
        equal counts wins (the smallest slide), and only where it is at least ``min_drop`` points
        fewer than unmoved.

        Args:
            points: (N, 3) the frame's whole cloud, world metres. surface: (V, 3) posed surface.
            axis: (3,) unit direction to slide along. viewpoint: (3,) camera centre, metres.
            reach_m, step_m: the slides tried, metres. margin_m: as :meth:`count`.
            min_drop: the fewest points fewer a slide must be seen through to be taken.

        Returns:
            ``(slide_m, slides (S,), counts (S,))``: the slide (0.0 where none is taken), then every
            slide tried and its count (one host read).

        Example:
            A bar seen against a wall behind it, the bar's surface moved 3 cm along its length:

            >>> import numpy as np, open3d as o3d, torch
            >>> box = o3d.geometry.TriangleMesh.create_box(0.03, 0.03, 0.5)
            >>> v = torch.as_tensor(np.asarray(box.vertices) - [0.015, 0.015, 0.25])
            >>> st = SeenThrough(torch.as_tensor(np.asarray(box.triangles)), 8, torch.device("cpu"), slots=16)
            >>> y, z = np.meshgrid(np.linspace(-0.3, 0.3, 121), np.linspace(-0.6, 0.6, 241))
            >>> wall = np.c_[np.full(y.size, 0.5), y.ravel(), z.ravel()]
            >>> wall = wall[(np.abs(wall[:, 1]) > 0.018) | (np.abs(wall[:, 2]) > 0.292)]  # the bar's shadow
            >>> eye = torch.tensor([-3.0, 0.0, 0.0], dtype=torch.float64)
            >>> axis = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
            >>> moved = v + 0.03 * axis
            >>> slide, _, _ = st.best_slide(torch.as_tensor(wall), moved, axis, eye, reach_m=0.06, step_m=0.01)
            >>> round(slide, 3)
            -0.03
        """
        from stickwarp.bendfit.surface import _warp_target
        from stickwarp.kernels import surface as KS

        n = int(math.floor(float(reach_m) / float(step_m) + 1e-9))
        slides = [0.0] + [sign * k * float(step_m) for k in range(1, n + 1) for sign in (-1.0, 1.0)]
        axis = axis.to(device=self.device, dtype=torch.float64).reshape(3)
        if self._slide_table is None or self._slide_table[0] != slides:  # once per shot: no copy a frame
            self._slide_table = (slides, torch.tensor(slides, dtype=torch.float64, device=self.device))
        offsets = self._slide_table[1][:, None] * axis
        if self.device.type == "cuda":  # see count_cloud
            cloud = points.to(device=self.device, dtype=torch.float32).contiguous()
        else:
            cloud = self.near(points, [surface + o for o in offsets], viewpoint)
        if self._slide_count is None or self._slide_count.shape[0] != len(slides):  # once per shot
            self._slide_count = torch.zeros(len(slides), dtype=torch.int32, device=self.device)
        counts = self._slide_count
        counts.zero_()
        wdev, stream = _warp_target(self.device)
        self._eye[0].copy_(viewpoint.reshape(3))
        # one mesh of the unmoved surface, every slide in one launch
        with wp.ScopedStream(stream, sync_enter=False) if stream is not None else contextlib.nullcontext():
            self._set_surface(surface)
            if cloud.shape[0]:
                wp.launch(KS.surface_seen_through_slides_kernel, dim=(len(slides), cloud.shape[0]), device=wdev,
                          stream=stream, inputs=[self._mesh.id, wp.from_torch(self._eye, dtype=wp.vec3d),
                                                 wp.from_torch(cloud, dtype=wp.vec3),
                                                 wp.from_torch(offsets.contiguous(), dtype=wp.vec3d), float(margin_m)],
                          outputs=[wp.from_torch(counts)])
        host = counts.tolist()  # one host read
        k = min(range(len(host)), key=host.__getitem__)  # the first of equal counts: the smallest slide
        taken = k != 0 and host[0] - host[k] >= int(min_drop)
        counts = counts.clone()
        return (slides[k] if taken else 0.0), torch.tensor(slides, dtype=surface.dtype), counts

