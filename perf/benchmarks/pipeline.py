"""Benchmarks of issue 7: the whole frame loop on generated shots.

    python perf/run.py --device cuda pipeline.frame
    python perf/run.py --device cpu --quick pipeline.frame
    python perf/benchmarks/pipeline.py accuracy --device cpu --shots slap wrist --seeds 0 1 2 --frames 30

``pipeline.frame``: ``stickwarp run`` on a generated standard shot (672x608 stereo, ~100k points
per frame, the template at the FEM's default resolution; 40 frames, quick: 14), views off. The
figure is the median wall time per frame over the ok frames after the motion stage's background
warm-up (steady state), from the loop's own per-frame timestamps;
each stage's share of it, the run's ``seconds_per_frame`` (all frames), the process's peak host
memory and, on CUDA, the peak GPU memory come with it. No peer: the thesis's MATLAB/PCL pipeline
took ~100 s per frame.

``diagnose`` (a command of this file): one generated shot through the pipeline with each stage
compared with the generator's truth (:mod:`stickwarp.pipeline.diagnose`: stick / non-stick points
kept by the motion stage, the aligned template's error and its offset along the shaft / view ray /
across, the proximity pruning's and the skeleton input's stick and non-stick points, skeleton and
curve distance to the true centreline, FEM vertex and marker error, angle error), one row per
frame, ``diagnosis.json`` beside the run::

    python perf/benchmarks/pipeline.py diagnose --shot slap --seed 0 --root /tmp/sw [--config FILE]

``replay`` (a command of this file): other surface-fit settings on the pipeline's own frames, the
tracking held fixed (:func:`stickwarp.pipeline.diagnose.replay_surface_fit`); ``--variants`` is a JSON
object of name -> ``fit_surface_bend`` keyword overrides; prints each variant's angle RMS and bias::

    python perf/benchmarks/pipeline.py replay --shot wrist --seed 3 --root /tmp/sw \
        --variants '{"now": {}, "butt 0.25": {"exclude_below_m": 0.25}}'

``ops`` (a command of this file): the host-side launches a frame inside one stage (torch calls that
may launch a kernel, Warp launches), by the function that makes them; on a CPU run the CUDA defaults'
kernel paths are forced, so a machine without a GPU counts the CUDA path (its curve stage was
host-bound until session 11: its time was its launch count)::

    python perf/benchmarks/pipeline.py ops --shot slap --seed 0 --frames 7 --root /tmp/sw [--stage curve]

``kernels`` (CUDA): the Warp kernels' GPU time a frame inside one stage, by kernel (CUDA graphs off).
On the H100 (session 12) the curve stage's host waited ~55 of its 91 ms at syncs, i.e. on the GPU
time of the kernels it had queued: this says which::

    python perf/benchmarks/pipeline.py kernels --device cuda --shot slap --seed 0 --frames 20 --root /tmp/sw

``accuracy`` (a command of this file, not a timed benchmark): generates shots (slap and wrist,
several seeds, the generator's occlusion and clutter on), runs the pipeline, and prints the
table of :func:`stickwarp.pipeline.evaluate.format_table` against the issue's targets. ``--config FILE``
runs it with a pipeline config (views off), ``--tag NAME`` names the run folders (``ROOT/SHOT-seedN_NAME``)
so that configurations can be compared on the same generated shots.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

try:
    from harness import Context, Value, benchmark
except ImportError:  # run as a script: python perf/benchmarks/pipeline.py accuracy ...
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from harness import Context, Value, benchmark

STAGES = ("motion", "align", "skeleton", "curve", "fem", "measure")


def _quiet_config():
    from stickwarp.pipeline import PipelineConfig, RunConfig

    return PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, write_stage_data=False))


def timed_run(shot_dir: Path, out_dir: Path, device: str, *, steady_from: int = 11, config=None) -> dict:
    """Runs the pipeline and returns per-frame timing figures (ms) and memory peaks."""
    import torch

    from stickwarp.pipeline import run_shot

    stamps: list[tuple[int, float, dict]] = []

    rss: list[float] = []

    failed: list[str] = []

    def on_frame(frame) -> None:
        stamps.append((frame.index, time.perf_counter(), dict(frame.stage_ms), frame.ok))
        rss.append(_rss_mib())
        if not frame.ok:
            failed.append(f"{frame.index}: {frame.status}")

    if device.startswith("cuda"):
        torch.cuda.init()  # in a fresh process the stats call fails otherwise ('Invalid device argument', H200)
        torch.cuda.reset_peak_memory_stats(device)
    result = run_shot(shot_dir, out_dir, device=device, config=config or _quiet_config(), on_frame=on_frame)
    # steady state: ok frames (every stage ran) after the background warm-up; failed frames stop
    # early and would make the loop look fast
    steady = [(b[1] - a[1]) * 1e3 for a, b in zip(stamps, stamps[1:]) if b[0] >= steady_from and b[3]]
    if not steady:
        steady = [(b[1] - a[1]) * 1e3 for a, b in zip(stamps, stamps[1:]) if b[3]]
    ok_stamps = [s for s in stamps if s[3] and s[0] >= steady_from] or [s for s in stamps if s[3]]
    stage = {k: statistics.median([s[2].get(k, 0.0) for s in ok_stamps] or [0.0]) for k in STAGES}
    total = sum(stage.values()) or 1.0
    out = {
        "steady_ms_per_frame": statistics.median(steady) if steady else float("nan"),
        "run_seconds_per_frame": result.seconds_per_frame,
        "stage_median_ms": {k: round(v, 3) for k, v in stage.items()},
        "stage_share": {k: round(v / total, 3) for k, v in stage.items()},
        "frames_ok": f"{result.frames_ok}/{result.frames}",
        "failed_frames": failed,
        "host_peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        # resident memory after the first steady frame and after the last: flat in the frame count
        "host_rss_mib_first_last": [round(rss[min(steady_from, len(rss) - 1)], 1), round(rss[-1], 1)] if rss else None,
    }
    if device.startswith("cuda"):
        import warp as wp

        out["gpu_peak_mib_torch"] = round(torch.cuda.max_memory_allocated(device) / 2**20, 1)
        try:  # Warp allocates from its own pool, not torch's
            out["gpu_peak_mib_warp"] = round(wp.get_mempool_used_mem_high(device) / 2**20, 1)
        except Exception:  # noqa: BLE001 - a figure only
            pass
        free, total = torch.cuda.mem_get_info(device)
        out["gpu_used_mib_now"] = round((total - free) / 2**20, 1)  # the whole process, CUDA context included
    return out


def _rss_mib() -> float:
    """Resident set size now, MiB (Linux /proc; else the peak so far)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


