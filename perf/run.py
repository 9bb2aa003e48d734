"""Run named benchmarks and write the results in the perf format (shared/spec/perf-format.md).

    python perf/run.py --device cuda motion.stage fem.step
    python perf/run.py --list
    python perf/run.py --device cpu --quick all --out perf/results/2026-12-12-cpu.json

Benchmarks live in perf/benchmarks/<stage>.py and register themselves with
``@benchmark("stage.name")``; this runner imports them all.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import os
import platform
import pkgutil
import sys
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from harness import REGISTRY, Context, run_case  # noqa: E402


def load_benchmarks() -> None:
    import benchmarks

    for info in pkgutil.iter_modules(benchmarks.__path__):
        importlib.import_module(f"benchmarks.{info.name}")


def versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {}
    for key, dist in [("stickwarp", "stickwarp"), ("warp", "warp-lang"), ("torch", "torch"),
                      ("kornia", "kornia"), ("opencv", "opencv-python-headless"), ("open3d", "open3d"),
                      ("numpy", "numpy")]:
        try:
            out[key] = md.version(dist)
        except md.PackageNotFoundError:
            pass
    return out


def device_name(device: str) -> tuple[str, str]:
    """(long name for the JSON, short name for the file name)."""
    if device.startswith("cuda"):
        import torch

        name = torch.cuda.get_device_name(device)
        short = next((s for s in ("h100", "h200", "a100", "l40", "a10") if s in name.lower()), "cuda")
        return name, short
    return platform.processor() or platform.machine(), "cpu"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("names", nargs="*", help="benchmark names, prefixes (fem) or 'all'")
    parser.add_argument("--device", default="auto", help="cpu, cuda or auto")
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="smaller sizes (smoke run)")
    parser.add_argument("--out", type=Path, help="JSON file (default: perf/results/<date>-<device>.json)")
    parser.add_argument("--list", action="store_true")
    args = parser.parse_args(argv)

    load_benchmarks()
    if args.list or not args.names:
        print("\n".join(sorted(REGISTRY)))
        return 0
    # in the order asked (the most wanted first: a device call may be cut short), each once
    wanted = sorted(REGISTRY) if args.names == ["all"] else list(dict.fromkeys(
        n for a in args.names for n in sorted(REGISTRY) if n == a or n.startswith(a + ".")))
    unknown = [a for a in args.names if a != "all" and not any(n == a or n.startswith(a + ".") for n in REGISTRY)]
    if unknown:
        print(f"unknown benchmark(s): {', '.join(unknown)}; --list shows them", file=sys.stderr)
        return 2

    from stickwarp.device import resolve_device

    device = resolve_device(args.device)
    ctx = Context(device=device, runs=args.runs, warmup=args.warmup, quick=args.quick)
    long_name, short = device_name(device)
    today = datetime.date.today().isoformat()
    out = args.out or HERE / "results" / f"{today}-{short}.json"
    command = "python perf/run.py " + " ".join(argv if argv is not None else sys.argv[1:])
    results = []
    failed = []
    for name in wanted:
        try:  # one broken benchmark must not cost the others' figures (device time is scarce)
            produced = REGISTRY[name](ctx)
            cases = produced if isinstance(produced, list) else [(name, produced)]
            for case_name, case in cases:
                row = run_case(case_name, case, ctx)
                results.append(row)
                print(json.dumps(row), flush=True)
                # written after every row: a run cut short (a device time limit) keeps what it measured
                write_results(out, results, long_name=long_name, today=today, command=command)
        except Exception:  # noqa: BLE001 - reported, and the run goes on
            failed.append(name)
            print(f"benchmark {name} failed:\n{traceback.format_exc()}", file=sys.stderr, flush=True)
    if results:
        print(f"wrote {out}")
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


def write_results(out: Path, results: list[dict], *, long_name: str, today: str, command: str) -> None:
    """Writes (atomically) the results document; rows already in ``out`` of other (name, size) stay."""
    doc = {
        "format": "stickwarp-perf/1",
        "date": today,
        "device": long_name,
        "cpu": f"{os.cpu_count()} cores",
        "versions": versions(),
        "command": command,
        "results": results,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():  # one file per day and device: merge, newest row of a (name, size) wins
        old = json.loads(out.read_text())
        keys = {(r["name"], r.get("size")) for r in results}
        doc["results"] = [r for r in old.get("results", []) if (r["name"], r.get("size")) not in keys] + results
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(out)


if __name__ == "__main__":
    raise SystemExit(main())
