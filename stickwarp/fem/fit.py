"""Bending the template to a bend curve: from a curve to point constraints, and the stage object.

A bend curve is given as samples ``(M, 3)`` ordered from the butt, in the frame of the template's
current pose (world). It becomes the constraint as follows: the template's straight shaft centreline
(butt to heel) carries ``S`` constrained points at arc lengths ``s_i`` (``constraint_spacing_m``
apart, embedded in the tets once); their targets are the curve at the same arc lengths measured
along the curve from its first sample (arc length is preserved in bending, so the shaft is not
stretched). Points beyond the curve's end get zero stiffness (the shaft is free there).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import warp as wp

from stickwarp.fem.config import FemConfig
from stickwarp.fem.mesh import locate_points, youngs_modulus_for_bending_stiffness
from stickwarp.fem.solver import FemSolver
from stickwarp.kernels import fem as K

__all__ = ["shaft_arc_lengths", "resample_curve", "planar_bend_curve", "TemplateBender"]


def shaft_arc_lengths(shaft_length_m: float, spacing_m: float, *, margin_m: float = 0.0) -> np.ndarray:
    """(S,) arc lengths (m) of the constrained centreline points, from ``margin_m`` to
    ``shaft_length_m - margin_m`` at about ``spacing_m`` spacing (both ends included)."""
    span = shaft_length_m - 2.0 * margin_m
    n = max(2, int(round(span / spacing_m)) + 1)
    return np.linspace(margin_m, shaft_length_m - margin_m, n)


def resample_curve(curve: torch.Tensor, arc_lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A polyline resampled at arc lengths measured from its first point (differentiable in ``curve``).

    Args:
        curve: (M, 3) curve samples (m), ordered from the butt.
        arc_lengths: (S,) arc lengths (m).

    Returns:
        ``(points (S, 3), valid (S,) bool)``; points past the curve's end are extrapolated along
        the last segment and flagged invalid.
    """
    if curve.ndim != 2 or curve.shape[1] != 3 or curve.shape[0] < 2:
        raise ValueError(f"curve: expected shape (M >= 2, 3), got {tuple(curve.shape)}")
    seg = torch.linalg.norm(curve[1:] - curve[:-1], dim=1)
    cum = torch.cat([seg.new_zeros(1), torch.cumsum(seg, 0)])
    s = arc_lengths.to(curve.dtype)
    idx = torch.clamp(torch.searchsorted(cum.detach(), s.detach(), right=True) - 1, 0, len(seg) - 1)
    t = (s - cum[idx]) / torch.clamp(seg[idx], min=1e-12)
    points = curve[idx] + t[:, None] * (curve[idx + 1] - curve[idx])
    valid = s <= cum[-1] + 1e-9
    return points, valid


def planar_bend_curve(params: torch.Tensor, arc_lengths: torch.Tensor, *, samples: int = 257) -> torch.Tensor:
    """A bend curve in the template's y-z plane with curvature ``kappa(s) = a + b s`` (1/m).

    The shaft leaves the butt (origin) along +z; its tangent angle is ``phi(s) = a s + b s^2 / 2``
    and the curve bends towards +y for positive curvature. A cantilever loaded at the heel has
    ``kappa(s) = P (L - s) / EI``, i.e. ``a = P L / EI``, ``b = -P / EI``.

    Args:
        params: (2,) ``(a [1/m], b [1/m^2])``.
        arc_lengths: (S,) arc lengths (m) at which to return the curve.
        samples: integration samples over ``[0, max(arc_lengths)]``.

    Returns:
        (S, 3) points (m), differentiable in ``params``.
    """
    s_max = float(arc_lengths.max())
    s = torch.linspace(0.0, s_max, samples, dtype=params.dtype, device=params.device)
    phi = params[0] * s + 0.5 * params[1] * s * s
    ds = s[1] - s[0]
    dy = 0.5 * (torch.sin(phi[1:]) + torch.sin(phi[:-1])) * ds
    dz = 0.5 * (torch.cos(phi[1:]) + torch.cos(phi[:-1])) * ds
    y = torch.cat([phi.new_zeros(1), torch.cumsum(dy, 0)])
    z = torch.cat([phi.new_zeros(1), torch.cumsum(dz, 0)])
    curve = torch.stack([torch.zeros_like(y), y, z], dim=1)
    points, _ = resample_curve(curve, arc_lengths.to(params.device))
    return points


