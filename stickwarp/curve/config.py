"""Parameters of the robust quadratic bend curve (thesis 4.4.3, Figure 4.24), with units in the names."""

from __future__ import annotations

import dataclasses

__all__ = ["CurveConfig"]


@dataclasses.dataclass(frozen=True)
class CurveConfig:
    """The quadratic space curve fitted to the shaft's skeleton polyline.

    Attributes:
        degree: 2 (the thesis's quadratic) or 3. A quadratic cannot follow a cantilevered shaft near
            peak bend (curvature falling along the shaft): on the generator's beam at a 30-45 deg
            tangent turn its best fit to the *true* centreline is already 2.5-3.3 mm RMS off, and
            the robust fit then starts to reject the shaft's ends. A cubic's is ~0.3 mm. On the
            exact peak bend of a slap shot, sampled where the skeleton sees the shaft, the
            quadratic is 2.4-2.8 mm RMS off (cantilever), 1.8-2.4 mm (three-point bending): issue
            5's 2 mm curve figure is out of this model's reach at peak bend (the generated slap
            shots: 2.0-2.3 mm over frames 1-9, robust-weight settings move it < 0.1 mm); the
            physical fit (:mod:`stickwarp.bendfit`, the default curve stage) gives 1.4-1.7 mm on the
            same skeletons. A cubic is measured worse there (it wobbles with the skeleton's noise).
        iterations: reweighting iterations (Tukey biweight IRLS; the fit is re-solved once more
            with the last weights).
        newton_steps: Newton steps per iteration moving each polyline point's parameter to its foot
            point on the curve (the residual is the distance to the curve, not to a point at a
            fixed parameter).
        tukey_c: Tukey's constant, in units of the robust scale (4.685: 95 % efficiency on
            Gaussian residuals).
        min_scale_m: floor of the robust scale (1.4826 x median residual), metres; keeps
            well-fitting points from being cut by a scale that has shrunk to the noise-free limit.
        ransac_trials: quadratics through three polyline points (one from each third) tried for
            the robust start (0: start from least squares).
        ransac_threshold_m: residual cap of the start's MSAC score, metres.
        count_weights: weight each polyline point by its skeleton samples (the L1-medial samples
            gather in clumps; a lone sample between clumps is the least certain point).
        min_bins: fewer polyline points (or inliers) than this: no curve (``ok`` = 0).
        table_size: samples of the arc-length table s(u) used to evaluate the curve at arc lengths.
    """

    degree: int = 2
    iterations: int = 10
    newton_steps: int = 3
    tukey_c: float = 4.685
    min_scale_m: float = 2e-3
    ransac_trials: int = 64
    ransac_threshold_m: float = 0.01
    count_weights: bool = False
    min_bins: int = 8
    table_size: int = 129

    def __post_init__(self) -> None:
        if self.degree not in (2, 3):
            raise ValueError(f"degree: expected 2 (quadratic, thesis) or 3 (cubic), got {self.degree}")
        if self.iterations < 0 or self.newton_steps < 1:
            raise ValueError("iterations: expected >= 0; newton_steps: expected >= 1")
        if self.tukey_c <= 0 or self.min_scale_m <= 0:
            raise ValueError("tukey_c and min_scale_m: expected positive values")
        if self.min_bins < 3:
            raise ValueError(f"min_bins: a quadratic needs at least 3 points, got {self.min_bins}")
        if self.table_size < 3:
            raise ValueError(f"table_size: expected at least 3, got {self.table_size}")
