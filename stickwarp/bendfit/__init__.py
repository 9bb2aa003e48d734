"""The bend fit (issue 8): a centreline with piecewise-linear curvature, as the hands and the blade
load the shaft (three-point bending, cantilever), fitted robustly to the shaft's skeleton; the
thesis's quadratic (:mod:`stickwarp.curve`) stays available as the ``thesis`` mode."""

from stickwarp.bendfit.config import BEND_MODES, BendFitConfig
from stickwarp.bendfit.fit import QUALITY_FIELDS, PhysicalBendCurve, PhysicalBendFitter, fit_physical_bend
from stickwarp.bendfit.markers import curve_bend_angles_deg, curve_marker_points
from stickwarp.bendfit.solver import BendFitSolver
from stickwarp.bendfit.stage import BENDFIT_QUALITY_KEYS, BendFitStage

__all__ = ["BEND_MODES", "BendFitConfig", "PhysicalBendCurve", "PhysicalBendFitter", "fit_physical_bend", "QUALITY_FIELDS",
           "curve_bend_angles_deg", "curve_marker_points", "BendFitStage", "BENDFIT_QUALITY_KEYS", "BendFitSolver"]
