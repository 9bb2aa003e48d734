"""Parameters of the physically based bend fit (issue 8), with units in the names."""

from __future__ import annotations

import dataclasses

__all__ = ["BendFitConfig", "BEND_MODES"]

#: ``physical``: the piecewise-linear-curvature centreline (default); ``thesis``: the robust
#: quadratic of :mod:`stickwarp.curve` (thesis 4.4.3), kept to reproduce the thesis.
BEND_MODES = ("physical", "thesis")


@dataclasses.dataclass(frozen=True)
class BendFitConfig:
    """The centreline with piecewise-linear curvature, fitted robustly to the shaft's skeleton.

    The shaft carries bending moment, hence curvature, that is piecewise linear in arc length
    between the loads (top hand, bottom hand, blade): zero above the top hand, linear to the bottom
    hand, linear again to the heel (the blade load acts beyond it). Three-point bending has zero
    curvature at the top hand and the peak at the bottom hand; a cantilever falls linearly from the
    top hand. Both are exact in this model. Each of the two bending components (across the shaft
    and across the blade face) has its own three knot values; the knots' arc lengths are shared.

    Attributes:
        mode: :data:`BEND_MODES`; ``thesis`` makes :class:`stickwarp.bendfit.BendFitStage` run the
            quadratic (:class:`stickwarp.curve.CurveStage`).
        shaft_length_m: butt to heel along the rest shaft (``None``: from the template given to
            the stage, else 1.45, the default stick's).
        top_knot_m: start and range (lo, hi) of the top knot (top hand: curvature is zero above it),
            metres from the butt. The generator's hands: 0.03-0.10 m.
        bottom_knot_m: start and range of the bottom knot (bottom hand, the fulcrum), metres. The
            generator: 0.45-0.70 m.
        knot_prior_m: standard deviation of a weak prior pulling the knots to their starts, metres
            (keeps an unidentified knot - a cantilever's bottom knot, a three-point's top knot - from
            wandering; data that locate the knot override it).
        planar: one bend plane (its angle about the shaft an unknown; the out-of-plane curvature
            held at zero). A quadratic space curve - the thesis's - is planar too. Off, both
            components are free (8 curvature unknowns instead of 4): noise then reads as bend
            (a straight shaft fitted to 2 mm skeleton noise read 1-3 deg).
        plane_iterations: iterations with both components free before the fit turns planar (the
            plane is found as the direction of their net turn).
        knot_candidates: the bottom knot's grid over its range: every candidate is fitted with the
            knot held (one batch), the best one's knot is refined by a parabola through the
            robust costs, then all unknowns together. The cost has several minima in the knot
            (a wrong knot trades against the slopes), so a Gauss-Newton start from one place
            does not find the right one.
        iterations: Gauss-Newton (Levenberg-Marquardt) iterations per candidate from a cold
            start, with robust reweighting each iteration.
        warm_iterations: the same when warm-started from the previous frame's fit.
        refine_iterations: iterations of the best candidate with every unknown free.
        reference_m: arc length of the section the tilt places (see
            :func:`stickwarp.bendfit.model.sample_centreline`), metres.
        damping: Levenberg-Marquardt damping, relative to the normal matrix's diagonal.
        tukey_c: Tukey's constant in units of the robust scale (4.685: 95 % efficiency).
        min_scale_m: floor of the robust scale (1.4826 x median residual), metres.
        robust_start: iterations of a cold start with least squares instead of Tukey weights (a
            straight start is far from a bent shaft: Tukey would cut the shaft's ends).
        robust_start_warm: the same for a warm start (the bend changes by several degrees from
            frame to frame during the loading and the release).
        gauge_weight: weight of the residual that puts the curve's s = 0 at the butt anchor's foot
            point (along the tangent), in polyline points' worth.
        energy_weight_m: weight of the elastic energy ``integral of |kappa|^2 ds`` (1/m) against the
            point residuals in units of their robust scale (a MAP prior: the energy's weight in
            squared metres is this times the scale squared, so exact data are barely regularised),
            metres. 16 m is 1e-4 m^3 at a 2.5 mm scale: on the generated three-point shots 0.47
            deg RMS per frame instead of 0.49, peak error -0.20 instead of -0.11 deg; ten times
            more shrinks the peak by 0.7 deg.
        sign_weight: weight of one-sided residuals that keep the in-plane curvature >= 0 at the knots
            and the heel (planar fits: between the hands and the blade the bending moment keeps its
            sign), m^2 per (1/m)^2. On the generated three-point shots it took the per-frame RMS from
            0.92 to 0.63 deg (noise read as a bend of either sign along a straight shaft).
        samples: samples of the centreline table from the butt to the heel (trapezoidal
            integration of the tangent, linear interpolation between samples).
        min_bins: fewer polyline points (or inliers) than this: no curve (``ok`` = 0).
        fd_step: finite-difference step of the Jacobian, in parameter units (m, rad, 1/m).
        warm_start: start each frame from the previous frame's fit when that was ok (moved rigidly
            with the anchors), with ``warm_iterations`` per candidate. Off by default: on the
            generated shots (10 seeds, three-point) the warm start read 0.57 deg RMS per frame
            against 0.49 from the straight start (the bend changes by up to 8 deg a frame during
            loading and release; the stale curvature then leads Tukey's weights astray). Either
            start is a fixed schedule of kernel launches (``warp`` backend: 174 launches a frame
            cold, 134 warm on CUDA; 208 / 160 on CPU), captured once per kind of start.
        max_step_m: a step moving the curve by more than this (sup over the samples) is scaled down.
    """

    mode: str = "physical"
    shaft_length_m: float | None = None
    top_knot_m: tuple[float, float, float] = (0.06, 0.0, 0.15)
    bottom_knot_m: tuple[float, float, float] = (0.575, 0.35, 0.85)
    knot_prior_m: float = 0.15
    planar: bool = True
    plane_iterations: int = 1
    knot_candidates: int = 11
    iterations: int = 8
    warm_iterations: int = 4
    refine_iterations: int = 8
    reference_m: float = 0.6
    damping: float = 1.0e-3
    tukey_c: float = 4.685
    min_scale_m: float = 1.0e-3
    robust_start: int = 3
    robust_start_warm: int = 2
    gauge_weight: float = 100.0
    samples: int = 193
    energy_weight_m: float = 16.0
    sign_weight: float = 1.0
    min_bins: int = 8
    fd_step: float = 1.0e-5
    warm_start: bool = False
    max_step_m: float = 0.05

    def __post_init__(self) -> None:
        if self.mode not in BEND_MODES:
            raise ValueError(f"mode: expected one of {BEND_MODES}, got {self.mode!r}")
        for name in ("top_knot_m", "bottom_knot_m"):
            start, lo, hi = getattr(self, name)
            if not lo <= start <= hi:
                raise ValueError(f"{name}: expected (start, lo, hi) with lo <= start <= hi, got {getattr(self, name)}")
        if self.top_knot_m[2] >= self.bottom_knot_m[1]:
            raise ValueError("top_knot_m and bottom_knot_m: the top knot's range must end before the bottom knot's starts")
        if self.iterations < 1 or self.warm_iterations < 1:
            raise ValueError("iterations and warm_iterations: expected at least 1")
        if self.tukey_c <= 0 or self.min_scale_m <= 0 or self.knot_prior_m <= 0:
            raise ValueError("tukey_c, min_scale_m and knot_prior_m: expected positive values")
        if self.samples < 16:
            raise ValueError(f"samples: expected at least 16, got {self.samples}")
        if self.min_bins < 6:
            raise ValueError(f"min_bins: expected at least 6, got {self.min_bins}")
