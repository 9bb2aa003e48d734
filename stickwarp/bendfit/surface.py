"""The bent template fitted to the cloud itself: pose and piecewise-linear bend from the surface.

The skeleton-and-curve route (thesis 4.4.3) reduces the stick's points to a centreline before the
bend is fitted, and what the reduction loses (glove points pulling the skeleton, the curve's start
following the pose where the top glove hides the shaft, a pose that slides along the shaft) comes
back as degrees. Here the bend model of :mod:`stickwarp.bendfit.model` - curvature piecewise
linear in arc length, two bending components, shared knots - bends the template's *surface*, and
its parameters and the rigid pose are fitted together to the cloud's points on the camera-facing
surface (issue 8, "fitting directly to the points").

Template frame (CONTRIBUTING): the shaft along +z from the butt (z = 0) to the heel (z = L). A
vertex at ``z`` with section offset ``o = (x, y, z - s)``, ``s = min(max(z, 0), L)``, goes to

    ``c(s) + Q(s) o``,  ``Q(s) = Rot((w_1(s), w_2(s), 0))``,  ``c(s) = integral_0^s Q(u) e_z du``

with ``w_i`` the exact integrals of the curvature components
(:func:`stickwarp.bendfit.model.curvature_integral`): plane sections stay plane, the blade (past
the heel) moves with the heel's section. Then the world pose ``x -> R x + t``. A planar bend is
exact; a bend leaving its plane is the first-order model, as in the curve fit.

Unknowns (14): the pose's increment (rotation vector about the template's world centroid, then a
translation, 6) and the bend (:data:`N_BEND`: ``a, b, c`` of each component, 6, and the knots
``s_t, s_b``, 2). The data term is a point-to-plane residual, Tukey-weighted, of one of two
pairings per pass: each camera-facing vertex with its nearest cloud point (``nearest``, with the
occluder rule of :func:`stickwarp.pipeline.refine.refine_visible`), or each cloud point with the
first hit of its camera ray on the bent surface (``raycast``, a ``wp.Mesh`` query in
``kernels/surface.py``: the depth noise lies along the ray, and a ray that misses the template or a
point in front of its hit - a glove, an arm - takes no part). Damped Gauss-Newton with Jacobians by
forward differences (the 15 evaluations in one batch), a fixed iteration count, weak priors on the
knots and the curvature (the bend out of the load's plane held tighter). The model, the ray pairing,
the Jacobian's posed vertices and the damped step run as Warp kernels (``kernels/surface.py``),
launched from buffers allocated once per fit; the same iterations as torch ops are the reference
(``use_kernels=False``; the tests compare the two) and what autograd records.

What limits it (generated slap seed 0, replayed on the pipeline's frames): from the true pose and
bend, angle RMS 0.45 / 0.50 deg with ray pairing on the motion-pruned cloud; from the curve route's
estimate it stops 3-5 deg off on near-straight frames whose true bend has the lower robust cost on
the stick's points - a basin, not the data; restarts from a straight or half bend converged worse.
In the pipeline (``run.surface_fit``) the fitted pose is noisy from frame to frame (4-10 deg on
near-straight frames), which makes tracking slip on some shots.

The cloud hardly sees the shaft above marker A (the top glove hides it), and there a cantilever's
curvature (largest at the top hand) and a three-point loading's (zero at the top hand) differ most:
the fit keeps its start's distribution of the bend. :func:`profile_start` gives a start of each
loading with the curve's turn. Their fits' robust costs hardly differ (the wrong loading's fit reads
loaded frames 2-4 deg off at a cost a few points from the right one's), but their axes under the top
glove do: :func:`glove_spread` measures how well each runs through the glove's middle, and the
pipeline keeps the lowest cost plus that spread's weight. A prior on the curvature at the blade's
load point (zero moment there, ``load_arc_m``) holds the lower shaft's slope, which the sparse
points there leave loose.

Functional core: :func:`deform_template` (the model), :func:`fit_to_vertices` (the model's
parameters of a given bent surface, e.g. the curve route's, as a start), :func:`glove_spread` (the
starts' tie-break), :func:`profile_start` and
:func:`scaled_start` (other starts), :func:`fit_surface_bend` (the fit to the cloud),
:func:`centreline` (for the FEM).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import warp as wp

from stickwarp.bendfit import model as M

__all__ = ["N_BEND", "SurfaceFit", "deform_template", "fit_to_vertices", "fit_surface_bend", "slide_search", "centreline",
           "glove_spread",
           "surface_normals", "hand_zones", "scaled_start", "profile_start", "profile_starts"]

#: bend parameters: ``kappa_1 (a, b, c)``, ``kappa_2 (a, b, c)``, ``(s_t, s_b)``; units 1/m, 1/m^2, m
N_BEND = 8
_KAPPA = slice(0, 6)
_KNOTS = slice(6, 8)


@dataclass
class SurfaceFit:
    """The fitted pose and bend (float64 tensors on the fit's device).

    Attributes:
        rotation: (3, 3) template -> world rotation of the butt's section.
        translation: (3,) metres.
        bend: (8,) bend parameters (:data:`N_BEND`), template frame.
        vertices: (V, 3) the bent, posed template surface, world metres.
        inliers: () number of pairs with a positive weight in the last iteration (vertices for
            ``nearest``, cloud points for ``raycast``).
        residual_rms_m: () weighted RMS of the inliers' point-to-plane residuals, metres.
        cost: () the robust cost of the result over the cropped cloud (``raycast`` association;
            NaN otherwise): Tukey's rho at the last cut-off in units of its ceiling, so every point
            off the surface adds 1.
    """

    rotation: torch.Tensor
    translation: torch.Tensor
    bend: torch.Tensor
    vertices: torch.Tensor
    inliers: torch.Tensor
    residual_rms_m: torch.Tensor
    cost: torch.Tensor | None = None


def _table(length_m: float, samples: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    return torch.linspace(0.0, float(length_m), samples, dtype=dtype, device=device)


def _sections(bend: torch.Tensor, s: torch.Tensor, reference_m: float) -> torch.Tensor:
    """Section rotations (..., S, 3, 3) at arc lengths ``s`` (S,) of bend parameters (..., 8)."""
    kappa = bend[..., _KAPPA].reshape(*bend.shape[:-1], 2, 3)
    w = M.curvature_integral(s, bend[..., _KNOTS], kappa, reference_m)  # (..., 2, S)
    v = torch.stack([w[..., 0, :], w[..., 1, :], torch.zeros_like(w[..., 0, :])], -1)
    return M.rotation_vector_matrix(v)


def deform_template(rest: torch.Tensor, bend: torch.Tensor, *, length_m: float, reference_m: float = 0.6,
                    table_samples: int = 129, arc_m: torch.Tensor | None = None, sections: bool = True
                    ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The template surface bent by ``bend``, in the template frame.

    Args:
        rest: (V, 3) rest vertices, template frame, metres (shaft along +z, butt at z = 0).
        bend: (..., 8) bend parameters (:data:`N_BEND`); leading dimensions batch.
        length_m: the heel's arc length L, metres.
        reference_m: the curvature's reference arc length (the ``b`` term's origin), metres.
        table_samples: samples of the centreline's integral from 0 to L.
        arc_m: (V,) each vertex's arc length, metres (``None``: ``clamp(z, 0, L)``). The blade and
            hosel vertices beside the shaft's end move with the heel's section: pass
            :attr:`stickwarp.synth.scene.StickGeometry.arc_s` (the generator's rule).
        sections: return the sections; ``False``: ``None`` in their place (the Warp path then
            neither computes nor copies them).

    Returns:
        ``(vertices (..., V, 3), sections (..., V, 3, 3))``: bent vertices and each vertex's section rotation.

    float64 inputs that need no gradient run as two Warp kernels (``kernels/surface.py``: the
    centreline tables, then the vertices; on the same stream as torch's), others as
    :func:`deform_template_torch`; the two agree to ~1e-15 m.

    Example:
        >>> import torch
        >>> rest = torch.tensor([[0.01, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
        >>> v, _ = deform_template(rest, torch.zeros(8, dtype=torch.float64), length_m=1.45)
        >>> bool(torch.allclose(v, rest))
        True
    """
    if not _use_kernels(rest, bend, arc_m):
        v, Q = deform_template_torch(rest, bend, length_m=length_m, reference_m=reference_m,
                                     table_samples=table_samples, arc_m=arc_m)
        return v, (Q if sections else None)
    v, Q = _deform_kernels(rest, bend.reshape(-1, bend.shape[-1]), length_m=length_m, reference_m=reference_m,
                           table_samples=table_samples, arc_m=arc_m, sections=sections)
    v = v.reshape(*bend.shape[:-1], *v.shape[1:])
    return v, (Q.reshape(*bend.shape[:-1], *Q.shape[1:]) if sections else None)


#: threads a bend of ``surface_centreline_table_kernel`` on CUDA: a block loads the bend's tangents
#: into shared memory at once (one thread's loads from global memory, 13 us a launch on the H100);
#: None = 32 on CUDA and 1 elsewhere, an int forces it (tests: CPU blocks)
_TABLE_LANES: int | None = None


def _table_lanes(dev: Any, samples: int) -> int:
    """Threads a bend of the centreline table's launch (1 past ``SURFACE_TILE`` samples)."""
    from stickwarp.kernels import surface as KS

    lanes = (32 if torch.device(dev).type == "cuda" else 1) if _TABLE_LANES is None else int(_TABLE_LANES)
    return lanes if samples <= int(KS.SURFACE_TILE) else 1


def _use_kernels(rest: torch.Tensor, bend: torch.Tensor, arc_m: torch.Tensor | None) -> bool:
    """Whether :func:`deform_template` runs as the Warp kernels: float64, and no gradient asked for."""
    if rest.dtype != torch.float64 or bend.dtype != torch.float64 or bend.shape[-1] != N_BEND or bend.numel() == 0:
        return False
    if torch.is_grad_enabled() and (rest.requires_grad or bend.requires_grad
                                    or (arc_m is not None and arc_m.requires_grad)):
        return False
    return rest.device == bend.device


def _warp_target(dev: torch.device) -> tuple:
    """``(Warp device, stream)`` for the kernels of a torch device: on CUDA torch's current stream,
    so the kernels read what torch wrote and the reverse (``None`` on the CPU)."""
    wp.init()
    stream = None
    if dev.type == "cuda" and dev.index is None:  # Warp's device_from_torch indexes its devices by it
        dev = torch.device("cuda", torch.cuda.current_device())
    if dev.type == "cuda":
        from stickwarp.device import warp_stream

        stream = warp_stream(torch.cuda.current_stream(dev))
    return wp.device_from_torch(dev), stream


def _tensor_key(x: torch.Tensor | None) -> tuple:
    """A cache key of a tensor's identity and contents' version (held by the cache, so not reused)."""
    return (None,) if x is None else (id(x), x.data_ptr(), x._version, tuple(x.shape), str(x.device))


def _cached(cache: dict, key: tuple, make: "callable", limit: int) -> Any:
    """``cache[key]``, made by ``make()`` on first use; past ``limit`` entries the oldest goes."""
    value = cache.get(key)
    if value is None:
        while len(cache) >= limit:
            cache.pop(next(iter(cache)))
        value = cache[key] = make()
    return value


def _deform_kernels(rest: torch.Tensor, bends: torch.Tensor, *, length_m: float, reference_m: float,
                    table_samples: int, arc_m: torch.Tensor | None, sections: bool,
                    pose: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The Warp path of :func:`deform_template` and :func:`_posed_batch`: bends (B, 8) float64 ->
    vertices (B, V, 3) and, with ``sections``, rotations (B, V, 3, 3). ``pose``: ``(R (3, 3), t (3,),
    centre (3,), deltas (B, D >= 6))``, the posed increments of :func:`_posed_batch`. Runs on the
    cached :class:`_DeformPlan` of its shapes and settings."""
    B, V = bends.shape[0], rest.shape[0]
    key = (str(rest.device), V, B, int(table_samples), float(length_m), float(reference_m), arc_m is None,
           bool(sections), None if pose is None else tuple(pose[3].shape),
           _table_lanes(rest.device, table_samples))  # (tests switch the lanes: a plan records its own)
    plan = _cached(_DEFORM_PLANS, key, lambda: _DeformPlan(rest, arc_m, B=B, length_m=length_m,
                                                           reference_m=reference_m, table_samples=table_samples,
                                                           sections=sections, pose=pose), _DEFORM_PLANS_MAX)
    return plan.run(rest, arc_m, bends, pose)


class _DeformPlan:
    """:func:`_deform_kernels`' buffers and recorded launches for one shape of call (vertices,
    bends, table samples, settings), kept across calls.

    A fresh call wrapped eleven tensors as Warp arrays and packed three launches: ~0.4 ms of host
    time on the 2-core VM, ~0.6 ms a synchronised call on the H100 (eight a frame in the surface
    fit's starts, crop and centrelines). A call copies its inputs into the plan's buffers (the
    template and its arc lengths only when another tensor or a written one comes), replays the
    launches on torch's stream and returns copies of the outputs: the arithmetic of a fresh call."""

    def __init__(self, rest: torch.Tensor, arc_m: torch.Tensor | None, *, B: int, length_m: float,
                 reference_m: float, table_samples: int, sections: bool,
                 pose: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None) -> None:
        from stickwarp.kernels import surface as KS

        f64, dev = torch.float64, rest.device
        V, T = rest.shape[0], int(table_samples)
        self.length_m, self.sections, self.posed = float(length_m), bool(sections), pose is not None
        self.wdev = _warp_target(dev)[0]
        self.rest = torch.empty((V, 3), dtype=f64, device=dev)
        self.arc = torch.empty(V, dtype=f64, device=dev)
        self.bends = torch.empty((B, N_BEND), dtype=f64, device=dev)
        self.tangents = torch.empty((B, T, 3), dtype=f64, device=dev)
        self.table = torch.empty((B, T, 3), dtype=f64, device=dev)
        self.verts = torch.empty((B, V, 3), dtype=f64, device=dev)
        self.Q = torch.empty((B, V, 3, 3) if sections else (1, 1, 3, 3), dtype=f64, device=dev)
        self.R = torch.eye(3, dtype=f64, device=dev).reshape(1, 3, 3)
        self.t = torch.zeros((1, 3), dtype=f64, device=dev)
        self.c = torch.zeros((1, 3), dtype=f64, device=dev)
        self.deltas = torch.zeros((1, 6) if pose is None else tuple(pose[3].shape), dtype=f64, device=dev)
        self._last_inputs: dict[str, tuple[torch.Tensor, tuple]] = {}
        bends_w, table_w = wp.from_torch(self.bends, dtype=wp.float64), wp.from_torch(self.table, dtype=wp.vec3d)
        tangents_w = wp.from_torch(self.tangents, dtype=wp.vec3d)
        lanes = _table_lanes(dev, T)
        record = dict(device=self.wdev, record_cmd=True)
        self.launches = (
            wp.launch(KS.surface_centreline_tangents_kernel, dim=(B, T), **record,
                      inputs=[bends_w, wp.float64(length_m), wp.float64(reference_m)], outputs=[tangents_w]),
            wp.launch(KS.surface_centreline_table_kernel, dim=B * lanes, **record,
                      block_dim=lanes if lanes > 1 else None, inputs=[tangents_w, wp.float64(length_m), lanes],
                      outputs=[table_w]),
            wp.launch(KS.surface_deform_kernel, dim=(B, V), **record,
                      inputs=[wp.from_torch(self.rest, dtype=wp.vec3d), wp.from_torch(self.arc, dtype=wp.float64),
                              bends_w, table_w, wp.float64(reference_m), wp.float64(float(length_m) / (T - 1)),
                              int(self.posed), wp.from_torch(self.R, dtype=wp.mat33d),
                              wp.from_torch(self.t, dtype=wp.vec3d), wp.from_torch(self.c, dtype=wp.vec3d),
                              wp.from_torch(self.deltas, dtype=wp.float64), int(sections)],
                      outputs=[wp.from_torch(self.verts, dtype=wp.vec3d), wp.from_torch(self.Q, dtype=wp.mat33d)]))

    def run(self, rest: torch.Tensor, arc_m: torch.Tensor | None, bends: torch.Tensor,
            pose: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None
            ) -> tuple[torch.Tensor, torch.Tensor | None]:
        if _input_changed(self._last_inputs, "rest", rest):
            self.rest.copy_(rest)
            if arc_m is None:
                torch.clamp(self.rest[:, 2], 0.0, self.length_m, out=self.arc)
        if arc_m is not None and _input_changed(self._last_inputs, "arc", arc_m):
            self.arc.copy_(arc_m)
        self.bends.copy_(bends)
        if pose is not None:  # read on the device: no host sync per call
            R, t, c, deltas = pose
            self.R.copy_(R.reshape(1, 3, 3))
            self.t.copy_(t.reshape(1, 3))
            self.c.copy_(c.reshape(1, 3))
            self.deltas.copy_(deltas)
        stream = _warp_target(self.rest.device)[1]
        for launch in self.launches:
            launch.launch(stream)
        return self.verts.clone(), (self.Q.clone() if self.sections else None)


#: :class:`_DeformPlan` by the call's shapes and settings (a few a template: the surface fit's
#: subsample and full template, the centrelines' samples, the Jacobians' batches)
_DEFORM_PLANS: dict[tuple, _DeformPlan] = {}
_DEFORM_PLANS_MAX = 16


def deform_template_torch(rest: torch.Tensor, bend: torch.Tensor, *, length_m: float, reference_m: float = 0.6,
                          table_samples: int = 129, arc_m: torch.Tensor | None = None
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`deform_template` as torch ops: the reference of the Warp kernels (tests), and the path
    that autograd records (any input requiring a gradient) or that other dtypes than float64 take."""
    s_tab = _table(length_m, table_samples, rest.dtype, rest.device)
    Q_tab = _sections(bend, s_tab, reference_m)
    tangents = Q_tab[..., :, 2]
    ds = s_tab[1] - s_tab[0]
    steps = 0.5 * ds * (tangents[..., 1:, :] + tangents[..., :-1, :])
    c_tab = torch.cat([torch.zeros_like(steps[..., :1, :]), torch.cumsum(steps, -2)], -2)
    s = rest[:, 2].clamp(0.0, float(length_m)) if arc_m is None else arc_m.to(rest.dtype)
    f = s / ds
    i = f.floor().long().clamp(0, table_samples - 2)
    f = (f - i)[:, None]
    # the centreline between table samples: along the exact tangent of the sample below, with the
    # chord's correction (second order in the sample spacing)
    c = c_tab[..., i, :] + f * (c_tab[..., i + 1, :] - c_tab[..., i, :])
    Q = _sections(bend, s, reference_m)
    off = torch.stack([rest[:, 0], rest[:, 1], rest[:, 2] - s], -1)
    return c + (Q @ off[..., None])[..., 0], Q


def centreline(fit: SurfaceFit, s: torch.Tensor, *, length_m: float, reference_m: float = 0.6,
               table_samples: int = 129) -> torch.Tensor:
    """World centreline points (S, 3) float64 of a fit at arc lengths ``s`` (S,) in [0, L], metres."""
    def make() -> tuple[torch.Tensor, torch.Tensor]:
        return s, torch.stack([torch.zeros_like(s), torch.zeros_like(s), s], -1).to(fit.bend.dtype)

    on_axis = _cached(_ON_AXIS, (_tensor_key(s), fit.bend.dtype), make, 8)[1]  # the same samples every frame
    c, _ = deform_template(on_axis, fit.bend, length_m=length_m, reference_m=reference_m, table_samples=table_samples,
                           sections=False)
    return c @ fit.rotation.T + fit.translation


#: :func:`centreline`'s points on the rest axis by the samples' identity (the entry holds them)
_ON_AXIS: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}


def _nearest_on_polylines(p: torch.Tensor, line: torch.Tensor, arcs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each point's nearest point on each polyline: ``(distance (K, N), arc length (K, N))`` of points
    ``p`` (N, 3) on polylines ``line`` (K, S, 3) whose vertices lie at arc lengths ``arcs`` (S,)."""
    a, ab = line[:, :-1], line[:, 1:] - line[:, :-1]  # (K, S-1, 3)
    seg = ab.norm(dim=-1)
    rel = p[None, :, None, :] - a[:, None]  # (K, N, S-1, 3)
    u = ((rel * ab[:, None]).sum(-1) / (seg * seg).clamp_min(1e-18)[:, None]).clamp(0.0, 1.0)
    d = (rel - u[..., None] * ab[:, None]).norm(dim=-1)
    dist, j = d.min(dim=-1)
    return dist, arcs[j] + u.gather(-1, j[..., None])[..., 0] * seg.gather(-1, j)


def glove_spread(points: torch.Tensor, fits: list[SurfaceFit], *, length_m: float,
                 zone_m: tuple[float, float] = (-0.10, 0.20), band_m: tuple[float, float] = (0.025, 0.09),
                 reference_m: float = 0.6, samples: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    """How well each fit's axis runs through the top glove: the spread of the glove's points'
    distances from it.

    The top hand holds the butt and its glove wraps the shaft, so the shaft's axis runs through the
    glove's middle and the glove's points (the camera side of it) lie at about one distance from the
    true axis; an axis off the glove's middle by ``d`` spreads those distances by up to ``d``
    across the glove's visible side. Fits from different loadings' starts that explain the seen
    shaft equally well differ most above marker A, under that glove: on loaded frames of four
    generated shots (slap and wrist, cantilever and three-point loading) their centrelines at the
    top hand lay 5-25 mm apart, and of the 21 frames whose two fits' marker angles differed by more
    than 1 deg the fit with the smaller spread was the nearer the truth on all 21, the one of lower
    robust cost on 10.

    Each fit's centreline from the butt to ``zone_m[1]`` (extended straight beyond the butt, along
    its first tangent, to ``zone_m[0]`` when that is negative: a glove at the butt reaches past
    it) takes the cloud points whose nearest point on it lies in ``zone_m`` (arc length, metres)
    at a distance in ``band_m`` (metres: past the shaft's own surface and depth noise, within a
    glove); the spread is their distances' median absolute deviation.

    Args:
        points: (N, 3) cloud, world metres (the motion-pruned points: the gloves move with the stick).
        fits: K fits of one frame (:func:`fit_surface_bend`).
        length_m: the heel's arc length, metres.
        zone_m, band_m: see above, metres.
        samples: centreline samples over the zone.

    Returns:
        ``(spread (K,) metres, count (K,) int)``: NaN spread where a fit has no point in its zone.
    """
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"glove_spread: expected (N, 3) points, got {tuple(points.shape)}")
    lo, hi = float(zone_m[0]), float(zone_m[1])
    if not lo < hi or hi <= 0.0 or not 0.0 <= band_m[0] < band_m[1]:
        raise ValueError(f"glove_spread: expected zone_m lo < hi with hi > 0 and 0 <= band_m lo < hi, got "
                         f"{zone_m}, {band_m}")
    dt = fits[0].bend.dtype
    dev = fits[0].bend.device
    reach = max(abs(lo), hi) + float(band_m[1]) + 0.03
    if _glove_kernel(points, fits):
        return _glove_spread_kernels(points, fits, length_m=length_m, zone_m=(lo, hi), band_m=band_m,
                                     reference_m=reference_m, samples=samples, reach_m=reach)
    s_in, back = _glove_arcs(lo, hi, length_m, samples, dt, dev)
    arcs = torch.cat([back, s_in])
    lines = []
    for fit in fits:
        c = centreline(fit, s_in, length_m=length_m, reference_m=reference_m)
        tangent = (c[1] - c[0]) / (c[1] - c[0]).norm().clamp_min(1e-12)
        lines.append(torch.cat([c[0] + back[:, None] * tangent, c]))
    line = torch.stack(lines)  # (K, S, 3)
    # only points near a butt can be in a zone: one cheap pass, one host read, then a few hundred
    p_all = points.to(dev, dt)
    near = ((p_all[:, None, :] - line[None, :, back.shape[0]]).norm(dim=-1) < reach).any(dim=1)
    p_near = p_all[near]
    if p_near.shape[0] == 0:
        return torch.full((len(fits),), float("nan"), dtype=dt, device=dev), torch.zeros(len(fits), dtype=torch.long,
                                                                                         device=dev)
    dds = []
    for p in p_near.split(8192):  # (K, n, S-1, 3) at a time: bounded memory
        dist, s = _nearest_on_polylines(p, line, arcs)  # (K, n)
        use = (s > lo) & (s < hi) & (dist > band_m[0]) & (dist < band_m[1])
        dds.append(torch.where(use, dist, torch.full_like(dist, float("nan"))))
    dd = torch.cat(dds, dim=1)
    use = ~torch.isnan(dd)
    med = dd.nanmedian(dim=1, keepdim=True).values
    spread = (dd - med).abs().nanmedian(dim=1).values
    return spread, use.sum(dim=1)


def _glove_arcs(lo: float, hi: float, length_m: float, samples: int, dt: torch.dtype, dev: Any
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`glove_spread`'s polyline arc lengths: ``(the centreline's samples over the zone (S,),
    the straight ones beyond the butt (3,), negative; none where the zone starts at the butt)``."""
    s_in = torch.linspace(0.0, min(hi + 0.02, length_m), samples, dtype=dt, device=dev)
    back = torch.linspace(lo - 0.02, 0.0, 4, dtype=dt, device=dev)[:-1] if lo < 0.0 else s_in[:0]
    return s_in, back


#: :func:`glove_spread` by ``surface_glove_distance_kernel`` and one batched centreline (no host sync,
#: ~25 torch ops instead of ~80): ``None`` on CUDA, the torch ops on the CPU (their rounding kept
#: there); True / False force it (tests)
_GLOVE_KERNEL: bool | None = None


def _glove_kernel(points: torch.Tensor, fits: list[SurfaceFit]) -> bool:
    if any(f.bend.dtype != torch.float64 for f in fits) or points.shape[0] == 0:
        return False
    return fits[0].bend.is_cuda if _GLOVE_KERNEL is None else bool(_GLOVE_KERNEL)


#: :func:`_glove_spread_kernels`' arc lengths by settings and device
_GLOVE_ARCS: dict[tuple, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}


def _glove_spread_kernels(points: torch.Tensor, fits: list[SurfaceFit], *, length_m: float,
                          zone_m: tuple[float, float], band_m: tuple[float, float], reference_m: float,
                          samples: int, reach_m: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`glove_spread` with the fits' centrelines in one batch and the points' distances in one
    launch over the whole cloud (no boolean selection, so no host read): the same figures to float
    rounding."""
    from stickwarp.kernels import surface as KS

    lo, hi = zone_m
    dt, dev = torch.float64, fits[0].bend.device

    def make() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s_in, back = _glove_arcs(lo, hi, length_m, samples, dt, dev)
        on_axis = torch.stack([torch.zeros_like(s_in), torch.zeros_like(s_in), s_in], -1)
        return torch.cat([back, s_in]).contiguous(), back[None, :, None].contiguous(), on_axis

    arcs, back, on_axis = _cached(_GLOVE_ARCS, (lo, hi, float(length_m), int(samples), str(dev)), make, 8)
    bends = torch.stack([f.bend for f in fits])
    c, _ = deform_template(on_axis, bends, length_m=length_m, reference_m=reference_m, sections=False)
    c = c @ torch.stack([f.rotation for f in fits]).transpose(-1, -2) + torch.stack([f.translation for f in fits])[:, None]
    d = c[:, 1] - c[:, 0]
    tangent = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    line = torch.cat([c[:, :1] + back * tangent[:, None], c], dim=1).contiguous()  # (K, S, 3)
    p = points.to(dev, dt).contiguous()
    dd = torch.empty((len(fits), p.shape[0]), dtype=dt, device=dev)
    wdev, stream = _warp_target(dev)
    wp.launch(KS.surface_glove_distance_kernel, dim=p.shape[0], device=wdev, stream=stream,
              inputs=[wp.from_torch(p, dtype=wp.vec3d), wp.from_torch(line, dtype=wp.vec3d),
                      wp.from_torch(arcs, dtype=wp.float64), int(back.shape[1]), wp.float64(reach_m), wp.float64(lo),
                      wp.float64(hi), wp.float64(band_m[0]), wp.float64(band_m[1])],
              outputs=[wp.from_torch(dd, dtype=wp.float64)])
    use = dd >= 0.0
    dd = torch.where(use, dd, torch.full_like(dd, float("nan")))
    med = dd.nanmedian(dim=1, keepdim=True).values
    return (dd - med).abs().nanmedian(dim=1).values, use.sum(dim=1)


def hand_zones(points: torch.Tensor, line: torch.Tensor, *, bin_m: float = 0.05,
               off_axis_m: tuple[float, float] = (0.025, 0.08), min_points: int = 12, dilate_bins: int = 1,
               heel_margin_m: float = 0.10) -> tuple[torch.Tensor, torch.Tensor]:
    """The stretches of shaft a hand holds, found from the cloud, and the points outside them.

    A glove wraps the shaft: where it holds, the shaft is hidden and the cloud's points there are
    the glove's, 2.5-8 cm from the axis, many of them on the camera side within a few centimetres
    of where the shaft's surface would be - close enough for a fit that bends the shaft the wrong
    way to explain some of them. (On generated wrist shots the motion-pruned cloud near the stick
    holds more glove points than stick points, and a fit that leaves them in under-reads a 13 deg
    bend by 4-6 deg.) A ``bin_m`` stretch of the given centreline with at least ``min_points``
    points in the ``off_axis_m`` band around it (the shaft's own points lie within its 18 mm
    half-diagonal plus the depth noise) is held, with ``dilate_bins`` stretches either side; every
    point within the band's outer radius of a held stretch is dropped. The blade's end is left out
    of the search (``heel_margin_m``: the blade and hosel stand off the axis there).

    Args:
        points: (N, 3) cloud, world metres.
        line: (S, 3) the shaft's centreline from butt to heel (the fit's start), world metres.
        bin_m, off_axis_m, min_points, dilate_bins, heel_margin_m: see above (metres, count).

    Returns:
        ``(keep (N,) bool, held (K,) bool)``: the points outside every held stretch, and which of
        the ``K = ceil(length / bin_m)`` stretches from the butt are held.

    Example:
        >>> import torch
        >>> line = torch.stack([torch.zeros(30), torch.zeros(30), torch.linspace(0, 1.45, 30)], 1).double()
        >>> ring = torch.stack([0.05 * torch.cos(torch.arange(40.)), 0.05 * torch.sin(torch.arange(40.)),
        ...                     0.6 + 0.001 * torch.arange(40.)], 1).double()      # a glove at 0.6 m
        >>> shaft = torch.stack([torch.full((60,), 0.01), torch.zeros(60), torch.linspace(0, 1.4, 60)], 1).double()
        >>> keep, held = hand_zones(torch.cat([shaft, ring]), line)
        >>> int(keep[60:].sum()), int((~keep[:60]).sum()), held.nonzero().flatten().tolist()
        (0, 6, [11, 12, 13])
    """
    if points.ndim != 2 or points.shape[-1] != 3 or line.ndim != 2 or line.shape[-1] != 3 or line.shape[0] < 2:
        raise ValueError(f"hand_zones: expected (N, 3) points and an (S >= 2, 3) centreline, got "
                         f"{tuple(points.shape)}, {tuple(line.shape)}")
    p, c = points.to(line.dtype), line
    seg = (c[1:] - c[:-1]).norm(dim=-1)
    s0 = torch.cat([torch.zeros(1, dtype=c.dtype, device=c.device), torch.cumsum(seg, 0)])
    length = float(s0[-1])
    n_bins = max(int(math.ceil(length / bin_m)), 1)
    keep = torch.ones(p.shape[0], dtype=torch.bool, device=p.device)
    held = torch.zeros(n_bins, dtype=torch.bool, device=p.device)
    if p.shape[0] == 0:
        return keep, held
    # each point's nearest point on the polyline: its arc length and its distance from the axis
    dist, s = (x[0] for x in _nearest_on_polylines(p, c[None], s0))
    interior = (s > 1e-6) & (s < length - heel_margin_m)
    band = interior & (dist >= off_axis_m[0]) & (dist <= off_axis_m[1])
    k = (s / bin_m).long().clamp(0, n_bins - 1)
    counts = torch.zeros(n_bins, dtype=torch.long, device=p.device).index_add_(0, k[band], torch.ones_like(k[band]))
    held = counts >= min_points
    if dilate_bins > 0 and bool(held.any()):
        h = held.float()[None, None]
        held = torch.nn.functional.max_pool1d(h, 2 * dilate_bins + 1, stride=1, padding=dilate_bins)[0, 0] > 0
    keep = ~(held[k] & (dist <= off_axis_m[1]))
    return keep, held


def scaled_start(rest: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor, bend: torch.Tensor,
                 scale: float, *, length_m: float, reference_m: float = 0.6) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Another start for :func:`fit_surface_bend`: the bend's curvature times ``scale`` (knots kept),
    posed where it best overlays the given start's surface (least-squares rigid fit, Kabsch).

    Args:
        rest: (V, 3) rest vertices, template frame, metres (a subsample is enough).
        rotation, translation, bend: (3, 3), (3,), (8,) the start.
        scale: the curvature's factor.

    Returns:
        ``(rotation (3, 3), translation (3,), bend (8,))``.
    """
    b = bend.to(rest.dtype).clone()
    b[_KAPPA] = b[_KAPPA] * scale
    return _overlay(rest, rotation, translation, bend, b, length_m=length_m, reference_m=reference_m)


def profile_start(rest: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor, bend: torch.Tensor,
                  profile: str, *, length_m: float, load_arc_m: float, reference_m: float = 0.6,
                  turn_from_m: float | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Another start for :func:`fit_surface_bend`: the start's turn from the top knot to the heel,
    per bending component, redistributed along one loading's curvature profile (knots kept), posed
    where it best overlays the start's surface (Kabsch).

    The cloud fixes the shaft's position where it sees it, but a start whose curvature lies in the
    wrong place (a hump at the bottom knot where the load is a cantilever's, or the reverse) sits in
    a basin of its own: the robust cut-off ignores the points that would pull it out.

    Args:
        rest: (V, 3) rest vertices, template frame, metres (a subsample is enough).
        rotation, translation, bend: (3, 3), (3,), (8,) the start.
        profile: ``"cantilever"`` (curvature largest at the top knot, falling linearly to zero at
            ``load_arc_m``), ``"three_point"`` (zero at the top knot, largest at the bottom knot,
            zero at ``load_arc_m``) or ``"between"`` (their average: a top hand holding half a
            cantilever's moment).
        length_m: the heel's arc length; load_arc_m: where the blade's load acts (> the bottom
            knot), metres.
        turn_from_m: keep the start's turn from this arc length (metres; the top knot where that
            lies lower) to the heel instead of from the top knot: the stretch the cloud and the curve
            route see. ``None``: from the top knot.

    Returns:
        ``(rotation (3, 3), translation (3,), bend (8,))``.
    """
    return profile_starts(rest, rotation, translation, bend, (profile,), length_m=length_m, load_arc_m=load_arc_m,
                          reference_m=reference_m, turn_from_m=turn_from_m)[0][:3]


def profile_starts(rest: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor, bend: torch.Tensor,
                   profiles: tuple[str, ...], *, length_m: float, load_arc_m: float, reference_m: float = 0.6,
                   turn_from_m: float | None = None) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]:
    """:func:`profile_start` for several profiles of one start: the start's surface, knots and turn
    found once (one host read), and each start's posed surface (V, 3) returned beside it (the
    pipeline crops the cloud around its starts' surfaces).

    Returns:
        per profile ``(rotation (3, 3), translation (3,), bend (8,), surface (V, 3))``.
    """
    dt = rest.dtype
    b0 = bend.to(dt)
    if not profiles:
        return []
    # the turn from turn_from_m (short of the heel; above the top knot w is 0, so no clamp there on
    # the device) to the heel
    if turn_from_m is not None:
        turn_from_m = min(float(turn_from_m), float(length_m) - 1e-3)
    if _kabsch_kernel(b0):
        return _profile_starts_kernels(rest, rotation, translation, b0, profiles, length_m=length_m,
                                       load_arc_m=load_arc_m, reference_m=reference_m, turn_from_m=turn_from_m)
    arcs = torch.tensor([0.0 if turn_from_m is None else turn_from_m, float(length_m)], dtype=dt, device=b0.device)
    w = M.curvature_integral(arcs, b0[_KNOTS], b0[_KAPPA].reshape(2, 3), reference_m)  # (2, 2) rad
    st, sb, *turn = torch.cat([b0[6:8], w[:, 1] - w[:, 0]]).tolist()  # the one host read
    target = deform_template(rest, b0, length_m=length_m, reference_m=reference_m, sections=False)[0] @ rotation.to(dt).T \
        + translation.to(dt)
    out = []
    for profile in profiles:
        b = _profile_bend(b0, profile, length_m=length_m, load_arc_m=load_arc_m, reference_m=reference_m,
                          knots_turn=(st, sb, turn), turn_from_m=turn_from_m)
        R, t, moved = _kabsch_onto(rest, target, b, length_m=length_m, reference_m=reference_m)
        out.append((R, t, b, moved @ R.T + t))
    return out


#: :func:`_profile_starts_kernels`' profile codes (``surface_profile_bends_kernel``'s ``kinds``)
_PROFILE_KINDS = {"cantilever": 0, "three_point": 1, "between": 2}
#: the codes of a tuple of profiles on a device
_PROFILE_CODES: dict[tuple, torch.Tensor] = {}


def _profile_starts_kernels(rest: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor, b0: torch.Tensor,
                            profiles: tuple[str, ...], *, length_m: float, load_arc_m: float, reference_m: float,
                            turn_from_m: float | None) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]:
    """:func:`profile_starts` with no host read (CUDA's default, with :func:`_kabsch_onto`'s kernel):
    the profiles' bends by ``surface_profile_bends_kernel`` from the start on the device, their
    surfaces in one batch, their poses in one Kabsch launch. The same figures to float rounding."""
    from stickwarp.kernels import surface as KS

    bad = [p for p in profiles if p not in _PROFILE_KINDS]
    if bad:
        raise ValueError(f"profile_start: profile: expected 'cantilever', 'three_point' or 'between', got {bad[0]!r}")
    f64, dev = torch.float64, rest.device
    codes = _cached(_PROFILE_CODES, (tuple(profiles), str(dev)),
                    lambda: torch.tensor([_PROFILE_KINDS[p] for p in profiles], dtype=torch.int32, device=dev), 8)
    P = len(profiles)
    start = b0.to(f64).contiguous()
    bends = torch.empty((P, N_BEND), dtype=f64, device=dev)
    wdev, stream = _warp_target(dev)
    wp.launch(KS.surface_profile_bends_kernel, dim=P, device=wdev, stream=stream,
              inputs=[wp.from_torch(start, dtype=wp.float64), wp.from_torch(codes, dtype=wp.int32),
                      wp.float64(0.0 if turn_from_m is None else turn_from_m), int(turn_from_m is not None),
                      wp.float64(length_m), wp.float64(load_arc_m), wp.float64(reference_m)],
              outputs=[wp.from_torch(bends, dtype=wp.float64)])
    target = deform_template(rest, start, length_m=length_m, reference_m=reference_m, sections=False)[0] \
        @ rotation.to(f64).T + translation.to(f64)
    moved = deform_template(rest, bends, length_m=length_m, reference_m=reference_m, sections=False)[0]  # (P, V, 3)
    ca, cb = moved.mean(1), target.mean(0)
    R, t = _kabsch_kernels((moved - ca[:, None]).transpose(1, 2) @ (target - cb), ca, cb.expand(P, 3))
    surfaces = moved @ R.transpose(1, 2) + t[:, None]
    return [(R[k], t[k], bends[k], surfaces[k]) for k in range(P)]


def _profile_bend(b0: torch.Tensor, profile: str, *, length_m: float, load_arc_m: float,
                  reference_m: float, knots_turn: tuple, turn_from_m: float | None = None) -> torch.Tensor:
    """The bend parameters (8,) of :func:`profile_starts`: ``b0``'s turn to the heel and knots, the
    curvature along ``profile``'s shape (``knots_turn``: ``(s_t, s_b, [turn_1, turn_2])`` of ``b0``,
    read on the host by the caller; the turn from ``turn_from_m``, at least the top knot, to the heel)."""
    if profile == "between":  # the two loadings' curvatures averaged: the same turn, half the top hand's moment
        kw = dict(length_m=length_m, load_arc_m=load_arc_m, reference_m=reference_m, knots_turn=knots_turn,
                  turn_from_m=turn_from_m)
        b = _profile_bend(b0, "cantilever", **kw)
        b[_KAPPA] = 0.5 * (b[_KAPPA] + _profile_bend(b0, "three_point", **kw)[_KAPPA])
        return b
    if profile not in ("cantilever", "three_point"):
        raise ValueError(f"profile_start: profile: expected 'cantilever', 'three_point' or 'between', got {profile!r}")
    dt, dev = b0.dtype, b0.device
    st, sb, turn = knots_turn
    sl, L = max(float(load_arc_m), sb + 1e-3), float(length_m)
    s0 = st if turn_from_m is None else max(float(turn_from_m), st)
    values = []
    for comp in range(2):
        # unit: the profile's turn from s0 to the heel per unit of its peak curvature
        if profile == "cantilever":  # kappa = k0 (s_L - s) / (s_L - s_t) below the top knot
            unit = ((sl - s0) ** 2 - (sl - L) ** 2) / (2.0 * (sl - st))
            k0 = turn[comp] / unit
            slope = -k0 / (sl - st)
            a, c = k0 + slope * (reference_m - st), 0.0
        else:  # 0 at the top knot, k_p at the bottom knot, 0 at the load
            if s0 < sb:
                unit = ((sb - st) ** 2 - (s0 - st) ** 2) / (2.0 * (sb - st)) \
                    + ((sl - sb) ** 2 - (sl - L) ** 2) / (2.0 * (sl - sb))
            else:
                unit = ((sl - s0) ** 2 - (sl - L) ** 2) / (2.0 * (sl - sb))
            kp = turn[comp] / unit
            slope = kp / (sb - st)
            a, c = slope * (reference_m - st), -slope - kp / (sl - sb)
        values += [a, slope, c]
    from stickwarp.device import host_to_device

    return host_to_device(values + [st, sb], dt, dev)  # (the knots as read: b0's, exactly)


def _overlay(rest: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor, bend: torch.Tensor,
             moved_bend: torch.Tensor, *, length_m: float, reference_m: float
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The pose of ``moved_bend``'s surface that best overlays ``bend``'s posed one (Kabsch)."""
    dt = rest.dtype
    target = deform_template(rest, bend.to(dt), length_m=length_m, reference_m=reference_m, sections=False)[0] @ rotation.to(dt).T \
        + translation.to(dt)
    R, t, _ = _kabsch_onto(rest, target, moved_bend, length_m=length_m, reference_m=reference_m)
    return R, t, moved_bend


def _kabsch_onto(rest: torch.Tensor, target: torch.Tensor, moved_bend: torch.Tensor, *, length_m: float,
                 reference_m: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(R, t, moved surface (V, 3) unposed)``: the rigid pose of ``moved_bend``'s surface that best
    overlays ``target`` (V, 3), least squares."""
    dt = rest.dtype
    moved = deform_template(rest, moved_bend, length_m=length_m, reference_m=reference_m, sections=False)[0]
    ca, cb = moved.mean(0), target.mean(0)
    H = (moved - ca).T @ (target - cb)
    if _kabsch_kernel(H):
        R, t = _kabsch_kernels(H[None], ca[None], cb[None])
        return R[0], t[0], moved
    U, _, Vt = torch.linalg.svd(H)
    D = torch.eye(3, dtype=dt, device=rest.device)
    D[2, 2] = torch.sign(torch.det(Vt.T @ U.T))
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca, moved


#: :func:`_kabsch_onto`'s pose by ``surface_kabsch_kernel`` and :func:`profile_starts`' bends by
#: ``surface_profile_bends_kernel`` (no host sync): ``None`` on CUDA, torch's SVD and the host's
#: arithmetic on the CPU (their rounding kept there); True / False force it (tests)
_KABSCH_KERNEL: bool | None = None


def _kabsch_kernel(x: torch.Tensor) -> bool:
    """Whether the pose kernels (:data:`_KABSCH_KERNEL`) run for float64 inputs like ``x``."""
    if x.dtype != torch.float64:
        return False
    return x.is_cuda if _KABSCH_KERNEL is None else bool(_KABSCH_KERNEL)


def _kabsch_kernels(H: torch.Tensor, moved_centre: torch.Tensor, target_centre: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(R (P, 3, 3), t (P, 3))`` float64 of ``surface_kabsch_kernel`` on torch's stream, from the
    cross-covariances ``H`` (P, 3, 3) and the centroids (P, 3) of P pairs of point sets."""
    from stickwarp.kernels import surface as KS

    f64, dev = torch.float64, H.device
    P = H.shape[0]
    wdev, stream = _warp_target(dev)
    R = torch.empty((P, 3, 3), dtype=f64, device=dev)
    t = torch.empty((P, 3), dtype=f64, device=dev)
    wp.launch(KS.surface_kabsch_kernel, dim=P, device=wdev, stream=stream,
              inputs=[wp.from_torch(H.to(f64).contiguous(), dtype=wp.mat33d),
                      wp.from_torch(moved_centre.to(f64).contiguous(), dtype=wp.vec3d),
                      wp.from_torch(target_centre.to(f64).contiguous(), dtype=wp.vec3d)],
              outputs=[wp.from_torch(R, dtype=wp.mat33d), wp.from_torch(t, dtype=wp.vec3d)])
    return R, t


#: :func:`surface_normals`' vertex -> corner tables on CUDA, by the faces' identity
_CORNER_TABLES: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}


def _corner_table(faces: torch.Tensor, n_vertices: int) -> torch.Tensor:
    """(V, K) long: each vertex's corners (index ``k * F + f`` of corner k of face f, in that order:
    the CPU's ``index_add_`` passes), padded with ``3 F`` (a zero row)."""
    def make() -> tuple[torch.Tensor, torch.Tensor]:
        F = faces.shape[0]
        vert = faces.t().reshape(-1)  # corner k * F + f -> its vertex
        order = torch.sort(vert, stable=True).indices  # by vertex, corners in increasing order
        count = torch.bincount(vert, minlength=n_vertices)
        start = torch.cumsum(count, 0) - count
        rank = torch.arange(3 * F, device=faces.device) - start[vert[order]]
        table = torch.full((n_vertices, max(int(count.max()), 1)), 3 * F, dtype=torch.long, device=faces.device)
        table[vert[order], rank] = order
        return faces, table

    return _cached(_CORNER_TABLES, (_tensor_key(faces), n_vertices), make, 8)[1]


def surface_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals (V, 3) of a triangle mesh (faces (F, 3) long).

    On CUDA each vertex gathers its faces' normals and sums them (a fixed order: the same normals
    on every run; ``index_add_``'s float atomics summed them in the order the threads ran)."""
    v = vertices
    fn = torch.linalg.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]], dim=-1)
    if v.is_cuda:
        corners = torch.cat([fn, fn, fn, fn.new_zeros(1, 3)])
        n = corners[_corner_table(faces, v.shape[0])].sum(dim=1)
    else:
        n = torch.zeros_like(v)
        for k in range(3):
            n.index_add_(0, faces[:, k], fn)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-30)


