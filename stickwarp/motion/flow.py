"""Dense Farnebäck optical flow as batched torch tensor ops (thesis section 3.2.1).

A transcription of OpenCV's CPU ``cv2.calcOpticalFlowFarneback`` (``modules/video/src/optflowgf.cpp``)
into convolutions and element-wise ops, batched over images (frames and cameras), the same code
on CPU and CUDA:

1. Pyramid: for every level ``k`` (scale ``s = pyr_scale**k``, coarse to fine) both full-size images
   are blurred with OpenCV's ``GaussianBlur`` (sigma ``(1/s - 1) / 2``, size ``round(5 sigma) | 1``,
   at least 3, reflect-101 border; at level 0 that is the fixed ``[1/4, 1/2, 1/4]`` kernel) and
   resized bilinearly to the level's size.
2. Polynomial expansion (``FarnebackPolyExp``): a weighted least-squares fit of a quadratic to the
   ``(2n+1)^2`` neighbourhood of every pixel under a Gaussian applicability, which is separable:
   one vertical convolution with ``g, x g, x^2 g`` (three channels) and one horizontal convolution
   that combines them with the inverse Gram matrix into the five coefficients (replicated border).
3. ``FarnebackUpdateMatrices``: the second image's coefficients are sampled bilinearly at
   ``x + d(x)`` (all or nothing: OpenCV keeps the first image's coefficients where the 2x2
   neighbourhood leaves the image), averaged with the first image's, and turned into the
   per-pixel normal equations ``A^T A d = A^T b`` (5 channels), damped within 5 pixels of the border.
4. ``FarnebackUpdateFlow_Blur`` / ``_GaussianBlur``: the five channels are averaged over the window
   (box, or Gaussian with ``OPTFLOW_FARNEBACK_GAUSSIAN``; replicated border) and the 2x2 system is
   solved in closed form; repeated ``iterations`` times per level, the flow then upsampled by
   ``1 / pyr_scale`` for the next level.

OpenCV interleaves steps 3 and 4 row by row, but only ever updates rows that the window has left
behind, so a whole-image update per iteration computes the same thing.

Back ends (``backend``): on CUDA the Warp kernels run a thread per pixel; on CPU, where a Warp
launch runs on one core, steps 2-4 are OpenCV's own row-streaming loops as Warp kernels
(``kernels/motion.py``): the expansion with a row buffer and unrolled taps, and each iteration
as one pass that computes a row's normal equations when the window reaches it (a ring of
``2m + 2`` rows), sums the box by running double sums and solves, in place. That is O(1) per
pixel in the window size and follows OpenCV's arithmetic (the flow agrees to ~1e-7 px median);
the expansions are then channels-last (a pixel's five coefficients side by side). Callers that
want both cores run an image per thread (:meth:`Farneback.__call__` does for B > 1, and
:class:`~stickwarp.motion.MotionStage` a camera per thread). The torch back end is the
tensor-op transcription, kept for float64 checks.

Flow is returned as ``(B, 2, H, W)``: channel 0 the x (column) displacement, channel 1 the y (row)
displacement, pixels, such that ``I1(x + d) ~ I0(x)`` (OpenCV's ``flow[..., 0]``, ``flow[..., 1]``).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from stickwarp.motion.config import FarnebackConfig

__all__ = ["Farneback", "farneback_flow", "gaussian_kernel_1d", "polynomial_expansion_kernels"]

_BORDER = np.array([0.14, 0.14, 0.4472, 0.4472, 0.4472], dtype=np.float32)  # OpenCV's border damping
_MIN_LEVEL_SIZE = 32


def _box_sum(x: torch.Tensor, k: int, dim: int) -> torch.Tensor:
    """Sums of ``k`` consecutive entries along ``dim`` (length ``L - k + 1``) in ``O(log k)`` adds.

    Doubling partial sums: ``s_j[i] = x[i] + ... + x[i + 2^j - 1]``; the binary digits of ``k`` pick
    the blocks. Plain float32 sums of at most ``k`` terms (no running sum, so no cancellation).
    """
    out_len = x.shape[dim] - k + 1
    result, offset, width, s = None, 0, 1, x
    while True:
        if k & 1:
            part = s.narrow(dim, offset, out_len)
            result = part.clone() if result is None else result.add_(part)
            offset += width
        k >>= 1
        if not k:
            return result
        n = s.shape[dim] - width
        s = s.narrow(dim, 0, n) + s.narrow(dim, width, n)
        width *= 2


def _symmetric_correlate(x: torch.Tensor, taps: list[float], dim: int) -> torch.Tensor:
    """``sum_k taps[|k|] x[i + k]`` for ``|k| < len(taps)`` along ``dim`` of an already padded ``x``."""
    r = len(taps) - 1
    n = x.shape[dim] - 2 * r
    out = x.narrow(dim, r, n) * taps[0]
    for k in range(1, r + 1):
        out.add_(x.narrow(dim, r + k, n) + x.narrow(dim, r - k, n), alpha=taps[k])
    return out


def gaussian_kernel_1d(ksize: int, sigma: float) -> np.ndarray:
    """``cv2.getGaussianKernel(ksize, sigma, CV_32F)`` (including its fixed tables for sigma <= 0).

    Returns:
        (ksize,) float32, sums to 1.
    """
    fixed = {1: [1.0], 3: [0.25, 0.5, 0.25], 5: [0.0625, 0.25, 0.375, 0.25, 0.0625],
             7: [0.03125, 0.109375, 0.21875, 0.28125, 0.21875, 0.109375, 0.03125]}
    if ksize % 2 == 1 and ksize <= 7 and sigma <= 0:
        return np.array(fixed[ksize], dtype=np.float32)
    if sigma <= 0:
        sigma = ((ksize - 1) * 0.5 - 1) * 0.3 + 0.8
    x = np.arange(ksize, dtype=np.float64) - (ksize - 1) * 0.5
    g = np.exp(-x * x / (2 * sigma * sigma))
    return (g / g.sum()).astype(np.float32)


def _poly_constants(n: int, sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, ...]]:
    """OpenCV's ``FarnebackPrepareGaussian``: ``g, x g, x^2 g`` (2n+1,) float32 and ig11, ig03, ig33, ig55."""
    if sigma < np.finfo(np.float32).eps:
        sigma = n * 0.3
    x = np.arange(-n, n + 1, dtype=np.float64)
    g = np.exp(-x * x / (2 * sigma * sigma))
    g = (g / g.sum()).astype(np.float32)
    xg = (x * g).astype(np.float32)
    xxg = (x * x * g).astype(np.float32)

    gd = g.astype(np.float64)
    gy, gx = np.meshgrid(gd, gd, indexing="ij")
    yy, xx = np.meshgrid(x, x, indexing="ij")
    G = np.zeros((6, 6))
    G[0, 0] = (gy * gx).sum()
    G[1, 1] = (gy * gx * xx * xx).sum()
    G[3, 3] = (gy * gx * xx ** 4).sum()
    G[5, 5] = (gy * gx * xx * xx * yy * yy).sum()
    G[2, 2] = G[0, 3] = G[0, 4] = G[3, 0] = G[4, 0] = G[1, 1]
    G[4, 4] = G[3, 3]
    G[3, 4] = G[4, 3] = G[5, 5]
    invG = np.linalg.inv(G)
    return g, xg, xxg, (float(invG[1, 1]), float(invG[0, 3]), float(invG[3, 3]), float(invG[5, 5]))


