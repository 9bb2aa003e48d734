"""The glove pick on a device without pytest (the lean wheel pack has no open3d for the test suite).

    python3 perf/device/glove_check.py --device cuda --frames 14

``glove_spread`` on the unit test's synthetic glove against its CPU result, then a generated slap shot
through the pipeline: per frame the pick's quality figures, and every warning (a failing surface fit
falls back to the curve with a RuntimeWarning).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def main() -> None:
    import numpy as np
    import torch

    from stickwarp.bendfit import surface as S
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot
    from stickwarp.synth import generate_shot

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--frames", type=int, default=14)
    args = ap.parse_args()
    rng = np.random.default_rng(3)
    theta = rng.uniform(-0.5 * math.pi, 0.5 * math.pi, 400)
    z, r = rng.uniform(-0.05, 0.15, 400), 0.05 + rng.normal(0.0, 0.0015, 400)
    pts = np.stack([r * np.sin(theta), -r * np.cos(theta), z], 1)

    def spread(dev):
        dt = torch.float64
        b = torch.tensor([0.0] * 6 + [0.05, 0.55], dtype=dt, device=dev)
        zero = torch.zeros((), dtype=dt, device=dev)
        fits = [S.SurfaceFit(torch.eye(3, dtype=dt, device=dev), torch.tensor([dx, 0.0, 0.0], dtype=dt, device=dev), b,
                             torch.zeros((1, 3), dtype=dt, device=dev), zero, zero) for dx in (0.0, 0.01, 0.02)]
        s, c = S.glove_spread(torch.as_tensor(pts, device=dev), fits, length_m=1.45)
        return s.cpu().numpy(), c.cpu().numpy()

    (s_dev, c_dev), (s_cpu, c_cpu) = spread(args.device), spread("cpu")
    print("glove_spread", args.device, s_dev.round(6).tolist(), c_dev.tolist(), "cpu", s_cpu.round(6).tolist(),
          c_cpu.tolist(), "max diff", float(np.abs(s_dev - s_cpu).max()))
    rows = []
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        shot = Path(tmp) / "slap-seed0"
        generate_shot(shot, shot="slap", seed=0, frames=args.frames, device=args.device)
        config = PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False, write_stage_data=False))
        run_shot(shot, Path(tmp) / "out", device=args.device, config=config,
                 on_frame=lambda f: rows.append((f.index, f.status, f.quality.get("surface_pick_glove"),
                                                 f.quality.get("surface_glove_spread_mm"), f.quality.get("surface_start"))))
    for row in rows:
        print(*row)
    print("warnings:", [str(w.message)[:200] for w in caught if issubclass(w.category, RuntimeWarning)])


if __name__ == "__main__":
    main()
