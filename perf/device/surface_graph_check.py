"""CUDA check of the surface fit's graph plan against its launched path on a generated shot: the
pipeline runs the same frames with ``_SURFACE_FIT_GRAPH`` on (the default on CUDA since 2026-12-25), off, and
off with the vertex fit's graphs off too, and the first
frame whose status or bend row differs is printed with the surface fit's figures of both runs.

    python3 perf/device/surface_graph_check.py [--frames 24] [--shot slap] [--seed 0]
"""
from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--shot", default="slap")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cuda")
    args = ap.parse_args()
    import numpy as np
    import stickwarp.bendfit.surface as S
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot
    from stickwarp.synth import generate_shot

    config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, write_stage_data=False))
    with tempfile.TemporaryDirectory() as tmp:
        shot = Path(tmp) / "shot"
        generate_shot(shot, shot=args.shot, seed=args.seed, frames=args.frames, device=args.device)
        rows = {}
        for name, graph, vertex in (("graph", True, None), ("launched", False, None), ("no graphs", False, False)):
            S._SURFACE_FIT_GRAPH, S._VERTEX_FIT_FUSED = graph, vertex
            S._SURFACE_FIT_PLANS.clear()
            S._VERTEX_FIT_PLANS.clear()
            per = rows[name] = []
            times, last = [], [time.perf_counter()]

            def on_frame(frame, per=per, times=times, last=last):
                now = time.perf_counter()
                if frame.index >= 8:
                    times.append((1e3 * (now - last[0]), frame.stage_ms.get("curve", float("nan"))))
                last[0] = now
                q = frame.quality
                per.append((frame.index, frame.status, round(q.get("surface_start", -1), 3),
                            round(q.get("surface_inliers", -1), 1), round(q.get("surface_rms_m", -1) * 1e3, 4),
                            round(q.get("surface_fit_used", -1), 1), frame.data.get("surface_fits") and
                            [round(float(f.cost), 4) for f in frame.data["surface_fits"]]))

            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                run_shot(shot, Path(tmp) / name.replace(" ", "_"), config=config, device=args.device, on_frame=on_frame)
            med = [float(np.median([t[k] for t in times])) if times else float("nan") for k in (0, 1)]
            print(f"== {name}: frame {med[0]:.1f} ms, curve stage {med[1]:.1f} ms (medians from frame 8)")
            print(f"== {name}: {sum(r[1] == 'ok' for r in per)}/{len(per)} ok; warnings: "
                  f"{sorted({str(w.message)[:160] for w in caught})}")
            bend = (Path(tmp) / name.replace(" ", "_") / "bend.csv").read_text().splitlines()
            rows[name + " csv"] = bend
        for other in ("launched", "no graphs"):
            for a, b in zip(rows["graph"], rows[other]):
                if a != b:
                    print(f"first difference graph vs {other}: frame {a[0]}\n  graph    {a}\n  {other:8s} {b}")
                    break
            else:
                print(f"graph vs {other}: the same figures on every frame")
            same = sum(x == y for x, y in zip(rows["graph csv"], rows[other + " csv"]))
            print(f"bend.csv rows equal graph vs {other}: {same}/{len(rows['graph csv'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
