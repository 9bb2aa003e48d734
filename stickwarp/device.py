"""Device selection, in one place.

Every command and stage takes ``device`` as ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``"auto"``
and passes it through :func:`resolve_device` once. The resolved string is valid for both torch
(``torch.device``) and Warp (``wp.get_device``), so tensors and Warp arrays land on the same device.
"""

from __future__ import annotations

import functools

__all__ = ["resolve_device", "cuda_available", "cuda_graphs_allowed", "DeviceError"]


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
