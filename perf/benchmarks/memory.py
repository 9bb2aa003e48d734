"""Benchmark of issue 7's memory criterion: host memory flat in the shot length, GPU memory bounded.

    python perf/run.py --device cuda pipeline.memory
    python perf/run.py --device cpu --quick pipeline.memory

``pipeline.memory``: a generated shot of ``base`` frames (100; quick: 12) is run as it is, and as a
long shot of ``long`` frames (2,000; quick: 60) whose frame files are links to the base shot's
frames taken in a loop (forward, then backward, so the stick moves smoothly and tracking holds at
the turns). Each run is its own process, so each peak resident set size (``ru_maxrss``) is that
run's alone. The criterion: the long shot's peak within 10% of the base shot's, and on CUDA the
standard shot within 2 GiB of GPU memory (torch's and Warp's allocator peaks). The figure reported
is the ratio of the peaks; the per-run figures come with it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

try:
    from harness import Context, Value, benchmark
except ImportError:  # run as a script (the per-run child process)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from harness import Context, Value, benchmark


def looped_shot(base: Path, out: Path, frames: int) -> Path:
    """Writes a shot folder of ``frames`` frames whose frame files link to ``base``'s, ping-pong.

    Args:
        base: a shot folder with image folders ``left/``, ``right/`` and optionally ``clouds/``.
        out: the new shot folder (created).
        frames: its frame count.

    Returns:
        ``out``.
    """
    acq = json.loads((base / "acquisition.json").read_text())
    out.mkdir(parents=True)
    for name in ("left", "right", "clouds"):
        folder = acq.get(name)
        if folder is None:
            continue
        src = base / folder
        files = sorted(p for p in src.iterdir() if p.is_file())
        if not files:
            raise ValueError(f"{src}: no frame files to loop")
        n = len(files)
        period = max(2 * n - 2, 1)
        (out / folder).mkdir()
        for i in range(frames):
            k = i % period
            j = k if k < n else period - k
            os.symlink(files[j].resolve(), out / folder / f"{i:06d}{files[j].suffix}")
    for p in base.iterdir():  # acquisition.json, cameras, template: copied (a link could resolve to base/)
        if p.is_file():
            shutil.copyfile(p, out / p.name)
    return out


def _one_run(shot: Path, out: Path, device: str) -> dict:
    from pipeline import timed_run

    return timed_run(shot, out, device)


@benchmark("pipeline.memory")
def bench_memory(ctx: Context) -> Value:
    from stickwarp.synth import generate_shot

    base_frames, long_frames = (12, 60) if ctx.quick else (100, 2000)
    with tempfile.TemporaryDirectory(prefix="stickwarp-mem-") as tmp:
        base = Path(tmp) / "slap-seed0"
        generate_shot(base, shot="slap", seed=0, frames=base_frames, device=ctx.device)
        long = looped_shot(base, Path(tmp) / "slap-long", long_frames)
        figures = {}
        for label, shot in (("base", base), ("long", long)):
            # a fresh process per run: ru_maxrss is a process's lifetime peak
            proc = subprocess.run(
                [sys.executable, __file__, "_one", str(shot), str(Path(tmp) / f"out-{label}"), ctx.device],
                capture_output=True, text=True, check=False,
            )
            if proc.returncode != 0:
                raise RuntimeError(f"pipeline.memory: the {label} run failed:\n{proc.stderr[-3000:]}")
            figures[label] = json.loads(proc.stdout.strip().splitlines()[-1])
    ratio = figures["long"]["host_peak_rss_mib"] / figures["base"]["host_peak_rss_mib"]
    extra = {
        "frames": {"base": base_frames, "long": long_frames},
        "host_peak_rss_mib": {k: v["host_peak_rss_mib"] for k, v in figures.items()},
        "host_rss_mib_first_last": {k: v["host_rss_mib_first_last"] for k, v in figures.items()},
        "frames_ok": {k: v["frames_ok"] for k, v in figures.items()},
        "steady_ms_per_frame": {k: round(v["steady_ms_per_frame"], 3) for k, v in figures.items()},
        "target": "long/base host peak <= 1.10; GPU peak <= 2048 MiB",
    }
    for key in ("gpu_peak_mib_torch", "gpu_peak_mib_warp", "gpu_used_mib_now"):
        if key in figures["long"]:
            extra[key] = {k: v.get(key) for k, v in figures.items()}
    return Value(value=round(ratio, 4), unit="long/base host peak RSS",
                 size=f"slap shot, {base_frames} frames vs {long_frames} looped frames", extra=extra)


def _batch_run(shots: list[Path], out: Path, device: str) -> dict:
    """``run_batch`` over ``shots`` in this process: resident memory (and on CUDA the allocators'
    live bytes) after each shot."""
    import torch
    from pipeline import _rss_mib

    from stickwarp.pipeline import PipelineConfig, RunConfig
    from stickwarp.pipeline.batch import run_batch

    rss, torch_mib, warp_mib = [], [], []

    def on_shot(rec) -> None:
        rss.append(round(_rss_mib(), 1))
        if device.startswith("cuda"):
            import warp as wp

            torch.cuda.synchronize(device)
            # each allocator's live bytes apart: which one holds what a shot left behind
            torch_mib.append(torch.cuda.memory_allocated(device) / 2**20)
            warp_mib.append(wp.get_mempool_used_mem_current(device) / 2**20)
        if rec.status != "ok":
            raise RuntimeError(f"pipeline.memory.batch: shot {rec.shot} failed: {rec.message}")

    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False))
    run_batch(shots, out, config=config, device=device, on_shot=on_shot)
    if not torch_mib:
        return {"rss_mib_after_shot": rss, "gpu_live_mib_after_shot": None}
    return {"rss_mib_after_shot": rss,
            "gpu_live_mib_after_shot": [round(t + w, 1) for t, w in zip(torch_mib, warp_mib)],
            "gpu_torch_mib_after_shot": [round(t, 1) for t in torch_mib],
            "gpu_warp_mib_after_shot": [round(w, 1) for w in warp_mib]}


@benchmark("pipeline.memory.batch")
def bench_memory_batch(ctx: Context) -> Value:
    """A batch's memory is flat in its shot count: one process runs the same generated shot as
    ``shots`` separate shots (each builds and drops its own pipeline); the figure is the resident
    memory after the last shot over that after the first (before run_shot freed its pipeline's
    reference cycles, a 10-shot batch on the 2-core CPU grew 0.8 -> 2.8 GB)."""
    from stickwarp.synth import generate_shot

    shots, frames = (4, 6) if ctx.quick else (8, 20)
    with tempfile.TemporaryDirectory(prefix="stickwarp-membatch-") as tmp:
        base = Path(tmp) / "slap-seed0"
        generate_shot(base, shot="slap", seed=0, frames=frames, device=ctx.device)
        copies = []
        for k in range(shots):
            copies.append(Path(tmp) / "shots" / f"shot{k:02d}")
            shutil.copytree(base, copies[-1])
        proc = subprocess.run([sys.executable, __file__, "_batch", str(Path(tmp) / "out"), ctx.device, *map(str, copies)],
                              capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"pipeline.memory.batch: the batch failed:\n{proc.stderr[-3000:]}")
        figures = json.loads(proc.stdout.strip().splitlines()[-1])
    rss = figures["rss_mib_after_shot"]
    extra = {"shots": shots, "frames_a_shot": frames, **figures, "target": "last/first <= 1.10"}
    gpu = figures.get("gpu_live_mib_after_shot")
    if gpu:
        extra["gpu_last_over_first"] = round(gpu[-1] / gpu[0], 4) if gpu[0] else None
    return Value(value=round(rss[-1] / rss[0], 4), unit="resident memory after the last shot / after the first",
                 size=f"{shots} copies of a {frames}-frame generated slap shot in one batch", extra=extra)


if __name__ == "__main__" and len(sys.argv) >= 4 and sys.argv[1] == "_batch":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    print(json.dumps(_batch_run([Path(p) for p in sys.argv[4:]], Path(sys.argv[2]), sys.argv[3])))

if __name__ == "__main__" and len(sys.argv) == 5 and sys.argv[1] == "_one":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    print(json.dumps(_one_run(Path(sys.argv[2]), Path(sys.argv[3]), sys.argv[4])))
