"""The surface bend fit (stickwarp.bendfit.surface) against the generator's analytic bends."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stickwarp.bendfit import model as M
from stickwarp.bendfit import surface as S
from stickwarp.measure import bend_angles_deg


def _state(profile: str, shot: str = "slap", seed: int = 0):
    from stickwarp.synth import ShotModel, SynthConfig

    cfg = SynthConfig(load_profile=profile, occlusion=False, clutter=False)
    m = ShotModel(shot, seed, config=cfg)
    return m, m.state(int(round(m.draw.peak_time_s * cfg.fps)))


def _angles(fit_R, fit_t, bend, markers: dict, L: float, pairs) -> dict:
    names = list(markers)
    rest = torch.as_tensor(np.concatenate([np.asarray(markers[n], np.float64).reshape(3, 3) for n in names]),
                           device=bend.device)  # the fit's device (CUDA: the tests failed on mixed devices)
    v, _ = S.deform_template(rest, bend, length_m=L)
    v = v @ fit_R.T + fit_t
    got = bend_angles_deg({n: v[3 * k:3 * k + 3] for k, n in enumerate(names)},
                          {n: rest[3 * k:3 * k + 3] for k, n in enumerate(names)}, pairs)
    return {k: float(x) for k, x in got.items()}


def test_straight_is_identity_and_constant_curvature_is_an_arc(device):
    rest = torch.tensor([[0.0, 0.0, z] for z in np.linspace(0.0, 1.45, 30)], dtype=torch.float64, device=device)
    zero = torch.zeros(8, dtype=torch.float64, device=device)
    v, Q = S.deform_template(rest, zero, length_m=1.45)
    assert torch.allclose(v, rest) and torch.allclose(Q, torch.eye(3, dtype=torch.float64, device=device).expand_as(Q))
    k = 0.4  # 1/m about x from the butt (top knot at 0): an arc of radius 2.5 m in the y-z plane
    bend = torch.tensor([k, 0, 0, 0, 0, 0, 0.0, 1.0], dtype=torch.float64, device=device)
    v, _ = S.deform_template(rest, bend, length_m=1.45, table_samples=513)
    centre = torch.tensor([0.0, -1.0 / k, 0.0], dtype=torch.float64, device=device)
    radius = (v - centre).norm(dim=1)
    assert torch.allclose(radius, torch.full_like(radius, 1.0 / k), atol=2e-6)


@pytest.mark.parametrize("profile", ["three_point", "cantilever"])
def test_model_parameters_of_the_true_bend(profile, device):
    """The generator's bent surface is this model's: fitted vertex by vertex, 0.2 mm and 0.05 deg."""
    m, st = _state(profile)
    g = m.stick
    rest = torch.as_tensor(g.vertices, dtype=torch.float64, device=device)
    target = torch.as_tensor(st.stick_vertices, dtype=torch.float64, device=device)
    pose = torch.as_tensor(st.pose, dtype=torch.float64, device=device)
    arc = torch.as_tensor(g.arc_s, dtype=torch.float64, device=device)
    R, t, b = S.fit_to_vertices(rest, target, pose[:3, :3], pose[:3, 3], length_m=g.heel_s_m, iterations=10, arc_m=arc)
    v, _ = S.deform_template(rest, b, length_m=g.heel_s_m, arc_m=arc)
    assert float(((v @ R.T + t) - target).norm(dim=1).max()) < 2e-4
    got = _angles(R, t, b, g.markers, g.heel_s_m, m.pairs)
    for key, true in st.angles_deg.items():
        assert abs(got[key] - true) < 0.05, (key, got[key], true)


def _one_sided(device, rng: np.random.Generator, *, arc: bool, sample: int | None, sigma_m: float):
    """The generator's three-point bend at its peak seen from a camera 3.4 m off: the model's
    parameters of it (``R0, t0, b_true``) and the camera-facing vertices' points with depth noise of
    ``sigma_m`` along the rays (``sample`` of them, or all)."""
    from types import SimpleNamespace

    m, st = _state("three_point")
    g = m.stick
    L = g.heel_s_m
    rest = torch.as_tensor(g.vertices, dtype=torch.float64, device=device)
    faces = torch.as_tensor(np.asarray(g.faces, np.int64), device=device)
    normals = S.surface_normals(rest, faces)
    arc_m = torch.as_tensor(g.arc_s, dtype=torch.float64, device=device) if arc else None
    pose = torch.as_tensor(st.pose, dtype=torch.float64, device=device)
    R0, t0, b_true = S.fit_to_vertices(rest, torch.as_tensor(st.stick_vertices, dtype=torch.float64, device=device),
                                       pose[:3, :3], pose[:3, 3], length_m=L, iterations=10, arc_m=arc_m)
    verts = np.asarray(st.stick_vertices, np.float64)
    eye = verts.mean(0) + 3.4 * np.array([0.0, -1.0, 0.25]) / math.hypot(1.0, 0.25)
    _, Q = S.deform_template(rest, b_true, length_m=L, arc_m=arc_m)
    n_world = (((R0 @ Q) @ normals[..., None])[..., 0]).cpu().numpy()
    ray = verts - eye
    dist = np.linalg.norm(ray, axis=1)
    ray /= dist[:, None]
    seen = np.nonzero((n_world * ray).sum(1) < -0.2)[0]
    if sample is not None:
        seen = rng.choice(seen, size=min(sample, len(seen)), replace=False)
    points = eye + (dist[seen] + rng.normal(0.0, sigma_m, len(seen)))[:, None] * ray[seen]
    return SimpleNamespace(m=m, st=st, g=g, L=L, rest=rest, faces=faces, normals=normals, arc=arc_m, R0=R0, t0=t0,
                           b_true=b_true, verts=verts, eye=eye, ray=ray, dist=dist, seen=seen, points=points)


def _offset_pose(R0: torch.Tensor, t0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The start pose of the tests: turned by 1 deg about x, moved by (5, 0, -3) mm."""
    turn = M.rotation_vector_matrix(torch.tensor([math.radians(1.0), 0.0, 0.0], dtype=R0.dtype, device=R0.device))
    return turn @ R0, t0 + torch.tensor([0.005, 0.0, -0.003], dtype=t0.dtype, device=t0.device)


def test_fit_to_a_noisy_one_sided_cloud_with_clutter(device):
    """Depth noise along the camera rays, the back side unseen, clutter: the bend from a start 20 %
    short of it and 1 deg / 5 mm off, within 0.6 deg; the same start without the fit is > 3 deg off."""
    rng = np.random.default_rng(3)
    c = _one_sided(device, rng, arc=False, sample=400, sigma_m=0.003)
    g, L, m = c.g, c.L, c.m
    clutter = c.verts.mean(0) + rng.uniform(-0.8, 0.8, (300, 3))
    cloud = torch.as_tensor(np.concatenate([c.points, clutter]), device=device)
    # the start: bend 20 % short, turned by 1 deg about the shaft's normal, moved 5 mm
    b0 = c.b_true.clone()
    b0[:6] *= 0.8
    R1, t1 = _offset_pose(c.R0, c.t0)
    truth = c.st.angles_deg
    start = _angles(R1, t1, b0, g.markers, L, m.pairs)
    assert max(abs(start[k] - truth[k]) for k in truth) > 3.0
    fit = S.fit_surface_bend(cloud, c.rest, c.normals, R1, t1, b0, torch.as_tensor(c.eye, device=device), length_m=L,
                             exclude_below_m=None)
    got = _angles(fit.rotation, fit.translation, fit.bend, g.markers, L, m.pairs)
    for key, true in truth.items():
        assert abs(got[key] - true) < 0.6, (key, got[key], true)
    assert float(fit.inliers) > 200
    assert float(fit.residual_rms_m) < 0.004


def test_surface_normals_against_numpy_and_the_same_on_every_call(device):
    """Area-weighted vertex normals against numpy's corner sums; on CUDA each vertex gathers its
    faces' normals in a fixed order (no float atomics): two calls give the same bits. The gather's
    table lists every vertex's corners in order, padded."""
    from stickwarp.template import make_stick

    st = make_stick()
    v = torch.as_tensor(st.surface_vertices, dtype=torch.float64, device=device)
    f = torch.as_tensor(st.surface_faces, dtype=torch.long, device=device)
    vn, fn_ = v.cpu().numpy(), f.cpu().numpy()
    fn = np.cross(vn[fn_[:, 1]] - vn[fn_[:, 0]], vn[fn_[:, 2]] - vn[fn_[:, 0]])
    ref = np.zeros_like(vn)
    for k in range(3):
        np.add.at(ref, fn_[:, k], fn)
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    a, b = S.surface_normals(v, f), S.surface_normals(v, f)
    assert torch.equal(a, b)
    np.testing.assert_allclose(a.cpu().numpy(), ref, atol=1e-12)
    table = S._corner_table(f, v.shape[0]).cpu().numpy()
    F = len(fn_)
    for vert in (0, 17, len(vn) - 1):
        row = table[vert][table[vert] < 3 * F]
        assert np.array_equal(row, np.flatnonzero(fn_.T.reshape(-1) == vert))
        assert (table[vert][len(row):] == 3 * F).all()


