"""Secondary pruning based on proximity to the aligned template (thesis 4.4.1, adaptive variant).

A point of the (motion-pruned) cloud is kept when a vertex of the aligned template lies within
``radius_m`` of it (thesis: "for each point vertex in the template we find all the points in the
pruned point cloud which lie within a certain radius"; the same set, queried from the cloud's side
with a ``wp.HashGrid`` over the template's vertices). The *adaptive* part is the caller's: from the
second frame on, the template passed in is the previous frame's bent template, ICP-aligned to this
frame's cloud (thesis Figure 4.15: the unbent template loses the points of the bend).

The same pass re-centres the kept points for the skeleton: a point whose nearest template vertex
is a shaft vertex within ``recentre_radius_m`` is moved along that vertex's inward normal by the
vertex's distance from the shaft axis (its section's support distance, from the rest template).
A point on the visible face of the shaft lands on the axis plane parallel to that face, so the
L1-medians of the moved points lie on the axis instead of ~half a shaft depth toward the camera.
Only camera-facing vertices are used when the camera centre is known (``set_view_origin``).
Kept points that no vertex re-centres (gloves, arms, strays further than ``recentre_radius_m``
from the surface) are left out of the skeleton's input (``PruneConfig.gate``), and stay in the
pruned cloud. ``PruneConfig.recentre_mode = "section"`` and ``register_caps_m`` are variants that
depend less on the template's position (see :class:`stickwarp.skeleton.PruneConfig`).

The re-centring and the gate need the aligned template within a few millimetres of the stick;
with centimetres of alignment error the skeleton follows whatever lies near the template.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from stickwarp.kernels import skeleton as K
from stickwarp.skeleton.config import PruneConfig

__all__ = ["ProximityPruner", "proximity_prune", "template_support", "anchor_weights"]


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    n = np.zeros_like(vertices)
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    for c in range(3):
        np.add.at(n, faces[:, c], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def template_support(
    vertices: np.ndarray, faces: np.ndarray, heel: np.ndarray, *, heel_margin_m: float
) -> np.ndarray:
    """Per rest-template vertex, the distance of its tangent plane from the shaft axis, metres.

    Args:
        vertices: (V, 3) template-frame surface vertices (shaft along +z from the butt at the origin).
        faces: (F, 3) triangles.
        heel: (3,) the heel, template frame.
        heel_margin_m: vertices within this of the heel along z, past it, or outside the shaft's
            section (the blade) get 0 (no move).

    Returns:
        (V,) float32, ``n . (x, y, 0)`` with ``n`` the unit area-weighted vertex normal (its sign
        follows the faces' winding, as the per-frame normals do, so the move ``-support n`` does not
        depend on it).
    """
    v = np.asarray(vertices, np.float64)
    n = _vertex_normals(v, np.asarray(faces, np.int64))
    z_heel = float(heel[2])
    mid = (v[:, 2] > 0.2 * z_heel) & (v[:, 2] < 0.7 * z_heel)
    half_x = np.abs(v[mid, 0]).max() + 1e-3 if mid.any() else np.inf
    half_y = np.abs(v[mid, 1]).max() + 1e-3 if mid.any() else np.inf
    shaft = (v[:, 2] <= z_heel - heel_margin_m) & (np.abs(v[:, 0]) <= half_x) & (np.abs(v[:, 1]) <= half_y)
    support = np.einsum("ij,ij->i", n[:, :2], v[:, :2])
    return np.where(shaft, support, 0.0).astype(np.float32)


def shaft_rings(vertices: np.ndarray, heel: np.ndarray, *, heel_margin_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The template's shaft sections: vertices of equal z (a structured sweep) up to the heel margin.

    Returns:
        ring_of (V,) int32 (-1 off the shaft), ring_start (R + 1,) int32, ring_vertices (M,) int32 (CSR).
    """
    v = np.asarray(vertices, np.float64)
    z_heel = float(heel[2])
    mid = (v[:, 2] > 0.2 * z_heel) & (v[:, 2] < 0.7 * z_heel)
    half_x = np.abs(v[mid, 0]).max() + 1e-3 if mid.any() else np.inf
    half_y = np.abs(v[mid, 1]).max() + 1e-3 if mid.any() else np.inf
    shaft = (v[:, 2] <= z_heel - heel_margin_m) & (np.abs(v[:, 0]) <= half_x) & (np.abs(v[:, 1]) <= half_y)
    z = np.round(v[:, 2], 5)
    keys, inverse, counts = np.unique(np.where(shaft, z, np.inf), return_inverse=True, return_counts=True)
    ring_of = np.full(len(v), -1, np.int64)
    good = np.isfinite(keys) & (counts >= 6)
    new_id = np.cumsum(good) - 1
    ok = shaft & good[inverse]
    ring_of[ok] = new_id[inverse[ok]]
    order = np.argsort(ring_of[ok], kind="stable")
    ring_vertices = np.flatnonzero(ok)[order]
    n_rings = int(good.sum())
    ring_start = np.zeros(n_rings + 1, np.int64)
    np.add.at(ring_start, ring_of[ok] + 1, 1)
    return ring_of.astype(np.int32), np.cumsum(ring_start).astype(np.int32), ring_vertices.astype(np.int32)


