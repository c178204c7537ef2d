"""Rays, the occupancy grid, and volume rendering for training (with grad) and inference (no grad,
empty-space skipping, early ray termination, rounds of a few samples per alive ray)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from worker.nerf import kernels
from worker.scene import Camera

FieldFn = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]  # (x01, dirs) -> (sigma, rgb)


def camera_rays(cam: Camera, device="cpu", pix: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Origins and unit directions (normalised frame) of all pixels (row-major) or of pixel indices `pix`."""
    if pix is None:
        pix = torch.arange(cam.width * cam.height, device=device)
    u = (pix % cam.width).float() + 0.5
    v = torch.div(pix, cam.width, rounding_mode="floor").float() + 0.5
    dirs = torch.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, torch.ones_like(u)], 1)
    c2w = torch.tensor(cam.c2w_np, dtype=torch.float32, device=device)
    d = dirs @ c2w[:3, :3].T
    d = d / d.norm(dim=1, keepdim=True)
    o = c2w[:3, 3].expand_as(d).contiguous()
    return o, d.contiguous()


def aabb_intersect(o: torch.Tensor, d: torch.Tensor, bound: float, near: float = 0.05):
    inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9) * torch.sign(d + 1e-12), d)
    t0 = (-bound - o) * inv
    t1 = (bound - o) * inv
    tmin = torch.minimum(t0, t1).amax(1).clamp(min=near)
    tmax = torch.maximum(t0, t1).amin(1)
    return tmin.contiguous(), tmax.contiguous()


class OccupancyGrid:
    """G^3 cells over [-bound, bound]^3 holding a decayed max of the field's density; unknown (never
    sampled) cells count as occupied."""

    def __init__(self, resolution: int, bound: float, threshold: float, device="cpu"):
        self.G = resolution
        self.bound = bound
        self.threshold = threshold
        self.density = torch.full((resolution,) * 3, -1.0, device=device)
        self.occ = torch.ones((resolution,) * 3, dtype=torch.bool, device=device)

    def update(self, density_fn: Callable[[torch.Tensor], torch.Tensor], n: int, gen: torch.Generator,
               decay: float = 0.95) -> None:
        G = self.G
        n = min(n, G**3)
        if n >= G**3:
            idx = torch.arange(G**3)
        else:
            idx = torch.randint(0, G**3, (n,), generator=gen)
        cell = torch.stack([idx // (G * G), (idx // G) % G, idx % G], 1).float()
        jit = torch.rand(idx.shape[0], 3, generator=gen)
        x01 = ((cell + jit) / G).to(self.density.device)
        idx = idx.to(self.density.device)
        with torch.no_grad():
            sig = torch.cat([density_fn(c) for c in x01.split(1 << 18)])
        flat = self.density.view(-1)
        old = flat[idx]
        new = torch.where(old < 0, sig, torch.maximum(old * decay, sig))
        flat[idx] = new
        known = self.density >= 0
        mean = self.density[known].mean().item() if known.any() else self.threshold
        thr = min(self.threshold, mean)
        self.occ = (self.density > thr) | (~known)

    def state_dict(self) -> dict:
        return {"density": self.density.cpu(), "G": self.G, "bound": self.bound, "threshold": self.threshold}

    def load_state_dict(self, st: dict) -> None:
        self.density = st["density"].to(self.density.device)
        known = self.density >= 0
        mean = self.density[known].mean().item() if known.any() else self.threshold
        self.occ = (self.density > min(self.threshold, mean)) | (~known)

    def occupied_fraction(self) -> float:
        return float(self.occ.float().mean())


def render_rays_train(field: FieldFn, o, d, grid: OccupancyGrid, dt: float, bg: torch.Tensor,
                      jitter: torch.Tensor | None = None, max_per_ray: int = 4096):
    """Differentiable render of a ray batch -> (rgb [R,3], opacity [R], n_samples)."""
    tmin, tmax = aabb_intersect(o, d, grid.bound)
    if jitter is not None:
        tmin = tmin + jitter * dt
    with torch.no_grad():
        counts, ts, ray_idx, _ = kernels.march(o, d, tmin, tmax, grid.occ, grid.bound, dt, max_per_ray)
    S = ts.shape[0]
    if S == 0:
        return bg.expand(o.shape[0], 3), torch.zeros(o.shape[0], device=o.device), 0
    dirs = d[ray_idx]
    p = o[ray_idx] + ts[:, None] * dirs
    x01 = ((p + grid.bound) / (2 * grid.bound)).clamp(0, 1)
    sigma, rgb = field(x01, dirs)
    dts = torch.full_like(ts, dt)
    color, opacity = kernels.composite(sigma, rgb, dts, counts)
    return color + (1.0 - opacity)[:, None] * bg, opacity, S


@torch.no_grad()
def render_rays_infer(field: FieldFn, o, d, grid: OccupancyGrid, dt: float, bg: torch.Tensor,
                      chunk: int = 1 << 18, t_thresh: float = 1e-4, first: int = 16, later: int = 64):
    """Rounds: march up to k samples for each alive ray, evaluate, composite with carried transmittance,
    drop rays that became opaque or left the cube. Returns (rgb [R,3], n_samples)."""
    R = o.shape[0]
    tmin, tmax = aabb_intersect(o, d, grid.bound)
    T = torch.ones(R, device=o.device)
    color = torch.zeros(R, 3, device=o.device)
    alive = torch.nonzero(tmin < tmax).squeeze(1)
    k = first
    total = 0
    while alive.numel():
        oa, da = o[alive].contiguous(), d[alive].contiguous()
        counts, ts, ray_idx, t_next = kernels.march(oa, da, tmin[alive].contiguous(), tmax[alive].contiguous(),
                                                    grid.occ, grid.bound, dt, k)
        S = ts.shape[0]
        if S:
            dirs = da[ray_idx]
            p = oa[ray_idx] + ts[:, None] * dirs
            x01 = ((p + grid.bound) / (2 * grid.bound)).clamp(0, 1)
            sig, rgb = [], []
            infer = getattr(field, "infer", None)
            for a, b in zip(x01.split(chunk), dirs.split(chunk), strict=True):
                s_, c_ = infer(a, b, dt, bg) if infer is not None else field(a, b)
                sig.append(s_)
                rgb.append(c_)
            sig, rgb = torch.cat(sig).float().contiguous(), torch.cat(rgb).float().contiguous()
            Ta, ca = T[alive].contiguous(), color[alive].contiguous()
            kernels.composite_infer(sig, rgb, torch.full_like(ts, dt), counts, Ta, ca, t_thresh)
            T[alive] = Ta
            color[alive] = ca
            total += S
        tmin[alive] = t_next
        keep = (T[alive] >= t_thresh) & (t_next < tmax[alive]) & (counts >= k)
        alive = alive[keep]
        k = later
    return color + T[:, None] * bg, total


def render_image(field: FieldFn, cam: Camera, grid: OccupancyGrid, dt: float, bg: torch.Tensor,
                 device="cpu", ray_chunk: int = 1 << 16) -> np.ndarray:
    o, d = camera_rays(cam, device)
    out = []
    for oc, dc in zip(o.split(ray_chunk), d.split(ray_chunk), strict=True):
        out.append(render_rays_infer(field, oc.contiguous(), dc.contiguous(), grid, dt, bg)[0])
    img = torch.cat(out).reshape(cam.height, cam.width, 3)
    return img.clamp(0, 1).cpu().numpy().astype(np.float32)