def test_shape_errors_name_the_argument():
    z = torch.zeros(8, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"\(N, 3\) points"):
        S.fit_surface_bend(torch.zeros(5, 2), torch.zeros(4, 3), torch.zeros(4, 3), torch.eye(3), torch.zeros(3), z,
                           torch.zeros(3), length_m=1.45)
    with pytest.raises(ValueError, match=r"\(8,\) bend"):
        S.fit_surface_bend(torch.zeros(5, 3), torch.zeros(4, 3), torch.zeros(4, 3), torch.eye(3), torch.zeros(3),
                           torch.zeros(7), torch.zeros(3), length_m=1.45)


def test_raycast_association_leaves_occluders_out(device):
    """The rays' first hits: a slab of points 3 cm in front of the mid shaft (a glove) and clutter
    do not pull the fit; without the faces the raycast association is an error."""
    rng = np.random.default_rng(5)
    c = _one_sided(device, rng, arc=True, sample=400, sigma_m=0.003)
    g, L, m = c.g, c.L, c.m
    mid = c.seen[(np.asarray(g.arc_s)[c.seen] > 0.5) & (np.asarray(g.arc_s)[c.seen] < 0.7)]
    glove = c.eye + (c.dist[mid] - 0.03)[:, None] * c.ray[mid]  # in front of the shaft along the same rays
    clutter = c.verts.mean(0) + rng.uniform(-0.8, 0.8, (300, 3))
    cloud = torch.as_tensor(np.concatenate([c.points, glove, clutter]), device=device)
    b0 = c.b_true.clone()
    b0[:6] *= 0.8
    kw = dict(length_m=L, exclude_below_m=None, arc_m=c.arc)
    view = torch.as_tensor(c.eye, device=device)
    fit = S.fit_surface_bend(cloud, c.rest, c.normals, c.R0, c.t0, b0, view,
                             association=("nearest", "nearest", "raycast", "raycast"), faces=c.faces,
                             iterations_per_radius=5, **kw)
    got = _angles(fit.rotation, fit.translation, fit.bend, g.markers, L, m.pairs)
    for key, true in c.st.angles_deg.items():
        assert abs(got[key] - true) < 0.5, (key, got[key], true)
    assert float(fit.residual_rms_m) < 0.004
    # the robust cost counts every cropped point off the surface (the glove's at least) as 1, the
    # surface's own by their residuals: far less than one each
    assert len(glove) <= float(fit.cost) < len(glove) + 0.25 * len(c.points)
    with pytest.raises(ValueError, match="needs the template's faces"):
        S.fit_surface_bend(cloud, c.rest, c.normals, c.R0, c.t0, b0, view, association="raycast", **kw)


def test_pose_prior_holds_the_pose_near_its_start(device):
    """A tight pose prior keeps the start's rotation and centroid (the bend still fitted); without it
    the fit moves the pose back from the 1 deg / 5 mm offset start toward the truth."""
    c = _one_sided(device, np.random.default_rng(11), arc=True, sample=None, sigma_m=0.002)
    R1, t1 = _offset_pose(c.R0, c.t0)
    kw = dict(length_m=c.L, exclude_below_m=None, arc_m=c.arc, iterations_per_radius=4)
    cloud, view = torch.as_tensor(c.points, device=device), torch.as_tensor(c.eye, device=device)

    def departure(fit):
        return (math.degrees(float(S._log_so3(fit.rotation @ R1.T).norm())),
                float(((fit.rotation - R1) @ c.rest.mean(0) + fit.translation - t1).norm()))

    held = S.fit_surface_bend(cloud, c.rest, c.normals, R1, t1, c.b_true, view, pose_rotation_sd_rad=1e-5,
                              pose_translation_sd_m=1e-6, **kw)
    free = S.fit_surface_bend(cloud, c.rest, c.normals, R1, t1, c.b_true, view, **kw)
    turned, moved = departure(held)
    assert turned < 0.05 and moved < 2e-4, (turned, moved)
    turned, moved = departure(free)
    assert turned > 0.5 or moved > 0.003, (turned, moved)


def _glove_scene(device, seed: int = 0):
    """A straight shaft's camera-side points (every 1 cm, 2 mm noise) with a 5 cm glove ring around
    0.55-0.70 m (where the shaft's own points are hidden) and an arm-like line 7-14 cm off the axis."""
    g = torch.Generator().manual_seed(seed)
    z = torch.arange(0.0, 1.45, 0.01, dtype=torch.float64)
    z = z[(z < 0.545) | (z > 0.705)]
    noise = 0.002 * torch.randn(len(z), 2, generator=g, dtype=torch.float64)  # across the shaft
    shaft = torch.stack([0.01 + noise[:, 0], noise[:, 1], z], 1)
    a = torch.rand(300, generator=g, dtype=torch.float64) * 2 * math.pi
    zg = 0.55 + 0.15 * torch.rand(300, generator=g, dtype=torch.float64)
    glove = torch.stack([0.05 * torch.cos(a), 0.05 * torch.sin(a), zg], 1)
    t = torch.linspace(0.07, 0.14, 40, dtype=torch.float64)
    arm = torch.stack([t, torch.zeros_like(t), 0.3 + t], 1)
    line = torch.stack([torch.zeros(60), torch.zeros(60), torch.linspace(0, 1.45, 60)], 1).double()
    return [x.to(device) for x in (shaft, glove, arm, line)]


def test_hand_zones_drop_the_glove_and_keep_the_shaft(device):
    shaft, glove, arm, line = _glove_scene(device)
    keep, held = S.hand_zones(torch.cat([shaft, glove, arm]), line, dilate_bins=0)
    ks, kg, ka = keep[:len(shaft)], keep[len(shaft):len(shaft) + len(glove)], keep[len(shaft) + len(glove):]
    assert held.nonzero().flatten().tolist() == [11, 12, 13]  # 0.55-0.70 m
    assert not bool(kg.any())  # every glove point within 8 cm of the axis there
    assert bool(ks.all()) and bool(ka.all())  # the shaft's points are outside the zone; the arm is sparse
    # no glove: nothing is held, nothing dropped (the shaft's noise stays inside the band's inner radius)
    keep0, held0 = S.hand_zones(shaft, line)
    assert bool(keep0.all()) and not bool(held0.any())
    # the threshold is a count: a sparser glove than min_points per stretch is not a hand
    keep1, held1 = S.hand_zones(torch.cat([shaft, glove[:20]]), line, min_points=12, dilate_bins=0)
    assert not bool(held1.any())
    empty_keep, _ = S.hand_zones(shaft[:0], line)
    assert empty_keep.shape == (0,)
    with pytest.raises(ValueError, match="centreline"):
        S.hand_zones(shaft, line[:1])


def test_scaled_start_keeps_the_surface_in_place_and_scales_the_curvature(device):
    rest = torch.stack([torch.zeros(80), torch.zeros(80), torch.linspace(0, 1.45, 80)], 1).double().to(device)
    b = torch.tensor([0.2, -0.1, 0.05, 0.01, 0.0, 0.0, 0.1, 0.55], dtype=torch.float64, device=device)
    R = torch.as_tensor(M.rotation_vector_matrix(torch.tensor([0.1, -0.3, 0.2], dtype=torch.float64)), device=device)
    t = torch.tensor([0.2, 0.5, 1.0], dtype=torch.float64, device=device)
    R1, t1, b1 = S.scaled_start(rest, R, t, b, 1.0, length_m=1.45)
    assert torch.allclose(R1, R, atol=1e-9) and torch.allclose(t1, t, atol=1e-9) and torch.equal(b1, b)
    R2, t2, b2 = S.scaled_start(rest, R, t, b, 1.5, length_m=1.45)
    assert torch.allclose(b2[:6], 1.5 * b[:6]) and torch.equal(b2[6:], b[6:])
    v0 = S.deform_template(rest, b, length_m=1.45)[0] @ R.T + t
    v2 = S.deform_template(rest, b2, length_m=1.45)[0] @ R2.T + t2
    # overlaid: the centroids coincide and the scaled shape stays within its bend's sagitta change
    assert float((v2.mean(0) - v0.mean(0)).norm()) < 1e-9
    assert float((v2 - v0).norm(dim=1).max()) < 0.05
    assert abs(float(torch.det(R2)) - 1.0) < 1e-9


