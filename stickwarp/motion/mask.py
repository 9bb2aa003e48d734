"""The motion mask: normalised flow magnitude over a threshold, AND the MOG2 foreground (thesis 4.4.1)."""

from __future__ import annotations

import torch

__all__ = ["flow_mask", "motion_mask", "dilate"]


def flow_mask(flow: torch.Tensor, threshold: float = 0.05, *, cap_px: float | None = None) -> torch.Tensor:
    """Pixels whose flow magnitude, min-max normalised to [0, 1] per frame pair, reaches ``threshold``.

    The thesis normalises ``|V|`` "within the range of 0 and 1" per pair (as ``cv2.normalize`` with
    ``NORM_MINMAX``) and drops pixels under 0.05. Computed without the division, and empty for
    a pair whose magnitude is constant (no motion).

    Args:
        flow: (B, 2, H, W) pixels.
        threshold: on the normalised magnitude, in [0, 1].
        cap_px: optional ceiling on the resulting threshold, in pixels of flow above the minimum:
            a puck crossing the image at 20 px per frame sets the maximum, and 5% of it would drop
            a stick moving at 1 px per frame; the cap keeps such a stick.

    Returns:
        (B, H, W) bool.
    """
    if flow.dim() != 4 or flow.shape[1] != 2:
        raise ValueError(f"flow: expected (B, 2, H, W), got {tuple(flow.shape)}")
    mag = torch.hypot(flow[:, 0], flow[:, 1])
    lo = mag.amin(dim=(1, 2), keepdim=True)
    hi = mag.amax(dim=(1, 2), keepdim=True)
    limit = threshold * (hi - lo)
    if cap_px is not None:
        limit = torch.clamp(limit, max=cap_px)
    return (mag - lo >= limit) & (hi > lo)


def _window_or(x: torch.Tensor, k: int, dim: int) -> torch.Tensor:
    """OR of ``k`` consecutive entries along ``dim`` (length ``L - k + 1``) of a bool tensor, in
    ``O(log k)`` ops: windows of 1, 2, 4 ... ``p <= k`` by doubling, then two overlapping ``p`` windows."""
    p, s = 1, x
    while 2 * p <= k:
        n = s.shape[dim] - p
        s = s.narrow(dim, 0, n) | s.narrow(dim, p, n)
        p *= 2
    n = x.shape[dim] - k + 1
    return s.narrow(dim, 0, n) | s.narrow(dim, k - p, n) if p < k else s.narrow(dim, 0, n)


def dilate(mask: torch.Tensor, radius_px: int) -> torch.Tensor:
    """Binary dilation with a ``(2r+1)^2`` square (``kornia.morphology.dilation`` with a square
    kernel). (B, H, W) bool -> (B, H, W) bool.

    A square is separable (a row OR, then a column OR) and each OR over ``2r+1`` pixels takes
    ``log2(2r+1) + 1`` shifted ORs of bool tensors: 6 byte-wide ops for r = 3 instead of two float
    max-pools (12 ms -> ~1 ms per 672x608 camera on one CPU core).
    """
    if radius_px <= 0:
        return mask
    r = radius_px
    k = 2 * r + 1
    B, H, W = mask.shape
    padded = mask.new_zeros((B, H + 2 * r, W + 2 * r))
    padded[:, r:r + H, r:r + W] = mask
    rows = _window_or(padded, k, 2)          # (B, H + 2r, W)
    return _window_or(rows, k, 1)            # (B, H, W)


def motion_mask(flow: torch.Tensor, foreground: torch.Tensor | None = None, *, threshold: float = 0.05,
                cap_px: float | None = None, dilate_px: int = 0) -> torch.Tensor:
    """The thesis's final image mask: ``flow_mask(flow) AND foreground``, optionally dilated.

    Args:
        flow: (B, 2, H, W) pixels, frame t to t+1.
        foreground: (B, H, W) bool background-subtraction foreground of frame t, or None.
        threshold: normalised-magnitude threshold (thesis 0.05).
        cap_px: ceiling of the flow threshold, pixels (see :func:`flow_mask`), or None.
        dilate_px: square dilation radius applied last, pixels (0: none).

    Returns:
        (B, H, W) bool.
    """
    mask = flow_mask(flow, threshold, cap_px=cap_px)
    if foreground is not None:
        if foreground.shape != mask.shape:
            raise ValueError(f"foreground: expected {tuple(mask.shape)}, got {tuple(foreground.shape)}")
        mask = mask & foreground
    return dilate(mask, dilate_px)
