"""Warp kernels of the surface bend fit (``stickwarp.bendfit.surface``): each cloud point's camera
ray against the bent template's ``wp.Mesh`` (the first hit is the camera-facing surface, the
template's own occlusion included)."""

from __future__ import annotations

import warp as wp


@wp.kernel
def surface_ray_hit_kernel(
    mesh: wp.uint64,
    eye: wp.vec3,
    points: wp.array(dtype=wp.vec3),
    max_t: float,
    faces: wp.array(dtype=wp.int32),
    hit_vertices: wp.array(dtype=wp.vec3i),
    hit_bary: wp.array(dtype=wp.vec3),
    hit_t: wp.array(dtype=float),
):
    """Per point: the hit face's vertex ids and barycentric weights (``-1`` ids: no hit) and the
    hit's distance from the eye along the unit ray toward the point (metres)."""
    tid = wp.tid()
    d = points[tid] - eye
    d = wp.normalize(d)
    q = wp.mesh_query_ray(mesh, eye, d, max_t)
    if q.result:
        f = q.face
        hit_vertices[tid] = wp.vec3i(faces[3 * f + 0], faces[3 * f + 1], faces[3 * f + 2])
        hit_bary[tid] = wp.vec3(q.u, q.v, 1.0 - q.u - q.v)
        hit_t[tid] = q.t
    else:
        hit_vertices[tid] = wp.vec3i(-1, -1, -1)
        hit_bary[tid] = wp.vec3(0.0, 0.0, 0.0)
        hit_t[tid] = -1.0
