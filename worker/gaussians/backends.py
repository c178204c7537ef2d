"""Rendering backends behind one interface: project → sort/bin → rasterize → backward.

- ``cpu``: projection and SH in torch (autograd), binning/depth sort/rasterization forward and backward in the
  native extension (csrc/raster.cpp).
- ``torch``: the same projection with the dense pure-torch rasterizer (_torch_impl.py); parity reference.
- ``cuda``: gsplat (imported lazily; not installed on CPU machines).

``render(params, cam, backend, ...)`` returns the H×W×3 image and an info dict with what densification needs:
``visible`` (bool [N]) and ``means2d`` (the tensor whose grad is the screen-space gradient, or None; the cpu
backend's fused path fills ``stats["means2d_grad"]`` after backward instead).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import torch

from worker.gaussians import _torch_impl

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
         1.445305721320277, -0.5900435899266435)

BACKENDS = ("cpu", "torch", "cuda")


BLUR = 0.3  # px² of screen-space dilation at full resolution (3DGS's)


@dataclass
class CamT:
    """A camera as tensors for rendering: world-to-camera 4×4, intrinsics, size."""

    viewmat: torch.Tensor  # [4,4] float32
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    # screen-space dilation (px², added to the 2D covariance, as 3DGS's 0.3). A view rendered at a fraction s of
    # the full resolution takes 0.3·s² so that a gaussian covers the same share of the image at every scale:
    # with 0.3 at half resolution, lego trained there read 24.8 dB at full resolution against 34.6 at half
    blur: float = BLUR

    @classmethod
    def from_camera(cls, cam: Any, device: str = "cpu") -> CamT:
        import numpy as np

        w2c = np.linalg.inv(cam.c2w_np)
        return cls(torch.tensor(w2c, dtype=torch.float32, device=device), float(cam.fx), float(cam.fy),
                   float(cam.cx), float(cam.cy), int(cam.width), int(cam.height))

    @property
    def campos(self) -> torch.Tensor:
        R = self.viewmat[:3, :3]
        t = self.viewmat[:3, 3]
        return -R.T @ t


def pick_backend(device: str = "auto") -> str:
    """'auto' → 'cuda' when torch sees a GPU (and gsplat then must import), else 'cpu'."""
    if device in ("cpu", "torch", "cuda"):
        return device
    return "cuda" if torch.cuda.is_available() else "cpu"


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(q.shape[:-1] + (3, 3))


def eval_sh(degree: int, sh: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """sh [N,K,3] (K >= (degree+1)^2), dirs [N,3] unit → [N,3] (before the +0.5 offset)."""
    out = SH_C0 * sh[:, 0]
    if degree < 1:
        return out
    x, y, z = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
    out = out - SH_C1 * y * sh[:, 1] + SH_C1 * z * sh[:, 2] - SH_C1 * x * sh[:, 3]
    if degree < 2:
        return out
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    out = (out + SH_C2[0] * xy * sh[:, 4] + SH_C2[1] * yz * sh[:, 5] + SH_C2[2] * (2 * zz - xx - yy) * sh[:, 6]
           + SH_C2[3] * xz * sh[:, 7] + SH_C2[4] * (xx - yy) * sh[:, 8])
    if degree < 3:
        return out
    return (out + SH_C3[0] * y * (3 * xx - yy) * sh[:, 9] + SH_C3[1] * xy * z * sh[:, 10]
            + SH_C3[2] * y * (4 * zz - xx - yy) * sh[:, 11] + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[:, 12]
            + SH_C3[4] * x * (4 * zz - xx - yy) * sh[:, 13] + SH_C3[5] * z * (xx - yy) * sh[:, 14]
            + SH_C3[6] * x * (xx - 3 * yy) * sh[:, 15])


def project(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor,
            cam: CamT, near: float = 0.01, blur: float = BLUR):
    """EWA projection. scales are linear (not log), opacities in [0,1].

    Returns means2d [N,2] (pixels), conics [N,3] (a, b, c of the inverse 2D covariance), depths [N],
    extents [N,2] (half-size in pixels of the box where alpha >= 1/255; 0 = culled, no grad).
    """
    R = cam.viewmat[:3, :3]
    t = cam.viewmat[:3, 3]
    pc = means @ R.T + t
    z = pc[:, 2]
    zc = z.clamp_min(near)
    x, y = pc[:, 0], pc[:, 1]
    # clamp x/z, y/z to the image's bounds plus 0.3 of the half field of view (as gsplat does)
    lx0, lx1 = (cam.cx + 0.15 * cam.width) / cam.fx, (cam.width - cam.cx + 0.15 * cam.width) / cam.fx
    ly0, ly1 = (cam.cy + 0.15 * cam.height) / cam.fy, (cam.height - cam.cy + 0.15 * cam.height) / cam.fy
    u = x / zc
    v = y / zc
    means2d = torch.stack([cam.fx * u + cam.cx, cam.fy * v + cam.cy], dim=-1)
    uc = u.clamp(-lx0, lx1)
    vc = v.clamp(-ly0, ly1)
    iz = 1.0 / zc
    zero = torch.zeros_like(iz)
    J = torch.stack([cam.fx * iz, zero, -cam.fx * uc * iz, zero, cam.fy * iz, -cam.fy * vc * iz],
                    dim=-1).reshape(-1, 2, 3)
    Rq = quat_to_rotmat(quats)
    L = Rq * scales[:, None, :]  # columns scaled
    M = (J @ R) @ L  # [N,2,3]
    cov = M @ M.transpose(1, 2)
    a = cov[:, 0, 0] + blur
    b = cov[:, 0, 1]
    c = cov[:, 1, 1] + blur
    det = (a * c - b * b).clamp_min(1e-12)
    conics = torch.stack([c / det, -b / det, a / det], dim=-1)
    with torch.no_grad():
        o = opacities.detach()
        k2 = 2.0 * torch.log((255.0 * o).clamp_min(1.0))
        ex = torch.sqrt(k2 * a.detach())
        ey = torch.sqrt(k2 * c.detach())
        ok = (z.detach() > near) & (o >= 1.0 / 255.0)
        mx, my = means2d[:, 0].detach(), means2d[:, 1].detach()
        ok &= (mx + ex > 0) & (mx - ex < cam.width) & (my + ey > 0) & (my - ey < cam.height)
        extents = torch.stack([ex, ey], dim=-1) * ok[:, None]
    return means2d, conics, z, extents


class _NativeRaster(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, background, depths, extents, width, height, stats):
        from worker.gaussians import _ext

        ext = _ext.load()
        image, final_t, last, offsets, ids, times, masks, records = ext.rasterize_forward(
            means2d.detach(), conics.detach(), colors.detach(), opacities.detach(), depths.detach(), extents,
            background.detach(), width, height)
        ctx.save_for_backward(records, background, offsets, ids, masks, final_t, last)
        ctx.size = (width, height)
        ctx.stats = stats
        if stats is not None:
            stats["pairs"] = int(ids.numel())
            stats["bin_s"], stats["raster_s"] = (float(x) for x in times)
        return image

    @staticmethod
    def backward(ctx, grad_image):
        from worker.gaussians import _ext

        records, background, offsets, ids, masks, final_t, last = ctx.saved_tensors
        w, h = ctx.size
        t0 = time.perf_counter()
        g_m, g_c, g_col, g_o, g_bg = _ext.load().rasterize_backward(
            records, background.detach(), offsets, ids, masks, final_t, last, grad_image, w, h)
        if ctx.stats is not None:
            ctx.stats["raster_bwd_s"] = time.perf_counter() - t0
        return g_m, g_c, g_col, g_o, g_bg, None, None, None, None, None


class _FusedRender(torch.autograd.Function):
    """cpu backend: native projection + SH, native rasterizer, native backward of both."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, sh0, shN, background, cam, sh_degree, stats, tile_mask):
        from worker.gaussians import _ext

        ext = _ext.load()
        t0 = time.perf_counter()
        cam_args = (cam.viewmat.detach().contiguous(), cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height,
                    NEAR, cam.blur)
        m2, conics, colors, opac, depths, extents = ext.project_forward(
            means.detach(), quats.detach(), scales.detach(), opacities.detach(), sh0.detach(), shN.detach(),
            sh_degree, *cam_args)
        t1 = time.perf_counter()
        image, final_t, last, offsets, ids, times, masks, records = ext.rasterize_forward(
            m2, conics, colors, opac, depths, extents, background.detach(), cam.width, cam.height,
            _EMPTY_MASK if tile_mask is None else tile_mask)
        ctx.save_for_backward(means, quats, scales, opacities, sh0, shN, background, colors, opac, extents,
                              offsets, ids, masks, records, final_t, last)
        ctx.cam_args = cam_args
        ctx.sh_degree = sh_degree
        ctx.stats = stats
        stats["project_s"] = t1 - t0
        stats["pairs"] = int(ids.numel())
        stats["bin_s"], stats["raster_s"] = (float(x) for x in times)
        stats["visible"] = extents[:, 0] > 0
        return image

    @staticmethod
    def backward(ctx, grad_image):
        from worker.gaussians import _ext

        ext = _ext.load()
        (means, quats, scales, opacities, sh0, shN, background, colors, opac, extents, offsets, ids, masks,
         records, final_t, last) = ctx.saved_tensors
        cam_args = ctx.cam_args
        w, h = cam_args[5], cam_args[6]
        t0 = time.perf_counter()
        g_m, g_c, g_col, g_o, g_bg = ext.rasterize_backward(
            records, background.detach(), offsets, ids, masks, final_t, last, grad_image.contiguous(), w, h)
        t1 = time.perf_counter()
        gP, gQ, gS, gO, gS0, gSN = ext.project_backward(
            means.detach(), quats.detach(), scales.detach(), opacities.detach(), sh0.detach(), shN.detach(),
            ctx.sh_degree, *cam_args, colors, opac, extents, g_m, g_c, g_col, g_o)
        st = ctx.stats
        st["raster_bwd_s"] = t1 - t0
        st["project_bwd_s"] = time.perf_counter() - t1
        st["means2d_grad"] = g_m
        return gP, gQ, gS, gO, gS0, gSN, g_bg, None, None, None, None


