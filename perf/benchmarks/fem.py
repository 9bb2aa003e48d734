"""Benchmarks of issue 6: the co-rotational FEM bend.

    python perf/run.py --device cuda fem
    python perf/run.py --device cpu --quick fem

``fem.step``: one frame of the FEM stage, steady state, with the two-level preconditioner (the
default), and in the same row the same frames with the FEM as it was before it (``jacobi_*``:
block Jacobi with that version's defaults, ``BEFORE``; its own solver instance, timed after the
row's runs with the same synchronisation; ``speedup_vs_jacobi`` is its median over the median of
as many calls of this row's solver timed just before, ``stats_median_ms``).
Rows:

- the stick template as the pipeline builds it (TetGen of the generated shot's surface, ~26k tets)
  and at ``RECOMMENDED_STICK_RESOLUTION`` (~7k tets): ``TemplateBender.bend`` on consecutive
  frames of the generator's slap shot through the bend (frames 3 to 14 and back, so every call is
  one frame's change at 275 fps: warm start, rigid pre-alignment, kinematic shift, outer
  iterations with CG; on CUDA one graph replay);
- box beams of the stick's size (1.45 m, 30 x 20 mm; centreline points and a parallel line of
  points 7.5 mm off the axis every 2 cm, so twist is held too) from ~2k to ~200k tets (quick: up to
  ~16k): ``FemSolver.step`` alternating between two bend curves 1 % apart, i.e. one frame's change
  at the peak of a shot. Block Jacobi is run up to ``JACOBI_MAX_TETS_CPU`` tets on CPU (beyond,
  each of its steps takes seconds).

Each row gives the tet count, CG iterations per step (all outer iterations) and the step's time
divided by them (``ms_per_cg_iteration``, so the assembly and the preconditioner's update are
included), for both. It also gives what a step issues to the device (``_LaunchCounter``, a shim
around ``wp.launch`` & co. in this file only): ``launches_per_step`` (kernels and memory
operations: the nodes of the step's CUDA graph, with the CG loop unrolled), ``launches_per_cg_iteration``
and ``launches_outside_cg_loop_per_step`` (on CUDA, from one capture: ``graph_nodes_*``); and the
same for the earlier CG (``cg_solver="warp"``, ``LEGACY_CG``: Warp's ``cg`` on CUDA, the host CG on
CPU) as ``warp_cg_*``, with both timed interleaved (``interleaved_ms_per_step``: CPU time of this
process on CPU, the wall clock on CUDA; ``speedup_vs_warp_cg``). (The scipy-CG peer of earlier versions solved the last outer iteration's,
already tiny, right-hand side: a meaningless figure, dropped.) The thesis's bending step took
87 s per frame.

``fem.matvec``: the system matrix times a vector, matrix-free (what CG uses) against Warp's
``bsr_mv`` on the same matrix assembled as 3x3 blocks (``fem.matvec_bsr``); same sizes.

``fem.precond``: one application of the two-level preconditioner (restriction, coarse solve,
prolongation + block Jacobi) and one update (coarse assembly + factorisation), template sizes.

``fem.beam``: convergence of a clamped box beam (L/h = 20) under an end load towards
Euler–Bernoulli with the section's resolution (value: FEM / EB tip deflection; quick: 2 and 4 cells).
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from harness import Case, Context, Value, benchmark

THESIS_MS = 87_000.0
BEAM_SIZES = [2_000, 8_000, 32_000, 64_000, 128_000, 200_000]
QUICK_SIZES = [2_000, 8_000, 16_000]
JACOBI_MAX_TETS_CPU = 40_000
SEQUENCE = list(range(3, 15)) + list(range(13, 3, -1))  # ping-pong: consecutive frames only
#: the FEM as it was before the two-level preconditioner (its defaults then)
BEFORE = dict(preconditioner="jacobi", outer_iterations=3, proximal_relative=1.0e-4, cg_absolute_tolerance_n=1.0,
              cg_solver="warp")
#: the CG before the fused one (Warp's cg on CUDA, the host CG on CPU), same settings otherwise
LEGACY_CG = dict(cg_solver="warp")


def _beam_problem(target_tets: int, device: str, config: dict | None = None):
    import torch
    import warp as wp

    from stickwarp.fem import FemConfig, FemSolver, box_beam
    from stickwarp.fem.fit import planar_bend_curve, shaft_arc_lengths

    length, width, height = 1.45, 0.030, 0.020
    # cells ~ as long as wide: n x (n*2/3) x nz with 6 nz n^2 (2/3) ~ target
    n = max(2, round((target_tets * width / (4.0 * length)) ** (1.0 / 3.0) * 1.0))
    ny = max(1, round(n * height / width))
    nz = max(2, round(target_tets / (6.0 * n * ny)))
    X, T = box_beam(length, width, height, (n, ny, nz))
    s = shaft_arc_lengths(length, 0.02)
    off = np.array([width / 4, 0.0, 0.0])
    centre = np.stack([np.zeros_like(s), np.zeros_like(s), s], axis=1)
    points = np.concatenate([centre, centre + off])
    cfg = FemConfig(bending_stiffness_nm2=310.0, **(config or {}))
    solver = FemSolver(X, T, points, config=cfg, device=device)
    st = torch.tensor(s, dtype=torch.float64)
    # curvature like a cantilever loaded at the heel, ~ 25 deg of tip rotation; the second 1 % more
    # (bending in the y-z plane keeps the x offset of the second line)
    curves = [planar_bend_curve(torch.tensor([0.35 * f, -0.24 * f], dtype=torch.float64), st).numpy()
              for f in (1.0, 1.01)]
    targets = [wp.array(np.concatenate([c, c + off]), dtype=wp.vec3, device=device) for c in curves]
    solver.reset()
    for _ in range(3):  # reach the bent state first
        solver.step(targets[0])
    state = [0]

    def step():
        state[0] = 1 - state[0]
        solver.step(targets[state[0]])

    step.position, step.period = state, 2  # which of the two curves was last (aligns a twin)
    return solver, step, (n, ny, nz)


def _template_problem(template, device: str, config: dict | None = None):
    import torch

    from stickwarp.fem import FemConfig
    from stickwarp.fem.fit import TemplateBender
    from stickwarp.synth.scene import stick_geometry
    from stickwarp.synth.shot import ShotModel

    model = ShotModel("slap", seed=0, stick=stick_geometry(template))
    bender = TemplateBender(template, FemConfig(**(config or {})), device=device)
    states = {f: model.state(f) for f in set(SEQUENCE)}
    curves = {f: torch.tensor(st.centreline, dtype=torch.float32, device=device) for f, st in states.items()}
    s0 = states[SEQUENCE[0]]
    bender.reset(s0.pose[:3, :3], s0.pose[:3, 3])
    k = [0]

    def step():
        a = SEQUENCE[k[0] % len(SEQUENCE)]
        k[0] += 1
        b = SEQUENCE[k[0] % len(SEQUENCE)]
        bender.move_rigidly(*_delta(states[a].pose, states[b].pose))  # what ICP gives the pipeline
        bender.bend(curves[b])

    step.position, step.period = k, len(SEQUENCE)  # where in SEQUENCE the last frame was (aligns a twin)
    bender.bend(curves[SEQUENCE[0]])
    return bender, step


def _iteration_stats(step, solver, ctx: Context, calls: int = 6, prefix: str = "") -> dict:
    from harness import synchronize

    iterations = 0
    times, cpu = [], []
    for _ in range(calls):
        synchronize(ctx.device)
        start, start_cpu = time.perf_counter(), time.process_time()
        step()
        synchronize(ctx.device)
        times.append((time.perf_counter() - start) * 1e3)
        cpu.append((time.process_time() - start_cpu) * 1e3)
        iterations += sum(solver.last_cg_iterations())
    out = {f"{prefix}cg_iterations_per_step": round(iterations / calls, 1),
           f"{prefix}ms_per_cg_iteration": round(sum(times) / max(iterations, 1), 5)}
    if ctx.device == "cpu":
        # this process's CPU time: less sensitive than the wall clock to the other users of the 2 cores
        out[f"{prefix}cpu_ms_per_step"] = round(statistics.median(cpu), 3)
    out[f"{prefix}median_ms" if prefix else "stats_median_ms"] = round(statistics.median(times), 4)
    return out


class _LaunchCounter:
    """Counts what a call issues to the device: kernel launches (``wp.launch``, ``wp.launch_tiled``,
    replays of recorded ``wp.Launch`` objects) and memory operations (``zero_``, ``fill_``,
    ``assign``, ``wp.copy``), i.e. the nodes a CUDA graph capture of the same call would hold;
    those issued inside a ``wp.capture_while`` body are counted apart, with the body's calls.
    A shim for this benchmark only (the library is untouched): ``with _LaunchCounter() as c: ...``."""

    def __init__(self) -> None:
        self.kernels = self.memops = self.loop_kernels = self.loop_memops = self.loop_bodies = 0
        self._depth = 0  # memory ops that call each other count once
        self._in_loop = 0

    def _hit(self, kind: str) -> None:
        loop = self._in_loop > 0
        if kind == "kernel":
            self.kernels += 1
            self.loop_kernels += loop
        else:
            self.memops += 1
            self.loop_memops += loop

    def __enter__(self):
        import warp as wp

        self._saved = {"launch": wp.launch, "launch_tiled": wp.launch_tiled, "copy": wp.copy,
                       "capture_while": wp.capture_while, "Launch.launch": wp.Launch.launch,
                       **{f"array.{m}": getattr(wp.array, m) for m in ("zero_", "fill_", "assign")}}
        sv, me = self._saved, self

        def launch(*a, **k):
            if not k.get("record_cmd", False):
                me._hit("kernel")
            return sv["launch"](*a, **k)

        def launch_tiled(*a, **k):
            if not k.get("record_cmd", False):
                me._hit("kernel")
            return sv["launch_tiled"](*a, **k)

        def replay(obj, *a, **k):
            me._hit("kernel")
            return sv["Launch.launch"](obj, *a, **k)

        def memop(name):
            def op(*a, **k):
                if me._depth == 0:
                    me._hit("memop")
                me._depth += 1
                try:
                    return sv[name](*a, **k)
                finally:
                    me._depth -= 1
            return op

        def capture_while(condition, body, *a, **k):
            def counted(**kw):
                me.loop_bodies += 1
                me._in_loop += 1
                try:
                    return body(**kw)
                finally:
                    me._in_loop -= 1
            return sv["capture_while"](condition, counted, *a, **k)

        wp.launch, wp.launch_tiled, wp.capture_while = launch, launch_tiled, capture_while
        wp.copy = memop("copy")
        wp.Launch.launch = replay
        for m in ("zero_", "fill_", "assign"):
            setattr(wp.array, m, memop(f"array.{m}"))
        return self

    def __exit__(self, *exc) -> None:
        import warp as wp

        sv = self._saved
        wp.launch, wp.launch_tiled, wp.copy, wp.capture_while = (sv["launch"], sv["launch_tiled"], sv["copy"],
                                                                 sv["capture_while"])
        wp.Launch.launch = sv["Launch.launch"]
        for m in ("zero_", "fill_", "assign"):
            setattr(wp.array, m, sv[f"array.{m}"])


def _launch_counts(step, solver, ctx: Context, calls: int = 6, prefix: str = "", graph_body=None) -> dict:
    """Device operations per step and per CG iteration (``_LaunchCounter``). On CPU: ``calls``
    steps run directly. Per iteration: those inside the ``capture_while`` body per body call, or
    (no such loop: the host CG) the slope of a least-squares line through (iterations, operations)
    over the steps. On CUDA (the step is a graph replay, nothing to count from Python): one capture
    of the step's graph body (``graph_body``, default the solver's), i.e. the graph's nodes (the loop body once; Warp adds one
    condition-setting kernel node per iteration of a conditional while node)."""
    import warp as wp

    out = {}
    if ctx.device == "cpu":
        per_step, iters = [], []
        with _LaunchCounter() as total:
            for _ in range(calls):
                before = total.kernels + total.memops
                step()
                per_step.append(total.kernels + total.memops - before)
                iters.append(sum(solver.last_cg_iterations()))
        it = float(np.mean(iters))
        out[f"{prefix}launches_per_step"] = round(float(np.mean(per_step)), 1)
        out[f"{prefix}kernel_launches_per_step"] = round(total.kernels / calls, 1)
        if total.loop_bodies:
            out[f"{prefix}launches_per_cg_iteration"] = round((total.loop_kernels + total.loop_memops)
                                                              / total.loop_bodies, 2)
            out[f"{prefix}launches_outside_cg_loop_per_step"] = round(
                (total.kernels + total.memops - total.loop_kernels - total.loop_memops) / calls, 1)
        elif len(set(iters)) > 1:
            slope, icpt = np.polyfit(np.asarray(iters, float), np.asarray(per_step, float), 1)
            out[f"{prefix}launches_per_cg_iteration"] = round(float(slope), 2)
            out[f"{prefix}launches_outside_cg_loop_per_step"] = round(float(icpt), 1)
        out[f"{prefix}launch_count_cg_iterations_per_step"] = round(it, 1)
    elif solver._graph_ok:
        wp.synchronize_device(ctx.device)
        with _LaunchCounter() as c:
            with wp.ScopedCapture(device=ctx.device, force_module_load=False):
                (graph_body or solver._step_body)()
        out[f"{prefix}graph_nodes_outside_cg_loop"] = c.kernels + c.memops - c.loop_kernels - c.loop_memops
        # the loop's body once, plus the while node's condition kernel, over the iterations a trip
        unroll = solver._cg_work.unroll if solver._fused_cg else 1
        out[f"{prefix}graph_nodes_per_cg_iteration"] = ((c.loop_kernels + c.loop_memops) + (1 if c.loop_bodies else 0)) / unroll
    return out


def _warp_cg_cuda_path_counts(step, solver, ctx: Context) -> dict:
    """On CPU: the launch counts of the earlier CG's CUDA code path (Warp's ``cg`` with its
    device-side test, ``check_every=0``, which on CPU runs a host loop over the same launches),
    by swapping it into the ``cg_solver="warp"`` twin (its host CG is done with by then). On CUDA
    a step's graph holds per iteration 2 nodes more for the two tiled dots' second pass (3V > 512),
    1 fewer for the coarse solve (one dense product instead of a copy and the sweeps) and 1 more
    for the while node's condition kernel: ``warp_cg_cuda_graph_nodes_per_cg_iteration``."""
    import warp.optim.linear as wpl

    cfg = solver.config
    solver._cg = wpl.cg(solver.operator, solver._rhs[0], solver._dx[0], tol=cfg.cg_tolerance,
                        atol=cfg.cg_absolute_tolerance_n, maxiter=cfg.cg_max_iterations, M=solver.preconditioner,
                        check_every=0, use_graph=False, run=False)
    solver._cg_on_device = True
    for _ in range(2):
        step()
    out = _launch_counts(step, solver, ctx, calls=4, prefix="warp_cg_cuda_code_path_")
    per_it = out.get("warp_cg_cuda_code_path_launches_per_cg_iteration")
    if per_it is not None:
        dots = 2 if 3 * solver.num_nodes > 512 else 0
        coarse = -1 if solver._two_level is not None else 0
        out["warp_cg_cuda_graph_nodes_per_cg_iteration"] = per_it + dots + coarse + 1
    return out


