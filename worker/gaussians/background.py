"""A far background of its own for photos: gaussians on a sphere well beyond the cameras, each coloured by
the pixel of a training photo whose ray meets the sphere there. Without it, what lies far away (sky, the
walls of a room) is explained by floaters just in front of the cameras, which look right only from the
views they were fit to."""

from __future__ import annotations

import numpy as np

from worker.scene import Scene, load_image


def sphere_radius(scene: Scene, factor: float) -> float:
    """`factor` × the farthest training camera's distance from the scene's centre (the origin)."""
    cs = np.stack([c.c2w_np[:3, 3] for c in scene.train or scene.cameras])
    return float(factor * max(np.linalg.norm(cs, axis=1).max(), 1e-6))


def sphere_points(scene: Scene, k: int, factor: float, rng: np.random.Generator, long_side: int = 96
                  ) -> tuple[np.ndarray, np.ndarray]:
    """`k` points (float32 xyz) on the background sphere and their colours (uint8 RGB), from random pixels of
    the training views (decoded at `long_side` px: a far background needs no detail to start from)."""
    cams = scene.train or scene.cameras
    r = sphere_radius(scene, factor)
    per = int(np.ceil(k / len(cams)))
    pts, cols = [], []
    for cam in cams:
        f = min(1.0, long_side / max(cam.width, cam.height))
        c = cam.scaled(f) if f < 1.0 else cam
        img = load_image(cam, scene.background, (c.width, c.height))
        u = rng.uniform(0, c.width, per)
        v = rng.uniform(0, c.height, per)
        d_cam = np.stack([(u - c.cx) / c.fx, (v - c.cy) / c.fy, np.ones(per)], axis=1)
        m = c.c2w_np
        d = d_cam @ m[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = m[:3, 3]
        # o + t·d on |x| = r, t > 0 (o lies inside the sphere)
        b = d @ o
        t = -b + np.sqrt(np.maximum(b * b - (o @ o - r * r), 0.0))
        pts.append(o + t[:, None] * d)
        cols.append(img[v.astype(int).clip(0, c.height - 1), u.astype(int).clip(0, c.width - 1)])
    p = np.concatenate(pts)[:k].astype(np.float32)
    col = (np.concatenate(cols)[:k] * 255 + 0.5).clip(0, 255).astype(np.uint8)
    return p, col
