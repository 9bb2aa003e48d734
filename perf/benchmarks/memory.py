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


if __name__ == "__main__" and len(sys.argv) == 5 and sys.argv[1] == "_one":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    print(json.dumps(_one_run(Path(sys.argv[2]), Path(sys.argv[3]), sys.argv[4])))