INTERLEAVED = 12


def _timed_call(step, solver, ctx: Context) -> tuple[float, int]:
    """(ms, CG iterations) of one step: this process's CPU time on CPU, the wall clock on CUDA."""
    from harness import synchronize

    synchronize(ctx.device)
    start, start_cpu = time.perf_counter(), time.process_time()
    step()
    synchronize(ctx.device)
    ms = (time.process_time() - start_cpu if ctx.device == "cpu" else time.perf_counter() - start) * 1e3
    return ms, sum(solver.last_cg_iterations())


def _stats_both(ctx: Context, step, solver, jacobi, legacy=None, bodies=(None, None)):
    """The row's extras: its own iterations and launch counts; the block-Jacobi twin's time and
    iterations; and the earlier CG (``cg_solver="warp"``) twin's time, iterations and launch counts
    (``warp_cg_*``), timed interleaved with this row's solver."""

    def extra():
        row = _iteration_stats(step, solver, ctx)
        row.update(_launch_counts(step, solver, ctx, graph_body=bodies[0]))
        if ctx.device == "cpu" and solver._fused_cg and "launches_per_cg_iteration" in row:
            # on CUDA: the search direction is formed in the matvec (no launch of its own), and the
            # while node adds its condition kernel once a trip of 4 iterations (CgWorkspace.unroll)
            row["cuda_graph_nodes_per_cg_iteration"] = (row["launches_per_cg_iteration"]
                                                        - solver._cg_work.stored_direction + 1 / 4)
        if legacy is not None:
            l_step, l_solver = legacy
            for _ in range(2):
                l_step()  # warm up (and on CUDA capture) the twin
            row.update(_launch_counts(l_step, l_solver, ctx, prefix="warp_cg_", graph_body=bodies[1]))
            # interleaved call by call on the same frames (the 2-core CPU's load changes by the
            # second, and the CG iterations by the frame): the twin steps on to this row's frame
            # (consecutive frames: its pose and warm start stay consistent), then both take
            # INTERLEAVED frames in turn
            while l_step.position[0] % l_step.period != step.position[0] % step.period:
                l_step()
            mine, theirs = [], []
            for _ in range(INTERLEAVED):
                mine.append(_timed_call(step, solver, ctx))
                theirs.append(_timed_call(l_step, l_solver, ctx))
            for pre, calls in (("", mine), ("warp_cg_", theirs)):
                ms, its = sum(c[0] for c in calls), sum(c[1] for c in calls)
                row[f"{pre}interleaved_ms_per_step"] = round(ms / len(calls), 3)
                row[f"{pre}interleaved_cg_iterations_per_step"] = round(its / len(calls), 1)
                row[f"{pre}interleaved_ms_per_cg_iteration"] = round(ms / max(its, 1), 4)
            row["speedup_vs_warp_cg"] = round(row["warp_cg_interleaved_ms_per_step"] / row["interleaved_ms_per_step"], 2)
            row["interleaved_timing"] = (f"mean of {INTERLEAVED} frames each, the same frames, call by call in turn; "
                                         + ("this process's CPU time" if ctx.device == "cpu" else "wall clock"))
            if ctx.device == "cpu":
                row.update(_warp_cg_cuda_path_counts(l_step, l_solver, ctx))
        row["outer_iterations"] = solver.config.outer_iterations
        if ctx.device == "cpu":
            row["load_average_1min"] = round(os.getloadavg()[0], 2)  # the 2-core CPU is shared
        row["preconditioner"] = solver.config.preconditioner
        if solver._two_level is not None:
            row["coarse_slices"] = solver._two_level.num_slices
        if jacobi is not None:
            j_step, j_solver = jacobi
            for _ in range(2):
                j_step()  # warm up (and on CUDA capture) the twin
            row.update(_iteration_stats(j_step, j_solver, ctx, calls=4, prefix="jacobi_"))
            row["jacobi_cg_max_iterations"] = j_solver.config.cg_max_iterations * j_solver.config.outer_iterations
            row["speedup_vs_jacobi"] = round(row["jacobi_median_ms"] / row["stats_median_ms"], 2)
            if ctx.device == "cpu":
                row["cpu_speedup_vs_jacobi"] = round(row["jacobi_cpu_ms_per_step"] / row["cpu_ms_per_step"], 2)
        return row

    return extra


