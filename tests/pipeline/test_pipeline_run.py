"""The streaming pipeline end to end on one small generated shot (fixture ``pipeline_run``).

Accuracy thresholds here are loose, what the current stages reach on a 6-frame shot; the issue's
targets (``stickwarp.pipeline.evaluate.TARGETS``: peak error 0.5 deg, angle RMS 1 deg, vertex RMS
3 mm, 98% of frames ok) are measured by ``perf/benchmarks/pipeline.py`` over many seeds.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from stickwarp.pipeline.evaluate import TARGETS, evaluate_run


def test_bend_csv_matches_the_spec(pipeline_run) -> None:
    from stickwarp.io import read_bend_csv

    path = pipeline_run.out_dir / "bend.csv"
    header = path.read_text().splitlines()[0]
    assert header == "frame,time_s,status,angle_A_B_deg,angle_A_C_deg"
    rows = read_bend_csv(path)
    assert [r["frame"] for r in rows] == list(range(6))
    acq = json.loads((pipeline_run.shot_dir / "acquisition.json").read_text())
    for r in rows:
        assert r["time_s"] == pytest.approx(r["frame"] / acq["fps"])
        if r["status"] == "ok":
            assert all(math.isfinite(r[k]) for k in ("angle_A_B_deg", "angle_A_C_deg"))
        else:
            assert r["angle_A_B_deg"] is None and r["angle_A_C_deg"] is None


def test_summary_matches_the_spec(pipeline_run) -> None:
    s = json.loads((pipeline_run.out_dir / "summary.json").read_text())
    assert s["format"] == "stickwarp-result/1"
    assert s["frames"] == 6 and 0 < s["frames_ok"] <= 6
    assert set(s["max_angle_deg"]) == {"A_B", "A_C"}
    assert s["seconds_per_frame"] > 0 and s["device"] == pipeline_run.result.device
    assert set(s["stage_ms_per_frame"]) == {"motion", "align", "skeleton", "curve", "fem", "measure"}


def test_every_output_is_written(pipeline_run) -> None:
    out = pipeline_run.out_dir
    for name in ("bend.csv", "summary.json", "config.json", "template.obj", "angles.png", "overlay.mp4"):
        assert (out / name).is_file(), name
    ok = [i for i, status, *_ in pipeline_run.frames if status == "ok"]
    for i in ok:
        with np.load(out / "frames" / f"{i:06d}.npz") as z:
            assert {"surface_vertices", "pose", "markers", "skeleton", "curve"} <= set(z.files)
            assert z["surface_vertices"].shape == (2702, 3) and np.isfinite(z["surface_vertices"]).all()
    assert not list(out.glob(".*.tmp")) and not list(out.glob("frames/.*"))  # nothing half-written
    config = json.loads((out / "config.json").read_text())
    assert {"run", "motion", "align", "skeleton", "curve", "fem"} <= set(config)


def test_recording_when_rerun_is_installed(pipeline_run) -> None:
    from stickwarp.viewer import rerun_available

    if not rerun_available():
        pytest.skip("rerun-sdk not installed (optional extra 'viewer')")
    assert (pipeline_run.out_dir / "recording.rrd").stat().st_size > 10_000


def test_overlay_video_has_one_frame_per_row(pipeline_run) -> None:
    import cv2

    cap = cv2.VideoCapture(str(pipeline_run.out_dir / "overlay.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 6


def test_accuracy_against_the_truth_loose(pipeline_run) -> None:
    e = evaluate_run(pipeline_run.out_dir, pipeline_run.truth_dir)
    assert e.frames == 6
    assert e.ok_fraction >= 0.8
    # loose: today's pipeline (the targets are TARGETS; the table is in the report)
    assert all(v < 15.0 for v in e.peak_error_deg.values()), e.peak_error_deg
    assert all(v < 10.0 for v in e.angle_rms_deg.values()), e.angle_rms_deg
    assert e.vertex_rms_m < 0.1, e.vertex_rms_m
    assert set(e.meets(TARGETS)) == set(TARGETS)


def test_stage_timing_and_quality_reported(pipeline_run) -> None:
    for index, status, quality, stage_ms, keys in pipeline_run.frames:
        if status == "ok":
            assert set(stage_ms) == {"motion", "align", "skeleton", "curve", "fem", "measure"}
            assert quality["motion_points"] > 0 and 0 < quality["align_fitness"] <= 1
            assert {"pose", "aligned_vertices", "skeleton", "curve_points", "surface_vertices", "angles_deg"} <= set(keys)
    modes = [q.get("align_global") for _, s, q, *_ in pipeline_run.frames if s == "ok"]
    assert modes[0] == 1.0  # the first frame is aligned globally, later ones tracked unless lost


def test_range_is_causal_and_runs_are_deterministic(pipeline_run, tmp_path: Path, device: str,
                                                     assert_same_rows) -> None:
    """A run over frames 0:2 writes the same rows as the full run's first two (same device, same
    seed): results depend on frames <= t + 1 only, and nothing is random between runs."""
    from stickwarp.io import read_bend_csv
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    quiet = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False))
    run_shot(pipeline_run.shot_dir, tmp_path / "part", device=device, frames=(0, 2), config=quiet)
    part = (tmp_path / "part" / "bend.csv").read_text().splitlines()
    full = (pipeline_run.out_dir / "bend.csv").read_text().splitlines()
    assert_same_rows(part, full[:3])

    # resume: the rest of the shot is added, nothing done twice, the summary covers all of it
    result = run_shot(pipeline_run.shot_dir, tmp_path / "part", device=device, frames=(0, 4), resume=True, config=quiet)
    rows = read_bend_csv(tmp_path / "part" / "bend.csv")
    assert [r["frame"] for r in rows] == [0, 1, 2, 3]
    assert_same_rows((tmp_path / "part" / "bend.csv").read_text().splitlines()[:3], full[:3])
    assert result.frames == 4
    summary = json.loads((tmp_path / "part" / "summary.json").read_text())
    assert summary["frames"] == 4


def test_the_cuda_kernel_paths_forced_on_the_cpu_read_the_cpu_angles(pipeline_run, tmp_path: Path,
                                                                     device: str) -> None:
    """The CUDA defaults' kernel paths, forced on a CPU run of the session's shot, read the CPU
    path's angles with the same statuses, within 1 deg on every frame and 0.25 deg on average: what a
    machine without a GPU can check of those paths end to end (a wrong pick or a broken kernel reads
    degrees off, or fails frames).

    The paths are :func:`stickwarp.pipeline.diagnose.cuda_paths_forced`'s. They differ from the
    CPU's by rounding, which the tracking carries on, and now and then into another basin
    (2026-12-25): on slap seed 0's first 12 frames by at most 0.063 deg; on this 6-frame shot by at
    most 0.06 deg but on its last frame, 0.50 deg (A-B 7.04 against 6.54; the truth 7.27)."""
    if device != "cpu":
        pytest.skip("on CUDA these are the defaults")
    from stickwarp.io import read_bend_csv
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot
    from stickwarp.pipeline.diagnose import cuda_paths_forced

    quiet = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False))
    with cuda_paths_forced():
        run_shot(pipeline_run.shot_dir, tmp_path / "cuda_paths", device=device, config=quiet)
    got = read_bend_csv(tmp_path / "cuda_paths" / "bend.csv")
    ref = read_bend_csv(pipeline_run.out_dir / "bend.csv")
    assert [r["status"] for r in got] == [r["status"] for r in ref]
    keys = [k for k in ref[0] if k.startswith("angle_")]
    diffs = [abs(a[k] - b[k]) for a, b in zip(got, ref) for k in keys if b[k] is not None]
    assert diffs and max(diffs) < 1.0 and sum(diffs) / len(diffs) < 0.25, diffs


def test_evaluation_of_the_truth_itself_is_exact(pipeline_run, tmp_path: Path) -> None:
    """evaluate_run on a 'run' made of the truth's own files gives zero errors."""
    import shutil

    out = tmp_path / "truth_as_run"
    (out / "frames").mkdir(parents=True)
    shutil.copy(pipeline_run.truth_dir / "bend.csv", out / "bend.csv")
    vertices = np.load(pipeline_run.truth_dir / "vertices.npy")
    for i, v in enumerate(vertices):
        np.savez(out / "frames" / f"{i:06d}.npz", surface_vertices=v)
    e = evaluate_run(out, pipeline_run.truth_dir)
    assert e.ok_fraction == 1.0 and e.vertex_rms_m == 0.0
    assert all(v == 0.0 for v in e.peak_error_deg.values()) and all(v == 0.0 for v in e.angle_rms_deg.values())
    assert all(e.meets().values())