NEAR = 0.01
TILE = 16  # the native rasterizer's tile side (csrc/raster.cpp)
_EMPTY_MASK = torch.empty(0, dtype=torch.uint8)


def tile_grid(width: int, height: int) -> tuple[int, int]:
    """(tiles_y, tiles_x) of a view: the shape of a tile mask."""
    return (height + TILE - 1) // TILE, (width + TILE - 1) // TILE


def rasterize(means2d, conics, colors, opacities, depths, extents, background, width: int, height: int,
              backend: str = "cpu", stats: dict | None = None) -> torch.Tensor:
    """Projected gaussians → H×W×3 image (differentiable in means2d, conics, colors, opacities, background)."""
    if backend == "torch":
        return _torch_impl.rasterize(means2d, conics, colors, opacities, depths, extents, background, width,
                                     height)
    if backend == "cpu":
        return _NativeRaster.apply(means2d, conics, colors, opacities, background, depths, extents, width,
                                   height, stats)
    raise ValueError(f"rasterize: unknown backend {backend}")


def view_colors(params: dict[str, torch.Tensor], cam: CamT, sh_degree: int) -> torch.Tensor:
    """Per-gaussian RGB seen from `cam` (SH up to sh_degree, +0.5 offset, clamped at 0) [N,3]."""
    if sh_degree > 0:
        sh = torch.cat([params["sh0"], params["shN"][:, : (sh_degree + 1) ** 2 - 1]], dim=1)
        dirs = params["means"].detach() - cam.campos[None]
        colors = eval_sh(sh_degree, sh, dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-9))
    else:
        colors = SH_C0 * params["sh0"][:, 0]
    return (colors + 0.5).clamp_min(0.0)


