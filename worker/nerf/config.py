"""The NeRF method's configuration: one dataclass per concern, presets as small diffs of the balanced config,
and the job options they expose (worker/options.py reads the `option(...)` metadata)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from worker.options import apply, describe, flat, option, with_changes
from worker.scene import Scene


@dataclass(frozen=True)
class BudgetConfig:
    """When training ends: a wall-clock budget, an optional step cap, and the plateau rule."""

    max_seconds: float = option(570.0, "training time budget in seconds (held-out evaluations are not counted)",
                                min=1, max=86400)
    max_steps: int = option(0, "stop after this many steps (0: no cap)", min=0, max=10_000_000)
    early_stop_patience: int = option(
        0, "stop when held-out PSNR did not improve over this many evaluations (0: off)", min=0, max=100)
    early_stop_min_delta: float = option(0.05, "PSNR gain in dB that counts as an improvement for early stopping",
                                         min=0.0, max=5.0)


@dataclass(frozen=True)
class FieldConfig:
    """The field: a multiresolution hash grid feeding a density MLP and a colour MLP."""

    n_levels: int = option(16, "hash-grid levels", min=1, max=24)
    log2_hashmap_size: int = option(19, "log2 of the hash table rows per level", min=10, max=24)
    base_resolution: int = option(16, "coarsest grid resolution", min=2, max=128)
    max_resolution: int = option(
        0, "finest grid resolution (0: sized from the scene extent and the image resolution)", min=0, max=8192)
    resolution_factor: float = option(2.0, "finest resolution as a multiple of the pixel footprint resolution",
                                      min=0.25, max=8.0)
    hidden: int = option(64, "MLP width", min=16, max=256)
    color_layers: int = option(2, "hidden layers of the colour MLP", min=1, max=2)


@dataclass(frozen=True)
class SamplingConfig:
    """Where the field is sampled: the occupancy grid (empty-space skipping) and the ray marching."""

    scene_model: Literal["auto", "bounded", "contracted"] = option(
        "auto", "the field's extent: a cube around the object (bounded), or all of space with the background "
        "contracted beyond the cameras' region (contracted); auto: bounded for sets with a clean background, "
        "contracted for real photos")
    occupancy_resolution: int = option(128, "occupancy grid cells per side (empty-space skipping)", min=16, max=256)
    occupancy_update_every: int = option(16, "steps between occupancy grid updates", min=1, max=1000)
    occupancy_samples: int = option(1 << 18, "cells sampled at an occupancy grid update", offered=False)
    steps_per_diagonal: int = option(1024, "ray-marching steps across the scene cube's diagonal", min=64, max=4096)
    # Instant-NGP's cone stepping; beyond the contracted scene's inner cube steps also grow as n^2
    cone_angle: float = option(-1.0, "steps grow with distance t as cone_angle * t (-1: 0 for bounded scenes, "
                               "1/256 for contracted ones)", min=-1.0, max=0.1)
    render_occupancy_resolution: int = option(
        256, "cells per side of the occupancy grid baked from the trained density for rendering (0: the training "
        "grid)", min=0, max=512)
    render_min_transmittance: float = option(1e-2, "rendering stops a ray when its transmittance falls under this",
                                             min=1e-6, max=0.1)
    # 0: the rule before sample weights (colour where a sample's own alpha is >= 1e-4)
    render_min_weight: float = option(1e-3, "rendering evaluates colour only for samples of at least this weight",
                                      offered=False)
    samples_per_step: int = option(1 << 17, "target field samples per training step (the ray count adapts)",
                                   min=1024, max=1 << 22)
    max_rays_per_step: int = option(1 << 16, "most rays a training step draws", offered=False)


@dataclass(frozen=True)
class OptimConfig:
    """The optimiser and its learning-rate schedule."""

    lr: float = option(1e-2, "Adam learning rate", min=1e-5, max=1.0)
    lr_final_factor: float = option(0.05, "learning rate at the end of the budget, as a fraction of lr",
                                    offered=False)
    warmup_steps: int = option(0, "steps of linear learning-rate warm-up (0: none)", offered=False)


@dataclass(frozen=True)
class DataConfig:
    """The training pixels: which images, at what scale, on what background."""

    random_background: bool = option(
        True, "train RGBA sets on random background colours (keeps empty space transparent)")
    train_scale: float = option(1.0, "training image scale (1: full resolution)", min=0.05, max=1.0)
    use_masks: bool = option(True, "real captures: fit only the pixels the masks keep (an image's alpha or a "
                             "masks/ folder)")
    max_train_images: int = option(0, "train on at most this many images, evenly spaced (0: all)", offered=False)


@dataclass(frozen=True)
class EvalConfig:
    """Held-out evaluation (the PSNR curve, the early stop, the final figures), checkpoints, the quality floor."""

    eval_every_seconds: float = option(60.0, "training seconds between held-out evaluations (PSNR curve)",
                                       min=1, max=3600)
    eval_views: int = option(4, "held-out views the curve and the early stop render", offered=False)
    # "train": ~10 % of the training views, at most eval_views, held out of training
    # (worker/scene.py hold_out_validation), so the final PSNR on the test views is blind to when training stopped
    eval_from: Literal["test", "train"] = option(
        "test", "where the curve's views come from: a subset of the test views or views held out of training",
        offered=False)
    eval_scale: float = option(1.0, "scale of the curve's held-out views", offered=False)
    # the estimate of the view's PSNR at full resolution for a fraction of its rays
    eval_pixels: int = option(1 << 14, "pixels of each curve view rendered (a fixed random subset; 0: all)",
                              offered=False)
    eval_max_views: int = option(0, "test views in the final evaluation (0: all)", min=0, max=100_000)
    checkpoint_every_seconds: float = option(
        60.0, "training seconds between checkpoints (a job resumes from the last one)", min=0, max=1e7)
    min_psnr: float = option(0.0, "final held-out PSNR under which the run warns LOW_QUALITY (0: none)",
                             offered=False)


@dataclass(frozen=True)
class ExportConfig:
    """What is exported after training: the ONNX field and the mesh."""

    export_onnx: bool = option(True, "export exports/field.onnx (checked with onnxruntime)")
    onnx_render_check: bool = option(True, "also render a held-out view through onnxruntime and compare it with torch's")
    export_mesh: bool = option(True, "export exports/mesh.glb and mesh.ply")
    mesh_resolution: int = option(256, "marching-cubes grid resolution", min=32, max=1024)
    mesh_threshold: float = option(10.0, "density level of the mesh surface (normalised scene units)",
                                   min=0.0, max=1e4)
    mesh_faces: int = option(300_000, "face budget of the mesh after decimation", min=100, max=10_000_000)
    mesh_obj: bool = option(False, "also write exports/mesh.obj")


@dataclass(frozen=True)
class NerfConfig:
    """A NeRF training run. Options address the leaf fields by name (worker/options.py)."""

    preset: str = "balanced"
    seed: int = option(0, "random seed", min=0, max=2**31 - 1)
    budget: BudgetConfig = dataclasses.field(default_factory=BudgetConfig)
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    eval: EvalConfig = dataclasses.field(default_factory=EvalConfig)
    export: ExportConfig = dataclasses.field(default_factory=ExportConfig)

    def to_dict(self) -> dict[str, Any]:
        """Leaf name → value (metrics.json; the config before it was grouped had these keys)."""
        return flat(self)


_BALANCED = with_changes(NerfConfig(), samples_per_step=1 << 16, min_psnr=24.0)
PRESETS: dict[str, NerfConfig] = {
    "preview": with_changes(_BALANCED, preset="preview", max_seconds=100.0, log2_hashmap_size=17,
                            resolution_factor=1.0, occupancy_resolution=64, steps_per_diagonal=512,
                            samples_per_step=1 << 15, color_layers=1, eval_every_seconds=25.0, mesh_resolution=192,
                            mesh_faces=100_000, min_psnr=20.0),
    "balanced": _BALANCED,
    "quality": with_changes(_BALANCED, preset="quality", max_seconds=1800.0, samples_per_step=1 << 18,
                            eval_every_seconds=120.0, early_stop_patience=4, eval_from="train", mesh_resolution=384,
                            mesh_faces=500_000, min_psnr=25.0),
    # sized from the scene (auto_config), stops at a plateau; the cap is under half of quality's
    "auto": with_changes(_BALANCED, preset="auto", max_seconds=840.0, early_stop_patience=3, eval_from="train",
                         samples_per_step=1 << 17),
}

# the defaults shown are NerfConfig()'s (as before the config was grouped), not the balanced preset's
OPTIONS: list[dict[str, Any]] = describe(NerfConfig())


def auto_config(scene: Scene, base: NerfConfig) -> NerfConfig:
    """Size the model from the scene: hash-table size from the training pixel count (an entry per ~128
    training pixels, 2^15..2^18; lego's 100 views of 400×400 get 2^17, a quarter of balanced's table),
    occupancy resolution from the image resolution. Not yet measured against the fixed presets."""
    cams = scene.train or scene.cameras
    pixels = sum(c.width * c.height for c in cams)
    log2 = int(min(18, max(15, math.ceil(math.log2(max(1, pixels) / 128)))))
    mean_res = float(np.mean([max(c.width, c.height) for c in cams])) if cams else 400
    occ = 128 if mean_res >= 300 else 64
    return with_changes(base, log2_hashmap_size=log2, occupancy_resolution=occ)


def make_config(preset: str, options: dict[str, Any] | None, scene: Scene | None = None) -> NerfConfig:
    """The preset (sized to the scene for auto) with the job's options set; options other methods or the
    pipeline read (max_size, device, ...) are ignored, a value of the wrong type or out of range is a
    ValueError."""
    if preset not in PRESETS:
        raise KeyError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    cfg = PRESETS[preset]
    if preset == "auto" and scene is not None:
        cfg = auto_config(scene, cfg)
    return apply(cfg, {k: v for k, v in (options or {}).items() if k != "preset"})


_GROUPS = {k for k, v in vars(NerfConfig()).items() if dataclasses.is_dataclass(v)}


def config_from_dict(saved: dict[str, Any]) -> NerfConfig:
    """A config saved with dataclasses.asdict (a checkpoint's), grouped or flat as before the grouping: leaf
    names are unique, so both are read by name; names no field has (the old `extra`) are dropped."""
    leaves: dict[str, Any] = {}

    def walk(d: dict[str, Any]) -> None:
        for k, v in d.items():
            if isinstance(v, dict) and k in _GROUPS:
                walk(v)
            else:
                leaves[k] = v

    walk(saved)
    known = flat(NerfConfig())
    return with_changes(NerfConfig(), **{k: v for k, v in leaves.items() if k in known})


# what a resumed run may change: how long it runs, how often it evaluates and saves, what it exports
_BUDGET_KEYS = {"render_occupancy_resolution", "render_min_transmittance", "render_min_weight", "max_seconds", "max_steps", "eval_every_seconds", "checkpoint_every_seconds", "eval_max_views",
                "export_onnx", "export_mesh", "onnx_render_check", "mesh_resolution", "mesh_faces", "mesh_threshold",
                "mesh_obj", "min_psnr", "early_stop_patience", "preset"}


def resume_key(cfg: NerfConfig) -> dict[str, Any]:
    """The fields a checkpoint must share with the run that resumes it (the config minus budget keys)."""
    return {k: v for k, v in flat(cfg).items() if k not in _BUDGET_KEYS}
