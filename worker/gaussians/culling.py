"""Gaussians that no view can vouch for, found by projecting their centres into the training views: those
that land only on masked-out pixels, and floaters closer to the views that see them than anything the SfM
found. The trainer drops them after each densification round (ops.keep_rows)."""

from __future__ import annotations

import numpy as np
import torch

from worker.scene import Camera


def project(means: torch.Tensor, cam: Camera) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pixel coordinates (u, v) and depth of each centre in `cam` (OpenCV axes)."""
    w2c = torch.from_numpy(np.linalg.inv(cam.c2w_np)).to(means)
    p = means @ w2c[:3, :3].T + w2c[:3, 3]
    z = p[:, 2]
    zs = z.clamp_min(1e-9)
    return cam.fx * p[:, 0] / zs + cam.cx, cam.fy * p[:, 1] / zs + cam.cy, z


def _in_view(u: torch.Tensor, v: torch.Tensor, z: torch.Tensor, cam: Camera) -> torch.Tensor:
    return (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)


@torch.no_grad()
def outside_masks(means: torch.Tensor, cams: list[Camera], masks: list[torch.Tensor | None]) -> torch.Tensor:
    """Centres seen by at least one masked view and inside none of those views' masks (mask > 0.5)."""
    seen = torch.zeros(len(means), dtype=torch.bool, device=means.device)
    inside = torch.zeros_like(seen)
    for cam, m in zip(cams, masks, strict=True):
        if m is None:
            continue
        u, v, z = project(means, cam)
        vis = _in_view(u, v, z, cam)
        idx = torch.nonzero(vis).squeeze(1)
        val = m[v[idx].long(), u[idx].long(), 0].to(means.device)
        seen |= vis
        inside[idx[val > 0.5]] = True
    return seen & ~inside


def near_planes(points: np.ndarray, cams: list[Camera], share: float = 0.5, q: float = 1.0) -> list[float]:
    """Each view's near plane: `share` × the q-th percentile depth of the points it sees (0 without any)."""
    pts = torch.from_numpy(np.asarray(points, np.float64))
    out = []
    for cam in cams:
        u, v, z = project(pts, cam)
        d = z[_in_view(u, v, z, cam)]
        out.append(share * float(np.percentile(d.numpy(), q)) if len(d) >= 20 else 0.0)
    return out


@torch.no_grad()
def before_near(means: torch.Tensor, cams: list[Camera], nears: list[float], most: float = 0.5) -> torch.Tensor:
    """Centres in front of the near plane of more than `most` of the views whose frustum holds them."""
    seen = torch.zeros(len(means), dtype=torch.int32, device=means.device)
    near = torch.zeros_like(seen)
    for cam, zn in zip(cams, nears, strict=True):
        if zn <= 0:
            continue
        u, v, z = project(means, cam)
        vis = _in_view(u, v, z, cam)
        seen += vis.int()
        near += (vis & (z < zn)).int()
    return (near > 0) & (near.float() > most * seen.float())
