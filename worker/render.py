"""A view of a job's folder, whatever its method: the renderer of a finished (or training) job, the pinhole
camera of a view, and the stamp that says when the renderer must be reopened. The API's frames
(server/render.py) and the fly-through videos (worker/video/) both render through it."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Protocol

import numpy as np

from worker.scene import Camera

RENDERABLE = ("gaussians", "nerf")  # methods with a trained field; sfm renders its sparse points


class ViewRenderer(Protocol):
    def render(self, cam: Camera) -> np.ndarray:  # H×W×3 float32 in [0, 1]
        ...


def job_method(job_dir: Path) -> str:
    """The method that made the job folder, from its report.json."""
    try:
        return str(json.loads((Path(job_dir) / "report.json").read_text())["method"])
    except (OSError, ValueError, KeyError) as e:
        raise FileNotFoundError(f"{job_dir} has no readable report.json naming its method") from e


def model_stamp(job_dir: Path, method: str) -> float:
    """When what the renderer loads last changed (-1: nothing to render yet)."""
    job_dir = Path(job_dir)
    if method == "sfm":
        p = job_dir / "scene" / "points.npz"
        return p.stat().st_mtime if p.exists() else -1.0
    model = job_dir / "model"
    if not model.is_dir():
        return -1.0
    stamps = [p.stat().st_mtime for p in model.rglob("*") if p.is_file()]
    return max(stamps) if stamps else -1.0


def open_job_renderer(job_dir: Path, method: str, device: str = "auto") -> ViewRenderer:
    """The renderer of the job's latest state: sparse points for sfm, the method's own for a trained field."""
    if method == "sfm":
        from worker.pointcloud import PointRenderer

        return PointRenderer.from_job(Path(job_dir))
    from worker.context import pick_device
    from worker.methods import get_method

    return get_method(method).open_renderer(Path(job_dir), pick_device(device))


def make_camera(c2w: np.ndarray, w: int, h: int, fov_deg: float) -> Camera:
    """A centred pinhole camera `w`×`h` with vertical field of view `fov_deg` at pose `c2w` (OpenCV axes)."""
    f = 0.5 * h / math.tan(math.radians(fov_deg) / 2)
    return Camera("view", "", w, h, f, f, w / 2, h / 2, np.asarray(c2w, np.float64).tolist())


def to_uint8(img: np.ndarray) -> np.ndarray:
    """A render (float RGB in [0, 1]) as 8-bit RGB."""
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
