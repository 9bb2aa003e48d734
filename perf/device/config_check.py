"""``pipeline.frame``'s timed run with the defaults and with other configs, alternated on one shot.

    python3 perf/device/config_check.py --device cuda --frames 40 --out OUT/config_check.json CONFIG.toml ...

One generated standard shot (slap seed 0), then A B A B ...: the defaults and each config file
(``perf/benchmarks/pipeline.py``'s ``timed_run``, views off), so that a config's cost in ms per frame
is read against the defaults' on the same machine in the same call.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def main() -> None:
    from pipeline import _config_file, timed_run

    from stickwarp.synth import generate_shot

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("configs", nargs="+", type=Path)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="stickwarp-cfg-") as tmp:
        shot = Path(tmp) / "slap-seed0"
        generate_shot(shot, shot="slap", seed=0, frames=args.frames, device=args.device)
        for r in range(args.rounds):
            for name in [None, *args.configs]:
                config = _config_file(name)
                fig = timed_run(shot, Path(tmp) / f"out{r}-{name.stem if name else 'defaults'}", args.device,
                                config=config)
                row = {"config": str(name) if name else "defaults", "round": r,
                       "steady_ms_per_frame": round(fig["steady_ms_per_frame"], 3),
                       "stage_median_ms": fig.get("stage_median_ms"), "frames_ok": fig.get("frames_ok")}
                rows.append(row)
                print(json.dumps(row), flush=True)
                if args.out:
                    args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
