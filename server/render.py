"""Rendering for the API and the stream: one renderer per job, reloaded when a newer checkpoint lands."""

from __future__ import annotations

import math
import threading
from pathlib import Path

import cv2
import numpy as np

from server.problems import Problem
from worker.render import RENDERABLE, make_camera, model_stamp, open_job_renderer, to_uint8
from worker.scene import Camera, Scene

__all__ = ["get_renderer", "make_camera", "parse_pose", "render_frame", "render_jpeg"]

_lock = threading.Lock()


def parse_pose(pose: str, job_dir: Path) -> np.ndarray:
    if pose.startswith(("train:", "camera:")):
        try:
            idx = int(pose.split(":", 1)[1])
            cams = _cameras(job_dir)
            return np.asarray(cams[idx % len(cams)].c2w, np.float64)
        except (ValueError, IndexError, FileNotFoundError, ZeroDivisionError) as e:
            raise Problem(422, f"Bad pose {pose!r}: {e}", "VALIDATION_ERROR") from e
    try:
        vals = [float(x) for x in pose.split(",")]
    except ValueError:
        vals = []
    if len(vals) != 16 or not all(math.isfinite(v) for v in vals):
        raise Problem(422, "pose must be 16 finite comma-separated numbers (camera-to-world, row-major) or 'train:N'.",
                      "VALIDATION_ERROR")
    m = np.asarray(vals, np.float64).reshape(4, 4)
    if abs(np.linalg.det(m[:3, :3])) < 1e-6:
        raise Problem(422, "pose has a singular rotation.", "VALIDATION_ERROR")
    return m


def _cameras(job_dir: Path) -> list[Camera]:
    """The job's cameras in the normalised frame the renderers use (written by the pipeline)."""
    return Scene.load(job_dir / "scene").cameras


def _checkpoint_stamp(job_dir: Path) -> float:
    return model_stamp(job_dir, "gaussians")


def get_renderer(st, job_id: str, method: str):
    if method not in ("sfm", *RENDERABLE):
        raise Problem(409, f"A {method} job has no view to render.", "NOT_RENDERABLE",
                      "Open the job it was made from.")
    job_dir = st.storage.job_dir(job_id)
    key = model_stamp(job_dir, method)
    if key < 0:
        raise Problem(409, "Nothing to render yet: the job has no checkpoint.", "CONFLICT",
                      "Wait until training has written its first checkpoint.")
    with _lock:
        cached = st.renderers.get(job_id)
        if cached and cached[0] == key:
            return cached[1]
        r = open_job_renderer(job_dir, method, st.settings.device)
        st.renderers[job_id] = (key, r)
        return r


def render_frame(st, job_id: str, method: str, c2w: np.ndarray, w: int, h: int, fov: float,
                 quality: int = 85) -> bytes:
    renderer = get_renderer(st, job_id, method)
    img = renderer.render(make_camera(c2w, w, h, fov))
    bgr = np.ascontiguousarray(to_uint8(img)[..., ::-1])
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise Problem(500, "JPEG encoding failed.", "INTERNAL")
    return buf.tobytes()


def render_jpeg(st, job_id: str, method: str, pose: str, w: int, h: int, fov: float) -> bytes:
    c2w = parse_pose(pose, st.storage.job_dir(job_id))
    return render_frame(st, job_id, method, c2w, w, h, fov)
