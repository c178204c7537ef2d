"""A fast preview renderer for sparse point clouds (SfM jobs have no trained field to render)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from worker.scene import Camera, Scene


class PointRenderer:
    def __init__(self, points: np.ndarray, colors: np.ndarray, background: float = 0.12, radius: int = 1):
        self.points = np.asarray(points, np.float32)
        self.colors = np.asarray(colors, np.float32) / 255.0
        self.background, self.radius = background, radius

    @classmethod
    def from_job(cls, job_dir: Path) -> PointRenderer:
        scene = Scene.load(job_dir / "scene")
        return cls(scene.points, scene.colors)

    def render(self, cam: Camera) -> np.ndarray:
        h, w = cam.height, cam.width
        img = np.full((h, w, 3), self.background, np.float32)
        if not len(self.points):
            return img
        w2c = np.linalg.inv(cam.c2w_np)
        pc = self.points @ w2c[:3, :3].T.astype(np.float32) + w2c[:3, 3].astype(np.float32)
        z = pc[:, 2]
        keep = z > 1e-3
        pc, z, col = pc[keep], z[keep], self.colors[keep]
        u = (cam.fx * pc[:, 0] / z + cam.cx).astype(np.int64)
        v = (cam.fy * pc[:, 1] / z + cam.cy).astype(np.int64)
        order = np.argsort(-z)  # far first, near points overwrite
        u, v, col = u[order], v[order], col[order]
        r = self.radius
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                uu, vv = u + dx, v + dy
                ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
                img[vv[ok], uu[ok]] = col[ok]
        return img
