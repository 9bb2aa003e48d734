"""Which call of the surface fit's functions first gives other bits on a second run of the first
frame (CUDA determinism hunt): runs frame 0 of generated slap seed 0 twice, records the tensor outputs
of every call of the listed functions of stickwarp.bendfit.surface, prints the first that differ.
    python perf/device/surface_determinism.py [--device cuda]"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.pipeline import _generated, _quiet_config  # noqa: E402

NAMES = ("fit_to_vertices", "scaled_start", "profile_starts", "deform_template", "fit_surface_bend", "centreline",
         "glove_spread", "surface_normals", "hand_zones")


def _tensors(x, out, prefix):
    import torch

    if isinstance(x, torch.Tensor):
        out[prefix] = x.detach().to("cpu", copy=True)
    elif dataclasses.is_dataclass(x):
        for f in dataclasses.fields(x):
            _tensors(getattr(x, f.name), out, f"{prefix}.{f.name}")
    elif isinstance(x, (tuple, list)):
        for i, v in enumerate(x):
            _tensors(v, out, f"{prefix}[{i}]")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda")
    args = ap.parse_args()
    import torch
    import warp as wp

    wp.config.log_level = wp.LOG_ERROR
    import stickwarp.bendfit.surface as S
    from stickwarp.pipeline import run_shot, stages as ST

    calls: list = []
    for name in NAMES:
        inner = getattr(S, name)

        def wrapped(*a, _inner=inner, _name=name, **k):
            result = _inner(*a, **k)
            rec = {}
            _tensors(result, rec, _name)
            calls.append((_name, rec))
            return result
        setattr(S, name, wrapped)
    root = Path(tempfile.mkdtemp())
    _, shot_dir, _ = _generated("slap", 0, 2, args.device, root)
    runs = []
    for k in range(2):
        calls.clear()
        run_shot(shot_dir, root / f"run{k}", device=args.device, config=_quiet_config(), frames=(0, 1))
        runs.append(list(calls))
    first = None
    for i, ((na, ra), (nb, rb)) in enumerate(zip(*runs)):
        bad = {key: float((t.double() - rb[key].double()).abs().max()) for key, t in ra.items()
               if key in rb and t.shape == rb[key].shape and not torch.equal(t, rb[key])}
        if bad and first is None:
            first = {"call": i, "function": na, "differ": bad,
                     "calls_before": [n for n, _ in runs[0][:i]]}
    print(json.dumps({"calls": [len(r) for r in runs], "first_differing": first}))


if __name__ == "__main__":
    main()
