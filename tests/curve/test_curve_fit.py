"""The robust bend curve: rejects bumps and strays (thesis Figure 4.24), evaluates at arc lengths."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stickwarp.curve import CurveConfig, fit_bend_curve

KAPPA = 0.4  # 1/m: about 33 deg of tangent turn over the shaft


def arc(s: np.ndarray) -> np.ndarray:
    """A circular arc of curvature KAPPA in the y-z plane, by arc length s from the butt (origin)."""
    s = np.asarray(s, np.float64)
    return np.stack([np.zeros_like(s), (1 - np.cos(KAPPA * s)) / KAPPA, np.sin(KAPPA * s) / KAPPA], -1)


def test_exact_quadratic_is_recovered_at_arc_lengths(device):
    z = np.linspace(0.1, 1.35, 40)
    p = np.stack([0.02 * z**2, 0.1 * z**2, z], 1)
    c = fit_bend_curve(p, np.zeros(3), np.array([0.0, 0.0, 1.45]), device=device)
    assert bool(c.ok)
    zz = np.linspace(0.0, 1.45, 20001)
    dense = np.stack([0.02 * zz**2, 0.1 * zz**2, zz], 1)
    s_dense = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    s = np.linspace(0.0, 1.45, 30)
    want = np.stack([np.interp(s, s_dense, dense[:, k]) for k in range(3)], 1)
    got = c.points(torch.tensor(s, dtype=torch.float32)).cpu().numpy()
    np.testing.assert_allclose(got, want, atol=2e-5)
    t = c.tangents(torch.tensor(s, dtype=torch.float32)).cpu().numpy()
    dz = np.stack([0.04 * np.interp(s, s_dense, zz), 0.2 * np.interp(s, s_dense, zz), np.ones_like(s)], 1)
    np.testing.assert_allclose(t, dz / np.linalg.norm(dz, axis=1, keepdims=True), atol=1e-4)
    s_range = c.s_range.cpu().numpy()
    assert s_range[0] == pytest.approx(np.interp(0.1, zz, s_dense), abs=1e-3)
    assert s_range[1] == pytest.approx(np.interp(1.35, zz, s_dense), abs=1e-3)
    assert tuple(c.coefficients.shape) == (3, 3)


@pytest.mark.parametrize("degree", [2, 3])
def test_glove_bump_and_strays_are_rejected(degree, device):
    rng = np.random.default_rng(0)
    s = np.linspace(0.05, 1.35, 60)
    p = arc(s) + rng.normal(0.0, 0.0007, (60, 3))
    bump = np.abs(s - 0.62) < 0.08  # a glove: 7 skeleton points 2 cm off
    p[bump, 1] += 0.02
    p[[5, 40], 0] += [0.05, -0.03]  # stray samples
    c = fit_bend_curve(p, arc([0.0])[0], arc([1.45])[0], config=CurveConfig(degree=degree), device=device)
    q = c.quality.cpu().numpy()
    assert q[0] == 1.0
    assert q[2] == pytest.approx(1.0 - (bump.sum() + 2) / 60, abs=0.02)  # exactly the outliers lost weight
    ss = np.linspace(0.05, 1.35, 50)
    err = np.linalg.norm(c.points(torch.tensor(ss, dtype=torch.float32)).cpu().numpy() - arc(ss), axis=1)
    assert np.sqrt((err**2).mean()) < 0.6e-3
    # least squares without the robust weights is pulled by the bump
    ls = fit_bend_curve(p, arc([0.0])[0], arc([1.45])[0], config=CurveConfig(degree=degree, iterations=0, ransac_trials=0), device=device)
    err_ls = np.linalg.norm(ls.points(torch.tensor(ss, dtype=torch.float32)).cpu().numpy() - arc(ss), axis=1)
    assert np.sqrt((err_ls**2).mean()) > 2.0 * np.sqrt((err**2).mean())


def test_too_few_points_is_not_ok(device):
    p = arc(np.linspace(0.1, 1.3, 5))
    c = fit_bend_curve(p, arc([0.0])[0], arc([1.45])[0], device=device)
    assert not bool(c.ok)


@pytest.mark.parametrize("profile", ["cantilever", "three_point"])
def test_quadratic_cannot_follow_a_peak_shot_bend(profile, device):
    """Why issue 5's 2 mm curve figure is missed in ``thesis`` mode: fitted to the generator's exact,
    noise-free peak bend of a slap shot (points where the skeleton has them: glove gaps out, the
    last 0.10 m before the heel out), the quadratic is already 2.4-2.8 mm RMS off the centreline at
    the same arc lengths (its tangent angle is linear in the chord parameter; the shaft's curvature
    is not constant). The physical fit (issue 8, piecewise-linear curvature) follows the same points
    to a fraction of a millimetre: the pipeline's default curve stage."""
    from stickwarp.bendfit import fit_physical_bend
    from stickwarp.synth import ShotModel, SynthConfig

    cfg = SynthConfig(load_profile=profile, centreline_samples=1001, occlusion=False, clutter=False)
    m = ShotModel("slap", 0, config=cfg)
    L = m.stick.heel_s_m
    C = m.state(int(round(m.draw.peak_time_s * cfg.fps))).centreline
    s = np.linspace(0.0, L, len(C))
    ss = np.linspace(0.15, L - 0.10, 48)
    keep = np.all([np.abs(ss - h) > 0.075 for h in (m.draw.top_hand_s_m, m.draw.bottom_hand_s_m)], axis=0)
    P = np.stack([np.interp(ss[keep], s, C[:, k]) for k in range(3)], 1)
    ev = np.linspace(0.15, L - 0.10, 60)
    want = np.stack([np.interp(ev, s, C[:, k]) for k in range(3)], 1)

    def rms(curve) -> float:
        got = curve.points(torch.tensor(ev, device=curve.device)).double().cpu().numpy()
        return float(np.sqrt((np.linalg.norm(got - want, axis=1) ** 2).mean()))

    quad = rms(fit_bend_curve(P, C[0], C[-1], device=device))
    physical = rms(fit_physical_bend(P, C[0], C[-1], shaft_length_m=L, device=device))
    assert quad > 2.0e-3, quad  # the model's own error, before any noise
    assert physical < 0.2e-3, physical
