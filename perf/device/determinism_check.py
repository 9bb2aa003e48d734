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

        from stickwarp.bendfit.stage import BendFitStage
        from stickwarp.fem.fit import TemplateBender
        from stickwarp.pipeline import refine as RF
        from stickwarp.pipeline import stages as ST
        from stickwarp.skeleton.stage import SkeletonStage

        calls = {"n": 0}

        def grab(x, out, prefix, depth=0):
            """Copies of the tensors (and Warp arrays) in x: a tensor, a sequence, or an object's
            attributes (two levels)."""
            if isinstance(x, torch.Tensor):
                out[prefix] = x.detach().to("cpu", copy=True)
            elif isinstance(x, wp.array):
                out[prefix] = torch.from_numpy(x.numpy().copy())
            elif isinstance(x, (tuple, list)) and depth < 3:
                for i, v in enumerate(x):
                    grab(v, out, f"{prefix}[{i}]", depth + 1)
            elif hasattr(x, "__dict__") and depth < 2 and type(x).__module__.startswith("stickwarp"):
                for key, v in vars(x).items():
                    grab(v, out, f"{prefix}.{key}", depth + 1)

        def wrap(owner, name, label, frame_arg):
            inner = getattr(owner, name)

            def run(*a, **k):
                result = inner(*a, **k)
                frame = a[1] if frame_arg else None
                index = frame.index if frame is not None else current["frame"]
                if index < 3:
                    rec = {}
                    if frame is not None:
                        for key, v in frame.data.items():
                            grab(v, rec, f"data.{key}")
                    else:
                        grab(result, rec, "out")
                    calls["n"] += 1
                    records[-1][(index, calls["n"], label)] = rec
                return result
            setattr(owner, name, run)

        current = {"frame": 0}
        stage_names = ("_motion", "_align", "_skeleton", "_curve", "_fem", "_measure")
        for name in stage_names:
            inner_stage = getattr(ST.Pipeline, name)

            def staged(self, frame, *a, _inner=inner_stage, **k):
                current["frame"] = frame.index
                return _inner(self, frame, *a, **k)
            setattr(ST.Pipeline, name, staged)
            wrap(ST.Pipeline, name, "after " + name, True)
        # the calls inside the stages, in order
        wrap(SkeletonStage, "run", "skeleton.run", False)
        wrap(BendFitStage, "run", "curve.run", False)
        wrap(ST.Pipeline, "skin", "skin", False)
        wrap(RF, "refine_visible", "refine_visible", False)
        wrap(TemplateBender, "bend", "fem.bend", False)
    for k in range(2):
        records.append({})
        if args.inside:
            calls["n"] = 0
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
        # the first record (frame, call, label) whose tensors differ, and what differs there
        inside = {}
        for key in sorted(records[0]):
            x, y = records[0][key], records[1].get(key, {})
            bad = {}
            for name, t in x.items():
                u = y.get(name)
                if u is None or u.shape != t.shape or u.dtype != t.dtype:
                    bad[name] = "missing or shape"
                elif not torch.equal(t, u) and not (t.is_floating_point() and torch.equal(t.isnan(), u.isnan())
                                                   and torch.equal(t.nan_to_num(), u.nan_to_num())):
                    bad[name] = float((t.double() - u.double()).abs().max())
            inside[f"frame {key[0]} call {key[1]} {key[2]}"] = bad
        first = next((k for k, v in inside.items() if v), None)
        report["inside_first_differing"] = first
        report["inside"] = {k: dict(list(v.items())[:40]) for k, v in inside.items()}
    print(json.dumps(report))


if __name__ == "__main__":
    main()