def anchor_weights(vertices: np.ndarray, point: np.ndarray, k: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A fixed affine combination of ``k`` template vertices that reproduces ``point``.

    Rigid motions keep affine combinations, so ``sum_k w_k V_world[idx_k]`` follows the point on the
    aligned (and, nearly, on the bent) template.

    Returns:
        (idx (k,) int32, w (k,) float32): the nearest vertices and the minimum-norm weights with
        ``sum w = 1`` and ``sum w v = point``.
    """
    v = np.asarray(vertices, np.float64)
    p = np.asarray(point, np.float64)
    idx = np.argsort(np.linalg.norm(v - p, axis=1))[:k]
    a = np.vstack([v[idx].T, np.ones(len(idx))])  # (4, k)
    b = np.append(p, 1.0)
    w = np.linalg.lstsq(a, b, rcond=None)[0]
    return idx.astype(np.int32), w.astype(np.float32)


class ProximityPruner:
    """Proximity pruning of one frame's cloud against the aligned template (allocates once).

    Args:
        surface_vertices: (V, 3) rest-template surface vertices (template frame).
        surface_faces: (F, 3) triangles.
        heel: (3,) heel in the template frame.
        capacity: most cloud points per frame.
        config: radius and re-centring.
        device: ``"cpu"`` or ``"cuda:N"``.

    After ``pruner(points, vertices)``: ``keep`` (N,) int32 mask, ``recentred`` (N,) vec3 (the
    kept points moved onto the axis, others unchanged), ``skeleton_input`` (N,) int32 (the points
    the skeleton uses, see ``PruneConfig.gate``), ``counters`` [kept, skeleton input] (device).
    """

    def __init__(
        self,
        surface_vertices: np.ndarray,
        surface_faces: np.ndarray,
        heel: np.ndarray,
        *,
        capacity: int,
        config: PruneConfig | None = None,
        device: str = "cpu",
    ) -> None:
        self.config = config or PruneConfig()
        self.device = device
        v = np.asarray(surface_vertices, np.float32)
        f = np.asarray(surface_faces, np.int32)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"template: expected (V, 3) vertices and (F, 3) faces, got {v.shape} and {f.shape}")
        self.n_vertices = len(v)
        self.capacity = int(capacity)
        support = template_support(v, f, np.asarray(heel), heel_margin_m=self.config.recentre_heel_margin_m)
        if not self.config.recentre:
            support[:] = 0.0
        z_heel = float(np.asarray(heel)[2])
        n_st = int(self.config.register_stations)
        station_all = np.clip((v[:, 2] / max(z_heel, 1e-6) * n_st).astype(np.int64), 0, n_st - 1).astype(np.int32)
        self.station_all = wp.array(station_all, dtype=wp.int32, device=device)
        self.station = wp.array(np.where(support != 0.0, station_all, -1).astype(np.int32), dtype=wp.int32, device=device)
        self.st_a = wp.zeros(n_st, dtype=wp.mat33, device=device)
        self.st_g = wp.zeros(n_st, dtype=wp.vec3, device=device)
        self.st_t = wp.zeros(n_st, dtype=wp.vec3, device=device)
        self.registered = wp.zeros(len(v), dtype=wp.vec3, device=device)
        self.grid_registered = wp.HashGrid(128, 128, 128, device=device)
        ring_of, ring_start, ring_vertices = shaft_rings(v, np.asarray(heel), heel_margin_m=self.config.recentre_heel_margin_m)
        self.ring_of = wp.array(ring_of, dtype=wp.int32, device=device)
        self.ring_start = wp.array(ring_start, dtype=wp.int32, device=device)
        self.ring_vertices = wp.array(ring_vertices, dtype=wp.int32, device=device)
        self.section_offset = wp.zeros(max(len(ring_start) - 1, 1), dtype=wp.vec3, device=device)
        self.faces = wp.array(f, dtype=wp.int32, device=device)
        # each vertex's faces in increasing order (the normals' gather: a fixed summation order)
        corner = f.reshape(-1).astype(np.int64)
        order = np.argsort(corner, kind="stable")  # stable: a vertex's faces stay in face order
        self.vertex_faces = wp.array((order // 3).astype(np.int32), dtype=wp.int32, device=device)
        start = np.zeros(len(v) + 1, np.int64)
        np.cumsum(np.bincount(corner, minlength=len(v)), out=start[1:])
        self.vertex_face_start = wp.array(start.astype(np.int32), dtype=wp.int32, device=device)
        self.support = wp.array(support, dtype=float, device=device)
        self.normals = wp.zeros(len(v), dtype=wp.vec3, device=device)
        self.shift = wp.zeros(len(v), dtype=wp.vec3, device=device)
        self.grid = wp.HashGrid(128, 128, 128, device=device)
        self.keep = wp.zeros(self.capacity, dtype=wp.int32, device=device)
        self.skeleton_input = wp.zeros(self.capacity, dtype=wp.int32, device=device)
        self.recentred = wp.zeros(self.capacity, dtype=wp.vec3, device=device)
        self.counters = wp.zeros(2, dtype=wp.int32, device=device)
        self.n_points = wp.zeros(1, dtype=wp.int32, device=device)
        # sign that makes the faces' normals point outward (closed surface: sum n.(v - c) > 0)
        rest_n = _vertex_normals(v.astype(np.float64), f.astype(np.int64))
        outward = np.einsum("ij,ij->", rest_n, v - v.mean(axis=0))
        self.normal_sign = 1.0 if outward >= 0 else -1.0
        self.view = wp.zeros(1, dtype=wp.vec4, device=device)

    def set_view_origin(self, origin: np.ndarray | None) -> None:
        """The camera centre (3,) world metres whose cloud this is (the left camera of the stereo
        reconstruction), or ``None``. With it, a point is re-centred from the nearest template vertex
        that faces the camera: a point that depth noise has pushed past the shaft's mid-plane is not
        moved along the back face's normal (toward the camera). Set once per shot."""
        if origin is None:
            self.view.zero_()
        else:
            o = np.asarray(origin, np.float32).reshape(3)
            self.view.assign(np.array([[o[0], o[1], o[2], self.normal_sign]], np.float32))

    def __call__(self, points: wp.array, vertices: wp.array, n_points: int | None = None) -> None:
        """Prunes ``points`` (N <= capacity, vec3) against the aligned ``vertices`` (V, vec3, world).

        ``n_points``: the valid prefix of ``points`` (a padded buffer); default all N. ``None`` with
        :meth:`launch` alone keeps the count last set with :meth:`set_count` (for CUDA graphs).
        """
        self.set_count(points.shape[0] if n_points is None else int(n_points))
        self.launch(points, vertices)

    def set_count(self, n_points: int) -> None:
        """Number of valid points at the start of the next :meth:`launch`'s buffer (a device write)."""
        self.n_points.fill_(int(n_points))

    def build_grid(self, vertices: wp.array) -> None:
        """The hash grid over the template's vertices, outside a graph capture: a ``HashGrid.build``
        captured in a CUDA graph was not rebuilt on replay (H100, Warp 1.20.1: every replay
        searched the first frame's vertices; 409 points kept where direct launches kept 785, and no
        pipeline frame after the first was measured). The ICP builds its grid the same way."""
        self.grid.build(vertices, self.config.radius_m)

    def launch(self, points: wp.array, vertices: wp.array, *, build_grid: bool = True) -> None:
        """The pruning's device work on fixed shapes: grid build (``build_grid``; capture the rest
        only, after :meth:`build_grid`), normals, prune."""
        n = points.shape[0]
        if n > self.capacity:
            raise ValueError(f"points: {n} exceed the pruner's capacity {self.capacity}")
        if vertices.shape[0] != self.n_vertices:
            raise ValueError(f"vertices: expected {self.n_vertices} template vertices, got {vertices.shape[0]}")
        cfg = self.config
        if build_grid:
            self.build_grid(vertices)
        self.counters.zero_()
        wp.launch(K.template_normals_gather, dim=self.n_vertices,
                  inputs=[vertices, self.faces, self.vertex_face_start, self.vertex_faces], outputs=[self.normals],
                  device=self.device)
        wp.launch(K.template_axis_shift, dim=self.n_vertices, inputs=[self.normals, self.support, self.shift], device=self.device)
        if n == 0:
            return
        d = self.device
        wp.launch(K.prune_proximity, dim=n, inputs=[points, self.n_points, self.grid.id, vertices, cfg.radius_m],
                  outputs=[self.keep, self.counters], device=d)
        wp.copy(self.registered, vertices)
        grid = self.grid
        if cfg.recentre:
            for cap in cfg.register_caps_m:
                self.st_a.zero_()
                self.st_g.zero_()
                wp.launch(K.register_accumulate, dim=n,
                          inputs=[points, self.keep, grid.id, self.registered, self.normals, self.station, self.view,
                                  cap, cap], outputs=[self.st_a, self.st_g], device=d)
                wp.launch(K.register_solve, dim=self.st_a.shape[0], inputs=[self.st_a, self.st_g, cfg.register_damping],
                          outputs=[self.st_t], device=d)
                wp.launch(K.register_apply, dim=self.n_vertices, inputs=[self.station_all, self.st_t], outputs=[self.registered], device=d)
                self.grid_registered.build(self.registered, cfg.radius_m)
                grid = self.grid_registered
        if cfg.recentre and cfg.recentre_mode == "section":
            wp.launch(K.section_offsets, dim=self.section_offset.shape[0],
                      inputs=[self.registered, self.normals, self.ring_start, self.ring_vertices, self.view, 20],
                      outputs=[self.section_offset], device=d)
            wp.launch(
                K.recentre_section, dim=n,
                inputs=[points, self.keep, grid.id, self.registered, self.ring_of, self.section_offset,
                        cfg.recentre_radius_m, int(cfg.gate)],
                outputs=[self.skeleton_input, self.recentred, self.counters], device=d,
            )
            return
        radius = cfg.recentre_radius_m if cfg.recentre else 0.0
        wp.launch(
            K.recentre_points, dim=n,
            inputs=[points, self.keep, grid.id, self.registered, self.normals, self.shift, self.station_all,
                    radius, self.view, int(cfg.recentre and cfg.gate)],
            outputs=[self.skeleton_input, self.recentred, self.counters], device=d,
        )


def proximity_prune(
    points: np.ndarray | torch.Tensor,
    vertices: np.ndarray | torch.Tensor,
    *,
    radius_m: float = 0.05,
    device: str = "cpu",
) -> np.ndarray:
    """The kept-point mask of proximity pruning (no re-centring; a convenience for tests and tools).

    Args:
        points: (N, 3) cloud, metres (world).
        vertices: (V, 3) aligned template vertices, metres (world).
        radius_m: keep radius (thesis: 0.05).

    Returns:
        (N,) bool: some vertex within ``radius_m`` (inclusive).
    """
    p = torch.as_tensor(points, dtype=torch.float32).reshape(-1, 3).contiguous()
    v = torch.as_tensor(vertices, dtype=torch.float32).reshape(-1, 3).contiguous()
    wp_p = wp.array(p.cpu().numpy(), dtype=wp.vec3, device=device)
    wp_v = wp.array(v.cpu().numpy(), dtype=wp.vec3, device=device)
    # no faces needed without re-centring: one dummy triangle
    dummy_faces = np.zeros((1, 3), np.int32)
    pr = ProximityPruner(v.cpu().numpy(), dummy_faces, np.zeros(3), capacity=max(len(p), 1),
                         config=PruneConfig(radius_m=radius_m, recentre=False), device=device)
    pr(wp_p, wp_v)
    return pr.keep.numpy()[: len(p)].astype(bool)