#: finite-difference steps of the 14 unknowns: rotation (rad), translation (m), curvature (1/m),
#: its slopes (1/m^2), knots (m)
_FD_STEPS = (1e-7,) * 3 + (1e-7,) * 3 + (1e-6, 1e-6, 1e-6) * 2 + (1e-6, 1e-6)


def _jacobian(residual_of: "callable", zero: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(residuals (M,), Jacobian (M, 14)) by forward differences of ``residual_of`` ((B, 14) -> (B, M)),
    all 15 evaluations in one batch (the model's ops batch over a leading dimension; forward-mode
    ``torch.func.jacfwd`` over the same ops took 5-8x longer on the CPU)."""
    h = torch.tensor(_FD_STEPS, dtype=zero.dtype, device=zero.device)
    deltas = torch.cat([zero[None], torch.diag(h)])
    r = residual_of(deltas)
    return r[0], ((r[1:] - r[0]) / h[:, None]).T


def _posed_batch(rest: torch.Tensor, R: torch.Tensor, t: torch.Tensor, centre: torch.Tensor, bend: torch.Tensor,
                 deltas: torch.Tensor, length_m: float, reference_m: float, table_samples: int,
                 arc_m: torch.Tensor | None = None) -> torch.Tensor:
    """World vertices (B, V, 3) for increments ``deltas`` (B, 14): the bend's change, then a rotation
    about ``centre`` (rotation vector) and a translation of the posed vertices."""
    bends = bend + deltas[:, 6:]
    if _use_kernels(rest, bends, arc_m) and not (torch.is_grad_enabled() and any(
            x.requires_grad for x in (R, t, centre, deltas))):
        return _deform_kernels(rest, bends, length_m=length_m, reference_m=reference_m, table_samples=table_samples,
                               arc_m=arc_m, sections=False, pose=(R, t, centre, deltas))[0]
    v, _ = deform_template_torch(rest, bends, length_m=length_m, reference_m=reference_m,
                                 table_samples=table_samples, arc_m=arc_m)
    x = v @ R.T + t - centre
    return x @ M.rotation_vector_matrix(deltas[:, :3]).transpose(-1, -2) + centre + deltas[:, None, 3:6]


def _log_so3(R: torch.Tensor) -> torch.Tensor:
    """Rotation vector (3,) of a rotation matrix (3, 3) (angles below pi)."""
    w = torch.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    s = w.norm()
    c = ((torch.diagonal(R).sum() - 1.0) / 2.0).clamp(-1.0, 1.0)
    angle = torch.atan2(s, c)
    return w * torch.where(s > 1e-12, angle / s.clamp_min(1e-12), torch.ones_like(s))


def _fold(R: torch.Tensor, t: torch.Tensor, centre: torch.Tensor, delta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    dR = M.rotation_vector_matrix(delta[:3])
    return dR @ R, dR @ (t - centre) + centre + delta[3:6]


def _bend_prior(bend0: torch.Tensor, *, knot_sd_m: float, curvature_sd_per_m: float, slope_sd_per_m2: float
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean (8,), inverse variances (8,)) of the weak Gaussian prior on the bend. The inverse
    variances (and the mean's zeros) are made once per settings and device: the same tensor each
    call, not to be written."""
    zeros, inv_var = _bend_prior_constants(bend0.dtype, bend0.device, knot_sd_m=knot_sd_m,
                                           curvature_sd_per_m=curvature_sd_per_m, slope_sd_per_m2=slope_sd_per_m2)
    return torch.cat([zeros, bend0[_KNOTS]]), inv_var


def _bend_prior_constants(dt: torch.dtype, dev: Any, *, knot_sd_m: float, curvature_sd_per_m: float,
                          slope_sd_per_m2: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_bend_prior`'s constants: ``(zeros (6,), inverse variances (8,))``, made once per
    settings and device."""
    def make() -> tuple[torch.Tensor, torch.Tensor]:
        sd = torch.tensor([curvature_sd_per_m, slope_sd_per_m2, slope_sd_per_m2] * 2 + [knot_sd_m] * 2, dtype=dt,
                          device=dev)
        return torch.zeros(6, dtype=dt, device=dev), 1.0 / (sd * sd)

    key = (dt, str(dev), float(curvature_sd_per_m), float(slope_sd_per_m2), float(knot_sd_m))
    return _cached(_BEND_PRIORS, key, make, 16)


#: :func:`_bend_prior`'s constants by settings and device
_BEND_PRIORS: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}
#: :func:`fit_surface_bend`'s inverse variances with the second component scaled, by the prior's
#: (held) and the scale
_SCALED_PRIORS: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}


def _clamp_knots(bend: torch.Tensor, length_m: float, min_gap_m: float) -> torch.Tensor:
    st = bend[6].clamp(0.0, length_m - 2 * min_gap_m)
    sb = torch.maximum(bend[7], st + min_gap_m).clamp(max=length_m)
    return torch.cat([bend[:6], st.reshape(1), sb.reshape(1)])


def fit_to_vertices(rest: torch.Tensor, target: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor,
                    bend: torch.Tensor | None = None, *, length_m: float, weights: torch.Tensor | None = None,
                    iterations: int = 6, reference_m: float = 0.6, table_samples: int = 129,
                    knot_sd_m: float = 0.3, min_gap_m: float = 0.05, arc_m: torch.Tensor | None = None,
                    bottom_knot_candidates_m: tuple[float, ...] = (0.40, 0.45, 0.50, 0.55, 0.60, 0.65, 0.70, 0.75, 0.80),
                    candidate_iterations: int = 4, use_kernels: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The pose and bend whose bent template best matches ``target`` vertex by vertex (least squares).

    Turns a bent surface of another model (the curve route's plane-section skin, the FEM's) into
    this model's parameters: the start of :func:`fit_surface_bend`.

    Args:
        rest: (V, 3) rest template, template frame, metres. target: (V, 3) bent surface, world metres.
        rotation, translation: (3, 3), (3,) start pose (template -> world).
        bend: (8,) start bend (``None``: straight, knots at 0.05 and 0.55 m).
        weights: (V,) per-vertex weights (``None``: all 1).
        arc_m: (V,) the vertices' arc lengths (:func:`deform_template`).
        bottom_knot_candidates_m: without a start bend, each of these bottom knots is fitted for
            ``candidate_iterations`` and the best continues: the cost has a minimum per knot (the
            hinge's slopes trade against the knot; from 0.55 m a true knot at 0.68 m stopped at 0.65 m,
            0.3 deg off in A-B).

    Returns:
        ``(rotation (3, 3), translation (3,), bend (8,))`` float64.
    """
    if bend is None and bottom_knot_candidates_m:
        fits, costs = [], []
        plan = None
        if use_kernels and candidate_iterations > 0 and rest.dtype == torch.float64 and _use_kernels(
                rest, rest.new_zeros(N_BEND), arc_m):
            plan = _vertex_fit_plan(rest, arc_m, length_m=length_m, reference_m=reference_m,
                                    table_samples=table_samples, min_gap_m=min_gap_m)
            plan = plan if plan.fused else None
        if plan is not None and iterations > 0 and _VERTEX_FIT_ONE_REPLAY:  # candidates and best fit: one replay
            dt, dev = torch.float64, rest.device
            w = plan.ones if weights is None else weights.to(dev, dt)  # (the plan's: its sums kept across calls)
            _, inv_var = _bend_prior_constants(dt, dev, knot_sd_m=knot_sd_m, curvature_sd_per_m=10.0,
                                               slope_sd_per_m2=50.0)
            return plan.run_candidates(target.to(dev, dt), rotation.to(dev, dt), translation.to(dev, dt), w, inv_var,
                                       bottom_knot_candidates_m, candidate_iterations, iterations)
        if plan is not None:  # the candidates' fits and costs in the plan's graphs: no torch op between
            dt, dev = torch.float64, rest.device
            tgt = target.to(dev, dt)
            R0, t0 = rotation.to(dev, dt), translation.to(dev, dt)
            w = torch.ones(rest.shape[0], dtype=dt, device=dev) if weights is None else weights.to(dev, dt)
            starts = torch.zeros((len(bottom_knot_candidates_m), N_BEND), dtype=dt, device=dev)
            starts[:, 6] = 0.05
            starts[:, 7] = torch.tensor([float(x) for x in bottom_knot_candidates_m], dtype=dt)
            mean, inv_var = _bend_prior(starts[0], knot_sd_m=knot_sd_m, curvature_sd_per_m=10.0, slope_sd_per_m2=50.0)
            means = mean.expand(starts.shape[0], -1).clone()
            means[:, 6:] = starts[:, 6:]  # the prior's mean: the start's knots (as a fresh call's)
            for k in range(starts.shape[0]):
                fits.append(plan.run(tgt, R0, t0, starts[k], w, means[k], inv_var, candidate_iterations,
                                     with_cost=True))
        else:
            for sb in bottom_knot_candidates_m:
                start = torch.tensor([0.0] * 6 + [0.05, float(sb)], dtype=torch.float64, device=rest.device)
                R, t, b = fit_to_vertices(rest, target, rotation, translation, start, length_m=length_m,
                                          weights=weights, iterations=candidate_iterations, reference_m=reference_m,
                                          table_samples=table_samples, knot_sd_m=knot_sd_m, min_gap_m=min_gap_m,
                                          arc_m=arc_m, use_kernels=use_kernels)
                v, _ = deform_template(rest.to(torch.float64), b, length_m=length_m, reference_m=reference_m,
                                       table_samples=table_samples, arc_m=arc_m, sections=False)
                e = (v @ R.T + t - target.to(rest.device, torch.float64)).square().sum(-1)
                fits.append((R, t, b, (e if weights is None else e * weights.to(e)).sum()))
        # the lowest cost, the first of equal ones, chosen on the device (a NaN cost never): no host
        # read per candidate
        Rs, ts, bs, costs = zip(*fits)
        k = torch.argmin(torch.nan_to_num(torch.stack(costs), nan=float("inf")))
        rotation, translation, bend = torch.stack(Rs)[k], torch.stack(ts)[k], torch.stack(bs)[k]
    dt, dev = torch.float64, rest.device
    rest = rest.to(dt)
    target = target.to(dev, dt)
    R, t = rotation.to(dev, dt), translation.to(dev, dt)
    b = torch.tensor([0.0] * 6 + [0.05, 0.55], dtype=dt, device=dev) if bend is None else bend.to(dev, dt)
    w = torch.ones(rest.shape[0], dtype=dt, device=dev) if weights is None else weights.to(dev, dt)
    mean, inv_var = _bend_prior(b, knot_sd_m=knot_sd_m, curvature_sd_per_m=10.0, slope_sd_per_m2=50.0)
    prior_w = 1e-6 * w.sum()  # a whisper: keeps unidentified knots (a straight stick) where they are
    if use_kernels and _use_kernels(rest, b, arc_m) and iterations > 0:
        return _vertex_fit_kernels(rest, target, R, t, b, w, mean, inv_var, iterations=iterations,
                                   length_m=length_m, reference_m=reference_m, table_samples=table_samples,
                                   min_gap_m=min_gap_m, arc_m=arc_m)
    zero = torch.zeros(14, dtype=dt, device=dev)
    for _ in range(iterations):
        centre = (rest @ R.T + t).mean(0)

        def residual(deltas: torch.Tensor) -> torch.Tensor:
            x = _posed_batch(rest, R, t, centre, b, deltas, length_m, reference_m, table_samples, arc_m)
            return (x - target).reshape(deltas.shape[0], -1)

        r, J = _jacobian(residual, zero)
        ww = w.repeat_interleave(3)
        A = (J * ww[:, None]).T @ J
        g = (J * (ww * r)[:, None]).sum(0)
        prior = torch.cat([torch.zeros(6, dtype=dt, device=dev), prior_w * inv_var])
        g = g + torch.cat([torch.zeros(6, dtype=dt, device=dev), prior_w * inv_var * (b - mean)])
        A = A + torch.diag(prior + 1e-9 * torch.diagonal(A).clamp_min(1e-12))
        delta = -torch.linalg.solve(A, g)
        R, t = _fold(R, t, centre, delta)
        b = _clamp_knots(b + delta[6:], length_m, min_gap_m)
    return R, t, b



#: the kernel fit's ``nearest`` passes paired by ``surface_nearest_pairs_kernel`` (no host read):
#: ``None`` on CUDA, the torch pairing on the CPU; True / False force it (tests)
_NEAREST_PAIRS_KERNEL: bool | None = None
#: the kernel fit's normal equations by ``surface_normal_equations_kernel`` (fixed buffers): ``None``
#: on CUDA, torch's matmul on the CPU; True / False force it (tests)
_NORMAL_EQUATIONS_KERNEL: bool | None = None


def _nearest_points(a: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each of ``a`` (F, 3)'s nearest point of ``p`` (N, 3), N > 0: ``(distance (F,), index (F,))``.
    CPU: a k-d tree of ``p`` (the pipeline's shapes, ~1,200 vertices against ~700 points: 1.1
    against 12.4 ms a call for torch's full distance matrix on the 2-core VM, the same indices;
    16 calls a frame); elsewhere the matrix."""
    if a.device.type == "cpu" and p.shape[0] > 0:
        from scipy.spatial import cKDTree

        d, j = cKDTree(p.detach().to(torch.float64).numpy()).query(a.detach().to(torch.float64).numpy(), k=1)
        return torch.from_numpy(d).to(a.dtype), torch.from_numpy(j)
    return torch.cdist(a, p).min(dim=1)


def _nearest_pairs(v: torch.Tensor, n: torch.Tensor, usable: torch.Tensor, p: torch.Tensor, eye: torch.Tensor,
                   radius: float, occluder_m: float) -> tuple:
    """The ``nearest`` pairing of :func:`fit_surface_bend`: each usable camera-facing vertex of ``v``
    (normals ``n``) with its nearest cloud point. Returns ``(facing (V,), fi (F,), q (F, 3), normals
    (F, 3), residuals (F,), residuals / radius (F,), within the cut-off and not an occluder (F,))``,
    ``fi`` None (and the rest None) when no vertex faces the camera."""
    ray = v - eye
    ray = ray / ray.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    facing = usable & ((n * ray).sum(-1) < 0.0)
    fi = facing.nonzero()[:, 0]
    if fi.numel() == 0:
        return facing, None, None, None, None, None, None
    dist, j = _nearest_points(v[fi], p)
    q = p[j]
    vf, nf, rf = v[fi], n[fi], ray[fi]
    front = ((q - vf) * rf).sum(-1) < -occluder_m
    r = ((vf - q) * nf).sum(-1)
    u = r / radius
    return facing, fi, q, nf, r, u, ~front & (dist < radius) & (u.abs() < 1.0)


class _KernelFit:
    """The state and buffers of a fit's Gauss-Newton iterations as Warp kernels, allocated once per
    fit: the pose and bend (the step kernel updates them in place), the 15 forward-difference
    evaluations' bends, centreline tables and posed vertices, and the normal equations. Launches are
    recorded once (:meth:`record`: a Warp launch packs its arguments on each call, ~0.2 ms of host
    time with 20 of them on the H200) and replayed each iteration."""

    def __init__(self, rest: torch.Tensor, arc: torch.Tensor | None, R: torch.Tensor, t: torch.Tensor,
                 b: torch.Tensor, *, length_m: float, reference_m: float, table_samples: int,
                 state: torch.Tensor | None = None) -> None:
        """``state``: a (20,) float64 buffer to hold the pose and bend (R 9, t 3, bend 8; else new ones)."""
        from stickwarp.kernels import surface as KS

        self.KS = KS
        dt, dev = torch.float64, rest.device
        self.device, (self.wdev, self.stream) = dev, _warp_target(dev)
        self.length_m, self.reference_m = float(length_m), float(reference_m)
        self.step_m = self.length_m / (table_samples - 1)
        V = rest.shape[0]
        if state is None:
            state = torch.empty(20, dtype=dt, device=dev)
        state.copy_(torch.cat([R.to(dt).reshape(9), t.to(dt).reshape(3), b.to(dt)]))
        self.state = state
        self.R3, self.t3, self.b = state[:9].view(1, 3, 3), state[9:12].view(1, 3), state[12:20]
        self.R, self.t = self.R3[0], self.t3[0]  # views of the state the step kernel writes
        self.rest = rest.contiguous()
        self.arc = (self.rest[:, 2].clamp(0.0, self.length_m) if arc is None else arc.to(dev, dt)).contiguous()
        self.h = torch.tensor(_FD_STEPS, dtype=dt, device=dev)
        self.deltas = torch.cat([torch.zeros(1, 14, dtype=dt, device=dev), torch.diag(self.h)])
        self.bends15 = torch.empty((15, N_BEND), dtype=dt, device=dev)
        self.posed = torch.zeros((15, V, 3), dtype=dt, device=dev)
        self.centre = torch.empty((1, 3), dtype=dt, device=dev)
        self.A = torch.empty((14, 14), dtype=dt, device=dev)
        self.g = torch.empty(14, dtype=dt, device=dev)
        self.wsum = torch.empty(1, dtype=dt, device=dev)
        table = torch.empty((15, table_samples, 3), dtype=dt, device=dev)
        self._keep = [table, self.deltas[:, :6].contiguous()]  # the Warp views below share their memory
        self.W = {name: wp.from_torch(x, dtype=dtype) for name, x, dtype in (
            ("rest", self.rest, wp.vec3d), ("arc", self.arc, wp.float64), ("table", table, wp.vec3d),
            ("posed", self.posed, wp.vec3d), ("R", self.R3, wp.mat33d), ("t", self.t3, wp.vec3d),
            ("centre", self.centre, wp.vec3d), ("pose_deltas", self._keep[1], wp.float64),
            ("A", self.A, wp.float64), ("g", self.g, wp.float64), ("wsum", self.wsum, wp.float64),
            ("b", self.b, wp.float64), ("bends15", self.bends15, wp.float64),
            ("pose_deltas_full", self.deltas, wp.float64))}
        self._table15 = self.record_table(self.W["bends15"], self.W["table"])

    def record(self, kernel, dim, inputs: list, outputs: list, block_dim: int | None = None):
        return wp.launch(kernel, dim=dim, device=self.wdev, inputs=inputs, outputs=outputs, record_cmd=True,
                         block_dim=block_dim)

    def record_table(self, bends: Any, table: Any) -> "_Launches":
        """The recorded centreline table (K, T) of the bends (K, 8): the tangents, then their sums."""
        K, T = table.shape
        lanes = _table_lanes(self.device, T)
        tangents = torch.empty((K, T, 3), dtype=torch.float64, device=self.device)
        tangents_w = wp.from_torch(tangents, dtype=wp.vec3d)
        return _Launches(self.record(self.KS.surface_centreline_tangents_kernel, (K, T),
                                     [bends, wp.float64(self.length_m), wp.float64(self.reference_m)], [tangents_w]),
                         self.record(self.KS.surface_centreline_table_kernel, K * lanes,
                                     [tangents_w, wp.float64(self.length_m), lanes], [table],
                                     block_dim=lanes if lanes > 1 else None),
                         keep=tangents)

    def posed_inputs(self, used) -> list:
        """The inputs of ``surface_posed_used_kernel`` for the vertices flagged in ``used`` (Warp int32)."""
        f64 = wp.float64
        W = self.W
        return [W["rest"], W["arc"], W["bends15"], W["table"], f64(self.reference_m), f64(self.step_m), W["R"], W["t"],
                W["centre"], W["pose_deltas"], used]

    def record_step(self, inv_var: torch.Tensor, mean: torch.Tensor, *, prior_scale_sq: float, damping: float,
                    relative_damping: bool, min_gap_m: float, load_arc_m: float | None = None,
                    load_curvature_sd_per_m: float = 1.0, pose_inv_var: torch.Tensor | None = None,
                    R_start: torch.Tensor | None = None, t_start: torch.Tensor | None = None,
                    c_rest: torch.Tensor | None = None):
        """The recorded ``surface_gn_step_kernel`` with a fit's priors and damping."""
        dt, dev, f64 = torch.float64, self.device, wp.float64
        use_pose = pose_inv_var is not None
        pose = [pose_inv_var if use_pose else torch.zeros(6, dtype=dt, device=dev),
                (R_start if use_pose else torch.eye(3, dtype=dt, device=dev)).to(dt).reshape(1, 3, 3).contiguous(),
                (t_start if use_pose else torch.zeros(3, dtype=dt, device=dev)).to(dt).reshape(1, 3).contiguous(),
                (c_rest if use_pose else torch.zeros(3, dtype=dt, device=dev)).to(dt).reshape(1, 3).contiguous(),
                inv_var.contiguous(), mean.contiguous()]
        self._keep += pose
        W = self.W
        lanes = _GN_STEP_LANES if dev.type == "cuda" else 1
        return self.record(
            self.KS.surface_gn_step_kernel, lanes,
            [W["A"], W["g"], W["wsum"], wp.from_torch(pose[4], dtype=wp.float64), wp.from_torch(pose[5], dtype=wp.float64),
             f64(prior_scale_sq), int(load_arc_m is not None), f64(0.0 if load_arc_m is None else load_arc_m),
             f64(1.0 / load_curvature_sd_per_m ** 2), f64(self.reference_m), int(use_pose),
             wp.from_torch(pose[0], dtype=wp.float64), wp.from_torch(pose[1], dtype=wp.mat33d),
             wp.from_torch(pose[2], dtype=wp.vec3d), wp.from_torch(pose[3], dtype=wp.vec3d), f64(damping),
             int(relative_damping), f64(self.length_m), f64(min_gap_m), lanes, W["centre"]],
            [W["R"], W["t"], W["b"]], block_dim=lanes if lanes > 1 else None)

    def tables(self) -> None:
        """The 15 evaluations' bends (the state's plus each forward-difference step) and their tables."""
        torch.add(self.b, self.deltas[:, 6:], out=self.bends15)
        self._table15.launch()

    def record_normal_equations(self, r_jac: torch.Tensor, w: torch.Tensor, r: torch.Tensor, stats: torch.Tensor,
                                weight_sum: torch.Tensor | None = None) -> "_Launches":
        """The recorded ``surface_normal_equations_kernel`` (block partial sums) and its in-order sum
        of fixed buffers: ``A``, ``g`` and the weight sum in the fit's state (or in ``weight_sum``,
        (1,)), ``stats`` (2,) = [pairs, sum w r^2]. CUDA: a block of 32 lanes per entry and part of
        the pairs, about :data:`_NE_PAIRS_PER_THREAD` pairs a thread (one block of 32 over all pairs
        took 0.37 ms a launch on an H100, a third of the curve stage's GPU time); CPU: one lane per
        entry, the pairs in order."""
        cuda = self.device.type == "cuda"
        lanes = 32 if cuda else 1
        parts = max(1, min(_NE_MAX_BLOCKS, -(-int(w.shape[0]) // (lanes * _NE_PAIRS_PER_THREAD)))) if cuda else 1
        partial = torch.empty((parts, 122), dtype=torch.float64, device=self.device)
        partial_w = wp.from_torch(partial, dtype=wp.float64)
        ws = self.W["wsum"] if weight_sum is None else wp.from_torch(weight_sum, dtype=wp.float64)
        sums = wp.launch(self.KS.surface_normal_equations_kernel, dim=parts * 122 * lanes, block_dim=lanes if cuda else None,
                         device=self.wdev, record_cmd=True,
                         inputs=[wp.from_torch(r_jac, dtype=wp.float64), wp.from_torch(r, dtype=wp.float64),
                                 wp.from_torch(w, dtype=wp.float64), wp.from_torch(self.h, dtype=wp.float64), lanes],
                         outputs=[partial_w])
        total = wp.launch(self.KS.surface_normal_equations_sum_kernel, dim=122, device=self.wdev, record_cmd=True,
                          inputs=[partial_w], outputs=[self.W["A"], self.W["g"], ws, wp.from_torch(stats, dtype=wp.float64)])
        return _Launches(sums, total, keep=partial)

    def normal_equations(self, r_jac: torch.Tensor, w: torch.Tensor, r: torch.Tensor) -> None:
        """``A = J^T W J`` and ``g = J^T W r`` from the 15 evaluations' residuals ``r_jac`` (15, M)."""
        J = ((r_jac[1:] - r_jac[0]) / self.h[:, None]).T
        Jw = J * w[:, None]
        torch.matmul(Jw.T, J, out=self.A)
        torch.matmul(Jw.T, r, out=self.g)


class _Launches:
    """Recorded launches run in order as one (``launch()``), with the buffers they use kept alive."""

    def __init__(self, *launches: Any, keep: Any = None) -> None:
        self.launches, self._keep = launches, keep

    def launch(self) -> None:
        for launch in self.launches:
            launch.launch()


def _capture(wdev: Any, launch: "callable", what: str) -> Any:
    """One CUDA graph of ``launch()``'s kernels, launched once (the call's work is done), or ``None``
    after a warning where the capture fails (the caller then launches the kernels directly)."""
    try:
        with wp.ScopedCapture(device=wdev, force_module_load=False) as capture:
            launch()
    except Exception as exc:  # noqa: BLE001 - any failure: the launched path gives the same results
        import warnings

        warnings.warn(f"surface fit: the CUDA graph capture of {what} failed ({type(exc).__name__}: {exc}); its "
                      f"kernels are launched directly (STICKWARP_CUDA_GRAPHS=0 skips the capture)", RuntimeWarning,
                      stacklevel=4)
        return None
    wp.capture_launch(capture.graph)
    return capture.graph


def _input_changed(last_inputs: dict, name: str, x: torch.Tensor) -> bool:
    """Whether a plan's input ``name`` differs from its last call's (another tensor, or written
    since); ``last_inputs`` holds the tensor, so its identity is not reused."""
    key = (x.data_ptr(), x._version, tuple(x.shape), x.dtype)
    last = last_inputs.get(name)
    if last is not None and last[0] is x and last[1] == key:
        return False
    last_inputs[name] = (x, key)
    return True


class _VertexFitPlan:
    """:func:`fit_to_vertices`' kernel state and recorded launches for one template, kept across
    calls (the pipeline makes six a frame on the same template: each built its :class:`_KernelFit`
    and recorded its launches again, ~20 torch ops and ~0.2 ms of host time a recorded launch on
    the H200). A call copies its start, prior and weights into the plan's buffers; the arithmetic is
    that of a fresh fit."""

    def __init__(self, rest: torch.Tensor, arc_m: torch.Tensor | None, *, length_m: float, reference_m: float,
                 table_samples: int, min_gap_m: float) -> None:
        dt, dev = torch.float64, rest.device
        V = rest.shape[0]
        self.fit = fit = _KernelFit(rest, arc_m, torch.eye(3, dtype=dt, device=dev), torch.zeros(3, dtype=dt, device=dev),
                                    torch.zeros(N_BEND, dtype=dt, device=dev), length_m=length_m,
                                    reference_m=reference_m, table_samples=table_samples)
        self.inv_var = torch.empty(N_BEND, dtype=dt, device=dev)
        self.mean = torch.empty(N_BEND, dtype=dt, device=dev)
        self.ww = torch.empty(3 * V, dtype=dt, device=dev)
        self._everything = torch.ones(V, dtype=torch.int32, device=dev)
        self.run_posed = fit.record(fit.KS.surface_posed_used_kernel, (15, V),
                                    fit.posed_inputs(wp.from_torch(self._everything, dtype=wp.int32)), [fit.W["posed"]])
        # fit_to_vertices' prior (k = 1e-6 sum(w)) and damping (1e-9 of each diagonal entry)
        self.run_step = fit.record_step(self.inv_var, self.mean, prior_scale_sq=1e-6, damping=1e-9,
                                        relative_damping=True, min_gap_m=min_gap_m)
        self.ne_kernel = dev.type == "cuda" if _NORMAL_EQUATIONS_KERNEL is None else bool(_NORMAL_EQUATIONS_KERNEL)
        self.r_buf = torch.empty((15, V, 3), dtype=dt, device=dev)
        if self.ne_kernel:  # one recorded launch for the normal equations (the prior's weight sum stays sum(w))
            r_flat = self.r_buf.view(15, -1)
            self._scratch = torch.empty(3, dtype=dt, device=dev)
            self.run_ne = fit.record_normal_equations(r_flat, self.ww, r_flat[0], self._scratch[1:],
                                                      weight_sum=self._scratch[:1])
        # CUDA: the whole iteration as launches (the centre and the residuals too, no torch op), the
        # iterations of a call replayed as one CUDA graph per count (host time a call ~1 ms -> a copy
        # of the start and one graph launch); the CPU keeps the torch ops' rounding
        fused = dev.type == "cuda" if _VERTEX_FIT_FUSED is None else bool(_VERTEX_FIT_FUSED)
        self.fused = fused and self.ne_kernel
        self._graphs: dict[tuple, Any] = {}  # (iterations, with_cost) or a candidates' key -> captured graph
        self._candidate_launches: dict[tuple, list] = {}
        self._keep_candidates: list = []  # the candidates' buffers the recorded launches use
        self._start_pose = torch.empty(12, dtype=dt, device=dev)
        self.ones = torch.ones(V, dtype=dt, device=dev)  # the weights of a call without any
        self._last_inputs: dict[str, tuple[torch.Tensor, tuple]] = {}
        self._eager_counts: set[tuple] = set()
        if self.fused:
            from stickwarp.device import cuda_graphs_allowed

            self.use_graph = dev.type == "cuda" and cuda_graphs_allowed()
            self.target = torch.empty((V, 3), dtype=dt, device=dev)
            self.rest_mean = fit.rest.mean(0, keepdim=True)
            W, KS = fit.W, fit.KS
            self.iteration = [
                fit.record(KS.surface_vertex_prepare_kernel, (15, N_BEND),
                           [W["b"], wp.from_torch(fit.deltas, dtype=wp.float64),
                            wp.from_torch(self.rest_mean, dtype=wp.vec3d), W["R"], W["t"]],
                           [W["bends15"], W["centre"]]),
                fit._table15,
                self.run_posed,
                fit.record(KS.surface_vertex_residual_kernel, (15, V),
                           [W["posed"], wp.from_torch(self.target, dtype=wp.vec3d)],
                           [wp.from_torch(self.r_buf, dtype=wp.vec3d)]),
                self.run_ne,
                self.run_step,
            ]
            # the state's cost after the last step: the same evaluation without the step (the
            # normal equations' stats[1] = sum w |v - target|^2; A and g are recomputed by any next call)
            self.evaluation = self.iteration[:-1]

    def run(self, target: torch.Tensor, R: torch.Tensor, t: torch.Tensor, b: torch.Tensor, w: torch.Tensor,
            mean: torch.Tensor, inv_var: torch.Tensor, iterations: int, with_cost: bool = False) -> tuple:
        """``(R, t, b)`` after ``iterations`` steps from the given start (copies); ``with_cost``
        (fused plans only): and the weighted squared vertex distance at the result, () tensor."""
        if with_cost and not self.fused:
            raise ValueError("_VertexFitPlan.run: with_cost needs the fused iterations")
        fit = self.fit
        V = fit.rest.shape[0]
        fit.R3.copy_(R.reshape(1, 3, 3))
        fit.t3.copy_(t.reshape(1, 3))
        fit.b.copy_(b)
        self.mean.copy_(mean)
        if self._changed("inv_var", inv_var):
            self.inv_var.copy_(inv_var)
        if self._changed("w", w):
            fit.wsum.copy_(w.sum().reshape(1))
            self.ww.copy_(w.repeat_interleave(3))
        fresh_target = self._changed("target", target)
        target = target.reshape(1, V, 3)
        with wp.ScopedStream(_warp_target(fit.device)[1], sync_enter=False):  # torch's stream now (a plan outlives one)
            if self.fused:
                if fresh_target:
                    self.target.copy_(target[0])
                self._iterate(int(iterations), with_cost)
                out = (fit.R.clone(), fit.t.clone(), fit.b.clone())
                return (*out, self._scratch[2].clone()) if with_cost else out
            for _ in range(iterations):
                torch.mean(fit.rest @ fit.R.T + fit.t, 0, keepdim=True, out=fit.centre)
                fit.tables()
                self.run_posed.launch()
                if self.ne_kernel:
                    torch.sub(fit.posed, target, out=self.r_buf)
                    self.run_ne.launch()
                else:
                    r = (fit.posed - target).reshape(15, -1)
                    fit.normal_equations(r, self.ww, r[0])
                self.run_step.launch()
        # the plan's state is the next call's: the caller gets copies
        return fit.R.clone(), fit.t.clone(), fit.b.clone()

    def run_candidates(self, target: torch.Tensor, R: torch.Tensor, t: torch.Tensor, w: torch.Tensor,
                       inv_var: torch.Tensor, bottom_knots_m: tuple[float, ...], candidate_iterations: int,
                       iterations: int) -> tuple:
        """:func:`fit_to_vertices` without a start bend, in one replay (fused plans only): each bottom
        knot's candidate (straight, top knot 0.05 m) ``candidate_iterations`` steps from the pose
        ``(R, t)`` and its cost, the lowest-cost candidate then ``iterations`` more steps with its
        knots as the prior's mean. The kernels of :meth:`run`'s calls, one per candidate and one
        from the best, in the same order (the same bits); candidates chosen on the device. Returns
        ``(R, t, b)`` copies."""
        if not self.fused:
            raise ValueError("_VertexFitPlan.run_candidates: needs the fused iterations")
        fit = self.fit
        knots = tuple(float(x) for x in bottom_knots_m)
        key = ("candidates", knots, int(candidate_iterations), int(iterations))
        launches = self._candidate_launches.get(key)
        if launches is None:
            launches = self._candidate_launches[key] = self._record_candidates(knots, int(candidate_iterations),
                                                                             int(iterations))
        self._start_pose[:9].copy_(R.reshape(9))
        self._start_pose[9:].copy_(t.reshape(3))
        if self._changed("inv_var", inv_var):
            self.inv_var.copy_(inv_var)
        if self._changed("w", w):
            fit.wsum.copy_(w.sum().reshape(1))
            self.ww.copy_(w.repeat_interleave(3))
        if self._changed("target", target):
            self.target.copy_(target.reshape(-1, 3))
        with wp.ScopedStream(_warp_target(fit.device)[1], sync_enter=False):
            self._replay(key, lambda: [launch.launch() for launch in launches])
        return fit.R.clone(), fit.t.clone(), fit.b.clone()

    def _record_candidates(self, knots: tuple[float, ...], candidate_iterations: int, iterations: int) -> list:
        """The launches of :meth:`run_candidates` for one set of candidates and counts."""
        fit = self.fit
        dt, dev = torch.float64, fit.device
        K = len(knots)
        starts = torch.zeros((K, N_BEND), dtype=dt, device=dev)
        starts[:, 6] = 0.05
        starts[:, 7] = torch.tensor(knots, dtype=dt, device=dev)
        means = torch.zeros_like(starts)
        means[:, 6:] = starts[:, 6:]  # the prior's mean: the start's knots (as a fresh call's)
        results = torch.empty((K, 21), dtype=dt, device=dev)
        self._keep_candidates.append((starts, means, results))
        W = {name: wp.from_torch(x, dtype=wp.float64) for name, x in (
            ("start_pose", self._start_pose), ("starts", starts), ("means", means), ("stats", self._scratch),
            ("state", fit.state), ("mean", self.mean), ("results", results))}

        def step(mode: int, k: int) -> Any:
            return fit.record(fit.KS.surface_vertex_candidate_kernel, 1, [mode, k, W["start_pose"], W["starts"],
                                                                          W["means"], W["stats"]],
                              [W["state"], W["mean"], W["results"]])

        launches = []
        for k in range(K):
            launches += [step(0, k)] + self.iteration * candidate_iterations + self.evaluation + [step(1, k)]
        return launches + [step(2, 0)] + self.iteration * iterations

    def _changed(self, name: str, x: torch.Tensor) -> bool:
        """Whether input ``name`` differs from the last call's (the candidates of one call share
        their target, weights and prior): :func:`_input_changed`."""
        return _input_changed(self._last_inputs, name, x)

    def _iterate(self, iterations: int, with_cost: bool) -> None:
        """``iterations`` fused iterations on the plan's buffers (and the result's evaluation):
        launched, or on CUDA from the second call of a kind on replayed as one captured graph (the
        first call loads the modules)."""
        self._replay((iterations, with_cost), lambda: self._launch(iterations, with_cost))

    def _replay(self, key: tuple, launch: "callable") -> None:
        """``launch()`` (the plan's recorded launches of one kind), or on CUDA from the second call of
        a kind on its captured graph."""
        graph = self._graphs.get(key)
        if graph is not None:
            wp.capture_launch(graph)
            return
        if self.use_graph and key in self._eager_counts:
            graph = _capture(self.fit.wdev, launch, "the vertex fit")
            if graph is not None:
                self._graphs[key] = graph
                return
            self.use_graph = False  # launched directly from now on: slower, the same results
        self._eager_counts.add(key)
        launch()

    def _launch(self, iterations: int, with_cost: bool) -> None:
        for _ in range(iterations):
            for launch in self.iteration:
                launch.launch()
        if with_cost:
            for launch in self.evaluation:
                launch.launch()


#: :class:`_VertexFitPlan` by template (the tensors' identity and version, the model's settings);
#: the plan holds its template, so a key's memory is not reused while it stands
_VERTEX_FIT_PLANS: dict[tuple, _VertexFitPlan] = {}
#: the plan's fused iterations (every step a Warp launch, CUDA graphs on CUDA): None = on CUDA only
_VERTEX_FIT_FUSED: bool | None = None
_VERTEX_FIT_PLANS_MAX = 4
#: :func:`fit_to_vertices`' bottom-knot candidates and the best one's fit as one replay of the fused
#: plan (:meth:`_VertexFitPlan.run_candidates`; ~80 torch ops and six graph launches a call before);
#: False: a plan call per candidate and one from the best (the same bits; tests)
_VERTEX_FIT_ONE_REPLAY = True


def _vertex_fit_kernels(rest: torch.Tensor, target: torch.Tensor, R: torch.Tensor, t: torch.Tensor, b: torch.Tensor,
                        w: torch.Tensor, mean: torch.Tensor, inv_var: torch.Tensor, *, iterations: int,
                        length_m: float, reference_m: float, table_samples: int, min_gap_m: float,
                        arc_m: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The iterations of :func:`fit_to_vertices` with the Jacobian's posed vertices and the damped
    step as Warp kernels (:class:`_KernelFit`, kept per template in a :class:`_VertexFitPlan`)."""
    plan = _vertex_fit_plan(rest, arc_m, length_m=length_m, reference_m=reference_m, table_samples=table_samples,
                            min_gap_m=min_gap_m)
    return plan.run(target, R, t, b, w, mean, inv_var, iterations)


def _vertex_fit_plan(rest: torch.Tensor, arc_m: torch.Tensor | None, *, length_m: float, reference_m: float,
                     table_samples: int, min_gap_m: float) -> _VertexFitPlan:
    """The template's :class:`_VertexFitPlan` (made on first use, kept in :data:`_VERTEX_FIT_PLANS`)."""
    key = (_tensor_key(rest), _tensor_key(arc_m), float(length_m), float(reference_m), int(table_samples), float(min_gap_m),
           _NORMAL_EQUATIONS_KERNEL, _VERTEX_FIT_FUSED)
    return _cached(_VERTEX_FIT_PLANS, key, lambda: _VertexFitPlan(rest, arc_m, length_m=length_m, reference_m=reference_m,
                                                                  table_samples=table_samples, min_gap_m=min_gap_m),
                   _VERTEX_FIT_PLANS_MAX)


#: :func:`fit_surface_bend`'s iterations replayed as CUDA graphs (:class:`_SurfaceFitPlan`): ``None``
#: (the default) on CUDA, where every step is a kernel; False: off; True forces it (tests: the CPU
#: replays Warp's CPU graphs, bit-equal to the launched path over whole shots). Its CUDA frame losses
#: (2026-12-22) came from two torch temporaries made inside the capture (captured with the launches:
#: every replay wrote into memory torch had handed out since); fixed in session 13, and the graphs are
#: cut at the ray mesh's refits. Then, on an H100 at a 90 ms frame, it gained 1 % and its rows differed
#: from the launched path's, so it stayed off. On an H100 on 2026-12-25 (perf/device/surface_graph_check.py,
#: slap seed 0, 24 frames) it ran 57.0 ms a frame against 62.4 launched (curve stage 30.6 against
#: 35.8), 24/24 ok, and bend.csv's 25 rows were equal to the launched path's.
_SURFACE_FIT_GRAPH: bool | None = None
#: :class:`_SurfaceFitPlan` by template and fit settings (the plan holds its tensors: no identity reused)
_SURFACE_FIT_PLANS: dict[tuple, "_SurfaceFitPlan"] = {}
_SURFACE_FIT_PLANS_MAX = 4


def release_cached_plans() -> None:
    """Drops every cached per-template plan and constant (the fits' and the deform's plans, the
    corner tables, the scaled priors). Their keys are tensors' identities, which no later shot
    shares: :func:`~stickwarp.pipeline.run_shot` calls this when a shot ends, so that a batch does
    not keep the last four shots' plans and templates. (A batch's device memory grew 36 MiB a shot on
    an H200 without it, but 32 MiB a shot on an H100 with it: most of that was torch's cuBLAS
    workspace of a new stream a shot, see :func:`stickwarp.device.shared_stream`.)"""
    for cache in (_DEFORM_PLANS, _ON_AXIS, _GLOVE_ARCS, _CORNER_TABLES, _SCALED_PRIORS, _VERTEX_FIT_PLANS,
                  _SURFACE_FIT_PLANS):
        cache.clear()


#: the normal equations' kernel on CUDA: pairs a thread (a block of 32 lanes per entry and part of
#: the pairs, at most _NE_MAX_BLOCKS parts; their partial sums added in order by a second launch)
_NE_PAIRS_PER_THREAD = 8
#: threads per vertex of the ``nearest`` pairing's scan of the cloud on CUDA (``surface_nearest_pairs_kernel``)
_NEAREST_LANES = 32
_NE_MAX_BLOCKS = 64
#: threads of the Gauss-Newton step's block on CUDA (``surface_gn_step_kernel``: a row of its 14 x 14 factor a lane)
_GN_STEP_LANES = 16
#: the graph plan's smallest point capacity; it doubles past it (a new capacity is captured again)
_SURFACE_FIT_MIN_CAPACITY = 1024


class _SurfaceFitPlan:
    """The Gauss-Newton iterations of :func:`fit_surface_bend` as Warp kernels (:class:`_KernelFit`)
    for one template and one set of fit settings, kept across calls: the pairing (``raycast``, and
    ``nearest`` with :data:`_NEAREST_PAIRS_KERNEL`), the residuals of the Jacobian's 15 evaluations
    and the damped step, the state updated in place on the device (no host sync in an iteration).
    An iteration without a pair leaves the state as it is (the torch loop ends the pass there; the
    same result).

    The pipeline makes two fits a frame on one template: each built its buffers, its ray mesh and
    ~170 recorded launches again (~30 torch ops of set-up, ~0.2 ms of host time a recorded launch on
    the H200). A plan allocates and records once; a call copies its start, prior, viewpoint and
    points into the plan's buffers, and the ray mesh is built from the call's start, as a fresh
    fit's. The points live in buffers of a capacity (a power of two, grown when a call has more;
    a device-side count: the kernels skip the tail and the torch ops read the live rows, so the
    sums are those of the live points), so a frame allocates and records nothing.

    With :data:`_SURFACE_FIT_GRAPH` (every step a kernel; on CUDA by default: see there) the mesh is
    built once and refitted, and a call's iterations and result cost are **replayed graphs**, cut
    at the mesh's refits (which run between them): ~19 host calls a fit instead of ~170 (captured
    on the second call of a capacity; a failed capture warns and launches directly)."""

    def __init__(self, rest: torch.Tensor, n_rest: torch.Tensor, arc: torch.Tensor | None, usable_i: torch.Tensor,
                 faces: torch.Tensor | None, *, passes: tuple[str, ...], radii_m: tuple[float, ...],
                 iterations_per_radius: int, occluder_m: float, damping: float, prior_scale_m: float,
                 load_arc_m: float | None, load_curvature_sd_per_m: float, pose_inv_var: torch.Tensor | None,
                 length_m: float, reference_m: float, table_samples: int, min_gap_m: float, misses: bool) -> None:
        from stickwarp.device import cuda_graphs_allowed

        dt, dev, f64 = torch.float64, rest.device, wp.float64
        self.passes, self.radii = tuple(passes), tuple(float(r) for r in radii_m)
        self.iterations = int(iterations_per_radius)
        self.occluder, self.misses = float(occluder_m), bool(misses)
        self.reference_m, self.length_m = float(reference_m), float(length_m)
        V = rest.shape[0]
        # the result in one buffer (one copy out): R (9), t (3), bend (8), inliers, rms, cost
        self.out = torch.zeros(23, dtype=dt, device=dev)
        self.out_init = torch.tensor([0.0, float("nan")], dtype=dt, device=dev)
        fit = self.fit = _KernelFit(rest, arc, torch.eye(3, dtype=dt, device=dev), torch.zeros(3, dtype=dt, device=dev),
                                    torch.zeros(N_BEND, dtype=dt, device=dev), length_m=length_m,
                                    reference_m=reference_m, table_samples=table_samples, state=self.out[:20])
        KS, W = fit.KS, fit.W
        self.start_pose = torch.zeros(12, dtype=dt, device=dev)  # the pose prior's R_start (9), t_start (3)
        self.mean = torch.empty(N_BEND, dtype=dt, device=dev)
        self.inv_var = torch.empty(N_BEND, dtype=dt, device=dev)
        self.eye = torch.zeros((1, 3), dtype=dt, device=dev)
        self.run_step = fit.record_step(self.inv_var, self.mean, prior_scale_sq=prior_scale_m ** 2, damping=damping,
                                        relative_damping=False, min_gap_m=min_gap_m, load_arc_m=load_arc_m,
                                        load_curvature_sd_per_m=load_curvature_sd_per_m, pose_inv_var=pose_inv_var,
                                        R_start=self.start_pose[:9].view(1, 3, 3), t_start=self.start_pose[9:].view(1, 3),
                                        c_rest=rest.mean(0))
        # the bent template posed in the world (zero increment about a zero centre); its sections for
        # the nearest passes' normals
        self.v_buf = torch.empty((1, V, 3), dtype=dt, device=dev)
        self.Q_buf = torch.empty((1, V, 3, 3), dtype=dt, device=dev)
        table1 = torch.empty((1, table_samples, 3), dtype=dt, device=dev)
        self._consts = (table1, torch.zeros((1, 3), dtype=dt, device=dev), torch.zeros((1, 6), dtype=dt, device=dev))
        self.v = self.v_buf[0]
        b_w, table1_w = wp.from_torch(fit.b.view(1, N_BEND), dtype=wp.float64), wp.from_torch(table1, dtype=wp.vec3d)
        self.run_table1 = fit.record_table(b_w, table1_w)
        self.run_deform = fit.record(KS.surface_deform_kernel, (1, V),
                                     [W["rest"], W["arc"], b_w, table1_w, f64(reference_m), f64(fit.step_m), 1, W["R"],
                                      W["t"], wp.from_torch(self._consts[1], dtype=wp.vec3d),
                                      wp.from_torch(self._consts[2], dtype=wp.float64), 1],
                                     [wp.from_torch(self.v_buf, dtype=wp.vec3d), wp.from_torch(self.Q_buf, dtype=wp.mat33d)])
        self.n_rest = n_rest.contiguous()
        self.usable_i = usable_i.contiguous()  # bit 1: pairs a ray's hit; bit 2: a miss
        self.usable = (self.usable_i & 1) != 0
        self.faces = None if faces is None else faces.to(dev, torch.int32).reshape(-1).contiguous()
        self.raycast = "raycast" in self.passes
        if self.raycast and self.faces is None:
            raise ValueError("fit_surface_bend: association='raycast' needs the template's faces (F, 3)")
        self.nearest_kernel = (dev.type == "cuda") if _NEAREST_PAIRS_KERNEL is None else bool(_NEAREST_PAIRS_KERNEL)
        self.ne_kernel = (dev.type == "cuda") if _NORMAL_EQUATIONS_KERNEL is None else bool(_NORMAL_EQUATIONS_KERNEL)
        # the ray mesh's float32 points (the prepare kernel writes them on CUDA) and its pairs' marks
        self.mesh_points = torch.empty((V, 3), dtype=torch.float32, device=dev)
        self.used_ray = torch.zeros(V, dtype=torch.int32, device=dev)
        self.mesh = None
        if self.nearest_kernel and "nearest" in self.passes:
            self.nq = torch.empty((V, 3), dtype=dt, device=dev)
            self.nn = torch.empty((V, 3), dtype=dt, device=dev)
            self.nr = torch.empty(V, dtype=dt, device=dev)
            self.nw = torch.empty(V, dtype=dt, device=dev)
            self.nused = torch.empty(V, dtype=torch.int32, device=dev)
            self.n_jac = torch.empty((15, V), dtype=dt, device=dev)
            n_pv = torch.arange(V, dtype=torch.int32, device=dev)[:, None].expand(-1, 3).contiguous()
            n_pb = torch.zeros((V, 3), dtype=dt, device=dev)
            n_pb[:, 0] = 1.0
            self._consts += (n_pv, n_pb)
            self.n_out = [wp.from_torch(self.nq, dtype=wp.vec3d), wp.from_torch(self.nn, dtype=wp.vec3d),
                          wp.from_torch(self.nr, dtype=wp.float64), wp.from_torch(self.nw, dtype=wp.float64),
                          wp.from_torch(self.nused, dtype=wp.int32)]
            self.run_posed_near = fit.record(KS.surface_posed_used_kernel, (15, V), fit.posed_inputs(self.n_out[4]),
                                             [W["posed"]])
            self.run_residual_near = fit.record(
                KS.surface_pair_residual_kernel, (15, V),
                [W["posed"], wp.from_torch(n_pv, dtype=wp.vec3i), wp.from_torch(n_pb, dtype=wp.vec3d), self.n_out[0],
                 self.n_out[1], self.n_out[3]], [wp.from_torch(self.n_jac, dtype=wp.float64)])
        # the normal equations, the weight sum and the inlier / RMS figures as two recorded launches
        # instead of ~12 torch ops; CUDA only by default (one CPU lane sums in another order than
        # torch's matmul)
        self.stats = torch.zeros(2, dtype=dt, device=dev)
        self.run_ne: dict[str, Any] = {}
        if self.ne_kernel:
            self.run_figures = fit.record(KS.surface_fit_figures_kernel, 1,
                                          [W["wsum"], wp.from_torch(self.stats, dtype=wp.float64)],
                                          [wp.from_torch(self.out[20:21], dtype=wp.float64),
                                           wp.from_torch(self.out[21:22], dtype=wp.float64)])
            if self.nearest_kernel and "nearest" in self.passes:
                self.run_ne["nearest"] = fit.record_normal_equations(self.n_jac, self.nw, self.nr, self.stats)
            # the centre, the bends, the mesh points and the marks in one launch (another sum order)
            lanes = 256 if dev.type == "cuda" else 1
            self.run_prepare = wp.launch(KS.surface_gn_prepare_kernel, dim=lanes, block_dim=lanes if lanes > 1 else None,
                                         device=fit.wdev, record_cmd=True,
                                         inputs=[wp.from_torch(self.v, dtype=wp.vec3d), W["b"], W["pose_deltas_full"],
                                                 lanes, 0],
                                         outputs=[W["centre"], W["bends15"], wp.from_torch(self.mesh_points, dtype=wp.vec3),
                                                  wp.from_torch(self.used_ray, dtype=wp.int32)])
        # every step a kernel: the iterations replay as graphs (None: on CUDA, see _SURFACE_FIT_GRAPH)
        graph = dev.type == "cuda" if _SURFACE_FIT_GRAPH is None else bool(_SURFACE_FIT_GRAPH)
        self.graphed = (graph and self.ne_kernel
                        and (self.nearest_kernel or "nearest" not in self.passes)
                        and (self.raycast and self.passes[-1] == "raycast"))
        self.use_graph = self.graphed and (dev.type != "cuda" or cuda_graphs_allowed())
        self.capacity = 0
        self.count = torch.zeros(1, dtype=torch.int32, device=dev)
        self._graph = None
        self._eager_runs = 0
        self._last_inputs: dict[str, tuple[torch.Tensor, tuple]] = {}
        self._refit = None  # while segments are captured: the cut at a refit

    @property
    def needs_start_surface(self) -> bool:
        """Whether the next :meth:`run` builds its ray mesh from ``v_start``."""
        return self.raycast and (self.mesh is None or not self.graphed)

    def _bind_points(self, n: int) -> None:
        """Point buffers of a capacity of at least ``n`` points and the launches that read them,
        made again only when a call has more points than the capacity."""
        if n <= self.capacity:
            return
        cap = max(_SURFACE_FIT_MIN_CAPACITY, 1 << (n - 1).bit_length())
        fit, KS, W = self.fit, self.fit.KS, self.fit.W
        dt, dev, f64 = torch.float64, self.out.device, wp.float64
        self.capacity, self._graph, self._eager_runs = cap, None, 0
        self.p64 = torch.zeros((cap, 3), dtype=dt, device=dev)
        self.p32 = torch.zeros((cap, 3), dtype=torch.float32, device=dev)
        p64_w, count_w = wp.from_torch(self.p64, dtype=wp.vec3d), wp.from_torch(self.count, dtype=wp.int32)
        eye_w = wp.from_torch(self.eye, dtype=wp.vec3d)
        if self.nearest_kernel and "nearest" in self.passes:
            V = self.v.shape[0]
            lanes = _NEAREST_LANES if dev.type == "cuda" else 1  # a block per vertex (CPU: one thread)
            self.run_near = fit.record(KS.surface_nearest_pairs_kernel, V * lanes,
                                       [wp.from_torch(self.v_buf, dtype=wp.vec3d), wp.from_torch(self.Q_buf, dtype=wp.mat33d),
                                        W["R"], wp.from_torch(self.n_rest, dtype=wp.vec3d),
                                        wp.from_torch(self.usable_i, dtype=wp.int32), p64_w, count_w, eye_w,
                                        f64(self.radii[0]), f64(self.occluder), lanes], self.n_out,
                                       block_dim=lanes if lanes > 1 else None)
        if not self.raycast:
            return
        self.hv = torch.empty((cap, 3), dtype=torch.int32, device=dev)
        self.hb = torch.empty((cap, 3), dtype=dt, device=dev)
        self.nf_ray = torch.empty((cap, 3), dtype=dt, device=dev)
        self.r_ray = torch.empty(cap, dtype=dt, device=dev)
        self.w_ray = torch.empty(cap, dtype=dt, device=dev)
        self.r_jac_ray = torch.empty((15, cap), dtype=dt, device=dev)
        ray_out = [wp.from_torch(self.hv, dtype=wp.vec3i), wp.from_torch(self.hb, dtype=wp.vec3d),
                   wp.from_torch(self.nf_ray, dtype=wp.vec3d), wp.from_torch(self.r_ray, dtype=wp.float64),
                   wp.from_torch(self.w_ray, dtype=wp.float64), wp.from_torch(self.used_ray, dtype=wp.int32)]
        self.run_ray = fit.record(KS.surface_ray_pairs_kernel, cap,
                                  [0 if self.mesh is None else self.mesh.id, eye_w,
                                   wp.from_torch(self.p32, dtype=wp.vec3), p64_w, 100.0,
                                   wp.from_torch(self.faces), wp.from_torch(self.v, dtype=wp.vec3d),
                                   wp.from_torch(self.usable_i, dtype=wp.int32), f64(self.radii[0]),
                                   f64(self.occluder), int(self.misses), count_w], ray_out)
        self.run_posed_ray = fit.record(KS.surface_posed_used_kernel, (15, self.v.shape[0]), fit.posed_inputs(ray_out[5]),
                                        [W["posed"]])
        self.run_residual_ray = fit.record(KS.surface_pair_residual_kernel, (15, cap),
                                           [W["posed"], ray_out[0], ray_out[1], p64_w, ray_out[2], ray_out[4]],
                                           [wp.from_torch(self.r_jac_ray, dtype=wp.float64)])
        if self.ne_kernel:
            self.run_ne["raycast"] = fit.record_normal_equations(self.r_jac_ray, self.w_ray, self.r_ray, self.stats)
            lanes = 32 if dev.type == "cuda" else 1
            self.run_cost = wp.launch(KS.surface_ray_cost_kernel, dim=lanes, block_dim=lanes if lanes > 1 else None,
                                      device=fit.wdev, record_cmd=True,
                                      inputs=[wp.from_torch(self.w_ray, dtype=wp.float64), count_w, lanes],
                                      outputs=[wp.from_torch(self.out[22:23], dtype=wp.float64)])

    def run(self, p: torch.Tensor, R: torch.Tensor, t: torch.Tensor, b: torch.Tensor, eye: torch.Tensor,
            mean: torch.Tensor, inv_var: torch.Tensor, v_start: torch.Tensor | None, *, final_cost: bool) -> tuple:
        """The fit from the start ``(R, t, b)`` (also the pose prior's centre) on the points ``p``
        (N, 3) float64; ``v_start`` (V, 3): the start's posed surface (the ray mesh is built from it,
        once for a graphed plan). Returns ``(R, t, bend, inliers, rms, final)`` (copies); ``final``:
        with ``final_cost``, a ``raycast`` last pass and the normal equations' kernel, ``(posed
        vertices (V, 3), cost ())`` of the result, the cost at the last cut-off as
        :func:`fit_surface_bend`'s torch ray pairs give it (else ``None``)."""
        fit = self.fit
        n = int(p.shape[0])
        self._bind_points(n)
        start = torch.cat([R.reshape(9), t.reshape(3), b, self.out_init])
        self.out[:22].copy_(start)
        self.start_pose.copy_(start[:12])
        self.mean.copy_(mean)
        if _input_changed(self._last_inputs, "inv_var", inv_var):  # (the prior's: one tensor a setting)
            self.inv_var.copy_(inv_var)
        if _input_changed(self._last_inputs, "eye", eye):
            self.eye.copy_(eye.reshape(1, 3))
        self.p64[:n].copy_(p)
        if self.raycast:
            self.p32[:n].copy_(p)
        self.count.fill_(n)
        if self.needs_start_surface:  # the ray mesh built from the start's surface, as a fresh fit's
            # (graphed: once, then refitted every iteration: a graph holds the mesh's id)
            self.mesh_points.copy_(v_start)
            self.mesh = wp.Mesh(points=wp.from_torch(self.mesh_points, dtype=wp.vec3), indices=wp.from_torch(self.faces))
            self.run_ray.set_param_by_name("mesh", self.mesh.id)
            self._graph, self._eager_runs = None, 0
        with_final = bool(final_cost) and self.raycast and self.ne_kernel and self.passes[-1] == "raycast"
        with wp.ScopedStream(_warp_target(fit.device)[1], sync_enter=False):  # torch's stream now (a plan outlives one)
            if self.graphed:
                self._replay(with_final)
                figures = None
            else:
                figures = self._iterate(with_final, self.p64[:n])
        if figures is not None:  # the torch normal equations' figures
            self.out[20:22].copy_(torch.stack(figures))
        out = self.out.clone()
        final = (self.v.clone(), out[22]) if with_final else None
        return out[:9].view(3, 3), out[9:12], out[12:20], out[20], out[21], final

    def _replay(self, with_final: bool) -> None:
        """The iterations of a graphed plan: launched on a capacity's first call (it loads the
        modules), then captured once and replayed: graph segments with the ray mesh's refits
        launched between them (Warp's CUDA refit scans the edge lengths with temporary memory)."""
        if self._graph is not None:
            self._launch_segments(self._graph)
            return
        if self.use_graph and self._eager_runs > 0:
            self._graph = self._capture_segments(with_final)
            if self._graph is not None:
                self._launch_segments(self._graph)
                return
            self.use_graph = False  # launched directly from now on: slower, the same results
        self._eager_runs += 1
        self._iterate(with_final, None)

    def _capture_segments(self, with_final: bool) -> list | None:
        """The iterations captured as graphs cut at the mesh's refits (``None`` marks a refit); on a
        failed capture a warning and ``None``."""
        wdev, segments = self.fit.wdev, []

        def cut() -> None:  # a refit: the segment so far is one graph, the refit runs between
            segments.append(wp.capture_end(device=wdev))
            segments.append(None)
            wp.capture_begin(device=wdev, force_module_load=False)

        self._refit = cut
        capturing = False
        try:
            wp.capture_begin(device=wdev, force_module_load=False)
            capturing = True
            self._iterate(with_final, None)
            segments.append(wp.capture_end(device=wdev))
            capturing = False
        except Exception as exc:  # noqa: BLE001 - any failure: the launched path gives the same results
            import warnings

            if capturing:
                try:
                    wp.capture_end(device=wdev)
                except Exception:  # noqa: BLE001 - the capture is already invalid
                    pass
            warnings.warn(f"surface fit: the CUDA graph capture of its iterations failed ({type(exc).__name__}: {exc}); "
                          f"its kernels are launched directly (STICKWARP_CUDA_GRAPHS=0 skips the capture)",
                          RuntimeWarning, stacklevel=4)
            return None
        finally:
            self._refit = None
        return segments

    def _launch_segments(self, segments: list) -> None:
        for graph in segments:
            if graph is None:
                self.mesh.refit()
            else:
                wp.capture_launch(graph)

    def _refit_mesh(self) -> None:
        """The ray mesh refitted to its points now, or (while segments are captured) a cut."""
        if self._refit is not None:
            self._refit()
        else:
            self.mesh.refit()

    def _iterate(self, with_final: bool, p: torch.Tensor | None) -> tuple | None:
        """The passes' iterations (and with ``with_final`` the result's surface and cost); ``p``: the
        live points (for the torch ops; ``None`` when every step is a kernel). Returns the torch
        normal equations' ``(inliers, rms)``, or ``None`` where the figures kernel wrote them."""
        fit, KS, W = self.fit, self.fit.KS, self.fit.W
        dt, dev, f64 = torch.float64, self.out.device, wp.float64
        R, V, v = fit.R, self.v.shape[0], self.v
        live = slice(None) if p is None else slice(0, p.shape[0])  # the torch ops' rows of the buffers
        # only where the torch normal equations run: a torch op inside a Warp capture on torch's
        # stream is captured too, and its replay writes into memory torch has since handed out (the
        # graphed plan's CUDA frame losses: one result element zeroed)
        inliers = rms = None
        if not self.ne_kernel:
            inliers = torch.zeros((), dtype=dt, device=dev)
            rms = torch.full((), float("nan"), dtype=dt, device=dev)
        for radius, pairing in zip(self.radii, self.passes):
            if self.ne_kernel:
                self.run_prepare.set_param_by_name("refit_mesh", int(pairing == "raycast"))
            self.run_deform.set_param_by_name("write_sections", int(pairing != "raycast"))
            if pairing == "raycast":
                self.run_ray.set_param_by_name("radius", f64(radius))
            elif self.nearest_kernel:
                self.run_near.set_param_by_name("radius", f64(radius))
            for _ in range(self.iterations):
                self.run_table1.launch()
                self.run_deform.launch()
                if self.ne_kernel:
                    self.run_prepare.launch()
                    fit._table15.launch()
                else:
                    torch.mean(v, 0, keepdim=True, out=fit.centre)
                    fit.tables()
                if pairing == "raycast":
                    if not self.ne_kernel:
                        self.mesh_points.copy_(v)
                    self._refit_mesh()
                    if not self.ne_kernel:
                        self.used_ray.zero_()
                    self.run_ray.launch()
                    self.run_posed_ray.launch()
                    self.run_residual_ray.launch()
                    r, w, r_jac = self.r_ray[live], self.w_ray[live], self.r_jac_ray[:, live]
                elif self.nearest_kernel:
                    self.run_near.launch()
                    self.run_posed_near.launch()
                    self.run_residual_near.launch()
                    r, w, r_jac = self.nr, self.nw, self.n_jac
                else:
                    n = ((R @ self.Q_buf[0]) @ self.n_rest[..., None])[..., 0]
                    facing, fi, q, nf, r, u, ok = _nearest_pairs(v, n, self.usable, p, self.eye[0], radius, self.occluder)
                    if fi is None:
                        break
                    w = torch.where(ok, (1.0 - u * u) ** 2, torch.zeros_like(u)).contiguous()
                    pv = fi.to(torch.int32)[:, None].expand(-1, 3).contiguous()
                    pb = torch.zeros((fi.numel(), 3), dtype=dt, device=dev)
                    pb[:, 0] = 1.0
                    r_jac = torch.empty((15, fi.numel()), dtype=dt, device=dev)
                    wp.launch(KS.surface_posed_used_kernel, dim=(15, V), device=fit.wdev,
                              inputs=fit.posed_inputs(wp.from_torch(facing.to(torch.int32), dtype=wp.int32)),
                              outputs=[W["posed"]])
                    wp.launch(KS.surface_pair_residual_kernel, dim=(15, fi.numel()), device=fit.wdev,
                              inputs=[W["posed"], wp.from_torch(pv, dtype=wp.vec3i), wp.from_torch(pb, dtype=wp.vec3d),
                                      wp.from_torch(q.contiguous(), dtype=wp.vec3d),
                                      wp.from_torch(nf.contiguous(), dtype=wp.vec3d), wp.from_torch(w, dtype=wp.float64)],
                              outputs=[wp.from_torch(r_jac, dtype=wp.float64)])
                if pairing in self.run_ne:
                    self.run_ne[pairing].launch()
                    self.run_step.launch()
                    self.run_figures.launch()
                    continue
                fit.normal_equations(r_jac, w, r)
                torch.sum(w, 0, keepdim=True, out=fit.wsum)
                self.run_step.launch()
                paired = fit.wsum[0] > 0
                inliers = torch.where(paired, (w > 0).sum().to(dt), inliers)
                rms = torch.where(paired, torch.sqrt((w * r * r).sum() / fit.wsum[0].clamp_min(1e-12)), rms)
        if with_final:
            # the result's surface and its cost: the same launches once more at the last cut-off
            # (instead of ~45 torch ops of ray pairs and a deform a fit)
            self.run_deform.set_param_by_name("write_sections", 0)
            self.run_ray.set_param_by_name("radius", f64(self.radii[-1]))
            self.run_prepare.set_param_by_name("refit_mesh", 1)
            self.run_table1.launch()
            self.run_deform.launch()
            self.run_prepare.launch()
            self._refit_mesh()
            self.run_ray.launch()
            self.run_cost.launch()
        return None if self.ne_kernel else (inliers, rms)


def _surface_fit_plan(key: tuple, held: tuple, make: "callable") -> _SurfaceFitPlan:
    """The :class:`_SurfaceFitPlan` of ``key`` (the template's tensors' identities and the fit's
    settings; ``held``: those tensors, kept with the plan so that no identity is reused while it
    stands), made by ``make()`` on first use and kept in :data:`_SURFACE_FIT_PLANS`."""

    def made() -> _SurfaceFitPlan:
        plan = make()
        plan._held = held
        return plan

    return _cached(_SURFACE_FIT_PLANS, (*key, _NEAREST_PAIRS_KERNEL, _NORMAL_EQUATIONS_KERNEL, _SURFACE_FIT_GRAPH), made,
                   _SURFACE_FIT_PLANS_MAX)


def fit_surface_bend(points: torch.Tensor, rest: torch.Tensor, rest_normals: torch.Tensor, rotation: torch.Tensor,
                     translation: torch.Tensor, bend: torch.Tensor, viewpoint: torch.Tensor, *, length_m: float,
                     radii_m: tuple[float, ...] = (0.02, 0.015, 0.012, 0.01), iterations_per_radius: int = 3,
                     occluder_m: float = 0.008, crop_m: float | None = 0.05, exclude_below_m: float | None = 0.15,
                     damping: float = 1e-3, knot_sd_m: float = 0.15, curvature_sd_per_m: float = 2.0,
                     slope_sd_per_m2: float = 10.0, prior_scale_m: float = 0.002, reference_m: float = 0.6,
                     table_samples: int = 129, min_gap_m: float = 0.05, association: str | tuple[str, ...] = "nearest", second_component_scale: float = 1.0,
                     arc_m: torch.Tensor | None = None,
                     faces: torch.Tensor | None = None, pose_rotation_sd_rad: float | None = None,
                     pose_translation_sd_m: float | None = None, load_arc_m: float | None = None,
                     load_curvature_sd_per_m: float = 0.05, miss_from_m: float | None = None,
                     miss_vertices: torch.Tensor | None = None, use_kernels: bool = True) -> SurfaceFit:
    """Pose and bend of the template fitted to a one-sided, cluttered cloud (see the module doc).

    Args:
        points: (N, 3) cloud, world metres (the motion-pruned points).
        rest: (V, 3) rest template surface, template frame, metres; rest_normals: (V, 3) its outward
            unit normals.
        rotation, translation: (3, 3), (3,) start pose (template -> world); bend: (8,) start bend.
        viewpoint: (3,) the camera centre, world metres (which side of the stick the cloud sees).
        length_m: the heel's arc length, metres.
        radii_m: per pass, the pairing distance and Tukey cut-off, metres.
        iterations_per_radius: Gauss-Newton iterations per pass.
        occluder_m: a cloud point this far in front of its vertex along the camera ray is an
            occluder (glove, arm), metres.
        crop_m: cloud points further than this from the start surface take no part, metres (``None``:
            the caller cropped them, e.g. once for several starts whose costs are compared).
        exclude_below_m: vertices with rest z under this take no part, as a vertex to pair or as the
            hit of a camera ray (the top hand's glove wraps the butt); ``None``: all.
        damping: Levenberg-Marquardt damping relative to the normal matrix's diagonal.
        association: ``nearest`` (each camera-facing vertex pairs with its nearest cloud point, as
            :func:`stickwarp.pipeline.refine.refine_visible`) or ``raycast`` (each cloud point with
            the first hit of its camera ray on the bent surface, a Warp ``wp.Mesh`` query: the
            depth noise lies along the ray; a ray that misses the template, or a point in front of
            its hit, takes no part). Measured on generated slap seed 0 (24 ok frames, 14 unknowns
            fitted from the true pose and bend): angle RMS A-B / A-C 0.82 / 0.90 deg (nearest)
            against 0.45 / 0.50 (raycast) on the motion-pruned cloud; 0.53 / 0.63 on the stick's
            points alone. A tuple names one per pass (``nearest`` first widens the basin: a ray
            that misses the template pulls nothing).
        faces: (F, 3) the template's triangles (``raycast``).
        pose_rotation_sd_rad, pose_translation_sd_m: standard deviations of a Gaussian prior holding the
            pose near its start (rotation, and the template centroid's move), scaled as the bend's
            priors; ``None``: free.
        second_component_scale: the second bending component's priors are this times tighter
            (``< 1``: a bend mostly in the first component's plane; 1: no preference).
        arc_m: (V,) the vertices' arc lengths (:func:`deform_template`).
        knot_sd_m, curvature_sd_per_m, slope_sd_per_m2: standard deviations of the weak priors (knots
            toward their start, curvature and its slopes toward zero), each scaled so that one sd
            costs as much as every weighted pair off by ``prior_scale_m``.
        load_arc_m: the arc length where the blade's load acts (past the heel), metres: a prior holds
            both curvature components near zero there, with sd ``load_curvature_sd_per_m`` (1/m),
            scaled as the other priors; ``None``: none. Beyond the bottom hand the blade's load is
            the only one, so the bending moment, and with it the curvature, falls linearly to zero
            at its point of action, wherever the hands are (cantilever and three-point loading
            alike). The cloud sees the lower shaft sparsely (the bottom glove, the blade's motion
            blur), and without it the curvature's slope there trades against where the bend is:
            loaded generated wrist frames read 4-6 deg low from a start with a hump at the bottom
            knot whose robust cost was barely higher than the truth's.
        miss_from_m: in the ``raycast`` passes, a cloud point whose ray misses the template pairs
            with the closest surface point within the cut-off on a face with a vertex at rest z at
            least this (metres: the blade), its residual the distance along the direction to it;
            ``None``: a ray that misses takes no part. The blade is a plate whose faces contain the
            shaft's direction, and the shaft a cylinder: their point-to-plane residuals do not see
            the template slide along the shaft (on generated shots, +10 to +70 mm toward the blade
            over the swing: most of the vertex error), the points past the blade's outline do.
        miss_vertices: (V,) bool, instead of ``miss_from_m``: the vertices whose faces pair the points
            past the outline (e.g. the blade away from its bottom edge, where the floor's points lie).
        use_kernels: each Gauss-Newton iteration's pairing (``raycast``), Jacobian and step as Warp
            kernels (:class:`_SurfaceFitPlan`, ~25 torch ops an iteration instead of ~100);
            ``False``: all torch ops, the reference (tests: the two agree to float rounding).

    Returns:
        :class:`SurfaceFit`.
    """
    if points.ndim != 2 or points.shape[-1] != 3 or rest.ndim != 2 or rest.shape[-1] != 3:
        raise ValueError(f"fit_surface_bend: expected (N, 3) points and (V, 3) rest vertices, got "
                         f"{tuple(points.shape)}, {tuple(rest.shape)}")
    if bend.shape != (N_BEND,):
        raise ValueError(f"fit_surface_bend: expected a ({N_BEND},) bend, got {tuple(bend.shape)}")
    from stickwarp.pipeline.refine import _within

    dt, dev = torch.float64, rest.device
    rest_in, normals_in = rest, rest_normals
    rest = rest.to(dt)
    n_rest = rest_normals.to(dev, dt)
    R, t = rotation.to(dev, dt), translation.to(dev, dt)
    R_start, t_start = R, t

    def pose_prior() -> torch.Tensor | None:
        """(6,) the pose prior's inverse variances, or None (made where used: a plan holds its own)."""
        if pose_rotation_sd_rad is None and pose_translation_sd_m is None:
            return None
        sr = float("inf") if pose_rotation_sd_rad is None else float(pose_rotation_sd_rad)
        st = float("inf") if pose_translation_sd_m is None else float(pose_translation_sd_m)
        return torch.tensor([1.0 / sr ** 2] * 3 + [1.0 / st ** 2] * 3, dtype=dt, device=dev)
    b = bend.to(dev, dt)
    eye = viewpoint.to(dev, dt).reshape(3)
    p = points.to(dev, dt)
    if miss_vertices is not None and miss_vertices.shape != (rest.shape[0],):
        raise ValueError(f"fit_surface_bend: miss_vertices: expected ({rest.shape[0]},) bool, got "
                         f"{tuple(miss_vertices.shape)}")

    def usable_and_misses() -> tuple[torch.Tensor, torch.Tensor | None]:
        """(V,) bool: the vertices a pair may use; (V,) bool or None: those whose faces pair a miss."""
        usable = torch.ones(rest.shape[0], dtype=torch.bool, device=dev)
        if exclude_below_m is not None:
            usable = rest[:, 2] >= exclude_below_m
        misses = None if miss_from_m is None else rest[:, 2] >= miss_from_m
        if miss_vertices is not None:
            misses = miss_vertices.to(dev, torch.bool)
        return usable, misses

    arc = None if arc_m is None else arc_m.to(dev, dt)
    posed_start: list[torch.Tensor] = []

    def start_surface() -> torch.Tensor:
        """(V, 3) the start's bent, posed surface (deformed once, on first use)."""
        if not posed_start:
            v0, _ = deform_template(rest, b, length_m=length_m, reference_m=reference_m, table_samples=table_samples,
                                    arc_m=arc, sections=False)
            posed_start.append(v0 @ R.T + t)
        return posed_start[0]

    if p.shape[0] and crop_m is not None:
        p = p[_within(p, start_surface(), crop_m, 4096)]
    mean, inv_var = _bend_prior(b, knot_sd_m=knot_sd_m, curvature_sd_per_m=curvature_sd_per_m,
                                slope_sd_per_m2=slope_sd_per_m2)
    if second_component_scale != 1.0:  # the bend out of the load's plane: held closer to zero
        base = inv_var  # (held by the entry: its identity is not reused)
        inv_var = _cached(_SCALED_PRIORS, (_tensor_key(base), float(second_component_scale)), lambda: (
            base, torch.cat([base[:3], base[3:6] / second_component_scale ** 2, base[6:]])), 16)[1]
    passes = (association,) * len(radii_m) if isinstance(association, str) else tuple(association)
    if len(passes) != len(radii_m) or not set(passes) <= {"nearest", "raycast"}:
        raise ValueError(f"fit_surface_bend: association: expected 'nearest', 'raycast' or one of them per pass "
                         f"({len(radii_m)} passes), got {association!r}")
    if "raycast" in passes and p.shape[0] >= 10 and faces is None:
        raise ValueError("fit_surface_bend: association='raycast' needs the template's faces (F, 3)")
    if p.shape[0] >= 10 and use_kernels:
        settings = dict(passes=passes, radii_m=tuple(float(r) for r in radii_m),
                        iterations_per_radius=int(iterations_per_radius), occluder_m=float(occluder_m),
                        damping=float(damping), prior_scale_m=float(prior_scale_m),
                        load_arc_m=None if load_arc_m is None else float(load_arc_m),
                        load_curvature_sd_per_m=float(load_curvature_sd_per_m), length_m=float(length_m),
                        reference_m=float(reference_m), table_samples=int(table_samples), min_gap_m=float(min_gap_m),
                        misses=miss_from_m is not None or miss_vertices is not None)
        plan_faces = faces if "raycast" in passes else None
        key = (_tensor_key(rest_in), _tensor_key(normals_in), _tensor_key(arc_m), _tensor_key(plan_faces),
               exclude_below_m, miss_from_m, _tensor_key(miss_vertices), pose_rotation_sd_rad, pose_translation_sd_m,
               tuple(sorted(settings.items())))

        def make_plan() -> _SurfaceFitPlan:
            usable, misses = usable_and_misses()
            usable_i = usable.to(torch.int32)  # bit 1: pairs a ray's hit; bit 2: a miss
            if misses is not None:
                usable_i = usable_i + 2 * misses.to(torch.int32)
            return _SurfaceFitPlan(rest, n_rest, arc, usable_i, plan_faces, pose_inv_var=pose_prior(), **settings)

        plan = _surface_fit_plan(key, (rest_in, normals_in, arc_m, plan_faces, miss_vertices), make_plan)
        R, t, b, inliers, rms, final = plan.run(p, R, t, b, eye, mean, inv_var,
                                                start_surface() if plan.needs_start_surface else None, final_cost=True)
        if final is not None:
            return SurfaceFit(R, t, b, final[0], inliers, rms, final[1])
    else:
        inliers = torch.zeros((), dtype=dt, device=dev)
        rms = torch.full((), float("nan"), dtype=dt, device=dev)
    usable, misses = usable_and_misses()
    pose_inv_var = pose_prior()
    c_rest = rest.mean(0)
    zero = torch.zeros(14, dtype=dt, device=dev)
    if "raycast" in passes and p.shape[0] >= 10:
        from stickwarp.kernels import surface as KS

        wp.init()
        wdev = wp.device_from_torch(p.device)
        # the torch buffers stay referenced here: the Warp arrays share their memory
        mesh_buf = start_surface().float().contiguous()
        faces_buf = faces.to(dev, torch.int32).reshape(-1).contiguous()
        p_buf = p.float().contiguous()
        mesh_points = wp.from_torch(mesh_buf, dtype=wp.vec3)
        faces_wp = wp.from_torch(faces_buf)
        mesh = wp.Mesh(points=mesh_points, indices=faces_wp)
        n_p = p.shape[0]
        p_wp = wp.from_torch(p_buf, dtype=wp.vec3)
        hv_wp = wp.empty(n_p, dtype=wp.vec3i, device=wdev)
        hb_wp = wp.empty(n_p, dtype=wp.vec3, device=wdev)
        ht_wp = wp.empty(n_p, dtype=float, device=wdev)
        if misses is not None:
            cv_wp = wp.empty(n_p, dtype=wp.vec3i, device=wdev)
            cb_wp = wp.empty(n_p, dtype=wp.vec3, device=wdev)

        def ray_pairs(v: torch.Tensor, radius: float) -> tuple[torch.Tensor, ...]:
            """(hit face vertex ids (N, 3), barycentric weights (N, 3), unit normals toward the
            camera (N, 3), point-to-plane residuals (N,), pairs within the Tukey cut-off (N,) bool)."""
            mesh_buf.copy_(v)
            mesh.refit()
            wp.launch(KS.surface_ray_hit_kernel, dim=n_p, device=wdev,
                      inputs=[mesh.id, wp.vec3(*eye.float().tolist()), p_wp, 100.0, faces_wp],
                      outputs=[hv_wp, hb_wp, ht_wp])
            hv = wp.to_torch(hv_wp).long()
            hb = wp.to_torch(hb_wp).to(dt)
            ht = wp.to_torch(ht_wp).to(dt)
            hit = hv[:, 0] >= 0
            hvc = hv.clamp_min(0)
            x_hit = (hb[..., None] * v[hvc]).sum(1)
            e1, e2 = v[hvc[:, 1]] - v[hvc[:, 0]], v[hvc[:, 2]] - v[hvc[:, 0]]
            nf = torch.linalg.cross(e1, e2, dim=-1)
            nf = nf / nf.norm(dim=-1, keepdim=True).clamp_min(1e-18)
            rf = (p - eye) / (p - eye).norm(dim=-1, keepdim=True)
            nf = torch.where(((nf * rf).sum(-1) > 0)[:, None], -nf, nf)  # toward the camera
            front = (p - eye).norm(dim=-1) < ht - occluder_m
            r = ((x_hit - p) * nf).sum(-1)
            # a hit on the top hand's stretch (``exclude_below_m``) pairs nothing: the glove wraps the
            # butt there, and its points 2-5 cm off the axis let a fit that turns the butt into the
            # glove explain them (generated wrist shots: a 13 deg bend read 5-6 deg low)
            ok = hit & ~front & ((r / radius).abs() < 1.0) & usable[hvc].any(dim=-1)
            if misses is not None:  # beyond the outline: the closest surface point (see miss_from_m)
                wp.launch(KS.surface_closest_point_kernel, dim=n_p, device=wdev,
                          inputs=[mesh.id, p_wp, float(radius), faces_wp], outputs=[cv_wp, cb_wp])
                cv = wp.to_torch(cv_wp).long()
                found = ~hit & (cv[:, 0] >= 0)
                cvc = cv.clamp_min(0)
                cb = wp.to_torch(cb_wp).to(dt)
                x_c = (cb[..., None] * v[cvc]).sum(1)
                dc = (x_c - p).norm(dim=-1)
                nc = (x_c - p) / dc[:, None].clamp_min(1e-18)
                take = found & misses[cvc].any(dim=-1) & (dc / radius < 1.0) & (dc > 1e-12)
                hvc = torch.where(found[:, None], cvc, hvc)
                hb = torch.where(found[:, None], cb, hb)
                nf = torch.where(found[:, None], nc, nf)
                r = torch.where(found, dc, r)
                ok = ok | take
            return hvc, hb, nf, r, ok
    if p.shape[0] >= 10 and not use_kernels:
        for radius, pairing in zip(radii_m, passes):
            for _ in range(iterations_per_radius):
                vb, Q = deform_template(rest, b, length_m=length_m, reference_m=reference_m,
                                        table_samples=table_samples, arc_m=arc)
                v = vb @ R.T + t
                n = ((R @ Q) @ n_rest[..., None])[..., 0]
                if pairing == "raycast":
                    # each cloud point's camera ray against the bent surface: the first hit is the
                    # camera-facing surface (self-occlusion included); its residual is along the hit's
                    # normal, where the depth noise (along the ray) shows; a point whose ray misses the
                    # template, or that lies in front of the hit (glove, arm), takes no part
                    hvc, hb, nf, r, ok = ray_pairs(v, radius)
                    if not bool(ok.any()):  # no ray meets the surface within the cut-off: nothing pulls
                        break
                    q = p
                    u = r / radius
                    fi = None
                else:
                    _, fi, q, nf, r, u, ok = _nearest_pairs(v, n, usable, p, eye, radius, occluder_m)
                    if fi is None:
                        break
                w = torch.where(ok, (1.0 - u * u) ** 2, torch.zeros_like(u))
                centre = v.mean(0)

                if fi is None:  # ray hits: the hit moves with its face's vertices
                    used = torch.unique(hvc[ok])
                    slot = torch.zeros(rest.shape[0], dtype=torch.long, device=dev)
                    slot[used] = torch.arange(used.numel(), device=dev)
                    hs = slot[hvc]

                    def residual(deltas: torch.Tensor) -> torch.Tensor:
                        x = _posed_batch(rest[used], R, t, centre, b, deltas, length_m, reference_m, table_samples,
                                         None if arc is None else arc[used])
                        return (((hb[..., None] * x[:, hs]).sum(-2) - q) * nf).sum(-1)
                else:
                    def residual(deltas: torch.Tensor) -> torch.Tensor:
                        x = _posed_batch(rest[fi], R, t, centre, b, deltas, length_m, reference_m, table_samples,
                                         None if arc is None else arc[fi])
                        return ((x - q) * nf).sum(-1)

                _, J = _jacobian(residual, zero)
                A = (J * w[:, None]).T @ J
                g = (J * (w * r)[:, None]).sum(0)
                k = w.sum() * prior_scale_m ** 2
                prior = torch.cat([torch.zeros(6, dtype=dt, device=dev), k * inv_var])
                g = g + torch.cat([torch.zeros(6, dtype=dt, device=dev), k * inv_var * (b - mean)])
                if load_arc_m is not None:
                    # kappa_i(s_L) = a + b (s_L - s_r) + c max(0, s_L - s_b) toward zero, both components
                    sl = float(load_arc_m)
                    kap = b[_KAPPA].reshape(2, 3)
                    hinge = (sl - b[7]).clamp_min(0.0)
                    e_l = kap[:, 0] + kap[:, 1] * (sl - reference_m) + kap[:, 2] * hinge
                    jk = torch.stack([torch.ones_like(hinge), torch.full_like(hinge, sl - reference_m), hinge])
                    jl = torch.zeros(2, 14, dtype=dt, device=dev)
                    jl[0, 6:9], jl[1, 9:12] = jk, jk
                    jl[:, 13] = torch.where(hinge > 0, -kap[:, 2], torch.zeros_like(kap[:, 2]))
                    kl = k / load_curvature_sd_per_m ** 2
                    for comp in range(2):  # per component, in order: the tracking carries rounding on
                        A = A + kl * torch.outer(jl[comp], jl[comp])
                        g = g + kl * e_l[comp] * jl[comp]
                if pose_inv_var is not None:
                    # the pose's departure from the start (rotation vector, the template centroid's move),
                    # to first order in the step
                    e = torch.cat([_log_so3(R @ R_start.T), (R - R_start) @ c_rest + t - t_start])
                    prior = prior + torch.cat([k * pose_inv_var, torch.zeros(N_BEND, dtype=dt, device=dev)])
                    g = g + torch.cat([k * pose_inv_var * e, torch.zeros(N_BEND, dtype=dt, device=dev)])
                diag = torch.diagonal(A)
                lam = damping * diag[:6].sum().clamp_min(1e-12) / 6.0 + 1e-12
                lm = torch.cat([lam.expand(6), damping * diag[6:] + 1e-12])
                delta = -torch.linalg.solve(A + torch.diag(prior + lm), g)
                R, t = _fold(R, t, centre, delta)
                b = _clamp_knots(b + delta[6:], length_m, min_gap_m)
                inliers = (w > 0).sum().to(dt)
                rms = torch.sqrt((w * r * r).sum() / w.sum().clamp_min(1e-12))
    vb, _ = deform_template(rest, b, length_m=length_m, reference_m=reference_m, table_samples=table_samples,
                            arc_m=arc, sections=False)
    vb = vb @ R.T + t
    cost = torch.full((), float("nan"), dtype=dt, device=dev)
    if passes[-1] == "raycast" and p.shape[0] >= 10:
        # Tukey's rho at the last cut-off over every cropped point, in units of its ceiling (a point
        # off the surface or off the template costs 1): comparable between starts on one cloud
        _, _, _, r, ok = ray_pairs(vb, radii_m[-1])
        u2 = (r / radii_m[-1]).square().clamp(max=1.0)
        cost = torch.where(ok, 1.0 - (1.0 - u2) ** 3, torch.ones_like(u2)).sum()
    return SurfaceFit(R, t, b, vb, inliers, rms, cost)


def slide_search(points: torch.Tensor, rest: torch.Tensor, rest_normals: torch.Tensor, fit: SurfaceFit,
                 viewpoint: torch.Tensor, *, slides_m: tuple[float, ...] = (-0.06, -0.04, 0.04, 0.06),
                 probe_iterations: int = 1, max_turn_deg: float = 3.0, **fit_kwargs: Any
                 ) -> tuple[SurfaceFit, float]:
    """A surface fit slid along its butt's axis and refitted, kept where its robust cost is lower.

    The shaft is a prism: sliding the template along it changes no shaft pair, only the blade's and
    the butt's, and where a start lies a few centimetres along the shaft from the truth those lie past
    the fit's cut-offs (1-2 cm), so the Gauss-Newton fit stays where it started. Here the fit is slid
    by each of ``slides_m`` along ``fit.rotation[:, 2]`` (the template's z, its shaft axis at the
    butt) and refitted with ``probe_iterations`` iterations a radius; from the probe of lowest cost
    a full fit (``fit_kwargs``) runs, and it replaces ``fit`` where its cost is lower and it turned
    the stick by at most ``max_turn_deg`` from ``fit`` (a slide moves the stick, it does not turn it:
    on a generated slap three-point frame a refit of lower cost rolled the stick 23 deg about the
    shaft, and the tracking was lost for 11 frames).

    Args:
        points, rest, rest_normals, viewpoint: as :func:`fit_surface_bend` ((N, 3), (V, 3), (V, 3),
            (3,)), metres.
        fit: the fit to improve (its cost from the same points and ``fit_kwargs``: a ``raycast``
            last pass).
        slides_m: the slides tried, metres (signed, along the shaft from the butt).
        probe_iterations: Gauss-Newton iterations a radius of each probe.
        max_turn_deg: the largest rotation from ``fit`` to the refit that is kept, degrees.
        **fit_kwargs: :func:`fit_surface_bend`'s keyword arguments (those of ``fit``).

    Returns:
        ``(the better fit, its slide in metres)``: ``(fit, 0.0)`` where no refit is lower. Two host
        reads (the probes' lowest cost, the refit's comparison).
    """
    if not slides_m:
        return fit, 0.0
    axis = fit.rotation[:, 2]
    probe_kw = dict(fit_kwargs, iterations_per_radius=int(probe_iterations))
    probes = [fit_surface_bend(points, rest, rest_normals, fit.rotation, fit.translation + float(d) * axis, fit.bend,
                               viewpoint, **probe_kw) for d in slides_m]
    costs = torch.stack([p.cost for p in probes])
    k = int(torch.argmin(torch.where(torch.isfinite(costs), costs, torch.full_like(costs, float("inf")))))
    p = probes[k]
    refit = fit_surface_bend(points, rest, rest_normals, p.rotation, p.translation, p.bend, viewpoint, **fit_kwargs)
    cos_turn = ((torch.trace(refit.rotation.T @ fit.rotation) - 1.0) / 2.0).clamp(-1.0, 1.0)
    if bool(torch.isfinite(refit.cost) & (~torch.isfinite(fit.cost) | (refit.cost < fit.cost))
            & (cos_turn >= math.cos(math.radians(max_turn_deg)))):
        return refit, float(slides_m[k])
    return fit, 0.0
