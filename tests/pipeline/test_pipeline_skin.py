"""The plane-section skin: its Warp kernels against its torch ops, and the torch ops against an
analytic bend (a circular arc: every section turned by s / radius)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stickwarp.bendfit.fit import PhysicalBendCurve
from stickwarp.pipeline.skin import PlaneSectionSkin

L = 1.45


def _arc_curve(device: str, radius: float, twist: float, samples: int = 129) -> PhysicalBendCurve:
    """A curve table of a circular arc of ``radius`` in the x-z plane, with a small out-of-plane
    drift ``twist`` (m/m^2), posed by a fixed rotation and offset."""
    s = torch.linspace(0.0, L, samples, dtype=torch.float64)
    phi = s / radius
    p = torch.stack([radius * (1 - torch.cos(phi)), twist * s * s, radius * torch.sin(phi)], 1)
    t = torch.stack([torch.sin(phi), 2 * twist * s, torch.cos(phi)], 1)
    t = t / t.norm(dim=1, keepdim=True)
    R = _rotation(0.3, -0.2, 0.5)
    off = torch.tensor([0.4, -1.0, 2.0], dtype=torch.float64)
    f64 = dict(dtype=torch.float64, device=device)
    return PhysicalBendCurve(torch.zeros(8, **f64), torch.eye(3, **f64), s.to(device), (p @ R.T + off).to(device),
                             (t @ R.T).to(device), torch.tensor([0.0, L], device=device), torch.ones(9, device=device), L)


def _rotation(a: float, b: float, c: float) -> torch.Tensor:
    from stickwarp.bendfit.model import rotation_vector_matrix

    return rotation_vector_matrix(torch.tensor([a, b, c], dtype=torch.float64))


def _rest(device: str, n: int = 3000) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    z = torch.rand(n, generator=g, dtype=torch.float64) * (L + 0.35) - 0.02  # a blade past the heel
    a = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
    r = 0.012 + 0.01 * (z > L).double() * torch.rand(n, generator=g, dtype=torch.float64)
    return torch.stack([r * torch.cos(a), r * torch.sin(a), z], 1).float().to(device)


@pytest.mark.parametrize("twist", [0.0, 0.02])
def test_skin_kernels_match_the_torch_ops(device: str, twist: float) -> None:
    curve = _arc_curve(device, 3.0, twist)
    rest = _rest(device)
    # the butt's section: the curve's rotation, turned a little off the first tangent (transported onto it)
    R = (_rotation(0.3, -0.2, 0.5) @ _rotation(0.02, 0.01, 0.4)).to(device)
    torch_skin = PlaneSectionSkin(rest, L, use_kernels=False)
    kernel_skin = PlaneSectionSkin(rest, L, use_kernels=True)
    want = torch_skin(curve, R)
    got = kernel_skin(curve, R)
    assert got.dtype == torch.float32 and got.shape == rest.shape
    # float32 results: a rounding apart at most (coordinates ~2 m)
    assert float((got - want).abs().max()) < 1e-6
    # the recorded launches read the table's current values (the fitter rewrites it in place each frame)
    curve2 = _arc_curve(device, 2.0, twist)
    curve.points_table.copy_(curve2.points_table)
    curve.tangents_table.copy_(curve2.tangents_table)
    plan = kernel_skin._plan
    again = kernel_skin(curve, R)
    assert kernel_skin._plan is plan
    assert float((again - torch_skin(curve2, R)).abs().max()) < 1e-6
    assert float((again - got).abs().max()) > 1e-3
    # another table: recorded again
    third = kernel_skin(_arc_curve(device, 4.0, twist), R)
    assert kernel_skin._plan is not plan
    assert float((third - torch_skin(_arc_curve(device, 4.0, twist), R)).abs().max()) < 1e-6
    # the result is the caller's: the next call does not overwrite it
    assert float((again - torch_skin(curve2, R)).abs().max()) < 1e-6


def test_skin_of_a_circular_arc_turns_each_section_by_its_arc(device: str) -> None:
    """On an arc of radius rho, the section at arc s is the butt's turned by s / rho about the
    plane's normal: a vertex at (x, 0, z) lies at radius rho - x from the arc's centre."""
    rho = 3.0
    curve = _arc_curve(device, rho, 0.0, samples=513)
    R = _rotation(0.3, -0.2, 0.5).to(device)
    z = torch.linspace(0.0, L, 200, dtype=torch.float64)
    x = torch.full_like(z, 0.01)
    rest = torch.stack([x, torch.zeros_like(z), z], 1).float().to(device)
    for use in (False, True):
        bent = PlaneSectionSkin(rest, L, samples=1025, use_kernels=use)(curve, R).double().cpu()
        local = (bent - torch.tensor([0.4, -1.0, 2.0], dtype=torch.float64)) @ _rotation(0.3, -0.2, 0.5)
        centre = torch.tensor([rho, 0.0, 0.0], dtype=torch.float64)
        dist = (local - centre).norm(dim=1)
        phi = torch.atan2(local[:, 2], rho - local[:, 0])
        assert float((dist - (rho - 0.01)).abs().max()) < 2e-6
        # the sections are sampled every L / 1024: the nearer one's turn is within half a step
        assert float((phi - z / rho).abs().max()) < 0.5 * (L / 1024) / rho + 1e-6


def test_skin_rejects_bad_shapes(device: str) -> None:
    with pytest.raises(ValueError, match="rest_surface"):
        PlaneSectionSkin(torch.zeros(5, 2, device=device), L)
    with pytest.raises(ValueError, match="samples"):
        PlaneSectionSkin(torch.zeros(5, 3, device=device), L, samples=1)
    skin = PlaneSectionSkin(_rest(device, 10), L)
    with pytest.raises(ValueError, match="rotation"):
        skin(_arc_curve(device, 3.0, 0.0), torch.eye(4, device=device))