def _templates():
    """(label, template): the pipeline's TetGen template of the generated shot's surface, and the
    parametric stick at the recommended resolution."""
    from stickwarp.fem import RECOMMENDED_STICK_RESOLUTION
    from stickwarp.synth.scene import stick_geometry
    from stickwarp.template import StickResolution, make_stick, template_from_mesh

    g = stick_geometry()
    pipeline = template_from_mesh(g.vertices, g.faces, shaft=(g.butt, g.heel), markers=g.markers, resolution="medium")
    small = make_stick(resolution=StickResolution(**RECOMMENDED_STICK_RESOLUTION))
    return [("pipeline template (TetGen of the shot's surface, 'medium')", pipeline),
            ("parametric stick, RECOMMENDED_STICK_RESOLUTION", small)]


@benchmark("fem.step")
def bench_step(ctx: Context) -> list[tuple[str, Case]]:
    cases = []
    try:
        templates = _templates()
    except ImportError:
        templates = []
    for label, tpl in templates:
        bender, step = _template_problem(tpl, ctx.device)
        j_bender, j_step = _template_problem(tpl, ctx.device, BEFORE)
        l_bender, l_step = _template_problem(tpl, ctx.device, LEGACY_CG)
        cases.append(("fem.step", Case(
            fn=step, size=f"{label}, {len(tpl.tets)} tets, {len(tpl.tet_vertices)} nodes, slap shot frames 3-14",
            extra={"tets": len(tpl.tets), "thesis_ms": THESIS_MS, "before": BEFORE},
            extra_fn=_stats_both(ctx, step, bender.solver, (j_step, j_bender.solver), (l_step, l_bender.solver),
                                 (bender._bend_body, l_bender._bend_body)))))

    for target in (QUICK_SIZES if ctx.quick else BEAM_SIZES):
        solver, step, cells = _beam_problem(target, ctx.device)
        jacobi = None
        if ctx.device != "cpu" or solver.num_tets <= JACOBI_MAX_TETS_CPU:
            j_solver, j_step, _ = _beam_problem(target, ctx.device, BEFORE)
            jacobi = (j_step, j_solver)
        l_solver, l_step, _ = _beam_problem(target, ctx.device, LEGACY_CG)
        cases.append(("fem.step", Case(
            fn=step, size=f"box beam 1.45 m, {solver.num_tets} tets ({cells[0]}x{cells[1]}x{cells[2]} cells)",
            extra={"tets": solver.num_tets, "thesis_ms": THESIS_MS, "before": BEFORE if jacobi else None},
            extra_fn=_stats_both(ctx, step, solver, jacobi, (l_step, l_solver)))))
    return cases


