"""The shaft polyline's bins (kernels/skeleton.py: polyline_bins, polyline_bin_sums, polyline_residual)
against a NumPy transcription, with one thread a bin (CPU) and a block of lanes a bin (CUDA; CPU blocks)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest

from cpu_blocks import run_on_cpu_blocks  # tests/ (rootdir-relative import)

N_SAMPLES, N_BINS, HEEL_MARGIN, MAX_LATERAL = 1000, 64, 0.05, 0.04


def _samples(seed: int = 0):
    """Skeleton-like samples along a 1.4 m chord (some inactive, some not on the branch, some beyond
    the heel or far across the chord: those the bins must leave out)."""
    rng = np.random.default_rng(seed)
    butt, heel = np.array([0.1, -0.2, 1.3]), np.array([0.5, 0.3, 0.05])
    t = rng.uniform(-0.05, 1.05, N_SAMPLES)
    x = butt + t[:, None] * (heel - butt) + rng.normal(0.0, 0.01, (N_SAMPLES, 3))
    x[::97] += 0.2  # far from the chord
    active = (rng.uniform(size=N_SAMPLES) > 0.05).astype(np.int32)
    branch = (rng.uniform(size=N_SAMPLES) > 0.1).astype(np.int32)
    return x.astype(np.float32), active, branch, np.stack([butt, heel]).astype(np.float32)


def _reference(x, active, branch, anchors, branch_only):
    """The bins' sums and the residual in float64, from the kernels' docstrings."""
    x64, a64 = x.astype(np.float64), anchors.astype(np.float64)
    c = a64[1] - a64[0]
    length = np.linalg.norm(c)
    d = c / length
    rel = x64 - a64[0]
    along = rel @ d
    lateral = np.linalg.norm(rel - along[:, None] * d, axis=1)
    umax = (length - HEEL_MARGIN) / length
    u = along / length
    keep = (active != 0) & ((branch != 0) | (branch_only == 0)) & (u >= 0) & (u < umax) & (lateral <= MAX_LATERAL)
    b = np.where(keep, np.minimum((u / umax * N_BINS).astype(int), N_BINS - 1), -1)
    count = np.bincount(b[keep], minlength=N_BINS)
    s = np.stack([np.bincount(b[keep], x64[keep, k], N_BINS) for k in range(3)], 1)
    su = np.bincount(b[keep], u[keep], N_BINS)
    mean = s / np.maximum(count, 1)[:, None]
    dv = x64[keep] - mean[b[keep]]
    dv -= (dv @ d)[:, None] * d
    rms = np.sqrt((dv ** 2).sum() / max(keep.sum(), 1))
    return b, s, su, count, rms


def _run(device: str, lanes: int, x, active, branch, anchors, branch_only):
    import warp as wp

    from stickwarp.kernels import skeleton as K

    arr = lambda a, dt: wp.array(a, dtype=dt, device=device)  # noqa: E731
    xs, act, br, anc = arr(x, wp.vec3), arr(active, wp.int32), arr(branch, wp.int32), arr(anchors, wp.vec3)
    sample_bin = wp.zeros(N_SAMPLES, dtype=wp.int32, device=device)
    sample_u = wp.zeros(N_SAMPLES, dtype=float, device=device)
    bin_sum = wp.full(N_BINS, wp.vec3(7.0), dtype=wp.vec3, device=device)  # stale values: every bin is written
    bin_u = wp.full(N_BINS, 7.0, dtype=float, device=device)
    bin_count = wp.full(N_BINS, 7, dtype=wp.int32, device=device)
    bin_spread = wp.zeros(N_BINS, dtype=wp.vec2, device=device)
    spread = wp.zeros(3, dtype=float, device=device)
    wp.launch(K.polyline_bins, dim=N_SAMPLES,
              inputs=[xs, act, br, anc, branch_only, HEEL_MARGIN, MAX_LATERAL, N_BINS],
              outputs=[sample_bin, sample_u], device=device)
    wp.launch(K.polyline_bin_sums, dim=N_BINS * lanes, block_dim=lanes if lanes > 1 else None,
              inputs=[xs, sample_bin, sample_u, anc, lanes], outputs=[bin_sum, bin_u, bin_count, bin_spread],
              device=device)
    wp.launch(K.polyline_residual, dim=1, inputs=[bin_spread], outputs=[spread], device=device)
    return sample_bin.numpy(), bin_sum.numpy(), bin_u.numpy(), bin_count.numpy(), spread.numpy()


def _check(got, ref):
    b, s, su, count, spread = got
    rb, rs, rsu, rcount, rrms = ref
    assert np.array_equal(b, rb)
    assert np.array_equal(count, rcount)
    np.testing.assert_allclose(s, rs, atol=2e-4)
    np.testing.assert_allclose(su, rsu, atol=2e-4)
    assert spread[1] == rcount.sum()
    assert spread[2] == pytest.approx(rrms, rel=1e-4)


@pytest.mark.parametrize("branch_only", [0, 1])
def test_bins_match_reference(device, branch_only):
    """One thread a bin on CPU, the pipeline's 64 lanes on CUDA: the NumPy figures; on CUDA two
    launches give the same bits (float atomics did not)."""
    data = _samples()
    lanes = 1 if device == "cpu" else 64
    got = _run(device, lanes, *data, branch_only)
    ref = _reference(*data, branch_only)
    assert 0 < (ref[0] >= 0).sum() < N_SAMPLES  # some samples left out, most kept
    _check(got, ref)
    again = _run(device, lanes, *data, branch_only)
    for a, b in zip(got, again):
        assert np.array_equal(a, b)


def test_one_thread_a_bin_sums_in_sample_order():
    """On CPU the sums are the float32 sums in sample order (what the atomics gave on CPU)."""
    data = _samples(1)
    b, s, su, count, _ = _run("cpu", 1, *data, 1)
    x = data[0]
    for j in (0, 10, 40):
        acc = np.zeros(3, np.float32)
        for i in np.flatnonzero(b == j):
            acc = acc + x[i]
        assert np.array_equal(s[j], acc)


def test_lanes_on_cpu_blocks(tmp_path):
    """The CUDA layout (a block of 64, each lane a stride, tile sums) run on CPU blocks."""
    here = Path(__file__).resolve().parent
    run_on_cpu_blocks(textwrap.dedent('''
        import test_skeleton_polyline as T
        for branch_only in (0, 1):
            data = T._samples(2)
            T._check(T._run("cpu", 64, *data, branch_only), T._reference(*data, branch_only))
        print("bins ok")
    '''), tmp_path, paths=(here, here.parent), marker="bins ok")
