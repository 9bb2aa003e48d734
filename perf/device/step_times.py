"""Where a steady frame's time goes inside the align and curve stages: each step's wall time, on any device.

On CUDA the curve stage is host-bound (2,318 kernels a frame of ~7 us on an H100, ``sync_sites.py``).
This wraps the stages' steps (the surface fits, the vertex fit, the refinements, the skeleton and bend
fit reruns, the seen-through count, ...) and times every call, synchronised before and after, over the
steady frames: inclusive times (a step's own calls count in it too) and calls a frame. Launch counts by
the function that makes them are ``perf/benchmarks/pipeline.py ops`` (the CUDA paths forced on any machine).

    python perf/device/step_times.py --device cuda --frames 16 --from 8 > steps.txt

Measured on the 2-core CPU (slap seed 0, frames 6-9, 2026-12-25): the curve stage's two surface fits
239 ms a frame, its three skeleton reruns 172, four bend fits 78, six vertex fits 67, the bent pose's
refinement 55.
"""
from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def _time_steps(state: dict, steps: dict, cuda: bool) -> None:
    """Wraps the align and curve stages' steps so that each call's wall time (synchronised) is kept
    by name, inside a stage only."""
    import torch

    from stickwarp.bendfit import surface, visibility
    from stickwarp.bendfit.stage import BendFitStage
    from stickwarp.pipeline import refine, stages
    from stickwarp.skeleton.stage import SkeletonStage

    def wrap(owner, attr, label):
        orig = getattr(owner, attr)

        def timed(*a, **k):
            if state["stage"] is None:
                return orig(*a, **k)
            if cuda:
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            try:
                return orig(*a, **k)
            finally:
                if cuda:
                    torch.cuda.synchronize()
                steps[f"{state['stage']}: {label}"].append(1e3 * (time.perf_counter() - t0))

        setattr(owner, attr, timed)

    for name in ("fit_surface_bend", "fit_to_vertices", "glove_spread", "slide_search", "profile_starts",
                 "deform_template", "centreline", "scaled_start"):
        wrap(surface, name, f"surface.{name}")
    for name in ("refine_visible", "_within"):
        wrap(refine, name, f"refine.{name}")
    wrap(visibility.SeenThrough, "count_cloud", "SeenThrough.count_cloud")
    wrap(SkeletonStage, "run", "SkeletonStage.run")
    wrap(BendFitStage, "run", "BendFitStage.run")
    for name in ("skin", "_surface_fit", "_bend_search"):
        wrap(stages.Pipeline, name, f"Pipeline.{name}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--from", dest="start", type=int, default=6)
    ap.add_argument("--shot", default="slap")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--root", type=Path, default=Path("/tmp/step_times"))
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()

    import torch
    import warp as wp

    wp.config.log_level = wp.LOG_ERROR
    import pipeline as PB
    from stage_hooks import wrap_stages
    from stickwarp.pipeline import run_shot
    from stickwarp.pipeline.config import PipelineConfig, RunConfig

    cuda = args.device.startswith("cuda")
    state = {"stage": None}
    wall: dict[str, list[float]] = collections.defaultdict(list)
    steps: dict[str, list[float]] = collections.defaultdict(list)
    wrap_stages(args.start, wall, state, cuda=cuda)
    _time_steps(state, steps, cuda)
    _, shot_dir, _ = PB._generated(args.shot, args.seed, args.frames, args.device, args.root)
    cfg = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False))
    run_shot(shot_dir, args.root / "out", device=args.device, config=cfg)
    n = max(1, max(len(v) for v in wall.values()))
    name = torch.cuda.get_device_name() if cuda else "cpu"
    print(f"# {name}, {args.shot} seed {args.seed}, steady frames {args.start}..{args.frames - 1} ({n}); "
          f"every step synchronised (the stages' times include the waits)")
    print("\n## stage: wall ms a frame (median)")
    for stage, v in wall.items():
        print(f"  {sorted(v)[len(v) // 2]:8.2f}  {stage}")
    print("\n## steps: ms a frame (inclusive), calls a frame")
    for k, v in sorted(steps.items(), key=lambda kv: -sum(kv[1])):
        print(f"  {sum(v) / n:8.2f}  {len(v) / n:5.1f}  {k}")


if __name__ == "__main__":
    main()
