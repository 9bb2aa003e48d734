"""The physical bend fit: the piecewise-linear-curvature centreline fitted robustly to the skeleton.

Unknowns (14, see :mod:`stickwarp.bendfit.model`): butt point, tilt, bend-plane angle, curvature
``a + b (s - s_r) + c max(0, s - s_b)`` in the plane (and out of it, held at zero by default), the
two knots' arc lengths. The bottom knot is searched on a grid of candidates (one batch), then all
unknowns are refined together. Data: the skeleton stage's shaft polyline (bin
means, blade and hosel left out). Each iteration (a fixed count, no host sync):

1. the centreline table of every knot candidate's parameters and of their 14 finite-difference
   neighbours (one batch);
2. each polyline point's foot point on the curve (nearest table sample, then along the tangent);
3. residual = the point's offset from its foot point across the tangent (orthogonal distance);
   Jacobian = the neighbours' foot-point moves across the tangent;
4. robust weights (least squares for the first ``robust_start`` iterations, then Tukey's
   biweight) with the scale 1.4826 x median residual (floored);
5. a Levenberg-Marquardt step with a weak prior on the knots, a gauge residual that puts s = 0 at
   the butt anchor's foot point, the elastic energy and the curvature's sign as extra rows; the step is taken only if it lowers the robust cost
   (``torch.where``, on the device), else the damping grows.

The result is a :class:`PhysicalBendCurve` with the :class:`stickwarp.curve.BendCurve` interface
(``points(s)``, ``tangents(s)``, ``s_range``, ``quality``, ``ok``) so the pipeline can swap it in.

Two backends compute the same fit: ``warp`` (default), the kernels of ``kernels/bendfit.py`` in one
fixed launch schedule (:class:`stickwarp.bendfit.solver.BendFitSolver`: allocated once, replayed
as one CUDA graph on CUDA and as Warp's CPU graph on CPU), and ``torch``, this module's batched
torch ops, kept as the reference: the tests hold the two to 1e-7 in the parameters and 1e-8 m in
the centreline (they differ by float64 rounding: sums in another order, a finite-difference
Jacobian at 1e-11). On the 2-core CPU the warp backend takes 10-20 ms a fit (by the machine's
load) against 115-400 ms.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from stickwarp.bendfit import model as M
from stickwarp.bendfit.config import BendFitConfig

__all__ = ["PhysicalBendCurve", "PhysicalBendFitter", "fit_physical_bend", "QUALITY_FIELDS", "DEFAULT_SHAFT_LENGTH_M"]

#: names of :attr:`PhysicalBendCurve.quality`'s entries: the first five as
#: :data:`stickwarp.curve.QUALITY_FIELDS`, then the knots (m), the largest curvature (1/m) and the
#: iterations whose step was taken
QUALITY_FIELDS = ("ok", "residual_rms_m", "inlier_fraction", "scale_m", "points_used", "top_knot_m", "bottom_knot_m",
                  "max_curvature_per_m", "steps_taken")

DEFAULT_SHAFT_LENGTH_M = 1.45


class PhysicalBendCurve:
    """A fitted centreline (views of a fitter's buffers: its next call overwrites them; see :meth:`clone`).

    Attributes:
        params: (14,) float64 parameters (:mod:`stickwarp.bendfit.model`), in ``frame``.
        frame: (3, 3) float64 base frame (columns, world).
        s_table: (S,) uniform arc lengths from the butt (0) to the heel, metres.
        points_table, tangents_table: (S, 3) float64 centreline and unit tangents there (world, m).
        s_range: (2,) float32 arc lengths covered by the inlier polyline points, metres.
        quality: (9,) float32, :data:`QUALITY_FIELDS` (``ok`` = 1 when a curve was fitted).
        length_m: the shaft's length (heel's arc length), metres.
        reference_m: the model's reference arc length (:func:`stickwarp.bendfit.model.curvature`).
    """

    def __init__(self, params: torch.Tensor, frame: torch.Tensor, s_table: torch.Tensor, points_table: torch.Tensor,
                 tangents_table: torch.Tensor, s_range: torch.Tensor, quality: torch.Tensor, length_m: float,
                 reference_m: float = 0.6) -> None:
        self.params = params
        self.frame = frame
        self.s_table = s_table
        self.points_table = points_table
        self.tangents_table = tangents_table
        self.s_range = s_range
        self.quality = quality
        self.length_m = float(length_m)
        self.reference_m = float(reference_m)

    @property
    def device(self) -> torch.device:
        return self.params.device

    @property
    def ok(self) -> torch.Tensor:
        """0-d bool tensor: a curve was fitted (device; no sync)."""
        return self.quality[0] > 0.5

    def clone(self) -> PhysicalBendCurve:
        return PhysicalBendCurve(*(t.clone() for t in (self.params, self.frame, self.s_table, self.points_table,
                                                       self.tangents_table, self.s_range, self.quality)), self.length_m,
                                 self.reference_m)

    def _locate(self, s: torch.Tensor | np.ndarray | float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s = torch.as_tensor(s, device=self.device).to(torch.float64).reshape(-1)
        st = self.s_table
        ds = st[1] - st[0]
        idx = torch.clamp(torch.floor(s / ds), 0, st.shape[0] - 2).long()
        return s, idx, (s - st[idx]) / ds

    def points(self, s: torch.Tensor | np.ndarray | float) -> torch.Tensor:
        """Centreline points (N, 3) float32, metres (world), at arc lengths ``s`` (N,) from the
        butt, metres (beyond the table: along the end tangents)."""
        s, idx, f = self._locate(s)
        c, t = self.points_table, self.tangents_table
        out = c[idx] + f[:, None] * (c[idx + 1] - c[idx])
        before = (s < 0.0)[:, None]
        after = (s > self.s_table[-1])[:, None]
        out = torch.where(before, c[0] + s[:, None] * t[0], out)
        out = torch.where(after, c[-1] + (s - self.s_table[-1])[:, None] * t[-1], out)
        return out.float()

    def tangents(self, s: torch.Tensor | np.ndarray | float) -> torch.Tensor:
        """Unit tangents (N, 3) float32 toward the heel at arc lengths ``s`` (N,), metres."""
        s, idx, f = self._locate(s)
        t = self.tangents_table
        f = f.clamp(0.0, 1.0)[:, None]
        out = t[idx] + f * (t[idx + 1] - t[idx])
        return (out / out.norm(dim=1, keepdim=True).clamp_min(1e-12)).float()

    def curvature(self, s: torch.Tensor | np.ndarray | float) -> torch.Tensor:
        """Curvature components (2, N) float32, 1/m, at arc lengths ``s`` (N,) (model frame)."""
        s = torch.as_tensor(s, device=self.device).to(torch.float64).reshape(-1)
        return M.curvature(s, self.params, self.reference_m).float()

    def length(self) -> torch.Tensor:
        """0-d tensor: the arc length of the table (the shaft's length), metres."""
        return self.s_table[-1]


def _tukey_weight(u: torch.Tensor, c: float) -> torch.Tensor:
    x = (u / c).clamp(max=1.0)
    return (1.0 - x * x) ** 2


def _tukey_rho(u: torch.Tensor, c: float) -> torch.Tensor:
    x = (u / c).clamp(max=1.0)
    return (c * c / 6.0) * (1.0 - (1.0 - x * x) ** 3)


def _ls_weight(u: torch.Tensor) -> torch.Tensor:
    return torch.ones_like(u)


def _ls_rho(u: torch.Tensor) -> torch.Tensor:
    return 0.5 * u * u


class PhysicalBendFitter:
    """Fits the physical centreline to the skeleton's shaft polyline; buffers allocated once.

    Args:
        n_bins: polyline slots (the skeleton stage's bins).
        config: :class:`BendFitConfig`.
        device: ``"cpu"`` or ``"cuda:N"``.
        shaft_length_m: the rest shaft's butt -> heel length (default: ``config.shaft_length_m``,
            else 1.45 m).
        backend: ``"warp"`` (default): the fit as Warp kernels in one fixed launch schedule
            (:class:`stickwarp.bendfit.solver.BendFitSolver`; a CUDA graph on CUDA, no host sync);
            ``"torch"``: the reference implementation in batched torch ops (this class's methods),
            the same algorithm step for step (the tests compare the two).
        use_graph: with the ``warp`` backend, replay the frame as one captured graph (CUDA graph on
            CUDA, Warp's CPU graph on CPU).

    ``fitter(bin_sum, bin_u, bin_count, anchors)``: warp arrays as the skeleton stage fills them
    (bin sums of positions (B, vec3), of chord parameters (B,), sample counts (B,) int32, anchors
    (2, vec3: butt, heel)). Fills :attr:`curve` (a :class:`PhysicalBendCurve`), :attr:`polyline`
    (B, 3), :attr:`polyline_valid` (B,) and :attr:`weights` (B,). ``fitter.fit(points, valid,
    anchors)`` does the same from torch tensors. The previous frame's fit (when ok) is the warm
    start, moved rigidly with the anchors; :meth:`reset` forgets it.
    """

    def __init__(self, n_bins: int, config: BendFitConfig | None = None, device: str = "cpu", *,
                 shaft_length_m: float | None = None, backend: str = "warp", use_graph: bool = True) -> None:
        self.config = cfg = config or BendFitConfig()
        self.device = device
        self.n_bins = int(n_bins)
        self.length_m = float(shaft_length_m or cfg.shaft_length_m or DEFAULT_SHAFT_LENGTH_M)
        dev = torch.device(device)
        f64 = dict(dtype=torch.float64, device=dev)
        self.s_table = torch.linspace(0.0, self.length_m, cfg.samples, **f64)
        self.params = torch.zeros(M.N_PARAMS, **f64)
        self.frame = torch.eye(3, **f64)
        self.points_table = torch.zeros(cfg.samples, 3, **f64)
        self.tangents_table = torch.zeros(cfg.samples, 3, **f64)
        self.s_range = torch.zeros(2, dtype=torch.float32, device=dev)
        self.quality = torch.zeros(len(QUALITY_FIELDS), dtype=torch.float32, device=dev)
        self.polyline = torch.zeros(self.n_bins, 3, dtype=torch.float32, device=dev)
        self.polyline_valid = torch.zeros(self.n_bins, dtype=torch.int32, device=dev)
        self.weights = torch.zeros(self.n_bins, dtype=torch.float32, device=dev)
        self.curve = PhysicalBendCurve(self.params, self.frame, self.s_table, self.points_table, self.tangents_table,
                                       self.s_range, self.quality, self.length_m, cfg.reference_m)
        # finite-difference steps (metres, radians, 1/m, metres) and the knots' start, range, prior
        self._h = torch.full((M.N_PARAMS,), cfg.fd_step, **f64)
        self._eye_h = torch.diag(self._h)
        self._knot_start = torch.tensor([cfg.top_knot_m[0], cfg.bottom_knot_m[0]], **f64)
        self._knot_lo = torch.tensor([cfg.top_knot_m[1], cfg.bottom_knot_m[1]], **f64)
        self._knot_hi = torch.tensor([cfg.top_knot_m[2], cfg.bottom_knot_m[2]], **f64)
        self._prior_w = torch.zeros(M.N_PARAMS, **f64)
        self._prior_w[M.KNOTS] = (cfg.min_scale_m / cfg.knot_prior_m) ** 2
        self._prior_mean = torch.zeros(M.N_PARAMS, **f64)
        self._prior_mean[M.KNOTS] = self._knot_start
        lo, hi = cfg.bottom_knot_m[1], cfg.bottom_knot_m[2]
        self._grid = torch.linspace(lo, hi, cfg.knot_candidates, **f64)
        self._energy_s = torch.linspace(0.0, self.length_m, 16, **f64)
        self._prev_ok = torch.zeros((), dtype=torch.bool, device=dev)
        self._prev_anchors = torch.zeros(2, 3, **f64)
        self._have_prev = False
        if backend not in ("warp", "torch"):
            raise ValueError(f"backend: expected 'warp' or 'torch', got {backend!r}")
        self.backend = backend
        self._solver = None
        if backend == "warp":
            from stickwarp.bendfit.solver import BendFitSolver

            out = dict(params=self.params, frame=self.frame, points_table=self.points_table,
                       tangents_table=self.tangents_table, s_range=self.s_range, quality=self.quality,
                       polyline=self.polyline, polyline_valid=self.polyline_valid, weights=self.weights)
            self._solver = BendFitSolver(self.n_bins, cfg, device, self.length_m, out, self.s_table, use_graph=use_graph)

    def reset(self) -> None:
        """Forget the warm start (the next frame starts straight along the anchors)."""
        self._have_prev = False

    # -- one frame ------------------------------------------------------------------------------

    def __call__(self, bin_sum: wp.array, bin_u: wp.array, bin_count: wp.array, anchors: wp.array) -> PhysicalBendCurve:
        if self._solver is not None:
            warm = self.config.warm_start and self._have_prev
            self._solver.step(warm, (bin_sum, bin_count, anchors))
            self._have_prev = True
            return self.curve
        s = wp.to_torch(bin_sum).to(torch.float64)
        n = wp.to_torch(bin_count)
        valid = n > 0
        points = s / n.clamp_min(1)[:, None].to(torch.float64)
        return self.fit(points, valid, wp.to_torch(anchors))

    def fit(self, points: torch.Tensor, valid: torch.Tensor, anchors: torch.Tensor) -> PhysicalBendCurve:
        """Fits the curve to polyline points.

        Args:
            points: (B, 3) polyline points (world, metres; rows with ``valid`` false are ignored).
            valid: (B,) bool.
            anchors: (2, 3) the aligned template's butt and heel (world, metres).

        Returns:
            :attr:`curve` (views of this fitter's buffers).
        """
        cfg = self.config
        dev = self.s_table.device
        if points.shape[0] != self.n_bins:
            raise ValueError(f"points: expected ({self.n_bins}, 3), got {tuple(points.shape)}")
        if self._solver is not None:
            sv = self._solver
            sv.points.copy_(points)
            sv.valid.copy_(valid)
            sv.anchors.copy_(anchors)
            sv.step(cfg.warm_start and self._have_prev)
            self._have_prev = True
            return self.curve
        x = points.to(dev, torch.float64)
        valid = valid.to(dev).bool()
        anchors = anchors.to(dev, torch.float64)
        butt, heel = anchors[0], anchors[1]
        theta, frame, warm = self._start(butt, heel)
        n_valid = valid.sum()
        # phase 1: the bottom knot held at each grid candidate (its cost has several minima)
        K = self._grid.shape[0]
        th = theta[None].repeat(K, 1)
        th[:, 12] = self._grid
        hold = torch.zeros(K, M.N_PARAMS, dtype=torch.bool, device=dev)
        hold[:, 12] = True
        hold_3d = hold.clone()
        hold_3d[:, 13] = True  # the plane's angle is redundant while both components are free
        hold_planar = hold.clone()
        hold_planar[:, M.KAPPA_2] = True
        lam = torch.full((K,), cfg.damping, dtype=torch.float64, device=dev)
        n1 = cfg.warm_iterations if warm else cfg.iterations
        for it in range(n1):
            ls = it < (cfg.robust_start_warm if warm else cfg.robust_start)
            planar = cfg.planar and it >= cfg.plane_iterations
            if cfg.planar and it == cfg.plane_iterations:
                th = self._to_plane(th)
            th, lam, _ = self._step(th, frame, x, valid, butt, lam, ls, hold_planar if planar else hold_3d)
        # pick the best candidate (robust cost at a common scale), refine the knot by a parabola
        r, gauge, _, _, _ = self._residuals(th[:, None], frame, x, butt)
        _, scales = self._robust(r[:, 0], valid, False)
        common = scales.min().expand(K)
        cost = self._cost(r[:, 0], self._scaled(gauge, common)[:, 0], th, valid, common, False)
        i = cost.argmin().clamp(1, K - 2)
        cm, c0, cp = cost[i - 1], cost[i], cost[i + 1]
        h = self._grid[1] - self._grid[0]
        curv = cp - 2.0 * c0 + cm
        shift = torch.where(curv > 0, 0.5 * h * (cm - cp) / curv.clamp_min(1e-30), torch.zeros_like(curv)).clamp(-h, h)
        best = cost.argmin()
        theta = th[best].clone()
        theta[12] = torch.where(best == i, self._grid[i] + shift, theta[12])
        # phase 2: the best candidate alone, every unknown free
        th = theta[None]
        lam = torch.full((1,), cfg.damping, dtype=torch.float64, device=dev)
        taken = torch.zeros((), dtype=torch.float64, device=dev)
        free = torch.zeros(1, M.N_PARAMS, dtype=torch.bool, device=dev)
        if cfg.planar:
            free[:, M.KAPPA_2] = True
        else:
            free[:, 13] = True
        for _ in range(cfg.refine_iterations):
            th, lam, took = self._step(th, frame, x, valid, butt, lam, False, free)
            taken = taken + took[0]
        self._finish(th[0], frame, x, valid, butt, heel, n_valid, taken)
        return self.curve

    @staticmethod
    def _to_plane(th: torch.Tensor) -> torch.Tensor:
        """Candidates (K, 14) turned into planar ones: the bend plane is the one of the net section
        turn (the two components' integrals over the shaft), its curvature the projection on it."""
        k1, k2 = th[:, M.KAPPA_1], th[:, M.KAPPA_2]
        # net turn of each component: the curvature's integral from the top knot to the heel,
        # approximated by the value at the reference plus the slopes (any fixed weights will do)
        beta = th[:, 13]
        u1, u2 = k1[:, 0] + 0.1 * k1[:, 1], k2[:, 0] + 0.1 * k2[:, 1]
        gamma = torch.atan2(u2, u1)
        c, s = torch.cos(gamma)[:, None], torch.sin(gamma)[:, None]
        out = th.clone()
        out[:, M.KAPPA_1] = c * k1 + s * k2
        out[:, M.KAPPA_2] = 0.0
        out[:, 13] = beta + gamma
        return out

    def _start(self, butt: torch.Tensor, heel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, bool]:
        """The start: last frame's fit moved with the anchors, else straight from the butt."""
        cold = torch.zeros(M.N_PARAMS, dtype=torch.float64, device=butt.device)
        cold[M.P0] = butt
        cold[M.KNOTS] = self._knot_start
        frame_cold = M.base_frame(butt, heel)
        if not (self.config.warm_start and self._have_prev):
            return cold, frame_cold, False
        # rigid move of the previous fit: the anchors' translation and the chord's minimal rotation
        b0, h0 = self._prev_anchors[0], self._prev_anchors[1]
        a = (h0 - b0) / (h0 - b0).norm().clamp_min(1e-12)
        b = (heel - butt) / (heel - butt).norm().clamp_min(1e-12)
        axis = torch.linalg.cross(a, b, dim=-1)
        v = axis / axis.norm().clamp_min(1e-30) * torch.atan2(axis.norm(), (a * b).sum())
        R = M.rotation_vector_matrix(v)
        prev = self.params.clone()
        base = M.rotation_vector_matrix(prev[3] * self.frame[:, 0] + prev[4] * self.frame[:, 1]) @ self.frame
        warm = prev.clone()
        warm[M.P0] = R @ (prev[M.P0] - b0) + butt
        warm[M.TILT] = 0.0
        frame_warm = R @ base
        ok = self._prev_ok
        theta = torch.where(ok, warm, cold)
        frame = torch.where(ok, frame_warm, frame_cold)
        return theta, frame, True

    def _residuals(self, theta: torch.Tensor, frame: torch.Tensor, x: torch.Tensor, butt: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Normal residuals of the points and the gauge residual for K candidates' parameter batches.

        Args:
            theta: (K, Q, 13): per candidate, its parameters first, then any neighbours.

        Foot points are found on each candidate's first curve and kept for its neighbours (the
        finite-difference ones), which makes their differences the Jacobian of the orthogonal
        distance (the foot point's own move is along the tangent: first order).

        Returns:
            ``(r (K, Q, B, 3), gauge (K, Q), s_foot (K, B), points (K, S, 3), tangents (K, S, 3))``
        """
        s = self.s_table
        S = s.shape[0]
        c, t, _ = M.sample_centreline(theta, frame, s, self.length_m, self.config.reference_m)  # (K, Q, S, 3)
        c0, t0 = c[:, 0], t[:, 0]
        d2 = ((x[None, :, None, :] - c0[:, None]) ** 2).sum(-1)  # (K, B, S)
        k = d2.argmin(-1)  # (K, B)
        ck = torch.take_along_dim(c0, k[..., None], dim=1)
        tk = torch.take_along_dim(t0, k[..., None], dim=1)
        ds = s[1] - s[0]
        sj = (s[k] + ((x[None] - ck) * tk).sum(-1)).clamp(0.0, self.length_m)  # (K, B)
        idx = torch.clamp(torch.floor(sj / ds), 0, S - 2).long()
        f = ((sj - s[idx]) / ds)[..., None]  # (K, B, 1)
        Q = c.shape[1]
        gi = idx[:, None, :, None].expand(-1, Q, -1, 3)
        ca = torch.take_along_dim(c, gi, dim=2)
        cb = torch.take_along_dim(c, gi + 1, dim=2)
        cj = ca + f[:, None] * (cb - ca)  # (K, Q, B, 3)
        ta = torch.take_along_dim(t0, idx[..., None], dim=1)
        tb = torch.take_along_dim(t0, idx[..., None] + 1, dim=1)
        tj = ta + f * (tb - ta)
        tj = (tj / tj.norm(dim=-1, keepdim=True))[:, None]  # (K, 1, B, 3)
        e = x - cj
        r = e - (e * tj).sum(-1, keepdim=True) * tj
        gauge = ((c[:, :, 0] - butt) * t[:, :, 0]).sum(-1)
        return r, self._extra_rows(theta, gauge), sj, c0, t0

    def _extra_rows(self, theta: torch.Tensor, gauge: torch.Tensor) -> torch.Tensor:
        """Weighted residual rows besides the points (..., R): the gauge, the elastic energy
        (curvature samples), the one-sided sign rows (in-plane curvature >= 0 at the knots and the
        heel: between the loads the moment keeps its sign)."""
        cfg = self.config
        rows = [np.sqrt(cfg.gauge_weight) * gauge[..., None]]
        if cfg.energy_weight_m > 0:  # scaled by the robust scale in _scaled (a MAP prior's weight)
            kap = M.curvature(self._energy_s, theta, cfg.reference_m)  # (..., 2, Ne)
            wE = np.sqrt(cfg.energy_weight_m * self.length_m / self._energy_s.shape[0])
            rows.append(wE * kap.flatten(-2))
        if cfg.planar and cfg.sign_weight > 0:
            knots = theta[..., M.KNOTS]
            a, b, c = theta[..., 5], theta[..., 6], theta[..., 7]
            st, sb = knots[..., 0], knots[..., 1]
            r0 = cfg.reference_m
            k = torch.stack([a + b * (st - r0), a + b * (sb - r0), a + b * (self.length_m - r0) + c * (self.length_m - sb)], -1)
            rows.append(np.sqrt(cfg.sign_weight) * k.clamp(max=0.0))
        return torch.cat(rows, -1)

    def _scaled(self, extra: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        """The extra rows (K, Q, R) with the energy's rows times the robust scale (K,)."""
        if self.config.energy_weight_m <= 0:
            return extra
        n = 2 * self._energy_s.shape[0]
        f = torch.ones(extra.shape[0], 1, extra.shape[-1], dtype=extra.dtype, device=extra.device)
        f[:, :, 1:1 + n] = scale.reshape(-1, 1, 1).expand(-1, 1, n)
        return extra * f

    def _robust(self, r0: torch.Tensor, valid: torch.Tensor, ls: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """Weights (K, B) and scales (K,) of the residuals (K, B, 3)."""
        cfg = self.config
        mag = r0.norm(dim=-1)
        big = torch.full_like(mag, float("inf"))
        med = torch.where(valid, mag, big).sort(dim=-1).values
        nv = valid.sum().clamp_min(1)
        median = med[:, (nv - 1) // 2]  # lower median of the valid ones (index on the device)
        scale = torch.clamp(1.4826 * median, min=cfg.min_scale_m)
        u = mag / scale[:, None]
        w = _ls_weight(u) if ls else _tukey_weight(u, cfg.tukey_c)
        return torch.where(valid, w, torch.zeros_like(w)), scale

    def _cost(self, r: torch.Tensor, gauge: torch.Tensor, theta: torch.Tensor, valid: torch.Tensor, scale: torch.Tensor,
              ls: bool) -> torch.Tensor:
        """Robust cost (K,) of residuals (K, B, 3), gauge (K,), parameters (K, 13) at scales (K,) or ()."""
        cfg = self.config
        scale = scale.reshape(-1, 1)
        u = r.norm(dim=-1) / scale
        rho = _ls_rho(u) if ls else _tukey_rho(u, cfg.tukey_c)
        data = torch.where(valid, rho, torch.zeros_like(rho)).sum(-1) * scale[:, 0] ** 2
        prior = (self._prior_w * (theta - self._prior_mean) ** 2).sum(-1)
        return data + (gauge * gauge).sum(-1) + prior

    def _step(self, theta: torch.Tensor, frame: torch.Tensor, x: torch.Tensor, valid: torch.Tensor, butt: torch.Tensor,
              lam: torch.Tensor, ls: bool, hold: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One Levenberg-Marquardt step of K candidates (K, 13); ``hold`` (K, 13) marks fixed unknowns."""
        cfg = self.config
        K = theta.shape[0]
        batch = torch.cat([theta[:, None], theta[:, None] + self._eye_h], 1)  # (K, 1 + P, P)
        r, gauge, _, _, _ = self._residuals(batch, frame, x, butt)
        w, scale = self._robust(r[:, 0], valid, ls)
        gauge = self._scaled(gauge, scale)
        J = (r[:, 1:] - r[:, :1]) / self._h[:, None, None]  # (K, P, B, 3)
        Jg = (gauge[:, 1:] - gauge[:, :1]) / self._h[:, None]  # (K, P, R)
        Jw = J * w[:, None, :, None]
        A = torch.einsum("kpbi,kqbi->kpq", Jw, J) + torch.einsum("kpr,kqr->kpq", Jg, Jg)
        g = torch.einsum("kpbi,kbi->kp", Jw, r[:, 0]) + torch.einsum("kpr,kr->kp", Jg, gauge[:, 0])
        A = A + torch.diag(self._prior_w)
        g = g + self._prior_w * (theta - self._prior_mean)
        diag = A.diagonal(dim1=-2, dim2=-1)
        A = A + torch.diag_embed(lam[:, None] * diag + 1e-12)
        # a knot at its bound stepping outward is held there and the step solved again without it
        # (clamping the step instead would spoil it for the other unknowns)
        for attempt in range(2):
            free = ~hold
            keep = free[:, :, None] & free[:, None, :]
            A2 = torch.where(keep, A, torch.diag_embed(A.diagonal(dim1=-2, dim2=-1)))
            g2 = torch.where(free, g, torch.zeros_like(g))
            delta = torch.linalg.solve_ex(A2, -g2[..., None])[0][..., 0]
            if attempt == 0:
                kn, dk = theta[:, M.KNOTS], delta[:, M.KNOTS]
                out = ((kn <= self._knot_lo + 1e-9) & (dk < 0)) | ((kn >= self._knot_hi - 1e-9) & (dk > 0))
                hold = hold | torch.cat([torch.zeros(K, 11, dtype=torch.bool, device=out.device), out,
                                         torch.zeros(K, 1, dtype=torch.bool, device=out.device)], 1)
        cand = theta + delta
        cand = torch.cat([cand[:, :11], torch.minimum(torch.maximum(cand[:, M.KNOTS], self._knot_lo), self._knot_hi),
                          cand[:, 13:]], 1)
        cand = torch.where(torch.isfinite(cand), cand, theta)
        rc, gc, _, _, _ = self._residuals(cand[:, None], frame, x, butt)
        gc = self._scaled(gc, scale)
        cost0 = self._cost(r[:, 0], gauge[:, 0], theta, valid, scale, ls)
        cost1 = self._cost(rc[:, 0], gc[:, 0], cand, valid, scale, ls)
        better = cost1 <= cost0
        theta = torch.where(better[:, None], cand, theta)
        lam = torch.where(better, (lam * 0.3).clamp_min(1e-7), lam * 10.0)
        return theta, lam, better.to(torch.float64)

    def _finish(self, theta: torch.Tensor, frame: torch.Tensor, x: torch.Tensor, valid: torch.Tensor, butt: torch.Tensor,
                heel: torch.Tensor, n_valid: torch.Tensor, taken: torch.Tensor) -> None:
        cfg = self.config
        r, _, sj, c0, t0 = self._residuals(theta[None, None], frame, x, butt)
        w, scale = self._robust(r[:, 0], valid, False)
        w, scale, sj, r0 = w[0], scale[0], sj[0], r[0, 0]
        inlier = w > 0
        n_in = inlier.sum()
        mag2 = (r0 ** 2).sum(-1)
        rms = torch.sqrt(torch.where(inlier, mag2, torch.zeros_like(mag2)).sum() / n_in.clamp_min(1))
        big = torch.full_like(sj, float("inf"))
        s_lo = torch.where(inlier, sj, big).min()
        s_hi = torch.where(inlier, sj, -big).max()
        ok = (n_valid >= cfg.min_bins) & (n_in >= cfg.min_bins) & torch.isfinite(theta).all() & torch.isfinite(rms)
        kap = M.curvature(self.s_table, theta, cfg.reference_m)
        self.params.copy_(theta)
        self.frame.copy_(frame)
        self.points_table.copy_(c0[0])
        self.tangents_table.copy_(t0[0])
        self.s_range.copy_(torch.stack([s_lo, s_hi]).float())
        q = torch.stack([ok.double(), rms, n_in / n_valid.clamp_min(1), scale, n_valid.double(), theta[11], theta[12],
                         kap.norm(dim=0).max(), taken])
        self.quality.copy_(q.float())
        self.polyline.copy_(x.float())
        self.polyline_valid.copy_(valid.int())
        self.weights.copy_(w.float())
        self._prev_ok = ok.clone()
        self._prev_anchors = torch.stack([butt, heel]).clone()
        self._have_prev = True


def fit_physical_bend(
    polyline: np.ndarray | torch.Tensor,
    butt: np.ndarray | torch.Tensor,
    heel: np.ndarray | torch.Tensor,
    *,
    config: BendFitConfig | None = None,
    shaft_length_m: float | None = None,
    device: str = "cpu",
    backend: str = "warp",
) -> PhysicalBendCurve:
    """The physical centreline through shaft skeleton points (a functional wrapper, cold start).

    Args:
        polyline: (M, 3) skeleton points of the shaft (any order), metres (world).
        butt, heel: (3,) the aligned template's butt and heel, metres (world).
        config: :class:`BendFitConfig`.
        shaft_length_m: the rest shaft's length, metres (default: the config's, else 1.45).
        backend: ``"warp"`` (kernels) or ``"torch"`` (the reference), see :class:`PhysicalBendFitter`.

    Returns:
        :class:`PhysicalBendCurve` (its own buffers) on ``device``.
    """
    p = torch.as_tensor(np.asarray(torch.as_tensor(polyline).detach().cpu().numpy(), np.float64).reshape(-1, 3))
    if len(p) < 6:
        raise ValueError(f"polyline: expected at least 6 points, got {len(p)}")
    anchors = torch.stack([torch.as_tensor(np.asarray(torch.as_tensor(a).detach().cpu().numpy(), np.float64).reshape(3))
                           for a in (butt, heel)])
    fitter = PhysicalBendFitter(len(p), config, device, shaft_length_m=shaft_length_m, backend=backend)
    fitter.fit(p.to(device), torch.ones(len(p), dtype=torch.bool, device=device), anchors.to(device))
    return fitter.curve