@benchmark("pipeline.frame")
def bench_frame(ctx: Context) -> Value:
    from stickwarp.synth import generate_shot

    frames = 20 if ctx.quick else 40
    with tempfile.TemporaryDirectory(prefix="stickwarp-perf-") as tmp:
        shot = Path(tmp) / "slap-seed0"
        generate_shot(shot, shot="slap", seed=0, frames=frames, device=ctx.device)
        figures = timed_run(shot, Path(tmp) / "out", ctx.device)
    return Value(value=round(figures.pop("steady_ms_per_frame"), 3), unit="ms/frame",
                 size=f"672x608 stereo, ~100k points, {frames} frames (steady state from frame 11)", extra=figures)


def _config_file(config_file: Path | None):
    """The pipeline config of ``config_file`` (JSON/TOML) with the views off, or the quiet defaults."""
    if config_file is None:
        return _quiet_config()
    import dataclasses

    from stickwarp.pipeline.config import load_config

    config = load_config(config_file)
    return dataclasses.replace(config, run=dataclasses.replace(config.run, plot=False, overlay_video=False,
                                                              recording=False, write_stage_data=False))


def accuracy(shots: list[str], seeds: list[int], frames: int, device: str, root: Path,
             config_file: Path | None = None, tag: str = "run", load_profile: str = "cantilever") -> str:
    """Generates, runs and evaluates each (shot, seed); returns the Markdown table."""
    from stickwarp.pipeline.evaluate import TARGETS, evaluate_run, format_table, write_evaluation

    config = _config_file(config_file)

    results, lines = {}, []
    for shot in shots:
        for seed in seeds:
            name, shot_dir, truth_dir = _generated(shot, seed, frames, device, root, load_profile)
            t0 = time.perf_counter()
            out = root / f"{name}_{tag}"
            figures = timed_run(shot_dir, out, device, config=config)
            e = evaluate_run(out, truth_dir)
            write_evaluation(out / "evaluation.json", e)
            results[name] = e
            lines.append(f"{name}: {time.perf_counter() - t0:.0f} s, {figures['run_seconds_per_frame']:.2f} s/frame, "
                         f"stages {figures['stage_median_ms']}, statuses {e.statuses}, rss MiB {figures['host_rss_mib_first_last']}")
            print(lines[-1], file=sys.stderr, flush=True)
    table = format_table(results)
    return table + f"\n\ntargets: {TARGETS}\n" + "\n".join(lines)