class _RefusedCapture:
    """A ``wp.ScopedCapture`` whose capture fails (the plans' launched fallback)."""

    def __init__(self, *a, **k):
        pass

    def __enter__(self):
        raise RuntimeError("no capture here")

    def __exit__(self, *exc):
        return False


def test_vertex_fit_plan_replays_its_iterations_as_a_graph(device, monkeypatch):
    """The fused plan's second call of an iteration count is captured (CUDA) and gives what the
    first, launched, call gave; where a capture fails (on the CPU: graphs forced on and a capture
    that raises) the plan warns and launches directly, with the same results."""
    monkeypatch.setattr(S, "_NORMAL_EQUATIONS_KERNEL", True)
    monkeypatch.setattr(S, "_VERTEX_FIT_FUSED", True)
    g, rest, target, arc, pose, R1, t1 = _vertex_fit_case(device)
    S._VERTEX_FIT_PLANS.clear()
    b = torch.tensor([0.0] * 6 + [0.05, 0.55], dtype=torch.float64, device=device)
    plan = S._vertex_fit_plan(rest, arc, length_m=g.heel_s_m, reference_m=0.6, table_samples=129, min_gap_m=0.05)
    mean, inv_var = S._bend_prior(b, knot_sd_m=0.3, curvature_sd_per_m=10.0, slope_sd_per_m2=50.0)
    w = torch.ones(rest.shape[0], dtype=torch.float64, device=device)
    if torch.device(device).type != "cuda":
        plan.use_graph = True
        monkeypatch.setattr(S.wp, "ScopedCapture", _RefusedCapture)
    first = plan.run(target, R1, t1, b, w, mean, inv_var, 3, with_cost=True)
    if torch.device(device).type == "cuda":
        second = plan.run(target, R1, t1, b, w, mean, inv_var, 3, with_cost=True)
        assert (3, True) in plan._graphs
        third = plan.run(target, R1, t1, b, w, mean, inv_var, 3, with_cost=True)  # the replay
        for a, c, d in zip(first, second, third):
            assert torch.equal(a, c) and torch.equal(a, d)
    else:
        with pytest.warns(RuntimeWarning, match="graph capture of the vertex fit failed"):
            second = plan.run(target, R1, t1, b, w, mean, inv_var, 3, with_cost=True)
        assert not plan.use_graph and not plan._graphs
        for a, c in zip(first, second):
            assert torch.equal(a, c)
    S._VERTEX_FIT_PLANS.clear()


def _subsampled_start(profile: str, device):
    """The generator's peak bend of ``profile`` on every fourth vertex: ``(shot model, geometry,
    rest (V, 3), the model's start R0, t0, b0 fitted to it)``."""
    m, st = _state(profile)
    g = m.stick
    rest = torch.as_tensor(g.vertices, dtype=torch.float64, device=device)[::4].contiguous()
    pose = torch.as_tensor(st.pose, dtype=torch.float64, device=device)
    R0, t0, b0 = S.fit_to_vertices(rest, torch.as_tensor(st.stick_vertices[::4], dtype=torch.float64, device=device),
                                   pose[:3, :3], pose[:3, 3], length_m=g.heel_s_m, iterations=6)
    return m, g, rest, R0, t0, b0


def test_profile_starts_are_profile_start_each_with_its_surface(device):
    """``profile_starts``: per profile exactly ``profile_start``'s result (one host read for all),
    with the start's posed surface."""
    m, g, rest, R0, t0, b0 = _subsampled_start("three_point", device)
    profiles = ("cantilever", "three_point", "between")
    many = S.profile_starts(rest, R0, t0, b0, profiles, length_m=g.heel_s_m, load_arc_m=m.s_load_m)
    assert len(many) == 3 and S.profile_starts(rest, R0, t0, b0, (), length_m=g.heel_s_m, load_arc_m=1.6) == []
    # CUDA batches the profiles (one Kabsch launch, batched matmuls): cuBLAS may sum a batch of three
    # in another order than a batch of one, so the poses agree there to rounding, on the CPU exactly
    close = (lambda a, c: float((a - c).abs().max()) < 1e-9) if torch.device(device).type == "cuda" else torch.equal
    for profile, (R, t, b, surface) in zip(profiles, many):
        R1, t1, b1 = S.profile_start(rest, R0, t0, b0, profile, length_m=g.heel_s_m, load_arc_m=m.s_load_m)
        assert close(R, R1) and close(t, t1) and torch.equal(b, b1)
        v = S.deform_template(rest, b, length_m=g.heel_s_m)[0] @ R.T + t
        assert close(surface, v)


def test_kabsch_kernel_matches_torch_svd(device, monkeypatch):
    """``surface_kabsch_kernel`` (``wp.svd3``: rotations for U and V, the sign on the smallest singular
    value) against torch's SVD with the determinant correction: cross-covariances of both signs of
    determinant and of a stick's elongated shape, and the starts of ``profile_starts`` built on it."""
    g = torch.Generator().manual_seed(11)
    stick = torch.tensor([0.012, 0.009, 0.5], dtype=torch.float64)
    for k in range(12):
        a = torch.randn(200, 3, generator=g, dtype=torch.float64) * (stick if k % 2 else 1.0)
        R_true = M.rotation_vector_matrix(torch.randn(3, generator=g, dtype=torch.float64))
        b = a @ R_true.T + torch.randn(3, generator=g, dtype=torch.float64)
        b = b + 0.02 * torch.randn(200, 3, generator=g, dtype=torch.float64)
        if k % 3 == 2:
            b = b * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)  # a mirror: det(H) < 0
        a, b = a.to(device), b.to(device)
        ca, cb = a.mean(0), b.mean(0)
        H = (a - ca).T @ (b - cb)
        R, t = (x[0] for x in S._kabsch_kernels(H[None], ca[None], cb[None]))
        U, _, Vt = torch.linalg.svd(H)
        D = torch.eye(3, dtype=torch.float64, device=device)
        D[2, 2] = torch.sign(torch.det(Vt.T @ U.T))
        R_ref = Vt.T @ D @ U.T
        # svd3's fixed Jacobi sweeps: 1e-11 to 3e-10 on the stick's elongated covariances, 1e-15 on round ones
        assert float((R - R_ref).abs().max()) < 1e-9, k
        assert float((t - (cb - R_ref @ ca)).abs().max()) < 1e-9 and abs(float(torch.det(R)) - 1.0) < 1e-12
    m, geo, rest, R0, t0, b0 = _subsampled_start("cantilever", device)
    profiles = ("cantilever", "three_point", "between")
    for turn_from in (None, 0.2, 0.9):  # 0.9: past the bottom knot (the three-point profile's other branch)
        runs = {}
        for forced in (False, True):  # the host's arithmetic and torch's SVD; the kernels
            monkeypatch.setattr(S, "_KABSCH_KERNEL", forced)
            runs[forced] = S.profile_starts(rest, R0, t0, b0, profiles, length_m=geo.heel_s_m,
                                            load_arc_m=m.s_load_m, turn_from_m=turn_from)
        for (R, t, b, v), (R1, t1, b1, v1) in zip(runs[False], runs[True]):
            assert float((b - b1).abs().max()) <= 1e-12 * float(b.abs().max()), (turn_from, b, b1)
            assert float((R - R1).abs().max()) < 1e-9 and float((t - t1).abs().max()) < 1e-9
            assert float((v - v1).abs().max()) < 1e-9
    with pytest.raises(ValueError, match="profile"):
        S.profile_starts(rest, R0, t0, b0, ("cantilever", "bogus"), length_m=geo.heel_s_m, load_arc_m=m.s_load_m)


def test_raycast_hits_on_the_excluded_butt_pair_nothing(device):
    """``exclude_below_m`` holds for the rays' hits too: the points seen on the butt's first 0.2 m
    alone give no pair and each costs 1 (a glove there cannot be explained by turning the butt into
    it); with the exclusion off they are the surface's inliers."""
    c = _one_sided(device, np.random.default_rng(7), arc=True, sample=None, sigma_m=0.001)
    butt = np.asarray(c.g.arc_s)[c.seen] < 0.2
    cloud = torch.as_tensor(c.points[butt], device=device)
    assert len(cloud) >= 20
    view = torch.as_tensor(c.eye, device=device)
    kw = dict(length_m=c.L, arc_m=c.arc, association="raycast", faces=c.faces, radii_m=(0.01,),
              iterations_per_radius=0)
    off = S.fit_surface_bend(cloud, c.rest, c.normals, c.R0, c.t0, c.b_true, view, exclude_below_m=0.2, **kw)
    on = S.fit_surface_bend(cloud, c.rest, c.normals, c.R0, c.t0, c.b_true, view, exclude_below_m=None, **kw)
    assert float(off.cost) == pytest.approx(len(cloud))
    assert float(on.cost) < 0.2 * len(cloud)