def test_view_command_lists_the_outputs(pipeline_run) -> None:
    import typer
    from typer.testing import CliRunner

    from stickwarp.cli import view

    app = typer.Typer()
    view.register(app)
    app.command("noop")(lambda: None)  # a group, so that "view" is a subcommand
    result = CliRunner().invoke(app, ["view", str(pipeline_run.out_dir)])
    assert result.exit_code == 0, result.output
    assert "angles.png" in result.output and "overlay.mp4" in result.output
    assert "rerun" in result.output  # how to open the recording (or how to install the viewer)


def test_demo_lines_put_true_and_measured_peaks_side_by_side(pipeline_run) -> None:
    from stickwarp.pipeline.demo import DemoResult

    e = evaluate_run(pipeline_run.out_dir, pipeline_run.truth_dir)
    demo = DemoResult(pipeline_run.shot_dir, pipeline_run.truth_dir, pipeline_run.out_dir, pipeline_run.result, e, 0.0)
    lines = demo.lines()
    assert "true peak" in lines[0] and "measured" in lines[0]
    assert lines[1].startswith("A-B") and lines[2].startswith("A-C")
    assert f"{e.peak_true_deg['A_B']:.2f}" in lines[1]


def test_surface_fit_option_replaces_the_curve(generated_shot, tmp_path: Path, device: str) -> None:
    """``run.surface_fit``: the FEM follows the surface fit's centreline on the frames it fits,
    and the run stays close to the truth."""
    from stickwarp.bendfit.config import BendFitConfig
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    shot_dir, truth_dir = generated_shot
    seen = []
    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, surface_fit=True))
    run_shot(shot_dir, tmp_path / "sf", device=device, frames=(0, 4), config=config,
             on_frame=lambda f: seen.append((f.status, dict(f.quality))))
    off = []  # off, or in the thesis's mode: the curve alone
    for cfg in (PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, surface_fit=False)),
                PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False),
                               bendfit=BendFitConfig(mode="thesis"))):
        run_shot(shot_dir, tmp_path / f"off{len(off)}", device=device, frames=(0, 2), config=cfg,
                 on_frame=lambda f: off.append(dict(f.quality)))
    assert off and all("surface_fit_used" not in q for q in off)
    ok = [q for s, q in seen if s == "ok"]
    assert len(ok) >= 3
    for q in ok:
        assert q["surface_fit_used"] == 1.0 and q["surface_inliers"] > 50 and q["surface_rms_m"] < 0.008
        assert q["surface_shift_m"] < 0.06  # measured: 6-59 mm on a generated wrist shot's good frames
    e = evaluate_run(tmp_path / "sf", truth_dir)
    assert all(v < 3.0 for v in e.angle_rms_deg.values()), e.angle_rms_deg
    assert e.vertex_rms_m < 0.03, e.vertex_rms_m


