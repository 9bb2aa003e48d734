"""The benchmark harness: named benchmarks, warm-up, synchronised timing, results as JSON.

A benchmark is a function registered with :func:`benchmark`; it receives a :class:`Context` and
returns a :class:`Case`: the callable to time, optionally the peer's callable (OpenCV, Open3D ...),
and the labels of the result row. The harness warms both up, synchronises the device around
every run, and reports medians and the speedup ``peer_median_ms / median_ms`` from the same run.
Benchmarks that report a throughput instead (``value``) return a :class:`Value`.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable
from typing import Any

__all__ = ["Case", "Value", "Context", "benchmark", "REGISTRY", "time_callable", "warp_kernel_profile"]


@dataclasses.dataclass
class Context:
    """What a benchmark may use: the resolved device and the run's options."""

    device: str
    runs: int = 30
    warmup: int = 3
    quick: bool = False  # smaller sizes, for a smoke run on a 2-core CPU

    def synchronize(self) -> None:
        synchronize(self.device)


@dataclasses.dataclass
class Case:
    """One timed comparison.

    Attributes:
        fn: the stickwarp code path to time (no arguments; must do the real work each call).
        size: what one run processes, in words (``"672x608 stereo pair, 100k points"``).
        peer_fn: the peer's code path on the same inputs, or ``None``.
        peer: the peer's name (``"open3d registration_icp (cpu)"``), or ``None``.
        extra: further fields for the result row (iterations, tet count ...).
        extra_fn: called once after timing; its dict is merged into the row (e.g. CG iterations).
    """

    fn: Callable[[], Any]
    size: str
    peer_fn: Callable[[], Any] | None = None
    peer: str | None = None
    peer_runs: int | None = None
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)
    extra_fn: Callable[[], dict[str, Any]] | None = None


@dataclasses.dataclass
class Value:
    """A benchmark that reports one figure (e.g. shots per hour) rather than a time."""

    value: float
    unit: str
    size: str
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)


REGISTRY: dict[str, Callable[[Context], Case | Value | list[tuple[str, Case | Value]]]] = {}


def benchmark(name: str) -> Callable:
    """Register ``fn(ctx) -> Case | Value | [(name, Case | Value), ...]`` under ``name``."""

    def register(fn: Callable) -> Callable:
        if name in REGISTRY:
            raise ValueError(f"benchmark {name!r} registered twice")
        REGISTRY[name] = fn
        return fn

    return register


def synchronize(device: str) -> None:
    if device.startswith("cuda"):
        import torch
        import warp as wp

        torch.cuda.synchronize(device)
        wp.synchronize_device(device)


def time_callable(fn: Callable[[], Any], *, device: str, runs: int, warmup: int) -> list[float]:
    """Times ``fn`` ``runs`` times after ``warmup`` calls; milliseconds, device synchronised."""
    for _ in range(warmup):
        fn()
    synchronize(device)
    times = []
    for _ in range(runs):
        synchronize(device)
        start = time.perf_counter()
        fn()
        synchronize(device)
        times.append((time.perf_counter() - start) * 1e3)
    return times


def warp_kernel_profile(fn: Callable[[], Any], *, device: str, top: int = 12) -> dict[str, Any]:
    """CUDA: one call of ``fn`` (warmed up by the caller) under Warp's activity timing: the GPU time
    of its Warp kernels, memsets and copies (torch's ops are not seen), by kernel, beside the call's
    wall clock under the timing; a GPU time far under the wall clock is a host-bound call (launches,
    syncs). Run launches directly, not as a CUDA graph: a graph's nodes are timed as one."""
    import warp as wp

    synchronize(device)
    start = time.perf_counter()
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_MEMSET | wp.TIMING_MEMCPY)
    fn()
    results = wp.timing_end(synchronize=True)
    synchronize(device)
    wall = (time.perf_counter() - start) * 1e3
    per: dict[str, float] = {}
    count: dict[str, int] = {}
    for r in results:
        key = r.name.replace("forward kernel ", "").rsplit("_", 1)[0]
        per[key] = per.get(key, 0.0) + r.elapsed
        count[key] = count.get(key, 0) + 1
    order = sorted(per, key=lambda k: -per[k])[:top]
    return {"gpu_ms": round(sum(per.values()), 4), "wall_ms_under_timing": round(wall, 4),
            "launches": sum(count.values()), "ms_by_kernel": {k: round(per[k], 4) for k in order},
            "launches_by_kernel": {k: count[k] for k in order}}


def run_case(name: str, case: Case | Value, ctx: Context) -> dict[str, Any]:
    """Runs one case and returns its result row (perf-format)."""
    if isinstance(case, Value):
        return {"name": name, "size": case.size, "value": case.value, "unit": case.unit, **case.extra}
    times = time_callable(case.fn, device=ctx.device, runs=ctx.runs, warmup=ctx.warmup)
    row: dict[str, Any] = {
        "name": name,
        "size": case.size,
        "median_ms": round(statistics.median(times), 4),
        "min_ms": round(min(times), 4),
        "max_ms": round(max(times), 4),
        "runs": len(times),
    }
    if case.peer_fn is not None:
        peer_runs = case.peer_runs or max(3, min(ctx.runs, 10))
        # synchronised on the run's device too: a peer may be a GPU path (the torch reference ...)
        peer_times = time_callable(case.peer_fn, device=ctx.device, runs=peer_runs, warmup=1)
        row["peer"] = case.peer
        row["peer_median_ms"] = round(statistics.median(peer_times), 4)
        row["peer_runs"] = peer_runs
        row["speedup"] = round(row["peer_median_ms"] / row["median_ms"], 2)
    row.update(case.extra)
    if case.extra_fn is not None:
        row.update(case.extra_fn())
    return row
