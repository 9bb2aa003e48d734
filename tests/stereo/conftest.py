"""A small generated shot (3 frames, with its truth) and its stereo stage, once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

FRAMES = 3


@pytest.fixture(scope="session")
def stereo_shot(tmp_path_factory: pytest.TempPathFactory, device: str) -> tuple[Path, Path]:
    from stickwarp.synth import generate_shot

    root = tmp_path_factory.mktemp("stereo_shot")
    shot_dir, truth_dir = root / "slap-seed0", root / "slap-seed0_truth"
    generate_shot(shot_dir, shot="slap", seed=0, frames=FRAMES, device=device, truth_dir=truth_dir)
    return shot_dir, truth_dir


@pytest.fixture(scope="session")
def stereo_stage(stereo_shot):
    from stickwarp.io import open_shot
    from stickwarp.stereo import StereoStage

    return StereoStage(open_shot(stereo_shot[0]).rig)