def test_surface_fit_keeps_the_start_of_lowest_cost(generated_shot, tmp_path: Path, device: str, monkeypatch) -> None:
    """``run.surface_fit_start_scales`` and ``surface_fit_start_profiles``: one fit per start on one
    common crop, the lowest robust cost kept (the seen-through count's weight at 0); ``run.surface_fit_hand_zones``: the points along held
    stretches are gone before the fit."""
    from stickwarp.bendfit import surface as S
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    shot_dir, _ = generated_shot
    calls: list = []
    real = S.fit_surface_bend

    def recording(points, *args, **kwargs):
        fit = real(points, *args, **kwargs)
        calls.append((points.shape[0], kwargs.get("crop_m"), float(fit.cost), args[2].cpu().numpy(),
                      fit.rotation.cpu().numpy()))
        return fit

    monkeypatch.setattr(S, "fit_surface_bend", recording)
    seen = []

    def on_frame(f):
        seen.append((f.status, dict(f.quality), list(calls), f.data.get("motion_points")))
        calls.clear()

    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False,
                                          surface_fit_start_scales=(1.0, 1.5), surface_fit_hand_zones=True,
                                          surface_fit_start_profiles=("cantilever",),
                                          surface_fit_seen_through_weight=0.0,  # the cost alone (see test_stages_seen_through)
                                          surface_fit_glove_weight_per_mm=0.0))
    run_shot(shot_dir, tmp_path / "ms", device=device, frames=(0, 3), config=config, on_frame=on_frame)
    ok = [(q, c, m) for s, q, c, m in seen if s == "ok"]
    assert len(ok) >= 2
    for q, c, m in ok:
        assert len(c) == 3 and c[0][0] == c[1][0] == c[2][0] and c[0][1] is None  # the same cropped points
        assert c[0][0] <= m.shape[0]
        best = int(np.argmin([x[2] for x in c]))
        assert q["surface_start"] == best
        # the turn that may reject the fit is measured from the winning start's butt section
        rel = c[best][4] @ c[best][3].T
        turn = np.degrees(np.arccos(np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0)))
        assert abs(q["surface_turn_deg"] - turn) < 1e-3, (q["surface_turn_deg"], turn)
        assert "surface_hand_bins" in q
    one = []
    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False,
                                          surface_fit_start_scales=(1.0,), surface_fit_hand_zones=False,
                                          surface_fit_start_profiles=()))
    run_shot(shot_dir, tmp_path / "one", device=device, frames=(0, 2), config=config,
             on_frame=lambda f: (one.append((f.status, dict(f.quality), list(calls))), calls.clear()))
    for s, q, c in one:
        if s == "ok":
            assert len(c) == 1 and c[0][1] == 0.05  # the fit crops around its one start itself
            assert "surface_start" not in q and "surface_hand_bins" not in q


