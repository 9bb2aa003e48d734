"""Device selection, in one place.

Every command and stage takes ``device`` as ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``"auto"``
and passes it through :func:`resolve_device` once. The resolved string is valid for both torch
(``torch.device``) and Warp (``wp.get_device``), so tensors and Warp arrays land on the same device.
"""

from __future__ import annotations

import contextlib
import functools
from typing import Any

__all__ = ["resolve_device", "cuda_available", "cuda_graphs_allowed", "shared_stream", "host_to_device", "warp_waits_for_torch",
           "torch_waits_for_warp", "DeviceError"]


class DeviceError(ValueError):
    """The requested device does not exist on this machine."""


@functools.lru_cache(maxsize=1)
def cuda_available() -> bool:
    """Whether both torch and Warp see a CUDA device."""
    import torch

    if not torch.cuda.is_available():
        return False
    import warp as wp

    wp.init()
    return wp.is_cuda_available()


def cuda_graphs_allowed() -> bool:
    """Whether stages may capture their steady-state work in CUDA graphs (default: yes).

    ``STICKWARP_CUDA_GRAPHS=0`` in the environment makes every stage launch its kernels directly:
    a switch for diagnosing a fault that only a graph replay shows, and an escape hatch for a
    driver whose graphs misbehave. Read at each stage's construction.
    """
    import os

    return os.environ.get("STICKWARP_CUDA_GRAPHS", "1").strip().lower() not in ("0", "false", "no", "off")


@contextlib.contextmanager
def shared_stream(device: str):
    """Torch and Warp issue their work on one CUDA stream inside the block (nothing on CPU).

    Torch runs on its current stream, Warp on a stream of its own: a tensor written by torch and
    read by a Warp kernel (or a CUDA graph replay, which is issued at once) is otherwise unordered.
    One non-default stream for both orders every step and can be captured in CUDA graphs (the
    legacy default stream cannot). The frame loop runs inside it.

    The stream is the device's one (:data:`_SHARED_STREAMS`), the same for every block: torch keeps
    a cuBLAS workspace per stream for the process's life (32 MiB on an H100), and a fresh stream a
    shot made a batch's live device memory grow by exactly that a shot (48.5 -> 80.5 -> 112.5 ->
    144.5 MiB over four shots, H100, 2026-12-25), up to torch's 32 pooled streams.

    Example:
        >>> with shared_stream("cpu"):
        ...     pass
    """
    if not str(device).startswith("cuda"):
        yield None
        return
    import torch
    import warp as wp

    outer = torch.cuda.current_stream(device)
    key = str(torch.device(device) if torch.device(device).index is not None
              else torch.device("cuda", torch.cuda.current_device()))
    stream = _SHARED_STREAMS.get(key)
    if stream is None:
        stream = _SHARED_STREAMS[key] = torch.cuda.Stream(device=device)
    stream.wait_stream(outer)
    try:
        with torch.cuda.stream(stream), wp.ScopedStream(warp_stream(stream)):
            yield stream
    finally:
        outer.wait_stream(stream)  # (its Warp wrapper stays with it: one per stream, see warp_stream)


#: the stream of :func:`shared_stream`, one per CUDA device ("cuda:N"), kept for the process
_SHARED_STREAMS: dict = {}


def host_to_device(values: "np.ndarray | list[float]", dtype: Any, device: Any) -> Any:
    """A torch tensor of host ``values`` on ``device``: on CUDA one copy from pinned memory, not
    waited for (``torch.as_tensor`` / ``torch.tensor`` from pageable memory wait until the stream
    has run everything queued before them: ~1.8 ms a call in the H100 curve stage); elsewhere
    ``torch.as_tensor``. The result is ordered after the stream's work, as any torch op on it.

    Example:
        >>> import torch
        >>> host_to_device([1.0, 2.0], torch.float64, "cpu").tolist()
        [1.0, 2.0]
    """
    import numpy as np
    import torch

    if str(device).startswith("cuda"):
        return torch.from_numpy(np.asarray(values, dtype=np.float64)).to(dtype).pin_memory().to(device, non_blocking=True)
    return torch.as_tensor(np.asarray(values, dtype=np.float64), dtype=dtype, device=device)


#: torch stream handle -> its one Warp wrapper (see :func:`warp_stream`)
_WARP_STREAMS: dict = {}


def warp_stream(torch_stream):
    """The Warp stream of a torch CUDA stream: one wrapper per stream, kept while the stream is in use.

    Warp registers an external stream's handle when a wrapper is made and unregisters it when any
    wrapper of it is garbage-collected; a short-lived second wrapper (``wp.stream_from_torch`` per
    call) left the frame loop's stream unknown to Warp, and the next CUDA graph capture on it failed
    (``Warp error: unknown stream``: every frame's alignment on the H200, 2026-12-17).
    """
    import warp as wp

    ws = _WARP_STREAMS.get(torch_stream.cuda_stream)
    if ws is None:
        ws = _WARP_STREAMS[torch_stream.cuda_stream] = wp.stream_from_torch(torch_stream)
    return ws


def _streams(device: str):
    import torch
    import warp as wp

    return torch.cuda.current_stream(device), wp.get_stream(device)


def warp_waits_for_torch(device: str) -> None:
    """Warp's current stream waits (on the device, no host sync) for torch's work so far (CUDA only)."""
    if not str(device).startswith("cuda"):
        return
    import warp as wp

    ts, ws = _streams(device)
    if ts.cuda_stream != ws.cuda_stream:
        ws.wait_stream(warp_stream(ts))


def torch_waits_for_warp(device: str) -> None:
    """Torch's current stream waits (on the device, no host sync) for Warp's work so far (CUDA only)."""
    if not str(device).startswith("cuda"):
        return
    import warp as wp

    ts, ws = _streams(device)
    if ts.cuda_stream != ws.cuda_stream:
        warp_stream(ts).wait_stream(ws)


def resolve_device(device: str = "auto") -> str:
    """Resolve a user's device choice to a concrete device string.

    Args:
        device: ``"auto"`` (CUDA when available, else CPU), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.

    Returns:
        ``"cpu"`` or ``"cuda:N"``, usable with torch and Warp alike.

    Raises:
        DeviceError: an unknown name, or CUDA asked for where there is none.

    Example:
        >>> resolve_device("cpu")
        'cpu'
    """
    name = device.strip().lower()
    if name == "auto":
        return "cuda:0" if cuda_available() else "cpu"
    if name == "cpu":
        return "cpu"
    if name == "cuda" or name.startswith("cuda:"):
        if not cuda_available():
            raise DeviceError(f"device '{device}' was asked for, but no CUDA device is available here; use --device cpu or auto")
        index = 0 if name == "cuda" else name.split(":", 1)[1]
        try:
            index = int(index)
        except ValueError:
            raise DeviceError(f"device '{device}': expected cuda:N with an integer N") from None
        import torch

        if index >= torch.cuda.device_count():
            raise DeviceError(f"device '{device}': only {torch.cuda.device_count()} CUDA device(s) here")
        return f"cuda:{index}"
    raise DeviceError(f"unknown device '{device}': expected cpu, cuda, cuda:N or auto")