#: the CG's absolute tolerances of ``fem.step.tolerance`` (N), and the converged reference's
TOLERANCES_N = (100.0, 200.0, 500.0, 1000.0)
REFERENCE = dict(cg_absolute_tolerance_n=1.0, outer_iterations=2)


def _sequence_results(tpl, device: str, config: dict, calls: int) -> tuple[list[np.ndarray], list[np.ndarray], float]:
    """``calls`` steps of :func:`_template_problem` with ``config`` from its start: the surface
    (Vs, 3) and the A-B / A-C marker angles (deg) after each, and the CG iterations per step."""
    import torch
    import warp as wp

    from stickwarp.measure import bend_angles_deg

    bender, step = _template_problem(tpl, device, config)
    emb = tpl.embed_markers()
    nodes_of = torch.as_tensor(np.asarray(tpl.tets, dtype=np.int64)[np.asarray(emb.tet, dtype=np.int64)])
    bary = torch.as_tensor(np.asarray(emb.bary), dtype=torch.float64)
    names, rest_pts = tpl.marker_points()
    rest = {n: torch.as_tensor(rest_pts[3 * i:3 * i + 3]) for i, n in enumerate(names)}
    surfaces, angles, iterations = [], [], 0
    for _ in range(calls):
        step()
        iterations += sum(bender.solver.last_cg_iterations())
        x = torch.as_tensor(bender.solver.x.numpy(), dtype=torch.float64)
        pts = (bary[..., None] * x[nodes_of]).sum(1).reshape(-1, 3, 3)
        a = bend_angles_deg({n: pts[i] for i, n in enumerate(names)}, rest, [("A", "B"), ("A", "C")])
        surfaces.append(bender.surface.numpy().astype(np.float64))
        angles.append(np.array([float(v) for v in a.values()]))
    return surfaces, angles, iterations / calls


