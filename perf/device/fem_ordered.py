"""The FEM's ordered sums (``FemSolver(ordered_sums=...)``, CUDA's default) against its float atomics,
on the pipeline's template through the slap shot's frames (``fem.step``'s first row: one frame's
change a call, warm start, one graph replay on CUDA): the step's time both ways, timed interleaved in
one process, and whether two benders built alike give the same bits frame after frame (surface and
CG iterations). Prints one JSON line.
    python perf/device/fem_ordered.py [--device cuda] [--calls 26] [--repeats 30]"""
from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import fem as B  # noqa: E402
from harness import synchronize  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--calls", type=int, default=len(B.SEQUENCE) + 4, help="frames compared between two benders")
    ap.add_argument("--repeats", type=int, default=30, help="timed steps of each variant (interleaved)")
    args = ap.parse_args()
    import warp as wp

    wp.config.log_level = wp.LOG_ERROR
    import stickwarp.fem.fit as F
    from stickwarp.fem.solver import FemSolver

    label, tpl = B._templates()[0]
    benders = {}
    for ordered in (False, True):
        F.FemSolver = functools.partial(FemSolver, ordered_sums=ordered)
        benders[ordered] = [B._template_problem(tpl, args.device) for _ in range(2)]
    F.FemSolver = FemSolver
    report = {"template": label, "tets": len(tpl.tets), "nodes": len(tpl.tet_vertices), "device": args.device}
    for ordered, pair in benders.items():
        assert pair[0][0].solver.ordered_sums == ordered
        frames_equal, first_diff, iters = 0, None, []
        for c in range(args.calls):
            outs = []
            for bender, step in pair:
                step()
                outs.append((bender.surface.numpy().copy(), bender.solver.last_cg_iterations()))
            (sa, ia), (sb, ib) = outs
            iters.append(sum(ia))
            if (sa == sb).all() and ia == ib:
                frames_equal += 1
            elif first_diff is None:
                first_diff = {"call": c, "max_abs_m": float(abs(sa - sb).max()), "iterations": [ia, ib]}
        key = "ordered" if ordered else "atomics"
        report[key] = {"frames_equal": f"{frames_equal}/{args.calls}", "first_differing": first_diff,
                       "cg_iterations_median": statistics.median(iters)}
    # interleaved timing: one step of each variant in turn, synchronised around each
    times = {False: [], True: []}
    for r in range(args.repeats + 3):
        for ordered in (False, True):
            _, step = benders[ordered][0]
            synchronize(args.device)
            t0 = time.perf_counter()
            step()
            synchronize(args.device)
            if r >= 3:  # warm-up
                times[ordered].append((time.perf_counter() - t0) * 1e3)
    for ordered, t in times.items():
        report["ordered" if ordered else "atomics"]["step_median_ms"] = round(statistics.median(t), 4)
    report["ordered_over_atomics"] = round(report["ordered"]["step_median_ms"] / report["atomics"]["step_median_ms"], 3)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
