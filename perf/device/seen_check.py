"""The seen-through count's cost on the GPU: the pipeline's frame with the weight at 0 and at 1 (this
tree, one process, one machine), and SeenThrough.count_cloud alone on a frame's cloud.
    python perf/device/seen_check.py [--device cuda]   (prints JSON lines)"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.pipeline import _quiet_config, timed_run  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--count-only", action="store_true", help="only the count's own time")
    args = ap.parse_args()
    import numpy as np
    import torch

    from stickwarp.bendfit.visibility import SeenThrough
    from stickwarp.io import open_shot
    from stickwarp.pipeline.loop import load_template
    from stickwarp.synth import generate_shot, read_truth

    with tempfile.TemporaryDirectory(prefix="stickwarp-seen-") as tmp:
        shot = Path(tmp) / "slap-seed0"
        generate_shot(shot, shot="slap", seed=0, frames=args.frames, device=args.device)
        for weight in () if args.count_only else (0.0, 1.0, 0.0, 1.0):  # twice each, interleaved
            base = _quiet_config()
            config = dataclasses.replace(base, run=dataclasses.replace(base.run, surface_fit_seen_through_weight=weight))
            r = timed_run(shot, Path(tmp) / f"out{weight}", args.device, config=config)
            print(json.dumps({"weight": weight, "steady_ms_per_frame": round(r["steady_ms_per_frame"], 3),
                              "curve_ms": r["stage_median_ms"]["curve"], "frames_ok": r["frames_ok"]}), flush=True)
        # the count alone: a frame's cloud (~100k points), two posed surfaces (the true one, moved 2 cm)
        s = open_shot(shot)
        template = load_template(s, "medium")
        truth = read_truth(Path(tmp) / "slap-seed0_truth")
        dev = torch.device(args.device)
        v = torch.as_tensor(truth.vertices[10], dtype=torch.float64, device=dev)
        surfaces = [v, v + torch.tensor([0.0, 0.0, 0.02], dtype=torch.float64, device=dev)]
        from stickwarp.io.ply import read_ply  # the frame's cloud file

        points = torch.as_tensor(read_ply(shot / "clouds" / "000010.ply")[0], dtype=torch.float32, device=dev)
        eye = torch.as_tensor(np.asarray(s.rig.left.center, np.float64), device=dev)
        st = SeenThrough(torch.as_tensor(np.asarray(template.surface_faces)), v.shape[0], dev)
        for _ in range(5):
            counts = st.count_cloud(points, surfaces, eye)
        sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
        sync()
        t0 = time.perf_counter()
        for _ in range(50):
            counts = st.count_cloud(points, surfaces, eye)
        sync()
        ms = (time.perf_counter() - t0) / 50 * 1e3
        print(json.dumps({"count_cloud_ms": round(ms, 3), "points": int(points.shape[0]), "surfaces": 2,
                          "counts": counts.tolist()}), flush=True)


if __name__ == "__main__":
    main()
