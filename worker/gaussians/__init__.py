"""3D Gaussian splatting: the `gaussians` method (see worker/methods.py for the surface).

Backends: `cuda` (gsplat), `cpu` (native tiled C++ rasterizer, csrc/), `torch` (dense reference for parity tests).
"""

from __future__ import annotations

from worker.gaussians.config import OPTIONS, PRESETS, GaussiansConfig, make_config
from worker.gaussians.renderer import Renderer, open_renderer
from worker.gaussians.trainer import train

__all__ = ["PRESETS", "OPTIONS", "GaussiansConfig", "make_config", "train", "open_renderer", "Renderer"]
