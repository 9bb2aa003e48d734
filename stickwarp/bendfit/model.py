"""The shaft's centreline with piecewise-linear curvature: parameters, sampling, section frames.

The bending moment of a shaft loaded by the hands and the blade is piecewise linear in arc length,
and with it the curvature (Euler-Bernoulli). The centreline here is built from that:

- two curvature components ``kappa_1, kappa_2`` (1/m) about the first two axes of a base frame,
  each zero above the top knot ``s_t``, linear from there to the bottom knot ``s_b`` and linear
  again, with another slope, to the heel (and beyond: the blade load acts past the heel):
  ``kappa = a + b (s - s_r) + c max(0, s - s_b)`` (see :func:`curvature_integral`);
- their integrals ``w_i(s)`` (piecewise quadratic, exact) form the rotation vector
  ``w = (w_1, w_2, 0)`` of the section at ``s``; the tangent is ``Rot(w) e_z``. A planar bend in
  any plane through the shaft axis is exact (``w`` keeps one direction); a bend that leaves its
  plane is the first-order model;
- a rigid placement: the butt point ``p0`` (m) and a tilt ``(a_1, a_2)`` (rad) about the base
  frame's first two axes, of the section at a reference arc length mid-shaft (0.6 m); the base frame itself is fixed per fit (from the butt -> heel anchors on
  a cold start, from the previous frame's fit on a warm start);
- the centreline ``c(s) = p0 + integral of the tangent`` on a uniform table from the butt to the
  heel (trapezoidal rule; the tangent itself is exact at the samples).

Parameter vectors are ``(..., 14)``: :data:`P0` (3), :data:`TILT` (2), :data:`KAPPA_1` (3:
``a, b, c`` of the bend in the bend plane), :data:`KAPPA_2` (3: out of it), :data:`KNOTS` (2:
``s_t, s_b``, metres), :data:`PLANE` (1: the bend plane's angle ``beta`` about the shaft, radians:
the in-plane component turns sections about ``cos beta e1 + sin beta e2``). A planar fit holds
:data:`KAPPA_2` at zero.
Every function is a batched torch op (any device, differentiable).
"""

from __future__ import annotations

import torch

__all__ = [
    "N_PARAMS", "P0", "TILT", "KAPPA_1", "KAPPA_2", "KNOTS", "PLANE",
    "base_frame", "rotation_vector_matrix", "curvature_integral", "sample_centreline", "curvature",
    "transport_frames",
]

N_PARAMS = 14
P0 = slice(0, 3)
TILT = slice(3, 5)
KAPPA_1 = slice(5, 8)
KAPPA_2 = slice(8, 11)
KNOTS = slice(11, 13)
PLANE = slice(13, 14)


def base_frame(butt: torch.Tensor, heel: torch.Tensor) -> torch.Tensor:
    """A right-handed frame (3, 3), columns ``e1, e2, e3``, with ``e3`` along butt -> heel.

    ``e1`` is the world axis least aligned with the shaft made perpendicular to it (branch-free:
    a blend that never degenerates), so the frame is a smooth function of the anchors.
    """
    e3 = heel - butt
    e3 = e3 / e3.norm().clamp_min(1e-12)
    eye = torch.eye(3, dtype=e3.dtype, device=e3.device)
    # weight world axes by how perpendicular they are to e3; sum gives a vector far from e3
    w = (1.0 - e3 * e3)[:, None] * eye
    ref = w.sum(0) * torch.tensor([1.0, 0.5, 0.25], dtype=e3.dtype, device=e3.device)
    e1 = ref - (ref @ e3) * e3
    e1 = e1 / e1.norm().clamp_min(1e-12)
    e2 = torch.linalg.cross(e3, e1, dim=-1)
    return torch.stack([e1, e2, e3], dim=1)


def _skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(v[..., 0])
    return torch.stack([
        torch.stack([z, -v[..., 2], v[..., 1]], -1),
        torch.stack([v[..., 2], z, -v[..., 0]], -1),
        torch.stack([-v[..., 1], v[..., 0], z], -1),
    ], -2)