@benchmark("fem.step.tolerance")
def bench_step_tolerance(ctx: Context) -> list[tuple[str, Case]]:
    """The CG's absolute tolerance (``FemConfig.cg_absolute_tolerance_n``) against the step's time
    and its distance from the converged solve, on the pipeline's template along the slap shot's
    frames 3-14 and back (as ``fem.step``). Each row times a step at one tolerance and, from a fresh
    start, runs the sequence twice beside a reference (``REFERENCE``: 1 N, 2 outer iterations) from
    the same start: the surface vertices' RMS and largest distance from the reference's (mm) and
    the largest A-B / A-C angle difference (deg) over those calls. The issue's fit check allows
    2 mm and 0.3 deg against the truth; the template's own discretisation error is 0.27 mm."""
    try:
        tpl = _templates()[0][1]
    except ImportError:
        return []
    calls = 2 * len(SEQUENCE)
    ref_surfaces, ref_angles, _ = _sequence_results(tpl, ctx.device, REFERENCE, calls)
    cases = []
    for tol in TOLERANCES_N:
        _, step = _template_problem(tpl, ctx.device, dict(cg_absolute_tolerance_n=tol))

        def accuracy(tol=tol):
            surfaces, angles, its = _sequence_results(tpl, ctx.device, dict(cg_absolute_tolerance_n=tol), calls)
            d = np.stack([np.linalg.norm(a - b, axis=1) for a, b in zip(surfaces, ref_surfaces)])
            da = np.abs(np.stack(angles) - np.stack(ref_angles))
            return {"cg_iterations_per_step": round(its, 1),
                    "vertex_rms_from_converged_mm": round(float(np.sqrt((d ** 2).mean())) * 1e3, 4),
                    "vertex_max_from_converged_mm": round(float(d.max()) * 1e3, 4),
                    "angle_max_from_converged_deg": round(float(da.max()), 5),
                    "reference": REFERENCE}

        cases.append(("fem.step.tolerance", Case(
            fn=step, size=f"pipeline template, {len(tpl.tets)} tets, slap shot frames 3-14, CG to {tol:g} N",
            extra={"tets": len(tpl.tets), "cg_absolute_tolerance_n": tol, "thesis_ms": THESIS_MS},
            extra_fn=accuracy)))
    return cases


