"""The physical bend fit against exact analytic bends (stickwarp.synth.beam) and as a stage."""

from __future__ import annotations

import types

import numpy as np
import pytest
import torch
import warp as wp

from stickwarp.bendfit import (BENDFIT_QUALITY_KEYS, BendFitConfig, BendFitStage, PhysicalBendFitter, curve_bend_angles_deg,
                               fit_physical_bend)
from stickwarp.bendfit import model as M


def _analytic(profile: str, shot: str, seed: int):
    """The generator's analytic shot at its bend peak (no rendering)."""
    from stickwarp.synth import ShotModel, SynthConfig

    cfg = SynthConfig(load_profile=profile, centreline_samples=1001, occlusion=False, clutter=False)
    m = ShotModel(shot, seed, config=cfg)
    st = m.state(int(round(m.draw.peak_time_s * cfg.fps)))
    return m, st


def _polyline(C: np.ndarray, length: float, hands, *, n: int = 64, margin: float = 0.10, gap: float = 0.075) -> np.ndarray:
    """Points of the true centreline (uniform in arc length) as the skeleton's bins would give
    them: the hosel and blade left out, nothing under the gloves."""
    s = np.linspace(0.0, length, len(C))
    ss = np.linspace(0.0, length - margin, n)
    keep = np.all([np.abs(ss - h) > gap for h in hands], axis=0)
    return np.stack([np.interp(ss[keep], s, C[:, k]) for k in range(3)], 1)


@pytest.mark.parametrize("profile", ["three_point", "cantilever"])
@pytest.mark.parametrize("shot,seed", [("slap", 0), ("wrist", 1)])
def test_exact_bends_give_exact_angles(profile, shot, seed, device):
    """Noise-free check of the issue: marker angles within 0.1 deg of the analytic truth."""
    from stickwarp.curve import fit_bend_curve

    m, st = _analytic(profile, shot, seed)
    L = m.stick.heel_s_m
    P = _polyline(st.centreline, L, (m.draw.top_hand_s_m, m.draw.bottom_hand_s_m))
    curve = fit_physical_bend(P, st.centreline[0], st.centreline[-1], shaft_length_m=L, device=device)
    assert bool(curve.ok)
    got = curve_bend_angles_deg(curve, m.stick.markers, st.pose[:3, :3], m.pairs, length_m=L)
    for k, v in got.items():
        assert abs(v - st.angles_deg[k]) < 0.1, (k, v, st.angles_deg[k])
    assert float(curve.quality[1]) < 2e-4  # residual RMS, m
    # the thesis's quadratic on the same points is off by a lot more on the cantilever (0.9-1.5 deg)
    quad = curve_bend_angles_deg(fit_bend_curve(P, st.centreline[0], st.centreline[-1]), m.stick.markers,
                                 st.pose[:3, :3], m.pairs, length_m=L)
    if profile == "cantilever":
        assert abs(quad["A_C"] - st.angles_deg["A_C"]) > 0.5


def test_model_is_the_beam():
    """The model with the beam's curvature reproduces the generator's centreline (planar case)."""
    from stickwarp.synth.beam import beam_shape, moment_knots

    s_top, s_bot, s_load, L = 0.05, 0.62, 1.55, 1.45
    ks, km = moment_knots("three_point", s_top_m=s_top, s_bottom_m=s_bot, s_load_m=s_load)
    shape = beam_shape(ks, km, load_n=600.0, ei_n_m2=310.0, heel_s_m=L, samples=4001)
    k_peak = 600.0 * km[1] / 310.0
    slope_up = k_peak / (s_bot - s_top)
    slope_down = -k_peak / (s_load - s_bot)
    r = 0.6
    p = torch.zeros(M.N_PARAMS, dtype=torch.float64)
    p[M.KAPPA_1] = torch.tensor([k_peak + slope_up * (r - s_bot), slope_up, slope_down - slope_up], dtype=torch.float64)
    p[M.KNOTS] = torch.tensor([s_top, s_bot], dtype=torch.float64)
    # frame e1 = +x: a positive in-plane curvature turns sections about +x, as the beam's phi does;
    # the tilt places the section at s = r where the beam's angle is phi(r)
    p[3] = float(np.interp(r, shape.s, shape.phi))
    s = torch.linspace(0.0, L, 1001, dtype=torch.float64)
    c, t, _ = M.sample_centreline(p, torch.eye(3, dtype=torch.float64), s, L, r)
    want = np.stack([np.interp(s.numpy(), shape.s, shape.centre[:, k]) for k in range(3)], 1)
    assert np.abs(c.numpy() - want).max() < 2e-5


