"""The CUDA layout's lanes (a block of threads per sum, then a tile sum) run on CPU blocks.

On CUDA the bend fit's normal equations and accept test, the surface fit's normal equations and
the nearest-point scans of its pairing and of ``refine_visible``'s split their work over the points
between 32 lanes of a block. On CPU Warp runs a block as one
thread unless ``wp.config.enable_cpu_blocks`` is on; that flag changes how every module is built,
so these checks run in their own process (about 30 s, most of it compiling)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

_CHECK = textwrap.dedent('''
    import sys
    import numpy as np, torch, warp as wp
    wp.config.log_level = wp.LOG_ERROR
    wp.config.enable_cpu_blocks = True
    sys.path.insert(0, sys.argv[1])
    from test_bendfit import _assert_same_fit, _noisy_bins
    from stickwarp.bendfit import BendFitConfig, PhysicalBendFitter
    from stickwarp.kernels import surface as KS

    # the bend fit, warm-started frame to frame, 32 lanes against the torch reference
    cfg = BendFitConfig(warm_start=True)
    m, frames = _noisy_bins("three_point", "slap", 1, (-3, -2, -1, 0, 1))
    L = m.stick.heel_s_m
    ref = PhysicalBendFitter(64, cfg, "cpu", shaft_length_m=L, backend="torch")
    lanes = PhysicalBendFitter(64, cfg, "cpu", shaft_length_m=L, backend="warp")
    lanes._solver.samples_per_thread = 1  # the CUDA layout
    lanes._solver.lanes = 32
    for P, keep, anchors in frames:
        args = (torch.as_tensor(P), torch.as_tensor(keep), torch.as_tensor(anchors))
        ref.fit(*args)
        lanes.fit(*args)
        _assert_same_fit(lanes, ref)

    # the surface fit's normal equations: 3 parts of 32 lanes per entry against numpy
    g = np.random.default_rng(5)
    M = 1000
    r_jac = g.normal(size=(15, M))
    w = g.uniform(0.0, 1.0, M)
    w[::4] = 0.0
    w[3] = -0.5
    h = g.uniform(1e-4, 1e-3, 14)
    J = (r_jac[1:] - r_jac[0]) / h[:, None]
    A_ref, g_ref = (J * w) @ J.T, (J * w) @ r_jac[0]
    f = lambda x: wp.array(np.ascontiguousarray(x), dtype=wp.float64, device="cpu")
    parts = 3
    partial = wp.zeros((parts, 122), dtype=wp.float64, device="cpu")
    A, gv, ws, stats = (wp.zeros(s, dtype=wp.float64, device="cpu") for s in ((14, 14), 14, 1, 2))
    wp.launch(KS.surface_normal_equations_kernel, dim=parts * 122 * 32, block_dim=32, device="cpu",
              inputs=[f(r_jac), f(r_jac[0]), f(w), f(h), 32], outputs=[partial])
    wp.launch(KS.surface_normal_equations_sum_kernel, dim=122, device="cpu", inputs=[partial],
              outputs=[A, gv, ws, stats])
    assert np.abs(A.numpy() - A_ref).max() < 1e-12 * np.abs(A_ref).max()
    assert np.abs(gv.numpy() - g_ref).max() < 1e-12 * np.abs(g_ref).max()
    assert abs(ws.numpy()[0] - w.sum()) < 1e-12 * abs(w.sum())
    assert stats.numpy()[0] == (w > 0).sum()
    assert abs(stats.numpy()[1] - (w * r_jac[0] ** 2).sum()) < 1e-12 * (w * r_jac[0] ** 2).sum()

    # the nearest-point scan of the surface fit's and refine_visible's pairing: 32 lanes a vertex
    @wp.kernel
    def nearest_lanes(points: wp.array(dtype=wp.vec3d), queries: wp.array(dtype=wp.vec3d), n: int, lanes: int,
                      out: wp.array(dtype=wp.int32)):
        tid = wp.tid()
        i = tid // lanes
        j = KS.surface_nearest_index_lanes(points, n, queries[i], tid - i * lanes, lanes)
        if tid - i * lanes == 0:
            out[i] = j

    pts = g.normal(size=(700, 3))
    pts[650:] = pts[100:150]  # exact ties: the lower index wins
    qs = np.concatenate([g.normal(size=(60, 3)), pts[[120, 130, 660]]])
    for n in (700, 37, 0):
        got = wp.zeros(len(qs), dtype=wp.int32, device="cpu")
        wp.launch(nearest_lanes, dim=len(qs) * 32, block_dim=32, device="cpu",
                  inputs=[wp.array(pts, dtype=wp.vec3d, device="cpu"), wp.array(qs, dtype=wp.vec3d, device="cpu"), n, 32],
                  outputs=[got])
        want = (np.argmin(((qs[:, None] - pts[None, :n]) ** 2).sum(-1), axis=1) if n else np.full(len(qs), -1))
        assert np.array_equal(got.numpy(), want), (n, got.numpy(), want)
    print("lanes ok")
''')


def test_lanes_on_cpu_blocks_match_the_references(device, tmp_path):
    """The bend fit with 32 lanes a block (normal equations, accept test) against the torch
    reference over warm-started frames, the surface fit's normal equations in 3 parts of 32 lanes
    against numpy (a lane that skipped its points or a tile sum over the wrong lanes moves them by
    orders of magnitude more than the bounds), and the lanes' nearest-point scan against numpy's
    argmin, exact ties and an empty cloud among them."""
    if device != "cpu":
        pytest.skip("CPU blocks only (on CUDA the lanes are the default layout)")
    here = Path(__file__).resolve().parent
    env = {**os.environ, "WARP_CACHE_PATH": str(tmp_path / "kernels")}
    script = tmp_path / "check_lanes.py"  # a file: Warp reads a kernel's source
    script.write_text(_CHECK)
    done = subprocess.run([sys.executable, str(script), str(here)], capture_output=True, text=True, env=env,
                          cwd=here.parents[1], timeout=900)
    assert done.returncode == 0 and "lanes ok" in done.stdout, done.stdout[-2000:] + done.stderr[-4000:]