@benchmark("fem.precond")
def bench_precond(ctx: Context) -> list[tuple[str, Case]]:
    import warp as wp

    cases = []
    for label, tpl in _templates():
        bender, step = _template_problem(tpl, ctx.device)
        s = bender.solver
        pc = s._two_level
        r = wp.array(np.random.default_rng(0).standard_normal((s.num_nodes, 3)), dtype=wp.vec3, device=ctx.device)
        z = wp.zeros_like(r)
        size = f"{label}, {len(tpl.tets)} tets, {pc.num_slices} slices"
        cases.append(("fem.precond.apply", Case(fn=lambda pc=pc, r=r, z=z: pc.apply(r, z, z, 1.0, 0.0), size=size,
                                                extra={"tets": len(tpl.tets), "explicit_inverse": pc.explicit_inverse})))
        cases.append(("fem.precond.update", Case(fn=lambda pc=pc, s=s: pc.update(s.x, s._rot[0]), size=size,
                                                 extra={"tets": len(tpl.tets)})))
        cases.append(("fem.matvec", Case(fn=lambda s=s, r=r, z=z: s._matvec(r, z, z, 1.0, 0.0), size=size,
                                         extra={"tets": len(tpl.tets), "kind": "matrix-free"})))
        cases.append(("fem.precond.factor", Case(fn=lambda pc=pc: _coarse_factor(pc), size=size,
                                                 extra={"tets": len(tpl.tets), "explicit_inverse": pc.explicit_inverse,
                                                        "what": "the block Cholesky (one thread) and, on CUDA, the "
                                                                "explicit inverse (6n threads)"})))
        cases.append(("fem.cg.iteration", _cg_iteration_case(ctx, s, size, len(tpl.tets))))
        host = _bend_without_solve(tpl, ctx.device)
        cases.append(("fem.step.host", Case(fn=host, size=size, extra={
            "tets": len(tpl.tets), "what": "TemplateBender.bend without its FemSolver.step (curve resampling and "
                                           "stiffness masks in torch, copies, twist and predictor kernels, embedding)"})))
    return cases


