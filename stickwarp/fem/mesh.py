"""Tetrahedral mesh helpers of the FEM stage: a structured box beam, point location, section moments.

The box beam is the physics-test and benchmark mesh (any size from a few tets to millions); the
stick template (``stickwarp.template``) supplies the production mesh with the same layout: the
shaft along +z from the butt at the origin.
"""

from __future__ import annotations

import numpy as np

__all__ = ["box_beam", "locate_points", "section_second_moment", "youngs_modulus_for_bending_stiffness",
           "beam_cells_for_tets", "slice_aggregates"]

# Six tetrahedra per cube along the main diagonal (Freudenthal / Kuhn split): conforming between
# neighbouring cubes because every cube is split the same way.
_CUBE_CORNERS = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)])  # index = i + 2j + 4k
_KUHN = np.array([[0, 1, 3, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 6, 4, 7], [0, 4, 5, 7], [0, 5, 1, 7]])


def box_beam(length_m: float, width_m: float, height_m: float, cells: tuple[int, int, int]
             ) -> tuple[np.ndarray, np.ndarray]:
    """A straight box beam along +z split into tetrahedra.

    Args:
        length_m: beam length along z (m); the beam runs from z = 0 to z = length_m.
        width_m: extent along x (m), centred on x = 0.
        height_m: extent along y (m), centred on y = 0 (bending in the y-z plane uses this one).
        cells: ``(nx, ny, nz)`` hexahedral cells, each split into 6 tetrahedra.

    Returns:
        ``(vertices (V, 3) float64 m, tets (6 nx ny nz, 4) int32)``, positively oriented.
    """
    nx, ny, nz = (int(c) for c in cells)
    if min(nx, ny, nz) < 1:
        raise ValueError(f"cells must be positive, got {cells}")
    xs = np.linspace(-width_m / 2, width_m / 2, nx + 1)
    ys = np.linspace(-height_m / 2, height_m / 2, ny + 1)
    zs = np.linspace(0.0, length_m, nz + 1)
    Z, Y, X = np.meshgrid(zs, ys, xs, indexing="ij")
    vertices = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)

    def vid(i, j, k):
        return (k * (ny + 1) + j) * (nx + 1) + i

    ci, cj, ck = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    ci, cj, ck = ci.ravel(), cj.ravel(), ck.ravel()
    corners = np.stack([vid(ci + a, cj + b, ck + c) for a, b, c in _CUBE_CORNERS], axis=1)  # (C, 8)
    tets = corners[:, _KUHN].reshape(-1, 4)
    tets = _orient(vertices, tets)
    return vertices, tets.astype(np.int32)


def beam_cells_for_tets(target_tets: int, aspect: float = 20.0, section_cells: int | None = None
                        ) -> tuple[int, int, int]:
    """Cells ``(n, n, nz)`` of a box beam with about ``target_tets`` tets and ``nz/n ~ aspect``."""
    if section_cells is None:
        n = max(1, round((target_tets / (6.0 * aspect)) ** (1.0 / 3.0)))
    else:
        n = section_cells
    nz = max(1, round(target_tets / (6.0 * n * n)))
    return n, n, nz


def _orient(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    p = vertices[tets]
    det = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0])
    tets = tets.copy()
    flip = det < 0
    tets[flip, 1], tets[flip, 2] = tets[flip, 2].copy(), tets[flip, 1].copy()
    return tets


def locate_points(vertices: np.ndarray, tets: np.ndarray, points: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Embeds points in a tet mesh: the containing (or, outside the mesh, nearest) tetrahedron.

    Args:
        vertices: (V, 3) rest positions (m).
        tets: (T, 4) int node indices.
        points: (P, 3) points (m).

    Returns:
        ``(tet (P,) int32, bary (P, 4) float64)`` with ``points = sum_a bary[:, a] vertices[tets[tet, a]]``
        (barycentrics may be slightly negative for points just outside the mesh).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    tets = np.asarray(tets)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = vertices[tets]  # (T, 4, 3)
    lo = p.min(axis=1)
    hi = p.max(axis=1)
    centre = p.mean(axis=1)
    D = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]], axis=2)  # (T, 3, 3) columns
    det = np.linalg.det(D)
    ok = np.abs(det) > 1e-30
    Dinv = np.zeros_like(D)
    Dinv[ok] = np.linalg.inv(D[ok])
    out_tet = np.empty(len(points), dtype=np.int32)
    out_bary = np.empty((len(points), 4))
    for n, q in enumerate(points):
        cand = np.nonzero(np.all((lo <= q + 1e-9) & (hi >= q - 1e-9), axis=1) & ok)[0]
        if len(cand) == 0:  # outside: nearest centroids
            d = np.linalg.norm(centre - q, axis=1)
            cand = np.argsort(d)[:64]
            cand = cand[ok[cand]]
        lam = np.einsum("tij,tj->ti", Dinv[cand], q - p[cand, 0])
        bary = np.concatenate([1.0 - lam.sum(axis=1, keepdims=True), lam], axis=1)
        best = int(np.argmax(bary.min(axis=1)))
        out_tet[n] = cand[best]
        out_bary[n] = bary[best]
    return out_tet, out_bary


