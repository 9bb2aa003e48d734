"""Hash-grid queries split between the lanes of a block (device functions only).

One thread per query walks its cells and their points one load after the other, and a warp waits
on its longest walk (ICP's search: ~75 us a launch on the H100 for 2,700 queries). Split between 8
lanes, each lane walks one octant of the query's box (and with more lanes each tests a share of its
octant's candidates); the caller combines the lanes with a tile reduction whose result does not
depend on the order of the candidates (a nearest with ties to the lower index), so the lanes find
what one thread finds. (The skeleton's pruning and re-centring searches, so split, gained nothing
on the H100, 2026-12-25: they stay one thread a point.)
"""

from __future__ import annotations

import warp as wp


@wp.func
def octant_box(q: wp.vec3, radius: wp.float32, lane: wp.int32, octants: wp.int32) -> wp.vec4:
    """The cubic box (centre xyz, half side) that lane ``lane`` queries for a search of ``radius``
    around ``q``: the whole box (``octants`` 1), or octant ``lane % 8`` of it (``octants`` 8), padded
    so that the octants' cells cover the whole box's despite rounding (a point within ``radius``
    lies in some lane's cells; points near the octants' planes lie in two)."""
    if octants < 8:
        return wp.vec4(q[0], q[1], q[2], radius)
    h = radius * wp.float32(0.5)
    # the octants' ends round differently from the box's: pad by far more than an ulp of q
    scale = wp.max(wp.max(wp.abs(q[0]), wp.abs(q[1])), wp.abs(q[2]))
    r = h + h * wp.float32(1.0e-4) + wp.float32(1.0e-6) * (wp.float32(1.0) + scale)
    o = lane % 8
    sx = wp.float32(2 * (o & 1) - 1)
    sy = wp.float32(2 * ((o >> 1) & 1) - 1)
    sz = wp.float32(2 * ((o >> 2) & 1) - 1)
    return wp.vec4(q[0] + sx * h, q[1] + sy * h, q[2] + sz * h, r)


@wp.func
def octant_share(c: wp.int32, lane: wp.int32, lanes: wp.int32, octants: wp.int32) -> wp.bool:
    """Whether candidate ``c`` (0, 1, ... in the walk of this lane's box) is this lane's to test:
    the ``lanes // octants`` lanes that walk the same box take one candidate in ``lanes // octants``
    each."""
    split = lanes / octants
    if split <= 1:
        return True
    return c % split == lane / octants
