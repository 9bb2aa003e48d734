"""The physical bend fit as Warp kernels: allocate once, ``step`` per frame (capturable).

:class:`BendFitSolver` runs the algorithm of the torch reference (:class:`stickwarp.bendfit.fit.
PhysicalBendFitter` with ``backend="torch"``) step for step in float64 - the same knot candidates,
Levenberg-Marquardt iterations, finite-difference Jacobian, robust weights and accept tests - as a
fixed schedule of launches (``kernels/bendfit.py``) on buffers allocated in ``__init__``. Nothing
is read back on the host inside a frame, so the whole frame is one graph: on CUDA a CUDA graph
(``wp.ScopedCapture``), on CPU Warp's recorded launches. Two schedules exist, the cold start
(``iterations`` per candidate) and the warm start from the previous frame (``warm_iterations``).

Where the torch reference spends its time (profiled on the 2-core CPU, one torch thread, per fit
of 11 knot candidates x 8 + 8 Levenberg-Marquardt steps, no line search, no autograd: the
Jacobian is finite differences over 15 parameter sets): about 60 % in the brute-force foot-point
search, the (11, 64, 193, 3) distance tensor built, squared, summed and arg-minimised twice per step;
about 10 % in the centreline tables of the 15 parameter sets; the rest in gathers, small ops and
the Python dispatch of ~27,000 torch calls (views included). The kernels do the same arithmetic
once per element, skip the table samples that the step bound proves farther than the best so
far (~12 of 193 visited), skip the tables of held unknowns (their Jacobian columns are never
read), and replay the ~200 launches as one graph.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp
from stickwarp.device import cuda_graphs_allowed

from stickwarp.bendfit import model as M
from stickwarp.bendfit.config import BendFitConfig

__all__ = ["BendFitSolver"]

_SETS = M.N_PARAMS + 1  # a parameter set and its finite-difference neighbours


def _bits(indices) -> int:
    out = 0
    for i in indices:
        out |= 1 << int(i)
    return out


class BendFitSolver:
    """Buffers and the launch schedule of one fitter.

    Args:
        n_bins: polyline slots (B).
        config: :class:`BendFitConfig`.
        device: ``"cpu"`` or ``"cuda:N"``.
        length_m: the shaft's length (the table's last arc length), metres.
        out: the fitter's output tensors (float64 ``params`` (14,), ``frame`` (3, 3),
            ``points_table`` / ``tangents_table`` (S, 3); float32 ``s_range`` (2,), ``quality``
            (9,), ``polyline`` (B, 3), ``weights`` (B,); int32 ``polyline_valid`` (B,)); written in
            place (shared memory, no copies).
        s_table: (S,) float64 the table's arc lengths (the reference's ``linspace``).
        use_graph: replay one captured graph per frame (a CUDA graph on CUDA devices, Warp's CPU
            graph on CPU); else the recorded launches one by one.

    :meth:`step` fits one frame: from the skeleton's bins (Warp arrays), or from the staging
    buffers :attr:`points` (B, 3) float64, :attr:`valid` (B,) int32 and :attr:`anchors` (2, 3)
    float64 (torch views; write into them first).
    """

    def __init__(self, n_bins: int, config: BendFitConfig, device: str, length_m: float, out: dict[str, torch.Tensor],
                 s_table: torch.Tensor, *, use_graph: bool = True) -> None:
        from stickwarp.kernels import bendfit as K

        self.K = K
        self.config = cfg = config
        self.device = device
        self.wp_device = wp.get_device(device)
        self.n_bins = B = int(n_bins)
        self.length_m = float(length_m)
        S = int(cfg.samples)
        self.n_samples = S
        Kc = int(cfg.knot_candidates)
        if Kc < 3:
            raise ValueError(f"knot_candidates: expected at least 3, got {Kc}")
        self.n_candidates = Kc
        dev = self.wp_device
        f64 = dict(dtype=torch.float64, device=torch.device(device))
        self._keep = []  # torch tensors whose memory Warp arrays share

        def from_torch(t: torch.Tensor, dtype=None) -> wp.array:
            t = t.contiguous()
            self._keep.append(t)
            return wp.from_torch(t, dtype=dtype) if dtype is not None else wp.from_torch(t)

        # inputs (staging)
        self.points = torch.zeros(B, 3, **f64)
        self.valid = torch.zeros(B, dtype=torch.int32, device=torch.device(device))
        self.anchors = torch.zeros(2, 3, **f64)
        self._x = from_torch(self.points, wp.vec3d)
        self._valid = from_torch(self.valid)
        self._anchors = from_torch(self.anchors, wp.vec3d)
        # constants
        self._s = from_torch(s_table.to(**f64))
        self._fd_h = wp.array(np.full(M.N_PARAMS, cfg.fd_step), dtype=wp.float64, device=dev)
        prior_w = np.zeros(M.N_PARAMS)
        prior_w[M.KNOTS] = (cfg.min_scale_m / cfg.knot_prior_m) ** 2
        prior_mean = np.zeros(M.N_PARAMS)
        prior_mean[M.KNOTS] = (cfg.top_knot_m[0], cfg.bottom_knot_m[0])
        self._prior_w = wp.array(prior_w, dtype=wp.float64, device=dev)
        self._prior_mean = wp.array(prior_mean, dtype=wp.float64, device=dev)
        self._grid = from_torch(torch.linspace(cfg.bottom_knot_m[1], cfg.bottom_knot_m[2], Kc, **f64))
        self._energy_n = 16 if cfg.energy_weight_m > 0 else 0
        self._energy_s = from_torch(torch.linspace(0.0, self.length_m, 16, **f64))
        self._energy_w = float(np.sqrt(cfg.energy_weight_m * self.length_m / 16)) if self._energy_n else 0.0
        self._sign = 1 if (cfg.planar and cfg.sign_weight > 0) else 0
        self.n_rows = R = 1 + 2 * self._energy_n + 3 * self._sign
        # work buffers, allocated once
        z = lambda shape, dtype: wp.zeros(shape, dtype=dtype, device=dev)  # noqa: E731
        P = M.N_PARAMS
        self._theta = z((Kc, P), wp.float64)
        self._theta2 = z((1, P), wp.float64)
        self._cand = z((Kc, P), wp.float64)
        self._lam = z(Kc, wp.float64)
        self._taken = z(Kc, wp.float64)
        self._frame = z(1, wp.mat33d)
        self._state = z(K.SI_SIZE, wp.int32)
        self._base = z((Kc, _SETS), wp.mat33d)
        self._plane = z((Kc, _SETS), wp.vec2d)
        self._T = z((Kc, _SETS, S), wp.vec3d)
        self._C = z((Kc, _SETS, S), wp.vec3d)
        self._E = z((Kc, _SETS, R), wp.float64)
        self._r0 = z((Kc, B), wp.vec3d)
        self._mag = z((Kc, B), wp.float64)
        self._sj = z((Kc, B), wp.float64)
        self._J = z((Kc, P, B), wp.vec3d)
        self._scale = z(Kc, wp.float64)
        self._w = z((Kc, B), wp.float64)
        self._sel = z((Kc, B), wp.float64)
        self._Jg = z((Kc, P, R), wp.float64)
        self._A = z((Kc, P, P), wp.float64)
        self._g = z((Kc, P), wp.float64)
        self._delta = z((Kc, P), wp.float64)
        self._cost = z(Kc, wp.float64)
        # the trial's tables and residuals
        self._cbase = z((Kc, 1), wp.mat33d)
        self._cplane = z((Kc, 1), wp.vec2d)
        self._cT = z((Kc, 1, S), wp.vec3d)
        self._cC = z((Kc, 1, S), wp.vec3d)
        self._cE = z((Kc, 1, R), wp.float64)
        self._cr = z((Kc, B), wp.vec3d)
        self._cmag = z((Kc, B), wp.float64)
        self._csj = z((Kc, B), wp.float64)
        # outputs (the fitter's tensors) and the warm start's state
        self._out = {
            "params": from_torch(out["params"]),
            "frame": from_torch(out["frame"].view(1, 3, 3), wp.mat33d),
            "points_table": from_torch(out["points_table"], wp.vec3d),
            "tangents_table": from_torch(out["tangents_table"], wp.vec3d),
            "s_range": from_torch(out["s_range"]),
            "quality": from_torch(out["quality"]),
            "polyline": from_torch(out["polyline"], wp.vec3),
            "polyline_valid": from_torch(out["polyline_valid"]),
            "weights": from_torch(out["weights"]),
        }
        self._prev_anchors = z(2, wp.vec3d)
        self._prev_ok = z(1, wp.int32)
        self.use_graph = bool(use_graph) and cuda_graphs_allowed()
        # samples per thread of the tangents: one on CUDA; the whole table on CPU, where a launch
        # runs its threads one after the other and a thread's set-up would be repeated per sample
        # (set :attr:`samples_per_thread` before the first step to choose; the tests run the CUDA
        # layout on CPU too)
        self.samples_per_thread = 1 if self.wp_device.is_cuda else S
        # threads per block of the normal equations' entries and of the accept test (their sums
        # over the points split between lanes, then a tile sum): 32 on CUDA, 1 on CPU, whose blocks
        # are one thread (unless ``wp.config.enable_cpu_blocks``; set before the first step)
        self.lanes = 32 if self.wp_device.is_cuda else 1
        # the CUDA layout's integral and foot points read the centreline tables from shared memory
        self.tile_tables = True
        self._bins_in = None  # the bins' arrays the "bins" schedules read
        self._bins_staged = None  # the fitter's own copies of other bins
        self._schedules: dict[tuple, list] = {}
        self._graphs: dict[tuple, object] = {}

    # -- the schedule ---------------------------------------------------------------------------

    @property
    def _fused(self) -> int:
        """1 in the CUDA layout: small per-set or per-row quantities are computed where they are used
        (fewer launches; the repetition runs in parallel), 0 on CPU (computed once, then read)."""
        return 0 if self.samples_per_thread > 1 else 1

    @property
    def _tiled(self) -> int:
        """1 in the CUDA layout (with :attr:`tile_tables`) for a table of at most ``BENDFIT_TILE``
        samples: a block loads a set's table into shared memory at once, its lanes read it there
        (the same values: the same results)."""
        return int(self.tile_tables and self.samples_per_thread == 1 and self.n_samples <= int(self.K.BENDFIT_TILE))

    @property
    def _prefix_lanes(self) -> int:
        """Threads per parameter set of the centreline's integral: 32 in the CUDA layout (every lane
        sums the samples before its run itself: the same bits as one thread), 1 on CPU."""
        return 1 if self.samples_per_thread > 1 else 32

    def _record(self, kernel, dim, inputs, block_dim: int | None = None) -> object:
        return wp.launch(kernel, dim=dim, inputs=inputs, device=self.wp_device, record_cmd=True,
                         block_dim=block_dim)

    def _tables(self, cmds: list, theta: wp.array, n: int, sets: int, base, plane, T, C, E, setup: bool,
                held: int = 0) -> None:
        K, cfg = self.K, self.config
        chunk = max(1, int(self.samples_per_thread))
        fused = self._fused
        if setup and not fused:
            cmds.append(self._record(K.bendfit_setup, (n, sets), [theta, self._fd_h, held, self._frame, base, plane]))
        cmds.append(self._record(K.bendfit_tangents, (n, 10 if sets > 1 else 1, (self.n_samples + chunk - 1) // chunk),
                                 [theta, self._fd_h, held, self._frame, fused, base, plane, self._s, self.n_samples,
                                  chunk, wp.float64(cfg.reference_m), T]))
        lanes = self._prefix_lanes
        cmds.append(self._record(K.bendfit_prefix, n * sets * lanes, [
            theta, self._fd_h, T, held, self._s, self.n_samples, self._anchors, self._energy_s, self._energy_n,
            wp.float64(self._energy_w), self._sign, wp.float64(np.sqrt(cfg.sign_weight)),
            wp.float64(np.sqrt(cfg.gauge_weight)), wp.float64(cfg.reference_m), wp.float64(self.length_m), sets,
            lanes, self._tiled, C, E], lanes if lanes > 1 else None))

    def _foot(self, cmds: list, n: int, sets: int, C, T, r0, mag, sj, held: int = 0) -> None:
        # tiled (CUDA): a block per candidate, its points' threads (rounded up to a warp) share the table
        tiled = self._tiled and self.n_bins <= 1024
        lanes = -(-self.n_bins // 32) * 32 if tiled else self.n_bins
        cmds.append(self._record(self.K.bendfit_foot, n * lanes, [
            C, T, sets, self._s, self.n_samples, wp.float64(self.length_m), self._x, self._valid, self._fd_h, held,
            lanes, int(tiled), r0, mag, sj, self._J], lanes if tiled else None))

    def _scale_cmd(self, cmds: list, n: int, mag) -> None:
        if self.samples_per_thread > 1:  # CPU: a selection per candidate
            cmds.append(self._record(self.K.bendfit_scale_select, n, [
                mag, self._valid, self.n_bins, self._state, wp.float64(self.config.min_scale_m), self._sel, self._scale]))
        else:  # CUDA: a thread per point counts its rank
            cmds.append(self._record(self.K.bendfit_scale, (n, self.n_bins), [
                mag, self._valid, self.n_bins, self._state, wp.float64(self.config.min_scale_m), self._scale]))

    def _step(self, cmds: list, theta: wp.array, n: int, ls: bool, held: int) -> None:
        """One Levenberg-Marquardt step of n candidates (the reference's ``_step``)."""
        K, cfg, P = self.K, self.config, M.N_PARAMS
        c = wp.float64(cfg.tukey_c)
        # the Jacobian columns of held unknowns are never read: their tables are skipped
        self._tables(cmds, theta, n, _SETS, self._base, self._plane, self._T, self._C, self._E, True, held)
        self._foot(cmds, n, _SETS, self._C, self._T, self._r0, self._mag, self._sj, held)
        self._scale_cmd(cmds, n, self._mag)
        qc = 1 if self._fused else P + 1  # entries per thread: a row on CPU, one on CUDA
        fused = self._fused  # CUDA: weights and the extra rows' Jacobian inside the normal kernel
        if not fused:
            cmds.append(self._record(K.bendfit_weights, (n, P + 1), [
                self._mag, self._E, self.n_rows, self._energy_n, self._scale, self._valid, self.n_bins, int(ls), c,
                self._fd_h, held, self._w, self._Jg]))
        lanes = int(self.lanes)
        block = lanes if lanes > 1 else None
        if fused:  # a block of lanes per entry
            cmds.append(self._record(K.bendfit_normal_lanes, n * P * (P + 1) * lanes, [
                self._J, self._r0, self._mag, self._E, self.n_rows, self._energy_n, self._scale, self._valid,
                self.n_bins, int(ls), c, self._fd_h, theta, self._prior_w, self._prior_mean, self._lam, held, lanes,
                self._A, self._g], block))
        else:
            cmds.append(self._record(K.bendfit_normal, (n, P, (P + qc) // qc), [
                self._J, self._r0, self._w, self._mag, self._E, self._Jg, self.n_rows, self._energy_n, self._scale,
                self._valid, self.n_bins, int(ls), c, self._fd_h, fused, theta, self._prior_w, self._prior_mean,
                self._lam, held, qc, self._A, self._g]))
        lo = wp.vec2d(cfg.top_knot_m[1], cfg.bottom_knot_m[1])
        hi = wp.vec2d(cfg.top_knot_m[2], cfg.bottom_knot_m[2])
        # CUDA layout: a block of 16 lanes per candidate's Cholesky (a row each)
        solve_lanes = 16 if lanes > 1 else 1
        cmds.append(self._record(K.bendfit_solve, n * solve_lanes, [
            self._A, self._g, theta, held, lo, hi, self._frame, self._fd_h, self._fused, self._delta, self._cand,
            self._cbase, self._cplane, solve_lanes], solve_lanes if solve_lanes > 1 else None))
        self._tables(cmds, self._cand, n, 1, self._cbase, self._cplane, self._cT, self._cC, self._cE, False)
        self._foot(cmds, n, 1, self._cC, self._cT, self._cr, self._cmag, self._csj)
        cmds.append(self._record(K.bendfit_accept, n * lanes, [
            self._r0, self._E, self._cr, self._cE, self._cand, self._scale, self._valid, self.n_bins, self.n_rows,
            self._energy_n, int(ls), c, self._prior_w, self._prior_mean, lanes, theta, self._lam, self._taken], block))

    def _schedule(self, warm: bool, bins: tuple | None) -> list:
        """The launches of one frame (the reference's ``fit``), recorded once per kind of start."""
        K, cfg, P = self.K, self.config, M.N_PARAMS
        Kc, B = self.n_candidates, self.n_bins
        c = wp.float64(cfg.tukey_c)
        cmds: list = []
        if bins is not None:
            bin_sum, bin_count, anchors = bins
            cmds.append(self._record(K.bendfit_bins_to_points, B, [bin_sum, bin_count, anchors, self._x, self._valid,
                                                                   self._anchors]))
        cmds.append(self._record(K.bendfit_start, 1, [
            self._anchors, self._valid, B, int(warm), self._out["params"], self._out["frame"], self._prev_anchors,
            self._prev_ok, wp.vec2d(cfg.top_knot_m[0], cfg.bottom_knot_m[0]), self._grid, Kc,
            wp.float64(cfg.damping), self._theta, self._lam, self._frame, self._state]))
        # phase 1: every knot candidate, the bottom knot held
        hold_3d = _bits([12, 13])
        hold_planar = _bits([12, 8, 9, 10])
        n1 = cfg.warm_iterations if warm else cfg.iterations
        robust_start = cfg.robust_start_warm if warm else cfg.robust_start
        for it in range(n1):
            ls = it < robust_start
            planar = cfg.planar and it >= cfg.plane_iterations
            if cfg.planar and it == cfg.plane_iterations:
                cmds.append(self._record(K.bendfit_to_plane, Kc, [self._theta]))
            self._step(cmds, self._theta, Kc, ls, hold_planar if planar else hold_3d)
        # the best candidate, its knot refined by a parabola
        self._tables(cmds, self._theta, Kc, 1, self._base, self._plane, self._T, self._C, self._E, True)
        self._foot(cmds, Kc, 1, self._C, self._T, self._r0, self._mag, self._sj)
        self._scale_cmd(cmds, Kc, self._mag)
        cmds.append(self._record(K.bendfit_candidate_cost, Kc, [
            self._theta, Kc, self._r0, self._E, self._scale, self._valid, B, self.n_rows, self._energy_n, c,
            self._prior_w, self._prior_mean, self._cost]))
        cmds.append(self._record(K.bendfit_select, 1, [
            self._theta, Kc, self._grid, wp.float64(cfg.damping), self._cost, self._theta2, self._lam, self._taken]))
        # phase 2: the best candidate, every unknown free
        free = _bits([8, 9, 10]) if cfg.planar else _bits([13])
        for _ in range(cfg.refine_iterations):
            self._step(cmds, self._theta2, 1, False, free)
        self._tables(cmds, self._theta2, 1, 1, self._base, self._plane, self._T, self._C, self._E, True)
        self._foot(cmds, 1, 1, self._C, self._T, self._r0, self._mag, self._sj)
        self._scale_cmd(cmds, 1, self._mag)
        o = self._out
        cmds.append(self._record(K.bendfit_finish, max(self.n_samples, B), [
            self._theta2, self._frame, self._C, self._T, self.n_samples, self._s, self._r0, self._mag, self._sj,
            self._scale, self._x, self._valid, B, self._state, self._anchors, c, int(cfg.min_bins),
            wp.float64(cfg.reference_m), self._taken, o["params"], o["frame"], o["points_table"], o["tangents_table"],
            o["s_range"], o["quality"], o["polyline"], o["polyline_valid"], o["weights"], self._prev_anchors,
            self._prev_ok]))
        return cmds

    # -- one frame ------------------------------------------------------------------------------

    def _run(self, warm: bool, source: str, bins: tuple | None) -> None:
        key = (bool(warm), source)
        cmds = self._schedules.get(key)
        if cmds is None:
            cmds = self._schedules[key] = self._schedule(warm, bins)
        cuda = self.wp_device.is_cuda
        if cuda:
            # torch's current stream and Warp's: the staging copies and the readers of the outputs
            # (torch ops) are ordered with the launches without a host sync
            from stickwarp.device import warp_stream

            wts = warp_stream(torch.cuda.current_stream(torch.device(self.device)))
            ws = wp.get_stream(self.wp_device)
            same = wts.cuda_stream == ws.cuda_stream
            if not same:
                ws.wait_stream(wts)
        if self.use_graph:
            graph = self._graphs.get(key)
            if graph is None:
                # recording the launches loaded the module; no warm-up run (it would move the warm
                # start's state on by a frame). On CPU Warp replays the captured launches without
                # their Python dispatch (~200 launches a frame).
                with wp.ScopedCapture(device=self.wp_device, force_module_load=False) as capture:
                    for cmd in cmds:
                        cmd.launch()
                graph = self._graphs[key] = capture.graph
            wp.capture_launch(graph)
        else:
            for cmd in cmds:
                cmd.launch()
        if cuda and not same:
            wts.wait_stream(ws)

    def step(self, warm: bool, bins: tuple[wp.array, wp.array, wp.array] | None = None) -> None:
        """One frame: the fit, into the output tensors (no allocation, no host sync).

        Args:
            warm: start from the previous fit (moved with the anchors, when it was ok) with
                ``warm_iterations``; else straight along the anchors with ``iterations``.
            bins: the skeleton's ``(bin_sum, bin_count, anchors)`` (see :meth:`step_bins`), or
                ``None``: the staging buffers :attr:`points`, :attr:`valid`, :attr:`anchors`.
        """
        if bins is None:
            self._run(warm, "points", None)
        else:
            self.step_bins(*bins, warm)

    def step_bins(self, bin_sum: wp.array, bin_count: wp.array, anchors: wp.array, warm: bool) -> None:
        """Fits to the skeleton's bins: sums of positions (B,) vec3, counts (B,) int32, anchors (2,)
        vec3 (butt, heel), metres. The schedule reads the arrays of the first call in place (the
        skeleton stage's buffers, refilled every frame); other arrays are copied into the fitter's
        own first (three small device copies before the graph)."""
        if (bin_sum.dtype != wp.vec3 or bin_count.dtype != wp.int32 or anchors.dtype != wp.vec3
                or bin_sum.shape != (self.n_bins,) or bin_count.shape != (self.n_bins,) or anchors.shape != (2,)):
            raise ValueError(f"bins: expected ({self.n_bins},) vec3 sums, ({self.n_bins},) int32 counts and (2,) vec3 "
                             f"anchors, got {bin_sum.dtype.__name__}{bin_sum.shape}, {bin_count.dtype.__name__}"
                             f"{bin_count.shape}, {anchors.dtype.__name__}{anchors.shape}")
        bins = (bin_sum, bin_count, anchors)
        if self._bins_in is None:
            self._bins_in = bins  # kept alive: the recorded launches hold their pointers
        if all(a.ptr == b.ptr for a, b in zip(self._bins_in, bins)):
            self._run(warm, "bins", self._bins_in)
            return
        if self._bins_staged is None:
            self._bins_staged = tuple(wp.empty_like(b) for b in bins)
        for dst, src in zip(self._bins_staged, bins):
            wp.copy(dst, src)
        self._run(warm, "staged", self._bins_staged)