def _coarse_factor(pc) -> None:
    import warp as wp

    from stickwarp.kernels import fem as K

    n = pc.num_slices
    wp.launch(K.fem_coarse_factor_kernel, dim=1, device=pc.device, inputs=[pc.coarse_diag, pc.coarse_off, n],
              outputs=[pc.factor_diag, pc.factor_off])
    if pc.explicit_inverse:
        wp.launch(K.fem_coarse_inverse_kernel, dim=6 * n, device=pc.device, inputs=[pc.factor_diag, pc.factor_off, n],
                  outputs=[pc.inverse])


CG_UNROLL = 10


def _cg_iteration_case(ctx: Context, solver, size: str, tets: int) -> Case:
    """One fused CG iteration (matvec, update, coarse solve + test), the mean of ``CG_UNROLL`` in a
    row: on CUDA a graph of them (what an iteration costs inside the step's graph, less the while
    node's condition kernel), on CPU launched directly. The stopping test is disabled (tolerance
    -1) so that every iteration does its work; the system is the last step's."""
    import warp as wp

    from stickwarp.kernels import fem as K

    (solve,) = solver._cg_solves.values()
    w = solver._cg_work

    def arm():
        # restart the solve with a negative tolerance so it never stops within the unrolled run
        w.work.zero_()
        solve._setup.launch()
        tol = w.scalars[K.CG_TOL : K.CG_TOL + 1]
        solve._coarse.launch()
        tol.fill_(-1.0)
        w.state.assign(np.array([0, 0, 1], dtype=np.int32))

    graph = [None]

    def run():
        arm()
        if ctx.device.startswith("cuda") and solver._graph_ok:
            if graph[0] is None:
                with wp.ScopedCapture(device=ctx.device, force_module_load=False) as cap:
                    for _ in range(CG_UNROLL):
                        solve._iteration()
                graph[0] = cap.graph
            wp.capture_launch(graph[0])
        else:
            for _ in range(CG_UNROLL):
                solve._iteration()

    return Case(fn=run, size=size, extra={"tets": tets, "iterations_per_run": CG_UNROLL,
                                          "what": f"{CG_UNROLL} fused CG iterations (divide by it) + a restart "
                                                  "(memset, setup, coarse solve, 2 small copies)"})