def test_glove_pick_keeps_the_fit_through_the_top_glove(generated_shot, tmp_path: Path, device: str) -> None:
    """``run.surface_fit_glove_weight_per_mm``: each start's fit is picked by its robust cost plus the
    seen-through count plus the weight times its top glove's spread in mm
    (:func:`~stickwarp.bendfit.surface.glove_spread` of the frame's motion points) where every fit has
    enough glove points, else without the glove's term; a large weight keeps the smallest spread."""
    from stickwarp.bendfit import surface as S
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    shot_dir, _ = generated_shot

    def picks(run: RunConfig, name: str) -> list:
        seen = []

        def on_frame(f):
            fits = f.data.get("surface_fits")
            if f.status == "ok" and fits and len(fits) > 1:
                spread, count = S.glove_spread(f.data["motion_points"], fits,
                                               length_m=f.data["surface_fit_inputs"]["kwargs"]["length_m"],
                                               zone_m=run.surface_fit_glove_zone_m, band_m=run.surface_fit_glove_band_m)
                costs = np.array([float(x.cost) for x in fits]) + run.surface_fit_seen_through_weight * \
                    f.data["surface_seen_through"].cpu().numpy()
                seen.append((dict(f.quality), spread.cpu().numpy(), count.cpu().numpy(), costs,
                             f.data["surface_glove_spread"].cpu().numpy()))

        run_shot(shot_dir, tmp_path / name, device=device, frames=(0, 6), config=PipelineConfig(run=run),
                 on_frame=on_frame)
        return seen

    defaults = RunConfig(plot=False, overlay_video=False, recording=False)
    assert defaults.surface_fit_glove_weight_per_mm == 50.0
    for run in (defaults, dataclasses.replace(defaults, surface_fit_glove_weight_per_mm=1e6)):
        seen = picks(run, f"glove{run.surface_fit_glove_weight_per_mm:g}")
        assert len(seen) >= 3
        by_glove = 0
        for q, spread, count, costs, recorded in seen:
            np.testing.assert_allclose(recorded, spread, rtol=1e-12)
            if (count >= run.surface_fit_glove_min_points).all():
                by_glove += 1
                assert q["surface_pick_glove"] == 1.0
                assert q["surface_start"] == int(np.argmin(costs + 1e3 * run.surface_fit_glove_weight_per_mm * spread))
                if run.surface_fit_glove_weight_per_mm > 1e3:
                    assert q["surface_start"] == int(np.argmin(spread))
            else:
                assert q["surface_pick_glove"] == 0.0 and q["surface_start"] == int(np.argmin(costs))
        assert by_glove >= 2  # the generated shot's gloves are seen


