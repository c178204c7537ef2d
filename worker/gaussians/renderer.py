"""Render the latest checkpoint of a gaussians job (live while training, and after)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from worker.gaussians.backends import CamT, pick_backend, render
from worker.scene import Camera

CKPT = "ckpt.pt"


class Renderer:
    """`render(cam)` → H×W×3 float32 in [0,1]; reloads the checkpoint when it changes on disk."""

    def __init__(self, out_dir: Path, device: str = "auto"):
        self.path = Path(out_dir) / "model" / CKPT
        self.backend = pick_backend(device)
        self.dev = "cuda" if self.backend == "cuda" else "cpu"
        self._mtime: float | None = None
        self.params: dict[str, torch.Tensor] = {}
        self.sh_degree = 0
        self.background = torch.zeros(3)
        self.step = 0
        self.reload()

    def reload(self) -> bool:
        """Load the checkpoint if it changed since the last load; True when something was (re)loaded."""
        if not self.path.exists():
            raise FileNotFoundError(self.path)
        mtime = self.path.stat().st_mtime
        if self._mtime == mtime:
            return False
        st = torch.load(self.path, map_location="cpu", weights_only=False)
        self.params = {k: v.detach().to(self.dev) for k, v in st["params"].items()}
        self.sh_degree = int(st.get("sh_degree", 0))
        self.background = (torch.ones(3) if st.get("bg") == "white" else torch.zeros(3)).to(self.dev)
        self.step = int(st.get("step", 0))
        self._mtime = mtime
        return True

    @property
    def n_gaussians(self) -> int:
        return int(self.params["means"].shape[0]) if self.params else 0

    @torch.no_grad()
    def render(self, cam: Camera, width: int | None = None, height: int | None = None) -> np.ndarray:
        try:
            self.reload()
        except (FileNotFoundError, RuntimeError, EOFError):
            pass  # keep the last good checkpoint while a new one is being written
        if width and height and (width, height) != (cam.width, cam.height):
            cam = Camera(cam.name, cam.image_path, width, height, cam.fx * width / cam.width,
                         cam.fy * height / cam.height, cam.cx * width / cam.width, cam.cy * height / cam.height,
                         cam.c2w, cam.split, cam.mask_path)
        img, _ = render(self.params, CamT.from_camera(cam, self.dev), self.backend, self.background,
                        self.sh_degree)
        return img.clamp(0, 1).cpu().numpy().astype(np.float32)


def open_renderer(out_dir: Path, device: str = "auto") -> Renderer:
    return Renderer(out_dir, device)
