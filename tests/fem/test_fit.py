"""Fit check: bending the template to the generator's true centrelines reproduces its truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stickwarp.fem import RECOMMENDED_STICK_RESOLUTION, FemConfig, locate_points
from stickwarp.fem.fit import TemplateBender, planar_bend_curve, resample_curve

template_mod = pytest.importorskip("stickwarp.template")
shot_mod = pytest.importorskip("stickwarp.synth.shot")
scene_mod = pytest.importorskip("stickwarp.synth.scene")
measure = pytest.importorskip("stickwarp.measure")


@pytest.fixture(scope="module")
def stick():
    # the coarsest resolution that passes with margin (~7.1k tets: 0.97 mm, 0.10 deg); the "coarse"
    # preset (40 mm shaft stations) is 9 mm off at the toe once the solves converge
    return template_mod.make_stick(resolution=template_mod.StickResolution(**RECOMMENDED_STICK_RESOLUTION))


def _angle_deg(mk, rest, p, q):
    f = measure.marker_frames
    return float(measure.pair_angle_deg(f(mk[p]), f(mk[q]), f(rest[p]), f(rest[q])))


def test_bend_to_generator_truth(stick, device):
    model = shot_mod.ShotModel("slap", seed=0, stick=scene_mod.stick_geometry(stick))
    bender = TemplateBender(stick, FemConfig(), device=device)
    markers = {k: locate_points(stick.tet_vertices, stick.tets, v) for k, v in stick.markers.items()}
    state = model.state(0)
    bender.reset(state.pose[:3, :3], state.pose[:3, 3])
    previous = state.pose
    worst_rms, worst_angle = 0.0, 0.0
    for frame in (0, 4, 6, 8, 9):  # rest, then up to the peak bend (~28 deg between A and C)
        state = model.state(frame)
        delta = state.pose @ np.linalg.inv(previous)  # what ICP gives the pipeline
        previous = state.pose
        bender.move_rigidly(delta[:3, :3], delta[:3, 3])
        surface = bender.bend(state.centreline).numpy()
        rms = float(np.sqrt(np.mean(np.sum((surface - state.stick_vertices) ** 2, axis=1))))
        x = bender.solver.x.numpy()
        mk = {k: np.einsum("pa,pai->pi", bary, x[stick.tets[tet]]) for k, (tet, bary) in markers.items()}
        for key, true_deg in state.angles_deg.items():
            worst_angle = max(worst_angle, abs(_angle_deg(mk, stick.markers, *key.split("_")) - true_deg))
        worst_rms = max(worst_rms, rms)
    assert max(state.angles_deg.values()) > 20.0  # the check covers a large bend
    assert max(bender.solver.last_cg_iterations()) < bender.config.cg_max_iterations  # converged
    assert worst_rms < 2e-3
    assert worst_angle < 0.3


def test_resample_curve_and_planar_bend():
    s = torch.linspace(0.0, 1.0, 11)
    line = torch.stack([torch.zeros(5), torch.zeros(5), torch.linspace(0.0, 2.0, 5)], dim=1)
    pts, valid = resample_curve(line, torch.tensor([0.0, 0.7, 2.0, 2.5]))
    np.testing.assert_allclose(pts[:, 2].numpy(), [0.0, 0.7, 2.0, 2.5], atol=1e-6)
    assert valid.tolist() == [True, True, True, False]
    # constant curvature a: a circle of radius 1/a through the origin, tangent +z
    a = 0.5
    c = planar_bend_curve(torch.tensor([a, 0.0], dtype=torch.float64), s.double())
    np.testing.assert_allclose(c[:, 1].numpy(), (1 - np.cos(a * s.numpy())) / a, atol=1e-5)
    np.testing.assert_allclose(c[:, 2].numpy(), np.sin(a * s.numpy()) / a, atol=1e-5)


def test_bend_constraints_match_resample_curve(stick, device):
    """The constraint kernel against ``resample_curve`` and the stiffness rules it replaced: curve
    points the curve does not reach and twist points past the last reached one are switched off."""
    bender = TemplateBender(stick, FemConfig(), device=device)
    cfg, n_c = bender.config, bender.num_curve_constraints
    arc = bender.arc_lengths.cpu()
    s_twist = torch.tensor(bender._twist_arc.numpy())
    for reach in (0.7, 1.3):  # a curve shorter than the shaft, and one longer
        s = torch.linspace(0.0, reach * float(arc.max()), 97, dtype=torch.float64)
        curve = planar_bend_curve(torch.tensor([0.4, -0.2], dtype=torch.float64), s).float()
        bender.bend(curve)
        ref, valid = resample_curve(curve, arc)
        got = bender.solver.targets.numpy()[:n_c]
        np.testing.assert_allclose(got, ref.numpy(), atol=2e-6)
        k = bender.solver.constraint_stiffness.numpy()
        end = float(torch.where(valid, arc, torch.zeros_like(arc)).max())
        np.testing.assert_array_equal(k[:n_c], valid.numpy() * cfg.constraint_stiffness_n_per_m)
        np.testing.assert_array_equal(k[n_c:], (s_twist <= end).numpy() * cfg.twist_constraint_stiffness_n_per_m)
        assert (0 < valid.sum() < n_c) == (reach < 1.0)


def test_bend_graph_matches_direct(stick, device):
    """CUDA: the steady-state bend replayed as one CUDA graph against the same frames launched
    directly (``_graph_ok`` off), over changing curves and rigid motions."""
    if not str(device).startswith("cuda"):
        pytest.skip("the bend's graph is CUDA only")
    model = shot_mod.ShotModel("slap", seed=0, stick=scene_mod.stick_geometry(stick))
    graph, direct = (TemplateBender(stick, FemConfig(), device=device) for _ in range(2))
    direct.solver._graph_ok = False
    state = model.state(3)
    for b in (graph, direct):
        b.reset(state.pose[:3, :3], state.pose[:3, 3])
    previous = state.pose
    for frame in (3, 4, 5, 6, 7, 6, 5):
        state = model.state(frame)
        delta = state.pose @ np.linalg.inv(previous)
        previous = state.pose
        out = []
        for b in (graph, direct):
            b.move_rigidly(delta[:3, :3], delta[:3, 3])
            out.append(b.bend(torch.tensor(state.centreline, dtype=torch.float32, device=device)).numpy())
        # float atomics sum in another order on every run: sub-micrometre differences, not more
        np.testing.assert_allclose(out[0], out[1], atol=2e-6)
        assert abs(sum(graph.solver.last_cg_iterations()) - sum(direct.solver.last_cg_iterations())) <= 2
    assert graph._graph is not None and direct._graph is None