def test_slide_search_runs_after_the_starts_when_asked(generated_shot, tmp_path: Path, device: str,
                                                      monkeypatch) -> None:
    """``run.surface_fit_slides_m``: after the starts' fits, one probe per slide (its iterations
    ``surface_fit_slide_iterations``) and a full refit from the best, on the starts' points; the slide
    kept (0 where none) in ``surface_slide_m``, and a kept refit is the frame's fit (its cost below
    the winning start's). Off by default: the starts' fits only."""
    from stickwarp.bendfit import surface as S
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    shot_dir, _ = generated_shot
    calls: list = []
    real = S.fit_surface_bend

    def recording(points, *args, **kwargs):
        fit = real(points, *args, **kwargs)
        calls.append((points.shape[0], kwargs.get("iterations_per_radius"), float(fit.cost)))
        return fit

    monkeypatch.setattr(S, "fit_surface_bend", recording)
    seen = []
    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False,
                                          surface_fit_slides_m=(-0.04, 0.04), surface_fit_slide_iterations=1))
    run_shot(shot_dir, tmp_path / "slide", device=device, frames=(0, 3), config=config,
             on_frame=lambda f: (seen.append((f.status, dict(f.quality), list(calls), f.data.get("surface_fits"))),
                                 calls.clear()))
    ok = [(q, c, fits) for s, q, c, fits in seen if s == "ok" and q.get("surface_fit_used") == 1.0]
    assert ok
    starts = len(RunConfig().surface_fit_start_profiles)
    for q, c, fits in ok:
        assert len(c) == starts + 3 and len({x[0] for x in c}) == 1  # the same points for all
        assert [x[1] for x in c[starts:starts + 2]] == [1, 1] and c[-1][1] == RunConfig().surface_fit_iterations
        best = min(x[2] for x in c[:starts])
        if q["surface_slide_m"] != 0.0:
            assert c[-1][2] < best and len(fits) == starts + 1
        else:
            assert len(fits) == starts
    default = []
    run_shot(shot_dir, tmp_path / "default", device=device, frames=(0, 2),
             config=PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False)),
             on_frame=lambda f: (default.append((f.status, dict(f.quality), list(calls))), calls.clear()))
    for s, q, c in default:
        if s == "ok":
            assert len(c) == starts and "surface_slide_m" not in q


@pytest.mark.parametrize("window", [3, 0])
def test_a_lost_frame_is_reacquired_by_tracking(generated_shot, tmp_path: Path, device: str, window: int) -> None:
    """A frame whose cloud holds no stick fails; the next one tracks again from the last measured
    frame's pose (``run.reacquire_window_frames``) instead of aligning globally, and is measured."""
    import shutil

    from stickwarp.io.ply import write_ply
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    shot_dir, _ = generated_shot
    shot = tmp_path / "shot"
    shutil.copytree(shot_dir, shot)
    write_ply(shot / "clouds" / "000003.ply", np.random.default_rng(0).uniform(9.0, 10.0, (50, 3)).astype(np.float32))
    seen = []
    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, reacquire_window_frames=window))
    run_shot(shot, tmp_path / "out", device=device, frames=(1, 5), config=config,
             on_frame=lambda f: seen.append((f.index, f.status, dict(f.quality))))
    status = {i: s for i, s, _ in seen}
    assert status[3] != "ok", status
    q4 = next(q for i, _, q in seen if i == 4)
    if window:
        assert status[4] == "ok", status
        assert q4["align_reacquired_gap"] == 2.0 and q4["align_global"] == 0.0, q4
    else:  # straight to the global step (which, on this frame, two RANSAC seeds disagree on)
        assert "align_reacquired_gap" not in q4 and q4["align_global"] == 1.0, q4


@pytest.mark.parametrize("crop", [0.08, None])
def test_a_still_stick_is_tracked_on_the_cloud_near_it(generated_shot, tmp_path: Path, device: str, crop) -> None:
    """``run.still_crop_m``: a frame whose images do not move (so the motion mask keeps next to no
    point) is tracked on the cloud's points near the last bent template instead of failing."""
    import shutil

    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    shot_dir, _ = generated_shot
    shot = tmp_path / "shot"
    shutil.copytree(shot_dir, shot)
    for side in ("left", "right"):  # frame 4 shows what frame 3 shows: no flow at frame 3
        f3 = sorted((shot / side).iterdir())[3]
        shutil.copyfile(f3, f3.with_name(f3.name.replace("000003", "000004")))
    seen = []
    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, still_crop_m=crop))
    run_shot(shot, tmp_path / "out", device=device, frames=(1, 4), config=config,
             on_frame=lambda f: seen.append((f.index, f.status, dict(f.quality))))
    status = {i: s for i, s, _ in seen}
    q3 = next(q for i, _, q in seen if i == 3)
    assert q3["motion_points"] < 200, q3
    if crop:
        assert status[3] == "ok" and q3["motion_still_points"] >= 60, (status, q3)
    else:
        assert status[3] == "no_stick_points", status


