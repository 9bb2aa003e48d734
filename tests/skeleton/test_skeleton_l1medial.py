"""The L1-medial skeleton against a plain NumPy transcription of the paper's update, and on tubes."""

from __future__ import annotations

import numpy as np
import pytest

from stickwarp.skeleton import L1MedialConfig, l1_medial_skeleton

from skeleton_l1_reference import l1_medial_reference  # tests/skeleton/ (rootdir-relative import)


def bent_tube(n: int, *, kappa: float = 0.3, length: float = 1.4, radius: float = 0.012, noise: float = 0.002,
              seed: int = 0) -> tuple[np.ndarray, callable]:
    """Points on a tube around a circular arc of curvature kappa in the y-z plane, and the centreline c(s)."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(0.0, length, n)

    def centre(s: np.ndarray) -> np.ndarray:
        return np.stack([np.zeros_like(s), (1 - np.cos(kappa * s)) / kappa, np.sin(kappa * s) / kappa], -1)

    a = rng.uniform(0, 2 * np.pi, n)
    normal = np.stack([np.zeros(n), np.cos(kappa * s), -np.sin(kappa * s)], -1)
    binormal = np.array([1.0, 0.0, 0.0])
    p = centre(s) + radius * (np.cos(a)[:, None] * binormal + np.sin(a)[:, None] * normal) + rng.normal(0, noise, (n, 3))
    return p.astype(np.float32), centre


def _distance_to_curve(x: np.ndarray, centre, length: float) -> np.ndarray:
    c = centre(np.linspace(0.0, length, 4000))
    return np.sqrt(((x[:, None, :] - c[None]) ** 2).sum(-1)).min(1)


@pytest.mark.parametrize(
    "config",
    [
        L1MedialConfig(n_samples=150, max_stages=1, max_iterations=6, move_tolerance_m=0.0, h0_max_m=None),
        L1MedialConfig(n_samples=150, max_stages=3, max_iterations=12, h0_max_m=0.12),
    ],
    ids=["one-stage-fixed-iterations", "stages-with-convergence"],
)
def test_matches_numpy_reference(config, device):
    """Same input, same initial samples: the contracted samples agree to float32 rounding."""
    tube, _ = bent_tube(1200, seed=1)
    rng = np.random.default_rng(5)
    plate = np.stack([rng.uniform(-0.15, 0.15, 250), rng.normal(0.0, 0.003, 250), rng.uniform(1.45, 1.6, 250)], 1)
    points = np.concatenate([tube, plate.astype(np.float32)])  # a flat part: samples there stay free longer
    res = l1_medial_skeleton(points, config=config, device=device)
    ref = l1_medial_reference(
        points, res.initial, mu=config.mu, h0=res.h0_m if config.h0_max_m else None,
        h_step_fraction=config.h_step_fraction, max_stages=config.max_stages, max_iterations=config.max_iterations,
        tolerance=config.move_tolerance_m, branch_sigma=config.branch_sigma, knn=config.sigma_knn,
        min_distance=config.min_distance_m,
    )
    assert res.iterations == ref["iterations"] and res.stages == ref["stages"]
    assert res.h0_m == pytest.approx(ref["h0"], rel=1e-5)
    assert res.h_final_m == pytest.approx(ref["h"], rel=1e-5)
    np.testing.assert_array_equal(res.branch, ref["branch"])
    np.testing.assert_allclose(res.sigma, ref["sigma"], atol=1e-5)
    moved = np.linalg.norm(res.samples - res.initial, axis=1)
    assert np.median(moved) > 5e-3  # the samples did contract
    np.testing.assert_allclose(res.samples, ref["samples"], atol=2e-5)
    if config.max_stages > 1:
        assert res.stages >= 2  # the plate's samples were not branch points after the first stage


def test_h0_is_the_papers(device):
    tube, _ = bent_tube(800, seed=2)
    res = l1_medial_skeleton(tube, config=L1MedialConfig(n_samples=50, max_iterations=1, h0_max_m=None), device=device)
    d_bb = np.linalg.norm(tube.max(0).astype(np.float64) - tube.min(0))
    assert res.h0_m == pytest.approx(2.0 * d_bb / 800 ** (1 / 3), rel=1e-5)


def test_tube_contracts_onto_its_centreline(device):
    tube, centre = bent_tube(5000, seed=3)
    res = l1_medial_skeleton(tube, config=L1MedialConfig(n_samples=300), device=device)
    assert res.branch.mean() > 0.95
    d = _distance_to_curve(res.samples, centre, 1.4)
    # the tube's radius is 12 mm: every sample has left the surface for the axis
    assert np.sqrt((d**2).mean()) < 1.0e-3
    assert np.percentile(d, 99) < 3.0e-3


def test_repulsion_block_skip_keeps_the_bits(monkeypatch):
    """CPU: the repulsion skips blocks of samples whose keys lie beyond h (l1_sample_bounds): the
    same samples to the last bit as with every block visited (wide ranges written instead)."""
    import warp as wp

    from stickwarp.kernels import skeleton as K

    @wp.kernel
    def every_block(x: wp.array(dtype=wp.vec3), axis: wp.array(dtype=wp.vec3), state_i: wp.array(dtype=wp.int32),
                    bounds: wp.array(dtype=wp.vec2)):
        bounds[wp.tid()] = wp.vec2(-1.0e30, 1.0e30)

    tube, _ = bent_tube(3000, seed=2)
    config = L1MedialConfig(n_samples=400, max_stages=2, max_iterations=10)
    skipped = l1_medial_skeleton(tube, config=config, device="cpu")
    monkeypatch.setattr(K, "l1_sample_bounds", every_block)
    visited = l1_medial_skeleton(tube, config=config, device="cpu")
    assert np.array_equal(skipped.samples, visited.samples)