class TemplateBender:
    """The FEM stage: bends a tetrahedral template so that its shaft follows a bend curve.

    Args:
        template: an object with ``tet_vertices (Vt, 3)``, ``tets (T, 4)``, ``butt (3,)``,
            ``heel (3,)`` and ``surface_embedding`` (``tet (Vs,)``, ``bary (Vs, 4)``), like
            ``stickwarp.template.StickTemplate``.
        config: :class:`FemConfig`.
        device: ``"cpu"`` or ``"cuda:N"``.
        requires_grad: build the solver for :func:`stickwarp.fem.fem_bend_torch`.
        predictor: start each frame's FEM iterations from the kinematic bend of the template along
            the curve (plane sections, twist from the pose) instead of the previous frame's shape.
            The FEM's equilibrium does not depend on its start; the start decides how many CG
            iterations reach it (a large bend from a straight start needs thousands).

    Attributes:
        solver: the :class:`FemSolver`.
        arc_lengths: (S,) torch float32 arc lengths (m) of the constrained centreline points.
        surface: (Vs,) vec3 surface vertices after the last :meth:`bend` (m).
    """

    def __init__(self, template, config: FemConfig | None = None, device: str = "cpu", *,
                 requires_grad: bool = False, predictor: bool = True) -> None:
        cfg = config or FemConfig()
        self.predictor = predictor
        X = np.asarray(template.tet_vertices, dtype=np.float64)
        butt = np.asarray(template.butt, dtype=np.float64).reshape(3)
        heel = np.asarray(template.heel, dtype=np.float64).reshape(3)
        axis = heel - butt
        length = float(np.linalg.norm(axis))
        axis /= length
        if cfg.youngs_modulus_pa is None:
            # EI of the straight, untapered part of the shaft (the blade and the taper left out)
            E = youngs_modulus_for_bending_stiffness(X, template.tets, cfg.bending_stiffness_nm2,
                                                     z_range=(butt[2] + 0.1 * length, butt[2] + 0.6 * length))
            cfg = dataclasses.replace(cfg, youngs_modulus_pa=E)
        self.config = cfg
        s = shaft_arc_lengths(length, cfg.constraint_spacing_m)
        rest_points = butt[None, :] + s[:, None] * axis[None, :]
        # twist constraints: points half-way to the section's side (x), held along the twist direction
        rel0 = X - butt
        arc0 = rel0 @ axis
        shaft = (arc0 > 0.2 * length) & (arc0 < 0.7 * length)
        half_width = float(np.abs(rel0[shaft, 0]).max())
        s_twist = shaft_arc_lengths(length, cfg.twist_constraint_spacing_m, margin_m=cfg.twist_constraint_spacing_m / 2)
        twist_offset = np.array([0.5 * half_width, 0.0, 0.0])
        twist_points = butt[None, :] + s_twist[:, None] * axis[None, :] + twist_offset
        self.num_curve_constraints = len(s)
        k = np.concatenate([np.full(len(s), cfg.constraint_stiffness_n_per_m),
                            np.full(len(s_twist), cfg.twist_constraint_stiffness_n_per_m)])
        self.solver = FemSolver(X, template.tets, np.concatenate([rest_points, twist_points]), config=cfg, device=device,
                                requires_grad=requires_grad, constraint_stiffness=k)
        self.device = self.solver.device
        n_c = len(s)
        self._twist_arc = wp.array(s_twist, dtype=float, device=self.device)
        self._twist_offset = wp.array(np.tile(twist_offset, (len(s_twist), 1)), dtype=wp.vec3, device=self.device)
        self._curve_targets = self.solver.targets[:n_c]
        self._twist_targets = self.solver.targets[n_c:]
        self._twist_proj = self.solver.constraint_projection[n_c:]
        self._twist_k = torch.tensor(s_twist <= length, dtype=torch.float32, device=str(self.device))
        self.arc_lengths = torch.tensor(s, dtype=torch.float32, device=str(self.device))
        emb = template.surface_embedding
        tet = np.asarray(emb.tet).astype(np.int64)
        self.surface_nodes = wp.array(np.asarray(template.tets)[tet].astype(np.int32), dtype=wp.vec4i, device=self.device)
        self.surface_bary = wp.array(np.asarray(emb.bary, dtype=np.float64), dtype=wp.vec4, device=self.device)
        self.surface = wp.zeros(len(tet), dtype=wp.vec3, device=self.device)
        # kinematic predictor: arc length and rest offset of every node (blade nodes ride the heel)
        rel = X - butt
        arc = rel @ axis
        mid = (arc > 0.2 * length) & (arc < 0.7 * length)
        radial = rel - arc[:, None] * axis
        half = float(np.linalg.norm(radial[mid], axis=1).max())
        blade = (arc > length) | (np.linalg.norm(radial, axis=1) > half + 1e-3)
        arc = np.where(blade, length, np.clip(arc, 0.0, length))
        # offsets in the template frame (the pose rotation maps them to world)
        self._node_arc = wp.array(arc, dtype=float, device=self.device)
        self._node_offset = wp.array(X - butt - arc[:, None] * axis, dtype=wp.vec3, device=self.device)
        self._curve_s0, self._curve_ds = float(s[0]), float(s[1] - s[0])
        self._butt = butt
        self._pose = wp.array([np.eye(3)], dtype=wp.mat33, device=self.device)
        self._pred = wp.zeros(len(X), dtype=wp.vec3d, device=self.device)
        self._pred_prev = wp.zeros(len(X), dtype=wp.vec3d, device=self.device)
        self._have_prev = False
        self._pose_np = np.eye(3)
        if abs(axis[2] - 1.0) > 1e-6:
            raise ValueError("TemplateBender: the template's shaft must run along +z from the butt")
        self._arc = wp.array(s, dtype=float, device=self.device)
        self._curve = None  # (M,) vec3: the last curve, where the graph reads it
        self._graph = None  # steady-state bend (curve constraints ... embedding) as one CUDA graph

    def reset(self, rotation: np.ndarray | None = None, translation: np.ndarray | None = None) -> None:
        """Warm start from the rest shape under the rigid pose ``x = R X + t`` (R (3, 3), t (3,) m)."""
        R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        t = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64)
        X = self.solver.rest.numpy().astype(np.float64)
        self.solver.reset(X @ R.T + t)
        self._set_pose(R)
        self._have_prev = False

    def _set_pose(self, R: np.ndarray) -> None:
        self._pose_np = np.asarray(R, dtype=np.float64)
        self._pose.assign(np.asarray([self._pose_np], dtype=np.float32))

    def set_pose_rotation(self, rotation: np.ndarray) -> None:
        """Sets the pose rotation (3, 3) from which the twist constraints and the kinematic predictor
        take the sections' roll, without moving anything (a re-based pose of the same shape)."""
        R = np.asarray(rotation, dtype=np.float64)
        if R.shape != (3, 3) or not np.isfinite(R).all():
            raise ValueError(f"set_pose_rotation: expected a finite (3, 3) rotation, got shape {R.shape}")
        self._set_pose(R)
        if self._have_prev:  # the last kinematic bend under the new rotation (the next one's change is from it)
            self._kinematic_bend(self._pred_prev)

    def move_rigidly(self, rotation: np.ndarray, translation: np.ndarray) -> None:
        """Moves the warm start rigidly, ``x <- R x + t`` (R (3, 3), t (3,) m): the frame-to-frame
        pose change found by ICP, which also fixes the twist about the shaft that the centreline
        cannot."""
        R = wp.mat33d(*np.asarray(rotation, dtype=np.float64).ravel())
        t = wp.vec3d(*np.asarray(translation, dtype=np.float64).ravel())
        for arr in (self.solver.x, self._pred_prev):
            wp.launch(K.fem_rigid_transform_kernel, dim=self.solver.num_nodes, device=self.device,
                      inputs=[arr, R, t], outputs=[arr])
        self._set_pose(np.asarray(rotation, dtype=np.float64) @ self._pose_np)

    def targets_from_curve(self, curve: torch.Tensor | np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(S, 3) targets and (S,) validity from a curve (M, 3) sampled from the butt (m)."""
        curve = torch.as_tensor(curve, dtype=torch.float32, device=str(self.device))
        return resample_curve(curve, self.arc_lengths)

    def bend(self, curve: torch.Tensor | np.ndarray) -> wp.array:
        """Bends the template to ``curve`` (M, 3) m, from the last frame's shape; returns :attr:`surface`.

        The curve's constraints (``resample_curve``'s points and validity, as stiffness), the twist
        constraints, the warm start, the FEM step and the embedding are kernels only; on CUDA, from
        the second frame after :meth:`reset` (the steady state), one CUDA graph (re-captured when
        the curve's sample count changes) after one copy of the curve."""
        curve = torch.as_tensor(curve, dtype=torch.float32, device=str(self.device))
        if curve.ndim != 2 or curve.shape[1] != 3 or curve.shape[0] < 2:
            raise ValueError(f"curve: expected shape (M >= 2, 3), got {tuple(curve.shape)}")
        if self._curve is None or self._curve.shape[0] != curve.shape[0]:
            self._curve = wp.zeros(curve.shape[0], dtype=wp.vec3, device=self.device)
            self._graph = None
        wp.copy(self._curve, wp.from_torch(curve.contiguous(), dtype=wp.vec3))
        steady = self._have_prev or not self.predictor
        if not (steady and self.solver._graph_ok):
            self._bend_body()
        elif self._graph is None:
            self._bend_body()  # this frame; it also loads the modules, so the capture records only
            with wp.ScopedCapture(device=self.device, force_module_load=False) as capture:
                self._bend_body()
            self._graph = capture.graph
        else:
            wp.capture_launch(self._graph)
        return self.surface

    def _bend_body(self) -> None:
        sol = self.solver
        n_c = self.num_curve_constraints
        cfg = self.config
        wp.launch(K.fem_curve_targets_kernel, dim=sol.num_constraints, device=self.device,
                  inputs=[self._curve, self._curve.shape[0], self._arc, n_c, self._twist_arc,
                          float(cfg.constraint_stiffness_n_per_m), float(cfg.twist_constraint_stiffness_n_per_m)],
                  outputs=[self._curve_targets, sol.constraint_stiffness])
        wp.launch(K.fem_twist_constraints_kernel, dim=len(self._twist_arc), device=self.device,
                  inputs=[self._twist_arc, self._twist_offset, self._curve_targets, self._curve_s0, self._curve_ds,
                          n_c, self._pose], outputs=[self._twist_targets, self._twist_proj])
        if self.predictor:
            self.predict()
        sol._step_body()
        self.embed(sol.x, self.surface)

    def predict(self) -> None:
        """Warm start: the first frame after :meth:`reset` starts from the kinematic bend along the
        curve (plane sections); later frames from the last solution plus the change of the
        kinematic bend since the last frame."""
        sol = self.solver
        self._kinematic_bend(self._pred if self._have_prev else sol.x)
        if self._have_prev:
            wp.launch(K.fem_shift_by_prediction_kernel, dim=sol.num_nodes, device=self.device,
                      inputs=[self._pred], outputs=[self._pred_prev, sol.x])
        else:
            wp.copy(self._pred_prev, sol.x)
            self._have_prev = True

    def _kinematic_bend(self, out: wp.array) -> None:
        """``out`` (V,) vec3d: every node on the current curve targets by plane sections, the
        sections' roll from the pose rotation."""
        wp.launch(K.fem_curve_predictor_kernel, dim=self.solver.num_nodes, device=self.device,
                  inputs=[self._node_arc, self._node_offset, self._curve_targets, self._curve_s0, self._curve_ds,
                          self.num_curve_constraints, self._pose], outputs=[out])

    def embed(self, x: wp.array, out: wp.array) -> None:
        """Surface vertices ``out`` (Vs,) from node positions ``x`` (V,)."""
        wp.launch(K.fem_embed_kernel, dim=len(out), device=self.device,
                  inputs=[x, self.surface_nodes, self.surface_bary], outputs=[out])

    def surface_torch(self, x: torch.Tensor) -> torch.Tensor:
        """Differentiable surface vertices (Vs, 3) from node positions ``x`` (V, 3) (torch)."""
        nodes = wp.to_torch(self.surface_nodes).long()
        bary = wp.to_torch(self.surface_bary)
        return (bary[..., None] * x[nodes]).sum(dim=1)
