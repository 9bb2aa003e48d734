"""How many device launches a steady frame makes, stage by stage, and from which code: on any device.

On CUDA a steady frame is bound by its launches (the curve stage: 2,318 kernels a frame of ~7 us on
an H100, ``sync_sites.py``), and a launch's count does not depend on the device. So this counts, on
the CPU too, every torch operator (``TorchDispatchMode``: one aten call is one kernel or a few on
CUDA) and every ``wp.launch`` a stage makes, by

- the ``stickwarp/pipeline/stages.py`` line the stage ran it from (which step of the stage), and
- the innermost stickwarp function that made it (which code to fuse);

or, with ``--steps``, the wall time of the align and curve stages' steps instead of torch's operators
(each call synchronised before and after: inclusive times, a step's own calls count in it too).

    python perf/device/launch_sites.py --device cpu --frames 10 --from 6 > launches.txt
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import sys
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def _sites() -> tuple[str, str]:
    """(the stages.py line under the stage method, the innermost stickwarp or kernels function)."""
    stack = traceback.extract_stack()[:-3]
    step, inner = "?", "?"
    for fr in stack:
        if fr.filename.endswith("stickwarp/pipeline/stages.py"):
            step = f"stages.py:{fr.lineno} {fr.name}"
    for fr in reversed(stack):
        if ("/stickwarp/" in fr.filename or "/kernels/" in fr.filename) and "/stickwarp/device" not in fr.filename:
            name = fr.filename.rsplit("/", 2)
            inner = f"{name[-2]}/{name[-1]}:{fr.name}"
            break
    return step, inner


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--from", dest="start", type=int, default=6)
    ap.add_argument("--shot", default="slap")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--root", type=Path, default=Path("/tmp/launch_sites"))
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", action="store_true",
                    help="time the align and curve stages' steps (synchronised) instead of counting torch's operators")
    args = ap.parse_args()

    import torch
    import warp as wp
    from torch.utils._python_dispatch import TorchDispatchMode

    wp.config.log_level = wp.LOG_ERROR
    import pipeline as PB
    from stickwarp.pipeline import run_shot, stages
    from stickwarp.pipeline.config import PipelineConfig, RunConfig

    state = {"stage": None}
    by_step: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    by_inner: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    by_op: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    totals: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    wall: dict[str, list[float]] = collections.defaultdict(list)
    # metadata-only operators launch nothing
    free = {"view", "_unsafe_view", "reshape", "expand", "t", "transpose", "permute", "select", "slice",
            "unsqueeze", "squeeze", "as_strided", "alias", "detach", "unbind", "split", "split_with_sizes",
            "chunk", "narrow", "diagonal", "lift_fresh", "_reshape_alias", "empty", "empty_like",
            "empty_strided", "new_empty", "new_empty_strided", "is_nonzero", "item", "_local_scalar_dense",
            "set_", "resize_"}

    def count(kind: str, name: str) -> None:
        stage = state["stage"]
        if stage is None:
            return
        step, inner = _sites()
        totals[stage][kind] += 1
        by_step[stage][step] += 1
        by_inner[stage][f"{kind:5s} {inner}"] += 1
        by_op[stage][f"{kind:5s} {name}"] += 1

    class Counting(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, a=(), k=None):
            name = func.overloadpacket.__name__
            if name not in free:
                count("torch", name)
            return func(*a, **(k or {}))

    launch = wp.launch

    def counted_launch(kernel, *a, **k):
        count("warp", getattr(kernel, "key", str(kernel)))
        return launch(kernel, *a, **k)

    wp.launch = counted_launch
    P = stages.Pipeline
    pinit = P.__init__

    def new_init(self, *a, **k):
        pinit(self, *a, **k)
        out = []
        for name, fn in self.stages:
            def w(frame, name=name, fn=fn):
                if frame.index < args.start:
                    return fn(frame)
                if torch.cuda.is_available() and args.device.startswith("cuda"):
                    torch.cuda.synchronize()
                state["stage"] = name
                t0 = time.perf_counter()
                try:
                    with contextlib.nullcontext() if args.steps else Counting():
                        return fn(frame)
                finally:
                    state["stage"] = None
                    wall[name].append(1e3 * (time.perf_counter() - t0))
            out.append((name, w))
        self.stages = out

    P.__init__ = new_init
    steps: dict[str, list[float]] = collections.defaultdict(list)
    if args.steps:
        _time_steps(state, steps, args.device)
    _, shot_dir, _ = PB._generated(args.shot, args.seed, args.frames, args.device, args.root)
    cfg = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False))
    run_shot(shot_dir, args.root / "out", device=args.device, config=cfg)
    n = max(1, max(len(v) for v in wall.values()))
    print(f"# launches a frame, {args.shot} seed {args.seed}, device {args.device}, steady frames "
          f"{args.start}..{args.frames - 1} ({n}); counting slows the wall times")
    print("\n## stage: torch operators, warp launches, all (a frame); wall ms (median)")
    for name in wall:
        t = totals[name]
        w = sorted(wall[name])[len(wall[name]) // 2]
        print(f"{name:9s} torch {t['torch'] / n:7.1f}  warp {t['warp'] / n:7.1f}  all {sum(t.values()) / n:7.1f}  "
              f"wall {w:8.2f}")
    for name in wall:
        print(f"\n## {name}: by the stages.py line")
        for k, c in by_step[name].most_common(args.top):
            print(f"  {c / n:7.1f}  {k}")
        print(f"## {name}: by the innermost function")
        for k, c in by_inner[name].most_common(args.top):
            print(f"  {c / n:7.1f}  {k}")
        print(f"## {name}: by operator or kernel")
        for k, c in by_op[name].most_common(args.top):
            print(f"  {c / n:7.1f}  {k}")
    if steps:
        print("\n## steps: ms a frame (inclusive), calls a frame")
        for k, v in sorted(steps.items(), key=lambda kv: -sum(kv[1])):
            print(f"  {sum(v) / n:8.2f}  {len(v) / n:5.1f}  {k}")


def _time_steps(state: dict, steps: dict, device: str) -> None:
    """Wraps the steps of the align and curve stages so each call's wall time (synchronised) is kept
    by name."""
    import torch

    from stickwarp.bendfit import surface, visibility
    from stickwarp.bendfit.stage import BendFitStage
    from stickwarp.pipeline import refine, stages
    from stickwarp.skeleton.stage import SkeletonStage

    cuda = device.startswith("cuda")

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
    wrap(stages.Pipeline, "skin", "Pipeline.skin")
    wrap(stages.Pipeline, "_surface_fit", "Pipeline._surface_fit")
    wrap(stages.Pipeline, "_bend_search", "Pipeline._bend_search")


if __name__ == "__main__":
    main()
