"""MOG2 background model against cv2.createBackgroundSubtractorMOG2 over 50-frame sequences."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from skimage import data

from stickwarp.motion.background import MOG2
from stickwarp.motion.config import MOG2Config

W, H = 200, 150


def _sequence(colour: bool, frames: int = 50, seed: int = 0) -> list[np.ndarray]:
    """A photograph background with sensor noise, global flicker, a moving photograph patch and a
    moving dark band (shadow-like), frame by frame."""
    rng = np.random.default_rng(seed)
    bg_img = data.astronaut() if colour else data.camera()
    bg = cv2.resize(bg_img, (W, H), interpolation=cv2.INTER_AREA).astype(np.float32)
    patch = cv2.resize(data.stereo_motorcycle()[0] if colour else cv2.cvtColor(data.stereo_motorcycle()[0], cv2.COLOR_RGB2GRAY),
                       (40, 40)).astype(np.float32)
    out = []
    for t in range(frames):
        f = bg + rng.normal(0.0, 3.0, bg.shape)
        x0, y0 = 5 + 3 * t, 40 + int(20 * np.sin(t / 6))
        f[y0:y0 + 40, x0:x0 + 40] = patch
        band = slice((4 * t) % W, (4 * t) % W + 12)
        f[:, band] *= 0.7
        if t % 9 == 4:
            f *= 1.06
        out.append(np.clip(f, 0, 255).astype(np.uint8))
    return out


@pytest.mark.parametrize("colour,shadows,backend", [
    (False, False, "warp"), (True, False, "warp"), (False, True, "warp"), (True, True, "warp"),
    (False, True, "torch"), (True, False, "torch")],
    ids=["grey-warp", "colour-warp", "grey-shadows-warp", "colour-shadows-warp", "grey-shadows-torch", "colour-torch"])
def test_mog2_matches_opencv(colour, shadows, backend, device):
    cfg = MOG2Config(detect_shadows=shadows, backend=backend)
    ref = cv2.createBackgroundSubtractorMOG2(cfg.history_frames, cfg.var_threshold, shadows)
    ours = MOG2((W, H), batch=1, channels=3 if colour else 1, config=cfg, device=device)
    inter = union = 0
    agree = []
    for f in _sequence(colour, frames=50 if backend == "warp" else 30):
        r = ref.apply(f)
        x = torch.from_numpy(f).to(device)
        x = x.permute(2, 0, 1)[None] if colour else x[None]
        o = ours(x)[0].cpu().numpy()
        agree.append((r == o).mean())
        inter += np.sum((r == 255) & (o == 255))
        union += np.sum((r == 255) | (o == 255))
    iou = inter / union
    print(f"{backend} colour={colour} shadows={shadows}: foreground IoU {iou:.5f}, min per-frame pixel agreement {min(agree):.5f}")
    assert iou >= 0.9
    assert min(agree) >= 0.99


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_mog2_batch_is_independent_streams(backend, device):
    frames = _sequence(False, frames=12)
    other = _sequence(False, frames=12, seed=3)
    both = MOG2((W, H), batch=2, config=MOG2Config(backend=backend), device=device)
    refs = [cv2.createBackgroundSubtractorMOG2(500, 16, False) for _ in range(2)]
    for a, b in zip(frames, other):
        o = both(torch.from_numpy(np.stack([a, b])).to(device)).cpu().numpy()
        assert np.mean(o[0] == refs[0].apply(a)) > 0.999
        assert np.mean(o[1] == refs[1].apply(b)) > 0.999


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_mog2_fixed_learning_rate_and_reset(backend, device):
    frames = _sequence(False, frames=10)
    cfg = MOG2Config(learning_rate=0.01, backend=backend)
    ours = MOG2((W, H), config=cfg, device=device)
    ref = cv2.createBackgroundSubtractorMOG2(500, 16, False)
    for f in frames:
        o = ours(torch.from_numpy(f)[None].to(device))[0].cpu().numpy()
        assert np.mean(o == ref.apply(f, learningRate=0.01)) > 0.999
    ours.reset()
    assert (ours(torch.from_numpy(frames[0])[None].to(device)) == 255).all()  # first frame: all new


@pytest.mark.parametrize("colour,shadows", [(False, False), (True, True)], ids=["grey", "colour-shadows"])
def test_mog2_warp_device_is_bitwise_the_cpu_kernel(colour, shadows, device):
    """The Warp kernel on ``device`` makes the CPU build's decisions bit for bit: with contraction off
    both run the same IEEE single-precision operations in the same order (correctly rounded
    division, no FTZ, no fast math). On CPU: the per-stream split launches against one launch."""
    cfg = MOG2Config(detect_shadows=shadows, backend="warp")
    c = 3 if colour else 1
    other = "cpu" if device != "cpu" else None
    a = MOG2((W, H), batch=2, channels=c, config=cfg, device=device)
    b = MOG2((W, H), batch=2, channels=c, config=cfg, device=other or "cpu")
    for f, g in zip(_sequence(colour, frames=50), _sequence(colour, frames=50, seed=5)):
        x = torch.from_numpy(np.stack([f, g]))
        x = x.permute(0, 3, 1, 2) if colour else x
        ma = a(x.to(device)).cpu()
        if other is None:  # CPU: one stream at a time, as the stage's camera threads do
            b.prepare(x)
            b.update_streams(1, 2)
            mb = b.update_streams(0, 1).clone()
        else:
            mb = b(x).clone()
        assert torch.equal(ma, mb)
    for name in ("weight", "variance", "mean", "nmodes"):
        assert torch.equal(getattr(a, name).cpu(), getattr(b, name)), name


def test_mog2_rejects_bad_input():
    with pytest.raises(ValueError, match="frame: expected"):
        MOG2((W, H))(torch.zeros(1, H, W + 1))
    with pytest.raises(ValueError, match="backend"):
        MOG2((W, H), config=MOG2Config(backend="numba"))
