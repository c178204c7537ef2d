"""The trained model (field + occupancy grid + render settings), its checkpoint, and the scene's sizing."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from worker.nerf.config import NerfConfig, config_from_dict
from worker.nerf.field import NerfField
from worker.nerf.render import OccupancyGrid, camera_rays, render_image, render_rays_infer
from worker.nerf.space import Space, fit_radius
from worker.scene import Camera, Scene
from worker.training import save_atomic

CKPT = "ckpt.pt"


def scene_space(scene: Scene, scene_model: str = "auto") -> Space:
    """bounded (the cube of half side scene.radius) for sets with a clean background (synthetic, RGBA) or when
    asked; contracted beyond a cube fitted to the cameras and points otherwise (real photos: what lies beyond
    the cameras' region is background to model, not to crop)."""
    kind = scene_model
    if kind == "auto":
        kind = "bounded" if scene.background is not None else "contracted"
    if kind == "bounded":
        return Space("bounded", float(scene.radius))
    centres = np.stack([c.c2w_np[:3, 3] for c in scene.cameras]) if scene.cameras else np.zeros((0, 3))
    return Space("contracted", fit_radius(centres, np.asarray(scene.points).reshape(-1, 3)))


def footprint_resolution(scene: Scene, bound: float) -> int:
    """Grid resolution at which one cell of a cube of half side `bound` covers about one pixel at the object."""
    cams = scene.train or scene.cameras
    dists = [max(1e-3, float(np.linalg.norm(c.c2w_np[:3, 3]))) for c in cams]
    fx = [c.fx for c in cams]
    pix = float(np.median(dists)) / float(np.median(fx))  # world units per pixel at the centre
    return int(math.ceil(2 * bound / pix))


def finest_resolution(cfg: NerfConfig, scene: Scene, bound: float) -> int:
    """The hash grid's finest resolution: max_resolution, or resolution_factor × the footprint resolution."""
    f = cfg.field
    return f.max_resolution or int(max(64, min(4096, f.resolution_factor * footprint_resolution(scene, bound))))


def fixed_background(scene: Scene) -> tuple[float, float, float] | None:
    """A synthetic set's background colour (None: a real capture, whose background is learned)."""
    if scene.background is None:
        return None
    return (0.0, 0.0, 0.0) if scene.background == "black" else (1.0, 1.0, 1.0)


class Model:
    """Field + occupancy grid + render settings; what checkpoints hold and renderers load."""

    def __init__(self, cfg: NerfConfig, space: Space, max_res: int, device: str,
                 bg: tuple[float, float, float] | None):
        self.cfg = cfg
        self.space = space
        self.bound = space.scale  # half side of grid space's linear part, in scene units
        self.max_res = max_res
        self.device = device
        f = cfg.field
        self.field = NerfField(f.n_levels, f.log2_hashmap_size, f.base_resolution, max_res, f.hidden,
                               seed=cfg.seed, color_layers=f.color_layers).to(device)
        sp = cfg.sampling
        self.dt = 2 * math.sqrt(3) * self.bound / sp.steps_per_diagonal
        self.cone = sp.cone_angle if sp.cone_angle >= 0 else (1 / 256 if space.kind == "contracted" else 0.0)
        self.grid = OccupancyGrid(sp.occupancy_resolution, space, 0.01 / self.dt, device)
        self._baked: tuple[int, OccupancyGrid] | None = None
        # synthetic sets: a fixed background; real captures: a learned constant background colour
        self.bg_logit = None if bg is not None else torch.nn.Parameter(torch.zeros(3, device=device))
        self._bg = torch.tensor(bg if bg is not None else (0.5, 0.5, 0.5), dtype=torch.float32, device=device)

    @property
    def bg(self) -> torch.Tensor:
        return torch.sigmoid(self.bg_logit) if self.bg_logit is not None else self._bg

    def density01(self, x01: torch.Tensor) -> torch.Tensor:
        return self.field.density_only(x01)

    def render_grid(self) -> OccupancyGrid:
        """The grid rendering marches: the training grid's occupied cells refined to
        render_occupancy_resolution from the field's density, baked again after the training grid changed."""
        F = self.cfg.sampling.render_occupancy_resolution
        if not F or F <= self.grid.G:
            return self.grid
        if self._baked is None or self._baked[0] != self.grid.version:
            F = F // self.grid.G * self.grid.G
            self._baked = (self.grid.version, self.grid.baked(self.density01, F))
        return self._baked[1]

    def _infer_args(self) -> dict[str, Any]:
        sp = self.cfg.sampling
        return {"t_thresh": sp.render_min_transmittance, "cone": self.cone, "min_weight": sp.render_min_weight}

    def render(self, cam: Camera) -> np.ndarray:
        with torch.no_grad():
            return render_image(self.field, cam, self.render_grid(), self.dt, self.bg.detach(), self.device,
                                **self._infer_args())

    def render_pixels(self, cam: Camera, pix: torch.Tensor | None) -> np.ndarray:
        """Colours [P,3] of the pixel indices pix (row-major; None = all)."""
        if pix is None:
            return self.render(cam).reshape(-1, 3)
        with torch.no_grad():
            o, d = camera_rays(cam, self.device, pix.to(self.device))
            rgb, _ = render_rays_infer(self.field, o, d, self.render_grid(), self.dt, self.bg.detach(),
                                       **self._infer_args())
        return rgb.clamp(0, 1).cpu().numpy().astype(np.float32)

    def optimizer(self) -> torch.optim.Adam:
        """Adam over the hash table (no weight decay) and the MLPs and learned background (a little)."""
        table_params = [self.field.table]
        mlp_params = [p for n, p in self.field.named_parameters() if n != "table"]
        if self.bg_logit is not None:
            mlp_params.append(self.bg_logit)
        return torch.optim.Adam([{"params": table_params, "weight_decay": 0.0},
                                 {"params": mlp_params, "weight_decay": 1e-6}],
                                lr=self.cfg.optim.lr, betas=(0.9, 0.99), eps=1e-15,
                                fused=self.device in ("cpu", "cuda"))

    def load_state(self, ck: dict[str, Any]) -> None:
        """The field, grid and learned background of a checkpoint."""
        self.field.load_state_dict(ck["field"])
        self.grid.load_state_dict(ck["grid"])
        if self.bg_logit is not None and ck.get("bg_logit") is not None:
            with torch.no_grad():
                self.bg_logit.copy_(ck["bg_logit"])


def save_checkpoint(path: Path, model: Model, opt, state: dict[str, Any]) -> None:
    """The model, the optimiser and the loop's state (step, clocks, curve, RNG), written atomically."""
    save_atomic(path, {
        "config": dataclasses.asdict(model.cfg), "bound": model.bound, "space": model.space.state(),
        "max_res": model.max_res,
        "bg": model.bg.tolist(), "bg_logit": None if model.bg_logit is None else model.bg_logit.detach().cpu(),
        "field": model.field.state_dict(), "grid": model.grid.state_dict(),
        "optimizer": opt.state_dict() if opt is not None else None, "state": state})


def load_model(out_dir: Path, device: str = "cpu") -> tuple[Model, dict]:
    """The model of out_dir's checkpoint, and the checkpoint."""
    ck = torch.load(Path(out_dir) / "model" / CKPT, map_location=device, weights_only=False)
    space = Space(**ck["space"]) if "space" in ck else Space("bounded", float(ck["bound"]))
    model = Model(config_from_dict(ck["config"]), space, ck["max_res"], device, tuple(ck["bg"]))
    model.load_state(ck)
    return model, ck
