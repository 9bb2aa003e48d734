"""CPU threading of the motion stage: whole images per thread, torch's intra-op threads off.

On the shared 2-core machine, torch's OpenMP intra-op parallelism costs far more than it brings
for the stage's many small ops: every op ends at a barrier, and when the machine is busy one of
the two team threads is often descheduled, so the other spins or sleeps until it returns. Measured
on the stage at load ~4.7: 1.3 s per frame with two OpenMP threads per op, 0.5 s with one, for
the same work. So the stage runs each camera (image) in its own Python thread (Warp CPU launches
and torch ops release the GIL) with intra-op threads set to 1, and restores the setting after.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import torch

__all__ = ["single_threaded", "ImagePool"]


@contextlib.contextmanager
def single_threaded(device: torch.device | str) -> Iterator[None]:
    """On CPU, torch's intra-op threads at 1 inside the block (restored after); no-op elsewhere."""
    if torch.device(device).type != "cpu":
        yield
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


class ImagePool:
    """A small thread pool (one worker per core, at most ``max_workers``) made on first use."""

    def __init__(self, max_workers: int = 2, name: str = "stickwarp-motion"):
        self.max_workers = max(1, min(int(max_workers), os.cpu_count() or 1))
        self.name = name
        self._pool: ThreadPoolExecutor | None = None

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> list[Any]:
        """``[fn(i) for i in items]`` over the workers (exceptions re-raised here)."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=self.max_workers, thread_name_prefix=self.name)
        return list(self._pool.map(fn, items))
