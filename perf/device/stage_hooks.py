"""Per-stage hooks of the device tools: every stage of each new :class:`~stickwarp.pipeline.stages.Pipeline`
timed over the steady frames, synchronised on CUDA (``step_times.py``, ``sync_sites.py``)."""
from __future__ import annotations

import contextlib
import time
from collections.abc import Callable


def wrap_stages(start: int, wall: dict, state: dict, *, cuda: bool, record: bool = False, sync_debug: bool = False,
                on_first_steady: Callable[[], None] | None = None) -> None:
    """From frame ``start`` on, each stage call is timed into ``wall[name]`` (ms, a list per stage),
    with ``state["stage"]`` its name while it runs. On CUDA the device is synchronised before and
    after; ``record``: inside ``torch.profiler.record_function("stage.NAME")`` (its range holds the
    closing synchronisation, so the stage's kernels start inside it); ``sync_debug``: torch's sync
    debug mode on while the stage runs (off before the closing synchronisation);
    ``on_first_steady()``: once, before the first steady stage."""
    import torch

    from stickwarp.pipeline import stages

    P = stages.Pipeline
    pinit = P.__init__
    pending = {"first": on_first_steady}

    def new_init(self, *a, **k):
        pinit(self, *a, **k)
        out = []
        for name, fn in self.stages:
            def w(frame, name=name, fn=fn):
                if frame.index < start:
                    return fn(frame)
                hook = pending.pop("first", None)
                if hook is not None:
                    hook()
                if cuda:
                    torch.cuda.synchronize()
                state["stage"] = name
                t0 = time.perf_counter()
                with torch.profiler.record_function(f"stage.{name}") if record else contextlib.nullcontext():
                    if cuda and sync_debug:
                        torch.cuda.set_sync_debug_mode(1)
                    try:
                        return fn(frame)
                    finally:
                        if cuda:
                            if sync_debug:
                                torch.cuda.set_sync_debug_mode(0)
                            torch.cuda.synchronize()
                        state["stage"] = None
                        wall[name].append(1e3 * (time.perf_counter() - t0))
            out.append((name, w))
        self.stages = out

    P.__init__ = new_init
