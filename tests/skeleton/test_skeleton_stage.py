"""The skeleton and curve stages on a generated slap shot (the issue's acceptance figures)."""

from __future__ import annotations

import types

import numpy as np
import pytest
import torch

from stickwarp.curve import CURVE_QUALITY_KEYS, CurveStage
from stickwarp.skeleton import QUALITY_KEYS, SkeletonConfig, SkeletonStage

from skeleton_synth_eval import evaluate_shot, left_camera_centre  # tests/skeleton/ (rootdir-relative import)


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    from stickwarp.synth.shot import generate_shot

    out = tmp_path_factory.mktemp("skeleton") / "slap"
    generate_shot(out, shot="slap", seed=0, frames=10, device="cpu")
    return out


@pytest.fixture(scope="module")
def stages(shot):
    from stickwarp.template import make_stick

    sk = SkeletonStage(make_stick(), SkeletonConfig(), "cpu", capacity=110_000, view_origin=left_camera_centre(shot))
    return sk, CurveStage(sk.config.polyline.n_bins, device="cpu")


@pytest.mark.slow
def test_accuracy_on_generated_shot(shot, stages):
    sk, cs = stages
    clean = evaluate_shot(shot, skeleton_stage=sk, curve_stage=cs, frames=range(1, 10))
    gloves = evaluate_shot(shot, skeleton_stage=sk, curve_stage=cs, frames=range(1, 10), keep_gloves=True)
    print("clean", clean["skeleton_rms_m"], clean["curve_rms_m"], "gloves", gloves["skeleton_rms_m"], gloves["curve_rms_m"])
    assert all(r["curve_ok"] == 1.0 for r in clean["frames"] + gloves["frames"])
    assert clean["skeleton_rms_m"] < 3.0e-3  # the 3 mm
    # the issue asks 2 mm: this is the thesis-mode quadratic, whose own error on the *true*, noise-free
    # centreline (sampled where the polyline is) is 2.0-2.9 mm in this shot's peak frames (7-9) and
    # 1.7 mm RMS over frames 1-9 (tests/curve: test_quadratic_cannot_follow_a_peak_shot_bend): the
    # stage's 2.3 mm is that plus the polyline's noise; robust-weight settings move it < 0.1 mm.
    # This guards what the quadratic achieves; the 2 mm is met by the default curve stage (below).
    assert clean["curve_rms_m"] < 3.0e-3
    assert gloves["curve_rms_m"] < 2.0 * clean["curve_rms_m"]


@pytest.mark.slow
def test_default_curve_stage_meets_the_curve_figure(shot, stages):
    """Issue 5's curve figure with the pipeline's default curve stage (the physical bend fit of
    issue 8 on the same skeleton bins): within 2 mm RMS of the true centreline over the visible
    shaft (arc lengths matched, as above), and with the gloves' points left in within 2x of that
    (measured on slap seeds 0-2: 1.49-1.73 mm clean, 1.38-1.45 mm with the gloves; the quadratic
    2.04-2.29 / 1.89-2.34 mm)."""
    from stickwarp.bendfit import BendFitStage
    from stickwarp.template import make_stick

    sk, _ = stages
    bend = BendFitStage(sk.config.polyline.n_bins, device="cpu", template=make_stick())
    clean = evaluate_shot(shot, skeleton_stage=sk, curve_stage=bend, frames=range(1, 10))
    gloves = evaluate_shot(shot, skeleton_stage=sk, curve_stage=bend, frames=range(1, 10), keep_gloves=True)
    print("physical: clean", clean["curve_rms_m"], "gloves", gloves["curve_rms_m"])
    assert all(r["curve_ok"] == 1.0 for r in clean["frames"] + gloves["frames"])
    assert clean["curve_rms_m"] < 2.0e-3
    assert gloves["curve_rms_m"] < 2.0 * clean["curve_rms_m"]


