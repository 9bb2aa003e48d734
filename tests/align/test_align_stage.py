"""The alignment stage on a generated shot: global alignment on frame 0, ICP propagation after,
re-alignment after a loss; first frames of both shot types against the truth (and Open3D)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("open3d")
synth = pytest.importorskip("stickwarp.synth.shot")

from stickwarp.align.config import AlignConfig  # noqa: E402
from stickwarp.align.evaluate import load_case, rotation_error_deg, run_case  # noqa: E402
from stickwarp.align.stage import AlignStage  # noqa: E402


@pytest.fixture(scope="module")
def shots(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("align_shots")
    out = {}
    for shot, seed, frames in (("slap", 3, 3), ("wrist", 4, 1)):
        out[shot] = synth.generate_shot(root / f"{shot}{seed}", shot=shot, seed=seed, frames=frames).shot_dir
    return out


def _frame_cloud(shot_dir: Path, t: int) -> np.ndarray:
    import open3d as o3d

    pts = np.asarray(o3d.io.read_point_cloud(str(shot_dir / "clouds" / f"{t:06d}.ply")).points)
    labels = np.load(shot_dir.parent / (shot_dir.name + "_truth") / "frames" / f"{t:06d}.npz")["labels"]
    return pts[np.isin(labels, (1, 2))].astype(np.float32)  # label pruning: stand-in for the motion stage


def _stage_inputs(shot_dir: Path, placement_seed: int):
    """``(case, truth poses, V, VN)``: the stage gets the template in its own frame (the placement
    undone), so its pose is template -> world and compares with the truth's."""
    case = load_case(shot_dir, placement_seed=placement_seed)
    truth = np.load(shot_dir.parent / (shot_dir.name + "_truth") / "poses.npy")
    G = np.linalg.inv(truth[0]) @ case.truth  # placement^-1
    V = (case.template @ G[:3, :3].T + G[:3, 3]).astype(np.float32)
    VN = (case.template_normals @ G[:3, :3].T).astype(np.float32)
    return case, truth, V, VN


@pytest.mark.parametrize("shot", ["slap", "wrist"])
def test_first_frame_global_alignment(shots, shot, device):
    row = run_case(load_case(shots[shot], placement_seed=5), AlignConfig(), seed=1, device=device)
    print(f"{shot}: stickwarp {row['rot_err_deg']:.2f} deg {row['trans_err_m'] * 100:.1f} cm, "
          f"open3d {row['o3d_rot_err_deg']:.2f} deg {row['o3d_trans_err_m'] * 100:.1f} cm")
    assert row["ok"], row


def test_stage_global_then_track(shots, device):
    d = shots["slap"]
    case, truth, V, VN = _stage_inputs(d, 2)
    stage = AlignStage(V, VN, case.viewpoint, AlignConfig(), device=device)
    modes = []
    for t in range(3):
        res = stage(_frame_cloud(d, t))
        modes.append(res.mode)
        pose = res.pose_numpy()
        c = V.mean(axis=0)
        dt = np.linalg.norm((pose[:3, :3] @ c + pose[:3, 3]) - (truth[t][:3, :3] @ c + truth[t][:3, 3]))
        assert rotation_error_deg(pose, truth[t]) < 2.0 and dt < 0.02, (t, res.mode)
    assert modes == ["global", "track", "track"]
    quality = res.quality.numpy()
    assert 0 < quality[0] <= 1 and quality[1] < 0.02
    stage.lose()
    assert stage(_frame_cloud(d, 2)).mode == "global"
    # a cloud far from the template: the fitness collapses, the next frame is aligned globally
    stage(_frame_cloud(d, 2) + np.float32(5.0))
    good = stage(_frame_cloud(d, 2))
    assert good.mode == "global"
    # an empty frame is reported failed and keeps the pose; the next one re-aligns
    failed = stage(np.zeros((0, 3), np.float32))
    assert failed.mode == "failed" and np.array_equal(failed.pose_numpy(), good.pose_numpy())
    assert stage(_frame_cloud(d, 2)).mode == "global"


def test_first_frame_bit_identical(shots, device):
    case = load_case(shots["wrist"], placement_seed=9)
    a = run_case(case, AlignConfig(), seed=4, device=device, open3d=False)["transform"]
    b = run_case(case, AlignConfig(), seed=4, device=device, open3d=False)["transform"]
    assert a.tobytes() == b.tobytes()


def test_adopt_is_the_global_alignment_run_again(shots, device):
    """After two global alignments (two RANSAC seeds), adopting the first leaves the stage as
    running it again would: the same pose and quality, and the next frame tracks the same."""
    d = shots["slap"]
    case, truth, V, VN = _stage_inputs(d, 2)
    c0, c1 = _frame_cloud(d, 0), _frame_cloud(d, 1)
    runs = []
    for adopt in (False, True):
        stage = AlignStage(V, VN, case.viewpoint, AlignConfig(), device=device)
        first = stage(c0, seed=11)
        stage.lose()
        stage(c0, seed=12)
        if adopt:
            again = stage.adopt(first)
        else:
            stage.lose()
            again = stage(c0, seed=11)
        assert again.mode == "global"
        tracked = stage(c1, seed=13)
        runs.append([again.pose_numpy(), again.quality.numpy().copy(), tracked.mode, tracked.pose_numpy(),
                     tracked.quality.numpy().copy(), stage.frame])
    for a, b in zip(*runs):
        assert np.array_equal(np.asarray(a), np.asarray(b)), (a, b)


