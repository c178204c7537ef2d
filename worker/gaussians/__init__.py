"""3D Gaussian splatting: the `gaussians` method (see worker/methods.py for the surface).

Backends: `cuda` (gsplat), `cpu` (native tiled C++ rasterizer, csrc/), `torch` (dense reference for parity tests).
"""

from __future__ import annotations

import os

# Before torch (and its libgomp) loads, when we are first: libgomp's spin-wait fights torch's threads and other
# processes on a small machine (measured 3x slower on 2 vCPUs). No effect if torch was imported earlier.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from worker.gaussians.config import OPTIONS, PRESETS, GaussiansConfig, make_config
from worker.gaussians.renderer import Renderer, open_renderer
from worker.gaussians.trainer import train

__all__ = ["PRESETS", "OPTIONS", "GaussiansConfig", "make_config", "train", "open_renderer", "Renderer"]
