"""The FEM's ordered sums (``FemSolver(ordered_sums=...)``, CUDA's default): every node's parts and
every dot product summed in a fixed order instead of by float atomics, so that two CUDA runs give
the same bits. On CPU, whose atomics run in thread order, the ordered path must give the atomics'
bits exactly: that checks the gather tables' order."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from cpu_blocks import run_on_cpu_blocks  # tests/ (rootdir-relative import)
from stickwarp.fem import FemConfig, FemSolver, box_beam
from stickwarp.fem.solver import node_gather


def _beam(device, ordered, **kw):
    L, w = 0.6, 0.03
    X, T = box_beam(L, w, 0.02, (2, 2, 30))
    s = np.linspace(0.0, L, 13)
    centre = np.stack([np.zeros_like(s), np.zeros_like(s), s], axis=1)
    off = np.array([w / 4, 0.0, 0.0])
    opts = dict(youngs_modulus_pa=1.5e10, coarse_slice_m=0.04, cg_tolerance=1e-6, cg_absolute_tolerance_n=0.0,
                cg_max_iterations=2000, outer_iterations=2)
    opts.update(kw)
    solver = FemSolver(X, T, np.concatenate([centre, centre + off]), config=FemConfig(**opts), device=device,
                       ordered_sums=ordered)
    bend = np.zeros_like(centre)
    bend[:, 1] = 0.4 * s**2
    return solver, np.concatenate([centre + bend, centre + off + bend])


def _frames(solver, targets, n=3, *, inside=False):
    out = []
    for f in np.linspace(0.6, 1.0, n):
        x = solver.step(targets * f).numpy().copy()
        out.append((x, solver.last_cg_iterations()))
        if inside:  # the last outer iteration's system: right-hand side, block diagonal, coarse matrix
            pc = solver._two_level
            out.append((solver._rhs[0].numpy().copy(), solver.diag.numpy().copy(),
                        *((pc.coarse_diag.numpy().copy(), pc.coarse_off.numpy().copy()) if pc is not None else ())))
    return out


def test_node_gather_orders_by_key():
    start, slot = node_gather(3, np.array([2, 0, 2, 1, 2]), np.array([10, 11, 12, 13, 14]), np.array([5, 0, 1, 0, 3]))
    assert start.tolist() == [0, 1, 2, 5]
    assert slot.tolist() == [11, 13, 12, 14, 10]


@pytest.mark.parametrize("preconditioner", ["two_level", "jacobi"])
@pytest.mark.parametrize("proximal", [0.0, 0.05])
def test_ordered_sums_keep_the_cpu_bits(preconditioner, proximal):
    """CPU: the ordered assembly, matvec gather and restriction give the atomics' bits, frame after
    frame (with and without the proximal term, which the gather places by its matvec thread)."""
    runs = [_frames(*_beam("cpu", ordered, preconditioner=preconditioner, proximal_relative=proximal), inside=True)
            for ordered in (False, True)]
    for a, b in zip(*runs):  # positions and iterations, then the system's arrays (float64 coarse blocks too)
        assert len(a) == len(b)
        for u, v in zip(a, b):
            assert np.array_equal(np.asarray(u), np.asarray(v))


def test_ordered_is_off_with_gradients():
    solver, _ = _beam("cpu", True)
    assert solver.ordered_sums
    X, T = box_beam(0.3, 0.03, 0.02, (2, 2, 10))
    grad = FemSolver(X, T, np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.2]]), device="cpu", requires_grad=True,
                     ordered_sums=True)
    assert not grad.ordered_sums  # the tape records the atomic assembly


def test_two_runs_same_bits(device):
    """On the device under test (CUDA: the ordered sums by default, block sums in block order):
    two solvers, the same frames, the same bits; and the CPU's result to float32 tolerance."""
    a, b = (_frames(*_beam(device, None)) for _ in range(2))
    for (xa, ia), (xb, ib) in zip(a, b):
        assert ia == ib
        assert np.array_equal(xa, xb), np.abs(xa - xb).max()
    if device != "cpu":
        # against the float atomics on the same device (the CPU's solve of this problem takes other
        # CG paths: measured on an H200, 3-26 mm apart from CUDA's with either sums, 41-51 iterations)
        atomics = _frames(*_beam(device, False))
        for (x, it), (xr, itr) in zip(a, atomics):
            assert np.abs(x - xr).max() < 1e-5, (np.abs(x - xr).max(), it, itr)


def test_block_sums_in_block_order_on_cpu_blocks(tmp_path):
    """The last block's sum of the blocks' parts (CUDA's layout, on CPU blocks): the total of
    every thread's value, each launch, the count reset for the next."""
    here = Path(__file__).resolve().parent
    run_on_cpu_blocks(textwrap.dedent('''
        import numpy as np
        import warp as wp
        from stickwarp.kernels import fem as K

        @wp.kernel
        def summed(v: wp.array(dtype=wp.float64), block: int, out: wp.array(dtype=wp.float64),
                   parts: wp.array2d(dtype=wp.float64), counts: wp.array(dtype=wp.int32), nblocks: int):
            t = wp.tid()
            x = wp.float64(0.0)
            if t < v.shape[0]:
                x = v[t]
            K.block_add(out, 2, x, block, t, parts, counts, nblocks)

        rng = np.random.default_rng(0)
        for n, block in ((1000, 64), (4096, 256), (37, 32)):
            v = rng.normal(size=n)
            blocks = -(-n // block)
            parts = wp.zeros((4, blocks), dtype=wp.float64)
            counts = wp.zeros(4, dtype=wp.int32)
            for _ in range(2):
                out = wp.zeros(4, dtype=wp.float64)
                wp.launch(summed, dim=blocks * block, block_dim=block,
                          inputs=[wp.array(v, dtype=wp.float64), block, out, parts, counts, blocks])
                assert abs(out.numpy()[2] - v.sum()) < 1e-9, (out.numpy(), v.sum())
                assert counts.numpy().tolist() == [0, 0, 0, 0]
        print("block sums ok")
    '''), tmp_path, paths=(here.parent, here.parent.parent), marker="block sums ok")


def test_cuda_layout_on_cpu_blocks(tmp_path):
    """The whole CG and preconditioner in CUDA's layout (blocks of 256 and the block sums' fixed
    order, the restriction's and the coarse gather's lanes, the explicit coarse inverse) on CPU
    blocks: the CPU layout's positions to float32 tolerance and its iterations within one, and two
    runs bit-equal."""
    here = Path(__file__).resolve().parent
    run_on_cpu_blocks(textwrap.dedent('''
        import numpy as np
        import stickwarp.fem.cg as CG
        import test_ordered as T

        plain = T._frames(*T._beam("cpu", True))
        CG.CUDA_LAYOUT_ON_CPU = True
        runs = [T._frames(*T._beam("cpu", True)) for _ in range(2)]
        s, _ = T._beam("cpu", True)
        assert s._cg_work.sum_ordered and s._two_level.gather_lanes == 32 and s._two_level.explicit_inverse
        for (x, it), (y, jt), (z, kt) in zip(plain, *runs):
            assert np.array_equal(y, z) and jt == kt
            assert all(abs(a - b) <= 1 for a, b in zip(it, jt)), (it, jt)
            assert np.abs(x - y).max() < 1e-6 * np.abs(x).max(), np.abs(x - y).max()
        print("layout ok")
    '''), tmp_path, paths=(here, here.parent, here.parent.parent), marker="layout ok")