def test_stage_fills_the_frame(shot, stages):
    from stickwarp.io.ply import read_ply

    sk, cs = stages
    truth = shot.with_name(shot.name + "_truth")
    pts, _ = read_ply(shot / "clouds" / "000004.ply")
    verts = np.load(truth / "vertices.npy")[4]
    frame = types.SimpleNamespace(cloud=torch.as_tensor(pts), aligned_vertices=torch.as_tensor(verts, dtype=torch.float32), status=None)
    sk(frame)
    cs(frame)
    assert frame.pruned.keep.shape == (len(pts),) and frame.pruned.keep.dtype == torch.bool
    assert set(QUALITY_KEYS) | set(CURVE_QUALITY_KEYS) <= set(frame.quality)
    assert int(frame.quality["points_kept"]) == int(frame.pruned.keep.sum())
    assert bool(frame.curve.ok)
    s0, s1 = frame.curve.s_range.tolist()
    assert 0.0 <= s0 < 0.4 and 1.2 < s1 < 1.45
    p = frame.curve.points(torch.tensor([s0, s1]))
    assert p.shape == (2, 3)
    valid = frame.polyline_valid.bool()
    z = (frame.polyline[valid] - frame.curve.points(torch.zeros(1))) @ (frame.skeleton.heel - frame.skeleton.butt)
    assert torch.all(z[1:] >= z[:-1])  # ordered from the butt
    # a failed earlier stage: passed through untouched
    failed = types.SimpleNamespace(cloud=frame.cloud, aligned_vertices=frame.aligned_vertices, status="failed: align")
    sk(failed)
    cs(failed)
    assert not hasattr(failed, "curve")


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """src rigidly moved onto dst (least squares, known correspondences): what an ideal ICP gives."""
    cs, cd = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return (src - cs) @ r.T + cd


def test_adaptive_template_keeps_the_bend(shot, stages):
    """Thesis Figure 4.15: pruning against the unbent template loses the bend's points; against the
    previous frame's bent template (rigidly aligned to this frame, as ICP would) it keeps them."""
    from stickwarp.io.ply import read_ply
    from stickwarp.synth import labels as L
    from stickwarp.template import make_stick

    sk, _ = stages
    truth = shot.with_name(shot.name + "_truth")
    V = np.load(truth / "vertices.npy")
    rest = np.asarray(make_stick().surface_vertices, np.float64)
    kept = {"adaptive": [], "unbent": []}
    for t in range(6, 10):  # around the peak bend of this shot
        pts, _ = read_ply(shot / "clouds" / f"{t:06d}.ply")
        lab = np.load(truth / "frames" / f"{t:06d}.npz")["labels"]
        stick = (lab == L.SHAFT) | (lab == L.BLADE)
        templates = {"adaptive": _kabsch(V[t - 1], V[t]), "unbent": _kabsch(rest, V[t])}
        for name, verts in templates.items():
            sk.run(torch.as_tensor(pts), torch.as_tensor(verts, dtype=torch.float32))
            keep = sk.pruned.keep[: len(pts)].numpy().astype(bool)
            kept[name].append(keep[stick].mean())
    assert min(kept["adaptive"]) > 0.995  # every stick point, blade included
    assert min(kept["unbent"]) < 0.97  # the blade end of the bent stick is lost


