"""Registry of training methods. Each is a module exposing the same small surface:

    PRESETS: dict[str, Config]          named budgets: "preview", "balanced", "quality", "auto"
    OPTIONS: list[dict]                 job options {name, type, default, min, max, choices, help} for GET /options
    train(scene, out_dir, preset, options, ctx) -> dict
        trains on scene.train, evaluates on scene.test, writes out_dir/model/ (checkpoints, resumable),
        out_dir/exports/, out_dir/eval/metrics.json and eval/renders/*.png; returns the metrics dict.
    open_renderer(out_dir, device) -> Renderer
        loads the latest checkpoint under out_dir/model; Renderer.render(camera) -> H×W×3 float32 [0,1].
"""

from __future__ import annotations

import importlib
from types import ModuleType

METHODS = ("gaussians", "nerf")


def get_method(name: str) -> ModuleType:
    if name not in METHODS:
        raise KeyError(name)
    return importlib.import_module(f"worker.{name}")
