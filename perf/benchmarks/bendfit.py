"""Benchmarks of issue 8: the physical bend fit alone, and fit + FEM bend per frame.

    python perf/run.py --device cuda bendfit
    python perf/run.py --device cpu --runs 20 --warmup 3 bendfit.fit bendfit.fit_warm

Input: the skeleton bins of two consecutive frames at the bend peak of the generator's three-point
slap shot (seed 0), built from its analytic centreline with 2 mm of noise and the gloves' gaps (no
rendering, no skeleton), alternating frame to frame, through the pipeline's call
(``fitter(bin_sum, bin_u, bin_count, anchors)``: Warp arrays in, the curve's device buffers out).

- ``bendfit.fit``: one physical fit with the default configuration (cold start each frame: 11 knot
  candidates x 8 iterations, then 8 refining iterations) on the Warp backend
  (:class:`stickwarp.bendfit.solver.BendFitSolver`: one launch schedule, replayed as one CUDA graph
  on CUDA); peer: the same fit with the torch reference backend (the implementation before, same
  results to 1e-9), same device, same run.
- ``bendfit.fit_warm``: the same with ``warm_start=True`` (the previous frame's fit as the start,
  4 iterations per candidate: the frame loop's steady state); peer: the torch reference, warm.
- ``bendfit.fit_fem``: the fit, the curve sampled at 129 arc lengths and
  :class:`stickwarp.fem.fit.TemplateBender` bending the template to it, moved rigidly frame to frame
  (steady state of the pipeline's curve + fem stages); peer: the torch reference fit + the same FEM.
  The issue's budget: 1.5 ms for fit + FEM per frame on one H100.
- ``bendfit.thesis``: the thesis's quadratic (:class:`stickwarp.curve.CurveFitter`, Warp) on the
  same bins, for scale.

The peers are timed by the harness without a device sync: on CUDA they synchronise themselves.
"""

from __future__ import annotations

import numpy as np

from harness import Case, Context, benchmark


def _frames(n_bins: int = 64, seed: int = 0):
    from stickwarp.synth import ShotModel, SynthConfig

    cfg = SynthConfig(load_profile="three_point", occlusion=False, clutter=False, centreline_samples=1001)
    model = ShotModel("slap", seed, config=cfg)
    L = model.stick.heel_s_m
    peak = int(round(model.draw.peak_time_s * cfg.fps))
    rng = np.random.default_rng(seed)
    out = []
    for f in (peak - 1, peak):
        st = model.state(f)
        s = np.linspace(0.0, L, len(st.centreline))
        ss = np.linspace(0.0, L - 0.10, n_bins)
        keep = np.all([np.abs(ss - h) > 0.075 for h in (model.draw.top_hand_s_m, model.draw.bottom_hand_s_m)], axis=0)
        P = np.stack([np.interp(ss, s, st.centreline[:, k]) for k in range(3)], 1) + rng.normal(0.0, 0.002, (n_bins, 3))
        out.append(dict(sum=np.where(keep[:, None], P, 0.0).astype(np.float32), count=keep.astype(np.int32),
                        anchors=np.stack([st.centreline[0], st.centreline[-1]]).astype(np.float32), pose=st.pose, state=st))
    return model, out


def _bins(frames, device):
    """Per frame (bin_sum, bin_u, bin_count, anchors) Warp arrays, as the skeleton stage fills them."""
    import warp as wp

    return [(wp.array(f["sum"], dtype=wp.vec3, device=device), wp.zeros(len(f["count"]), dtype=float, device=device),
             wp.array(f["count"], dtype=wp.int32, device=device), wp.array(f["anchors"], dtype=wp.vec3, device=device))
            for f in frames]


class _Feed:
    """The skeleton stage's fixed bin buffers, refilled with the next frame's bins (a device copy)
    before each fit, as in the frame loop."""

    def __init__(self, frames_bins, device: str) -> None:
        import warp as wp

        self.frames = frames_bins
        self.static = tuple(wp.clone(b) for b in frames_bins[0])
        self.k = 0

    def next(self) -> tuple:
        import warp as wp

        self.k ^= 1
        for dst, src in zip(self.static, self.frames[self.k]):
            wp.copy(dst, src)
        return self.static


def _synced(fn, device: str):
    if not device.startswith("cuda"):
        return fn
    import torch
    import warp as wp

    def run() -> None:
        fn()
        torch.cuda.synchronize(device)
        wp.synchronize_device(device)

    return run


def _kernel_times(fitter, warm: bool, device: str) -> dict:
    """On CUDA: the GPU time of each kernel of one frame's schedule, launched one by one (Warp's
    activity timing; the graph replay's wall time is the row's figure). Where the frame's time
    goes, for the next optimisation."""
    if not device.startswith("cuda"):
        return {}
    import warp as wp

    sv = fitter._solver
    cmds = sv._schedules.get((bool(warm), "bins"))
    if cmds is None:
        return {}
    try:
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
        for cmd in cmds:
            cmd.launch()
        results = wp.timing_end()
    except Exception as e:  # noqa: BLE001 - a diagnostic only
        return {"gpu_kernel_timing_error": repr(e)}
    per: dict[str, float] = {}
    for r in results:
        per[r.name] = per.get(r.name, 0.0) + r.elapsed
    top = dict(sorted(per.items(), key=lambda kv: -kv[1])[:10])
    return {"gpu_kernel_ms_total": round(sum(per.values()), 4), "gpu_kernels": len(results),
            "gpu_kernel_ms": {k: round(v, 4) for k, v in top.items()}}


