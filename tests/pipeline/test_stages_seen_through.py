"""The surface fit's starts compared with the points seen through them (``run.surface_fit_seen_through_weight``)."""

from __future__ import annotations

import numpy as np


def test_the_start_of_lowest_cost_plus_seen_through_points_wins(generated_shot, tmp_path, device):
    """With the weight on, each frame's surface fit is the start whose robust cost plus weight times
    its seen-through count is lowest, and the counts are those of :class:`SeenThrough` on the
    frame's whole cloud; with it off (weight 0) no count is made."""
    import torch

    from stickwarp.bendfit.visibility import SeenThrough
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    shot_dir, _ = generated_shot
    weight = 3.0
    checked = []

    def on_frame(f):
        fits = f.data.get("surface_fits")
        if f.status != "ok" or not fits or len(fits) < 2:
            return
        seen = f.data["surface_seen_through"].cpu().numpy()
        ref = SeenThrough(torch.as_tensor(f.data["surface_fit_inputs"]["kwargs"]["faces"]), fits[0].vertices.shape[0],
                          f.points.device).count(f.points, [x.vertices for x in fits],
                                                 f.data["surface_fit_inputs"]["viewpoint"], margin_m=0.02)
        assert seen.tolist() == ref.cpu().tolist()
        total = np.array([float(x.cost) for x in fits]) + weight * seen
        assert f.quality["surface_start"] == float(np.argmin(total))
        checked.append(f.index)

    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False,
                                          surface_fit_seen_through_weight=weight,
                                          surface_fit_glove_weight_per_mm=0.0))  # (test_pipeline_run's glove test)
    run_shot(shot_dir, tmp_path / "on", device=device, frames=(0, 3), config=config, on_frame=on_frame)
    assert checked

    counted = []
    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False,
                                          surface_fit_seen_through_weight=0.0))
    run_shot(shot_dir, tmp_path / "off", device=device, frames=(0, 2), config=config,
             on_frame=lambda f: counted.append("surface_seen_through" in f.data))
    assert counted and not any(counted)


def test_the_seen_slides_move_the_surface_along_its_shaft(generated_shot, tmp_path, device):
    """``run.surface_fit_seen_slide_m`` and ``run.align_seen_slide_m``: each frame reports the count
    and the slide; a slid surface fit is the chosen fit moved along its butt's axis (bend unchanged),
    and each slide is a multiple of the step within the reach."""
    import torch

    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    shot_dir, _ = generated_shot
    rows = []

    def on_frame(f):
        if f.status != "ok":
            return
        fits = f.data.get("surface_fits") or []
        rows.append((dict(f.quality), fits[-1] if fits else None, fits[int(f.quality.get("surface_start", 0))]
                     if fits else None))

    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False,
                                          surface_fit_seen_slide_m=0.04, align_seen_slide_m=0.04,
                                          surface_fit_seen_slide_min_drop=1))
    run_shot(shot_dir, tmp_path / "slides", device=device, frames=(0, 3), config=config, on_frame=on_frame)
    assert rows
    for q, last, chosen in rows:
        for key in ("align_seen_slide_m", "surface_seen_slide_m"):
            if key in q:
                steps = q[key] / 0.005
                assert abs(q[key]) <= 0.04 + 1e-12 and abs(steps - round(steps)) < 1e-6
        assert "align_seen_slide_m" in q and "surface_seen_through" in q
        slide = q.get("surface_seen_slide_m", 0.0)
        if slide and last is not chosen:
            axis = chosen.rotation[:, 2]
            assert torch.allclose(last.vertices, chosen.vertices + slide * axis)
            assert torch.equal(last.bend, chosen.bend)


