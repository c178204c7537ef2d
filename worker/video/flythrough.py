"""Render a fly-through of a finished job: the camera path's poses through the job's own renderer (gaussians
or nerf, worker/render.py), each frame encoded as soon as it is rendered."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from worker.context import StageContext
from worker.render import RENDERABLE, job_method, make_camera, open_job_renderer, to_uint8
from worker.scene import Scene
from worker.video.camera_path import VideoConfig, camera_path, mean_fov
from worker.video.encode import Mp4Writer


def render_video(job_dir: Path, cfg: VideoConfig, out: Path, ctx: StageContext | None = None,
                 method: str | None = None, device: str = "auto") -> dict[str, Any]:
    """Writes the video to `out`; returns what it cost. Progress and cancel go through `ctx` per frame."""
    job_dir = Path(job_dir)
    method = method or job_method(job_dir)
    if method not in RENDERABLE:
        raise ValueError(f"a {method} job has no trained field to render (one of {', '.join(RENDERABLE)})")
    cameras = Scene.load(job_dir / "scene").cameras
    train = [c for c in cameras if c.split in ("train", "val")] or cameras
    poses = camera_path(cfg, train)
    fov = cfg.fov_deg or (mean_fov(train) if train else 50.0)
    t0 = time.perf_counter()
    renderer = open_job_renderer(job_dir, method, device)
    t_open = time.perf_counter() - t0
    render_s = 0.0
    with Mp4Writer(out, cfg.width, cfg.height, cfg.fps) as mp4:
        for i, c2w in enumerate(poses):
            if ctx is not None:
                ctx.check_cancel()
            t = time.perf_counter()
            img = renderer.render(make_camera(c2w, cfg.width, cfg.height, fov))
            render_s += time.perf_counter() - t
            mp4.write(to_uint8(img))
            if ctx is not None:
                ctx.progress((i + 1) / len(poses), f"frame {i + 1}/{len(poses)}", frames_done=i + 1)
    total = time.perf_counter() - t0
    return {"method": method, "path": cfg.path, "frames": len(poses), "fps": cfg.fps, "width": cfg.width,
            "height": cfg.height, "fov_deg": round(fov, 3), "open_seconds": round(t_open, 3),
            "render_seconds": round(render_s, 3), "total_seconds": round(total, 3),
            "seconds_per_frame": round((total - t_open) / len(poses), 4),
            "render_seconds_per_frame": round(render_s / len(poses), 4), "bytes": Path(out).stat().st_size}
