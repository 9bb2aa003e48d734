"""Benchmarks of issue 3: motion-based pruning (Farnebäck flow + MOG2 + back-projection).

    python perf/run.py --device cuda motion
    python perf/run.py --device cpu --quick motion

``motion.stage``: one steady-state frame of :class:`stickwarp.motion.MotionStage` at 672x608 (quick:
336x304), a stereo pair per frame: flow of both cameras (the expansion of frame t reused from the
previous frame, as in the streaming loop), MOG2 update of both, the mask and the pruning of a
100k-point cloud (quick: 30k). Peer: ``cv2.calcOpticalFlowFarneback`` + MOG2 ``apply`` on both
cameras' same frames, same parameters (OpenCV's CPU threads, as it comes).
``motion.flow``: the flow of a stereo pair alone vs two ``cv2.calcOpticalFlowFarneback`` calls.
``motion.mog2``: the background update of a stereo pair alone vs two MOG2 ``apply`` calls.

On CPU the runs are interleaved (ours, OpenCV's, ours, ...) so that both see the same load on the
shared machine and the ratio holds; the rows carry the usual ``median_ms``/``peer_median_ms``/
``speedup`` fields (plus ``value``/``unit``, the harness's form for a self-timed row) and the
thread counts: the stage runs each camera in its own thread with torch's intra-op threads at 1,
OpenCV uses ``cv2.getNumThreads()`` threads. On CUDA the harness times ours and the peer apart.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from harness import Case, Context, Value, benchmark

N_FRAMES = 6


def _interleaved(case: Case, ctx: Context) -> Value:
    """Times ``case.fn`` and ``case.peer_fn`` alternately (``ctx.runs`` each, after ``ctx.warmup``
    calls of each), the device synchronised around ours; a perf-format row as a Value."""
    import os

    for _ in range(ctx.warmup):
        case.fn()
        case.peer_fn()
    load_start = os.getloadavg()[0]
    ours, peer = [], []
    for _ in range(ctx.runs):
        ctx.synchronize()
        t0 = time.perf_counter()
        case.fn()
        ctx.synchronize()
        t1 = time.perf_counter()
        case.peer_fn()
        t2 = time.perf_counter()
        ours.append((t1 - t0) * 1e3)
        peer.append((t2 - t1) * 1e3)
    med, peer_med = statistics.median(ours), statistics.median(peer)
    extra = {"median_ms": round(med, 4), "min_ms": round(min(ours), 4), "max_ms": round(max(ours), 4),
             "runs": len(ours), "peer": case.peer, "peer_median_ms": round(peer_med, 4),
             "peer_min_ms": round(min(peer), 4), "peer_runs": len(peer), "speedup": round(peer_med / med, 2),
             "timing": "interleaved with the peer",
             "load_avg_1min": [round(load_start, 2), round(os.getloadavg()[0], 2)], **case.extra}
    if case.extra_fn is not None:
        extra.update(case.extra_fn())
    return Value(value=round(med, 4), unit="ms", size=case.size, extra=extra)


def _finish(case: Case, ctx: Context) -> Case | Value:
    return case if ctx.device.startswith("cuda") else _interleaved(case, ctx)


def _frames(size: tuple[int, int], seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Grey uint8 frames of both cameras: photographs drifting by sub-pixel flows, with noise."""
    import cv2
    from skimage import data

    w, h = size
    rng = np.random.default_rng(seed)
    cams = []
    for img in (data.camera(), cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY)):
        base = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
        seq = []
        for t in range(N_FRAMES):
            M = np.float32([[1, 0, 0.6 * t], [0, 1, -0.35 * t]])
            f = cv2.warpAffine(base, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            seq.append(np.clip(f + rng.normal(0, 2.0, f.shape), 0, 255).astype(np.uint8))
        cams.append(seq)
    return cams[0], cams[1]


def _rig(size: tuple[int, int]):
    from stickwarp.synth.cameras import make_rig
    from stickwarp.synth.config import SynthConfig

    return make_rig(SynthConfig(image_size=size))


def _cloud(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(-2.0, 2.0, n), rng.uniform(-1.0, 3.0, n), rng.uniform(0.0, 2.0, n)], 1).astype(np.float32)


