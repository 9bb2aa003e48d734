"""Co-rotational FEM bend of the template to the bend curve (issue 6).

``FemSolver``: the generic solver (tet mesh + embedded point constraints), ``step(targets)`` per
frame, ``solve_with_tape`` / ``fem_bend_torch`` differentiable. ``TemplateBender``: the stage object
(the template's shaft centreline constrained to a bend curve, twist from the pose, surface out).
"""
from stickwarp.fem.config import FLEX85_BENDING_STIFFNESS_NM2, RECOMMENDED_STICK_RESOLUTION, FemConfig
from stickwarp.fem.fit import TemplateBender, planar_bend_curve, resample_curve, shaft_arc_lengths
from stickwarp.fem.mesh import box_beam, locate_points, section_second_moment, youngs_modulus_for_bending_stiffness
from stickwarp.fem.solver import FemSolver, fem_bend_torch

__all__ = ["FemConfig", "FLEX85_BENDING_STIFFNESS_NM2", "RECOMMENDED_STICK_RESOLUTION", "FemSolver", "fem_bend_torch", "TemplateBender",
           "planar_bend_curve", "resample_curve", "shaft_arc_lengths", "box_beam", "locate_points",
           "section_second_moment", "youngs_modulus_for_bending_stiffness"]