def test_graph_replay_matches_direct_launches_frame_after_frame(shot, device):
    """The stage captured in a CUDA graph (replayed with new clouds and templates every frame) gives
    what direct launches give. On CPU both paths launch directly (no CUDA graph there), so this
    bites on ``--device cuda``; the pipeline's frames after the first are all graph replays."""
    from stickwarp.io.ply import read_ply
    from stickwarp.template import make_stick

    truth = shot.with_name(shot.name + "_truth")
    V = np.load(truth / "vertices.npy")
    origin = left_camera_centre(shot)
    graphed = SkeletonStage(make_stick(), SkeletonConfig(), device, capacity=110_000, view_origin=origin, use_graph=True)
    direct = SkeletonStage(make_stick(), SkeletonConfig(), device, capacity=110_000, view_origin=origin, use_graph=False)
    for t in range(2, 10):  # the first call captures, the others replay
        pts, _ = read_ply(shot / "clouds" / f"{t:06d}.ply")
        cloud = torch.as_tensor(pts, device=device)
        verts = torch.as_tensor(V[t], dtype=torch.float32, device=device)
        a, b = graphed.run(cloud, verts), direct.run(cloud, verts)
        qa = {k: float(v) for k, v in graphed.quality().items()}
        qb = {k: float(v) for k, v in direct.quality().items()}
        # the mean move is a sum of atomics on CUDA (its order differs between the two paths: 0.2 %
        # on the H200, 2026-12-21); the counts and the samples are exact
        move = "skeleton_mean_move_m"
        assert qa.pop(move) == pytest.approx(qb.pop(move), rel=1e-2 if device.startswith("cuda") else 1e-5)
        # so is the skeleton residual's (float32 squares about bin means that are atomic sums of world
        # coordinates): 0.03-0.05 % between any two runs on the H200, 2026-12-21
        spread = "skeleton_residual_m"
        assert qa.pop(spread) == pytest.approx(qb.pop(spread), rel=2e-3 if device.startswith("cuda") else 1e-5)
        assert qa == pytest.approx(qb, rel=1e-5, abs=1e-7), f"frame {t}"
        assert qa["skeleton_input_points"] > 100, f"frame {t}: {qa}"
        assert np.array_equal(a.bin_count.numpy(), b.bin_count.numpy()), f"frame {t}"
        torch.testing.assert_close(a.samples[a.active], b.samples[b.active], atol=1e-5, rtol=0)


def test_graph_path_builds_the_grid_outside_the_capture(shot, monkeypatch):
    """The graph path's structure, checked on the CPU: the hash grid is rebuilt eagerly each frame
    and never inside the capture (a ``HashGrid.build`` captured in a CUDA graph was not rebuilt on
    replay: H100, 2026-12-21, every replay searched the first frame's vertices). The capture and
    the replay are emulated: the replay re-runs the captured launches, without the build."""
    import contextlib

    import warp as wp

    from stickwarp.io.ply import read_ply
    from stickwarp.template import make_stick

    truth = shot.with_name(shot.name + "_truth")
    V = np.load(truth / "vertices.npy")
    origin = left_camera_centre(shot)
    graphed = SkeletonStage(make_stick(), SkeletonConfig(), "cpu", capacity=110_000, view_origin=origin)
    direct = SkeletonStage(make_stick(), SkeletonConfig(), "cpu", capacity=110_000, view_origin=origin)
    graphed.use_graph = True  # CPU stages launch directly; here the graph path runs with a fake capture
    capturing = [False]
    builds = {"inside": 0, "outside": 0}
    build = wp.HashGrid.build

    def counted_build(self, *a, **k):
        builds["inside" if capturing[0] else "outside"] += 1
        return build(self, *a, **k)

    @contextlib.contextmanager
    def fake_capture(device=None):
        capturing[0] = True
        try:
            yield types.SimpleNamespace(graph="captured")
        finally:
            capturing[0] = False

    monkeypatch.setattr(wp.HashGrid, "build", counted_build)
    monkeypatch.setattr(wp, "ScopedCapture", fake_capture)
    monkeypatch.setattr(wp, "capture_launch", lambda graph: graphed._launch(build_grid=False))
    for t in range(2, 6):  # the first call captures, the others replay
        pts, _ = read_ply(shot / "clouds" / f"{t:06d}.ply")
        verts = torch.as_tensor(V[t], dtype=torch.float32)
        a, b = graphed.run(torch.as_tensor(pts), verts), direct.run(torch.as_tensor(pts), verts)
        assert graphed._graph == "captured"
        qa = {k: float(v) for k, v in graphed.quality().items()}
        qb = {k: float(v) for k, v in direct.quality().items()}
        assert qa == pytest.approx(qb, rel=1e-6, abs=1e-7), f"frame {t}"
        assert np.array_equal(a.bin_count.numpy(), b.bin_count.numpy()), f"frame {t}"
    assert builds["inside"] == 0
    assert builds["outside"] >= 4 + 4  # one a frame each (graphed and direct)