def _kappa_at(bend: torch.Tensor, s: float, reference_m: float = 0.6) -> torch.Tensor:
    """Both curvature components (2,) of bend parameters (8,) at arc length ``s``, 1/m."""
    k = bend[:6].reshape(2, 3)
    if s < float(bend[6]):
        return torch.zeros(2, dtype=bend.dtype, device=bend.device)
    return k[:, 0] + k[:, 1] * (s - reference_m) + k[:, 2] * max(0.0, s - float(bend[7]))


def _loaded_start(source: str, device):
    """A generated loaded state of ``source``'s loading and the model's fit of its true vertices:
    ``(model, state, stick, heel arc, load arc, rest (V, 3), R0, t0, b0)``."""
    m, st = _state(source)
    g = m.stick
    rest = torch.as_tensor(g.vertices, dtype=torch.float64, device=device)
    pose = torch.as_tensor(st.pose, dtype=torch.float64, device=device)
    R0, t0, b0 = S.fit_to_vertices(rest, torch.as_tensor(st.stick_vertices, dtype=torch.float64, device=device),
                                   pose[:3, :3], pose[:3, 3], length_m=g.heel_s_m, iterations=10)
    return m, st, g, g.heel_s_m, m.s_load_m, rest, R0, t0, b0


@pytest.mark.parametrize("profile", ["cantilever", "three_point", "between"])
def test_profile_start_redistributes_the_turn(profile, device):
    """The start's turn from the top knot to the heel kept per component, along the named loading's
    curvature (zero at the load point; zero slope change for the cantilever, zero at the top knot for
    three-point); the generator's own loading comes back as it is, the other one does not."""
    for source in ("cantilever", "three_point"):
        m, st, g, L, sl, rest, R0, t0, b0 = _loaded_start(source, device)
        R, t, b = S.profile_start(rest, R0, t0, b0, profile, length_m=L, load_arc_m=sl)
        heel = torch.tensor([L], dtype=torch.float64, device=device)
        turn0 = M.curvature_integral(heel, b0[6:], b0[:6].reshape(2, 3), 0.6)[:, 0]
        turn = M.curvature_integral(heel, b[6:], b[:6].reshape(2, 3), 0.6)[:, 0]
        assert torch.allclose(turn, turn0, atol=1e-9) and torch.equal(b[6:], b0[6:])
        assert float(_kappa_at(b.cpu(), sl).abs().max()) < 1e-9
        if profile == "cantilever":
            assert float(b[[2, 5]].abs().max()) == 0.0
        elif profile == "three_point":
            assert float(_kappa_at(b.cpu(), float(b[6]) + 1e-9).abs().max()) < 1e-6
        # posed over the start (Kabsch): the same centroid
        v0 = S.deform_template(rest, b0, length_m=L)[0] @ R0.T + t0
        v = S.deform_template(rest, b, length_m=L)[0] @ R.T + t
        assert float((v.mean(0) - v0.mean(0)).norm()) < 1e-9
        got = _angles(R, t, b, g.markers, L, m.pairs)
        err = max(abs(got[k] - st.angles_deg[k]) for k in st.angles_deg)
        if source == profile:
            assert err < 0.3, (source, profile, got, st.angles_deg)
        elif profile != "between":  # the same turn to the heel, another distribution: degrees off
            assert err > 1.0, (source, profile, got, st.angles_deg)


@pytest.mark.parametrize("profile", ["cantilever", "three_point", "between"])
def test_profile_start_keeps_the_turn_from_turn_from_m(profile, device):
    """``turn_from_m``: the start's turn from that arc length to the heel kept per component (the
    top knot's turn where it lies below the top knot: the default's start); the generator's own
    loading still comes back as it is, with another distribution above ``turn_from_m`` than the
    default's where the start's is not the profile's."""
    for source in ("cantilever", "three_point"):
        m, st, g, L, sl, rest, R0, t0, b0 = _loaded_start(source, device)
        arcs = torch.tensor([0.3, L], dtype=torch.float64, device=device)
        w0 = M.curvature_integral(arcs, b0[6:], b0[:6].reshape(2, 3), 0.6)
        R, t, b = S.profile_start(rest, R0, t0, b0, profile, length_m=L, load_arc_m=sl, turn_from_m=0.3)
        w = M.curvature_integral(arcs, b[6:], b[:6].reshape(2, 3), 0.6)
        assert torch.allclose(w[:, 1] - w[:, 0], w0[:, 1] - w0[:, 0], atol=1e-9) and torch.equal(b[6:], b0[6:])
        assert float(_kappa_at(b.cpu(), sl).abs().max()) < 1e-9
        # below the top knot: the default's start
        low = S.profile_start(rest, R0, t0, b0, profile, length_m=L, load_arc_m=sl, turn_from_m=0.0)
        default = S.profile_start(rest, R0, t0, b0, profile, length_m=L, load_arc_m=sl)
        for x, y in zip(low, default):
            assert torch.allclose(x, y, atol=1e-12)
        if source == profile:
            got = _angles(R, t, b, g.markers, L, m.pairs)
            assert max(abs(got[k] - st.angles_deg[k]) for k in st.angles_deg) < 0.3


def test_load_prior_holds_the_curvature_at_the_load_point(device):
    """``load_arc_m``: a tight prior puts both curvature components to zero at the load point; at the
    true load point (where the generator's curvature is zero) it costs the fit no accuracy."""
    rng = np.random.default_rng(5)
    c = _one_sided(device, rng, arc=False, sample=400, sigma_m=0.003)
    sl = c.m.s_load_m
    R1, t1 = _offset_pose(c.R0, c.t0)
    b0 = c.b_true.clone()
    b0[:6] *= 0.9
    eye = torch.as_tensor(c.eye, device=device)
    kw = dict(length_m=c.L, exclude_below_m=None)
    free = S.fit_surface_bend(torch.as_tensor(c.points, device=device), c.rest, c.normals, R1, t1, b0, eye, **kw)
    held = S.fit_surface_bend(torch.as_tensor(c.points, device=device), c.rest, c.normals, R1, t1, b0, eye, **kw,
                              load_arc_m=sl, load_curvature_sd_per_m=1e-3)
    assert float(_kappa_at(held.bend.cpu(), sl).abs().max()) < 2e-3
    assert float(_kappa_at(free.bend.cpu(), sl).abs().max()) > 2.0 * float(_kappa_at(held.bend.cpu(), sl).abs().max())
    got = _angles(held.rotation, held.translation, held.bend, c.g.markers, c.L, c.m.pairs)
    for key, true in c.st.angles_deg.items():
        assert abs(got[key] - true) < 0.4, (key, got[key], true)


def test_a_start_that_no_ray_meets_returns_the_start(device):
    """Every cloud point 1 m off the start (no crop): no camera ray meets the surface within the
    cut-off, nothing pulls, and the fit returns its start instead of failing."""
    rng = np.random.default_rng(2)
    c = _one_sided(device, rng, arc=False, sample=200, sigma_m=0.002)
    far = torch.as_tensor(c.points + np.array([1.0, 0.0, 0.0]), device=device)
    fit = S.fit_surface_bend(far, c.rest, c.normals, c.R0, c.t0, c.b_true, torch.as_tensor(c.eye, device=device),
                             length_m=c.L, crop_m=None, association="raycast", faces=c.faces, exclude_below_m=None)
    assert torch.allclose(fit.bend, c.b_true) and torch.allclose(fit.rotation, c.R0)
    assert float(fit.cost) == far.shape[0]  # every point off the surface costs 1


