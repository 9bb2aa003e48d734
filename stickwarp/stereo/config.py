"""Tuning of the open stereo reconstruction (rectification + OpenCV semi-global matching).

The thesis reconstructed each frame's cloud with Agisoft PhotoScan; this stage does it with OpenCV
so that a shot needs no clouds from elsewhere. Defaults are for the thesis set-up (section 4.1):
two 672x608 cameras, f = 820 px, about 1 m apart, 3.4 m from the shot, and a scene from the ice
just below the image (2.4 m) to the background (7.7 m on the generated shots).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["StereoConfig", "SGBM_MODES"]

SGBM_MODES = ("sgbm", "sgbm_3way", "hh", "hh4")


@dataclass(frozen=True)
class StereoConfig:
    """Parameters of :mod:`stickwarp.stereo` (``[stereo]`` in a pipeline config file).

    Attributes:
        enabled: reconstruct the frames whose ``clouds/NNNNNN.ply`` is missing (the spec's
            "a frame whose file is missing is reconstructed"); off, such frames fail ``no_cloud``.
        min_depth_m, max_depth_m: the scene's depth range along the rectified optical axis, metres.
            They set the disparity search, ``f b / max_depth_m .. f b / min_depth_m`` (pixels): on
            the generated thesis set-up the ice at the image's bottom edge is 2.4 m away and the
            wall 6.9-7.7 m, i.e. 107-342 px at f = 820 px, b = 1 m; the defaults leave a margin
            (103-373 px, 272 disparities searched). Points outside the range are dropped.
        block_size_px: SGBM's matched block (odd). Measured on generated slap seed 0 (frames 0, 5,
            10, 15, 19, left-right check on, edge filter off): 3 px kept 2.2 % of the stick's points more than
            3 cm off its surface and 1.3 % of the ice's more than 5 cm off its plane, 5 px 2.9 % and
            1.7 % (the shaft is 6-8 px wide at 3.4 m; a larger block fattens it with the background).
        p1_per_px2, p2_per_px2: the smoothness penalties per channel and block pixel (OpenCV's
            ``P1 = p1 * channels * block^2``, ``P2`` likewise; its sample's 8 and 32). P1 pays for a
            disparity change of one pixel between neighbours (slanted ice and wall), P2 for a jump
            (the stick's silhouette); P2 at 96 spread the background over the stick (9.5 % of its
            points off by 3 cm).
        uniqueness_pct: the best match's cost must beat the second best by this margin, per cent
            (OpenCV suggests 5-15); rejects matches on untextured patches.
        speckle_window_px: connected regions of consistent disparity smaller than this many pixels
            are removed as speckles (0: off). The shaft's strip is thousands of pixels; stray
            mismatched blobs are tens.
        speckle_range_px: the largest disparity step inside one such region, pixels.
        lr_max_diff_px: left-right consistency check: the right image is matched too (the mirrored
            pair) and a disparity whose right-to-left match differs by more than this many pixels
            is dropped; negative: off (figures without the edge filter). It removes occlusion borders (a background pixel beside the
            shaft that the right camera does not see): stick points off by 3 cm 5.3 % -> 2.2 %, ice
            1.5 % -> 1.3 %, for twice the matching time. (OpenCV's own ``disp12MaxDiff`` changed
            nothing in OpenCV 5.1's SGBM and 3-way modes at 0 or 1 px, so it is left off.)
        edge_band_px, edge_jump_px: a pixel whose disparity exceeds the lowest within
            ``edge_band_px`` pixels (a square window) by more than ``edge_jump_px`` pixels is dropped
            (0: off): the near side of every depth step, where block matching spreads the near
            object's disparity over the background beside its silhouette (2-4 px on the shaft's,
            arms' and torso's far sides on the generated shots). On slap seed 0 (20 frames, given
            clouds: 14 ok, angle RMS 1.66 / 1.88 deg) the pipeline had 4 frames ok and 3.67 / 5.74
            deg RMS without it, 7 and 2.65 / 3.24 with 3 px / 3 px, 9 and 4.17 / 5.30 with a jump of
            1.5 px (which also drops most of the slanted near ice); the same band along the rows only
            (1.5 px) had 2 ok. With 3 / 3 px the ice's far points fell from 1.3 to 1.1 %, the wall's
            from 2.9 to 2.3 % and the stick's from 2.7 to 2.1 % (frames 0, 5, 10, 15, 19).
        pre_filter_cap: clipping of the x-derivative prefilter (OpenCV's ``preFilterCap``).
        mode: ``sgbm_3way`` (OpenCV's 3-way parallel variant), ``sgbm`` (5 paths), ``hh`` (the
            full 8-path Hirschmuller algorithm, most memory) or ``hh4``. On the generated shot
            ``sgbm`` was 2-3 times slower than ``sgbm_3way`` and its ice plane noisier (7.5 against
            4.4 mm RMS within 5 cm); ``hh4`` took 3 times as long for 0.5 % fewer wall mismatches.
        colour_matching: match the colour images (3 channels) instead of grey: on the generated
            shot the ice plane's RMS fell from 4.0 to 3.6 mm and the stick's far points from 2.2 to
            1.8 %, for about 15 % more time; off by default (the time).
        max_points: at most this many points per frame (a deterministic random subsample of the
            valid pixels; the given clouds of a shot have 100k).
        min_points: a frame reconstructed with fewer valid points fails ``no_cloud`` (the
            matching found almost nothing: wrong calibration, blank images).
        seed: seed of the subsampling (the same frame gives the same cloud).
    """

    enabled: bool = True
    min_depth_m: float = 2.2
    max_depth_m: float = 8.0
    block_size_px: int = 3
    p1_per_px2: float = 8.0
    p2_per_px2: float = 32.0
    uniqueness_pct: int = 10
    speckle_window_px: int = 100
    speckle_range_px: int = 2
    lr_max_diff_px: int = 1
    pre_filter_cap: int = 63
    edge_band_px: int = 3
    edge_jump_px: float = 3.0
    mode: Literal["sgbm", "sgbm_3way", "hh", "hh4"] = "sgbm_3way"
    colour_matching: bool = False
    max_points: int = 100_000
    min_points: int = 1000
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 < self.min_depth_m < self.max_depth_m:
            raise ValueError(f"min_depth_m, max_depth_m: expected 0 < min < max, got {self.min_depth_m}, {self.max_depth_m}")
        if self.block_size_px < 1 or self.block_size_px % 2 == 0 or self.block_size_px > 21:
            raise ValueError(f"block_size_px: expected an odd number 1..21, got {self.block_size_px}")
        if not 0 <= self.p1_per_px2 < self.p2_per_px2:
            raise ValueError(f"p1_per_px2, p2_per_px2: expected 0 <= p1 < p2, got {self.p1_per_px2}, {self.p2_per_px2}")
        if not 0 <= self.uniqueness_pct <= 100:
            raise ValueError(f"uniqueness_pct: expected 0..100, got {self.uniqueness_pct}")
        if self.speckle_window_px < 0 or self.speckle_range_px < 0:
            raise ValueError("speckle_window_px, speckle_range_px: expected >= 0")
        if self.edge_band_px < 0 or not self.edge_jump_px > 0:
            raise ValueError(f"edge_band_px >= 0 and edge_jump_px > 0 expected, got {self.edge_band_px}, {self.edge_jump_px}")
        if not 1 <= self.pre_filter_cap <= 63:
            raise ValueError(f"pre_filter_cap: expected 1..63, got {self.pre_filter_cap}")
        if self.mode not in SGBM_MODES:
            raise ValueError(f"mode: expected one of {SGBM_MODES}, got {self.mode!r}")
        if self.max_points < 1 or self.min_points < 0:
            raise ValueError(f"max_points >= 1 and min_points >= 0 expected, got {self.max_points}, {self.min_points}")
