"""Two runs of the pipeline on the same generated shot and device: do their bend.csv rows agree to
the last digit (#7: "two runs with the same inputs and seed on the same device give identical
bend.csv")? Prints one JSON line: rows equal, the first differing frame, the largest angle
difference (deg) and the status rows that differ; with ``--stage-data`` the runs write each frame's
stage arrays and the line also names, for the first frames, the arrays that differ (largest absolute
difference): where the two runs part.
    python perf/device/determinism_check.py [--device cuda] [--frames 16] [--shot slap] [--seed 0] [--stage-data]"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.pipeline import _generated, _quiet_config  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--shot", default="slap")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--root", type=Path, default=None)
    ap.add_argument("--stage-data", action="store_true", help="write and compare the frames' stage arrays")
    ap.add_argument("--inside", action="store_true",
                    help="also record every tensor of the frame's data after each stage of the first frames and "
                         "name, per stage, those that differ between the runs (where they part, inside a frame)")
    args = ap.parse_args()
    import warp as wp

    wp.config.log_level = wp.LOG_ERROR
    from stickwarp.pipeline import run_shot

    root = args.root or Path(tempfile.mkdtemp())
    _, shot_dir, _ = _generated(args.shot, args.seed, args.frames, args.device, root)
    rows = []
    records: list[dict] = []
    if args.inside:
        import torch

        from stickwarp.pipeline import stages as ST

        def wrap(name):
            inner = getattr(ST.Pipeline, name)

            def run(self, frame, *a, **k):
                inner(self, frame, *a, **k)
                if frame.index < 3:
                    records[-1][(frame.index, name)] = {
                        key: v.detach().to("cpu", copy=True) for key, v in frame.data.items()
                        if isinstance(v, torch.Tensor)}
            setattr(ST.Pipeline, name, run)

        for name in ("_motion", "_align", "_skeleton", "_curve", "_fem", "_measure"):
            wrap(name)
    for k in range(2):
        records.append({})
        out = root / f"determinism_run{k}"
        cfg = _quiet_config()
        if args.stage_data:
            cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, write_stage_data=True))
        run_shot(shot_dir, out, device=args.device, config=cfg)
        with open(out / "bend.csv", newline="") as fh:
            rows.append(list(csv.DictReader(fh)))
    a, b = rows
    differ = [i for i, (x, y) in enumerate(zip(a, b)) if x != y]
    worst = 0.0
    for x, y in zip(a, b):
        for key in ("angle_A_B_deg", "angle_A_C_deg"):
            try:
                worst = max(worst, abs(float(x[key]) - float(y[key])))
            except ValueError:
                pass
    report = {"device": args.device, "frames": len(a), "rows_equal": len(a) - len(differ),
              "first_differing_frame": differ[0] if differ else None, "max_angle_diff_deg": worst,
              "status_differs": [i for i in differ if a[i]["status"] != b[i]["status"]]}
    if args.stage_data:
        import numpy as np

        arrays = {}
        for i in range(min(3, len(a))):
            name = f"{i:06d}.npz"
            x, y = np.load(root / "determinism_run0" / "frames" / name), np.load(root / "determinism_run1" / "frames" / name)
            arrays[i] = {k: (float(np.abs(x[k].astype(float) - y[k].astype(float)).max()) if x[k].shape == y[k].shape
                             else "shape " + str(x[k].shape) + " " + str(y[k].shape))
                         for k in x.files if not np.array_equal(x[k], y[k])}
        report["differing_arrays"] = arrays
    if args.inside:
        inside = {}
        for key in records[0]:
            x, y = records[0][key], records[1].get(key, {})
            bad = {}
            for name, t in x.items():
                u = y.get(name)
                if u is None or u.shape != t.shape:
                    bad[name] = "missing or shape"
                elif not torch.equal(t, u):
                    bad[name] = float((t.double() - u.double()).abs().max())
            inside[f"frame {key[0]} after {key[1]}"] = bad
        report["inside"] = inside
    print(json.dumps(report))


if __name__ == "__main__":
    main()
