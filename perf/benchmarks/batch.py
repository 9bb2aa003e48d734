"""Benchmark of the high-throughput use: ``stickwarp batch`` over several generated shots.

    python perf/run.py --device cuda batch.shots_per_hour
    python perf/run.py --device cpu --quick batch.shots_per_hour

``batch.shots_per_hour``: four generated shots (slap and wrist, two seeds each; 120 frames each,
about the length of a real shot at 275 fps; quick: two shots of 8 frames) run by
:func:`stickwarp.pipeline.batch.run_batch` in this process, views off. The figure is shots per
hour of the batch's wall time, every shot's start-up (template tet mesh, solver set-up) included;
generating the shots is not timed. No peer: the thesis's pipeline took ~100 s per frame, i.e.
about 0.3 shots of 120 frames per hour.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

try:
    from harness import Context, Value, benchmark
except ImportError:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from harness import Context, Value, benchmark

THESIS_SECONDS_PER_FRAME = 100.0


@benchmark("batch.shots_per_hour")
def bench_batch(ctx: Context) -> Value:
    from stickwarp.pipeline import PipelineConfig, RunConfig
    from stickwarp.pipeline.batch import run_batch
    from stickwarp.synth import generate_shot

    kinds = [("slap", 0), ("wrist", 0)] if ctx.quick else [("slap", 0), ("wrist", 0), ("slap", 1), ("wrist", 1)]
    frames = 8 if ctx.quick else 120
    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, write_stage_data=False))
    with tempfile.TemporaryDirectory(prefix="stickwarp-batch-") as tmp:
        shots = Path(tmp) / "shots"
        for kind, seed in kinds:
            generate_shot(shots / f"{kind}-seed{seed}", shot=kind, seed=seed, frames=frames, device=ctx.device,
                          truth_dir=Path(tmp) / "truth" / f"{kind}-seed{seed}")
        result = run_batch([shots], Path(tmp) / "out", config=config, device=ctx.device)
    if result.failed:
        raise RuntimeError(f"batch.shots_per_hour: shot(s) failed: {[(s.shot, s.message) for s in result.failed]}")
    thesis = 3600.0 / (THESIS_SECONDS_PER_FRAME * frames)
    return Value(value=round(result.shots_per_hour, 2), unit="shots/hour",
                 size=f"{len(kinds)} generated shots x {frames} frames, 672x608 stereo, ~100k points",
                 extra={"wall_s": round(result.wall_s, 2),
                        "shot_wall_s": {s.shot: round(s.wall_s, 2) for s in result.shots},
                        "frames_ok": {s.shot: f"{s.frames_ok}/{s.frames}" for s in result.shots},
                        "thesis_shots_per_hour": round(thesis, 3),
                        "speedup_vs_thesis": round(result.shots_per_hour / thesis, 1)})