@pytest.mark.parametrize("fraction,blade", [(0.85, False), (0.85, True), (None, False)])
def test_a_stick_fading_from_the_motion_mask_is_tracked_on_the_cloud_near_it(generated_shot, tmp_path: Path,
                                                                             device: str, monkeypatch,
                                                                             fraction, blade) -> None:
    """``run.still_support_fraction``: when the motion mask keeps the arms but loses most of the
    stick (a stick slowing down after the shot), the cloud's points near the tracked stick join the
    motion-pruned points; off, the frame sees only what moved."""
    from stickwarp.motion.stage import MotionStage
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot
    from stickwarp.synth import labels as L
    from stickwarp.synth import read_truth

    shot_dir, truth_dir = generated_shot
    lab4 = read_truth(truth_dir).labels(4).cloud
    stick4 = torch.as_tensor(np.isin(lab4, np.array(L.STICK_LABELS)))
    original = MotionStage.__call__

    def drop_stick_on_frame_4(self, *args, **kwargs):
        result = original(self, *args, **kwargs)
        if result.keep.shape[0] == stick4.shape[0]:  # frame 4's cloud: the mask loses its stick points
            result.keep.logical_and_(~stick4.to(result.keep.device))
        return result

    monkeypatch.setattr(MotionStage, "__call__", drop_stick_on_frame_4)
    seen = []
    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, still_support_crop_m=0.12,
                                          still_support_fraction=fraction, still_support_blade=blade))
    run_shot(shot_dir, tmp_path / "out", device=device, frames=(1, 5), config=config,
             on_frame=lambda f: seen.append((f.index, f.status, dict(f.quality), int(f.data["motion_points"].shape[0])
                                             if "motion_points" in f.data else 0)))
    q = {i: (s, qq, n) for i, s, qq, n in seen}
    assert q[4][1]["motion_points"] >= 200, q[4]  # the arms and gloves still move
    if fraction is None:
        assert "motion_stick_support" not in q[4][1], q[4][1]
        return
    # frame 2 follows the first frame: no speed known yet, no check
    assert "motion_stick_support" not in q[2][1], q[2][1]
    assert q[3][1]["motion_stick_support"] > 0.85, q[3][1]  # a moving stick: its points kept
    # the gloves and arms around the stick still move: 60-80 % of the points near it on this frame
    assert q[4][1]["motion_stick_support"] < min(0.85, q[3][1]["motion_stick_support"] - 0.1), q[4][1]
    assert q[4][1]["motion_still_points"] >= 60 and q[4][2] > q[4][1]["motion_points"], q[4]
    assert q[4][0] == "ok", q[4]


def test_a_failing_surface_fit_falls_back_to_the_curve(generated_shot, tmp_path: Path, device: str, monkeypatch) -> None:
    """If the surface fit raises (say, on a device where it was never run), each frame keeps the
    bend curve's result, says so in its quality figures, and the run warns once."""
    import warnings

    import stickwarp.pipeline.stages as stages
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    def broken(self, frame, curve):
        raise RuntimeError("no mesh query on this device")

    monkeypatch.setattr(stages.Pipeline, "_surface_fit", broken)
    shot_dir, _ = generated_shot
    seen = []
    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, surface_fit=True))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run_shot(shot_dir, tmp_path / "out", device=device, frames=(0, 3), config=config,
                 on_frame=lambda f: seen.append((f.status, dict(f.quality))))
    assert [s for s, _ in seen] == ["ok"] * 3, seen
    assert all(q["surface_fit_error"] == 1.0 and q["surface_fit_used"] == 0.0 for _, q in seen)
    ours = [w for w in caught if "surface fit failed" in str(w.message)]
    assert len(ours) == 1 and "no mesh query" in str(ours[0].message)