def test_resume_tracks_from_the_given_pose(shots, device):
    """After a loss, ``resume(pose)`` makes the next call track (not align globally) from that
    pose: from the true pose of frame 1 the stage lands within 2 deg and 2 cm of frame 2's truth
    and, started from the last global pose, tracks the same as it would have without the loss."""
    d = shots["slap"]
    case, truth, V, VN = _stage_inputs(d, 2)
    stage = AlignStage(V, VN, case.viewpoint, AlignConfig(), device=device)
    with pytest.raises(ValueError, match="no global alignment"):
        stage.resume(np.eye(4))
    first = stage(_frame_cloud(d, 0), seed=3)
    kept = first.pose_numpy()
    plain = stage(_frame_cloud(d, 1)).pose_numpy()
    stage.lose()
    stage.resume(kept)
    again = stage(_frame_cloud(d, 1))
    assert again.mode == "track"
    assert np.allclose(again.pose_numpy(), plain, atol=1e-6)
    stage.lose()
    stage.resume(truth[1] @ np.linalg.inv(truth[0]) @ kept)
    res = stage(_frame_cloud(d, 2))
    pose = res.pose_numpy()
    c = V.mean(axis=0)
    dt = np.linalg.norm((pose[:3, :3] @ c + pose[:3, 3]) - (truth[2][:3, :3] @ c + truth[2][:3, 3]))
    assert res.mode == "track" and rotation_error_deg(pose, truth[2]) < 2.0 and dt < 0.02
    with pytest.raises(ValueError, match="finite"):
        stage.resume(np.full((4, 4), np.nan))


def test_global_flip_check_never_lowers_the_fitness(shots, device):
    """The global step's second ICP from the pose turned over about the long axis keeps the better
    of the two: over several RANSAC seeds its fitness is never lower than without it, and it is
    right (within 2 deg) at least as often. The turn itself is a proper half-turn about the
    template's long axis through its centroid."""
    d = shots["wrist"]
    case, truth, V, VN = _stage_inputs(d, 3)
    cloud = _frame_cloud(d, 0)
    runs = {}
    for flip in (False, True):
        stage = AlignStage(V, VN, case.viewpoint, AlignConfig(global_flip_check=flip, ransac_hypotheses=2000), device=device)
        runs[flip] = []
        for seed in range(4):
            stage.lose()
            res = stage(cloud, seed=seed)
            runs[flip].append((float(res.quality.numpy()[0]), rotation_error_deg(res.pose_numpy(), truth[0])))
    for (f_off, _), (f_on, _) in zip(runs[False], runs[True]):
        assert f_on >= f_off - 1e-12, (runs[False], runs[True])
    assert sum(e < 2.0 for _, e in runs[True]) >= sum(e < 2.0 for _, e in runs[False]), runs
    F = stage._flip
    c = V.astype(np.float64).mean(axis=0)
    assert np.allclose(F @ F, np.eye(4), atol=1e-9) and np.isclose(np.linalg.det(F[:3, :3]), 1.0)
    assert np.allclose(F[:3, :3] @ c + F[:3, 3], c, atol=1e-9)
    # the long axis (the stick's extent, 1.5 m against 0.3 m of blade) is kept, the rest reversed
    v = V.astype(np.float64) - c
    far = v[np.argmax(np.linalg.norm(v, axis=1))]
    assert np.degrees(np.arccos(abs(far @ F[:3, :3] @ far) / (far @ far))) < 15.0
    assert np.isclose(np.trace(F[:3, :3]), -1.0)


def test_a_turned_over_global_pose_is_turned_back(shots, device, monkeypatch):
    """The flip check's own path: RANSAC forced to hand over the true pose turned over about the
    shaft, refined by a short-reach ICP (2 cm: on this clean, label-pruned cloud the default 10 cm
    pass pulls the blade back by itself); with the check the stage lands on the truth, without it
    it stays turned over."""
    import warp as wp

    import stickwarp.align.stage as stage_module

    d = shots["slap"]
    case, truth, V, VN = _stage_inputs(d, 2)
    cloud = _frame_cloud(d, 0)

    class TurnedOver:
        def __init__(self, T, device):
            self.transform = wp.array(T[None], dtype=wp.mat44d, device=device)

        def fetch(self):
            return self.transform.numpy()[0], {"hypothesis": 0, "fitness": 0.0, "valid": True, "n_valid": 1}

    errors = {}
    for flip in (True, False):
        config = AlignConfig(global_flip_check=flip, icp_refine_schedule_m=(0.02,))
        stage = AlignStage(V, VN, case.viewpoint, config, device=device)
        bad = truth[0] @ stage._flip
        monkeypatch.setattr(stage_module, "global_registration", lambda *a, **k: TurnedOver(bad, stage.device))
        res = stage(cloud, seed=0)
        assert res.mode == "global"
        errors[flip] = rotation_error_deg(res.pose_numpy(), truth[0])
    assert errors[True] < 2.0 and errors[False] > 90.0, errors