def test_the_output_slide_moves_the_results_and_nothing_else(generated_shot, tmp_path, device):
    """``run.output_seen_slide_m``: the same frames, angles and tracking as without it; each frame's
    written surface, markers and pose moved by one translation of its reported slide's length."""
    from stickwarp.io import read_bend_csv
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    shot_dir, _ = generated_shot
    runs = {}
    for reach in (0.0, 0.04):
        quality = {}
        config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False,
                                              output_seen_slide_m=reach, surface_fit_seen_slide_min_drop=1,
                                              # the frames this test was written on (the cost's pick)
                                              surface_fit_glove_weight_per_mm=0.0))
        out = tmp_path / f"reach{reach}"
        run_shot(shot_dir, out, device=device, frames=(0, 3), config=config,
                 on_frame=lambda f, q=quality: q.__setitem__(f.index, dict(f.quality)))
        runs[reach] = (out, quality)
    (off, q0), (on, q1) = runs[0.0], runs[0.04]
    rows0, rows1 = read_bend_csv(off / "bend.csv"), read_bend_csv(on / "bend.csv")
    assert [(r["status"], r["angle_A_C_deg"]) for r in rows0] == [(r["status"], r["angle_A_C_deg"]) for r in rows1]
    moved = 0
    for r in rows1:
        if r["status"] != "ok":
            continue
        f = r["frame"]
        slide = q1[f]["output_seen_slide_m"]
        assert "output_seen_slide_m" not in q0[f]
        with np.load(off / "frames" / f"{f:06d}.npz") as a, np.load(on / "frames" / f"{f:06d}.npz") as b:
            # one translation of the slide's length (along the tracked pose's axis, which is not
            # written: the written pose is the butt's frame, ``run.pose_butt_section_m``)
            shift = (b["surface_vertices"].astype(np.float64) - a["surface_vertices"]).mean(0)
            assert abs(np.linalg.norm(shift) - abs(slide)) < 2e-6
            assert np.allclose(b["surface_vertices"], a["surface_vertices"] + shift, atol=2e-6)
            assert np.allclose(b["markers"], a["markers"] + shift, atol=2e-6)
            assert np.allclose(b["pose"][:3, 3], a["pose"][:3, 3] + shift) and np.array_equal(b["pose"][:3, :3], a["pose"][:3, :3])
        moved += slide != 0.0
    # the generated frames' tracking slides by millimetres: some frame moves
    assert moved, [(r["frame"], r["status"], q1[r["frame"]].get("output_seen_slide_m")) for r in rows1]


def test_the_written_pose_is_the_butt_frame_of_the_written_surface(generated_shot, tmp_path, device):
    """``run.pose_butt_section_m``: each ok frame's written pose takes the rest surface's butt
    section onto the written surface's (the rigid fit of one onto the other is the identity), the
    bend angles are those of the tracked pose (the written pose moves nothing), and with
    ``run.track_butt_based`` the tracking's own pose is the butt's frame too."""
    from stickwarp.io import open_shot, read_bend_csv
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot
    from stickwarp.pipeline.diagnose import _kabsch
    from stickwarp.pipeline.loop import load_template

    shot_dir, _ = generated_shot
    rest = np.asarray(load_template(open_shot(shot_dir), "medium").surface_vertices, dtype=np.float64)
    butt = rest[:, 2] < 0.3
    outs = {}
    for name, section, based in (("tracked", None, False), ("butt", 0.3, False), ("based", 0.3, True)):
        config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, output_seen_slide_m=0.0,
                                              pose_butt_section_m=section, track_butt_based=based))
        run_shot(shot_dir, tmp_path / name, device=device, frames=(0, 3), config=config)
        outs[name] = tmp_path / name
    rows = {k: read_bend_csv(v / "bend.csv") for k, v in outs.items()}
    assert [(r["status"], r["angle_A_C_deg"]) for r in rows["tracked"]] == \
        [(r["status"], r["angle_A_C_deg"]) for r in rows["butt"]]
    for name in ("tracked", "butt", "based"):
        turns = []
        for r in rows[name]:
            if r["status"] != "ok":
                continue
            with np.load(outs[name] / "frames" / f"{r['frame']:06d}.npz") as z:
                pose, surface = z["pose"], z["surface_vertices"].astype(np.float64)
            local = (surface - pose[:3, 3]) @ pose[:3, :3]
            R, ca, cb = _kabsch(rest[butt], local[butt])
            turns.append((np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))),
                          np.linalg.norm(cb - ca @ R.T)))
        assert turns
        if name != "tracked":
            assert max(t for t, _ in turns) < 0.01 and max(d for _, d in turns) < 1e-4, (name, turns)
        else:  # the tracked pose is not the butt's frame: what the others' check would catch
            assert max(t for t, _ in turns) > 0.05, turns