@pytest.mark.parametrize("retries,slip_all", [((-6.0, 6.0, -12.0, 12.0), False), ((-6.0, 6.0, -12.0, 12.0), True), ((), False)])
def test_a_jumping_frame_is_tracked_again_from_further_bends(generated_shot, tmp_path: Path, device: str, monkeypatch,
                                                             retries, slip_all) -> None:
    """``run.track_retry_bend_deg``: a tracked frame that jumps is tracked again from the last bend
    plus each offset along the bend mode; the best fitness of the tries that pass is kept and the
    next frame tracks on from it. If every try jumps, or the option is off, the frame fails as
    ``tracking_jump``. (The slip is simulated: frame 3's tracking is declared a jump.)"""
    import stickwarp.pipeline.stages as stages
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    original = stages.Pipeline._align_from
    tries = []

    def slipping(self, frame, *, predict=True, bend_offset=None):
        original(self, frame, predict=predict, bend_offset=bend_offset)
        if frame.index == 3:
            tries.append((bend_offset, frame.ok, frame.quality.get("align_fitness"),
                          np.asarray(frame.data["pose"]).copy() if frame.ok else None))
            if frame.ok and (bend_offset is None or slip_all):
                frame.fail("tracking_jump", "simulated slip")

    monkeypatch.setattr(stages.Pipeline, "_align_from", slipping)
    seen = []
    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, track_retry_bend_deg=retries))
    run_shot(generated_shot[0], tmp_path / "out", device=device, frames=(1, 6), config=config,
             on_frame=lambda f: seen.append((f.index, f.status, dict(f.quality), np.asarray(f.data["pose"]).copy()
                                             if f.ok else None)))
    frames = {i: (s, q, p) for i, s, q, p in seen}
    assert tries[0][0] is None and frames[2][0] == "ok"
    if not retries or slip_all:
        assert len(tries) == 1 + (len(retries) if slip_all else 0)
        assert frames[3][0] == "tracking_jump", frames[3][:2]
        assert frames[3][1].get("track_retries_failed", 0.0) == float(len(retries))
        assert frames[4][0] == "ok" and frames[4][1]["align_reacquired_gap"] == 2.0, frames[4][:2]
        return
    offsets = [math.radians(d) for d in retries]
    assert [t[0][1] for t in tries[1:len(retries) + 1]] == pytest.approx(offsets)
    passed = [t for t in tries[1:len(retries) + 1] if t[1]]
    assert passed, tries  # measured: 3 of the 4 pass on this frame (+6 deg jumps)
    best = max(passed, key=lambda t: t[2])
    status, q3, _ = frames[3]
    assert status == "ok" and q3["track_retry_bend_deg"] == pytest.approx(math.degrees(best[0][1])), q3
    assert q3["align_fitness"] == pytest.approx(best[2])
    # tried last (again if need be, to the same pose): the align stage goes on from it
    assert tries[-1][0] == best[0] and tries[-1][2] == best[2]
    np.testing.assert_allclose(tries[-1][3], best[3], atol=1e-12)
    assert all(frames[i][0] == "ok" and frames[i][1]["align_global"] == 0.0 for i in (4, 5)), (
        {i: (frames[i][0], {k: v for k, v in frames[i][1].items() if k.startswith(("align", "track"))}) for i in (4, 5)},
        [(None if t[0] is None else round(math.degrees(t[0][1]), 1), t[1], t[2]) for t in tries])


