"""stickwarp.device: one Warp wrapper per torch CUDA stream (CPU-checkable parts)."""

from __future__ import annotations

from pathlib import Path

import stickwarp
import stickwarp.device as D


class _FakeTorchStream:
    def __init__(self, handle: int) -> None:
        self.cuda_stream = handle


def test_warp_stream_makes_one_wrapper_per_stream(monkeypatch) -> None:
    """A second wrapper of a stream, once garbage-collected, unregisters the handle from Warp and
    the next graph capture on it fails ('Warp error: unknown stream'): warp_stream makes one."""
    import warp as wp

    made = []
    monkeypatch.setattr(wp, "stream_from_torch", lambda ts: made.append(ts) or object())
    monkeypatch.setattr(D, "_WARP_STREAMS", {})
    a, b = _FakeTorchStream(11), _FakeTorchStream(12)
    first = D.warp_stream(a)
    assert D.warp_stream(a) is first and D.warp_stream(_FakeTorchStream(11)) is first
    assert D.warp_stream(b) is not first
    assert made == [a, b]


def test_no_module_wraps_torch_streams_itself() -> None:
    """Every Warp wrapper of a torch stream goes through stickwarp.device.warp_stream (a short-lived
    wp.stream_from_torch per call broke every CUDA capture of the frame loop, 2026-12-17)."""
    root = Path(stickwarp.__file__).parent
    offenders = [str(p.relative_to(root)) for p in root.rglob("*.py")
                 if p.name != "device.py" and "stream_from_torch" in p.read_text()]
    offenders += [str(p) for p in (root.parent / "kernels").rglob("*.py") if "stream_from_torch" in p.read_text()]
    assert not offenders, offenders


def test_host_to_device_copies_the_values_in_the_dtype(device) -> None:
    """Host values reach the device exactly (float64) or rounded as torch rounds (float32); on
    CUDA the copy is not waited for, and a kernel queued after it reads the values."""
    import numpy as np
    import torch

    values = np.array([0.1, -2.5, 1.0 / 3.0, 7.0])
    got = D.host_to_device(values, torch.float64, device)
    assert got.device.type == torch.device(device).type and got.dtype == torch.float64
    assert torch.equal((got * 2.0).cpu(), torch.as_tensor(values) * 2.0)
    got32 = D.host_to_device(list(values), torch.float32, device)
    assert torch.equal(got32.cpu(), torch.as_tensor(values, dtype=torch.float32))


def test_shared_stream_is_the_same_stream_for_every_block(device) -> None:
    """Every run_shot of a batch runs in the device's one shared stream: torch keeps a cuBLAS
    workspace per stream (32 MiB on an H100), and a fresh stream a shot grew a batch's live device
    memory by that a shot. Nested blocks (a test's stream around a run) are the same stream too."""
    import torch

    with D.shared_stream(device) as first:
        if torch.device(device).type != "cuda":
            assert first is None
            return
        assert torch.cuda.current_stream() == first
        with D.shared_stream(device) as inner:
            assert inner == first
    with D.shared_stream(device) as second:
        assert second == first
        x = torch.arange(4.0, device=device) * 2.0  # work on it is ordered and completes
    assert torch.equal(x.cpu(), torch.tensor([0.0, 2.0, 4.0, 6.0]))
