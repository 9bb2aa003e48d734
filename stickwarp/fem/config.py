"""Parameters of the co-rotational FEM bend (issue 6), with units and defaults.

The thesis (section 4.2) deforms the template with a co-rotational linear FEM (Müller & Gross 2004)
so that its shaft follows the fitted bend curve, but gives no material values; the defaults here give
a flex-85 stick (bending stiffness ``EI`` about 310 N m^2, as the issue states).
"""

from __future__ import annotations

import dataclasses

__all__ = ["FemConfig", "FLEX85_BENDING_STIFFNESS_NM2", "RECOMMENDED_STICK_RESOLUTION"]

#: Bending stiffness EI of a flex-85 shaft (N m^2).
FLEX85_BENDING_STIFFNESS_NM2 = 310.0

#: The coarsest parametric-stick resolution (``stickwarp.template.StickResolution`` fields) that
#: passes the fit check with margin: ~7.1k tets. Bending the template to the generator's true
#: centrelines (tests/fem/test_fit.py: slap shot, frames 0, 4, 6, 8, 9, up to 28 deg between the
#: A and C frames; 2 outer iterations, converged: 1 moves these by 0.1 mm at most) gives the
#: worst vertex RMS and the worst marker-angle error
#: against the truth (limits 2 mm, 0.3 deg):
#:
#: ==========================================  =====  ===========================  ==============
#: width, depth cells; shaft, blade stations   tets   slap seed 0                  slap seed 1
#: ==========================================  =====  ===========================  ==============
#: 4, 3; 40 mm, 15 mm ("coarse" preset)        4.8k   8.9 mm, 0.09 deg (fails)
#: 4, 3; 40 mm, 8 mm                           7.1k   9.3 mm, 0.08 deg (fails)
#: 4, 3; 25 mm, 10 mm                          7.3k   3.7 mm, 0.12 deg (fails)
#: 4, 3; 20 mm, 15 mm                          6.9k   2.1 mm, 0.18 deg (fails)
#: **4, 3; 15 mm, 30 mm** (this)               7.1k   0.97 mm, 0.10 deg            1.01 mm, 0.10 deg
#: 4, 3; 15 mm, 20 mm                          7.7k   0.93 mm, 0.12 deg            0.98 mm, 0.11 deg
#: 4, 3; 15 mm, 15 mm                          8.4k   0.93 mm, 0.12 deg            0.99 mm, 0.11 deg
#: 4, 3; 12 mm, 8 mm                           12.1k  0.48 mm, 0.10 deg
#: 6, 3; 15 mm, 8 mm ("medium" preset)         16.0k  0.55 mm, 0.10 deg
#: TetGen of the shot's surface, quality 2.0   17.2k  0.30 mm, 0.05 deg
#: TetGen of the shot's surface, quality 1.5   25.9k  0.27 mm, 0.01 deg  (the pipeline's template)
#: ==========================================  =====  ===========================  ==============
#:
#: (The wrist shot's frames 0-9 bend less: 0.10 mm, 0.05 deg at 7.7k and 8.4k.) The station spacing
#: along the shaft decides it: the error is the blade's (a heel section turned by a fraction of a
#: degree moves the toe by millimetres); 15 mm passes with a 2x margin on the vertices and 3x on the
#: angles, 20 mm does not pass; the blade's spacing and the section's cells hardly matter. The
#: pipeline's template is TetGen's mesh of the shot's surface, whose size is set by TetGen's quality
#: bound (radius-edge 1.5: ~26k tets whatever ``template_resolution``; the presets' edge lengths do
#: not bind); a bound of 2.0 gives 17k tets at the same accuracy. (Before the two-level
#: preconditioner the "coarse" preset appeared to pass: the solves stopped early and the proximal
#: term held the blade near the kinematic warm start; converged, its equilibrium is 9 mm off.)
RECOMMENDED_STICK_RESOLUTION = dict(width_cells=4, depth_cells=3, corner_segments=2, shaft_segment_m=0.015,
                                    blade_segment_m=0.03)


