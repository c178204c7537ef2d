"""A mesh for gaussians jobs: render depth and colour of the training views from the gaussians, fuse them
into a truncated signed distance volume (TSDF, Curless & Levoy), take its zero level with marching cubes
(worker.mesh), and write it in the input frame like the NeRF mesh.

Depth comes from the same rasterizer as the images: per-gaussian "colours" (camera depth, 1, 0) composite
to (Σ w·z, Σ w, 0), so depth = Σ w·z / Σ w where the accumulated opacity Σ w is high enough to trust.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from worker.gaussians.backends import CamT, project, rasterize, view_colors
from worker.scene import Camera


@dataclass
class TsdfConfig:
    resolution: int = 192  # voxels along the longest side of the volume
    views: int = 48  # training views fused (evenly spread)
    view_size: int = 256  # longest side of the depth renders (pixels)
    truncation_voxels: float = 4.0  # truncation distance in voxels
    min_alpha: float = 0.7  # accumulated opacity below which a pixel's depth is not used
    max_faces: int = 300_000


def render_depth(params: dict[str, torch.Tensor], cam: Camera, backend: str = "cpu",
                 sh_degree: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth [H,W], accumulated opacity [H,W], rgb [H,W,3]) of one view, in the normalised frame."""
    ct = CamT.from_camera(cam)
    with torch.no_grad():
        opac = torch.sigmoid(params["opacities"])
        means2d, conics, depths, extents = project(params["means"], params["quats"], torch.exp(params["scales"]),
                                                   opac, ct)
        zero = torch.zeros(3)
        dz = torch.stack([depths, torch.ones_like(depths), torch.zeros_like(depths)], 1).contiguous()
        acc = rasterize(means2d, conics, dz, opac, depths, extents, zero, ct.width, ct.height, backend)
        colors = view_colors(params, ct, sh_degree).clamp_max(1.0).contiguous()
        rgb = rasterize(means2d, conics, colors, opac, depths, extents, zero, ct.width, ct.height, backend)
    alpha = acc[..., 1].numpy()
    depth = acc[..., 0].numpy() / np.maximum(alpha, 1e-6)
    rgb_n = rgb.numpy() / np.maximum(alpha, 1e-6)[..., None]
    return depth, alpha, np.clip(rgb_n, 0, 1)


def fuse(params: dict[str, torch.Tensor], cams: list[Camera], lo: np.ndarray, hi: np.ndarray,
         cfg: TsdfConfig, backend: str = "cpu", sh_degree: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                              float]:
    """TSDF [X,Y,Z] (1 outside or unseen, <0 behind surfaces), weights, colours [X,Y,Z,3], voxel size."""
    size = float(np.max(hi - lo)) / cfg.resolution
    dims = np.maximum(2, np.ceil((hi - lo) / size).astype(int))
    axes = [lo[i] + (np.arange(dims[i]) + 0.5) * size for i in range(3)]
    pts = torch.from_numpy(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32))
    n = pts.shape[0]
    tsdf = torch.ones(n)
    weight = torch.zeros(n)
    color = torch.zeros(n, 3)
    trunc = cfg.truncation_voxels * size
    for cam in cams:
        depth, alpha, rgb = render_depth(params, cam, backend, sh_degree)
        w2c = torch.from_numpy(np.linalg.inv(cam.c2w_np).astype(np.float32))
        pc = pts @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[:, 2]
        front = z > 1e-3
        u = torch.round(cam.fx * pc[:, 0] / z.clamp_min(1e-3) + cam.cx - 0.5).long()
        v = torch.round(cam.fy * pc[:, 1] / z.clamp_min(1e-3) + cam.cy - 0.5).long()
        inside = front & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        idx = torch.nonzero(inside).squeeze(1)
        pix = v[idx] * cam.width + u[idx]
        d = torch.from_numpy(depth.reshape(-1))[pix]
        a = torch.from_numpy(alpha.reshape(-1))[pix]
        # rays that see the background carve free space all the way; surfaces only where opacity is high
        d = torch.where(a >= cfg.min_alpha, d, torch.full_like(d, float("inf")))
        sdf = d - z[idx]
        use = (sdf > -trunc) & (a >= cfg.min_alpha) | (a < 0.05)
        idx, sdf = idx[use], sdf[use]
        val = torch.clamp(sdf / trunc, -1.0, 1.0)
        w_old = weight[idx]
        tsdf[idx] = (tsdf[idx] * w_old + val) / (w_old + 1)
        near = sdf.abs() < trunc
        ci = idx[near]
        c_new = torch.from_numpy(rgb.reshape(-1, 3))[pix[use][near]]
        color[ci] = (color[ci] * weight[ci, None] + c_new) / (weight[ci, None] + 1)
        weight[idx] = w_old + 1
    shape = (int(dims[0]), int(dims[1]), int(dims[2]))
    return tsdf.reshape(shape).numpy(), weight.reshape(shape).numpy(), color.reshape(*shape, 3).numpy(), size


