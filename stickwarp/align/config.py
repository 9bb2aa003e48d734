"""Parameters of the rigid alignment (thesis 4.4.2), with the thesis's defaults."""

from __future__ import annotations

import dataclasses
from typing import Literal

__all__ = ["AlignConfig"]


@dataclasses.dataclass(frozen=True)
class AlignConfig:
    """Global alignment (FPFH + RANSAC), ICP refinement and frame-to-frame propagation.

    Distances are in metres; ``*_factor`` fields multiply ``voxel_m``.

    Departures from the thesis's values, measured on the generator's first frames (label-pruned
    stick clouds of ~250 points, 20 slap + 20 wrist seeds, template at a random far pose; the
    ``align.success`` benchmark): at a 0.05 m voxel the 2-3 cm stick collapses to a line of ~35
    points whose PCA normals and FPFH are degenerate (0 of 10 aligned). With the defaults below
    (0.02 m voxel, 3-voxel normals, 10-voxel FPFH, 3-point samples, both matching directions with
    2 candidates, a 0.75 edge check, local optimisation of each hypothesis, ICP passes at 10, 5, 3
    and 2 cm) 40 of 40 align within 2 deg / 2 cm (Open3D's RANSAC on the same features and
    parameters, then the same ICP: 29 to 34 of 40, varying from run to run); with 4-point samples
    (the thesis's), 33 of 40 (Open3D: 9). The thesis's values are noted per field.

    Attributes:
        voxel_m: voxel size of the downsampling before FPFH (thesis: 0.05).
        normal_radius_factor: PCA normal neighbourhood radius, in voxels (thesis: 5).
        feature_radius_factor: FPFH neighbourhood radius, in voxels (Open3D's tutorial: 5).
        ransac_n: points per RANSAC sample (thesis: 4).
        ransac_hypotheses: hypotheses evaluated (thesis: 40,000); at most 2^20.
        min_separation_factor: sampled source points at least this far apart, in voxels (thesis: 3.5).
        edge_similarity: reject samples whose source / target edge lengths differ by more than this
            ratio (Open3D's CorrespondenceCheckerBasedOnEdgeLength; 0 disables).
        max_correspondence_factor: inlier distance of the RANSAC score, in voxels (Open3D's tutorial: 1.5).
        feature_candidates: target candidates per source point in feature space (1..4); a sample
            draws one of them at random (thesis: "a list of points whose FPFH is similar").
        mutual_filter: keep only mutual nearest neighbours in feature space (with k = 1).
        match_direction: feature neighbours of the template's points among the cloud's
            (``"source"``, Open3D's), of the cloud's among the template's (``"target"``), or both.
        max_sample_tries: redraws of a sample that fails the checks before the hypothesis is dropped.
        ransac_score: the points the RANSAC cost runs over: the template's (``"source"``), the
            cloud's (``"target"``: every observed point should be explained) or both.
        ransac_refine_iterations: point-to-point steps refining every valid hypothesis before it
            is scored (local optimisation; 0: off).
        ransac_refine_points: target points those steps use.
        ransac_refine_factor: their pairing radius, in voxels.
        seed: RANSAC seed; the same seed on the same device gives a bit-identical transform.
        icp_refine_schedule_m: max correspondence distances of the successive ICP passes after
            RANSAC, coarse to fine (a RANSAC pose a few degrees off moves the stick's ends by
            several centimetres).
        icp_track_schedule_m: the same for the frame-to-frame propagation (the thesis's
            proximity radius 0.05, then finer).
        icp_cull_back_faces: template vertices whose normal faces away from the camera take no part
            in the ICP (the cloud sees one side only). Off: on the generator's first frames it
            lowered the success rate (34/40 against 37/40).
        icp_max_iteration: ICP iterations (Open3D's default: 30).
        icp_relative_fitness: stop when the fitness changes by less (Open3D: 1e-6).
        icp_relative_rmse: stop when the inlier RMSE changes by less, metres (Open3D: 1e-6).
        lost_fitness: an ICP fitness below this fraction of the fitness right after the last global
            alignment marks tracking as lost; the next frame re-runs the global alignment. (The
            fitness is the template's inlier fraction, well below 1 for a one-sided cloud.)
        min_points: a pruned cloud with fewer points is not aligned (the frame is reported failed).
        global_flip_check: after the global step's ICP, run the same ICP once more from that pose
            turned 180 deg about the template's long axis, and keep the one with the higher fitness.
            A stick is nearly symmetric about its shaft and only the blade tells the sides apart:
            of the global alignments of 6 generated wrist shots' first frames (16, until one held) 5 came
            out turned over (161-175 deg, fitness 0.49-0.64 against 0.82-0.89 when right) and 4 landed
            elsewhere; with the check each of the 6 shots was aligned by frame 1.
    """

    voxel_m: float = 0.02
    normal_radius_factor: float = 3.0
    feature_radius_factor: float = 10.0
    ransac_n: int = 3
    ransac_hypotheses: int = 40_000
    min_separation_factor: float = 3.5
    edge_similarity: float = 0.75
    max_correspondence_factor: float = 2.5
    feature_candidates: int = 2
    mutual_filter: bool = False
    match_direction: Literal["source", "target", "both"] = "both"
    max_sample_tries: int = 64
    ransac_score: Literal["source", "target", "both"] = "both"
    ransac_refine_iterations: int = 3
    ransac_refine_points: int = 64
    ransac_refine_factor: float = 5.0
    seed: int = 0
    icp_refine_schedule_m: tuple[float, ...] = (0.10, 0.05, 0.03, 0.02)
    icp_track_schedule_m: tuple[float, ...] = (0.05, 0.02)
    icp_cull_back_faces: bool = False
    icp_max_iteration: int = 30
    icp_relative_fitness: float = 1e-6
    icp_relative_rmse: float = 1e-6
    lost_fitness: float = 0.5
    min_points: int = 20
    global_flip_check: bool = True

    def __post_init__(self) -> None:
        if self.voxel_m <= 0:
            raise ValueError(f"AlignConfig.voxel_m: expected a positive size in metres, got {self.voxel_m}")
        if not 3 <= self.ransac_n <= 8:
            raise ValueError(f"AlignConfig.ransac_n: expected 3..8, got {self.ransac_n}")
        if not 1 <= self.ransac_hypotheses <= 1 << 20:
            raise ValueError(f"AlignConfig.ransac_hypotheses: expected 1..{1 << 20}, got {self.ransac_hypotheses}")
        if not 1 <= self.feature_candidates <= 4:
            raise ValueError(f"AlignConfig.feature_candidates: expected 1..4, got {self.feature_candidates}")
        if not self.icp_refine_schedule_m or not self.icp_track_schedule_m:
            raise ValueError("AlignConfig: the ICP schedules need at least one distance each")

    @property
    def normal_radius_m(self) -> float:
        return self.normal_radius_factor * self.voxel_m

    @property
    def feature_radius_m(self) -> float:
        return self.feature_radius_factor * self.voxel_m

    @property
    def min_separation_m(self) -> float:
        return self.min_separation_factor * self.voxel_m

    @property
    def max_correspondence_m(self) -> float:
        return self.max_correspondence_factor * self.voxel_m
