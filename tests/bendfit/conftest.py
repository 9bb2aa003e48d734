"""The bend-fit tests run on the pipeline's stream on CUDA, so that its CUDA graphs are captured."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _on_the_pipeline_stream(device: str):
    """Each test inside :func:`stickwarp.device.shared_stream` (nothing on the CPU), one stream for
    torch and Warp as the frame loop runs. On torch's legacy default stream, which cannot be
    captured, every CUDA graph capture of the surface fit and the vertex fit failed ('Warp error:
    unknown stream', H200, 2026-12-25) and fell back to launched kernels: the tests passed without
    exercising the graphs the pipeline replays (the graph-plan tests alone asked for the stream)."""
    from stickwarp.device import shared_stream

    with shared_stream(device):
        yield