@pytest.mark.parametrize("tiebreak,flipped", [(2, (1,)), (2, (1, 2, 3)), (0, (1,))])
def test_disagreeing_global_seeds_are_settled_by_a_third(generated_shot, tmp_path: Path, device: str, monkeypatch,
                                                          tiebreak, flipped) -> None:
    """``run.global_tiebreak_seeds``: when the confirming RANSAC seed lands elsewhere, more seeds
    are tried and the first that agrees with an earlier one is accepted; if none does (or there are
    none), the frame fails as ``alignment_ambiguous``. (Wrong alignments are simulated: the seeds'
    poses turned about the shaft, each by another angle, as wrong poses scatter.)"""
    from stickwarp.align.stage import AlignStage
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    original = AlignStage.__call__
    calls = []

    def turned_over(self, points, *, source=None, seed=None, **kw):
        result = original(self, points, source=source, seed=seed, **kw)
        if result.mode == "global" and (seed - self.config.seed) % 7919 == 1:  # frame 1's seeds
            k = (seed - self.config.seed) // 7919  # seed + 1 + 7919 k
            calls.append(k)
            if k in flipped:  # turned about the template's shaft (+z), each seed by its own angle
                a = math.radians(180.0 - 50.0 * (k - 1))
                turn = np.eye(4)
                turn[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
                result.pose.assign((result.pose_numpy() @ turn)[None])
        return result

    monkeypatch.setattr(AlignStage, "__call__", turned_over)
    seen = []
    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False,
                                          global_tiebreak_seeds=tiebreak))
    from stickwarp.pipeline.loop import ShotFailedError

    try:
        run_shot(generated_shot[0], tmp_path / "out", device=device, frames=(1, 3), config=config,
                 on_frame=lambda f: seen.append((f.index, f.status, dict(f.quality))))
    except ShotFailedError:  # frame 1 ambiguous and frame 2 not re-acquired (CUDA's RANSAC, H200): frame 1 is what counts
        pass
    status, q = seen[0][1], seen[0][2]
    assert calls[:2] == [0, 1] and q["align_confirm_deg"] > 170.0, (calls, q)
    if tiebreak and len(flipped) == 1:
        assert calls[:3] == [0, 1, 2], calls  # the first tie-break seed agrees with the first seed
        assert status == "ok" and q["align_tiebreak_seeds"] == 1.0, (status, q)
        assert seen[1][1] == "ok" and seen[1][2]["align_global"] == 0.0, seen[1]  # tracked on from it
    else:
        assert calls[:2 + tiebreak] == list(range(2 + tiebreak)), calls
        assert status == "alignment_ambiguous" and "align_tiebreak_seeds" not in q, (status, q)


def test_a_surface_fit_off_the_curve_is_not_used(generated_shot, tmp_path: Path, device: str, monkeypatch) -> None:
    """``run.surface_fit_max_shift_m``: a surface fit whose centreline leaves the curve's (here moved
    30 cm) is not used, and the frame keeps the curve's result."""
    import dataclasses

    from stickwarp.bendfit import surface as S
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    original = S.fit_surface_bend

    def moved(*args, **kwargs):
        fit = original(*args, **kwargs)
        return dataclasses.replace(fit, translation=fit.translation + 0.3, vertices=fit.vertices + 0.3)

    monkeypatch.setattr(S, "fit_surface_bend", moved)
    runs = {}
    for limit in (0.10, None):
        seen = []
        config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, surface_fit_max_shift_m=limit))
        run_shot(generated_shot[0], tmp_path / f"out{limit}", device=device, frames=(1, 3), config=config,
                 on_frame=lambda f: seen.append((f.status, dict(f.quality))))
        runs[limit] = seen
    for status, q in runs[0.10]:
        assert status == "ok" and q["surface_shift_m"] > 0.25 and q["surface_fit_used"] == 0.0, q
    assert all(q["surface_fit_used"] == 1.0 for _, q in runs[None][:1]), runs[None]


def test_surface_fit_kernels_off_runs_the_torch_reference(pipeline_run, generated_shot, tmp_path: Path, device: str,
                                                           monkeypatch) -> None:
    """``run.surface_fit_kernels = False``: both of the surface fit's solvers get ``use_kernels=False``
    (the torch ops), and the frame reads what the kernels read to float rounding carried through one
    frame (within 0.05 deg; runs then drift apart frame by frame, see the accuracy notes)."""
    from stickwarp.bendfit import surface as S
    from stickwarp.io import read_bend_csv
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    seen = []
    for name in ("fit_surface_bend", "fit_to_vertices"):
        original = getattr(S, name)

        def spy(*args, _original=original, _name=name, **kwargs):
            seen.append((_name, kwargs.get("use_kernels", True)))
            return _original(*args, **kwargs)

        monkeypatch.setattr(S, name, spy)
    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, surface_fit_kernels=False))
    run_shot(generated_shot[0], tmp_path / "torch", device=device, frames=(0, 1), config=config)
    assert {n for n, _ in seen} == {"fit_surface_bend", "fit_to_vertices"} and not any(k for _, k in seen), seen
    mine = read_bend_csv(tmp_path / "torch" / "bend.csv")[0]
    ref = read_bend_csv(pipeline_run.out_dir / "bend.csv")[0]
    assert mine["status"] == ref["status"] == "ok"
    for key in ("angle_A_B_deg", "angle_A_C_deg"):
        assert abs(mine[key] - ref[key]) < 0.05, (key, mine[key], ref[key])