def polynomial_expansion_kernels(n: int, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The separable kernels of OpenCV's ``FarnebackPolyExp`` (``FarnebackPrepareGaussian``).

    Args:
        n: half-width of the neighbourhood (OpenCV's ``poly_n``), the kernels span ``2n+1`` pixels.
        sigma: applicability standard deviation, pixels (``n * 0.3`` if below float epsilon).

    Returns:
        ``(vertical (3, 2n+1), horizontal (5, 3, 2n+1))`` float32 correlation weights: the vertical
        pass makes ``[g, x g, x^2 g] * I`` along rows, the horizontal pass maps those three channels
        to the five coefficients in OpenCV's channel order (``r_y, r_x, r_yy, r_xx, r_xy``: y before x throughout).
    """
    g, xg, xxg, (ig11, ig03, ig33, ig55) = _poly_constants(n, sigma)
    vertical = np.stack([g, xg, xxg])
    z = np.zeros_like(g, dtype=np.float64)
    horizontal = np.array([
        [z, ig11 * g, z],                          # r_y  = ig11 * (g * I_y)
        [ig11 * xg, z, z],                         # r_x  = ig11 * (xg * I)
        [ig03 * g, z, ig33 * g],                   # r_yy = ig03 * (g * I) + ig33 * (g * I_yy)
        [ig03 * g + ig33 * xxg, z, z],             # r_xx = ig03 * (g * I) + ig33 * (xxg * I)
        [z, ig55 * xg, z],                         # r_xy = ig55 * (xg * I_y)
    ])
    return vertical.astype(np.float32), horizontal.astype(np.float32)


class _Level:
    """Per-pyramid-level constants on the device."""

    def __init__(self, width: int, height: int, scale: float, device: torch.device, dtype: torch.dtype):
        self.width, self.height, self.scale = width, height, scale
        sigma = (1.0 / scale - 1.0) * 0.5
        ksize = max(int(round(sigma * 5)) | 1, 3)
        blur = gaussian_kernel_1d(ksize, sigma)
        self.blur_taps = [float(v) for v in blur[ksize // 2:]]
        self.blur = torch.as_tensor(blur, device=device, dtype=dtype)
        self.blur_h = self.blur.view(1, 1, 1, -1)
        self.blur_v = self.blur.view(1, 1, -1, 1)
        ys = torch.arange(height, device=device, dtype=dtype).view(height, 1).expand(height, width)
        xs = torch.arange(width, device=device, dtype=dtype).view(1, width).expand(height, width)
        self.xs, self.ys = xs.contiguous(), ys.contiguous()
        # grid_sample coordinates (align_corners=True): u = x * 2/(W-1) - 1.
        self.grid_scale = torch.tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)], device=device, dtype=dtype)
        self.grid_base = torch.stack([xs * self.grid_scale[0] - 1, ys * self.grid_scale[1] - 1], dim=-1)
        bx = np.ones(width, np.float32)
        by = np.ones(height, np.float32)
        for i in range(min(5, width)):
            bx[i] *= _BORDER[i]
            bx[width - 1 - i] *= _BORDER[i]
        for i in range(min(5, height)):
            by[i] *= _BORDER[i]
            by[height - 1 - i] *= _BORDER[i]
        self.border = torch.as_tensor(by[:, None] * bx[None, :], device=device, dtype=dtype).view(1, 1, height, width)
        self.border_x = torch.as_tensor(bx, device=device, dtype=dtype)
        self.border_y = torch.as_tensor(by, device=device, dtype=dtype)


class Farneback:
    """Farnebäck flow for a fixed image size and batch, constants built once.

    Args:
        image_size: ``(width, height)`` pixels.
        config: the flow parameters (:class:`FarnebackConfig`).
        device: torch device.
        dtype: computation dtype (float32; float64 for reference checks, torch backend only).
        backend: ``"torch"`` (tensor ops throughout), ``"warp"`` (the matrix update and the
            window average + solve as Warp kernels, ``kernels/motion.py``, on the same tensors;
            the pyramid and the expansion stay torch ops) or ``"auto"`` (Warp). On CUDA the
            average is a vertical and a horizontal pass, a thread per pixel (the tensor-op form is
            ~10x the memory traffic and ~25 launches per iteration); on CPU, for the box window, it
            is OpenCV's own row-streaming loop with running double sums, one thread per image
            (O(1) per pixel instead of O(window): 5.5 ms instead of torch's 18 ms at 672x608), so a
            caller that wants both cores runs one image per Python thread (Warp releases the GIL).

    Call it with ``(prev (B, H, W), next (B, H, W))`` grey images (any real or uint8 dtype, grey
    levels 0-255) to get the flow ``(B, 2, H, W)`` pixels. For a stream, :meth:`expand` an image
    once and pass the expansions to :meth:`flow_from_expansions` for both pairs it belongs to.
    """

    def __init__(self, image_size: tuple[int, int], config: FarnebackConfig = FarnebackConfig(),
                 device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32, backend: str = "auto"):
        if not 0 < config.pyr_scale < 1:
            raise ValueError(f"pyr_scale: expected 0 < pyr_scale < 1, got {config.pyr_scale}")
        if config.poly_n < 1 or config.winsize_px < 1 or config.iterations < 1 or config.levels < 0:
            raise ValueError(f"invalid Farnebäck parameters: {config}")
        self.config = config
        self.device = torch.device(device)
        self.dtype = dtype
        width, height = int(image_size[0]), int(image_size[1])
        self.width, self.height = width, height

        n_levels, scale = 0, 1.0
        while n_levels < config.levels:
            scale *= config.pyr_scale
            if width * scale < _MIN_LEVEL_SIZE or height * scale < _MIN_LEVEL_SIZE:
                break
            n_levels += 1
        self.levels: list[_Level] = []
        for k in range(n_levels + 1):  # index 0 is the full-size level
            s = 1.0
            for _ in range(k):
                s *= config.pyr_scale
            self.levels.append(_Level(int(round(width * s)), int(round(height * s)), s, self.device, dtype))

        vertical, horizontal = polynomial_expansion_kernels(config.poly_n, config.poly_sigma_px)
        n = config.poly_n
        self._poly_n = n
        self._poly_v = torch.as_tensor(vertical, device=self.device, dtype=dtype).view(3, 1, 2 * n + 1, 1)
        self._poly_h = torch.as_tensor(horizontal, device=self.device, dtype=dtype).view(5, 3, 1, 2 * n + 1)
        # Host copies of the taps for the shifted-add form (CPU): g, xg, xxg for k = 0..n and ig*.
        g, xg, xxg, self._ig = _poly_constants(n, config.poly_sigma_px)
        self._g, self._xg, self._xxg = ([float(v) for v in t[n:]] for t in (g, xg, xxg))
        # Convolutions win on CUDA (one cuDNN kernel); on CPU mkldnn is slow for 1-5 channel
        # images and a few shifted adds per tap are about 3x faster.
        self.use_conv = self.device.type == "cuda"
        if backend not in ("auto", "torch", "warp"):
            raise ValueError(f"backend: expected 'auto', 'torch' or 'warp', got {backend!r}")
        self.backend = "warp" if backend == "auto" else backend
        if self.backend == "warp" and dtype != torch.float32:
            raise ValueError("the warp backend computes in float32")

        m = config.winsize_px // 2
        self._win_half = m
        if config.gaussian_window:
            sigma = m * 0.3
            k = np.exp(-np.arange(m + 1, dtype=np.float64) ** 2 / (2 * sigma * sigma)) if m > 0 else np.ones(1)
            k = np.concatenate([k[:0:-1], k])
            k = (k / k.sum()).astype(np.float32)
            kt = torch.as_tensor(k, device=self.device, dtype=dtype)
            self._win_h = kt.view(1, 1, 1, -1).expand(5, 1, 1, 2 * m + 1).contiguous()
            self._win_v = kt.view(1, 1, -1, 1).expand(5, 1, 2 * m + 1, 1).contiguous()
        else:
            # OpenCV sums 2m+1 rows and columns but divides by winsize^2 (the same for odd sizes).
            self._box_scale = 1.0 / float(config.winsize_px ** 2)
        # Constants of the matrix update: S = R0 * c + R1 * d (see update_matrices).
        self._c = torch.tensor([0.5, 0.5, 0.5, 0.5, 0.25], device=self.device, dtype=dtype).view(1, 5, 1, 1)
        self._d = torch.tensor([-0.5, -0.5, 0.5, 0.5, 0.25], device=self.device, dtype=dtype).view(1, 5, 1, 1)
        self._keep = torch.tensor([0.0, 0.0, 1.0, 1.0, 1.0], device=self.device, dtype=dtype).view(1, 5, 1, 1)
        self._c_out = self._c + self._keep * self._d
        if self.backend == "warp":
            self._init_warp()

    def _init_warp(self) -> None:
        import warp as wp

        from stickwarp.kernels import motion as km

        wp.init()
        self._wp, self._km = wp, km
        self._wp_device = wp.device_from_torch(self.device)
        # CPU, box window: OpenCV's row-streaming matrices + average + solve in one kernel
        # (farneback_update_box_solve_rows); its scratch rows are per launching thread and batch
        # size, made on first use.
        self._wp_rows = self.device.type == "cpu" and not self.config.gaussian_window
        self._wp_scratch: dict[tuple, object] = {}
        # CPU: the polynomial expansion as OpenCV's row loop too (unrolled taps; ~2x torch's shifted adds)
        n = self._poly_n
        self._wp_poly = None
        if self.device.type == "cpu" and n <= km.POLY_EXP_MAX_N and self.dtype == torch.float32:
            pad = [0.0] * (km.POLY_EXP_MAX_N - n)
            g, xg, xxg = (km.poly_taps(*(list(t) + pad)) for t in (self._g, self._xg, self._xxg))
            self._wp_poly = (km.farneback_poly_exp_rows(n), g, xg, xxg, *(float(v) for v in self._ig))
        if self.device.type == "cpu":
            # Load (compile once, then from the cache) here, not at the first launch: the stage's
            # camera threads launch concurrently and Warp's module load takes no lock.
            km.farneback_update_box_solve_rows.module.load(self._wp_device)
            if self._wp_poly is not None:
                self._wp_poly[0].module.load(self._wp_device)
        m = self._win_half
        if self.config.gaussian_window:
            k = self._win_h.view(-1)[: 2 * m + 1].contiguous()
            wv, wh = k, k
        else:
            wv = torch.ones(2 * m + 1, device=self.device)
            wh = torch.full((2 * m + 1,), 1.0 / float(self.config.winsize_px ** 2), device=self.device)
        self._wp_win = (wp.from_torch(wv.contiguous()), wp.from_torch(wh.contiguous()))
        self._wp_keep_alive = (wv, wh)
        for level in self.levels:
            level.wp_border = (wp.from_torch(level.border_x), wp.from_torch(level.border_y))  # shared memory

    def wp_stream(self):
        """The Warp stream of torch's current CUDA stream (:func:`stickwarp.device.warp_stream`,
        cached: safe to look up inside a capture once seen outside), or None on CPU."""
        if self.device.type != "cuda":
            return None
        from stickwarp.device import warp_stream

        return warp_stream(torch.cuda.current_stream(self.device))

    def _row_scratch(self, batch: int, kind: str = "vsum"):
        """The calling thread's row buffer for ``batch`` images (the widest level's size), made on
        first use: ``"vsum"`` the running sums of the box average, ``"ring"`` the last ``2m + 2`` rows
        of normal equations, ``"poly"`` the expansion's row."""
        import threading

        key = (threading.get_ident(), batch, kind)
        if key not in self._wp_scratch:
            wp, width = self._wp, self.levels[0].width
            if kind == "vsum":
                shape, dtype = (batch, 5 * (width + 2 * self._win_half + 2)), wp.float64
            elif kind == "ring":
                shape, dtype = (batch, (2 * self._win_half + 2) * width), self._km.vec5
            else:
                shape, dtype = (batch, width + 2 * self._poly_n), wp.vec3
            self._wp_scratch[key] = wp.zeros(shape, dtype=dtype, device=self._wp_device)
        return self._wp_scratch[key]

    def _flow_warp(self, R0s: list[torch.Tensor], R1s: list[torch.Tensor]) -> torch.Tensor:
        wp, km = self._wp, self._km
        dev, stream = self._wp_device, self.wp_stream()
        wv, wh = self._wp_win
        flow = None
        iterations = self.config.iterations
        for k in range(len(self.levels) - 1, -1, -1):
            level = self.levels[k]
            R0, R1 = R0s[k], R1s[k]
            B, h, w = R0.shape[0], level.height, level.width
            if flow is None:
                flow = R0.new_zeros((B, 2, h, w))
            else:
                flow = F.interpolate(flow, size=(h, w), mode="bilinear", align_corners=False) * (1.0 / self.config.pyr_scale)
                flow = flow.contiguous()
            bx, by = level.wp_border
            if self._wp_rows:  # CPU: the matrices, box average and solve in one row-streaming pass
                # channels last (B, h, w) vec5; a view of expand's tensors (copied only if not)
                r0, r1 = (wp.from_torch(t.permute(0, 2, 3, 1).contiguous(), dtype=km.vec5) for t in (R0, R1))
                fl = wp.from_torch(flow)
                ring, vsum = self._row_scratch(B, "ring"), self._row_scratch(B)
                for i in range(iterations):
                    wp.launch(km.farneback_update_box_solve_rows, dim=B, device=dev,
                              inputs=[r0, r1, fl, bx, by, self._win_half, self._box_scale, ring, vsum])
                continue
            R0, R1 = R0.contiguous(), R1.contiguous()
            M = R0.new_empty((B, 5, h, w))
            V = torch.empty_like(M)
            r0, r1, fl, m_, v_ = (wp.from_torch(t) for t in (R0, R1, flow, M, V))
            wp.launch(km.farneback_update_matrices, dim=(B, h, w), inputs=[r0, r1, fl, bx, by, m_], device=dev, stream=stream)
            for i in range(iterations):
                wp.launch(km.farneback_average_rows, dim=(B, 5, h, w), inputs=[m_, wv, v_], device=dev, stream=stream)
                wp.launch(km.farneback_average_cols_solve, dim=(B, h, w), inputs=[v_, wh, fl], device=dev, stream=stream)
                if i < iterations - 1:
                    wp.launch(km.farneback_update_matrices, dim=(B, h, w), inputs=[r0, r1, fl, bx, by, m_],
                              device=dev, stream=stream)
        return flow

    # -- polynomial expansion -------------------------------------------------------------------

    def _check_images(self, images: torch.Tensor, name: str) -> torch.Tensor:
        if images.dim() == 2:
            images = images.unsqueeze(0)
        if images.dim() != 3 or images.shape[-2:] != (self.height, self.width):
            raise ValueError(f"{name}: expected grey images (B, {self.height}, {self.width}), got {tuple(images.shape)}")
        return images.to(device=self.device, dtype=self.dtype).unsqueeze(1)

    def _smooth(self, images: torch.Tensor, level: _Level) -> torch.Tensor:
        """GaussianBlur (reflect-101) of the full-size images, resized to the level: (B, 1, h, w)."""
        r = level.blur.numel() // 2
        x = F.pad(images, (r, r, r, r), mode="reflect")
        f = self.height // level.height
        if (not self.use_conv and f >= 2 and f % 2 == 0 and self.height == f * level.height
                and self.width == f * level.width):
            return self._smooth_even_factor(x, level, f, r)
        if self.use_conv:
            x = F.conv2d(F.conv2d(x, level.blur_v), level.blur_h)
        else:
            x = _symmetric_correlate(_symmetric_correlate(x, level.blur_taps, 2), level.blur_taps, 3)
        if (level.height, level.width) != (self.height, self.width):
            x = F.interpolate(x, size=(level.height, level.width), mode="bilinear", align_corners=False)
        return x

    @staticmethod
    def _smooth_even_factor(x: torch.Tensor, level: _Level, f: int, r: int) -> torch.Tensor:
        """Blur + bilinear resize by an even integer factor ``f``, evaluated only where the resize
        reads: output pixel ``d`` is the mean of the blurred pixels ``f d + f/2 - 1`` and
        ``f d + f/2`` in each direction (bilinear, half-pixel centres, both weights 1/2). The blur
        runs on 2 of every ``f`` rows, then on 2 of every ``f`` columns of those (3x less work at
        the 1/4 level than blurring the whole image). ``x``: padded by ``r`` (B, 1, H + 2r, W + 2r)."""
        taps, h, w = level.blur_taps, level.height, level.width
        o0, o1 = f // 2 - 1, f // 2

        def rows(o: int) -> torch.Tensor:  # vertical blur at padded rows r + f d + o
            def at(k: int) -> torch.Tensor:
                return x[:, :, r + o + k: r + o + k + f * (h - 1) + 1: f]
            out = at(0) * taps[0]
            for k in range(1, r + 1):
                out.add_(at(k) + at(-k), alpha=taps[k])
            return out

        v = rows(o0).add_(rows(o1))  # (B, 1, h, W + 2r), the sum of the two rows

        def cols(o: int) -> torch.Tensor:
            def at(k: int) -> torch.Tensor:
                return v[..., r + o + k: r + o + k + f * (w - 1) + 1: f]
            out = at(0) * taps[0]
            for k in range(1, r + 1):
                out.add_(at(k) + at(-k), alpha=taps[k])
            return out

        return cols(o0).add_(cols(o1)).mul_(0.25)

    def _poly_exp(self, x: torch.Tensor) -> torch.Tensor:
        """FarnebackPolyExp of (B, 1, h, w) images: coefficients (B, 5, h, w)."""
        if self.backend == "warp" and self._wp_poly is not None:
            return self._poly_exp_rows(x)
        return self._poly_exp_conv(x) if self.use_conv else self._poly_exp_shift(x)

    def _poly_exp_rows(self, x: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """CPU: OpenCV's FarnebackPolyExp row loop as one Warp launch (one core per call).

        Returns (B, 5, h, w) in channels-last memory (a pixel's five coefficients side by side,
        as OpenCV stores them): the flow kernels then gather a neighbour's coefficients at once."""
        wp = self._wp
        x = x.contiguous()
        B, _, h, w = x.shape
        cl = x.new_empty((B, h, w, 5)) if out is None else out.permute(0, 2, 3, 1)
        kernel, *consts = self._wp_poly
        wp.launch(kernel, dim=B, inputs=[wp.from_torch(x), *consts, self._row_scratch(B, "poly"),
                                         wp.from_torch(cl, dtype=self._km.vec5)], device=self._wp_device)
        return cl.permute(0, 3, 1, 2)

    @property
    def expansion_memory_format(self) -> torch.memory_format:
        """Memory format of :meth:`expand`'s tensors (channels last on CPU with Warp), for buffers
        that hold expansions between calls without a layout change."""
        if self.backend == "warp" and getattr(self, "_wp_poly", None) is not None:
            return torch.channels_last
        return torch.contiguous_format

    def _poly_exp_conv(self, x: torch.Tensor) -> torch.Tensor:
        n = self._poly_n
        x = F.conv2d(F.pad(x, (0, 0, n, n), mode="replicate"), self._poly_v)
        return F.conv2d(F.pad(x, (n, n, 0, 0), mode="replicate"), self._poly_h)

    def _poly_exp_shift(self, x: torch.Tensor) -> torch.Tensor:
        """The same separable sums as OpenCV's loops, as symmetric shifted adds (fast on CPU)."""
        n, g, xg, xxg = self._poly_n, self._g, self._xg, self._xxg
        ig11, ig03, ig33, ig55 = self._ig
        h = x.shape[-2]
        xp = F.pad(x, (0, 0, n, n), mode="replicate")
        # Vertical: V = [g * I, xg * I (odd), xxg * I] along y, stacked as channels.
        V = xp.new_empty((x.shape[0], 3) + tuple(x.shape[-2:]))
        v0, v1, v2 = V[:, 0:1], V[:, 1:2], V[:, 2:3]
        torch.mul(xp.narrow(2, n, h), g[0], out=v0)
        v1.zero_()
        v2.zero_()
        for k in range(1, n + 1):
            a, b = xp.narrow(2, n + k, h), xp.narrow(2, n - k, h)
            p = a + b
            v0.add_(p, alpha=g[k])
            v2.add_(p, alpha=xxg[k])
            v1.add_(a - b, alpha=xg[k])
        # Horizontal: b1, b3, b5 = g * (V0, V1, V2); b4 = xxg * V0; b2, b6 = xg * (V0, V1).
        w = x.shape[-1]
        Vp = F.pad(V, (n, n, 0, 0), mode="replicate")
        B135 = Vp.narrow(3, n, w) * g[0]
        B4 = torch.zeros_like(B135[:, 0:1])
        B26 = torch.zeros_like(B135[:, 0:2])
        for k in range(1, n + 1):
            a, b = Vp.narrow(3, n + k, w), Vp.narrow(3, n - k, w)
            p = a + b
            B135.add_(p, alpha=g[k])
            B4.add_(p[:, 0:1], alpha=xxg[k])
            B26.add_(a[:, 0:2] - b[:, 0:2], alpha=xg[k])
        b1, b3, b5 = B135[:, 0], B135[:, 1], B135[:, 2]
        b2, b6 = B26[:, 0], B26[:, 1]
        b4 = B4[:, 0]
        base = b1 * ig03
        return torch.stack([b3 * ig11, b2 * ig11, base + b5 * ig33, base + b4 * ig33, b6 * ig55], dim=1)

    def expand(self, images: torch.Tensor, out: list[torch.Tensor] | None = None) -> list[torch.Tensor]:
        """Polynomial expansion pyramid of grey images.

        Args:
            images: (B, H, W) grey levels (0-255).
            out: optional buffers to fill, one (B, 5, h_k, w_k) per level in
                :attr:`expansion_memory_format` (the CPU Warp path writes them directly, the
                others copy into them).

        Returns:
            One (B, 5, h_k, w_k) tensor per level, level 0 (full size) first (``out`` if given).
        """
        x = self._check_images(images, "images")
        if out is None:
            return [self._poly_exp(self._smooth(x, level)) for level in self.levels]
        if len(out) != len(self.levels):
            raise ValueError(f"out: expected {len(self.levels)} buffers, got {len(out)}")
        direct = self.backend == "warp" and self._wp_poly is not None
        for level, buf in zip(self.levels, out):
            s = self._smooth(x, level)
            if direct and buf.permute(0, 2, 3, 1).is_contiguous():
                self._poly_exp_rows(s, out=buf)
            else:
                buf.copy_(self._poly_exp(s))
        return out

    # -- flow ------------------------------------------------------------------------------------

    def update_matrices(self, R0: torch.Tensor, R1: torch.Tensor, flow: torch.Tensor, level: _Level) -> torch.Tensor:
        """FarnebackUpdateMatrices: normal equations (B, 5, h, w) for the flow (B, 2, h, w)."""
        dx, dy = flow[:, 0], flow[:, 1]
        fx = level.xs + dx
        fy = level.ys + dy
        grid = torch.addcmul(level.grid_base, flow.permute(0, 2, 3, 1), level.grid_scale)
        R1s = F.grid_sample(R1, grid, mode="bilinear", padding_mode="border", align_corners=True)
        inside = (fx >= 0) & (fx < level.width - 1) & (fy >= 0) & (fy < level.height - 1)
        # S = (r2, r3, r4, r5, r6) = R0 * c + R1(x + d) * d_, or R0 * (c + keep d_) where the 2x2
        # neighbourhood leaves the image (OpenCV then takes R1 as R0 for A and 0 for b).
        R0c = R0 * self._c
        S = torch.where(inside.unsqueeze(1), torch.addcmul(R0c, R1s, self._d, out=R1s), R0 * self._c_out)
        self._damp_border(S, level)
        r2, r3, r4, r5, r6 = S.unbind(1)
        # OpenCV damps (r2, r3) after adding A d: with A already damped that is the same product.
        h1 = torch.addcmul(torch.addcmul(r2, r4, dy), r6, dx)
        h2 = torch.addcmul(torch.addcmul(r3, r6, dy), r5, dx)
        M = torch.empty_like(S)
        torch.mul(r4, r4, out=M[:, 0]).addcmul_(r6, r6)
        torch.add(r4, r5, out=M[:, 1]).mul_(r6)
        torch.mul(r5, r5, out=M[:, 2]).addcmul_(r6, r6)
        torch.mul(r4, h1, out=M[:, 3]).addcmul_(r6, h2)
        torch.mul(r6, h1, out=M[:, 4]).addcmul_(r5, h2)
        return M

    @staticmethod
    def _damp_border(S: torch.Tensor, level: _Level) -> None:
        """S *= OpenCV's border factors (5 pixels deep), on the border strips only."""
        b = min(5, level.height, level.width)
        by, bx = level.border_y.view(-1, 1), level.border_x
        S[..., :b, :] *= by[:b]
        S[..., level.height - b:, :] *= by[level.height - b:]
        S[..., :, :b] *= bx[:b]
        S[..., :, level.width - b:] *= bx[level.width - b:]

    def _average(self, M: torch.Tensor) -> torch.Tensor:
        m = self._win_half
        x = F.pad(M, (m, m, m, m), mode="replicate")
        if self.config.gaussian_window:
            return F.conv2d(F.conv2d(x, self._win_v, groups=5), self._win_h, groups=5)
        k = 2 * m + 1
        out = _box_sum(_box_sum(x, k, 2), k, 3)
        return out.mul_(self._box_scale)

    @staticmethod
    def _solve(M: torch.Tensor) -> torch.Tensor:
        g11, g12, g22, h1, h2 = M.unbind(1)
        idet = 1.0 / (g11 * g22 - g12 * g12 + 1e-3)
        return torch.stack([(g11 * h2 - g12 * h1) * idet, (g22 * h1 - g12 * h2) * idet], dim=1)

    def flow_from_expansions(self, R0s: list[torch.Tensor], R1s: list[torch.Tensor]) -> torch.Tensor:
        """Flow from two expansion pyramids (:meth:`expand`): (B, 2, H, W) pixels."""
        if self.backend == "warp":
            return self._flow_warp(R0s, R1s)
        flow = None
        iterations = self.config.iterations
        for k in range(len(self.levels) - 1, -1, -1):
            level = self.levels[k]
            R0, R1 = R0s[k], R1s[k]
            if flow is None:
                flow = R0.new_zeros((R0.shape[0], 2, level.height, level.width))
            else:
                flow = F.interpolate(flow, size=(level.height, level.width), mode="bilinear",
                                     align_corners=False) * (1.0 / self.config.pyr_scale)
            M = self.update_matrices(R0, R1, flow, level)
            for i in range(iterations):
                flow = self._solve(self._average(M))
                if i < iterations - 1:
                    M = self.update_matrices(R0, R1, flow, level)
        return flow

    def __call__(self, prev: torch.Tensor, next: torch.Tensor) -> torch.Tensor:
        """Flow from ``prev`` (B, H, W) to ``next`` (B, H, W) grey images: (B, 2, H, W) pixels.

        On CPU with the Warp backend and B > 1 the images are spread over threads (one core each,
        torch's intra-op threads set to 1 meanwhile, restored after), as MotionStage does."""
        b = 1 if prev.dim() == 2 else prev.shape[0]
        p, q = self._check_images(prev, "prev"), self._check_images(next, "next")
        if self.device.type == "cpu" and self.backend == "warp" and b > 1:
            return self._call_threads(p[:, 0], q[:, 0])
        R = self.expand(torch.cat([p, q])[:, 0])
        return self.flow_from_expansions([r[:b] for r in R], [r[b:] for r in R])

    def _call_threads(self, prev: torch.Tensor, next: torch.Tensor) -> torch.Tensor:
        from stickwarp.motion.threads import ImagePool, single_threaded

        b = prev.shape[0]
        if getattr(self, "_pool", None) is None:
            self._pool = ImagePool(2, "stickwarp-flow")
        out = prev.new_empty((b, 2, self.height, self.width))

        def one(i: int) -> None:
            out[i:i + 1].copy_(self.flow_from_expansions(self.expand(prev[i:i + 1]), self.expand(next[i:i + 1])))

        with single_threaded(self.device):
            self._pool.map(one, range(b))
        return out


def farneback_flow(prev: torch.Tensor, next: torch.Tensor, config: FarnebackConfig = FarnebackConfig()) -> torch.Tensor:
    """Dense Farnebäck flow, as ``cv2.calcOpticalFlowFarneback(prev, next, None, *config.opencv_args())``.

    Args:
        prev: first images, (B, H, W) or (H, W), grey levels 0-255 (uint8 or float).
        next: second images, same shape.
        config: parameters (thesis defaults).

    Returns:
        Flow (B, 2, H, W) pixels: ``[:, 0]`` x displacement, ``[:, 1]`` y displacement.

    Example:
        >>> import torch
        >>> img = torch.rand(64, 80) * 255
        >>> farneback_flow(img, img).shape
        torch.Size([1, 2, 64, 80])
    """
    if prev.shape != next.shape:
        raise ValueError(f"prev {tuple(prev.shape)} and next {tuple(next.shape)} differ in shape")
    h, w = prev.shape[-2:]
    return Farneback((w, h), config, device=prev.device)(prev, next)