def section_second_moment(vertices: np.ndarray, tets: np.ndarray, *, axis: int = 0,
                          z_range: tuple[float, float] | None = None) -> float:
    """Mean second moment of area (m^4) of the mesh's cross-sections about a centroidal axis.

    ``I = (1/L) * integral (c - c_mean)^2 dV`` over the tets whose centroid lies in ``z_range`` (the
    straight shaft), with ``c`` the coordinate perpendicular to the bending axis: for ``axis=0``
    (bending about x, in the y-z plane) ``c = y``; for ``axis=1``, ``c = x``. Exact for linear tets:
    ``integral c^2 dV = V/10 (sum_i c_i^2 + sum_{i<j} c_i c_j)``.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    p = vertices[np.asarray(tets)]
    zc = p[:, :, 2].mean(axis=1)
    if z_range is None:
        z_range = (float(vertices[:, 2].min()), float(vertices[:, 2].max()))
    keep = (zc >= z_range[0]) & (zc <= z_range[1])
    p = p[keep]
    c = p[:, :, 1 if axis == 0 else 0]
    D = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]], axis=2)
    vol = np.abs(np.linalg.det(D)) / 6.0
    length = z_range[1] - z_range[0]
    c_mean = float(np.sum(vol * c.mean(axis=1)) / np.sum(vol))
    c = c - c_mean
    pair = (np.sum(c, axis=1) ** 2 - np.sum(c * c, axis=1)) / 2.0
    second = vol / 10.0 * (np.sum(c * c, axis=1) + pair)
    return float(np.sum(second) / length)


def youngs_modulus_for_bending_stiffness(vertices: np.ndarray, tets: np.ndarray, bending_stiffness_nm2: float,
                                         *, z_range: tuple[float, float] | None = None) -> float:
    """Young's modulus (Pa) that gives the shaft of this mesh the bending stiffness ``EI`` (N m^2)
    for bending in the y-z plane."""
    return float(bending_stiffness_nm2 / section_second_moment(vertices, tets, axis=0, z_range=z_range))


def slice_aggregates(vertices: np.ndarray, tets: np.ndarray, slice_m: float, *, min_nodes: int = 8
                     ) -> tuple[np.ndarray, int]:
    """Node aggregates for the two-level preconditioner: slices across a slender body.

    Each node's geodesic distance (Dijkstra along the mesh edges) from the end of the mesh with the
    lowest coordinate along its principal axis (for the stick: the butt) is binned into slices of
    ``max(slice_m, 1.01 * longest edge)``: the slices follow the shaft and then the blade around the
    heel. A node's distance differs from its edge neighbours' by at most the edge length, so every
    element touches two consecutive slices at most, and the coarse matrix is block tridiagonal.
    Parts of the mesh not connected to that end continue the numbering from their own lowest node.
    Slices with fewer than ``min_nodes`` nodes are merged into a neighbour.

    Args:
        vertices: (V, 3) rest positions (m).
        tets: (T, 4) node indices.
        slice_m: slice thickness (m).

    Returns:
        ``(aggregate (V,) int32 slice index of each node, number of slices)``.
    """
    import scipy.sparse as sp
    import scipy.sparse.csgraph as csg

    X = np.asarray(vertices, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    V = len(X)
    edges = np.concatenate([tets[:, [a, b]] for a in range(4) for b in range(a + 1, 4)])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    length = np.linalg.norm(X[edges[:, 0]] - X[edges[:, 1]], axis=1)
    graph = sp.coo_matrix((length, (edges[:, 0], edges[:, 1])), shape=(V, V)).tocsr()
    graph = graph + graph.T
    h = max(float(slice_m), 1.01 * float(length.max()) if len(length) else float(slice_m))
    axis = np.linalg.svd(X - X.mean(axis=0), full_matrices=False)[2][0] if V > 1 else np.array([0.0, 0.0, 1.0])
    proj = X @ axis
    bins = np.full(V, -1, dtype=np.int64)
    base = 0
    while np.any(bins < 0):
        free = np.nonzero(bins < 0)[0]
        low = proj[free].min()
        sources = free[proj[free] <= low + 0.5 * h]
        d = csg.dijkstra(graph, indices=sources, min_only=True)
        reached = np.isfinite(d) & (bins < 0)
        bins[reached] = base + np.floor(d[reached] / h).astype(np.int64)
        base = int(bins.max()) + 2  # a gap: the next part never shares an element with this one
    _, agg = np.unique(bins, return_inverse=True)
    # merge small slices into the previous one (or the next, for the first): keeps bandwidth 1
    while True:
        counts = np.bincount(agg)
        small = np.nonzero(counts < min_nodes)[0]
        if len(small) == 0 or len(counts) == 1:
            break
        j = int(small[0])
        agg[agg == j] = j - 1 if j > 0 else 1
        _, agg = np.unique(agg, return_inverse=True)
    agg = agg.astype(np.int32)
    spread = agg[tets].max(axis=1) - agg[tets].min(axis=1)
    if len(spread) and spread.max() > 1:
        raise RuntimeError(f"slice_aggregates: an element spans {int(spread.max()) + 1} slices (expected 2 at most)")
    return agg, int(agg.max()) + 1
