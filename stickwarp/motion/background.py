"""Zivkovic's adaptive Gaussian-mixture background model (MOG2) as tensor ops, state on the device.

A transcription of OpenCV's CPU ``BackgroundSubtractorMOG2::apply`` (``bgfg_gaussmix2.cpp``,
``MOG2Invoker``) that updates every pixel of a batch of image streams (the two cameras) at once.
OpenCV walks each pixel's modes in order with early exits, swaps and counters; here the walk is a
loop over the ``n_mixtures`` modes (5) with per-pixel masks, and the swaps that keep the modes
sorted by weight become one gather per frame:

* mode ``m`` of a pixel is visited while ``m < nmodes`` (OpenCV decrements ``nmodes`` when it prunes
  a mode inside the loop, so a pruned mode hides the last one from this frame's update; kept);
* the first mode within ``Tg`` variances absorbs the sample, weight ``(1-a) w + a - a CT``,
  running mean and clamped variance; the pixel is background if a mode within ``Tb`` variances
  comes before the cumulative weight reaches ``background_ratio``;
* the absorbing mode bubbles up past lighter modes; without a match a new mode (weight ``a``, or
  1 for the first) replaces the last or is appended, and bubbles up likewise;
* ``a = 1 / min(2 * nframes, history)`` is computed on the device from a frame counter, so a
  step has no host synchronisation (and can be captured in a CUDA graph).

Mask values are OpenCV's: 0 background, 255 foreground, 127 shadow (with ``detect_shadows``).

With ``config.backend == "warp"`` (default) the same update runs as one Warp kernel
(``kernels/motion.py``: OpenCV's per-pixel loop, a thread per pixel) on the same state tensors,
launched on torch's current stream; the tensor-op path is kept as the transcription of record
and for devices Warp does not serve.
"""

from __future__ import annotations

import torch

from stickwarp.motion.config import MOG2Config
from stickwarp.motion.threads import ImagePool, single_threaded

__all__ = ["MOG2", "FOREGROUND", "SHADOW"]

FOREGROUND = 255
SHADOW = 127


