"""Held-out evaluation shared by every method: PSNR, SSIM, renders named after the source image."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from worker.scene import Camera, Scene, load_image


def psnr(pred: torch.Tensor, gt: torch.Tensor) -> float:
    mse = torch.mean((pred.clamp(0, 1) - gt) ** 2).item()
    return float("inf") if mse == 0 else -10.0 * float(np.log10(mse))


def _gauss_window(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return g


def ssim(pred: torch.Tensor, gt: torch.Tensor) -> float:
    """SSIM of two H×W×3 images in [0,1] (11×11 gaussian window, σ=1.5, as in the 3DGS/NeRF papers)."""
    return float(ssim_map(pred.clamp(0, 1), gt).mean())


def ssim_map(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Differentiable SSIM map; inputs H×W×3. Used as a loss term by the trainers too."""
    x = pred.permute(2, 0, 1)[None]
    y = gt.permute(2, 0, 1)[None]
    c = x.shape[1]
    g = _gauss_window().to(x)
    wx = g.view(1, 1, 1, -1).expand(c, 1, 1, -1)
    wy = g.view(1, 1, -1, 1).expand(c, 1, -1, 1)

    def blur(t: torch.Tensor) -> torch.Tensor:
        return F.conv2d(F.conv2d(t, wx, groups=c), wy, groups=c)

    mu_x, mu_y = blur(x), blur(y)
    sxx = blur(x * x) - mu_x**2
    syy = blur(y * y) - mu_y**2
    sxy = blur(x * y) - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    return ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2))


RenderFn = Callable[[Camera], np.ndarray]  # camera -> H×W×3 float32 in [0,1]


def evaluate_views(render: RenderFn, scene: Scene, out_dir: Path, cameras: list[Camera] | None = None,
                   save: bool = True) -> dict[str, Any]:
    """Render every held-out camera, compare with its image, save eval/renders/NAME.png.

    Returns {"psnr", "ssim", "views": [{"name", "psnr", "ssim"}], "render_seconds"}.
    """
    import cv2

    cams = scene.test if cameras is None else cameras
    renders_dir = out_dir / "eval" / "renders"
    if save:
        renders_dir.mkdir(parents=True, exist_ok=True)
    views = []
    t0 = time.perf_counter()
    for cam in cams:
        img = np.clip(render(cam), 0, 1).astype(np.float32)
        gt = load_image(cam, scene.background, (cam.width, cam.height))
        a, b = torch.from_numpy(img), torch.from_numpy(gt)
        views.append({"name": cam.name, "psnr": psnr(a, b), "ssim": ssim(a, b)})
        if save:
            bgr = (img[..., ::-1] * 255 + 0.5).astype(np.uint8)
            cv2.imwrite(str(renders_dir / (Path(cam.name).stem + ".png")), bgr)
    n = max(1, len(views))
    return {
        "psnr": sum(v["psnr"] for v in views) / n if views else None,
        "ssim": sum(v["ssim"] for v in views) / n if views else None,
        "n_views": len(views),
        "views": views,
        "render_seconds": time.perf_counter() - t0,
    }
