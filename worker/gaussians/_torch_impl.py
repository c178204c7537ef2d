"""Pure-torch reference rasterizer (dense: every gaussian at every pixel). For parity tests only.

Same semantics as csrc/raster.cpp: depth order, alpha = min(0.99, o·exp(power)) skipped below 1/255, a pixel
stops before the gaussian that would take its transmittance to <= 1e-4; gradients come from autograd.
"""

from __future__ import annotations

import torch

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4


def rasterize(means2d: torch.Tensor, conics: torch.Tensor, colors: torch.Tensor, opacities: torch.Tensor,
              depths: torch.Tensor, extents: torch.Tensor, background: torch.Tensor, width: int,
              height: int) -> torch.Tensor:
    """-> H×W×3 image. Inputs as for the native backend (extents > 0 marks visible gaussians)."""
    visible = (extents[:, 0] > 0) & (extents[:, 1] > 0)
    idx = torch.nonzero(visible).squeeze(1)
    order = idx[torch.argsort(depths[idx], stable=True)]
    m, cn, col, op = means2d[order], conics[order], colors[order], opacities[order]
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32),
                            indexing="ij")
    px = xs.reshape(-1, 1) + 0.5
    py = ys.reshape(-1, 1) + 0.5
    dx = px - m[None, :, 0]
    dy = py - m[None, :, 1]
    power = -0.5 * (cn[None, :, 0] * dx * dx + cn[None, :, 2] * dy * dy) - cn[None, :, 1] * dx * dy
    alpha = torch.clamp(op[None, :] * torch.exp(power), max=ALPHA_MAX)
    keep = (power <= 0) & (alpha >= ALPHA_MIN)
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    with torch.no_grad():
        t_incl = torch.cumprod(1 - alpha, dim=1)
        live = t_incl > T_MIN  # monotone: once a pixel stops it stays stopped
    alpha = alpha * live
    one_m = 1 - alpha
    t_excl = torch.cat([torch.ones_like(one_m[:, :1]), torch.cumprod(one_m, dim=1)[:, :-1]], dim=1)
    w = alpha * t_excl
    rgb = w @ col
    t_final = torch.prod(one_m, dim=1, keepdim=True) if one_m.shape[1] else torch.ones_like(px)
    rgb = rgb + t_final * background[None, :]
    return rgb.reshape(height, width, 3)