class MOG2:
    """Streaming MOG2 background subtraction of ``batch`` image streams of one size.

    Args:
        image_size: ``(width, height)`` pixels.
        batch: number of streams (e.g. 2 for a stereo rig).
        channels: image channels (1 grey, 3 colour).
        config: model parameters (OpenCV's defaults).
        device: torch device; the model state lives there.

    Call it with a frame ``(B, H, W)`` or ``(B, C, H, W)`` (0-255, any real or uint8 dtype) to update
    the model and get the mask (B, H, W) uint8. :meth:`reset` starts over (OpenCV's first frame).
    """

    def __init__(self, image_size: tuple[int, int], batch: int = 1, channels: int = 1,
                 config: MOG2Config = MOG2Config(), device: str | torch.device = "cpu"):
        self.config = config
        self.device = torch.device(device)
        self.width, self.height = int(image_size[0]), int(image_size[1])
        self.batch, self.channels = int(batch), int(channels)
        M, B, H, W, C = config.n_mixtures, self.batch, self.height, self.width, self.channels
        if M < 1 or M > 255:
            raise ValueError(f"n_mixtures: expected 1..255, got {M}")
        f32 = dict(device=self.device, dtype=torch.float32)
        self.weight = torch.zeros((B, M, H, W), **f32)
        self.variance = torch.zeros((B, M, H, W), **f32)
        self.mean = torch.zeros((B, M, C, H, W), **f32)
        self.nmodes = torch.zeros((B, H, W), **f32)  # small integers, float for cheap arithmetic
        self.nframes = torch.zeros((), **f32)
        self.mask = torch.zeros((B, H, W), device=self.device, dtype=torch.uint8)
        self._modes = torch.arange(M, **f32).view(1, M, 1, 1)
        self._var_min = min(config.var_min, config.var_max)
        self._var_max = max(config.var_min, config.var_max)
        if config.backend not in ("warp", "torch"):
            raise ValueError(f"backend: expected 'warp' or 'torch', got {config.backend!r}")
        self._warp = None
        if config.backend == "warp":
            self._init_warp()

    def _init_warp(self) -> None:
        import warp as wp

        from stickwarp.kernels import motion as km

        wp.init()

        self._frame = torch.zeros((self.batch, self.channels, self.height, self.width), device=self.device)
        self._lr = torch.zeros(1, device=self.device)
        flat = lambda t: wp.from_torch(t.view(-1))  # noqa: E731  (shares memory)
        self._streams = ImagePool(self.batch, "stickwarp-mog2")
        if self.device.type == "cpu":  # loaded before any concurrent launch (Warp's load takes no lock)
            km.mog2_update_rows.module.load(wp.device_from_torch(self.device))
        self._warp = dict(
            kernel=km.mog2_update, rows_kernel=km.mog2_update_rows, wp=wp, device=wp.device_from_torch(self.device),
            arrays=[flat(self._frame), flat(self.weight), flat(self.variance), flat(self.mean), flat(self.nmodes),
                    flat(self.mask), flat(self._lr)],
        )

    def reset(self) -> None:
        """Forget the model: the next frame initialises it, as OpenCV's first frame does."""
        self.nmodes.zero_()
        self.weight.zero_()
        self.nframes.zero_()

    def _learning_rate(self) -> torch.Tensor:
        self.nframes.add_(1.0)
        auto = 1.0 / torch.clamp(2.0 * self.nframes, max=float(self.config.history_frames))
        if self.config.learning_rate < 0:
            return auto
        return torch.where(self.nframes > 1, torch.full_like(auto, self.config.learning_rate), auto)

    def _check(self, frame: torch.Tensor) -> torch.Tensor:
        if frame.dim() == 3 and self.channels == 1:
            frame = frame.unsqueeze(1)
        if frame.dim() != 4 or tuple(frame.shape) != (self.batch, self.channels, self.height, self.width):
            raise ValueError(f"frame: expected ({self.batch}, {self.channels}, {self.height}, {self.width})"
                             f"{' or (B, H, W)' if self.channels == 1 else ''}, got {tuple(frame.shape)}")
        return frame.to(device=self.device, dtype=torch.float32)

    def __call__(self, frame: torch.Tensor) -> torch.Tensor:
        """Update the model with one frame per stream and classify it.

        Args:
            frame: (B, H, W) grey or (B, C, H, W) images, grey levels 0-255.

        Returns:
            The mask (B, H, W) uint8 (0 background, 255 foreground, 127 shadow); a view of a
            buffer that the next call overwrites.
        """
        cfg = self.config
        x = self._check(frame)
        if self._warp is not None:
            return self._call_warp(x)
        M = cfg.n_mixtures
        lr = self._learning_rate()
        alpha1 = 1.0 - lr
        prune = -lr * cfg.complexity_reduction
        Tb, Tg, TB = cfg.var_threshold, cfg.var_threshold_gen, cfg.background_ratio
        weight, variance, mean = self.weight, self.variance, self.mean

        n0 = self.nmodes
        bound = n0.clone()
        fits = torch.zeros_like(n0, dtype=torch.bool)
        background = torch.zeros_like(fits)
        total = torch.zeros_like(n0)
        match_idx = torch.zeros_like(n0)
        w_match = torch.zeros_like(n0)
        for m in range(M):
            active = bound > m
            w = alpha1 * weight[:, m] + prune
            d = mean[:, m] - x
            dist2 = (d * d).sum(1)
            var = variance[:, m]
            cand = active & ~fits
            background |= cand & (total < TB) & (dist2 < Tb * var)
            match = cand & (dist2 < Tg * var)
            w = torch.where(match, w + lr, w)
            k = torch.where(match, lr / w, torch.zeros_like(w))
            mean[:, m] -= k.unsqueeze(1) * d
            variance[:, m] = torch.where(match, torch.clamp(var + k * (dist2 - var), self._var_min, self._var_max), var)
            fits |= match
            match_idx = torch.where(match, float(m), match_idx)
            w_match = torch.where(match, w, w_match)
            pruned = active & (w < -prune)
            w = torch.where(pruned, torch.zeros_like(w), w)
            bound = bound - pruned.float()
            weight[:, m] = torch.where(active, w, weight[:, m])
            total = total + torch.where(active, w, torch.zeros_like(w))

        ks = self._modes
        # Where the absorbing mode bubbles to: past every lighter mode above it (before renormalising).
        above = (ks < match_idx.unsqueeze(1)) & (weight > w_match.unsqueeze(1))
        p_match = (above * (ks + 1)).amax(1)

        scale = torch.where(ks < bound.unsqueeze(1), (1.0 / total).unsqueeze(1), torch.ones_like(weight))
        weight *= scale

        nofit = ~fits & (lr > 0)
        slot = torch.where(n0 >= M, float(M - 1), n0)
        n_new = torch.where(nofit, torch.clamp(n0 + 1, max=float(M)), n0)
        nofit4 = nofit.unsqueeze(1)
        at_slot = nofit4 & (ks == slot.unsqueeze(1))
        weight *= torch.where(nofit4 & (ks < slot.unsqueeze(1)), alpha1, 1.0)
        new_w = torch.where(n_new == 1, torch.ones_like(n0), lr.expand_as(n0)).unsqueeze(1)
        weight.copy_(torch.where(at_slot, new_w, weight))
        variance.masked_fill_(at_slot, cfg.var_init)
        mean.copy_(torch.where(at_slot.unsqueeze(2), x.unsqueeze(1), mean))
        above_new = (ks < slot.unsqueeze(1)) & (weight > lr)
        p_new = (above_new * (ks + 1)).amax(1)

        # One permutation per pixel: the moved mode from index `src` to `dst`, the ones between shift down.
        dst = torch.where(fits, p_match, torch.where(nofit, p_new, torch.zeros_like(p_new))).unsqueeze(1)
        src = torch.where(fits, match_idx, torch.where(nofit, slot, torch.zeros_like(slot))).unsqueeze(1)
        index = torch.where((ks < dst) | (ks > src), ks, torch.where(ks == dst, src, ks - 1)).long()
        weight.copy_(torch.gather(weight, 1, index))
        variance.copy_(torch.gather(variance, 1, index))
        mean.copy_(torch.gather(mean, 1, index.unsqueeze(2).expand_as(mean)))
        n0.copy_(n_new)

        mask = self.mask
        mask.copy_(torch.where(background, 0, FOREGROUND).to(torch.uint8))
        if cfg.detect_shadows:
            mask.masked_fill_(~background & self._shadow(x), SHADOW)
        return mask

    def _call_warp(self, x: torch.Tensor) -> torch.Tensor:
        with single_threaded(self.device):
            self.prepare(x)
            if self.device.type == "cpu" and self.batch > 1:  # a stream per core (Warp's CPU launch is one core)
                self._streams.map(lambda b: self.update_streams(b, b + 1), range(self.batch))
            else:
                self.update_streams(0, self.batch)
        return self.mask

    def prepare(self, frame: torch.Tensor) -> None:
        """Warp backend, in two steps: take the frame and advance the learning rate (once per frame).

        :meth:`update_streams` then updates any subset of the streams (e.g. each camera in its own
        CPU thread); ``prepare`` + ``update_streams(0, batch)`` is the same as a call.
        """
        if self._warp is None:
            raise RuntimeError("prepare/update_streams need the warp backend")
        self._frame.copy_(self._check(frame))
        self._lr.copy_(self._learning_rate().reshape(1))

    def update_streams(self, start: int, stop: int) -> torch.Tensor:
        """Warp backend: update streams ``start..stop-1`` with the prepared frame; returns the mask
        (B, H, W) uint8 buffer, whose rows ``start..stop-1`` are then this frame's.

        On CPU the launch runs on the calling thread without the GIL; on CUDA on torch's current
        stream, ordered with the torch ops around it (MotionStage keeps this launch out of its CUDA
        graph: it runs it eagerly before the replay).
        """
        cfg, w = self.config, self._warp
        wp = w["wp"]
        if not 0 <= start < stop <= self.batch:
            raise ValueError(f"streams {start}..{stop - 1}: expected within 0..{self.batch - 1}")
        hw = self.height * self.width
        inputs = [*w["arrays"], hw, self.channels, cfg.n_mixtures,
                  float(cfg.var_threshold), float(cfg.var_threshold_gen), float(cfg.background_ratio),
                  float(cfg.var_init), float(self._var_min), float(self._var_max),
                  float(cfg.complexity_reduction), int(cfg.detect_shadows), float(cfg.shadow_threshold), SHADOW,
                  start * hw]
        if self.device.type == "cpu":  # a thread per row: the same per-pixel code without per-pixel overhead
            wp.launch(w["rows_kernel"], dim=(stop - start) * self.height, device=w["device"],
                      inputs=[*inputs, self.width])
        else:
            from stickwarp.device import warp_stream

            stream = warp_stream(torch.cuda.current_stream(self.device))  # one wrapper: see warp_stream
            wp.launch(w["kernel"], dim=(stop - start) * hw, device=w["device"], stream=stream, inputs=inputs)
        return self.mask

    def _shadow(self, x: torch.Tensor) -> torch.Tensor:
        """OpenCV's ``detectShadowGMM`` on the updated model: (B, H, W) bool."""
        cfg = self.config
        Tb, TB, tau = cfg.var_threshold, cfg.background_ratio, cfg.shadow_threshold
        done = torch.zeros_like(self.nmodes, dtype=torch.bool)
        shadow = torch.zeros_like(done)
        t_weight = torch.zeros_like(self.nmodes)
        for m in range(cfg.n_mixtures):
            act = (self.nmodes > m) & ~done
            mu = self.mean[:, m]
            num = (x * mu).sum(1)
            den = (mu * mu).sum(1)
            zero = den == 0
            done |= act & zero
            act = act & ~zero
            a = num / torch.where(zero, torch.ones_like(den), den)
            dist2a = ((a.unsqueeze(1) * mu - x) ** 2).sum(1)
            hit = act & (num <= den) & (num >= tau * den) & (dist2a < Tb * self.variance[:, m] * a * a)
            shadow |= hit
            done |= hit
            act = act & ~hit
            t_weight = t_weight + torch.where(act, self.weight[:, m], torch.zeros_like(t_weight))
            done |= act & (t_weight > TB)
        return shadow
