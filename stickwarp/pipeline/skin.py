"""The plane-section skin: the rest template's surface bent along a bend curve (no FEM), for the
in-frame bend passes and the surface fit's start.

A vertex at height ``z`` with section offset ``(x, y)`` goes to ``c(s) + Q(s) (x, y, z - s)``,
``s = min(z, L)``, with the sections ``Q`` transported along the curve's tangents from the butt's
rotation (:func:`stickwarp.bendfit.model.transport_frames`), the curve sampled at ``samples``
arc lengths (the centre interpolated between two samples, the nearer one's section).

Torch ops, or on CUDA (for curves with a table, :class:`stickwarp.bendfit.fit.PhysicalBendCurve`)
three Warp launches (:mod:`stickwarp.kernels.skin`) recorded once per curve table: the torch
version is ~120 small ops, and the pipeline skins four times a frame.
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = ["PlaneSectionSkin"]


class PlaneSectionSkin:
    """The skin of one rest template (its sampling computed once).

    Args:
        rest_surface: (V, 3) rest surface vertices, template frame (shaft along +z from the butt), metres.
        shaft_length_m: the heel's arc length ``L``, metres.
        samples: the curve's samples along ``[0, L]``.
        use_kernels: Warp kernels for curves with a table; ``None``: on CUDA only (the CPU keeps the
            torch ops, whose results the kernels match to ~1e-7 m: float32 output).

    Example:
        >>> skin = PlaneSectionSkin(template_surface, 1.45, device="cuda")  # doctest: +SKIP
        >>> bent = skin(curve, rotation)  # (V, 3) float32, world metres
    """

    def __init__(self, rest_surface: torch.Tensor, shaft_length_m: float, *, samples: int = 257,
                 use_kernels: bool | None = None) -> None:
        if rest_surface.ndim != 2 or rest_surface.shape[1] != 3:
            raise ValueError(f"PlaneSectionSkin: rest_surface: expected (V, 3), got {tuple(rest_surface.shape)}")
        if samples < 2:
            raise ValueError(f"PlaneSectionSkin: samples: expected at least 2, got {samples}")
        self.device = rest_surface.device
        self.length_m = L = float(shaft_length_m)
        self.samples = n = int(samples)
        self.use_kernels = self.device.type == "cuda" if use_kernels is None else bool(use_kernels)
        f64 = dict(dtype=torch.float64, device=self.device)
        self.s = torch.linspace(0.0, L, n, **f64)
        v = rest_surface.to(torch.float64)
        arc = v[:, 2].clamp(0.0, L)
        f = arc / (L / (n - 1))
        i = f.floor().long().clamp(0, n - 2)
        self._below, self._above = i, i + 1
        self._frac = (f - i)[:, None]
        self._upper = (self._frac > 0.5)[..., None]
        self._offset = torch.stack([v[:, 0], v[:, 1], v[:, 2] - arc], -1)[..., None]  # (V, 3, 1)
        self._plan: tuple | None = None  # (the curve table's identity, recorded launches)
        if self.use_kernels:
            V = v.shape[0]
            self._below32 = i.to(torch.int32)
            self._frac1 = self._frac[:, 0].contiguous()
            self._offset3 = self._offset[..., 0].contiguous()
            self._start = torch.empty((1, 3, 3), **f64)
            self._centre = torch.empty((n, 3), **f64)
            self._turn = torch.empty((n, 3, 3), **f64)
            self._sections = torch.empty((n, 3, 3), **f64)
            self._out = torch.empty((V, 3), dtype=torch.float32, device=self.device)

    def __call__(self, curve: Any, rotation: torch.Tensor) -> torch.Tensor:
        """The bent surface (V, 3) float32, world metres, of ``curve`` (``points(s)`` and
        ``tangents(s)``, world) with the butt's section ``rotation`` (3, 3) template -> world."""
        if rotation.shape != (3, 3):
            raise ValueError(f"PlaneSectionSkin: rotation: expected (3, 3), got {tuple(rotation.shape)}")
        if self.use_kernels and all(hasattr(curve, k) for k in ("s_table", "points_table", "tangents_table")):
            return self._kernels(curve, rotation)
        from stickwarp.bendfit.model import transport_frames

        c = curve.points(self.s).to(torch.float64)
        t = curve.tangents(self.s).to(torch.float64)
        t = t / t.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        Q = transport_frames(t, rotation.to(torch.float64))
        i, i1, f = self._below, self._above, self._frac
        ci = c[i] + f * (c[i1] - c[i])
        Qi = torch.where(self._upper, Q[i1], Q[i])
        return (ci + (Qi @ self._offset)[..., 0]).float().contiguous()

    def _kernels(self, curve: Any, rotation: torch.Tensor) -> torch.Tensor:
        import warp as wp

        from stickwarp.bendfit.surface import _warp_target
        from stickwarp.kernels import skin as K

        dev, stream = _warp_target(self.device)  # torch's current stream: ordered with its ops

        tables = (curve.s_table, curve.points_table, curve.tangents_table)
        if any(x.dtype != torch.float64 or not x.is_contiguous() or x.device != self.device for x in tables):
            tables = tuple(x.to(self.device, torch.float64).contiguous() for x in tables)
        key = tuple((x.data_ptr(), tuple(x.shape)) for x in tables)
        if self._plan is None or self._plan[0] != key:
            s_table, points_table, tangents_table = tables
            start = wp.from_torch(self._start, dtype=wp.mat33d)
            centre = wp.from_torch(self._centre, dtype=wp.vec3d)
            turn = wp.from_torch(self._turn, dtype=wp.mat33d)
            sections = wp.from_torch(self._sections, dtype=wp.mat33d)
            launches = [
                wp.launch(K.skin_samples_kernel, dim=self.samples, device=dev, record_cmd=True,
                          inputs=[wp.from_torch(self.s, dtype=wp.float64), wp.from_torch(s_table, dtype=wp.float64),
                                  wp.from_torch(points_table, dtype=wp.vec3d),
                                  wp.from_torch(tangents_table, dtype=wp.vec3d), start],
                          outputs=[centre, turn]),
                wp.launch(K.skin_sections_kernel, dim=1, device=dev, record_cmd=True, inputs=[turn, start],
                          outputs=[sections]),
                wp.launch(K.skin_vertices_kernel, dim=self._out.shape[0], device=dev, record_cmd=True,
                          inputs=[wp.from_torch(self._below32, dtype=wp.int32),
                                  wp.from_torch(self._frac1, dtype=wp.float64),
                                  wp.from_torch(self._offset3, dtype=wp.vec3d), centre, sections],
                          outputs=[wp.from_torch(self._out, dtype=wp.vec3)]),
            ]
            self._plan = (key, launches, tables)  # the tables held: their memory is not reused while keyed
        self._start[0].copy_(rotation)
        with wp.ScopedStream(stream, sync_enter=False):
            for launch in self._plan[1]:
                launch.launch()
        return self._out.clone()