@dataclasses.dataclass
class FemConfig:
    """Co-rotational FEM bend settings.

    Attributes:
        youngs_modulus_pa: Young's modulus E (Pa). ``None``: chosen from the mesh so that the shaft's
            bending stiffness about the template's x axis (bending in the y-z plane) is
            ``bending_stiffness_nm2`` (see :func:`stickwarp.fem.youngs_modulus_for_bending_stiffness`).
        bending_stiffness_nm2: target EI (N m^2) when ``youngs_modulus_pa`` is ``None``.
        poisson_ratio: Poisson ratio nu (-) of the (homogenised) composite shaft.
        constraint_stiffness_n_per_m: penalty stiffness k (N/m) of one centreline point constraint,
            ``k/2 |x(p) - target|^2``. A penalty keeps every linear system symmetric positive definite
            (plain CG applies; a saddle-point system would not) and tolerates targets that are not
            exactly reachable (a fitted curve of slightly wrong length): the shaft follows them up to
            ``force / k``, well under a micrometre at the default.
        constraint_spacing_m: spacing (m) of the constrained centreline points along the shaft.
        twist_constraint_spacing_m: spacing (m) of the twist constraints: an off-axis point of a
            section held, along the direction a twist would move it only, where the kinematic bend
            with the pose's twist puts it. The centreline leaves the twist about itself nearly free
            (exactly, for a straight curve); this mode spans the whole shaft and would otherwise
            cost Jacobi-CG hundreds of iterations per solve and drift from frame to frame.
        twist_constraint_stiffness_n_per_m: penalty stiffness (N/m) of one twist constraint.
        proximal_relative: weight of the proximal term ``alpha/2 |x - x_k|^2`` relative to each node's
            stiffness diagonal. It vanishes at the solution (no bias) but drags the soft modes: with
            the twist constraints the system is definite without it, and on the generator's slap
            shot (pipeline template, 30 frames) 1e-4 or even 1e-6 left the blade lagging 1-7 mm
            behind the equilibrium from frame to frame; with 0 (default) the solve follows it
            within micrometres.
        rigid_prealign: at the start of each step, move the warm start rigidly (weighted Kabsch of the
            constrained points onto their targets) before the FEM iterations. The equilibrium is
            rotation invariant, so this changes only the starting point; without it a frame-to-frame
            rigid motion of the stick (the swing) must be undone by the linearised iterations, which
            converge slowly for large rotations. Not differentiated (the converged solve does not
            depend on its starting point).
        rigid_prealign_regularisation: weight of the identity in the Kabsch fit (fixes the twist of a
            straight shaft at the warm start's).
        outer_iterations: co-rotational outer iterations per frame (rotations re-extracted each).
            Each frame starts from the last one's solution moved by the kinematic bend's change, so
            what one iteration leaves is taken up by the next frame's: on the slap shot (pipeline
            template, 30 frames at 275 fps, CG to 10 N) 1 iteration (default) ends within 4 um RMS
            of the converged equilibrium (2: 0.6 um, at 1.3x the CG iterations and twice the
            assembly),
            and on the fit check's jumps of up to four frames within 0.1 mm of 6 iterations.
        cg_max_iterations: CG iterations per outer iteration at most (CG stops earlier at the
            tolerance, on CUDA inside the graph). With the two-level preconditioner the generator's
            slap shot (pipeline template, 25.9k tets, 30 consecutive frames, warm start) takes
            25 CG iterations per frame on average (53 at most) and ends 0.27 mm / 0.008 deg from
            the truth; block Jacobi (and the proximal term) used the whole 3 x 300 and stayed
            0.6-1.8 mm from the equilibrium.
        preconditioner: ``"two_level"`` (block Jacobi plus a coarse correction on the rigid motions
            of slices across the shaft and the blade, :mod:`stickwarp.fem.precond`) or
            ``"jacobi"`` (3x3 block Jacobi alone).
        coarse_slice_m: thickness (m) of the two-level preconditioner's slices (at least the
            longest element edge, so that the coarse matrix stays block tridiagonal).
        coarse_refresh: ``"outer"``: rebuild the coarse matrix every outer iteration; ``"step"``:
            at the first outer iteration of each step only (the later ones reuse it).
        cg_tolerance: CG stops when ``|r| <= max(cg_tolerance * |b|, cg_absolute_tolerance_n)``.
        cg_absolute_tolerance_n: force residual norm (N) below which CG stops in any case. What a
            frame's solve leaves, the next frame's takes up (it starts from this solution), and the
            two-level preconditioner removes the soft modes' residual first: on the slap shot
            (pipeline template, 30 frames, 1 outer iteration) 10 N ends 4.1 um RMS from the
            converged equilibrium at 48 CG iterations per frame, 100 N (default) 4.9 um at 25,
            200 N 9 um at 19, 500 N 20 um at 13; on the wrist shot (seed 1, 40 frames) 10 N 4.3 um
            at 40, 100 N 4.8 um at 20, 300 N 13 um at 13.
        cg_check_every: where the residual test needs the host (CUDA outside a graph, i.e. the
            differentiable mode's solves; the ``"warp"`` CG on CPU), test it every this many
            iterations. Captured (``step`` on CUDA) the test is a conditional graph node; on CPU the
            fused CG reads its device-side condition every iteration (no copy).
        cg_solver: ``"fused"`` (default): the solver's own CG (:mod:`stickwarp.fem.cg`: three
            launches per iteration, block Jacobi folded into the update, float64 dot products,
            device-side convergence test, the same code on CPU and CUDA); ``"warp"``: the earlier
            path (Warp's ``cg`` on CUDA, ~14 graph nodes per iteration; a host CG on CPU), kept for
            an A/B comparison on the GPU.
        use_cuda_graph: capture ``step`` in one CUDA graph on CUDA devices.
    """

    youngs_modulus_pa: float | None = None
    bending_stiffness_nm2: float = FLEX85_BENDING_STIFFNESS_NM2
    poisson_ratio: float = 0.3
    constraint_stiffness_n_per_m: float = 3.0e6
    constraint_spacing_m: float = 0.02
    twist_constraint_spacing_m: float = 0.1
    twist_constraint_stiffness_n_per_m: float = 3.0e6
    proximal_relative: float = 0.0
    rigid_prealign: bool = True
    rigid_prealign_regularisation: float = 1.0e-3
    outer_iterations: int = 1
    cg_max_iterations: int = 300
    preconditioner: str = "two_level"
    coarse_slice_m: float = 0.02
    coarse_refresh: str = "outer"
    cg_tolerance: float = 1.0e-5
    cg_absolute_tolerance_n: float = 100.0
    cg_check_every: int = 10
    cg_solver: str = "fused"
    use_cuda_graph: bool = True

    def __post_init__(self) -> None:
        if self.youngs_modulus_pa is not None and self.youngs_modulus_pa <= 0:
            raise ValueError(f"youngs_modulus_pa must be positive, got {self.youngs_modulus_pa}")
        if not -1.0 < self.poisson_ratio < 0.5:
            raise ValueError(f"poisson_ratio must be in (-1, 0.5), got {self.poisson_ratio}")
        if self.preconditioner not in ("two_level", "jacobi"):
            raise ValueError(f"preconditioner: expected 'two_level' or 'jacobi', got {self.preconditioner!r}")
        if self.cg_solver not in ("fused", "warp"):
            raise ValueError(f"cg_solver: expected 'fused' or 'warp', got {self.cg_solver!r}")
        if self.coarse_refresh not in ("outer", "step"):
            raise ValueError(f"coarse_refresh: expected 'outer' or 'step', got {self.coarse_refresh!r}")
        if not self.coarse_slice_m > 0:
            raise ValueError(f"coarse_slice_m must be positive, got {self.coarse_slice_m}")
        if self.outer_iterations < 0 or self.cg_max_iterations < 1:
            raise ValueError("outer_iterations must be >= 0 and cg_max_iterations >= 1")