def _generated(shot: str, seed: int, frames: int, device: str, root: Path,
               load_profile: str = "cantilever") -> tuple[str, Path, Path]:
    """``(name, shot folder, truth folder)`` of a generated shot under ``root``, generated once
    (``SHOT-seedN``; ``SHOT3p-seedN`` with three-point loading)."""
    from stickwarp.synth import SynthConfig, generate_shot

    name = f"{shot}{'' if load_profile == 'cantilever' else '3p'}-seed{seed}"
    shot_dir, truth_dir = root / name, root / f"{name}_truth"
    truth = truth_dir / "truth.json"
    # a shot generated earlier with another frame count is generated again (a shorter one left the
    # profile's steady frames empty)
    if not truth.is_file() or json.loads(truth.read_text()).get("frames") != frames:
        generate_shot(shot_dir, shot=shot, seed=seed, frames=frames, device=device, truth_dir=truth_dir, overwrite=True,
                      config=SynthConfig(load_profile=load_profile))
    return name, shot_dir, truth_dir


def diagnose(shot: str, seed: int, frames: int, device: str, root: Path, config_file: Path | None = None,
             load_profile: str = "cantilever") -> str:
    """Generates (once) and runs one shot with the per-stage diagnosis against its truth
    (:mod:`stickwarp.pipeline.diagnose`); returns the Markdown table."""
    from stickwarp.pipeline.config import load_config
    from stickwarp.pipeline.diagnose import diagnose_shot, format_diagnosis

    name, shot_dir, truth_dir = _generated(shot, seed, frames, device, root, load_profile)
    config = load_config(config_file) if config_file else None
    if config is not None:
        import dataclasses

        config = dataclasses.replace(config, run=dataclasses.replace(config.run, plot=False, overlay_video=False,
                                                                      recording=False, write_stage_data=False))
    t0 = time.perf_counter()
    rows = diagnose_shot(shot_dir, truth_dir, root / f"{name}_diag", config=config, device=device)
    import json

    (root / f"{name}_diag" / "diagnosis.json").write_text(json.dumps([{"frame": r.frame, "status": r.status, **r.values}
                                                                       for r in rows], indent=1))
    return f"## {name} ({time.perf_counter() - t0:.0f} s)\n\n" + format_diagnosis(rows)