def test_robust_to_glove_bump_and_strays(device):
    m, st = _analytic("three_point", "slap", 2)
    L = m.stick.heel_s_m
    P = _polyline(st.centreline, L, (m.draw.top_hand_s_m,), gap=0.075)  # bottom glove seen (gate off)
    s = np.linspace(0.0, L - 0.10, 64)
    s = s[np.abs(s - m.draw.top_hand_s_m) > 0.075]
    bump = np.abs(s - m.draw.bottom_hand_s_m) < 0.07
    rng = np.random.default_rng(0)
    P = P.copy()
    P[bump] += np.array([0.0, 0.0, 0.0]) + 0.03 * rng.normal(size=(bump.sum(), 3))  # the glove's points
    strays = rng.integers(0, len(P), 3)
    P[strays] += rng.normal(0.0, 0.05, (3, 3))
    P += rng.normal(0.0, 0.0005, P.shape)
    curve = fit_physical_bend(P, st.centreline[0], st.centreline[-1], shaft_length_m=L, device=device)
    got = curve_bend_angles_deg(curve, m.stick.markers, st.pose[:3, :3], m.pairs, length_m=L)
    assert abs(got["A_C"] - st.angles_deg["A_C"]) < 0.3
    assert float(curve.quality[2]) < 0.95  # the bump and the strays were rejected


def _skeleton_like(P: np.ndarray, butt: np.ndarray, heel: np.ndarray, n_bins: int, device: str):
    """Warp bins as the skeleton stage fills them, one point per bin (the rest empty)."""
    bs = np.zeros((n_bins, 3), np.float32)
    bc = np.zeros(n_bins, np.int32)
    bs[: len(P)] = P
    bc[: len(P)] = 1
    anchors = np.stack([butt, heel]).astype(np.float32)
    return types.SimpleNamespace(
        bin_sum=wp.array(bs, dtype=wp.vec3, device=device), bin_u=wp.zeros(n_bins, dtype=float, device=device),
        bin_count=wp.array(bc, dtype=wp.int32, device=device), anchors=wp.array(anchors, dtype=wp.vec3, device=device))


def test_stage_interface(device):
    from stickwarp.curve import CURVE_QUALITY_KEYS, BendCurve

    m, st = _analytic("cantilever", "wrist", 0)
    L = m.stick.heel_s_m
    P = _polyline(st.centreline, L, (m.draw.top_hand_s_m, m.draw.bottom_hand_s_m))
    sk = _skeleton_like(P, st.centreline[0], st.centreline[-1], 64, device)
    stage = BendFitStage(64, device=device, template=types.SimpleNamespace(butt=np.zeros(3), heel=np.array([0, 0, L])))
    frame = types.SimpleNamespace(skeleton=sk, status=None)
    stage(frame)
    assert bool(frame.curve.ok)
    assert set(CURVE_QUALITY_KEYS) <= set(frame.quality) and set(BENDFIT_QUALITY_KEYS) <= set(frame.quality)
    s = torch.linspace(0.0, L, 129, device=device)
    pts, tan = frame.curve.points(s), frame.curve.tangents(s)
    assert pts.shape == (129, 3) and tan.shape == (129, 3) and pts.dtype == torch.float32
    want = np.stack([np.interp(s.cpu().numpy(), np.linspace(0, L, len(st.centreline)), st.centreline[:, k]) for k in range(3)], 1)
    assert np.abs(pts.cpu().numpy() - want).max() < 1e-3  # the butt and heel, outside the data, too
    seg = (pts[1:] - pts[:-1]).norm(dim=1).sum()
    assert abs(float(seg) - L) < 1e-4  # arc length from the butt: what the FEM's constraints assume
    s0, s1 = frame.curve.s_range.tolist()
    assert 0.0 <= s0 < 0.2 and 1.3 < s1 < 1.36
    assert frame.polyline.shape == (64, 3) and int(frame.polyline_valid.sum()) == len(P)
    # thesis mode: the quadratic, same interface
    thesis = BendFitStage(64, BendFitConfig(mode="thesis"), device)
    f2 = types.SimpleNamespace(skeleton=sk, status=None)
    thesis(f2)
    assert isinstance(f2.curve, BendCurve) and bool(f2.curve.ok)
    assert f2.curve.points(s).shape == (129, 3)
    # too few points: not ok; a failed earlier stage: passed through
    few = _skeleton_like(P[:5], st.centreline[0], st.centreline[-1], 64, device)
    assert not bool(stage.run(few).ok)
    failed = types.SimpleNamespace(skeleton=sk, status="failed: align")
    stage(failed)
    assert not hasattr(failed, "curve")


def test_config_validation():
    with pytest.raises(ValueError):
        BendFitConfig(mode="cubic")
    with pytest.raises(ValueError):
        BendFitConfig(top_knot_m=(0.2, 0.0, 0.4))
    PhysicalBendFitter(16, BendFitConfig(), "cpu")


