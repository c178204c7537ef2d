"""The training rays: masks (an image's alpha, or a mask file) keep their masked-out pixels out of the loss."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from worker.nerf.data import RayData, load_mask
from worker.scene import Camera


def _cam(path, w=16, h=12, mask=None):
    return Camera(path.name, str(path), w, h, 20.0, 20.0, w / 2, h / 2, np.eye(4).tolist(), mask_path=mask)


def test_masked_pixels_are_never_drawn(tmp_path):
    h, w = 12, 16
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    alpha = np.zeros((h, w), np.uint8)
    alpha[3:9, 4:12] = 255  # the object
    cv2.imwrite(str(tmp_path / "a.png"), np.dstack([bgr, alpha]))
    plain = tmp_path / "b.png"
    cv2.imwrite(str(plain), bgr)
    mfile = tmp_path / "b_mask.png"
    cv2.imwrite(str(mfile), np.where(np.arange(w)[None].repeat(h, 0) < 5, 0, 255).astype(np.uint8))
    cams = [_cam(tmp_path / "a.png"), _cam(plain, mask=str(mfile)), _cam(plain)]
    assert load_mask(cams[0]).sum() == 48 and load_mask(cams[1]).sum() == h * (w - 5) and load_mask(cams[2]) is None

    data = RayData(cams, None, "cpu", use_masks=True)
    kept = 48 + h * (w - 5) + h * w
    assert data.total == kept and data.masked_pixels == 3 * h * w - kept
    _, d, rgb = data.rays(torch.arange(data.total))
    # every drawn ray is a kept pixel: its direction's pixel lies inside that image's mask
    u = d[:, 0] / d[:, 2] * 20 + w / 2 - 0.5
    v = d[:, 1] / d[:, 2] * 20 + h / 2 - 0.5
    first = slice(0, 48)
    assert torch.all((u[first].round() >= 4) & (u[first].round() < 12) & (v[first].round() >= 3)
                     & (v[first].round() < 9))
    second = slice(48, 48 + h * (w - 5))
    assert torch.all(u[second].round() >= 5)
    # colours are the kept pixels' own
    ref = torch.from_numpy(bgr[3:9, 4:12, ::-1].reshape(-1, 3) / 255.0).float()
    assert torch.allclose(rgb[first], ref, atol=2e-3)
    # without masks: every pixel
    assert RayData(cams, None, "cpu", use_masks=False).total == 3 * h * w
