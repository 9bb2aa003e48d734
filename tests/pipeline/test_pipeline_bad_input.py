"""Bad input: each case is a clear message or a failed frame, never a crash or a silent wrong number.

One damaged copy of the session's shot holds most cases, one per frame, and is run once.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from stickwarp.pipeline import PipelineConfig, RunConfig

QUIET = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False))


@pytest.fixture(scope="module")
def damaged_run(generated_shot, tmp_path_factory: pytest.TempPathFactory, device: str):
    from stickwarp.io import read_ply, write_ply
    from stickwarp.pipeline import run_shot

    shot_dir, truth_dir = generated_shot
    bad = tmp_path_factory.mktemp("damaged") / "shot"
    shutil.copytree(shot_dir, bad)
    (bad / "clouds" / "000001.ply").unlink()                    # frame 1: no cloud file (reconstructed)
    png = bad / "left" / "000002.png"
    png.write_bytes(png.read_bytes()[:2000])                   # frame 2: truncated image
    (bad / "clouds" / "000003.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 10\nproperty float x\nend_header\n1 2\n")
    pts, colours = read_ply(bad / "clouds" / "000004.ply")      # frame 4: NaNs in the cloud
    pts = pts.copy()
    pts[::7] = np.nan
    write_ply(bad / "clouds" / "000004.ply", pts, colours)
    # frame 5: no stick in view: its points (stick, gloves) taken out of the cloud
    pts, colours = read_ply(bad / "clouds" / "000005.ply")
    labels = np.load(truth_dir / "frames" / "000005.npz")["labels"]
    keep = ~np.isin(labels, (1, 2, 3))
    write_ply(bad / "clouds" / "000005.ply", pts[keep], None if colours is None else colours[keep])
    seen = {}
    result = run_shot(bad, bad.parent / "out", device=device, config=QUIET,
                      on_frame=lambda f: seen.__setitem__(f.index, (f.status, f.detail, dict(f.quality))))
    return bad, bad.parent / "out", result, seen


def test_each_bad_frame_fails_with_its_reason(damaged_run) -> None:
    from stickwarp.io import read_bend_csv

    _, out, result, seen = damaged_run
    rows = {r["frame"]: r for r in read_bend_csv(out / "bend.csv")}
    assert sorted(rows) == list(range(6))
    assert rows[0]["status"] == "ok"
    assert rows[1]["status"] != "no_cloud" and seen[1][2]["stereo_points"] > 10_000  # from its images
    assert rows[2]["status"] == "unreadable_input" and "000002.png" in seen[2][1]
    assert rows[3]["status"] == "unreadable_input" and "000003.ply" in seen[3][1]
    assert rows[5]["status"] != "ok", seen[5]  # no stick: not measured
    for i in (2, 3, 5):
        assert rows[i]["angle_A_B_deg"] is None
    log = (out / "log.txt").read_text()
    assert "frame 2: unreadable_input" in log and "frame 3: unreadable_input" in log


def test_nan_points_are_dropped_and_counted(damaged_run) -> None:
    _, out, _, seen = damaged_run
    status, _, quality = seen[4]
    assert quality["nonfinite_points"] > 1000
    # measured or failed for a reason of the alignment, never a crash (after frames 2-3 failed it needs
    # a global alignment)
    assert status in ("ok", "tracking_lost", "no_stick_points", "alignment_failed", "alignment_unsure",
                      "alignment_ambiguous", "alignment_jump"), status


def test_template_in_millimetres_is_a_clear_error(generated_shot, tmp_path: Path, capsys) -> None:
    from stickwarp.cli.main import main
    from stickwarp.io import read_mesh, write_mesh

    shot_dir, _ = generated_shot
    bad = tmp_path / "mm"
    shutil.copytree(shot_dir, bad, ignore=shutil.ignore_patterns("left", "right", "clouds"))
    for sub in ("left", "right", "clouds"):
        (bad / sub).symlink_to(shot_dir / sub)
    v, f = read_mesh(bad / "template.obj")
    write_mesh(bad / "template.obj", v * 1000.0, f)
    code = main(["run", str(bad), "--out", str(tmp_path / "out"), "--device", "cpu", "-q"])
    err = capsys.readouterr().err
    assert code == 2 and "millimetres" in err and "template.obj" in err and "Traceback" not in err


def test_truncated_video_fails_its_missing_frames(generated_shot, tmp_path: Path, device: str) -> None:
    import cv2

    from stickwarp.io import read_bend_csv
    from stickwarp.pipeline import run_shot

    shot_dir, _ = generated_shot
    bad = tmp_path / "video"
    shutil.copytree(shot_dir, bad, ignore=shutil.ignore_patterns("left", "right"))
    for side in ("left", "right"):
        files = sorted((shot_dir / side).glob("*.png"))
        first = cv2.imread(str(files[0]))
        writer = cv2.VideoWriter(str(bad / f"{side}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, first.shape[1::-1])
        for p in files:
            writer.write(cv2.imread(str(p)))
        writer.release()
    data = (bad / "left.avi").read_bytes()
    (bad / "left.avi").write_bytes(data[: len(data) * 2 // 5])  # ~2 of 6 frames left
    acq = json.loads((bad / "acquisition.json").read_text())
    acq.update(left="left.avi", right="right.avi")
    (bad / "acquisition.json").write_text(json.dumps(acq))
    try:
        run_shot(bad, tmp_path / "out", device=device, frames=(1, 6), config=QUIET)
    except Exception as exc:  # only the shot-level error for people is allowed
        from stickwarp.io import ShotFormatError
        from stickwarp.pipeline import ShotFailedError

        assert isinstance(exc, (ShotFormatError, ShotFailedError)), repr(exc)
        assert "left.avi" in str(exc) or "unreadable_input" in str(exc)
        return
    rows = read_bend_csv(tmp_path / "out" / "bend.csv")
    assert [r["frame"] for r in rows] == [1, 2, 3, 4, 5]
    assert any(r["status"] == "unreadable_input" for r in rows)


def test_shot_that_cannot_be_processed_exits_non_zero(generated_shot, tmp_path: Path, capsys) -> None:
    from stickwarp.cli.main import main

    shot_dir, _ = generated_shot
    bad = tmp_path / "noclouds"
    shutil.copytree(shot_dir, bad, ignore=shutil.ignore_patterns("clouds"))
    (bad / "clouds").mkdir()
    # no cloud files and the stereo reconstruction turned off: no frame can be processed
    (tmp_path / "nostereo.json").write_text(json.dumps({"stereo": {"enabled": False}}))
    code = main(["run", str(bad), "--out", str(tmp_path / "out"), "--device", "cpu", "-q", "--frames", "0:2",
                 "--config", str(tmp_path / "nostereo.json")])
    err = capsys.readouterr().err
    assert code == 3 and "no frame" in err and "no_cloud" in err and "Traceback" not in err