def _noisy_bins(profile: str, shot: str, seed: int, frames, n_bins: int = 64, noise_m: float = 0.002):
    """Skeleton-like bins of consecutive frames: the true centreline with noise, the gloves' gaps,
    a few stray bins (what the robust weights must reject)."""
    from stickwarp.synth import ShotModel, SynthConfig

    cfg = SynthConfig(load_profile=profile, centreline_samples=1001, occlusion=False, clutter=False)
    m = ShotModel(shot, seed, config=cfg)
    L = m.stick.heel_s_m
    rng = np.random.default_rng(seed)
    peak = int(round(m.draw.peak_time_s * cfg.fps))
    out = []
    for f in frames:
        st = m.state(peak + f)
        s = np.linspace(0.0, L, len(st.centreline))
        ss = np.linspace(0.0, L - 0.10, n_bins)
        keep = np.all([np.abs(ss - h) > 0.075 for h in (m.draw.top_hand_s_m, m.draw.bottom_hand_s_m)], axis=0)
        P = np.stack([np.interp(ss, s, st.centreline[:, k]) for k in range(3)], 1) + rng.normal(0.0, noise_m, (n_bins, 3))
        strays = rng.choice(np.flatnonzero(keep), 2, replace=False)
        P[strays] += rng.normal(0.0, 0.04, (2, 3))
        out.append((P, keep, np.stack([st.centreline[0], st.centreline[-1]])))
    return m, out


def _assert_same_fit(a: PhysicalBendFitter, b: PhysicalBendFitter) -> None:
    """The Warp fit and the torch reference agree to float64 rounding of the same algorithm (the
    finite-difference Jacobians differ at 1e-11). Over a warm-started run of frames the rounding
    adds up: on a 2-core AMD EPYC the parameters drift apart by 1.2e-7 (2 threads) to 2.5e-7 (1
    thread), the tangents by 5e-9 to 1.1e-8, the points by 1.5e-9 m; the bounds leave 4-10x room
    (a layout or schedule bug moves them by orders of magnitude more)."""
    assert torch.allclose(a.params.cpu(), b.params.cpu(), rtol=0.0, atol=1e-6), (a.params, b.params)
    assert torch.allclose(a.frame.cpu(), b.frame.cpu(), rtol=0.0, atol=1e-9)
    assert (a.points_table.cpu() - b.points_table.cpu()).abs().max() < 1e-8  # metres
    assert (a.tangents_table.cpu() - b.tangents_table.cpu()).abs().max() < 1e-7
    assert torch.allclose(a.quality.cpu(), b.quality.cpu(), rtol=1e-5, atol=1e-7), (a.quality, b.quality)
    assert torch.allclose(a.s_range.cpu(), b.s_range.cpu(), atol=1e-6)
    assert torch.allclose(a.weights.cpu(), b.weights.cpu(), atol=1e-6)
    assert torch.equal(a.polyline_valid.cpu(), b.polyline_valid.cpu())
    assert torch.equal(a.polyline.cpu(), b.polyline.cpu())


@pytest.mark.parametrize("profile,shot,seed", [("three_point", "slap", 0), ("cantilever", "wrist", 3)])
def test_warp_fit_matches_torch_reference(profile, shot, seed, device):
    """The fast path (Warp kernels, one launch schedule) against the reference (batched torch ops):
    the same fit on noisy bins with glove gaps and strays, cold start each frame, through the
    skeleton's bin interface; and the marker angles it gives."""
    m, frames = _noisy_bins(profile, shot, seed, (-2, 0))
    L = m.stick.heel_s_m
    fast = PhysicalBendFitter(64, device=device, shaft_length_m=L, backend="warp")
    ref = PhysicalBendFitter(64, device=device, shaft_length_m=L, backend="torch")
    for P, keep, anchors in frames:
        sk = _skeleton_like(P[keep], anchors[0], anchors[1], 64, device)
        fast(sk.bin_sum, sk.bin_u, sk.bin_count, sk.anchors)
        ref(sk.bin_sum, sk.bin_u, sk.bin_count, sk.anchors)
        _assert_same_fit(fast, ref)
        assert bool(fast.curve.ok)
        st = m.state(0)
        got = curve_bend_angles_deg(fast.curve, m.stick.markers, st.pose[:3, :3], m.pairs, length_m=L)
        want = curve_bend_angles_deg(ref.curve, m.stick.markers, st.pose[:3, :3], m.pairs, length_m=L)
        for k in got:
            assert abs(got[k] - want[k]) < 1e-6, (k, got[k], want[k])


