"""Farnebäck flow against cv2.calcOpticalFlowFarneback on real photographs moved by known flows."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from skimage import data

from stickwarp.motion.config import FarnebackConfig
from stickwarp.motion.flow import Farneback, farneback_flow, gaussian_kernel_1d, polynomial_expansion_kernels

SIZE = (336, 304)  # (width, height): half the thesis's 672x608, keeps CI fast on 2 cores


def _grey(img: np.ndarray) -> np.ndarray:
    img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    return cv2.resize(img, SIZE, interpolation=cv2.INTER_AREA).astype(np.float32)


def _affine_pair(img: np.ndarray, A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """next(x + d(x)) = prev(x) for the affine flow d(x) = A x + b, exactly (inverse warp)."""
    h, w = img.shape
    F = np.eye(2) + A
    Finv = np.linalg.inv(F)
    M = np.hstack([Finv, (-Finv @ b)[:, None]])  # next(y) = prev(F^-1 (y - b))
    nxt = cv2.warpAffine(img, M, (w, h), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    true = np.stack([A[0, 0] * xs + A[0, 1] * ys + b[0], A[1, 0] * xs + A[1, 1] * ys + b[1]], axis=-1)
    u8 = lambda a: np.clip(np.rint(a), 0, 255).astype(np.uint8)  # noqa: E731
    return u8(img), u8(nxt), true


def _smooth_pair(img: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth sub-pixel flow field; the inverse warp by fixed-point iteration."""
    h, w = img.shape
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    a = rng.uniform(0.3, 0.9, 4)
    ph = rng.uniform(0, 2 * np.pi, 4)

    def d(x, y):
        return (a[0] * np.sin(x / 37.0 + ph[0]) * np.cos(y / 29.0 + ph[1]) + 0.4,
                a[1] * np.cos(x / 23.0 + ph[2]) + a[2] * np.sin(y / 41.0 + ph[3]) - 0.3)

    # next(y) = prev(x) with y = x + d(x): solve x = y - d(x)
    x, y = xs.copy(), ys.copy()
    for _ in range(20):
        dx, dy = d(x, y)
        x, y = xs - dx, ys - dy
    nxt = cv2.remap(img, x.astype(np.float32), y.astype(np.float32), cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    u8 = lambda a: np.clip(np.rint(a), 0, 255).astype(np.uint8)  # noqa: E731
    return u8(img), u8(nxt), np.stack(d(xs, ys), axis=-1)


def _cases() -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    camera = _grey(data.camera())
    astronaut = _grey(data.astronaut())
    moto_left = _grey(data.stereo_motorcycle()[0])
    rot = np.deg2rad(0.4)
    A = np.array([[np.cos(rot) - 1 + 0.003, -np.sin(rot)], [np.sin(rot), np.cos(rot) - 1 + 0.003]])
    return [
        ("camera-smooth", *_smooth_pair(camera, 0)),
        ("astronaut-affine", *_affine_pair(astronaut, A, np.array([0.7, -0.45]))),
        ("motorcycle-smooth", *_smooth_pair(moto_left, 1)),
        ("motorcycle-affine", *_affine_pair(moto_left, -A, np.array([-1.35, 0.6]))),
    ]


CASES = _cases()


def _epe(a: np.ndarray, b: np.ndarray, margin: int = 16) -> np.ndarray:
    """End-point distances (pixels) away from the image border, where the truth is ill-posed."""
    return np.linalg.norm(a - b, axis=-1)[margin:-margin, margin:-margin]


@pytest.mark.parametrize("name,prev,nxt,true", CASES, ids=[c[0] for c in CASES])
def test_flow_matches_opencv_on_photographs(name, prev, nxt, true, device):
    cfg = FarnebackConfig()
    ref = cv2.calcOpticalFlowFarneback(prev, nxt, None, *cfg.opencv_args())
    ours = farneback_flow(torch.from_numpy(prev).to(device), torch.from_numpy(nxt).to(device), cfg)
    ours = ours[0].permute(1, 2, 0).cpu().numpy()
    diff = np.linalg.norm(ours - ref, axis=-1)
    epe_ours, epe_cv = _epe(ours, true).mean(), _epe(ref, true).mean()
    print(f"{name}: median |ours - cv2| {np.median(diff):.2e} px, p99 {np.percentile(diff, 99):.2e}; "
          f"EPE ours {epe_ours:.4f} cv2 {epe_cv:.4f} px")
    assert np.median(diff) <= 0.1
    assert epe_ours <= 1.05 * epe_cv


def test_flow_on_real_stereo_motion(device):
    """The Middlebury motorcycle pair itself (real motion, occlusions), truth = -disparity."""
    left, right, disp = data.stereo_motorcycle()
    scale = 0.25
    size = (round(left.shape[1] * scale), round(left.shape[0] * scale))
    g = lambda im: cv2.resize(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), size, interpolation=cv2.INTER_AREA)  # noqa: E731
    prev, nxt = g(left), g(right)
    disp = cv2.resize(np.where(np.isfinite(disp), disp, np.nan), size, interpolation=cv2.INTER_NEAREST) * scale
    cfg = FarnebackConfig()
    ref = cv2.calcOpticalFlowFarneback(prev, nxt, None, *cfg.opencv_args())
    ours = farneback_flow(torch.from_numpy(prev).to(device), torch.from_numpy(nxt).to(device), cfg)[0]
    ours = ours.permute(1, 2, 0).cpu().numpy()
    diff = np.linalg.norm(ours - ref, axis=-1)
    true = np.stack([-disp, np.zeros_like(disp)], axis=-1)
    valid = np.isfinite(disp)
    epe_ours = np.linalg.norm(ours - true, axis=-1)[valid].mean()
    epe_cv = np.linalg.norm(ref - true, axis=-1)[valid].mean()
    print(f"motorcycle pair: median |ours - cv2| {np.median(diff):.2e} px; EPE ours {epe_ours:.3f} cv2 {epe_cv:.3f} px")
    assert np.median(diff) <= 0.1
    assert epe_ours <= 1.05 * epe_cv


