"""The frame loop reconstructs the frames whose cloud file is missing (acquisition-format.md, ``clouds``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

VIEWS_OFF = {"plot": False, "overlay_video": False, "recording": False, "write_stage_data": False}


def _copy(shot_dir: Path, dst: Path) -> Path:
    shutil.copytree(shot_dir, dst)
    return dst


def _run(shot: Path, out: Path, table: dict, device: str):
    from stickwarp.pipeline import ShotFailedError, run_shot
    from stickwarp.pipeline.config import config_from_dict

    seen = []
    config = config_from_dict(table, source="test")
    try:
        result = run_shot(shot, out, config=config, device=device,
                          on_frame=lambda f: seen.append((f.index, f.status, f.detail, dict(f.quality))))
    except ShotFailedError as exc:  # no frame ok: still a report, not a crash
        result = exc
    return result, seen


def test_shot_without_clouds_is_reconstructed(stereo_shot, tmp_path: Path, device: str) -> None:
    from stickwarp.io import read_bend_csv

    shot = _copy(stereo_shot[0], tmp_path / "shot")
    shutil.rmtree(shot / "clouds")
    acq = json.loads((shot / "acquisition.json").read_text())
    del acq["clouds"]
    (shot / "acquisition.json").write_text(json.dumps(acq))

    result, seen = _run(shot, tmp_path / "out", {"run": VIEWS_OFF}, device)
    rows = read_bend_csv(tmp_path / "out" / "bend.csv")
    assert [r["frame"] for r in rows] == [0, 1, 2]
    for index, status, detail, quality in seen:
        # every frame's cloud was reconstructed; a frame fails, if at all, in a later stage with its reason
        assert quality["stereo_points"] == 100_000 and quality["stereo_ms"] > 0
        assert status != "no_cloud"
        assert status == "ok" or detail, (index, status)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["frames_reconstructed"] == 3 and summary["stereo_ms_per_frame"] > 0
    # (whether the first frames' global alignment succeeds on 3 frames is the alignment's business:
    # frames ok on the generated shot are measured by perf/benchmarks/pipeline.py accuracy)
    assert summary["frames_ok"] == sum(s == "ok" for _, s, _, _ in seen)
    config = json.loads((tmp_path / "out" / "config.json").read_text())
    assert config["stereo"]["enabled"] is True


def test_stereo_off_reports_no_cloud(stereo_shot, tmp_path: Path, device: str) -> None:
    """With ``stereo.enabled = false`` a frame whose file is missing fails ``no_cloud``; the others run."""
    from stickwarp.io import read_bend_csv

    shot = _copy(stereo_shot[0], tmp_path / "shot")
    (shot / "clouds" / "000001.ply").unlink()
    result, seen = _run(shot, tmp_path / "out", {"run": VIEWS_OFF, "stereo": {"enabled": False}}, device)
    statuses = {i: s for i, s, _, _ in seen}
    assert statuses[1] == "no_cloud"
    assert "stereo.enabled = false" in next(d for i, _, d, _ in seen if i == 1)
    assert statuses[0] != "no_cloud" and statuses[2] != "no_cloud"
    assert all("stereo_points" not in q for *_, q in seen)
    rows = read_bend_csv(tmp_path / "out" / "bend.csv")
    assert [r["status"] for r in rows][1] == "no_cloud"
    assert "frame 1: no_cloud" in (tmp_path / "out" / "log.txt").read_text()
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["frames_reconstructed"] == 0


def test_too_few_points_fail_the_frame(stereo_shot, tmp_path: Path, device: str) -> None:
    """A reconstruction under ``stereo.min_points`` fails its frame ``no_cloud`` with the count."""
    shot = _copy(stereo_shot[0], tmp_path / "shot")
    shutil.rmtree(shot / "clouds")
    result, seen = _run(shot, tmp_path / "out", {"run": VIEWS_OFF, "stereo": {"min_points": 10_000_000}}, device)
    from stickwarp.pipeline import ShotFailedError

    assert isinstance(result, ShotFailedError) and "no_cloud (3)" in str(result)
    for _, status, detail, quality in seen:
        assert status == "no_cloud" and "matched only" in detail and "stereo.min_points = 10000000" in detail
        assert quality["stereo_points"] > 0


def test_a_rig_that_cannot_be_rectified_fails_frames_not_the_run(stereo_shot, tmp_path: Path, device: str) -> None:
    shot = _copy(stereo_shot[0], tmp_path / "shot")
    shutil.rmtree(shot / "clouds")
    cams = json.loads((shot / "cameras.json").read_text())
    cams["right"] = cams["left"]  # no baseline
    (shot / "cameras.json").write_text(json.dumps(cams))
    result, seen = _run(shot, tmp_path / "out", {"run": VIEWS_OFF}, device)
    assert len(seen) == 3
    for _, status, detail, _ in seen:
        assert status == "no_cloud" and "baseline" in detail
