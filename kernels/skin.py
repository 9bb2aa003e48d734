"""Warp kernels of the plane-section skin (``stickwarp.pipeline.skin``): the rest template bent
along a bend curve's table, its sections transported along the curve's tangents from the butt's.

Three launches a skin: the curve's samples (points, tangents and the minimal turn between
consecutive tangents, one thread a sample), the sections' chain of turns (one thread: 3x3
products only), the vertices (one thread a vertex). The torch version is ~120 small ops a skin
and the pipeline skins four times a frame: on a GPU every op is a launch.
"""

from __future__ import annotations

import warp as wp

from .surface import surface_rotation_vector

wp.set_module_options({"enable_backward": False})


@wp.func
def skin_minimal_turn(a: wp.vec3d, b: wp.vec3d) -> wp.mat33d:
    """The rotation taking unit ``a`` to unit ``b`` about their common normal (as
    ``transport_frames``' ``minimal``)."""
    axis = wp.cross(a, b)
    sn = wp.length(axis)
    cs = wp.dot(a, b)
    angle = wp.atan2(sn, cs)
    return surface_rotation_vector(axis / wp.max(sn, wp.float64(1e-30)) * angle)


@wp.func
def skin_curve_sample(s: wp.float64, s_table: wp.array(dtype=wp.float64), points_table: wp.array(dtype=wp.vec3d),
                      tangents_table: wp.array(dtype=wp.vec3d)) -> wp.spatial_vectord:
    """The curve's point and unit tangent at arc length ``s`` (``PhysicalBendCurve.points`` and
    ``tangents``: linear in the table, along the end tangents past it, both rounded to float32 as
    those return them), the tangent normalised again in float64; packed as (point, tangent)."""
    n = s_table.shape[0]
    ds = s_table[1] - s_table[0]
    i = int(wp.floor(s / ds))
    i = wp.clamp(i, 0, n - 2)
    f = (s - s_table[i]) / ds
    c0 = points_table[i]
    p = c0 + f * (points_table[i + 1] - c0)
    if s < wp.float64(0.0):
        p = points_table[0] + s * tangents_table[0]
    if s > s_table[n - 1]:
        p = points_table[n - 1] + (s - s_table[n - 1]) * tangents_table[n - 1]
    fc = wp.clamp(f, wp.float64(0.0), wp.float64(1.0))
    t0 = tangents_table[i]
    t = t0 + fc * (tangents_table[i + 1] - t0)
    t = t / wp.max(wp.length(t), wp.float64(1e-12))
    p32 = wp.vec3f(wp.float32(p[0]), wp.float32(p[1]), wp.float32(p[2]))
    t32 = wp.vec3f(wp.float32(t[0]), wp.float32(t[1]), wp.float32(t[2]))
    p = wp.vec3d(wp.float64(p32[0]), wp.float64(p32[1]), wp.float64(p32[2]))
    t = wp.vec3d(wp.float64(t32[0]), wp.float64(t32[1]), wp.float64(t32[2]))
    t = t / wp.max(wp.length(t), wp.float64(1e-12))
    return wp.spatial_vectord(p[0], p[1], p[2], t[0], t[1], t[2])


@wp.kernel
def skin_samples_kernel(
    s: wp.array(dtype=wp.float64),
    s_table: wp.array(dtype=wp.float64),
    points_table: wp.array(dtype=wp.vec3d),
    tangents_table: wp.array(dtype=wp.vec3d),
    start: wp.array(dtype=wp.mat33d),
    centre: wp.array(dtype=wp.vec3d),
    turn: wp.array(dtype=wp.mat33d),
):
    """Sample ``k``: the curve's point, and the turn onto its tangent from the last sample's (from
    the start section's third axis for sample 0)."""
    k = wp.tid()
    here = skin_curve_sample(s[k], s_table, points_table, tangents_table)
    centre[k] = wp.vec3d(here[0], here[1], here[2])
    t = wp.vec3d(here[3], here[4], here[5])
    if k == 0:
        R = start[0]
        turn[k] = skin_minimal_turn(wp.vec3d(R[0, 2], R[1, 2], R[2, 2]), t)
    else:
        last = skin_curve_sample(s[k - 1], s_table, points_table, tangents_table)
        turn[k] = skin_minimal_turn(wp.vec3d(last[3], last[4], last[5]), t)


@wp.kernel
def skin_sections_kernel(turn: wp.array(dtype=wp.mat33d), start: wp.array(dtype=wp.mat33d),
                         sections: wp.array(dtype=wp.mat33d)):
    """One thread: section ``k`` is turn ``k`` times section ``k - 1`` (the start's for ``k = 0``)."""
    Q = turn[0] * start[0]
    sections[0] = Q
    for k in range(1, turn.shape[0]):
        Q = turn[k] * Q
        sections[k] = Q


@wp.kernel
def skin_vertices_kernel(
    below: wp.array(dtype=wp.int32),
    frac: wp.array(dtype=wp.float64),
    offset: wp.array(dtype=wp.vec3d),
    centre: wp.array(dtype=wp.vec3d),
    sections: wp.array(dtype=wp.mat33d),
    out: wp.array(dtype=wp.vec3),
):
    """Vertex ``v``: the centre interpolated between its two samples, plus its section offset turned
    by the nearer sample's section (float32 out)."""
    v = wp.tid()
    i = below[v]
    f = frac[v]
    c0 = centre[i]
    c = c0 + f * (centre[i + 1] - c0)
    Q = sections[i]
    if f > wp.float64(0.5):
        Q = sections[i + 1]
    p = c + Q * offset[v]
    out[v] = wp.vec3(wp.float32(p[0]), wp.float32(p[1]), wp.float32(p[2]))