def render(params: dict[str, torch.Tensor], cam: CamT, backend: str, background: torch.Tensor,
           sh_degree: int, timer: Any = None, tile_mask: torch.Tensor | None = None
           ) -> tuple[torch.Tensor, dict[str, Any]]:
    """Render the model `params` (means, log scales, quats, opacity logits, sh0 [N,1,3], shN [N,K,3]).

    tile_mask (bool or uint8 [tiles_y, tiles_x] of 16×16 tiles, see tile_grid): only the tiles set are
    rendered; the rest of the image is the background, with no gradient. The cpu backend skips their
    gaussian-tile pairs in both passes (what a step saves); the others render everything and then mask.
    """
    if backend == "cuda":
        image, info = _render_gsplat(params, cam, background, sh_degree)
        return _mask_tiles(image, tile_mask, background), info
    tm = timer or _NullTimer()
    if backend == "cpu":
        stats: dict[str, Any] = {}
        mask = None if tile_mask is None else tile_mask.to(device="cpu", dtype=torch.uint8).contiguous().view(-1)
        with tm("render_fwd"):
            image = _FusedRender.apply(params["means"], params["quats"], params["scales"], params["opacities"],
                                       params["sh0"], params["shN"], background, cam, sh_degree, stats, mask)
        return image, {"visible": stats["visible"], "means2d": None, "stats": stats}
    with tm("project"):
        opac = torch.sigmoid(params["opacities"])
        scales = torch.exp(params["scales"])
        means2d, conics, depths, extents = project(params["means"], params["quats"], scales, opac, cam,
                                                   near=NEAR, blur=cam.blur)
        visible = (extents[:, 0] > 0)
        colors = view_colors(params, cam, sh_degree)
    if means2d.requires_grad:
        means2d.retain_grad()
    stats = {}
    with tm("raster_fwd"):
        image = rasterize(means2d, conics, colors, opac, depths, extents, background, cam.width, cam.height,
                          backend, stats)
    return _mask_tiles(image, tile_mask, background), {"visible": visible, "means2d": means2d, "stats": stats}


