"""One small generated shot per test session, run through the whole pipeline once.

Everything slow happens here, once: generating a 6-frame slap shot (with its truth) and running
``run_shot`` on it with every output on; the tests then read what was written.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

FRAMES = 6


@dataclasses.dataclass
class PipelineRun:
    shot_dir: Path
    truth_dir: Path
    out_dir: Path
    result: object
    frames: list  # per finished frame: (index, status, quality dict, stage_ms dict, data keys)


@pytest.fixture(scope="session")
def generated_shot(tmp_path_factory: pytest.TempPathFactory, device: str) -> tuple[Path, Path]:
    from stickwarp.synth import generate_shot

    root = tmp_path_factory.mktemp("pipeline_shot")
    shot_dir, truth_dir = root / "slap-seed0", root / "slap-seed0_truth"
    generate_shot(shot_dir, shot="slap", seed=0, frames=FRAMES, device=device, truth_dir=truth_dir)
    return shot_dir, truth_dir


@pytest.fixture(scope="session")
def pipeline_run(generated_shot: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory, device: str) -> PipelineRun:
    from stickwarp.pipeline import run_shot

    shot_dir, truth_dir = generated_shot
    out = tmp_path_factory.mktemp("pipeline_out") / "run"
    seen = []

    def on_frame(frame) -> None:
        seen.append((frame.index, frame.status, dict(frame.quality), dict(frame.stage_ms), sorted(frame.data)))

    result = run_shot(shot_dir, out, device=device, on_frame=on_frame)
    return PipelineRun(shot_dir, truth_dir, out, result, seen)


def same_results(a: list, b: list) -> bool:
    """Two runs' ``bend.csv`` rows (text lines, or dicts of strings) are the same: equal, on the CPU
    and on CUDA. (CUDA's float atomics summed in another order each run until session 20, and the
    fits carried the difference on: H200, 2026-12-21, 1e-5 deg on frame 0, 0.046 deg on frame 1.
    Since c8633fd every sum that reaches the results is ordered: two CUDA runs give identical rows,
    perf/device/determinism_check.py, and this suite ran on an H100 with it exact, 2026-12-25.)"""
    return list(a) == list(b)


@pytest.fixture
def assert_same_rows():
    """``assert_same_rows(a, b)``: :func:`same_results`, with both runs' rows in the failure."""
    def check(a: list, b: list) -> None:
        assert same_results(a, b), (a, b)

    return check
