"""Where a steady CUDA frame waits for the GPU, and how busy the GPU is meanwhile, stage by stage.

Runs generated slap seed 0 on CUDA and, over the steady frames (from ``--from``):

1. every host synchronisation, by the stickwarp source line that caused it: torch's
   (``torch.cuda.set_sync_debug_mode``: ``.item()``, ``.tolist()``, boolean indexing, nonzero,
   device-to-host copies) and Warp's (``wp.array.numpy``, ``wp.synchronize*``); a count a frame;
2. torch.profiler (CPU and CUDA activities) over the same frames: each stage's wall time against the
   GPU time of every kernel it ran (torch's and Warp's, CUDA graphs' nodes included), so the
   stage's idle GPU share, and the kernels by GPU time. The profiler's own overhead lengthens the
   wall times (H100, 2026-12-25: the curve stage 64 ms here against 34-43 ms in pipeline.frame).

    python perf/device/sync_sites.py --frames 16 --from 8 > sync.txt
"""
from __future__ import annotations

import argparse
import collections
import sys
import time
import traceback
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def _site() -> str:
    """The innermost stickwarp frame of the current stack (file:line function)."""
    for fr in reversed(traceback.extract_stack()[:-2]):
        if "/stickwarp/" in fr.filename and "/stickwarp/device" not in fr.filename:
            name = fr.filename.split("/stickwarp/", 1)[1]
            return f"{name}:{fr.lineno} {fr.name}"
    return "?"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--from", dest="start", type=int, default=8)
    ap.add_argument("--shot", default="slap")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--root", type=Path, default=Path("/tmp/sync_sites"))
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--device", default="cuda", help="cpu: the Warp syncs only (a dry run of the script)")
    args = ap.parse_args()

    import torch
    import warp as wp

    wp.config.log_level = wp.LOG_ERROR
    import pipeline as PB
    from stage_hooks import wrap_stages
    from stickwarp.pipeline import run_shot
    from stickwarp.pipeline.config import PipelineConfig, RunConfig

    state = {"stage": None}
    syncs: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    wall: dict[str, list[float]] = collections.defaultdict(list)

    def count(kind: str) -> None:
        if state["stage"] is not None:
            syncs[state["stage"]][f"{kind:6s} {_site()}"] += 1

    def showwarning(message, category, filename, lineno, file=None, line=None):
        if "synchroniz" in str(message):
            count("torch")

    warnings.showwarning = showwarning
    warnings.simplefilter("always")
    for owner, attr in ((wp.array, "numpy"), (wp, "synchronize"), (wp, "synchronize_device"), (wp, "synchronize_stream")):
        orig = getattr(owner, attr)

        def wrapped(*a, _orig=orig, **k):
            count("warp")
            return _orig(*a, **k)

        setattr(owner, attr, wrapped)

    prof = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU, torch.profiler.ProfilerActivity.CUDA])
    # the profiler starts with the first steady frame's first stage
    wrap_stages(args.start, wall, state, cuda=torch.cuda.is_available(), record=True, sync_debug=True,
                on_first_steady=prof.__enter__)
    _, shot_dir, _ = PB._generated(args.shot, args.seed, args.frames, args.device, args.root)
    cfg = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False))
    run_shot(shot_dir, args.root / "out", device=args.device, config=cfg)
    prof.__exit__(None, None, None)
    n = max(len(v) for v in wall.values())  # steady frames (a failed frame skips its later stages)
    gpu_name = torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu"
    print(f"# {gpu_name}, {args.shot} seed {args.seed}, steady frames {args.start}..{args.frames - 1} ({n})")
    # GPU time per stage from the trace: kernels inside each stage's record_function range
    events = prof.events()
    ranges = [(e.name[6:], e.time_range.start, e.time_range.end) for e in events if e.name.startswith("stage.")]
    gpu = collections.Counter()
    by_kernel: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    launches = collections.Counter()
    count: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for e in events:
        # the stage ranges themselves come back as device events too: not kernels
        if e.device_type != torch.autograd.DeviceType.CUDA or e.name.startswith("stage."):
            continue
        # the stage's range ends after its closing synchronise: its kernels start inside it
        for name, a, b in ranges:
            if a <= e.time_range.start <= b:
                gpu[name] += e.time_range.elapsed_us()
                by_kernel[name][e.name[:60]] += e.time_range.elapsed_us()
                launches[name] += 1
                count[name][e.name[:60]] += 1
                break
    print("\n## stage: wall ms a frame (median), GPU kernel ms a frame, kernels a frame, host syncs a frame")
    for name in wall:
        w = sorted(wall[name])[len(wall[name]) // 2]
        print(f"{name:9s} wall {w:7.2f}  gpu {gpu[name] / 1e3 / n:7.2f}  kernels {launches[name] / n:7.1f}  "
              f"syncs {sum(syncs[name].values()) / n:6.1f}")
    for name in wall:
        print(f"\n## {name}: syncs a frame by site")
        for site, c in syncs[name].most_common(args.top):
            print(f"  {c / n:6.1f}  {site}")
        print(f"## {name}: kernels by GPU time (ms a frame, launches a frame)")
        for k, us in by_kernel[name].most_common(args.top):
            print(f"  {us / 1e3 / n:7.3f}  {count[name][k] / n:7.1f}  {k}")
        print(f"## {name}: kernels by count (launches a frame, ms a frame)")
        for k, c in count[name].most_common(args.top):
            print(f"  {c / n:7.1f}  {by_kernel[name][k] / 1e3 / n:7.3f}  {k}")


if __name__ == "__main__":
    main()