def tile_pixels(tile_map: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """A per-tile map [tiles_y, tiles_x] as a per-pixel one [height, width]."""
    return tile_map.repeat_interleave(TILE, 0).repeat_interleave(TILE, 1)[:height, :width]


def _mask_tiles(image: torch.Tensor, tile_mask: torch.Tensor | None, background: torch.Tensor) -> torch.Tensor:
    if tile_mask is None:
        return image
    on = tile_pixels(tile_mask.to(image.device).bool(), image.shape[1], image.shape[0])
    return torch.where(on[..., None], image, background.to(image)[None, None].expand_as(image))


def _render_gsplat(params, cam: CamT, background, sh_degree):
    try:
        import gsplat
    except ImportError as e:  # pragma: no cover - exercised only on GPU machines
        raise RuntimeError("the cuda backend needs gsplat (pip install 'photofield[gpu]')") from e
    dev = params["means"].device
    K = torch.tensor([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]], dtype=torch.float32, device=dev)
    sh = torch.cat([params["sh0"], params["shN"]], dim=1)
    colors, alphas, meta = gsplat.rasterization(
        params["means"], params["quats"], torch.exp(params["scales"]), torch.sigmoid(params["opacities"]), sh,
        cam.viewmat.to(dev)[None], K[None], cam.width, cam.height, sh_degree=sh_degree, eps2d=cam.blur,
        backgrounds=background.to(dev)[None], packed=False)
    means2d = meta["means2d"]
    if means2d.requires_grad:
        means2d.retain_grad()
    visible = (meta["radii"][0] > 0)
    if visible.dim() > 1:
        visible = visible.all(-1)
    return colors[0], {"visible": visible, "means2d": means2d, "stats": {"gsplat_meta": meta}}


class _NullTimer:
    def __call__(self, name: str):
        return _Null()


class _Null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def focal_to_fov(focal: float, pixels: int) -> float:
    return 2 * math.atan(pixels / (2 * focal))


class _FusedLoss(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pred, gt, ssim_weight):
        from worker.gaussians import _ext

        loss, grad, l1, ss = _ext.load().l1_ssim_loss(pred.detach(), gt, float(ssim_weight))
        ctx.save_for_backward(grad)
        return loss

    @staticmethod
    def backward(ctx, g):
        (grad,) = ctx.saved_tensors
        return grad * g, None, None


def l1_ssim_loss(pred: torch.Tensor, gt: torch.Tensor, ssim_weight: float, backend: str = "cpu") -> torch.Tensor:
    """(1-w)·L1 + w·(1-SSIM), SSIM as worker.evaluate.ssim_map; native on the cpu backend."""
    if backend == "cpu":
        return _FusedLoss.apply(pred, gt, ssim_weight)
    from worker.evaluate import ssim_map

    l1 = (pred - gt).abs().mean()
    if ssim_weight <= 0:
        return l1
    return (1 - ssim_weight) * l1 + ssim_weight * (1 - ssim_map(pred, gt).mean())
