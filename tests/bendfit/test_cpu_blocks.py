"""The CUDA layout's lanes (a block of threads per sum, then a tile sum) run on CPU blocks.

On CUDA the bend fit's normal equations and accept test, the surface fit's normal equations and
the nearest-point scans of its pairing and of ``refine_visible``'s split their work over the points
between 32 lanes of a block. On CPU Warp runs a block as one
thread unless ``wp.config.enable_cpu_blocks`` is on; that flag changes how every module is built,
so these checks run in their own process (about 30 s, most of it compiling; ``cpu_blocks``)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
from cpu_blocks import run_on_cpu_blocks

_CHECK = textwrap.dedent('''
    import numpy as np, torch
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
    # the CUDA layout without the shared-memory tables (their integral and foot points): the same bits
    untiled = PhysicalBendFitter(64, cfg, "cpu", shaft_length_m=L, backend="warp")
    untiled._solver.samples_per_thread = 1
    untiled._solver.lanes = 32
    untiled._solver.tile_tables = False
    assert lanes._solver._tiled == 1 and untiled._solver._tiled == 0
    for P, keep, anchors in frames:
        args = (torch.as_tensor(P), torch.as_tensor(keep), torch.as_tensor(anchors))
        ref.fit(*args)
        lanes.fit(*args)
        untiled.fit(*args)
        _assert_same_fit(lanes, ref)
        for name in ("params", "frame", "points_table", "tangents_table", "quality", "s_range", "weights"):
            assert torch.equal(getattr(lanes, name).cpu(), getattr(untiled, name).cpu()), name

    # the surface fit's normal equations: 3 parts of 32 lanes per entry against numpy
    from test_surface import check_normal_equations_blocks
    check_normal_equations_blocks("cpu", 32, 3)
    g = np.random.default_rng(5)
    f = lambda x: wp.array(np.ascontiguousarray(x), dtype=wp.float64, device="cpu")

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

    # the Cholesky solves by a block of 16 lanes (a row of the factor each) against one thread:
    # the same bits. The bend fit's step per candidate, knots at their bounds (the hold's second
    # solve) and held unknowns among them
    from stickwarp.kernels import bendfit as KB
    from stickwarp.kernels import refine as KR
    nk = 8
    Q = g.normal(size=(nk, 14, 14))
    A = Q @ Q.transpose(0, 2, 1) + 0.5 * np.eye(14)
    gk = g.normal(size=(nk, 14))
    theta = g.normal(size=(nk, 14))
    lo, hi = wp.vec2d(0.3, 0.6), wp.vec2d(0.5, 0.9)
    theta[::2, 11], theta[1::2, 12] = 0.3, 0.9  # at a bound: an outward step is held
    frame = wp.array([np.eye(3)], dtype=wp.mat33d, device="cpu")
    for held in (0, 1 << 4, (1 << 1) | (1 << 8)):
        got = []
        for solve_lanes in (1, 16):
            out = [wp.zeros((nk, 14), dtype=wp.float64, device="cpu") for _ in range(2)]
            base = wp.zeros((nk, 1), dtype=wp.mat33d, device="cpu")
            plane = wp.zeros((nk, 1), dtype=wp.vec2d, device="cpu")
            wp.launch(KB.bendfit_solve, dim=nk * solve_lanes, block_dim=solve_lanes, device="cpu",
                      inputs=[f(A), f(gk), f(theta), held, lo, hi, frame, f(np.zeros(14)), 1, out[0], out[1], base,
                              plane, solve_lanes])
            got.append([o.numpy() for o in out])
        assert np.array_equal(got[0][0], got[1][0]) and np.array_equal(got[0][1], got[1][1]), held
        assert np.isfinite(got[0][0]).all() and np.abs(got[0][0]).max() > 0
        for i in range(14):
            if (held >> i) & 1:
                assert (got[0][0][:, i] == 0).all()
        assert (got[0][0][::2, 11] == 0).any() or (got[0][0][1::2, 12] == 0).any()  # a hold's second solve ran

    # the surface fit's Gauss-Newton step (one block), with each damping and a failed factor (NaN)
    def gn_step(normal, lanes, relative):
        R = wp.array([np.eye(3)], dtype=wp.mat33d, device="cpu")
        t = wp.array([[0.1, 0.2, 0.3]], dtype=wp.vec3d, device="cpu")
        bend = f(np.array([1e-3, 2e-4, 1e-4, -1e-3, 1e-4, 2e-4, 0.45, 0.95]))
        wp.launch(KS.surface_gn_step_kernel, dim=lanes, block_dim=lanes, device="cpu",
                  inputs=[f(normal), f(g2), f(np.array([250.0])), f(np.full(8, 3.0)), f(np.zeros(8)), 1e-3, 1, 1.2,
                          40.0, 0.8, 1, f(np.full(6, 2.0)), wp.array([np.eye(3)], dtype=wp.mat33d, device="cpu"),
                          wp.array([[0.1, 0.2, 0.25]], dtype=wp.vec3d, device="cpu"),
                          wp.array([[0.0, 0.0, 0.7]], dtype=wp.vec3d, device="cpu"), 1e-3, relative, 1.4, 0.1,
                          lanes, wp.array([[0.0, 0.0, 0.5]], dtype=wp.vec3d, device="cpu")],
                  outputs=[R, t, bend])
        return R.numpy(), t.numpy(), bend.numpy()

    Q = g.normal(size=(14, 14))
    N = Q @ Q.T + 0.1 * np.eye(14)
    g2 = g.normal(size=14)
    bad = N.copy()
    bad[5, 5] = np.nan
    for normal in (N, bad):
        for relative in (0, 1):
            one, block = gn_step(normal, 1, relative), gn_step(normal, 16, relative)
            assert all(np.array_equal(a, b) for a, b in zip(one, block)), (relative, one, block)
    assert np.array_equal(gn_step(bad, 16, 0)[0][0], np.eye(3))  # a failed factor leaves the state

    # refine_visible's step: the rows' column sums over 64 blocks and a block of 64 lanes adding
    # them up, against one block and one thread (the rows in order): the same step to rounding
    V = 1000
    Jr = g.normal(size=(V, 9))
    w = g.uniform(0.0, 1.0, V)
    w[::7] = 0.0
    r = g.normal(size=V) * 1e-3
    rows = np.zeros((V, 56))
    rows[:, 0], rows[:, 1] = w > 0, w
    for a in range(9):
        for b in range(a, 9):
            rows[:, 2 + a * 9 + b - a * (a + 1) // 2] = w * Jr[:, a] * Jr[:, b]
        rows[:, 47 + a] = w * Jr[:, a] * r
    steps = []
    for blocks, lanes_r in ((1, 1), (64, 64)):
        partial = wp.zeros((blocks, 56), dtype=wp.float64, device="cpu")
        wp.launch(KR.refine_sums_kernel, dim=blocks * 56, device="cpu", inputs=[f(rows), blocks], outputs=[partial])
        assert np.abs(partial.numpy().sum(0) - rows.sum(0)).max() < 1e-12 * np.abs(rows).sum(0).max()
        state = [wp.array([np.eye(3)], dtype=wp.mat33d, device="cpu"),
                 wp.array([[0.0, 0.0, 0.0]], dtype=wp.vec3d, device="cpu"), f(np.zeros(3)), f(np.zeros(1))]
        wp.launch(KR.refine_solve_kernel, dim=lanes_r, block_dim=lanes_r, device="cpu",
                  inputs=[partial, 3, lanes_r, 1e-3, 1, 0.5, -1.0, 1.0,
                          wp.array([[0.0, 0.0, 0.5]], dtype=wp.vec3d, device="cpu")], outputs=state)
        steps.append([x.numpy() for x in state])
    for a, b in zip(*steps):
        assert np.abs(a - b).max() <= 1e-12 * max(np.abs(a).max(), 1e-300), (a, b)
    assert steps[0][3][0] == (w > 0).sum() and np.abs(steps[0][1]).max() > 0

    # the surface fit's centreline table: a block of 32 whose tangents sit in shared memory (CUDA)
    # against one thread reading global memory, through the deformed template: the same bits
    import stickwarp.bendfit.surface as S
    rest_v = torch.as_tensor(np.c_[g.normal(scale=0.01, size=(500, 2)), np.linspace(0.0, 1.5, 500)])
    bends = torch.as_tensor(np.c_[g.normal(scale=0.05, size=(5, 6)), np.full(5, 0.4), np.full(5, 0.9)])
    outs = []
    for table_lanes in (None, 32):
        S._TABLE_LANES = table_lanes
        outs.append(S.deform_template(rest_v, bends, length_m=1.45, table_samples=129))
    S._TABLE_LANES = None
    assert torch.equal(outs[0][0], outs[1][0]) and torch.equal(outs[0][1], outs[1][1])
    assert (outs[0][0] - rest_v).abs().max() > 1e-3  # bent
    print("lanes ok")
''')


def test_lanes_on_cpu_blocks_match_the_references(device, tmp_path):
    """The bend fit with 32 lanes a block (normal equations, accept test, the integral's and the
    foot points' tables in shared memory; 16 its step's Cholesky) against the torch reference over
    warm-started frames and bit-equal to the same layout reading its tables from global memory, the Cholesky solves of the bend fit's and
    the surface fit's steps by 16 lanes bit-equal to one thread's, refine_visible's step summed over
    64 blocks of rows equal to the rows in order to rounding, the surface fit's normal equations in 3 parts of 32 lanes
    against numpy (a lane that skipped its points or a tile sum over the wrong lanes moves them by
    orders of magnitude more than the bounds), and the lanes' nearest-point scan against numpy's
    argmin, exact ties and an empty cloud among them."""
    if device != "cpu":
        pytest.skip("CPU blocks only (on CUDA the lanes are the default layout)")
    run_on_cpu_blocks(_CHECK, tmp_path, paths=(Path(__file__).resolve().parent,), marker="lanes ok")
