"""Rays, the occupancy grid (and the finer one baked for rendering a trained field), and volume rendering for
training (with grad) and inference (no grad, empty-space skipping, early ray termination, rounds of a few
samples per alive ray), in the field's space (worker/nerf/space.py: bounded or contracted)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from worker.nerf import kernels
from worker.nerf.space import Space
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


class OccupancyGrid:
    """G^3 cells over grid space (the space's cube, worker/nerf/space.py) holding a decayed max of the field's
    density; unknown (never sampled) cells count as occupied. A cell is occupied when its density times its
    step factor (1 inside, n^2 in the contracted shell) is over the threshold."""

    def __init__(self, resolution: int, space: Space, threshold: float, device="cpu"):
        self.G = resolution
        self.space = space
        self.threshold = threshold
        self.density = torch.full((resolution,) * 3, -1.0, device=device)
        self.occ = torch.ones((resolution,) * 3, dtype=torch.bool, device=device)
        self.factor = None if space.kind == "bounded" else space.step_factor(resolution, device)
        self.version = 0  # counts changes of occ (a baked grid is made again after one)
        self.mips: list[torch.Tensor] = []  # coarser copies of occ for the marcher's skipping

    @property
    def bound(self) -> float:
        return self.space.scale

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
        self._threshold_cells()

    def _threshold_cells(self) -> None:
        known = self.density >= 0
        dens = self.density if self.factor is None else self.density * self.factor
        mean = dens[known].mean().item() if known.any() else self.threshold
        thr = min(self.threshold, mean)
        self.occ = (dens > thr) | (~known)
        self.mips = kernels.occupancy_mips(self.occ)
        self.version += 1

    def state_dict(self) -> dict:
        return {"density": self.density.cpu(), "G": self.G, "bound": self.bound, "threshold": self.threshold}

    def load_state_dict(self, st: dict) -> None:
        self.density = st["density"].to(self.density.device)
        self._threshold_cells()

    def occupied_fraction(self) -> float:
        return float(self.occ.float().mean())

    @torch.no_grad()
    def baked(self, density_fn: Callable[[torch.Tensor], torch.Tensor], resolution: int,
              threshold: float | None = None, grow: int = 0, chunk: int = 1 << 18) -> OccupancyGrid:
        """A finer grid for rendering a trained field: inside this grid's occupied cells, the field's density
        at the corners of resolution^3 cells; a cell is occupied when a corner's density (times its step
        factor) is over threshold (the training grid's own, without its early-training cap at the mean), then
        grown by `grow` cells (0: the corners' maximum alone kept lego's PSNR within 0.02 dB)."""
        F = resolution
        if F % self.G:
            raise ValueError(f"baked resolution {F} is not a multiple of {self.G}")
        dev = self.occ.device
        r = F // self.G
        coarse = self.occ.repeat_interleave(r, 0).repeat_interleave(r, 1).repeat_interleave(r, 2)
        # corners: any of the (up to 8) cells around a corner in the coarse mask
        cm = torch.nn.functional.max_pool3d(torch.nn.functional.pad(coarse[None, None].float(), (1,) * 6), 2,
                                            stride=1)[0, 0] > 0  # [F+1]^3
        idx = torch.nonzero(cm)
        dens = torch.zeros((F + 1,) * 3, device=dev)
        for c in idx.split(chunk):
            dens[c[:, 0], c[:, 1], c[:, 2]] = density_fn(c.float() / F)
        cell = torch.nn.functional.max_pool3d(dens[None, None], 2, stride=1)[0, 0]  # [F]^3: max of 8 corners
        if self.factor is not None:
            cell = cell * self.space.step_factor(F, dev)
        occ = (cell > (self.threshold if threshold is None else threshold)) & coarse
        if grow:
            occ = torch.nn.functional.max_pool3d(occ[None, None].float(), 2 * grow + 1, stride=1, padding=grow)[0, 0] > 0
        g = OccupancyGrid.__new__(OccupancyGrid)
        g.G, g.space, g.threshold, g.density, g.factor, g.version = F, self.space, self.threshold, cell, None, 0
        g.occ = occ.contiguous()
        g.mips = kernels.occupancy_mips(g.occ)
        return g


def render_rays_train(field: FieldFn, o, d, grid: OccupancyGrid, dt: float, bg: torch.Tensor,
                      jitter: torch.Tensor | None = None, max_per_ray: int = 4096, cone: float = 0.0):
    """Differentiable render of a ray batch -> (rgb [R,3], opacity [R], n_samples)."""
    space = grid.space
    tmin, tmax = space.ray_range(o, d, grid.G)
    if jitter is not None:
        tmin = tmin + jitter * dt
    with torch.no_grad():
        counts, ts, dts, ray_idx, _ = kernels.march(o, d, tmin, tmax, grid.occ, space.scale, dt, max_per_ray,
                                                    space.mode, cone, grid.mips)
    S = ts.shape[0]
    if S == 0:
        return bg.expand(o.shape[0], 3), torch.zeros(o.shape[0], device=o.device), 0
    dirs = d[ray_idx]
    p = o[ray_idx] + ts[:, None] * dirs
    sigma, rgb = field(space.to_unit(p), dirs)
    color, opacity = kernels.composite(sigma, rgb, dts, counts)
    return color + (1.0 - opacity)[:, None] * bg, opacity, S


def _split_apply(fn, n: int, chunk: int, *xs: torch.Tensor) -> torch.Tensor:
    return torch.cat([fn(*parts) for parts in zip(*(x.split(chunk) for x in xs), strict=True)]) if n else \
        torch.zeros(0, device=xs[0].device)


def _shade(field: FieldFn, x01, dirs, dts, counts, T, bg, chunk: int, min_weight: float):
    """Density of every sample; colour where the sample's weight (from the ray's carried T) is at least
    min_weight (0: where its alpha is at least 1e-4), the background colour elsewhere (a field without
    infer_density: colour everywhere)."""
    S = x01.shape[0]
    dens = getattr(field, "infer_density", None)
    if dens is None:
        out = [field(a, b) for a, b in zip(x01.split(chunk), dirs.split(chunk), strict=True)]
        return torch.cat([o[0] for o in out]).float(), torch.cat([o[1] for o in out]).float()
    out = [dens(a) for a in x01.split(chunk)]
    sig = torch.cat([o[0] for o in out]).float().contiguous()
    enc = torch.cat([o[1] for o in out]) if len(out) > 1 else out[0][1]
    if min_weight > 0:
        keep = torch.nonzero(kernels.weights_infer(sig, dts, counts, T) >= min_weight).squeeze(1)
    else:  # the rule before weights: the sample's own alpha
        keep = torch.nonzero(sig * dts >= 1e-4).squeeze(1)
    rgb = bg.to(x01).expand(S, 3).clone()
    if keep.numel():
        rgb[keep] = _split_apply(field.infer_color, keep.numel(), chunk, enc[keep], dirs[keep]).float()
    return sig, rgb


@torch.no_grad()
def render_rays_infer(field: FieldFn, o, d, grid: OccupancyGrid, dt: float, bg: torch.Tensor,
                      chunk: int = 1 << 18, t_thresh: float = 1e-4, first: int = 16, later: int = 64,
                      cone: float = 0.0, min_weight: float = 1e-4):
    """Rounds: march up to k samples for each alive ray, evaluate, composite with carried transmittance,
    drop rays that became opaque (transmittance under t_thresh) or left the cube: each round evaluates only
    the rays still alive, and colour only where a sample's weight is at least min_weight. Returns
    (rgb [R,3], n_samples)."""
    R = o.shape[0]
    space = grid.space
    tmin, tmax = space.ray_range(o, d, grid.G)
    T = torch.ones(R, device=o.device)
    color = torch.zeros(R, 3, device=o.device)
    alive = torch.nonzero(tmin < tmax).squeeze(1)
    k = first
    total = 0
    while alive.numel():
        oa, da = o[alive].contiguous(), d[alive].contiguous()
        counts, ts, dts, ray_idx, t_next = kernels.march(oa, da, tmin[alive].contiguous(), tmax[alive].contiguous(),
                                                         grid.occ, space.scale, dt, k, space.mode, cone, grid.mips)
        Ta = T[alive].contiguous()
        if ts.shape[0]:
            dirs = da[ray_idx]
            x01 = space.to_unit(oa[ray_idx] + ts[:, None] * dirs)
            sig, rgb = _shade(field, x01, dirs, dts, counts, Ta, bg, chunk, min_weight)
            ca = color[alive].contiguous()
            kernels.composite_infer(sig, rgb.contiguous(), dts, counts, Ta, ca, t_thresh)
            T[alive] = Ta
            color[alive] = ca
            total += ts.shape[0]
        tmin[alive] = t_next
        keep = (Ta >= t_thresh) & (t_next < tmax[alive]) & (counts >= k)
        alive = alive[keep]
        k = later
    return color + T[:, None] * bg, total


def render_image(field: FieldFn, cam: Camera, grid: OccupancyGrid, dt: float, bg: torch.Tensor,
                 device="cpu", ray_chunk: int = 1 << 15, **infer_args) -> np.ndarray:
    o, d = camera_rays(cam, device)
    out = []
    for oc, dc in zip(o.split(ray_chunk), d.split(ray_chunk), strict=True):
        out.append(render_rays_infer(field, oc.contiguous(), dc.contiguous(), grid, dt, bg, **infer_args)[0])
    img = torch.cat(out).reshape(cam.height, cam.width, 3)
    return img.clamp(0, 1).cpu().numpy().astype(np.float32)