@pytest.mark.parametrize("backend", ["torch", "warp"])
@pytest.mark.parametrize("kw", [dict(), dict(poly_n=5, poly_sigma_px=1.1), dict(gaussian_window=True),
                                dict(levels=0, iterations=1), dict(poly_n=8, winsize_px=10, pyr_scale=0.6)],
                         ids=["thesis", "poly5", "gaussian-window", "one-level", "poly8-even-window"])
def test_flow_parameters_match_opencv(kw, backend, device):
    prev, nxt, _ = CASES[0][1:]
    prev, nxt = prev[:160, :200].copy(), nxt[:160, :200].copy()
    cfg = FarnebackConfig(**kw)
    ref = cv2.calcOpticalFlowFarneback(prev, nxt, None, *cfg.opencv_args())
    fb = Farneback((200, 160), cfg, device=device, backend=backend)
    ours = fb(torch.from_numpy(prev).to(device)[None], torch.from_numpy(nxt).to(device)[None])
    diff = np.linalg.norm(ours[0].permute(1, 2, 0).cpu().numpy() - ref, axis=-1)
    assert np.median(diff) < 1e-3
    assert np.percentile(diff, 99) < 1e-2


def test_cuda_kernel_path_on_cpu():
    """The per-pixel Warp kernels that CUDA runs (matrices, row and column averages + solve) and
    the torch expansion, exercised on CPU: the same flow as OpenCV and as the CPU row kernels."""
    prev, nxt, _ = CASES[1][1:]
    prev, nxt = prev[:160, :200].copy(), nxt[:160, :200].copy()
    cfg = FarnebackConfig()
    ref = cv2.calcOpticalFlowFarneback(prev, nxt, None, *cfg.opencv_args())
    rows = Farneback((200, 160), cfg, backend="warp")
    pixel = Farneback((200, 160), cfg, backend="warp")
    pixel._wp_rows, pixel._wp_poly = False, None  # what the CUDA device selects
    a, b = torch.from_numpy(prev)[None], torch.from_numpy(nxt)[None]
    fr, fp = rows(a, b)[0], pixel(a, b)[0]
    assert rows.expansion_memory_format == torch.channels_last
    assert pixel.expansion_memory_format == torch.contiguous_format
    diff = np.linalg.norm(fp.permute(1, 2, 0).numpy() - ref, axis=-1)
    assert np.median(diff) < 1e-3 and np.percentile(diff, 99) < 1e-2
    assert float((fr - fp).abs().max()) < 1e-2


def test_conv_and_shift_paths_agree():
    """CUDA uses cuDNN convolutions, CPU shifted adds: the same numbers."""
    fb = Farneback((96, 80), FarnebackConfig())
    x = torch.rand(3, 1, 80, 96) * 255
    a, b = fb._poly_exp_conv(x), fb._poly_exp_shift(x)
    assert torch.allclose(a, b, atol=1e-4 * float(a.abs().max()))
    level = fb.levels[1]
    full = torch.nn.functional.pad(x, (4, 4, 4, 4), mode="reflect")
    fb.use_conv = True
    s1 = fb._smooth(x, level)
    fb.use_conv = False
    s2 = fb._smooth(x, level)
    assert torch.allclose(s1, s2, atol=1e-3)
    del full


def test_kernels_match_opencv():
    for ksize, sigma in [(3, 0.0), (3, 0.5), (9, 1.5), (11, 0.0)]:
        np.testing.assert_allclose(gaussian_kernel_1d(ksize, sigma), cv2.getGaussianKernel(ksize, sigma, cv2.CV_32F).ravel(), rtol=1e-6)
    v, h = polynomial_expansion_kernels(5, 1.1)
    assert v.shape == (3, 11) and h.shape == (5, 3, 11)
    # A quadratic image is reproduced: coefficients (r_y, r_x, r_yy, r_xx, r_xy) in OpenCV's order.
    fb = Farneback((64, 64))
    y, x = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
    img = 3 * (y - 32) + 2 * (x - 32) + 0.5 * (y - 32) ** 2 + 0.25 * (x - 32) ** 2 + 0.1 * (x - 32) * (y - 32)
    R = fb._poly_exp(img[None, None])[0, :, 32, 32]
    np.testing.assert_allclose(R.numpy(), [3, 2, 0.5, 0.25, 0.1], atol=1e-3)


def test_flow_rejects_bad_shapes():
    fb = Farneback((64, 48))
    with pytest.raises(ValueError, match="expected grey images"):
        fb(torch.zeros(1, 48, 65), torch.zeros(1, 48, 65))
    with pytest.raises(ValueError, match="pyr_scale"):
        Farneback((64, 48), FarnebackConfig(pyr_scale=1.5))
    with pytest.raises(ValueError, match="backend"):
        Farneback((64, 48), backend="opencl")