def test_the_shaft_axis_of_a_circular_arc_is_its_chord():
    """``run.output_slide_axis = "shaft"``: for a circular arc (symmetric about its middle) the
    principal direction of the tangents is the chord's, oriented from the first point."""
    import math

    import torch

    from stickwarp.pipeline.stages import Pipeline

    theta = torch.linspace(-0.3, 0.3, 129, dtype=torch.float64)
    arc = torch.stack([torch.sin(theta), 1.0 - torch.cos(theta), torch.zeros_like(theta)], 1) * 1.5
    tilt = torch.tensor([[math.cos(0.4), 0.0, math.sin(0.4)], [0.0, 1.0, 0.0], [-math.sin(0.4), 0.0, math.cos(0.4)]],
                        dtype=torch.float64)
    curve = arc @ tilt.T
    chord = (curve[-1] - curve[0]) / (curve[-1] - curve[0]).norm()
    axis = Pipeline._shaft_axis(curve.float())
    assert float(axis @ chord) > 1.0 - 1e-6
    assert float(Pipeline._shaft_axis(curve.flip(0)) @ chord) < -1.0 + 1e-6


def test_the_output_roll_moves_the_results_onto_the_fit_and_nothing_else(generated_shot, tmp_path, device):
    """``run.output_fit_roll``: the same frames and angles as without it; each frame whose surface
    fit was used has its written surface and markers moved by one rigid motion, the least-squares
    one onto the chosen fit's surface, unless that turns them more than
    ``run.output_fit_roll_max_deg`` (the output slide off in both runs, so nothing else moves)."""
    from stickwarp.io import read_bend_csv
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot
    from stickwarp.pipeline.diagnose import _kabsch

    shot_dir, _ = generated_shot
    quality, fitted = {}, {}

    def on_frame(f):
        quality[f.index] = dict(f.quality)
        if f.quality.get("surface_fit_used") == 1.0:
            fitted[f.index] = f.data["surface_fits"][int(f.quality.get("surface_start", 0.0))].vertices.double().cpu().numpy()

    for on in (False, True):
        config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, output_fit_roll=on,
                                              output_seen_slide_m=0.0))
        run_shot(shot_dir, tmp_path / str(on), device=device, frames=(0, 3), config=config,
                 on_frame=on_frame if on else None)
    off_rows, on_rows = (read_bend_csv(tmp_path / str(k) / "bend.csv") for k in (False, True))
    assert [(r["status"], r["angle_A_C_deg"]) for r in off_rows] == [(r["status"], r["angle_A_C_deg"]) for r in on_rows]
    moved = 0
    for r in on_rows:
        f = r["frame"]
        if r["status"] != "ok" or f not in fitted:
            continue
        with np.load(tmp_path / "False" / "frames" / f"{f:06d}.npz") as a, \
                np.load(tmp_path / "True" / "frames" / f"{f:06d}.npz") as b:
            sa, sb = a["surface_vertices"].astype(np.float64), b["surface_vertices"].astype(np.float64)
            if "output_fit_roll_skipped_deg" in quality[f]:  # a larger turn than run.output_fit_roll_max_deg
                assert quality[f]["output_fit_roll_skipped_deg"] > 4.0 and np.array_equal(sa, sb)
                continue
            assert "output_fit_roll_deg" in quality[f]
            R, ca, cb = _kabsch(sa, sb)
            assert np.abs((sa - ca) @ R.T + cb - sb).max() < 2e-6  # one rigid motion
            assert np.allclose(b["markers"], (a["markers"] - ca) @ R.T + cb, atol=2e-6)
            R2, c2a, c2b = _kabsch(sb, fitted[f])  # the least-squares one onto the fit: nothing left
            assert np.degrees(np.arccos(np.clip((np.trace(R2) - 1.0) / 2.0, -1.0, 1.0))) < 1e-3
            assert np.linalg.norm(c2b - c2a) < 1e-5
            moved += not np.allclose(sa, sb, atol=1e-5)
    assert moved