def _bend_without_solve(template, device: str):
    bender, step = _template_problem(template, device)
    bender.solver._step_body = lambda: None  # everything of bend() but the FEM step
    return step


def _delta(T_from: np.ndarray, T_to: np.ndarray):
    d = T_to @ np.linalg.inv(T_from)
    return d[:3, :3], d[:3, 3]


@benchmark("fem.matvec")
def bench_matvec(ctx: Context) -> list[tuple[str, Case]]:
    import warp as wp
    import warp.sparse as wps

    cases = []
    for target in (QUICK_SIZES if ctx.quick else BEAM_SIZES):
        solver, _, cells = _beam_problem(target, ctx.device)
        V = solver.num_nodes
        x = wp.array(np.random.default_rng(0).standard_normal((V, 3)), dtype=wp.vec3, device=ctx.device)
        y = wp.zeros_like(x)
        A = solver.assembled_matrix().tobsr(blocksize=(3, 3))
        A.sort_indices()
        rows = np.repeat(np.arange(V), np.diff(A.indptr))
        bsr = wps.bsr_from_triplets(V, V, wp.array(rows.astype(np.int32), device=ctx.device),
                                    wp.array(A.indices.astype(np.int32), device=ctx.device),
                                    wp.array(A.data.astype(np.float32), dtype=wp.mat33, device=ctx.device))
        size = f"box beam, {solver.num_tets} tets, {V} nodes"
        cases.append(("fem.matvec", Case(fn=lambda s=solver, x=x, y=y: s._matvec(x, y, y, 1.0, 0.0), size=size,
                                         extra={"tets": solver.num_tets, "kind": "matrix-free"})))
        cases.append(("fem.matvec_bsr", Case(fn=lambda b=bsr, x=x, y=y: wps.bsr_mv(b, x, y, alpha=1.0, beta=0.0),
                                             size=size, extra={"tets": solver.num_tets, "kind": "bsr_mv",
                                                               "blocks": int(A.nnz // 9)})))
    return cases


@benchmark("fem.beam")
def bench_beam(ctx: Context) -> list[tuple[str, Value]]:
    from stickwarp.fem.checks import cantilever_check

    rows = []
    for n in ((2, 4) if ctx.quick else (2, 4, 6, 8, 10, 12, 14)):
        r = cantilever_check(n, device=ctx.device)
        rows.append(("fem.beam", Value(value=round(r.ratio, 4), unit="FEM / Euler-Bernoulli tip deflection",
                                       size=f"{r.cells[0]}x{r.cells[1]}x{r.cells[2]} cells, {r.tets} tets, L/h 20",
                                       extra={"tets": r.tets, "cg_iterations": r.cg_iterations,
                                              "seconds": round(r.seconds, 3)})))
    return rows


@benchmark("fem.step.kernels")
def bench_step_kernels(ctx: Context) -> list[tuple[str, Value]]:
    """CUDA only: where one FEM step's GPU time goes, per kernel (Warp's activity timing of the
    launches of ``TemplateBender.bend``'s graph body run directly, not as the graph: a kernel's time is its own, without the graph's
    node overhead; the CG loop tests the host every ``cg_check_every`` iterations). The pipeline
    template and the recommended stick, after the usual warm-up frames; one frame each."""
    import warp as wp

    if not ctx.device.startswith("cuda"):
        return []
    rows = []
    for label, tpl in _templates():
        bender, step = _template_problem(tpl, ctx.device)
        for _ in range(3):
            step()
        solver = bender.solver
        wp.synchronize_device(ctx.device)
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_MEMSET | wp.TIMING_MEMCPY)
        bender._bend_body()
        results = wp.timing_end()
        per, count = {}, {}
        for r in results:
            per[r.name] = per.get(r.name, 0.0) + r.elapsed
            count[r.name] = count.get(r.name, 0) + 1
        top = dict(sorted(((k, round(v, 4)) for k, v in per.items()), key=lambda kv: -kv[1]))
        rows.append(("fem.step.kernels", Value(
            value=round(sum(per.values()), 4), unit="ms of GPU time, all kernels and memory operations of one step",
            size=f"{label}, {len(tpl.tets)} tets", extra={"tets": len(tpl.tets),
                                                            "cg_iterations": sum(solver.last_cg_iterations()),
                                                            "ms_by_kernel": top, "launches_by_kernel": count})))
    return rows
