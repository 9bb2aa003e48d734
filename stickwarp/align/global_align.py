"""Global initial alignment (thesis 4.4.2): downsample, normals, FPFH on both clouds, RANSAC."""

from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp

from stickwarp.align._arrays import as_points, make_grid
from stickwarp.align.config import AlignConfig
from stickwarp.align.fpfh import compute_fpfh
from stickwarp.align.preprocess import estimate_normals, voxel_downsample
from stickwarp.align.ransac import RansacResult, match_features, ransac

__all__ = ["PreparedCloud", "prepare_cloud", "prepare_downsampled", "global_registration", "long_axis_flip"]


@dataclasses.dataclass
class PreparedCloud:
    """A downsampled cloud ready for registration (Warp arrays on one device).

    Attributes:
        points: ``(M, 3)`` metres; normals: ``(M, 3)``; features: ``(M, 33)`` FPFH.
        grid: hash grid over ``points`` with cells of the feature radius.
    """

    points: wp.array
    normals: wp.array
    features: wp.array
    grid: wp.HashGrid


def prepare_downsampled(points, normals, config: AlignConfig, *, device: str, scratch: str | None = None) -> PreparedCloud:
    """FPFH of an already downsampled cloud with its normals (the benchmark's and tests' entry).

    ``scratch``: build the hash grid in a reused scratch grid of that name (see
    :func:`~stickwarp.align._arrays.make_grid`); the result is then valid until the next call
    with the same name.
    """
    pts = as_points(points, device)
    nrm = as_points(normals, device, "normals")
    grid = make_grid(pts, config.feature_radius_m, scratch=scratch)
    feats = compute_fpfh(pts, nrm, config.feature_radius_m, grid=grid, device=device)
    return PreparedCloud(pts, nrm, feats, grid)


def prepare_cloud(points, config: AlignConfig, *, reference_normals=None, viewpoint=None,
                  device: str = "cpu") -> PreparedCloud:
    """Voxel downsampling, PCA normals over ``config.normal_radius_m`` and FPFH.

    Normals are oriented towards ``viewpoint`` (metres; a camera centre, for a reconstructed
    cloud) or along the voxel-averaged ``reference_normals`` (``(N, 3)``, e.g. a template mesh's
    outward vertex normals); one of the two should be given so that the template and the cloud
    agree on which side is out.

    Args:
        points: ``(N, 3)`` metres.

    Returns:
        :class:`PreparedCloud`. Reads the voxel count back to the host once.
    """
    down, down_ref = voxel_downsample(points, config.voxel_m, normals=reference_normals, device=device)
    grid = make_grid(down, config.feature_radius_m)
    ngrid = grid if config.normal_radius_m == config.feature_radius_m else make_grid(down, config.normal_radius_m)
    normals, _ = estimate_normals(down, config.normal_radius_m, viewpoint=viewpoint, reference=down_ref,
                                  grid=ngrid, device=device)
    feats = compute_fpfh(down, normals, config.feature_radius_m, grid=grid, device=device)
    return PreparedCloud(down, normals, feats, grid)


def global_registration(source: PreparedCloud, target: PreparedCloud, config: AlignConfig, *,
                        seed: int | None = None, device: str = "cpu") -> RansacResult:
    """Feature matching and RANSAC of ``source`` (the template) onto ``target`` (the cloud).

    Returns:
        :class:`~stickwarp.align.ransac.RansacResult`; its transform takes source to target.
    """
    corr = match_features(source.features, target.features, k=config.feature_candidates,
                          mutual_filter=config.mutual_filter, direction=config.match_direction, device=device)
    tgrid = make_grid(target.points, config.max_correspondence_m, scratch="ransac_target")
    return ransac(source.points, target.points, corr, max_distance_m=config.max_correspondence_m,
                  min_separation_m=config.min_separation_m, hypotheses=config.ransac_hypotheses,
                  ransac_n=config.ransac_n, edge_similarity=config.edge_similarity,
                  max_tries=config.max_sample_tries, seed=config.seed if seed is None else seed,
                  score=config.ransac_score, refine_iterations=config.ransac_refine_iterations,
                  refine_points=config.ransac_refine_points, refine_radius_m=config.ransac_refine_factor * config.voxel_m,
                  target_grid=tgrid, device=device)


def long_axis_flip(vertices) -> np.ndarray:
    """The half-turn about a template's long axis through its centroid, (4, 4) float64, template
    frame: ``pose @ long_axis_flip(V)`` is the pose turned over about the shaft. A stick is nearly
    symmetric about its shaft and only the blade tells the sides apart, so a global alignment can
    land turned over (``AlignConfig.global_flip_check``).

    Args:
        vertices: ``(V, 3)`` template vertices, metres (numpy, torch or Warp).
    """
    v = np.asarray(vertices.numpy() if hasattr(vertices, "numpy") else vertices, np.float64).reshape(-1, 3)
    c = v.mean(axis=0)
    axis = np.linalg.eigh(np.cov((v - c).T))[1][:, -1]  # the largest extent
    turn = 2.0 * np.outer(axis, axis) - np.eye(3)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = turn, c - turn @ c
    return out