def test_deform_kernels_match_the_torch_ops(device):
    """The Warp path of ``deform_template`` (float64, no gradient) and of the Jacobian's posed batch
    against the torch ops they replace, batched bends and the generator's arc lengths included."""
    g = torch.Generator().manual_seed(4)
    rest = (torch.rand(700, 3, generator=g, dtype=torch.float64) * torch.tensor([0.03, 0.02, 1.6], dtype=torch.float64)
            - torch.tensor([0.015, 0.01, 0.05], dtype=torch.float64)).to(device)
    bend = torch.tensor([0.2, -0.1, 0.3, 0.01, 0.02, -0.01, 0.3, 0.6], dtype=torch.float64, device=device)
    bends = bend + 0.05 * torch.randn(3, 5, 8, generator=g, dtype=torch.float64).to(device)
    arc = rest[:, 2].clamp(0.0, 1.40)
    for b, a in ((bend, None), (bends, None), (bend, arc)):
        v, Q = S.deform_template(rest, b, length_m=1.45, arc_m=a)
        v_ref, Q_ref = S.deform_template_torch(rest, b, length_m=1.45, arc_m=a)
        assert v.shape == v_ref.shape and Q.shape == Q_ref.shape
        assert float((v - v_ref).abs().max()) < 1e-13 and float((Q - Q_ref).abs().max()) < 1e-13
    R = M.rotation_vector_matrix(torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64, device=device))
    t = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64, device=device)
    c = torch.tensor([0.0, 0.1, 0.5], dtype=torch.float64, device=device)
    d = 1e-3 * torch.randn(15, 14, generator=g, dtype=torch.float64).to(device)
    x = S._posed_batch(rest, R, t, c, bend, d, 1.45, 0.6, 129)
    v_ref, _ = S.deform_template_torch(rest, bend + d[:, 6:], length_m=1.45)
    x_ref = (v_ref @ R.T + t - c) @ M.rotation_vector_matrix(d[:, :3]).transpose(-1, -2) + c + d[:, None, 3:6]
    assert float((x - x_ref).abs().max()) < 1e-13
    # a gradient asked for: the torch ops, recorded by autograd
    b = bend.clone().requires_grad_(True)
    S.deform_template(rest, b, length_m=1.45)[0].sum().backward()
    assert b.grad is not None and bool(torch.isfinite(b.grad).all())



def test_deform_plans_are_reused_and_their_outputs_are_copies(device):
    """``deform_template`` replays one cached plan per shape of call: its results are the torch ops'
    whatever came before on the plan (another template of the same shape, a template written in
    place, another bend), an earlier call's result is not overwritten by a later call, and
    ``sections=False`` gives the same vertices without the sections."""
    g = torch.Generator().manual_seed(5)

    def rest_like() -> torch.Tensor:
        x = torch.rand(300, 3, generator=g, dtype=torch.float64) * torch.tensor([0.03, 0.02, 1.6], dtype=torch.float64)
        return x.to(device)

    S._DEFORM_PLANS.clear()
    rest_a, rest_b = rest_like(), rest_like()
    bends = [torch.tensor([0.2, -0.1, 0.3, 0.01, 0.02, -0.01, 0.3, 0.6], dtype=torch.float64, device=device)
             + 0.05 * torch.randn(8, generator=g, dtype=torch.float64).to(device) for _ in range(3)]
    first, _ = S.deform_template(rest_a, bends[0], length_m=1.45, sections=False)
    kept = first.clone()
    cases = [(rest_a, bends[1]), (rest_b, bends[1]), (rest_a, bends[2])]
    for rest, b in cases:
        v, Q = S.deform_template(rest, b, length_m=1.45, sections=False)
        v_ref, _ = S.deform_template_torch(rest, b, length_m=1.45)
        assert Q is None and float((v - v_ref).abs().max()) < 1e-13
    rest_a[:, 2] += 0.01  # written in place: the plan copies it again
    v, _ = S.deform_template(rest_a, bends[0], length_m=1.45, sections=False)
    assert float((v - S.deform_template_torch(rest_a, bends[0], length_m=1.45)[0]).abs().max()) < 1e-13
    assert torch.equal(first, kept)  # the first call's result, untouched by the four after it
    assert len([k for k in S._DEFORM_PLANS if k[1] == 300]) == 1  # one plan for all five (no sections)
    v_s, Q_s = S.deform_template(rest_b, bends[1], length_m=1.45)
    assert Q_s is not None and torch.equal(v_s, S.deform_template(rest_b, bends[1], length_m=1.45, sections=False)[0])

def check_normal_equations_blocks(device: str, lanes: int, blocks: int) -> None:
    """``surface_normal_equations_kernel``'s partial sums (a block of ``lanes`` per entry and part of
    the pairs) added in order by ``surface_normal_equations_sum_kernel``: ``A = J^T W J``,
    ``g = J^T W r``, ``sum w``, the pairs with ``w > 0`` and ``sum w r^2`` against float64 numpy,
    zero weights and a negative one (counted in ``sum w``, not as a pair) among them; and the same
    figures every run. (Also run by test_cpu_blocks.py with 32 lanes on CPU blocks.)"""
    import warp as wp

    from stickwarp.kernels import surface as KS

    g = np.random.default_rng(3)
    M_pairs = 1000
    r_jac = g.normal(size=(15, M_pairs))
    w = g.uniform(0.0, 1.0, M_pairs)
    w[::5] = 0.0
    w[7] = -0.25
    h = g.uniform(1e-4, 1e-3, 14)
    J = (r_jac[1:] - r_jac[0]) / h[:, None]
    A_ref, g_ref = (J * w) @ J.T, (J * w) @ r_jac[0]
    dev = torch.device(device)
    T = lambda x: torch.as_tensor(x, dtype=torch.float64, device=dev).contiguous()  # noqa: E731
    f = lambda x: wp.from_torch(x, dtype=wp.float64)  # noqa: E731
    r_t, w_t, h_t = T(r_jac), T(w), T(h)
    partial = torch.empty((blocks, 122), dtype=torch.float64, device=dev)
    A, gv, ws, stats = (torch.empty(s, dtype=torch.float64, device=dev) for s in ((14, 14), 14, 1, 2))
    runs = []
    for _ in range(2):
        wp.launch(KS.surface_normal_equations_kernel, dim=blocks * 122 * lanes, block_dim=lanes if lanes > 1 else None,
                  device=str(dev), inputs=[f(r_t), f(r_t[0]), f(w_t), f(h_t), lanes], outputs=[f(partial)])
        wp.launch(KS.surface_normal_equations_sum_kernel, dim=122, device=str(dev), inputs=[f(partial)],
                  outputs=[f(A), f(gv), f(ws), f(stats)])
        wp.synchronize_device(str(dev))
        runs.append(torch.cat([A.reshape(-1), gv, ws, stats]).cpu().numpy())
    assert np.array_equal(runs[0], runs[1])
    scale = np.abs(A_ref).max()
    assert np.abs(A.cpu().numpy() - A_ref).max() < 1e-12 * scale
    assert np.abs(gv.cpu().numpy() - g_ref).max() < 1e-12 * np.abs(g_ref).max()
    assert float(ws[0]) == pytest.approx(w.sum(), rel=1e-13)
    assert float(stats[0]) == (w > 0).sum()
    assert float(stats[1]) == pytest.approx((w * r_jac[0] ** 2).sum(), rel=1e-13)


@pytest.mark.parametrize("blocks", [1, 7])
def test_normal_equations_kernel_blocks_sum_to_the_reference(blocks, device):
    """The surface fit's normal equations by blocks (CPU: blocks of one lane; CUDA: of 32) against
    numpy (:func:`check_normal_equations_blocks`)."""
    check_normal_equations_blocks(device, 32 if device.startswith("cuda") else 1, blocks)


@pytest.mark.parametrize("association, misses", [("nearest", False), ("raycast", False), ("raycast", True),
                                                  (("nearest", "nearest", "raycast", "raycast"), False),
                                                  (("nearest", "nearest", "raycast", "raycast"), True)])
@pytest.mark.parametrize("cuda_kernels", [False, True])
def test_kernel_iterations_match_the_torch_reference(association, misses, cuda_kernels, device, monkeypatch):
    """``fit_surface_bend``'s Gauss-Newton iterations as Warp kernels (pairing, Jacobian residuals,
    the damped step with every prior) against the all-torch reference, on a cloud with a glove slab
    and clutter: the same pose, bend, inliers, RMS and robust cost to float rounding; with the CUDA
    defaults' kernels or without (the ``nearest`` passes' fixed-shape pairing, the normal equations
    and the fit's figures)."""
    monkeypatch.setattr(S, "_NEAREST_PAIRS_KERNEL", cuda_kernels)
    monkeypatch.setattr(S, "_NORMAL_EQUATIONS_KERNEL", cuda_kernels)
    c, cloud, b0, R1, t1, view, kw = _plan_case(device)
    kw.update(association=association, crop_m=0.05, miss_from_m=c.L - 0.05 if misses else None)
    if misses:  # slid along the shaft: points past the blade's outline
        t1 = t1 - 0.03 * c.R0[:, 2]
    fused = S.fit_surface_bend(cloud, c.rest, c.normals, R1, t1, b0, view, **kw)
    ref = S.fit_surface_bend(cloud, c.rest, c.normals, R1, t1, b0, view, use_kernels=False, **kw)
    assert float((fused.bend - ref.bend).abs().max()) < 1e-7, (fused.bend, ref.bend)
    assert float((fused.rotation - ref.rotation).abs().max()) < 1e-8
    # (the normal equations summed in another order than torch's matmul: 1.1e-9 m seen)
    assert float((fused.translation - ref.translation).abs().max()) < 5e-9
    assert float(fused.inliers) == float(ref.inliers)
    assert abs(float(fused.residual_rms_m) - float(ref.residual_rms_m)) < 1e-9
    if association != "nearest":  # (with the CUDA defaults' kernels: the cost and surface from one more ray pass)
        assert abs(float(fused.cost) - float(ref.cost)) < 1e-3, (float(fused.cost), float(ref.cost))
    assert float((fused.vertices - ref.vertices).abs().max()) < 1e-7
    # and it moved: the start is 20 % short of the bend
    assert float((fused.bend - b0).abs().max()) > 1e-3
    if misses:  # points past the outline were paired: more inliers than without
        kw["miss_from_m"] = None
        assert float(fused.inliers) > float(S.fit_surface_bend(cloud, c.rest, c.normals, R1, t1, b0, view, **kw).inliers)