def rotation_vector_matrix(v: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of rotation vectors ``v`` (..., 3) radians (Rodrigues, smooth at 0)."""
    theta = v.norm(dim=-1)[..., None, None]
    K = _skew(v)
    a = torch.sinc(theta / torch.pi)
    b = 0.5 * torch.sinc(theta / (2.0 * torch.pi)) ** 2
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand(K.shape)
    return eye + a * K + b * (K @ K)


def curvature_integral(s: torch.Tensor, knots: torch.Tensor, kappa: torch.Tensor, reference_m: float) -> torch.Tensor:
    """``w(s) = integral of kappa from 0 to s`` for the piecewise-linear curvature (exact).

    ``kappa(s) = 0`` above the top knot ``s_t``, ``a + b (s - s_r) + c max(0, s - s_b)`` below it:
    ``a`` the curvature at ``s_r = reference_m``, ``b`` the slope, ``c`` the change of slope at
    the bottom knot ``s_b`` (a hinge: moving a knot moves the kink alone, which keeps the knots'
    unknowns apart from the curvature's).

    Args:
        s: (S,) arc lengths from the butt, metres.
        knots: (..., 2) ``s_t < s_b``, metres.
        kappa: (..., C, 3) ``(a [1/m], b [1/m^2], c [1/m^2])`` of C components.
        reference_m: ``s_r``, metres.

    Returns:
        (..., C, S) radians.
    """
    st = knots[..., 0, None, None]
    sb = knots[..., 1, None, None]
    a, b, c = kappa[..., 0, None], kappa[..., 1, None], kappa[..., 2, None]
    d = torch.maximum(s, st)
    hinge = (s - sb).clamp_min(0.0)
    return a * (d - st) + 0.5 * b * ((d - reference_m) ** 2 - (st - reference_m) ** 2) + 0.5 * c * hinge * hinge


def curvature(s: torch.Tensor, params: torch.Tensor, reference_m: float = 0.6) -> torch.Tensor:
    """Curvature components (..., 2, S), 1/m, in and out of the bend plane, at arc lengths ``s``
    (S,) of parameters (..., 14)."""
    knots = params[..., KNOTS]
    st, sb = knots[..., 0, None, None], knots[..., 1, None, None]
    k = torch.stack([params[..., KAPPA_1], params[..., KAPPA_2]], -2)
    a, b, c = k[..., 0, None], k[..., 1, None], k[..., 2, None]
    kap = a + b * (s - reference_m) + c * (s - sb).clamp_min(0.0)
    return torch.where(s < st, torch.zeros_like(kap), kap)


def sample_centreline(params: torch.Tensor, frame: torch.Tensor, s: torch.Tensor, length_m: float,
                      reference_m: float = 0.6) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centreline, tangents and section rotations on a uniform arc-length table.

    Args:
        params: (..., 14) parameters (see the module docstring).
        frame: (3, 3) base frame, columns ``e1, e2, e3`` (world).
        s: (S,) uniform arc lengths from 0 (the butt), metres.
        length_m: the heel's arc length, metres.
        reference_m: the arc length whose section the tilt places: the section at ``s`` is
            ``Rot(tilt) frame Rot(w(s) - w(reference_m))``. Mid-shaft, among the data: a curvature
            that differs from the truth where there are no data (above the top hand, under the
            gloves) then changes no section there (measured from the butt, the offset it adds to
            ``w`` would turn the bend's plane about the shaft, which the two tilt angles cannot
            undo).

    Returns:
        ``(points (..., S, 3) m, tangents (..., S, 3) unit, base (..., 3, 3))`` where ``base`` is
        ``Rot(tilt) frame`` (world).
    """
    k = torch.stack([params[..., KAPPA_1], params[..., KAPPA_2]], -2)
    ref = torch.full((1,), float(reference_m), dtype=s.dtype, device=s.device)
    w = curvature_integral(torch.cat([s, ref]), params[..., KNOTS], k, reference_m)  # (..., 2, S + 1)
    w = w[..., :-1] - w[..., -1:]  # the tilt places the section at reference_m
    beta = params[..., 13, None]
    cb, sb = torch.cos(beta), torch.sin(beta)
    w1 = cb * w[..., 0, :] - sb * w[..., 1, :]
    w2 = sb * w[..., 0, :] + cb * w[..., 1, :]
    phi = torch.sqrt(w1 * w1 + w2 * w2)
    sc = torch.sinc(phi / torch.pi)
    local = torch.stack([w2 * sc, -w1 * sc, torch.cos(phi)], -1)  # Rot((w1, w2, 0)) e_z
    tilt = params[..., TILT]
    v = tilt[..., 0, None] * frame[:, 0] + tilt[..., 1, None] * frame[:, 1]
    base = rotation_vector_matrix(v) @ frame
    tangents = local @ base.transpose(-1, -2)
    ds = s[1] - s[0]
    steps = 0.5 * ds * (tangents[..., 1:, :] + tangents[..., :-1, :])
    points = torch.cat([torch.zeros_like(steps[..., :1, :]), torch.cumsum(steps, -2)], -2) + params[..., None, P0]
    return points, tangents, base


def transport_frames(tangents: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
    """Section frames by parallel transport (rotation-minimising) along sampled tangents.

    Args:
        tangents: (S, 3) unit tangents at consecutive samples.
        start: (3, 3) the first section's rotation (template -> world), its third column should be
            ``tangents[0]`` (it is rotated onto it, minimally, first).

    Returns:
        (S, 3, 3) rotations; each maps the previous one by the minimal rotation between tangents.
        For a planar curve this is the plane-section kinematics of a bent beam.
    """
    def minimal(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:  # rotation taking unit a to unit b
        axis = torch.linalg.cross(a, b, dim=-1)
        sin = axis.norm(dim=-1)
        cos = (a * b).sum(-1)
        angle = torch.atan2(sin, cos)
        v = axis / sin.clamp_min(1e-30)[..., None] * angle[..., None]
        return rotation_vector_matrix(v)

    first = minimal(start[:, 2], tangents[0]) @ start
    steps = minimal(tangents[:-1], tangents[1:])  # (S-1, 3, 3)
    # out[k] = steps[k-1] ... steps[0] first: an inclusive scan of the matrix products in
    # ceil(log2 S) batched steps (Hillis-Steele) instead of S-1 dependent 3x3 products (the
    # pipeline's skinning calls this three times a frame with S = 257; on a GPU every product was
    # a launch). The products are grouped differently from the sequential loop: the frames agree
    # with it to ~1e-15 (tests/bendfit: transport_frames against the loop).
    out = torch.cat([first[None], steps])
    shift = 1
    while shift < out.shape[0]:
        out = torch.cat([out[:shift], out[shift:] @ out[:-shift]])
        shift *= 2
    return out