def test_warp_fit_warm_start_and_layouts_match_reference(device):
    """Warm-started frame to frame (the fixed-count schedule of the frame loop), from torch
    tensors, with the CUDA layout (a thread per table sample) and the CPU one: all as the reference."""
    cfg = BendFitConfig(warm_start=True)
    m, frames = _noisy_bins("three_point", "slap", 1, (-3, -2, -1, 0, 1))
    L = m.stick.heel_s_m
    ref = PhysicalBendFitter(64, cfg, device, shaft_length_m=L, backend="torch")
    fast = PhysicalBendFitter(64, cfg, device, shaft_length_m=L, backend="warp")
    other = PhysicalBendFitter(64, cfg, device, shaft_length_m=L, backend="warp", use_graph=False)
    other._solver.samples_per_thread = 1 if fast._solver.samples_per_thread > 1 else 7
    for P, keep, anchors in frames:
        args = (torch.as_tensor(P, device=device), torch.as_tensor(keep, device=device), torch.as_tensor(anchors, device=device))
        for f in (ref, fast, other):
            f.fit(*args)
        _assert_same_fit(fast, ref)
        _assert_same_fit(other, ref)
    # a reset forgets the warm start in both
    ref.reset()
    fast.reset()
    ref.fit(*args)
    fast.fit(*args)
    _assert_same_fit(fast, ref)


def test_warp_fit_degenerate_input(device):
    """Too few points: not ok, as the reference; the next good frame fits again."""
    m, st = _analytic("three_point", "slap", 0)
    L = m.stick.heel_s_m
    P = _polyline(st.centreline, L, (m.draw.top_hand_s_m, m.draw.bottom_hand_s_m))
    fast = PhysicalBendFitter(64, device=device, shaft_length_m=L)
    ref = PhysicalBendFitter(64, device=device, shaft_length_m=L, backend="torch")
    for pts in (P[:5], P):
        sk = _skeleton_like(pts, st.centreline[0], st.centreline[-1], 64, device)
        for f in (fast, ref):
            f(sk.bin_sum, sk.bin_u, sk.bin_count, sk.anchors)
        assert bool(fast.curve.ok) == bool(ref.curve.ok) == (len(pts) > 8)
        assert float(fast.quality[4]) == float(ref.quality[4]) == len(pts)
        if len(pts) > 8:  # (five points leave the 14 unknowns ill-posed: rounding shows)
            _assert_same_fit(fast, ref)


@pytest.mark.parametrize("options", [dict(planar=False), dict(energy_weight_m=0.0, sign_weight=0.0),
                                     dict(knot_candidates=5, samples=97, plane_iterations=0)])
def test_warp_fit_matches_reference_across_options(options, device):
    """The kernels follow the configuration as the reference does: both bend components free, no
    energy or sign rows, another grid and table."""
    cfg = BendFitConfig(**options)
    m, frames = _noisy_bins("three_point", "wrist", 2, (-1, 0))
    L = m.stick.heel_s_m
    fast = PhysicalBendFitter(64, cfg, device, shaft_length_m=L)
    ref = PhysicalBendFitter(64, cfg, device, shaft_length_m=L, backend="torch")
    for P, keep, anchors in frames:
        args = (torch.as_tensor(P, device=device), torch.as_tensor(keep, device=device), torch.as_tensor(anchors, device=device))
        fast.fit(*args)
        ref.fit(*args)
        _assert_same_fit(fast, ref)


@pytest.mark.parametrize("samples", [1, 2, 3, 17, 257])
def test_transport_frames_matches_sequential_loop(samples, device):
    """The log-step scan of :func:`transport_frames` against the sequential product it replaced
    (each frame the minimal rotation between consecutive tangents times the previous one), on a
    curve that leaves its plane."""
    gen = torch.Generator().manual_seed(samples)
    s = torch.linspace(0.0, 1.4, samples, dtype=torch.float64)
    t = torch.stack([0.3 * torch.sin(2.0 * s), 0.2 * s ** 2, torch.ones_like(s)], -1)
    t = t + 0.01 * torch.randn(t.shape, generator=gen, dtype=torch.float64)
    t = (t / t.norm(dim=-1, keepdim=True)).to(device)
    start = M.rotation_vector_matrix(torch.tensor([0.1, -0.2, 0.7], dtype=torch.float64)).to(device)

    def minimal(a, b):
        axis = torch.linalg.cross(a, b, dim=-1)
        angle = torch.atan2(axis.norm(dim=-1), (a * b).sum(-1))
        return M.rotation_vector_matrix(axis / axis.norm(dim=-1).clamp_min(1e-30)[..., None] * angle[..., None])

    ref = [minimal(start[:, 2], t[0]) @ start]
    for k in range(1, samples):
        ref.append(minimal(t[k - 1], t[k]) @ ref[-1])
    ref = torch.stack(ref)
    Q = M.transport_frames(t, start)
    assert Q.shape == (samples, 3, 3)
    assert (Q - ref).abs().max().item() < 1e-12
    assert torch.allclose(Q[:, :, 2], t, atol=1e-12)  # each section's axis on its tangent