def test_points_past_the_blade_outline_hold_the_slide_along_the_shaft(device):
    """A start slid 3 cm along the shaft, raycast passes only: the rays' hits (point-to-plane on a
    cylinder and a plate that contains the shaft's direction) leave most of the slide; the points
    past the blade's outline paired with its closest surface point (``miss_from_m``) take it back."""
    rng = np.random.default_rng(7)
    c = _one_sided(device, rng, arc=True, sample=400, sigma_m=0.003)
    axis = c.R0[:, 2]  # the rest frame's z: along the shaft
    t1 = c.t0 - 0.03 * axis
    view = torch.as_tensor(c.eye, device=device)
    truth = torch.as_tensor(c.verts, device=device)
    kw = dict(length_m=c.L, exclude_below_m=0.2, arc_m=c.arc, association="raycast", faces=c.faces)
    slide = {}
    for miss in (None, c.L):
        fit = S.fit_surface_bend(torch.as_tensor(c.points, device=device), c.rest, c.normals, c.R0, t1, c.b_true,
                                 view, miss_from_m=miss, **kw)
        slide[miss] = float(((fit.vertices - truth) @ axis).mean())
    assert slide[None] < -0.02, slide
    assert abs(slide[c.L]) < 0.003, slide
    # the same vertices as a mask: the same fit
    mask = c.rest[:, 2] >= c.L
    by_mask = S.fit_surface_bend(torch.as_tensor(c.points, device=device), c.rest, c.normals, c.R0, t1, c.b_true,
                                 view, miss_vertices=mask, **kw)
    assert float(((by_mask.vertices - truth) @ axis).mean()) == slide[c.L]
    with pytest.raises(ValueError, match="miss_vertices"):
        S.fit_surface_bend(torch.as_tensor(c.points, device=device), c.rest, c.normals, c.R0, t1, c.b_true,
                           view, miss_vertices=mask[:-1], **kw)


def test_slide_search_takes_a_fit_slid_along_the_shaft_back(device):
    """A start slid 4 cm along the shaft, raycast passes only (the pipeline's last passes): the fit
    keeps most of the slide (the blade's points lie past its cut-offs); :func:`slide_search` probes
    slides along the butt's axis and its refit from the best probe, at a lower cost, lands within
    5 mm of the true surface. A fit at the truth stays there (a refit kept only at a lower cost)."""
    rng = np.random.default_rng(7)
    c = _one_sided(device, rng, arc=True, sample=400, sigma_m=0.003)
    axis = c.R0[:, 2]
    view = torch.as_tensor(c.eye, device=device)
    truth = torch.as_tensor(c.verts, device=device)
    pts = torch.as_tensor(c.points, device=device)
    kw = dict(length_m=c.L, exclude_below_m=0.2, arc_m=c.arc, association="raycast", faces=c.faces,
              radii_m=(0.02, 0.015, 0.012, 0.01))
    rms = lambda f: float(((f.vertices - truth) ** 2).sum(1).mean().sqrt())  # noqa: E731
    stuck = S.fit_surface_bend(pts, c.rest, c.normals, c.R0, c.t0 - 0.04 * axis, c.b_true, view, **kw)
    assert rms(stuck) > 0.02, rms(stuck)
    found, slide = S.slide_search(pts, c.rest, c.normals, stuck, view, **kw)
    assert slide > 0.0 and float(found.cost) < float(stuck.cost) and rms(found) < 0.005, (slide, rms(found))
    at_truth = S.fit_surface_bend(pts, c.rest, c.normals, c.R0, c.t0, c.b_true, view, **kw)
    kept, slide = S.slide_search(pts, c.rest, c.normals, at_truth, view, **kw)
    assert float(kept.cost) <= float(at_truth.cost) and rms(kept) < 0.002, (slide, rms(kept))
    assert (kept is at_truth) == (slide == 0.0)
    assert S.slide_search(pts, c.rest, c.normals, stuck, view, slides_m=(), **kw) == (stuck, 0.0)


def _vertex_fit_case(device):
    """The generator's three-point bend at its peak for ``fit_to_vertices``: ``(stick geometry, rest
    (V, 3), its bent vertices (V, 3), arc lengths (V,), the true pose (4, 4), a start pose 1 deg /
    5 mm off)``."""
    m, st = _state("three_point")
    g = m.stick
    rest = torch.as_tensor(g.vertices, dtype=torch.float64, device=device)
    target = torch.as_tensor(st.stick_vertices, dtype=torch.float64, device=device)
    arc = torch.as_tensor(g.arc_s, dtype=torch.float64, device=device)
    pose = torch.as_tensor(st.pose, dtype=torch.float64, device=device)
    R1, t1 = _offset_pose(pose[:3, :3], pose[:3, 3])
    return g, rest, target, arc, pose, R1, t1


@pytest.mark.parametrize("candidates", [True, False])
@pytest.mark.parametrize("cuda_kernels", [False, True, "fused"])
def test_vertex_fit_kernels_match_the_torch_reference(candidates, cuda_kernels, device, monkeypatch):
    """``fit_to_vertices``' iterations as Warp kernels (posed Jacobian, the damped step; the normal
    equations' kernel of the CUDA default or torch's matmul; ``fused``: every step a launch, the
    CUDA default, graphs on CUDA) against the all-torch reference: the generator's bent stick from a
    start 1 deg / 5 mm off, with and without the bottom-knot candidates."""
    monkeypatch.setattr(S, "_NORMAL_EQUATIONS_KERNEL", bool(cuda_kernels))
    monkeypatch.setattr(S, "_VERTEX_FIT_FUSED", cuda_kernels == "fused" or (False if cuda_kernels is False else None))
    g, rest, target, arc, pose, R1, t1 = _vertex_fit_case(device)
    kw = dict(length_m=g.heel_s_m, arc_m=arc, iterations=6)
    if not candidates:
        kw["bend"] = torch.tensor([0.0] * 6 + [0.05, 0.55], dtype=torch.float64, device=device)
    fused = S.fit_to_vertices(rest, target, R1, t1, **kw)
    ref = S.fit_to_vertices(rest, target, R1, t1, use_kernels=False, **kw)
    for a, b in zip(fused, ref):  # forward differences carry rounding at 1e-9 relative into each step
        assert float((a - b).abs().max()) < 1e-7 * max(1.0, float(b.abs().max())), (a, b)
    v, _ = S.deform_template(rest, fused[2], length_m=g.heel_s_m, arc_m=arc)
    assert float((v @ fused[0].T + fused[1] - target).norm(dim=-1).max()) < 0.01  # and it fits


def test_vertex_fit_candidates_in_one_replay_are_the_calls_they_replace(device, monkeypatch):
    """The fused plan's bottom-knot candidates and the best one's fit as one replay
    (``run_candidates``: the candidates chosen on the device) give the bits of a plan call per
    candidate and one from the best (the host's choice), twice in a row (CUDA: the second a graph),
    from another pose, and with weights."""
    monkeypatch.setattr(S, "_NORMAL_EQUATIONS_KERNEL", True)
    monkeypatch.setattr(S, "_VERTEX_FIT_FUSED", True)
    g, rest, target, arc, pose, R1, t1 = _vertex_fit_case(device)
    weights = torch.linspace(0.5, 1.5, rest.shape[0], dtype=torch.float64, device=device)
    S._VERTEX_FIT_PLANS.clear()
    cases = [(R1, t1, None), (R1, t1, None), (pose[:3, :3], pose[:3, 3], None), (R1, t1, weights)]
    for R, t, w in cases:
        kw = dict(length_m=g.heel_s_m, arc_m=arc, iterations=6, weights=w)
        monkeypatch.setattr(S, "_VERTEX_FIT_ONE_REPLAY", True)
        one = S.fit_to_vertices(rest, target, R, t, **kw)
        monkeypatch.setattr(S, "_VERTEX_FIT_ONE_REPLAY", False)
        calls = S.fit_to_vertices(rest, target, R, t, **kw)
        for a, b in zip(one, calls):
            assert torch.equal(a, b), (a, b)
    (plan,) = S._VERTEX_FIT_PLANS.values()
    assert len(plan._candidate_launches) == 1
    S._VERTEX_FIT_PLANS.clear()


