"""Held-out evaluation shared by every method: PSNR, SSIM, renders named after the source image."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from worker.scene import Camera, Scene, load_image, load_mask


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


def fit_affine(pred: torch.Tensor, gt: torch.Tensor, ridge: float = 1e-3) -> torch.Tensor:
    """The 4×3 colour transform W (gt ≈ [pred, 1]·W) by least squares, ridge-pulled towards identity."""
    x = torch.cat([pred.reshape(-1, 3), torch.ones(pred[..., :1].numel(), 1)], 1).double()
    y = gt.reshape(-1, 3).double()
    w0 = torch.cat([torch.eye(3), torch.zeros(1, 3)]).double()
    lam = ridge * len(x)
    return torch.linalg.solve(x.T @ x + lam * torch.eye(4, dtype=x.dtype), x.T @ y + lam * w0).float()


def fit_split(pred: torch.Tensor, gt: torch.Tensor) -> dict[str, float]:
    """The held-out protocol for a model with per-image appearance (NeRF-W's): fit the view's colour
    transform on the left half of the image, score the right half with and without it. Both numbers are on
    the same pixels, so their difference is what the view's exposure and white balance cost."""
    half = pred.shape[1] // 2
    w = fit_affine(pred[:, :half], gt[:, :half])
    right, gt_right = pred[:, half:], gt[:, half:]
    fitted = torch.cat([right.reshape(-1, 3), torch.ones(right[..., :1].numel(), 1)], 1) @ w
    return {"psnr_right": psnr(right, gt_right), "psnr_right_fit": psnr(fitted.reshape(right.shape), gt_right)}


def masked_psnr(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> float | None:
    """PSNR over the mask's pixels (mask H×W×1 in [0,1], weights); None for an empty mask."""
    w = mask.expand_as(gt)
    if float(w.sum()) <= 0:
        return None
    mse = float((((pred.clamp(0, 1) - gt) ** 2) * w).sum() / w.sum())
    return float("inf") if mse == 0 else -10.0 * float(np.log10(mse))


def evaluate_views(render: RenderFn, scene: Scene, out_dir: Path, cameras: list[Camera] | None = None,
                   save: bool = True, appearance: bool = False) -> dict[str, Any]:
    """Render every held-out camera, compare with its image, save eval/renders/NAME.png.

    Returns {"psnr", "ssim", "views": [{"name", "psnr", "ssim"}], "render_seconds"}; with `appearance`, also
    each view's `fit_split` scores and their means; where views have mask files, `psnr_masked` too.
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
        if appearance:
            views[-1].update(fit_split(a, b))
        if cam.mask_path:
            views[-1]["psnr_masked"] = masked_psnr(a, b, torch.from_numpy(load_mask(cam, (cam.width, cam.height))))
        if save:
            bgr = (img[..., ::-1] * 255 + 0.5).astype(np.uint8)
            cv2.imwrite(str(renders_dir / (Path(cam.name).stem + ".png")), bgr)
    n = max(1, len(views))
    out = {
        "psnr": sum(v["psnr"] for v in views) / n if views else None,
        "ssim": sum(v["ssim"] for v in views) / n if views else None,
        "n_views": len(views),
        "views": views,
        "render_seconds": time.perf_counter() - t0,
    }
    for key in ("psnr_right", "psnr_right_fit", "psnr_masked"):
        vals = [v[key] for v in views if v.get(key) is not None]
        if vals:
            out[key] = float(np.mean(vals))
    return out