def _fit_case(ctx: Context, warm: bool) -> Case:
    from stickwarp.bendfit import BendFitConfig, PhysicalBendFitter

    model, frames = _frames()
    bins = _bins(frames, ctx.device)
    cfg = BendFitConfig(warm_start=warm)
    L = model.stick.heel_s_m
    fast = PhysicalBendFitter(64, cfg, ctx.device, shaft_length_m=L, backend="warp")
    ref = PhysicalBendFitter(64, cfg, ctx.device, shaft_length_m=L, backend="torch")
    feed_fast, feed_ref = _Feed(bins, ctx.device), _Feed(bins, ctx.device)

    def run() -> None:
        fast(*feed_fast.next())

    def peer() -> None:
        ref(*feed_ref.next())

    def extra() -> dict:
        import torch

        # the same two frames through both once more (the second warm-started when ``warm``): how
        # far apart the two backends' results are
        fast.reset()
        ref.reset()
        for _ in range(2):
            b = feed_fast.next()
            fast(*b)
            ref(*b)
        launches = {("warm" if key[0] else "cold"): len(cmds) for key, cmds in fast._solver._schedules.items()}
        return {**_kernel_times(fast, warm, ctx.device), "cuda_graph": bool(ctx.device.startswith("cuda") and fast._solver.use_graph),
                "curve_ok": bool(fast.curve.ok), "launches_per_fit": launches,
                "max_param_diff_vs_reference": float((fast.params - ref.params).abs().max()),
                "max_table_diff_vs_reference_m": float((fast.points_table - ref.points_table).abs().max()),
                "torch_threads": torch.get_num_threads()}

    iters = f"{cfg.warm_iterations if warm else cfg.iterations}"
    return Case(fn=run, size=f"64 skeleton bins (50 filled), 14 unknowns, {cfg.knot_candidates} knot candidates x {iters} "
                             f"+ {cfg.refine_iterations} iterations{' (warm start)' if warm else ''}",
                peer_fn=_synced(peer, ctx.device), peer="stickwarp.bendfit torch reference backend (same fit, same device)",
                peer_runs=max(3, min(ctx.runs, 10)), extra_fn=extra)


@benchmark("bendfit.fit")
def bench_fit(ctx: Context) -> Case:
    return _fit_case(ctx, warm=False)


@benchmark("bendfit.fit_warm")
def bench_fit_warm(ctx: Context) -> Case:
    return _fit_case(ctx, warm=True)


@benchmark("bendfit.thesis")
def bench_thesis(ctx: Context) -> Case:
    from stickwarp.curve import CurveFitter

    _, frames = _frames()
    bins = _bins(frames, ctx.device)
    quad = CurveFitter(64, device=ctx.device)
    feed = _Feed(bins, ctx.device)
    return Case(fn=lambda: quad(*feed.next()), size="64 skeleton bins (50 filled), robust quadratic (thesis mode, Warp)")


@benchmark("bendfit.fit_fem")
def bench_fit_fem(ctx: Context) -> Case:
    import torch

    from stickwarp.bendfit import BendFitConfig, PhysicalBendFitter
    from stickwarp.fem.fit import TemplateBender
    from stickwarp.template import make_stick

    tpl = make_stick()
    model, frames = _frames()
    bins = _bins(frames, ctx.device)
    L = model.stick.heel_s_m
    s = torch.linspace(0.0, L, 129, device=ctx.device)
    cfg = BendFitConfig(warm_start=True)
    fast = PhysicalBendFitter(64, cfg, ctx.device, shaft_length_m=L, backend="warp")
    ref = PhysicalBendFitter(64, cfg, ctx.device, shaft_length_m=L, backend="torch")
    poses = [f["pose"] for f in frames]
    delta = [poses[1] @ np.linalg.inv(poses[0]), poses[0] @ np.linalg.inv(poses[1])]

    def make(fitter):
        feed = _Feed(bins, ctx.device)
        bender = TemplateBender(tpl, device=ctx.device)
        bender.reset(poses[0][:3, :3], poses[0][:3, 3])
        for _ in range(2):
            fitter(*feed.next())
            bender.bend(fitter.curve.points(s))

        def step() -> None:
            i = feed.k ^ 1
            bender.move_rigidly(delta[1 - i][:3, :3], delta[1 - i][:3, 3])
            fitter(*feed.next())
            bender.bend(fitter.curve.points(s))

        return step

    return Case(fn=make(fast), size=f"fit (warm start) + FEM bend, stick template {len(tpl.tets)} tets",
                peer_fn=_synced(make(ref), ctx.device), peer="torch reference fit + the same FEM",
                extra={"tets": len(tpl.tets)}, extra_fn=lambda: {"cuda_graph_fit": ctx.device.startswith("cuda")})