def _cv_peer(left: list[np.ndarray], right: list[np.ndarray], flow: bool = True, mog: bool = True):
    import cv2

    from stickwarp.motion.config import FarnebackConfig, MOG2Config

    args = FarnebackConfig().opencv_args()
    m = MOG2Config()
    subs = [cv2.createBackgroundSubtractorMOG2(m.history_frames, m.var_threshold, m.detect_shadows) for _ in range(2)]
    for i in range(N_FRAMES):  # steady state
        for s, seq in zip(subs, (left, right)):
            s.apply(seq[i])
    state = {"t": 0}

    def run():
        t = state["t"]
        state["t"] = (t + 1) % (N_FRAMES - 1)
        for k, seq in enumerate((left, right)):
            if flow:
                cv2.calcOpticalFlowFarneback(seq[t], seq[t + 1], None, *args)
            if mog:
                subs[k].apply(seq[t])

    return run


@benchmark("motion.stage")
def bench_stage(ctx: Context) -> Case | list[tuple[str, Case]]:
    """On CUDA also ``motion.stage_eager``: the same without the CUDA graph."""
    import cv2
    import torch

    from stickwarp.motion import MotionConfig, MotionStage

    size = (336, 304) if ctx.quick else (672, 608)
    n_points = 30_000 if ctx.quick else 100_000
    left, right = _frames(size)
    lt = [torch.from_numpy(a).to(ctx.device) for a in left]
    rt = [torch.from_numpy(a).to(ctx.device) for a in right]
    cloud = torch.from_numpy(_cloud(n_points)).to(ctx.device)
    peer = _cv_peer(left, right)
    peer_name = f"opencv farneback+mog2 (cpu, {cv2.getNumThreads()} threads)"

    def case(graph: bool) -> Case:
        stage = MotionStage(_rig(size), size, MotionConfig(max_points=n_points, cuda_graph=graph), ctx.device)
        state = {"t": 0}

        def run():
            t = state["t"]
            state["t"] = (t + 1) % (N_FRAMES - 1)
            return stage(lt[t], lt[t + 1], rt[t], rt[t + 1], cloud)

        for _ in range(3 * N_FRAMES):  # past the background warm-up (and the capture), steady state
            run()
        # wrapping around from the last frame to the first misses the expansion cache once per
        # N_FRAMES - 1 calls; the timed figure includes it (a real stream never wraps)
        return Case(fn=run, size=f"{size[0]}x{size[1]} stereo pair, {n_points // 1000}k points",
                    peer_fn=peer, peer=peer_name,
                    extra={"torch_threads": torch.get_num_threads(), "cuda_graph": stage._graph is not None,
                           **({"camera_threads": 2, "torch_threads_in_stage": 1} if stage._pool is not None else {}),
                           "opencv_threads": cv2.getNumThreads()},
                    extra_fn=lambda: {"graph_error": stage.graph_error} if stage.graph_error else {})

    if ctx.device.startswith("cuda"):
        return [("motion.stage", case(True)), ("motion.stage_eager", case(False))]
    return _finish(case(False), ctx)


@benchmark("motion.flow")
def bench_flow(ctx: Context) -> Case:
    import cv2
    import torch

    from stickwarp.motion.flow import Farneback

    size = (336, 304) if ctx.quick else (672, 608)
    left, right = _frames(size)
    fb = Farneback(size, device=ctx.device)
    prev = torch.from_numpy(np.stack([left[0], right[0]])).to(ctx.device)
    nxt = torch.from_numpy(np.stack([left[1], right[1]])).to(ctx.device)
    return _finish(Case(fn=lambda: fb(prev, nxt), size=f"{size[0]}x{size[1]} stereo pair (both expansions)",
                        peer_fn=_cv_peer(left, right, mog=False), peer=f"opencv farneback x2 (cpu, {cv2.getNumThreads()} threads)",
                        extra={"backend": fb.backend, "torch_threads": torch.get_num_threads(),
                               "opencv_threads": cv2.getNumThreads()}), ctx)


@benchmark("motion.mog2")
def bench_mog2(ctx: Context) -> Case:
    import cv2
    import torch

    from stickwarp.motion.background import MOG2

    size = (336, 304) if ctx.quick else (672, 608)
    left, right = _frames(size)
    mog = MOG2(size, batch=2, device=ctx.device)
    frames = [torch.from_numpy(np.stack([a, b])).to(ctx.device) for a, b in zip(left, right)]
    for f in frames:
        mog(f)
    state = {"t": 0}

    def run():
        state["t"] = (state["t"] + 1) % N_FRAMES
        return mog(frames[state["t"]])

    return _finish(Case(fn=run, size=f"{size[0]}x{size[1]} stereo pair", peer_fn=_cv_peer(left, right, flow=False),
                        peer=f"opencv mog2 x2 (cpu, {cv2.getNumThreads()} threads)",
                        extra={"backend": mog.config.backend, "note": "a Warp launch per stream, one thread each",
                               "opencv_threads": cv2.getNumThreads()}), ctx)