def export_tsdf_mesh(params: dict[str, torch.Tensor], train_cams: list[Camera], to_input: np.ndarray,
                     exports: Path, cfg: TsdfConfig | None = None, backend: str = "cpu",
                     sh_degree: int = 0) -> dict[str, Any]:
    """Fuse, extract, clean, colour and save exports/mesh.glb and mesh.ply; returns the mesh stats."""
    import trimesh
    from skimage import measure

    from worker.mesh import decimate, keep_large_components, save_mesh

    cfg = cfg or TsdfConfig()
    t0 = time.perf_counter()
    # the depth renders use the CPU rasterizer (also after CUDA training)
    params = {k: v.detach().cpu() for k, v in params.items()}
    backend = "cpu" if backend == "cuda" else backend
    step = max(1, len(train_cams) // cfg.views)
    cams = []
    for c in train_cams[::step][: cfg.views]:
        s = cfg.view_size / max(c.width, c.height)
        cams.append(c.scaled(s) if s < 1 else c)
    # the volume: where the opaque gaussians are, with a margin
    opac = torch.sigmoid(params["opacities"]).numpy().reshape(-1)
    means = params["means"].numpy()[opac > 0.5]
    stats: dict[str, Any] = {"method": "tsdf", "views": len(cams), "resolution": cfg.resolution}
    if len(means) < 10:
        stats.update(faces=0, vertices=0, empty=True, seconds=time.perf_counter() - t0)
        return stats
    lo, hi = np.percentile(means, 0.5, axis=0), np.percentile(means, 99.5, axis=0)
    pad = 0.05 * float(np.max(hi - lo))
    lo, hi = lo - pad, hi + pad
    tsdf, weight, color, size = fuse(params, cams, lo, hi, cfg, backend, sh_degree)
    stats["fuse_seconds"] = time.perf_counter() - t0
    stats["voxel_size"] = size
    vol = np.where(weight > 0, tsdf, 1.0)
    if not (vol.min() < 0 < vol.max()):
        stats.update(faces=0, vertices=0, empty=True, seconds=time.perf_counter() - t0)
        return stats
    verts, faces, _, _ = measure.marching_cubes(vol, level=0.0, spacing=(size, size, size))
    verts = verts + lo + 0.5 * size
    mesh = trimesh.Trimesh(verts, faces, process=True)
    if len(mesh.faces) and mesh.volume < 0:  # orient outwards
        mesh.invert()
    mesh = keep_large_components(mesh, 0.02)
    if len(mesh.vertices):
        g = (np.asarray(mesh.vertices) - lo) / size - 0.5
        gi = np.clip(np.round(g).astype(int), 0, np.array(color.shape[:3]) - 1)
        rgb = color[gi[:, 0], gi[:, 1], gi[:, 2]]
        mesh.visual.vertex_colors = np.concatenate([np.clip(rgb, 0, 1) * 255, np.full((len(rgb), 1), 255)],
                                                   1).astype(np.uint8)
    mesh = decimate(mesh, cfg.max_faces)
    mesh.apply_transform(np.asarray(to_input, np.float64))
    stats.update(faces=int(len(mesh.faces)), vertices=int(len(mesh.vertices)),
                 seconds=round(time.perf_counter() - t0, 3))
    if len(mesh.faces):
        stats["files"] = save_mesh(mesh, exports, ["glb", "ply"])
    return stats
