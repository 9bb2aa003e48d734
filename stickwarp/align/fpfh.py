"""Fast Point Feature Histograms (Rusu 2009) in Warp, bin for bin as Open3D's ``compute_fpfh_feature``."""

from __future__ import annotations

import warp as wp

from stickwarp.align._arrays import as_points, make_grid
from stickwarp.kernels import align as K

__all__ = ["compute_fpfh", "FPFH_BINS"]

FPFH_BINS = 33


def compute_fpfh(points, normals, radius_m: float, *, grid: wp.HashGrid | None = None,
                 device: str | None = None) -> wp.array:
    """FPFH of every point over its radius neighbourhood.

    Same conventions as Open3D (``KDTreeSearchParamRadius(radius_m)``): 3 x 11 bins of the pair
    angles (phi = atan2 in [-pi, pi], alpha, theta-cosine), each block in percent; the FPFH adds
    the point's SPFH to the 1 / distance^2-weighted, per-block renormalised sum of its
    neighbours' SPFH. A point without neighbours gets zeros. Order-independent: the same
    histograms for any order of the input points and on every device (integer neighbour sums;
    the pair-feature source choice compares cosines, as Open3D 0.20, see ``kernels/align.py``).

    Args:
        points: ``(N, 3)`` metres.
        normals: ``(N, 3)`` unit normals.
        radius_m: neighbourhood radius, metres (strictly inside, as nanoflann).
        grid: a hash grid already built over ``points``, or ``None``.

    Returns:
        ``(N, 33)`` float32 Warp array (Open3D's ``Feature.data`` is its transpose).
    """
    device = device or (str(points.device) if isinstance(points, wp.array) else "cpu")
    pts = as_points(points, device)
    nrm = as_points(normals, device, "normals")
    n = pts.shape[0]
    if nrm.shape[0] != n:
        raise ValueError(f"normals: expected {n} rows like points, got {nrm.shape[0]}")
    if grid is None:
        grid = make_grid(pts, radius_m)
    spfh = wp.empty((n, FPFH_BINS), dtype=wp.float64, device=device)
    count = wp.empty(n, dtype=wp.int32, device=device)
    nearest_d2 = wp.empty(n, dtype=wp.float64, device=device)
    out = wp.empty((n, FPFH_BINS), dtype=wp.float32, device=device)
    if n:
        wp.launch(K.compute_spfh, dim=n, inputs=[grid.id, pts, nrm, float(radius_m)], outputs=[spfh, count, nearest_d2],
                  device=device)
        wp.launch(K.compute_fpfh, dim=n, inputs=[grid.id, pts, float(radius_m), spfh, count, nearest_d2], outputs=[out],
                  device=device)
    return out