@pytest.mark.parametrize("fused", [None, True])
def test_vertex_fit_plan_is_reused_and_its_results_are_copies(fused, device, monkeypatch):
    """``fit_to_vertices`` keeps one kernel plan per template across calls: a second call with
    another start reuses it, gives what a fresh plan gives, and leaves the first call's results
    as they were (``fused``: every step a launch; on CUDA the repeated calls are graph replays)."""
    if fused:
        monkeypatch.setattr(S, "_NORMAL_EQUATIONS_KERNEL", True)
        monkeypatch.setattr(S, "_VERTEX_FIT_FUSED", True)
    g, rest, target, arc, pose, R1, t1 = _vertex_fit_case(device)
    kw = dict(length_m=g.heel_s_m, arc_m=arc, iterations=4)
    b1 = torch.tensor([0.0] * 6 + [0.05, 0.55], dtype=torch.float64, device=device)
    b2 = torch.tensor([0.0] * 6 + [0.05, 0.70], dtype=torch.float64, device=device)
    S._VERTEX_FIT_PLANS.clear()
    first = S.fit_to_vertices(rest, target, R1, t1, b1, **kw)
    kept = [x.clone() for x in first]
    second = S.fit_to_vertices(rest, target, pose[:3, :3], pose[:3, 3], b2, **kw)
    assert len(S._VERTEX_FIT_PLANS) == 1
    for a, b in zip(first, kept):
        assert torch.equal(a, b)
    S._VERTEX_FIT_PLANS.clear()
    fresh = S.fit_to_vertices(rest, target, pose[:3, :3], pose[:3, 3], b2, **kw)
    for a, b in zip(second, fresh):
        assert torch.equal(a, b)
    # the plan copies an input again when it was written in place since the last call (the same tensor)
    (plan,) = S._VERTEX_FIT_PLANS.values()
    mean, inv_var = S._bend_prior(b2, knot_sd_m=0.3, curvature_sd_per_m=10.0, slope_sd_per_m2=50.0)
    w = torch.ones(rest.shape[0], dtype=torch.float64, device=device)
    moved = target.clone()
    _, ta, _ = plan.run(moved, pose[:3, :3], pose[:3, 3], b2, w, mean, inv_var, 4)
    moved.add_(torch.tensor([0.0, 0.0, 0.02], dtype=torch.float64, device=device))
    _, tb, _ = plan.run(moved, pose[:3, :3], pose[:3, 3], b2, w, mean, inv_var, 4)
    assert abs(float(tb[2] - ta[2]) - 0.02) < 1e-6
    if fused:  # the candidates' cost from the plan's last evaluation: the squared distances at the result
        (plan,) = S._VERTEX_FIT_PLANS.values()
        mean, inv_var = S._bend_prior(b1, knot_sd_m=0.3, curvature_sd_per_m=10.0, slope_sd_per_m2=50.0)
        w = torch.ones(rest.shape[0], dtype=torch.float64, device=device)
        R, t, b, cost = plan.run(target, R1, t1, b1, w, mean, inv_var, 3, with_cost=True)
        v, _ = S.deform_template(rest, b, length_m=g.heel_s_m, arc_m=arc)
        want = (v @ R.T + t - target).square().sum()
        assert float(abs(cost - want)) < 1e-9 * float(want), (float(cost), float(want))
    elif not S._VERTEX_FIT_PLANS[next(iter(S._VERTEX_FIT_PLANS))].fused:
        with pytest.raises(ValueError, match="with_cost"):
            next(iter(S._VERTEX_FIT_PLANS.values())).run(target, R1, t1, b1, torch.ones(rest.shape[0], dtype=torch.float64,
                                                                                        device=device),
                                                         b1, b1, 1, with_cost=True)


def _plan_case(device):
    """A one-sided cloud with a glove slab and clutter, a start 20 % short of the bend and turned
    1 deg off, and the fit's settings (every prior on, two ``nearest`` then two ``raycast`` passes)."""
    rng = np.random.default_rng(5)
    c = _one_sided(device, rng, arc=True, sample=400, sigma_m=0.003)
    g = c.g
    mid = c.seen[(np.asarray(g.arc_s)[c.seen] > 0.5) & (np.asarray(g.arc_s)[c.seen] < 0.7)]
    glove = c.eye + (c.dist[mid] - 0.03)[:, None] * c.ray[mid]
    clutter = c.verts.mean(0) + rng.uniform(-0.8, 0.8, (300, 3))
    cloud = torch.as_tensor(np.concatenate([c.points, glove, clutter]), device=device)
    b0 = c.b_true.clone()
    b0[:6] *= 0.8
    R1, t1 = _offset_pose(c.R0, c.t0)
    kw = dict(length_m=c.L, exclude_below_m=0.2, arc_m=c.arc, association=("nearest", "nearest", "raycast", "raycast"),
              faces=c.faces, load_arc_m=c.L + 0.14, pose_rotation_sd_rad=0.05, pose_translation_sd_m=0.02,
              second_component_scale=0.1, crop_m=None)
    return c, cloud, b0, R1, t1, torch.as_tensor(c.eye, device=device), kw


def _same_fit(a, b) -> None:
    for name in ("rotation", "translation", "bend", "vertices", "inliers", "residual_rms_m", "cost"):
        x, y = getattr(a, name), getattr(b, name)
        assert torch.equal(x, y), (name, x, y)


def test_surface_fit_plan_pads_its_points_and_replays_one_graph(device, monkeypatch):
    """The surface fit's plan with every step a kernel (the CUDA defaults, forced here): its points
    in padded buffers with a device-side count and a call's iterations replayed as graphs (Warp's
    CPU graphs on the CPU) give exactly what the plan without graphs gives, launched: for
    the same cloud again (the replay), a smaller one (the stale tail past the count must not pair:
    checked to fail when the kernels ignore the count), another start, and a cloud past the capacity
    (new buffers, captured again); and the results are copies."""
    monkeypatch.setattr(S, "_NEAREST_PAIRS_KERNEL", True)
    monkeypatch.setattr(S, "_NORMAL_EQUATIONS_KERNEL", True)
    monkeypatch.setattr(S, "_SURFACE_FIT_MIN_CAPACITY", 1024)
    c, cloud, b0, R1, t1, view, kw = _plan_case(device)
    assert 700 < cloud.shape[0] <= 1024
    S._SURFACE_FIT_PLANS.clear()

    def fit(points, R, t, graph: bool):
        monkeypatch.setattr(S, "_SURFACE_FIT_GRAPH", graph)
        return S.fit_surface_bend(points, c.rest, c.normals, R, t, b0, view, **kw)

    plan_of = lambda: next(p for k, p in S._SURFACE_FIT_PLANS.items() if k[-1] is True)  # noqa: E731
    first = fit(cloud, R1, t1, True)
    plan = plan_of()
    assert plan.graphed and plan.capacity == 1024 and plan._graph is None
    second = fit(cloud, R1, t1, True)
    # captured on the second call, then replayed: graph segments, a refit between each two
    refits = plan.iterations * plan.passes.count("raycast") + 1  # (and one for the result's cost)
    assert plan._graph is not None and plan._graph.count(None) == refits and len(plan._graph) == 2 * refits + 1
    third = fit(cloud, R1, t1, True)
    reference = fit(cloud, R1, t1, False)
    assert not next(p for k, p in S._SURFACE_FIT_PLANS.items() if k[-1] is False).graphed
    for got in (first, second, third):
        _same_fit(got, reference)
    assert not torch.equal(first.bend, b0)  # it moved
    # fewer points: the tail past the count holds the last call's
    small = cloud[:600]
    _same_fit(fit(small, R1, t1, True), fit(small, R1, t1, False))
    assert plan._graph is not None and plan.capacity == 1024
    # another start (and pose prior centre)
    R2, t2 = _offset_pose(R1, t1)
    _same_fit(fit(cloud, R2, t2, True), fit(cloud, R2, t2, False))
    # past the capacity: new buffers, launched, then captured again
    more = torch.cat([cloud, cloud[:400] + 0.001])
    got = fit(more, R1, t1, True)
    assert plan.capacity == 2048 and plan._graph is None
    _same_fit(got, fit(more, R1, t1, False))
    _same_fit(fit(more, R1, t1, True), got)
    assert plan._graph is not None
    # copies: a later call leaves an earlier result as it was
    kept = first.bend.clone()
    fit(cloud, R2, t2, True)
    assert torch.equal(first.bend, kept)
    # and the fit agrees with the all-torch reference (as test_kernel_iterations_match_the_torch_reference)
    monkeypatch.setattr(S, "_SURFACE_FIT_GRAPH", None)
    ref = S.fit_surface_bend(cloud, c.rest, c.normals, R1, t1, b0, view, use_kernels=False, **kw)
    assert float((first.bend - ref.bend).abs().max()) < 1e-7
    S._SURFACE_FIT_PLANS.clear()


