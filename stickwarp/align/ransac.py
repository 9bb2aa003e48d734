"""Feature matching and RANSAC in Warp (thesis 3.3 and 4.4.2, "Finding rigid transformation").

Every hypothesis is one thread with its own random stream (``wp.rand_init(seed, h)``): it draws
``ransac_n`` correspondences, rejects samples whose source points are closer than the minimum
separation or whose edge lengths disagree (Open3D's edge-length checker), fits Kabsch, rejects
fits that leave a sampled pair farther than the inlier distance (Open3D's distance checker).
Each valid hypothesis is then refined by a few in-thread point-to-point steps (local
optimisation) and scored over the whole clouds (template onto cloud, cloud onto template, or
both) by a truncated squared distance (sum of min(d^2, tau^2): a robust RMSE) in fixed point
with integer atomics; the winner is the minimum of (score, index) packed in one int64. Nothing
depends on thread scheduling, so the same seed on the same device gives a bit-identical transform.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import warp as wp

from stickwarp.align._arrays import as_points, make_grid
from stickwarp.kernels import align as K

__all__ = ["Correspondences", "RansacResult", "match_features", "ransac"]

# threads per hypothesis in the refinement on CUDA
RANSAC_REFINE_LANES = 32


@dataclasses.dataclass
class Correspondences:
    """Candidate pairs on the device: ``source[c]``, ``target[c]`` for ``c < count[0]`` (int32)."""

    source: wp.array
    target: wp.array
    count: wp.array


@dataclasses.dataclass
class RansacResult:
    """The winning hypothesis, on the device.

    Attributes:
        transform: Warp ``mat44d`` array of one element, source to target (metres).
        info: float64 ``(3,)``: winning hypothesis index, its inlier fraction of the source, valid flag.
        scores: int64 ``(H,)`` fixed-point cost per hypothesis; valid: int32 ``(H,)``.
    """

    transform: wp.array
    info: wp.array
    scores: wp.array
    valid: wp.array
    inliers: wp.array

    def fetch(self) -> tuple[np.ndarray, dict]:
        """Host copy: ``(4, 4)`` float64 transform and a dict (hypothesis, fitness, valid, n_valid)."""
        info = self.info.numpy()
        return self.transform.numpy()[0].astype(np.float64), {
            "hypothesis": int(info[0]), "fitness": float(info[1]), "valid": bool(info[2]),
            "n_valid": int(self.valid.numpy().sum())}


def _features(x, device: str, name: str) -> wp.array:
    if isinstance(x, wp.array):
        if x.dtype != wp.float32 or x.ndim != 2 or x.shape[1] != 33:
            raise ValueError(f"{name}: expected a (N, 33) float32 Warp array, got {x.dtype} {x.shape}")
        return x if str(x.device) == str(wp.get_device(device)) else x.to(device)
    a = np.ascontiguousarray(np.asarray(x, dtype=np.float32))
    if a.ndim != 2 or a.shape[1] != 33:
        raise ValueError(f"{name}: expected shape (N, 33), got {a.shape}")
    return wp.array(a, dtype=wp.float32, device=device)


def match_features(source_features, target_features, *, k: int = 1, mutual_filter: bool = False,
                   mutual_consistent_ratio: float = 0.1, direction: str = "source",
                   device: str | None = None) -> Correspondences:
    """Nearest neighbours in feature space (brute force, L2; ties go to the lower index).

    Args:
        source_features: ``(N, 33)``; target_features: ``(M, 33)``.
        k: candidates per source point (1..4); all ``N k`` pairs are candidates.
        mutual_filter: keep only mutual nearest neighbours (k must be 1), unless fewer than
            ``mutual_consistent_ratio * N`` survive (Open3D's fallback).
        direction: ``"source"``: each source point's neighbours among the target (Open3D);
            ``"target"``: each target point's among the source (every observed point has a true
            counterpart on a complete template, not the reverse); ``"both"``: the union.

    Returns:
        :class:`Correspondences` (no host synchronisation).
    """
    device = device or (str(source_features.device) if isinstance(source_features, wp.array) else "cpu")
    if not 1 <= k <= 4:
        raise ValueError(f"k: expected 1..4, got {k}")
    if mutual_filter and (k != 1 or direction != "source"):
        raise ValueError("mutual_filter needs k = 1 and direction 'source'")
    if direction not in ("source", "target", "both"):
        raise ValueError(f"direction: expected source, target or both, got {direction!r}")
    fs = _features(source_features, device, "source_features")
    ft = _features(target_features, device, "target_features")
    n, m = fs.shape[0], ft.shape[0]
    src_nn = wp.empty((n, k), dtype=wp.int32, device=device)
    src_d2 = wp.empty((n, k), dtype=wp.float32, device=device)
    if direction != "target":
        wp.launch(K.feature_knn, dim=n, inputs=[fs, ft, k], outputs=[src_nn, src_d2], device=device)
    flags = wp.zeros(max(n, 1), dtype=wp.int32, device=device)
    scan = wp.zeros(max(n, 1), dtype=wp.int32, device=device)
    min_mutual = 0
    if mutual_filter:
        tgt_nn = wp.empty((m, 1), dtype=wp.int32, device=device)
        tgt_d2 = wp.empty((m, 1), dtype=wp.float32, device=device)
        wp.launch(K.feature_knn, dim=m, inputs=[ft, fs, 1], outputs=[tgt_nn, tgt_d2], device=device)
        wp.launch(K.mutual_flags, dim=n, inputs=[src_nn, tgt_nn], outputs=[flags], device=device)
        wp.utils.array_scan(flags, scan, inclusive=True)
        min_mutual = max(1, int(math.ceil(mutual_consistent_ratio * n)))
    total = (n * k if direction != "target" else 0) + (m * k if direction != "source" else 0)
    corr_src = wp.empty(max(total, 1), dtype=wp.int32, device=device)
    corr_tgt = wp.empty(max(total, 1), dtype=wp.int32, device=device)
    count = wp.zeros(1, dtype=wp.int32, device=device)
    offset = 0
    if direction != "target" and n:
        wp.launch(K.build_correspondences, dim=n, inputs=[src_nn, flags, scan, min_mutual, 0, 0],
                  outputs=[corr_src, corr_tgt, count], device=device)
        offset = n * k
    if direction != "source" and m:
        tgt_nn = wp.empty((m, k), dtype=wp.int32, device=device)
        tgt_d2 = wp.empty((m, k), dtype=wp.float32, device=device)
        wp.launch(K.feature_knn, dim=m, inputs=[ft, fs, k], outputs=[tgt_nn, tgt_d2], device=device)
        wp.launch(K.build_correspondences, dim=m, inputs=[tgt_nn, flags, scan, 0, offset, 1],
                  outputs=[corr_src, corr_tgt, count], device=device)
    return Correspondences(corr_src, corr_tgt, count)


def ransac(source_points, target_points, correspondences: Correspondences, *, max_distance_m: float,
           min_separation_m: float, hypotheses: int = 40_000, ransac_n: int = 4, edge_similarity: float = 0.9,
           max_tries: int = 16, seed: int = 0, score: str = "both", refine_iterations: int = 0,
           refine_points: int = 64, refine_radius_m: float | None = None, target_grid: wp.HashGrid | None = None,
           source_grid: wp.HashGrid | None = None, device: str | None = None) -> RansacResult:
    """RANSAC over feature correspondences, all hypotheses in parallel.

    Args:
        source_points: ``(N, 3)`` metres (downsampled template); target_points: ``(M, 3)`` metres.
        correspondences: from :func:`match_features`.
        max_distance_m: inlier distance tau of the score and of the distance check, metres.
        min_separation_m: sampled source points at least this far apart (thesis: 3.5 voxels).
        hypotheses: number of hypotheses (thesis: 40,000), at most 2^20.
        ransac_n: points per sample (thesis: 4), 3..8.
        edge_similarity: edge-length checker ratio (Open3D's 0.9), 0 disables.
        seed: random seed (int32).
        score: which points the truncated squared distance runs over: ``"source"`` (the
            transformed template against the cloud), ``"target"`` (the cloud against the
            template: every observed point must be explained) or ``"both"``.
        refine_iterations: local optimisation of every valid hypothesis before scoring: this many
            point-to-point steps over ``refine_points`` target points, pairs within
            ``refine_radius_m`` (default ``2 max_distance_m``); 0 switches it off.
        target_grid, source_grid: hash grids over the points with cells of ``max_distance_m``, or ``None``.

    Returns:
        :class:`RansacResult` (no host synchronisation).
    """
    device = device or (str(source_points.device) if isinstance(source_points, wp.array) else "cpu")
    if not 1 <= hypotheses <= 1 << 20:
        raise ValueError(f"hypotheses: expected 1..{1 << 20}, got {hypotheses}")
    if score not in ("source", "target", "both"):
        raise ValueError(f"score: expected source, target or both, got {score!r}")
    if not 3 <= ransac_n <= K.MAX_SAMPLE:
        raise ValueError(f"ransac_n: expected 3..{K.MAX_SAMPLE}, got {ransac_n}")
    src = as_points(source_points, device, "source_points")
    tgt = as_points(target_points, device, "target_points")
    n = src.shape[0]
    if refine_radius_m is None:
        refine_radius_m = 2.0 * max_distance_m
    grid = target_grid if target_grid is not None else make_grid(tgt, max_distance_m, scratch="ransac_target")
    H = int(hypotheses)
    transforms = wp.empty(H, dtype=wp.mat44, device=device)
    valid = wp.empty(H, dtype=wp.int32, device=device)
    scores = wp.empty(H, dtype=wp.int64, device=device)
    inliers = wp.empty(H, dtype=wp.int32, device=device)
    wp.launch(K.ransac_hypotheses, dim=H,
              inputs=[int(np.int32(seed)), src, tgt, correspondences.source, correspondences.target,
                      correspondences.count, int(ransac_n), float(min_separation_m), float(edge_similarity),
                      float(max_distance_m), int(max_tries)],
              outputs=[transforms, valid, scores, inliers], device=device)
    sgrid = source_grid if source_grid is not None else make_grid(src, max_distance_m, scratch="ransac_source")
    if refine_iterations > 0:
        rgrid = sgrid if refine_radius_m == max_distance_m else make_grid(src, refine_radius_m, scratch="ransac_refine")
        # CUDA: a block of lanes per hypothesis (see the kernel); CPU: one thread, the points in order
        lanes = RANSAC_REFINE_LANES if wp.get_device(device).is_cuda else 1
        wp.launch(K.ransac_refine, dim=H * lanes, block_dim=lanes if lanes > 1 else None,
                  inputs=[rgrid.id, src, tgt, valid, float(refine_radius_m), int(refine_iterations),
                          int(refine_points), lanes], outputs=[transforms], device=device)
    scored = 0
    if score in ("source", "both"):
        chunks = max(1, (n + 31) // 32)
        wp.launch(K.ransac_score, dim=(H, chunks), inputs=[grid.id, tgt, src, transforms, valid, float(max_distance_m), chunks, 0],
                  outputs=[scores, inliers], device=device)
        scored += n
    if score in ("target", "both"):
        m = tgt.shape[0]
        chunks = max(1, (m + 31) // 32)
        wp.launch(K.ransac_score, dim=(H, chunks), inputs=[sgrid.id, src, tgt, transforms, valid, float(max_distance_m), chunks, 1],
                  outputs=[scores, inliers], device=device)
        scored += m
    best_key = wp.full(1, np.iinfo(np.int64).max, dtype=wp.int64, device=device)
    wp.launch(K.ransac_select, dim=H, inputs=[valid, scores, scored], outputs=[best_key], device=device)
    transform = wp.empty(1, dtype=wp.mat44d, device=device)
    info = wp.zeros(3, dtype=wp.float64, device=device)
    wp.launch(K.ransac_best, dim=1, inputs=[best_key, transforms, valid, inliers, max(scored, 1)], outputs=[transform, info], device=device)
    return RansacResult(transform, info, scores, valid, inliers)