def replay(shot: str, seed: int, frames: int, device: str, root: Path, variants: dict,
           config_file: Path | None = None, load_profile: str = "cantilever") -> str:
    """Generates (once) one shot, replays the surface-fit variants on its frames; a Markdown table."""
    from stickwarp.pipeline.diagnose import replay_surface_fit

    name, shot_dir, truth_dir = _generated(shot, seed, frames, device, root, load_profile)
    config = _config_file(config_file) if config_file else None
    t0 = time.perf_counter()
    got = replay_surface_fit(shot_dir, truth_dir, root / f"{name}_replay", variants, config=config, device=device)
    lines = [f"## {name}: surface-fit variants on the pipeline's frames ({time.perf_counter() - t0:.0f} s)", "",
             "| variant | frames | angle RMS deg | bias deg |", "|---|---|---|---|"]
    for v, r in got.items():
        rms = " / ".join(f"{x:.2f}" for x in r["angle_rms_deg"].values())
        bias = " / ".join(f"{x:+.2f}" for x in r["angle_bias_deg"].values())
        lines.append(f"| {v} | {r['frames']} | {rms} | {bias} |")
    return "\n".join(lines)


def profile(shot: str, seed: int, frames: int, device: str, root: Path, config_file: Path | None = None,
            load_profile: str = "cantilever", *, top: int = 45, from_frame: int = 11, stage: str | None = None) -> str:
    """cProfile of the frame loop on one generated shot, from frame ``from_frame`` on (the warm-up and
    the first frame's global alignment left out); with ``stage``, only inside that stage's calls.
    The functions by own time and by cumulative time; on CUDA a host sync shows as own time in the
    call that waits (``item``, ``cpu``, ``synchronize``, ...)."""
    import cProfile
    import io
    import pstats

    from stickwarp.pipeline import run_shot
    from stickwarp.pipeline import stages as stages_mod

    name, shot_dir, _ = _generated(shot, seed, frames, device, root, load_profile)
    config = _config_file(config_file)
    prof = cProfile.Profile()
    state = {"on": False}
    if stage is not None:  # wrap the stage's method: profile inside it only
        cls = stages_mod.Pipeline
        original = getattr(cls, f"_{stage}")

        def wrapped(self, frame, *a, **k):
            if state["on"]:
                prof.enable()
            try:
                return original(self, frame, *a, **k)
            finally:
                if state["on"]:
                    prof.disable()

        setattr(cls, f"_{stage}", wrapped)
    counts = {"frames": 0}
    lines: list[str] = []
    last = [time.perf_counter()]

    def on_frame(frame) -> None:
        now = time.perf_counter()
        lines.append(f"frame {frame.index:3d} {frame.status:22s} {1e3 * (now - last[0]):9.1f} ms  "
                     + " ".join(f"{k} {v:.1f}" for k, v in frame.stage_ms.items()))
        last[0] = now
        if frame.index + 1 >= from_frame and not state["on"]:
            state["on"] = True
            if stage is None:
                prof.enable()
        if state["on"] and frame.index >= from_frame:
            counts["frames"] += 1

    try:
        run_shot(shot_dir, root / f"{name}_profile", device=device, config=config, on_frame=on_frame)
    finally:
        prof.disable()
        if stage is not None:
            setattr(stages_mod.Pipeline, f"_{stage}", original)
    n = max(counts["frames"], 1)
    out = [f"## {name} on {device}: {n} frames profiled{'' if stage is None else f', stage {stage}'}; seconds are totals over them",
           "frame times (since the last frame) and stage ms:", *lines]
    for key in ("tottime", "cumulative"):
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats(key).print_stats(top)
        out += [f"### by {key}", buf.getvalue()]
    return "\n".join(out)


#: torch calls that launch nothing (views, metadata, host reads): left out of :func:`ops`' counts
_NO_LAUNCH = frozenset(("__get__", "size", "dim", "is_contiguous", "data_ptr", "stride", "element_size", "numel",
                        "__len__", "is_floating_point", "storage_offset", "contiguous", "view", "reshape",
                        "__getitem__", "__format__", "tolist", "item", "__bool__", "__int__", "__float__",
                        "dim_order", "untyped_storage"))


