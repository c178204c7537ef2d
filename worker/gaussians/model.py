"""The gaussians as parameters: where they start, the optimizer whose state follows densification, and the
arrays the exports write."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from worker.gaussians.config import GaussiansConfig
from worker.scene import Scene

PARAM_NAMES = ("means", "scales", "quats", "opacities", "sh0", "shN")
SH_C0 = 0.28209479177387814


def knn_scale(points: np.ndarray) -> np.ndarray:
    """Each point's RMS distance to its three nearest neighbours: a gaussian's initial size."""
    from scipy.spatial import cKDTree

    if len(points) < 4:
        return np.full(len(points), 0.01, np.float32)
    d, _ = cKDTree(points).query(points, k=4)
    return np.sqrt(np.mean(d[:, 1:] ** 2, axis=1)).clip(1e-4, None).astype(np.float32)


def random_points_in_frustums(scene: Scene, n: int, rng: np.random.Generator, extent: float = 1.0) -> np.ndarray:
    """Uniform points in the scene's bounds (× extent), kept when at least two training cameras see them."""
    cams = scene.train or scene.cameras
    r = float(scene.radius) * extent
    out: list[np.ndarray] = []
    have = 0
    for _ in range(50):
        p = rng.uniform(-r, r, size=(max(n, 1000) * 2, 3))
        seen = np.zeros(len(p), np.int32)
        for c in cams[:: max(1, len(cams) // 32)]:
            w2c = np.linalg.inv(c.c2w_np)
            pc = p @ w2c[:3, :3].T + w2c[:3, 3]
            z = pc[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = c.fx * pc[:, 0] / z + c.cx
                v = c.fy * pc[:, 1] / z + c.cy
            seen += (z > 0.05) & (u >= 0) & (u < c.width) & (v >= 0) & (v < c.height)
        keep = p[seen >= min(2, len(cams))]
        out.append(keep)
        have += len(keep)
        if have >= n:
            break
    pts = np.concatenate(out)[:n] if out else np.zeros((0, 3))
    if len(pts) == 0:
        pts = rng.uniform(-r, r, size=(n, 3))
    return pts.astype(np.float32)


def init_params(scene: Scene, cfg: GaussiansConfig, rng: np.random.Generator,
                points: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, torch.Tensor]:
    """Gaussians at `points` (xyz, uint8 colours), else at the scene's points, else random in the frustums
    (grey ± noise: fog that starts neutral)."""
    if points is None and len(scene.points) >= 100:
        points = (scene.points, scene.colors)
    if points is not None:
        pts = np.asarray(points[0], np.float32)
        cols = np.asarray(points[1], np.float32) / 255.0 if len(points[1]) == len(pts) else \
            np.full((len(pts), 3), 0.5, np.float32)
    else:
        pts = random_points_in_frustums(scene, cfg.init.init_random, rng, cfg.init.init_extent)
        cols = np.full((len(pts), 3), 0.5, np.float32) + rng.normal(0, 0.05, size=(len(pts), 3)).astype(np.float32)
    n = len(pts)
    scale = knn_scale(pts)
    k = (cfg.model.sh_degree + 1) ** 2 - 1
    quats = np.zeros((n, 4), np.float32)
    quats[:, 0] = 1
    o = cfg.init.init_opacity
    params = {
        "means": torch.from_numpy(pts.copy()),
        "scales": torch.from_numpy(np.log(np.repeat(scale[:, None], 3, axis=1))),
        "quats": torch.from_numpy(quats),
        "opacities": torch.full((n,), math.log(o / (1 - o))),
        "sh0": torch.from_numpy(((cols - 0.5) / SH_C0)[:, None, :].astype(np.float32)),
        "shN": torch.zeros((n, k, 3)),
    }
    return {k_: v.contiguous().requires_grad_(True) for k_, v in params.items()}


class Adam:
    """Adam over the parameter dict; its moments follow densification (rows kept, fresh rows appended)."""

    def __init__(self, params: dict[str, torch.Tensor], lrs: dict[str, float], eps: float = 1e-15,
                 native: bool = False):
        self.native = native
        self.params = params
        self.lrs = dict(lrs)
        self.eps = eps
        self.b1, self.b2 = 0.9, 0.999
        self.t = 0
        self.m = {k: torch.zeros_like(v) for k, v in params.items()}
        self.v = {k: torch.zeros_like(v) for k, v in params.items()}

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        bc1 = 1 - self.b1 ** self.t
        bc2 = 1 - self.b2 ** self.t
        ext = None
        if self.native:
            from worker.gaussians import _ext

            ext = _ext.load()
        for k, p in self.params.items():
            g = p.grad
            if g is None:
                continue
            if ext is not None and p.device.type == "cpu":
                ext.adam_step(p.data, g.contiguous(), self.m[k], self.v[k], self.lrs[k], self.b1, self.b2,
                              self.eps, self.t)
                p.grad = None
                continue
            m, v = self.m[k], self.v[k]
            m.mul_(self.b1).add_(g, alpha=1 - self.b1)
            v.mul_(self.b2).addcmul_(g, g, value=1 - self.b2)
            denom = (v / bc2).sqrt_().add_(self.eps)
            p.addcdiv_(m, denom, value=-self.lrs[k] / bc1)
            p.grad = None

    def replace(self, params: dict[str, torch.Tensor], keep: torch.Tensor | None, n_new: int = 0) -> None:
        """New param dict: rows `keep` of the old ones (None = all), then n_new fresh rows (zero moments)."""
        for k in params:
            m, v = self.m[k], self.v[k]
            if keep is not None:
                m, v = m[keep], v[keep]
            if n_new:
                z = torch.zeros((n_new,) + m.shape[1:], dtype=m.dtype)
                m, v = torch.cat([m, z]), torch.cat([v, z])
            self.m[k], self.v[k] = m.contiguous(), v.contiguous()
        self.params = params

    def state_dict(self) -> dict[str, Any]:
        return {"t": self.t, "m": self.m, "v": self.v, "lrs": self.lrs}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.t, self.m, self.v, self.lrs = sd["t"], sd["m"], sd["v"], dict(sd["lrs"])


def model_arrays(params: dict[str, torch.Tensor], sh_rows: int | None = None) -> dict[str, Any]:
    """The exported arrays; sh_rows (sparse SH): only the first sh_rows gaussians carry bands above 0."""
    g: dict[str, Any] = {k: params[k].detach().cpu().numpy().astype(np.float32) for k in PARAM_NAMES}
    if sh_rows is not None:
        g["sh_rows"] = int(sh_rows)
    return g
