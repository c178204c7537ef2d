"""NeRF method: Instant-NGP-style hash grid + tiny MLPs, occupancy grid for empty-space skipping, bounded or
contracted scene space,
native CPU kernels (worker/nerf/csrc) with torch references; ONNX and mesh exports.

Surface (worker/methods.py): PRESETS, OPTIONS, NerfConfig, make_config, train(scene, out_dir, preset, options,
ctx), open_renderer(out_dir, device), Renderer. Modules: config (the grouped config, presets, options), model
(Model, checkpoints), data (training rays, held-out views), trainer (the loop), report (metrics.json), export
(ONNX, mesh), field/render/kernels (the field and its rendering).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from worker.context import StageContext
from worker.errors import PipelineError
from worker.nerf.config import OPTIONS, PRESETS, NerfConfig, make_config
from worker.scene import Camera, Scene

__all__ = ["OPTIONS", "PRESETS", "NerfConfig", "Renderer", "make_config", "open_renderer", "train"]


def train(scene: Scene, out_dir: Path, preset: str = "balanced", options: dict[str, Any] | None = None,
          ctx: StageContext | None = None) -> dict[str, Any]:
    from worker.nerf import trainer as tr

    ctx = ctx or StageContext(out_dir=Path(out_dir))
    cfg = make_config(preset, options, scene)
    # real captures get a contracted field, synthetic sets a cube (worker/nerf/space.py, scene_model)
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
        from worker.nerf.model import CKPT, load_model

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