def ops(shot: str, seed: int, frames: int, device: str, root: Path, config_file: Path | None = None,
        load_profile: str = "cantilever", *, stage: str = "curve", from_frame: int = 3, cuda_paths: bool = True,
        top: int = 25) -> dict:
    """Host-side launches a frame inside one stage: torch calls (those that may launch a kernel) and
    Warp launches (direct, recorded, graph), by the stickwarp function that makes them.

    On CUDA the curve stage is host-bound (~30 us a torch op on the H200): its op count is its time,
    and this counts it on any machine. ``cuda_paths``: the CUDA defaults' kernel paths forced on a
    CPU run (:func:`stickwarp.pipeline.diagnose.cuda_paths_forced`), so a CPU count is the CUDA
    path's but for its CUDA graphs: what CUDA replays as
    one graph (the vertex plan's iterations, the skeleton's) counts its launches here. Returns ``{"frames", "torch_per_frame",
    "warp_calls_per_frame" (launches and recordings), "torch_top", "warp_top": ["calls a frame  where", ...]}``.
    """
    import collections
    import contextlib
    import functools
    import sys

    import warp as wp
    from torch.overrides import TorchFunctionMode

    from stickwarp.pipeline import run_shot
    from stickwarp.pipeline import stages as stages_mod
    from stickwarp.pipeline.diagnose import cuda_paths_forced

    counts: collections.Counter = collections.Counter()
    warp_counts: collections.Counter = collections.Counter()
    state = {"on": False, "frames": 0}

    def where() -> str:
        f = sys._getframe(2)
        while f is not None and "stickwarp" not in f.f_code.co_filename:
            f = f.f_back
        return "?" if f is None else f"{f.f_code.co_filename.split('stickwarp/')[-1]}:{f.f_code.co_name}"

    class Count(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            if getattr(func, "__name__", "") not in _NO_LAUNCH:
                counts[where()] += 1
            return func(*args, **(kwargs or {}))

    saved = []

    def patch(obj, name, value):
        if hasattr(obj, name):
            saved.append((obj, name, getattr(obj, name)))
            setattr(obj, name, value)

    def counted(fn):
        @functools.wraps(fn)
        def call(*a, **k):
            if state["on"]:
                warp_counts[where()] += 1
            return fn(*a, **k)
        return call

    patch(wp, "launch", counted(wp.launch))
    patch(wp, "capture_launch", counted(wp.capture_launch))
    patch(wp.Launch, "launch", counted(wp.Launch.launch))
    original = getattr(stages_mod.Pipeline, f"_{stage}")

    def wrapped(self, frame, *a, **k):
        if frame.index < from_frame:
            return original(self, frame, *a, **k)
        state["on"], state["frames"] = True, state["frames"] + 1
        try:
            with Count():
                return original(self, frame, *a, **k)
        finally:
            state["on"] = False

    patch(stages_mod.Pipeline, f"_{stage}", wrapped)
    try:
        name, shot_dir, _ = _generated(shot, seed, frames, device, root, load_profile)
        with cuda_paths_forced() if cuda_paths else contextlib.nullcontext():
            run_shot(shot_dir, root / f"{name}_ops", device=device, config=_config_file(config_file))
    finally:
        for obj, attr, value in reversed(saved):
            setattr(obj, attr, value)
    n = max(state["frames"], 1)
    return {"frames": state["frames"], "torch_per_frame": sum(counts.values()) / n,
            "warp_calls_per_frame": sum(warp_counts.values()) / n,
            "torch_top": [f"{v / n:7.1f} {k}" for k, v in counts.most_common(top)],
            "warp_top": [f"{v / n:7.1f} {k}" for k, v in warp_counts.most_common(top)]}


def kernels(shot: str, seed: int, frames: int, device: str, root: Path, config_file: Path | None = None,
            load_profile: str = "cantilever", *, stage: str = "curve", from_frame: int = 8, top: int = 25) -> dict:
    """CUDA: the GPU time of the Warp kernels (and memsets, copies) a frame inside one stage, by
    kernel (Warp's activity timing, :func:`harness.warp_kernel_profile`'s), beside the stage's wall
    clock. A stage whose host waits at its syncs (``torch.as_tensor`` of the pose, ``.cpu()``, an
    argmin read) is bound by the GPU time of what it queued: this says which kernels. CUDA graphs
    are turned off for the run (``STICKWARP_CUDA_GRAPHS=0``: a graph's nodes would be timed as one);
    torch's own kernels are not seen. Returns ``{"frames", "gpu_ms_per_frame", "wall_ms_per_frame",
    "by_kernel": ["ms a frame  launches a frame  kernel", ...]}`` (empty on the CPU)."""
    import collections
    import os

    import warp as wp

    from stickwarp.pipeline import run_shot
    from stickwarp.pipeline import stages as stages_mod

    os.environ["STICKWARP_CUDA_GRAPHS"] = "0"
    per: collections.Counter = collections.Counter()
    count: collections.Counter = collections.Counter()
    state = {"frames": 0, "gpu": 0.0, "wall": 0.0}
    cuda = str(device).startswith("cuda")
    original = getattr(stages_mod.Pipeline, f"_{stage}")

    def wrapped(self, frame, *a, **k):
        if frame.index < from_frame or not cuda:
            return original(self, frame, *a, **k)
        import torch

        torch.cuda.synchronize(device)
        start = time.perf_counter()
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_MEMSET | wp.TIMING_MEMCPY)
        try:
            return original(self, frame, *a, **k)
        finally:
            results = wp.timing_end(synchronize=True)
            state["wall"] += (time.perf_counter() - start) * 1e3
            state["frames"] += 1
            for r in results:
                key = r.name.replace("forward kernel ", "").rsplit("_", 1)[0]
                per[key] += r.elapsed
                count[key] += 1
                state["gpu"] += r.elapsed

    setattr(stages_mod.Pipeline, f"_{stage}", wrapped)
    try:
        name, shot_dir, _ = _generated(shot, seed, frames, device, root, load_profile)
        run_shot(shot_dir, root / f"{name}_kernels", device=device, config=_config_file(config_file))
    finally:
        setattr(stages_mod.Pipeline, f"_{stage}", original)
        os.environ.pop("STICKWARP_CUDA_GRAPHS", None)
    n = max(state["frames"], 1)
    return {"frames": state["frames"], "gpu_ms_per_frame": round(state["gpu"] / n, 3),
            "wall_ms_per_frame": round(state["wall"] / n, 3),
            "by_kernel": [f"{per[k] / n:8.3f} ms {count[k] / n:6.1f}  {k}" for k, _ in per.most_common(top)]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    a = sub.add_parser("accuracy", help="the accuracy table on generated shots")
    a.add_argument("--device", default="cpu")
    a.add_argument("--shots", nargs="+", default=["slap", "wrist"])
    a.add_argument("--seeds", nargs="+", type=int, default=list(range(10)))
    a.add_argument("--frames", type=int, default=30)
    a.add_argument("--root", type=Path, default=None, help="where shots and runs go (default: a temporary folder)")
    a.add_argument("--config", type=Path, default=None, help="a pipeline config file (JSON/TOML)")
    a.add_argument("--tag", default="run", help="runs go to ROOT/SHOT-seedN_TAG (compare configs side by side)")
    a.add_argument("--load-profile", default="cantilever", choices=["cantilever", "three_point"],
                   help="the generator's beam loading (three_point shots are named SHOT3p-seedN)")
    one_shot = argparse.ArgumentParser(add_help=False)  # the options of the one-shot commands
    one_shot.add_argument("--device", default="cpu")
    one_shot.add_argument("--shot", default="slap")
    one_shot.add_argument("--seed", type=int, default=0)
    one_shot.add_argument("--frames", type=int, default=30)
    one_shot.add_argument("--root", type=Path, required=True, help="where the shot and the run go (reused)")
    one_shot.add_argument("--config", type=Path, default=None, help="a pipeline config file (JSON/TOML)")
    one_shot.add_argument("--load-profile", default="cantilever", choices=["cantilever", "three_point"])
    sub.add_parser("diagnose", parents=[one_shot], help="per-stage figures against the truth on one generated shot")
    rp = sub.add_parser("replay", parents=[one_shot],
                        help="surface-fit variants on one generated shot's frames, tracking held fixed")
    rp.add_argument("--variants", required=True, help="JSON: name -> fit_surface_bend keyword overrides")
    pr = sub.add_parser("profile", parents=[one_shot], help="cProfile of the steady frames of one generated shot")
    pr.add_argument("--stage", default=None, choices=list(STAGES), help="profile inside this stage only")
    pr.add_argument("--top", type=int, default=45)
    pr.add_argument("--from-frame", type=int, default=11, help="profile from this frame on")
    op = sub.add_parser("ops", parents=[one_shot], help="torch calls and Warp launches a frame inside one stage")
    op.add_argument("--stage", default="curve", choices=list(STAGES))
    op.add_argument("--from-frame", type=int, default=3, help="count from this frame on")
    op.add_argument("--no-cuda-paths", action="store_true", help="count the device's own paths (default on a CPU "
                    "run: the CUDA defaults' kernel paths forced)")
    kp = sub.add_parser("kernels", parents=[one_shot], help="CUDA: the Warp kernels' GPU time a frame inside one stage")
    kp.add_argument("--stage", default="curve", choices=list(STAGES))
    kp.add_argument("--from-frame", type=int, default=8, help="time from this frame on")
    kp.add_argument("--top", type=int, default=25)
    args = p.parse_args(argv)
    import warp as wp

    wp.config.log_level = wp.LOG_ERROR
    from stickwarp.device import resolve_device

    device = resolve_device(args.device)
    if args.command == "replay":
        import json

        args.root.mkdir(parents=True, exist_ok=True)
        print(replay(args.shot, args.seed, args.frames, device, args.root, json.loads(args.variants), args.config,
                     args.load_profile))
        return 0
    if args.command == "profile":
        args.root.mkdir(parents=True, exist_ok=True)
        print(profile(args.shot, args.seed, args.frames, device, args.root, args.config, args.load_profile,
                      top=args.top, stage=args.stage, from_frame=args.from_frame))
        return 0
    if args.command == "ops":
        import json

        args.root.mkdir(parents=True, exist_ok=True)
        print(json.dumps(ops(args.shot, args.seed, args.frames, device, args.root, args.config, args.load_profile,
                             stage=args.stage, from_frame=args.from_frame, cuda_paths=not args.no_cuda_paths), indent=1))
        return 0
    if args.command == "kernels":
        import json

        args.root.mkdir(parents=True, exist_ok=True)
        print(json.dumps(kernels(args.shot, args.seed, args.frames, device, args.root, args.config, args.load_profile,
                                 stage=args.stage, from_frame=args.from_frame, top=args.top), indent=1))
        return 0
    if args.command == "diagnose":
        args.root.mkdir(parents=True, exist_ok=True)
        print(diagnose(args.shot, args.seed, args.frames, device, args.root, args.config, args.load_profile))
        return 0
    if args.root is None:
        with tempfile.TemporaryDirectory(prefix="stickwarp-accuracy-") as tmp:
            print(accuracy(args.shots, args.seeds, args.frames, device, Path(tmp), args.config, args.tag,
                           args.load_profile))
    else:
        args.root.mkdir(parents=True, exist_ok=True)
        print(accuracy(args.shots, args.seeds, args.frames, device, args.root, args.config, args.tag,
                           args.load_profile))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
