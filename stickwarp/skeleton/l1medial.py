"""The L1-medial skeleton of a point cloud (Huang, Wu, Cohen-Or, Gong, Zhang, Li, Chen 2013,
"L1-medial skeleton of point cloud", ACM TOG 32(4); thesis 3.5 and 4.4.3), as Warp kernels.

What is computed (the paper's definitions; deviations are marked *):

- Input Q = {q_j} (the pruned cloud), sample set X = {x_i}: |X| = ``n_samples`` points of Q
  (* a stratified random subset along a sweep axis rather than a plain random one: sample k is the
  input point of sweep rank floor((k + u_k) |J| / |X|), u_k uniform in [0, 1) from ``seed``).
- theta(r) = exp(-r^2 / (h/2)^2) (eq. 1), with support radius h: pairs further than h apart do not
  interact (the paper's "support radius"; the authors' code queries neighbours within h).
- The fixed-point iteration of eq. 4 (the gradient of eq. 1 with the conditional regularisation of
  eq. 3 set to zero), all samples updated together from the previous positions::

      x_i <- sum_j q_j alpha_ij / sum_j alpha_ij
             + mu sigma_i sum_{i' != i} (x_i - x_i') beta_ii' / sum_{i' != i} beta_ii'
      alpha_ij = theta(|x_i - q_j|) / |x_i - q_j|,   beta_ii' = theta(|x_i - x_i'|) / |x_i - x_i'|^2

  sigma_i = lambda_2 / (lambda_0 + lambda_1 + lambda_2) (eq. 2), the eigenvalues of the weighted
  covariance C_i = sum_{i' != i} theta(|x_i - x_i'|) (x_i - x_i')^T (x_i - x_i') of the current
  iterate. Pairs closer than ``min_distance_m`` are left out (alpha and beta are singular at r = 0).
- h0 = 2 d_bb / cbrt(|J|) (section 4.2), d_bb the bounding-box diagonal of Q (* capped at
  ``h0_max_m``, 0.15 m by default: see :class:`L1MedialConfig`).
- A stage iterates until the mean move of the free samples is below ``move_tolerance_m`` or
  ``max_iterations`` (the authors' code: 5e-4, 55). At its end sigma is averaged over each free
  sample's k = 5 nearest free samples (itself included) and samples above 0.9 become branch points,
  fixed from then on (* the paper's tracing of candidates along the PCA direction, which keeps only
  traces of at least 5 points, is not done, nor are bridge points and the removal of isolated
  points: the stick is a single branch). The next stage grows h_i = h_{i-1} + h0/2, up to
  ``max_stages``.
- Neither the density weighting (section 4.3) nor the paper's re-centring (4.4) is applied here;
  see :mod:`stickwarp.skeleton.prune` for the template-based re-centring of the input.

Neighbour search: the input is sorted once by its projection on a sweep axis (``radix_sort_pairs``),
so the points within h of a sample are found in one contiguous key window [t - h, t + h] (exact:
|key difference| <= distance); on CUDA ``lanes_cuda`` threads share a sample's window. The samples'
own interactions are all-pairs (|X| ~ 1,000). Everything stays on the device; each stage's loop is a
``wp.capture_while`` on an on-device condition (a conditional node inside a CUDA graph).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import warp as wp

from stickwarp.kernels import skeleton as K
from stickwarp.skeleton.config import L1MedialConfig

__all__ = ["L1MedialSolver", "L1MedialResult", "l1_medial_skeleton", "principal_axis"]


class L1MedialSolver:
    """L1-medial contraction of one cloud per call, buffers allocated once.

    Args:
        capacity: most input points per call.
        config: the paper's parameters (:class:`L1MedialConfig`).
        device: ``"cpu"`` or ``"cuda:N"``.

    Call with ``points`` (N <= capacity, vec3, metres), ``mask`` (N,) int32 (non-zero: an input
    point) and ``axis`` (1,) vec3, a unit sweep direction (any direction is correct; one along the
    cloud's length is fast). Results stay on the device: ``x`` (I,) samples, ``x_init`` their start,
    ``active`` / ``branch`` (I,) int32, ``sigma`` (I,), ``state_i`` / ``state_f`` (slots in
    :mod:`stickwarp.kernels.skeleton`).
    """

    def __init__(self, capacity: int, config: L1MedialConfig | None = None, device: str = "cpu") -> None:
        self.config = cfg = config or L1MedialConfig()
        self.device = device
        self.capacity = int(capacity)
        self.n_samples = int(cfg.n_samples)
        self.lanes = 1 if wp.get_device(device).is_cpu else max(1, int(cfg.lanes_cuda))
        cap, ns = max(self.capacity, 1), self.n_samples
        self.keys = wp.zeros(2 * cap, dtype=float, device=device)
        self.values = wp.zeros(2 * cap, dtype=wp.int32, device=device)
        self.sorted_points = wp.zeros(cap, dtype=wp.vec3, device=device)
        self.x = wp.zeros(ns, dtype=wp.vec3, device=device)
        self.x_new = wp.zeros(ns, dtype=wp.vec3, device=device)
        self.x_init = wp.zeros(ns, dtype=wp.vec3, device=device)
        self.active = wp.zeros(ns, dtype=wp.int32, device=device)
        self.branch = wp.zeros(ns, dtype=wp.int32, device=device)
        self.branch_next = wp.zeros(ns, dtype=wp.int32, device=device)
        self.sigma = wp.zeros(ns, dtype=float, device=device)
        self.moves = wp.zeros(ns, dtype=float, device=device)  # each sample's move in the last iteration
        self.sigma_smooth = wp.zeros(ns, dtype=float, device=device)
        self.state_i = wp.zeros(K.SI_SIZE, dtype=wp.int32, device=device)
        self.state_f = wp.zeros(K.SF_SIZE, dtype=float, device=device)
        self.cond = wp.zeros(1, dtype=wp.int32, device=device)
        jitter = np.random.default_rng(cfg.seed).random(ns).astype(np.float32)
        self.jitter = wp.array(np.minimum(jitter, np.float32(0.99999)), dtype=float, device=device)
        self._axis = None
        # the repulsion's blocks of samples and their key ranges (CPU, one lane: l1_step skips far blocks)
        self.bounds = wp.zeros(-(-ns // K.L1_BOUND_BLOCK), dtype=wp.vec2, device=device)

    # -- one fixed-point iteration: the body of the stage's on-device loop
    def _iteration(self) -> None:
        cfg, d = self.config, self.device
        if self.lanes == 1:
            wp.launch(K.l1_sample_bounds, dim=self.bounds.shape[0], inputs=[self.x, self._axis, self.state_i],
                      outputs=[self.bounds], device=d)
        wp.launch(
            K.l1_step,
            dim=self.n_samples * self.lanes,
            block_dim=self.lanes if self.lanes > 1 else None,
            inputs=[self.x, self.active, self.branch, self.sorted_points, self.keys, self._axis, self.state_i,
                    self.state_f, self.lanes, cfg.min_distance_m, cfg.mu, self.bounds],
            outputs=[self.x_new, self.sigma, self.moves],
            device=d,
        )
        # CUDA: a block of 256 sums the moves (a tile sum); CPU: one thread, in sample order
        sum_lanes = 1 if wp.get_device(d).is_cpu else 256
        wp.launch(
            K.l1_commit,
            dim=-(-max(self.n_samples, sum_lanes) // sum_lanes) * sum_lanes,
            block_dim=sum_lanes if sum_lanes > 1 else None,
            inputs=[self.x, self.x_new, self.moves, self.state_i, self.state_f, cfg.move_tolerance_m,
                    cfg.max_iterations, sum_lanes],
            outputs=[self.cond],
            device=d,
        )

    def __call__(self, points: wp.array, mask: wp.array, axis: wp.array) -> None:
        n = points.shape[0]
        if n > self.capacity:
            raise ValueError(f"points: {n} exceed the solver's capacity {self.capacity}")
        if mask.shape[0] != n:
            raise ValueError(f"mask: expected {n} entries, got {mask.shape[0]}")
        cfg, d, ns = self.config, self.device, self.n_samples
        self._axis = axis
        wp.launch(K.l1_reset, dim=1, inputs=[self.state_i, self.state_f], device=d)
        if n > 0:
            wp.launch(K.l1_keys, dim=n, inputs=[points, mask, axis], outputs=[self.keys, self.values, self.state_i, self.state_f], device=d)
            wp.utils.radix_sort_pairs(self.keys, self.values, n)
            wp.launch(K.l1_gather, dim=n, inputs=[points, self.values], outputs=[self.sorted_points], device=d)
        wp.launch(
            K.l1_params, dim=1,
            inputs=[self.state_i, self.state_f, ns, float(cfg.h0_m or 0.0), float(cfg.h0_max_m or 0.0), int(cfg.min_points)],
            outputs=[self.cond], device=d,
        )
        wp.launch(
            K.l1_init_samples, dim=ns, inputs=[self.sorted_points, self.jitter, self.state_i],
            outputs=[self.x, self.x_init, self.active, self.branch, self.sigma], device=d,
        )
        for stage in range(cfg.max_stages):
            if stage > 0:
                wp.launch(K.l1_stage_begin, dim=ns, inputs=[self.branch, self.branch_next, self.state_i, self.state_f,
                                                            cfg.h_step_fraction], outputs=[self.cond], device=d)
            wp.capture_while(self.cond, self._iteration)
            wp.launch(
                K.l1_stage_end, dim=ns * self.lanes, block_dim=self.lanes if self.lanes > 1 else None,
                inputs=[self.x, self.active, self.branch, self.sigma, self.state_i, cfg.sigma_knn, cfg.branch_sigma,
                        self.lanes],
                outputs=[self.branch_next, self.sigma_smooth], device=d,
            )
        wp.copy(self.branch, self.branch_next)


@dataclasses.dataclass
class L1MedialResult:
    """Host copy of one contraction (float32 metres).

    Attributes:
        samples: (I, 3) contracted samples (active ones only).
        initial: (I, 3) their starting points.
        branch: (I,) bool, became branch points.
        sigma: (I,) directionality of the last iteration.
        h0_m: initial support radius used; h_final_m: the last stage's.
        iterations: fixed-point iterations over all stages; stages: stages that iterated.
        mean_move_m: mean move of the last iteration.
    """

    samples: np.ndarray
    initial: np.ndarray
    branch: np.ndarray
    sigma: np.ndarray
    h0_m: float
    h_final_m: float
    iterations: int
    stages: int
    mean_move_m: float


def principal_axis(points: np.ndarray) -> np.ndarray:
    """Unit direction of largest spread of (N, 3) points (host-side PCA)."""
    p = np.asarray(points, np.float64)
    c = p - p.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    return vt[0]


def l1_medial_skeleton(
    points: np.ndarray | torch.Tensor,
    *,
    config: L1MedialConfig | None = None,
    axis: np.ndarray | None = None,
    device: str = "cpu",
) -> L1MedialResult:
    """Contract a cloud to its L1-medial skeleton (a convenience wrapper of :class:`L1MedialSolver`).

    Args:
        points: (N, 3) input Q, metres.
        config: parameters; ``axis``: unit sweep direction (default: the principal axis).

    Returns:
        :class:`L1MedialResult` on the host.
    """
    p = np.ascontiguousarray(torch.as_tensor(points).detach().cpu().numpy(), dtype=np.float32).reshape(-1, 3)
    if len(p) == 0:
        raise ValueError("points: expected a non-empty (N, 3) cloud")
    a = principal_axis(p) if axis is None else np.asarray(axis, np.float64)
    a = (a / np.linalg.norm(a)).astype(np.float32)
    solver = L1MedialSolver(len(p), config, device)
    solver(wp.array(p, dtype=wp.vec3, device=device), wp.ones(len(p), dtype=wp.int32, device=device),
           wp.array(a[None], dtype=wp.vec3, device=device))
    si, sf = solver.state_i.numpy(), solver.state_f.numpy()
    act = solver.active.numpy().astype(bool)
    return L1MedialResult(
        samples=solver.x.numpy()[act],
        initial=solver.x_init.numpy()[act],
        branch=solver.branch.numpy()[act].astype(bool),
        sigma=solver.sigma.numpy()[act],
        h0_m=float(sf[1]),
        h_final_m=float(sf[0]),
        iterations=int(si[3]),
        stages=int(si[6]),
        mean_move_m=float(sf[4]),
    )