def test_surface_fit_plan_runs_no_torch_op_inside_its_capture(device, monkeypatch):
    """Nothing but Warp launches inside the graphed surface plan's capture: a torch
    op there, on torch's stream, is captured with the launches, and every replay then writes into
    memory torch has freed and handed out since (on CUDA one result element came back zeroed).
    Torch's dispatcher sees every op, so this fails on the CPU too, where Warp's graphs leave
    torch's ops out."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Recorder(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.ops: list[str] = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if not func.is_view:  # (a view launches nothing)
                self.ops.append(str(func))
            return func(*args, **(kwargs or {}))

    monkeypatch.setattr(S, "_NEAREST_PAIRS_KERNEL", True)
    monkeypatch.setattr(S, "_NORMAL_EQUATIONS_KERNEL", True)
    monkeypatch.setattr(S, "_SURFACE_FIT_GRAPH", True)
    c, cloud, b0, R1, t1, view, kw = _plan_case(device)
    S._SURFACE_FIT_PLANS.clear()
    seen: list[list[str]] = []
    capture = S._SurfaceFitPlan._capture_segments

    def recorded(self, *a, **k):
        with Recorder() as rec:
            segments = capture(self, *a, **k)
        seen.append(rec.ops)
        return segments

    monkeypatch.setattr(S._SurfaceFitPlan, "_capture_segments", recorded)
    for _ in range(3):
        S.fit_surface_bend(cloud, c.rest, c.normals, R1, t1, b0, view, **kw)
    assert len(seen) == 1 and next(iter(S._SURFACE_FIT_PLANS.values()))._graph is not None
    assert seen[0] == [], f"torch ops inside the surface plan's capture: {sorted(set(seen[0]))}"
    S._SURFACE_FIT_PLANS.clear()


def test_surface_fit_plan_launches_directly_where_a_capture_fails(device, monkeypatch):
    """A graph capture that raises part-way (forced here: the second segment's, after a refit)
    makes the plan warn, close what it opened and launch its kernels directly from then on, with
    the same results."""
    monkeypatch.setattr(S, "_NEAREST_PAIRS_KERNEL", True)
    monkeypatch.setattr(S, "_NORMAL_EQUATIONS_KERNEL", True)
    monkeypatch.setattr(S, "_SURFACE_FIT_GRAPH", True)
    c, cloud, b0, R1, t1, view, kw = _plan_case(device)
    S._SURFACE_FIT_PLANS.clear()
    first = S.fit_surface_bend(cloud, c.rest, c.normals, R1, t1, b0, view, **kw)
    begin, calls = S.wp.capture_begin, []

    def refused_second(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("no capture here")
        return begin(*a, **k)

    monkeypatch.setattr(S.wp, "capture_begin", refused_second)
    with pytest.warns(RuntimeWarning, match="graph capture of its iterations failed"):
        second = S.fit_surface_bend(cloud, c.rest, c.normals, R1, t1, b0, view, **kw)
    plan = next(iter(S._SURFACE_FIT_PLANS.values()))
    assert len(calls) == 2 and not plan.use_graph and plan._graph is None
    _same_fit(first, second)
    _same_fit(first, S.fit_surface_bend(cloud, c.rest, c.normals, R1, t1, b0, view, **kw))
    S._SURFACE_FIT_PLANS.clear()


def _straight_fit(offset_m: tuple[float, float, float], device) -> S.SurfaceFit:
    """A straight shaft along world z from ``offset_m``, as a fit (glove_spread reads its centreline)."""
    dt = torch.float64
    b = torch.tensor([0.0] * 6 + [0.05, 0.55], dtype=dt, device=device)
    z = torch.zeros((), dtype=dt, device=device)
    return S.SurfaceFit(torch.eye(3, dtype=dt, device=device), torch.tensor(offset_m, dtype=dt, device=device), b,
                        torch.zeros((1, 3), dtype=dt, device=device), z, z)


def test_glove_spread_is_smallest_for_the_axis_through_the_glove(device):
    """A glove wrapping the butt (its camera side seen: a half cylinder of 5 cm radius about the true
    axis, 1.5 mm noise, from 5 cm beyond the butt to 15 cm along it): the fit along the true axis
    has the smallest spread, one 1 cm across the view less so, 2 cm further; points past the zone
    (the shaft's own, a glove at the bottom hand) are not counted; no points, no spread."""
    rng = np.random.default_rng(3)
    n = 400
    theta = rng.uniform(-0.5 * math.pi, 0.5 * math.pi, n)  # the camera at -y sees the side y < 0
    z = rng.uniform(-0.05, 0.15, n)
    r = 0.05 + rng.normal(0.0, 0.0015, n)
    glove = np.stack([r * np.sin(theta), -r * np.cos(theta), z], 1)
    shaft = np.stack([rng.uniform(-0.01, 0.01, 200), np.full(200, -0.012), rng.uniform(0.0, 1.4, 200)], 1)
    bottom = glove + [0.0, 0.0, 0.6]  # a glove at the bottom hand: out of the zone
    points = torch.as_tensor(np.concatenate([glove, shaft, bottom]), device=device)
    fits = [_straight_fit((0.0, 0.0, 0.0), device), _straight_fit((0.01, 0.0, 0.0), device),
            _straight_fit((0.02, 0.0, 0.0), device)]
    spread, count = S.glove_spread(points, fits, length_m=1.45)
    spread, count = spread.cpu().numpy(), count.cpu().numpy()
    assert spread[0] < 0.002 and spread[0] < spread[1] < spread[2], spread
    assert abs(int(count[0]) - n) <= 5  # the glove's points, not the shaft's or the bottom glove's
    for far in (points[:0], points[:50] + 5.0):  # no points; none near the butts
        empty, none = S.glove_spread(far, fits, length_m=1.45)
        assert torch.isnan(empty).all() and int(none.sum()) == 0
    with pytest.raises(ValueError, match="zone_m"):
        S.glove_spread(points, fits, length_m=1.45, zone_m=(0.2, 0.1))


def test_glove_spread_kernel_matches_the_torch_ops(device, monkeypatch):
    """The kernel path of ``glove_spread`` (CUDA's default: the fits' centrelines in one batch, every
    cloud point's distances in one launch) against the torch ops (the CPU's): bent fits at other
    poses, a cloud around their butts and beyond, zones with and without the stretch past the butt."""
    rng = np.random.default_rng(8)
    dt = torch.float64
    fits = []
    for k in range(3):
        b = torch.tensor([0.3 - 0.1 * k, -0.2, 0.1, 0.02, 0.01 * k, 0.0, 0.1, 0.6], dtype=dt, device=device)
        R = M.rotation_vector_matrix(torch.tensor([0.02 * k, 0.01, -0.03], dtype=dt, device=device))
        t = torch.tensor([0.004 * k, -0.003, 0.002], dtype=dt, device=device)
        fits.append(S.SurfaceFit(R, t, b, torch.zeros((1, 3), dtype=dt, device=device), t[0], t[0]))
    n = 3000
    points = np.stack([rng.normal(0.0, 0.05, n), rng.normal(0.0, 0.05, n), rng.uniform(-0.2, 1.0, n)], 1)
    points = torch.as_tensor(points, device=device)
    for zone in ((-0.10, 0.20), (0.02, 0.30)):
        out = {}
        for forced in (False, True):
            monkeypatch.setattr(S, "_GLOVE_KERNEL", forced)
            out[forced] = S.glove_spread(points, fits, length_m=1.45, zone_m=zone)
        (spread, count), (spread_k, count_k) = out[False], out[True]
        assert torch.equal(count, count_k) and int(count.min()) > 100, (count, count_k)
        assert float((spread - spread_k).abs().max()) < 1e-12, (spread, spread_k)
