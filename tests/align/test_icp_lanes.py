"""ICP's correspondence search split between the lanes of a block gives one thread's correspondences.

On CUDA each source point's nearest-target search runs on ``search_lanes`` threads (each an octant
of the search's box, then a tile reduction). The pick must be the one thread's exactly (the lower
index on equal distances), so the whole run is bit-identical. On CPU a block is one thread unless
``wp.config.enable_cpu_blocks``, a flag that changes how every module is built: there the lanes run
in their own process (about a minute, most of it compiling the alignment kernels)."""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import pytest
from cpu_blocks import run_on_cpu_blocks

_RUNS = textwrap.dedent('''
    import numpy as np
    from scipy.spatial.transform import Rotation
    from align_testdata import blob_cloud
    from stickwarp.align.icp import ICP

    def runs(device, lanes):
        """Transforms, last matches, sums and results of ICP runs that exercise every search: far
        from converged (the rings), settled (the search bounded by the last match), points without a
        target within the distance, back faces culled, both methods."""
        rng = np.random.default_rng(3)
        target = blob_cloud(2500, seed=2)
        keep = target[:, 0] < 0.25  # one side missing: many source points find no target
        target = target[keep]
        source = (blob_cloud(1800, seed=7) + rng.normal(0, 0.002, (1800, 3))).astype(np.float32)
        normals = source / np.linalg.norm(source, axis=1, keepdims=True)
        tn = (target / np.linalg.norm(target, axis=1, keepdims=True)).astype(np.float32)
        out = []
        for method, cull, d in (("point_to_point", False, 0.1), ("point_to_plane", False, 0.05),
                                ("point_to_point", True, 0.03)):
            init = np.eye(4)
            init[:3, :3] = Rotation.from_rotvec([0.04, -0.03, 0.05]).as_matrix()
            init[:3, 3] = [0.03, -0.02, 0.01]
            solver = ICP(len(source), max_distance_m=d, method=method, device=device, search_lanes=lanes,
                         relative_fitness=0.0, relative_rmse=0.0)
            if cull:
                solver.set_viewpoint((2.0, 0.3, 0.5), normals)
            solver.run(source, target, init=init, target_normals=tn)
            r = solver.fetch()
            out.append((r.transformation, solver.match.numpy(), solver.sums.numpy(), solver.result.numpy()))
        return out

    def compare(one, other):
        assert one[0][3][2] == 30  # every iteration ran (no early stop: the later searches are bounded)
        assert (one[0][1] >= 0).any() and (one[0][1] < 0).any()  # matched and unmatched points both
        for a, b in zip(one, other):
            for x, y in zip(a, b):
                assert np.array_equal(x, y)
''')

def test_search_lanes_same_correspondences(device, tmp_path):
    here = Path(__file__).resolve().parent
    if device.startswith("cuda"):
        ns: dict = {}
        sys.path.insert(0, str(here))
        try:
            exec(_RUNS, ns)
        finally:
            sys.path.remove(str(here))
        one = ns["runs"](device, 1)
        for lanes in (8, 32):
            ns["compare"](one, ns["runs"](device, lanes))
        return
    run_on_cpu_blocks(_RUNS + textwrap.dedent('''
        one = runs("cpu", 1)
        for lanes in (8, 16):
            compare(one, runs("cpu", lanes))
        print("ok")
    '''), tmp_path, paths=(here,))


def test_search_lanes_validated():
    from stickwarp.align.icp import ICP

    for bad in (0, 2, 12, 512):
        with pytest.raises(ValueError, match="search_lanes"):
            ICP(10, max_distance_m=0.1, search_lanes=bad)
