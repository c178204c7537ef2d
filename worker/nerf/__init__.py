"""NeRF method: Instant-NGP-style hash grid + tiny MLPs, occupancy grid for empty-space skipping,
native CPU kernels (worker/nerf/csrc) with torch references; ONNX and mesh exports.

Surface (worker/methods.py): PRESETS, OPTIONS, NerfConfig, train(scene, out_dir, preset, options, ctx),
open_renderer(out_dir, device).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from worker.context import StageContext
from worker.errors import PipelineError
from worker.scene import Camera, Scene


@dataclass
class NerfConfig:
    preset: str = "balanced"
    seed: int = 0
    # budget
    max_seconds: float = 570.0  # training wall seconds (held-out evals and checkpoints not counted)
    max_steps: int = 0  # 0: no step cap
    early_stop_patience: int = 0  # held-out evals without a gain of early_stop_min_delta before stopping; 0 off
    early_stop_min_delta: float = 0.05
    # field
    n_levels: int = 16
    log2_hashmap_size: int = 19
    base_resolution: int = 16
    max_resolution: int = 0  # 0: resolution_factor × the pixel footprint resolution of the scene cube
    resolution_factor: float = 2.0
    hidden: int = 64
    color_layers: int = 2  # hidden layers of the colour MLP (1 or 2)
    # sampling
    occupancy_resolution: int = 128
    occupancy_update_every: int = 16
    occupancy_samples: int = 1 << 18
    steps_per_diagonal: int = 1024
    samples_per_step: int = 1 << 17
    max_rays_per_step: int = 1 << 16
    # optimisation
    lr: float = 1e-2
    lr_final_factor: float = 0.05
    warmup_steps: int = 0
    random_background: bool = True  # synthetic RGBA sets: train on random backgrounds
    train_scale: float = 1.0
    max_train_images: int = 0
    # evaluation / checkpoints
    eval_every_seconds: float = 60.0
    eval_views: int = 4
    # where the early-stop views come from: "test" (a subset of the test views) or "train" (~10 % of the
    # training views, at most eval_views, held out of training: worker/scene.py hold_out_validation)
    eval_from: str = "test"
    eval_scale: float = 1.0
    # pixels of each held-out view the curve and early stop render (a fixed random subset; 0 = all): the
    # estimate of the view's PSNR at full resolution for a fraction of its rays
    eval_pixels: int = 1 << 14
    eval_max_views: int = 0  # 0: all test views in the final evaluation
    checkpoint_every_seconds: float = 60.0
    min_psnr: float = 0.0
    # exports
    export_onnx: bool = True
    onnx_render_check: bool = True
    export_mesh: bool = True
    mesh_resolution: int = 256
    mesh_threshold: float = 10.0
    mesh_faces: int = 300_000
    mesh_obj: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


PRESETS: dict[str, NerfConfig] = {
    "preview": NerfConfig(preset="preview", max_seconds=100.0, log2_hashmap_size=17, resolution_factor=1.0,
                          occupancy_resolution=64, steps_per_diagonal=512, samples_per_step=1 << 15, color_layers=1,
                          eval_every_seconds=25.0, mesh_resolution=192, mesh_faces=100_000, min_psnr=20.0),
    "balanced": NerfConfig(preset="balanced", max_seconds=570.0, log2_hashmap_size=19, resolution_factor=2.0,
                           occupancy_resolution=128, samples_per_step=1 << 16, eval_every_seconds=60.0,
                           min_psnr=24.0),
    "quality": NerfConfig(preset="quality", max_seconds=1800.0, log2_hashmap_size=19, resolution_factor=2.0,
                          occupancy_resolution=128, samples_per_step=1 << 18, eval_every_seconds=120.0,
                          early_stop_patience=4, eval_from="train", mesh_resolution=384, mesh_faces=500_000,
                          min_psnr=25.0),
    # sized from the scene (auto_config), stops at a plateau; the cap is under half of quality's
    "auto": NerfConfig(preset="auto", max_seconds=840.0, early_stop_patience=3, eval_every_seconds=60.0,
                       eval_from="train", min_psnr=24.0),
}

_HELP = {
    "max_seconds": "training time budget in seconds (held-out evaluations are not counted)",
    "max_steps": "stop after this many steps (0: no cap)",
    "early_stop_patience": "stop when held-out PSNR did not improve over this many evaluations (0: off)",
    "early_stop_min_delta": "PSNR gain in dB that counts as an improvement for early stopping",
    "n_levels": "hash-grid levels",
    "log2_hashmap_size": "log2 of the hash table rows per level",
    "base_resolution": "coarsest grid resolution",
    "max_resolution": "finest grid resolution (0: sized from the scene extent and the image resolution)",
    "resolution_factor": "finest resolution as a multiple of the pixel footprint resolution",
    "hidden": "MLP width",
    "color_layers": "hidden layers of the colour MLP",
    "occupancy_resolution": "occupancy grid cells per side (empty-space skipping)",
    "occupancy_update_every": "steps between occupancy grid updates",
    "steps_per_diagonal": "ray-marching steps across the scene cube's diagonal",
    "samples_per_step": "target field samples per training step (the ray count adapts)",
    "lr": "Adam learning rate",
    "train_scale": "training image scale (1: full resolution)",
    "random_background": "train RGBA sets on random background colours (keeps empty space transparent)",
    "eval_every_seconds": "training seconds between held-out evaluations (PSNR curve)",
    "eval_max_views": "test views in the final evaluation (0: all)",
    "checkpoint_every_seconds": "training seconds between checkpoints (a job resumes from the last one)",
    "export_onnx": "export exports/field.onnx (checked with onnxruntime)",
    "onnx_render_check": "also render a held-out view through onnxruntime and compare it with torch's",
    "export_mesh": "export exports/mesh.glb and mesh.ply",
    "mesh_resolution": "marching-cubes grid resolution",
    "mesh_threshold": "density level of the mesh surface (normalised scene units)",
    "mesh_faces": "face budget of the mesh after decimation",
    "mesh_obj": "also write exports/mesh.obj",
    "seed": "random seed",
}
_RANGES = {
    "max_seconds": (1, 86400), "max_steps": (0, 10_000_000), "early_stop_patience": (0, 100),
    "early_stop_min_delta": (0.0, 5.0), "n_levels": (1, 24), "log2_hashmap_size": (10, 24),
    "base_resolution": (2, 128), "max_resolution": (0, 8192), "resolution_factor": (0.25, 8.0),
    "hidden": (16, 256), "color_layers": (1, 2), "occupancy_resolution": (16, 256), "occupancy_update_every": (1, 1000),
    "steps_per_diagonal": (64, 4096), "samples_per_step": (1024, 1 << 22), "lr": (1e-5, 1.0),
    "train_scale": (0.05, 1.0), "eval_every_seconds": (1, 3600), "checkpoint_every_seconds": (0, 1e7), "eval_max_views": (0, 100_000),
    "mesh_resolution": (32, 1024), "mesh_threshold": (0.0, 1e4), "mesh_faces": (100, 10_000_000),
    "seed": (0, 2**31 - 1),
}


def _options() -> list[dict[str, Any]]:
    base = NerfConfig()
    out = []
    for f in fields(NerfConfig):
        if f.name not in _HELP:
            continue
        default = getattr(base, f.name)
        typ = {bool: "bool", int: "int", float: "float", str: "string"}[type(default)]
        lo, hi = _RANGES.get(f.name, (None, None))
        out.append({"name": f.name, "type": typ, "default": default, "min": lo, "max": hi, "choices": None,
                    "help": _HELP[f.name]})
    return out


OPTIONS: list[dict[str, Any]] = _options()


def auto_config(scene: Scene, base: NerfConfig) -> NerfConfig:
    """Size the model from the scene: hash-table size from the training pixel count (an entry per ~128
    training pixels, 2^15..2^18; lego's 100 views of 400×400 get 2^17, a quarter of balanced's table),
    occupancy resolution from the image resolution. Not yet measured against the fixed presets."""
    cams = scene.train or scene.cameras
    pixels = sum(c.width * c.height for c in cams)
    log2 = int(min(18, max(15, math.ceil(math.log2(max(1, pixels) / 128)))))
    mean_res = float(np.mean([max(c.width, c.height) for c in cams])) if cams else 400
    occ = 128 if mean_res >= 300 else 64
    return dataclasses.replace(base, log2_hashmap_size=log2, occupancy_resolution=occ)


def make_config(preset: str, options: dict[str, Any] | None, scene: Scene | None = None) -> NerfConfig:
    if preset not in PRESETS:
        raise KeyError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    cfg = PRESETS[preset]
    if preset == "auto" and scene is not None:
        cfg = auto_config(scene, cfg)
    opts = dict(options or {})
    known = {f.name: f for f in fields(NerfConfig)}
    kw: dict[str, Any] = {}
    extra: dict[str, Any] = {}
    for k, v in opts.items():
        if k not in known or k in ("extra", "preset"):
            extra[k] = v
            continue
        default = getattr(cfg, k)
        try:
            v = type(default)(v) if not isinstance(default, bool) else (v if isinstance(v, bool) else
                                                                           str(v).lower() in ("1", "true", "yes"))
        except (TypeError, ValueError) as e:
            raise ValueError(f"option {k}: {v!r} is not a {type(default).__name__}") from e
        lo, hi = _RANGES.get(k, (None, None))
        if lo is not None and not (lo <= v <= hi):
            raise ValueError(f"option {k}={v} outside [{lo}, {hi}]")
        kw[k] = v
    cfg = dataclasses.replace(cfg, **kw)
    if cfg.eval_from not in ("test", "train"):
        raise ValueError("eval_from must be test or train")
    if extra:
        cfg = dataclasses.replace(cfg, extra=extra)
    return cfg


def train(scene: Scene, out_dir: Path, preset: str = "balanced", options: dict[str, Any] | None = None,
          ctx: StageContext | None = None) -> dict[str, Any]:
    from worker.nerf import trainer as tr

    ctx = ctx or StageContext(out_dir=Path(out_dir))
    cfg = make_config(preset, options, scene)
    # unbounded captures get a larger cube (scene.radius 3 in normalise), not a contraction: what lies
    # beyond it is not modelled (docs/architecture.md, "Model size")
    return tr.train(scene, Path(out_dir), cfg, ctx)


class Renderer:
    """Renders views from the latest checkpoint (reloaded when the file changes: live streaming)."""

    def __init__(self, out_dir: Path, device: str = "cpu"):
        self.out_dir = Path(out_dir)
        self.device = device
        self._mtime = None
        self.model = None
        self.reload()

    def reload(self) -> bool:
        from worker.nerf.trainer import CKPT, load_model

        p = self.out_dir / "model" / CKPT
        if not p.exists():
            raise PipelineError("INTERNAL", f"no checkpoint under {self.out_dir / 'model'}")
        m = p.stat().st_mtime_ns
        if m == self._mtime:
            return False
        self.model, ck = load_model(self.out_dir, self.device)
        self.step = int(ck["state"]["step"])
        self._mtime = m
        return True

    def render(self, cam: Camera) -> np.ndarray:
        try:
            self.reload()
        except Exception:
            pass
        return self.model.render(cam)


def open_renderer(out_dir: Path, device: str = "cpu") -> Renderer:
    from worker.context import pick_device

    return Renderer(Path(out_dir), pick_device(device))
