"""``stickwarp batch``: many shots in one process; a broken shot is recorded and the rest go on."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest

from stickwarp.cli.main import main


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_batch_runs_each_shot_records_the_broken_one_and_matches_run(generated_shot, pipeline_run, tmp_path, device,
                                                                     assert_same_rows):
    shot_dir, _ = generated_shot
    shots = tmp_path / "shots"
    shutil.copytree(shot_dir, shots / "a-good")
    shutil.copytree(shot_dir, shots / "b-broken")
    (shots / "b-broken" / "cameras.json").unlink()
    out = tmp_path / "out"

    code = main(["batch", str(shots), "--out", str(out), "--device", device, "--frames", "0:2", "-q"])
    assert code == 3  # some shot failed

    rows = _rows(out / "batch.csv")
    assert [r["shot"] for r in rows] == ["a-good", "b-broken"]
    good, broken = rows
    assert (good["status"], good["frames"]) == ("ok", "2")
    assert broken["status"] == "failed" and "cameras.json" in broken["message"]
    doc = json.loads((out / "batch.json").read_text())
    assert (doc["shots"], doc["shots_done"], doc["shots_failed"]) == (2, 2, 1)

    # the batch's result for a shot is the single run's: same inputs, same device, same numbers
    mine = _rows(out / "a-good" / "bend.csv")
    single = _rows(pipeline_run.out_dir / "bend.csv")[:2]
    assert_same_rows(mine, single)

    # resume: the finished shot is kept as it is
    before = (out / "a-good" / "bend.csv").read_bytes()
    code = main(["batch", str(shots / "a-good"), "--out", str(out), "--device", device, "--frames", "0:2", "--resume", "-q"])
    assert code == 0
    assert (out / "a-good" / "bend.csv").read_bytes() == before


def test_batch_names_a_missing_folder(tmp_path, capsys):
    code = main(["batch", str(tmp_path / "nowhere"), "--out", str(tmp_path / "out")])
    assert code == 2
    assert "nowhere" in capsys.readouterr().err


def test_batch_unique_names_for_same_named_shots(tmp_path):
    from stickwarp.pipeline.batch import _unique_names

    assert _unique_names([tmp_path / "x" / "s", tmp_path / "y" / "s", tmp_path / "s2"]) == ["s", "s-2", "s2"]


@pytest.mark.parametrize("bad", ["empty"])
def test_batch_folder_without_shots(tmp_path, bad):
    from stickwarp.io import ShotFormatError
    from stickwarp.pipeline.batch import find_shots

    (tmp_path / bad).mkdir()
    with pytest.raises(ShotFormatError, match="acquisition.json"):
        find_shots([tmp_path / bad])


def test_a_finished_shot_frees_its_pipeline(generated_shot, tmp_path, device, monkeypatch):
    """A batch's memory stays flat: when ``run_shot`` returns, the shot's pipeline (its solvers and
    buffers, in reference cycles) is gone, with Python's automatic collection off (it comes rarely:
    a 10-shot batch grew 0.8 -> 2.8 GB before run_shot collected)."""
    import gc
    import weakref

    import stickwarp.pipeline.stages as stages
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot

    built = []
    init = stages.Pipeline.__init__

    def tracked(self, *a, **k):
        init(self, *a, **k)
        built.append(weakref.ref(self))

    monkeypatch.setattr(stages.Pipeline, "__init__", tracked)
    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False))
    enabled = gc.isenabled()
    gc.disable()
    try:
        run_shot(generated_shot[0], tmp_path / "out", device=device, frames=(0, 2), config=config)
        assert len(built) == 1 and built[0]() is None, gc.get_referrers(built[0]()) if built and built[0]() else built
        from stickwarp.bendfit import surface

        # the surface fit's plans by template: none outlives its shot
        assert not surface._SURFACE_FIT_PLANS and not surface._VERTEX_FIT_PLANS
    finally:
        if enabled:
            gc.enable()
