"""Finished jobs made in code, as the pipeline and the trainers write them: a ring of cameras around the
origin (scene/), report.json naming the method, and a model/ckpt.pt the method's own renderer loads (random
coloured gaussians in a ball; a nerf field at its seeded initialisation)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from worker.scene import Camera, Scene
from worker.video.camera_path import look_at


def ring_cameras(n: int = 8, radius: float = 3.0, height: float = 0.8, w: int = 64, h: int = 48) -> list[Camera]:
    up = np.array([0.0, 0.0, 1.0])
    f = 0.5 * h / math.tan(math.radians(45) / 2)
    cams = []
    for i in range(n):
        a = 2 * math.pi * i / n
        eye = np.array([radius * math.cos(a), radius * math.sin(a), height])
        cams.append(Camera(f"img_{i:03d}.png", "", w, h, f, f, w / 2, h / 2, look_at(eye, np.zeros(3), up).tolist()))
    return cams


def write_scene(job_dir: Path, method: str, cameras: list[Camera] | None = None) -> Scene:
    from worker.pipeline import export_scene

    scene = Scene(cameras=cameras or ring_cameras(), background="black", radius=1.5, source="transforms")
    scene.save(job_dir / "scene")
    export_scene(scene, job_dir / "exports")  # cameras.json: where the viewer starts
    (job_dir / "report.json").write_text(json.dumps({"method": method, "status": "succeeded"}))
    return scene


def make_gaussians_job(job_dir: Path, n: int = 400, seed: int = 0) -> Path:
    import torch

    job_dir = Path(job_dir)
    write_scene(job_dir, "gaussians")
    rng = np.random.default_rng(seed)
    means = rng.normal(0, 0.45, size=(n, 3)).astype(np.float32)
    cols = rng.uniform(0, 1, size=(n, 3)).astype(np.float32)
    quats = np.zeros((n, 4), np.float32)
    quats[:, 0] = 1
    params = {"means": torch.from_numpy(means), "scales": torch.full((n, 3), math.log(0.08)),
              "quats": torch.from_numpy(quats), "opacities": torch.full((n,), 2.0),
              "sh0": torch.from_numpy(((cols - 0.5) / 0.28209479177387814)[:, None, :]),
              "shN": torch.zeros((n, 0, 3))}
    (job_dir / "model").mkdir(parents=True, exist_ok=True)
    torch.save({"params": params, "sh_degree": 0, "bg": "black", "step": 1}, job_dir / "model" / "ckpt.pt")
    return job_dir


def make_nerf_job(job_dir: Path) -> Path:
    from worker.nerf.config import make_config
    from worker.nerf.model import CKPT, Model, save_checkpoint
    from worker.nerf.space import Space

    job_dir = Path(job_dir)
    scene = write_scene(job_dir, "nerf")
    cfg = make_config("preview", {}, scene)
    model = Model(cfg, Space("bounded", 1.5), 64, "cpu", (0.0, 0.0, 0.0))
    (job_dir / "model").mkdir(parents=True, exist_ok=True)
    save_checkpoint(job_dir / "model" / CKPT, model, None, {"step": 0})
    return job_dir


def add_finished_job(db, data_dir: Path, owner_name: str, scene_id: str, method: str = "gaussians") -> str:
    """A succeeded job row of `method` on the scene, its folder made as above and its artifacts registered:
    what a worker leaves."""
    from sqlalchemy import select

    from worker.runtime.worker import register_artifacts
    from worker.store import Job, Owner, utcnow

    with db.session() as s:
        owner = s.scalars(select(Owner).where(Owner.name == owner_name)).one()
        job = Job(scene_id=scene_id, owner_id=owner.id, method=method, preset="preview", options={},
                  pool="gpu" if method != "sfm" else "cpu", state="succeeded", created_at=utcnow(),
                  finished_at=utcnow(), metrics={}, warnings=[])
        s.add(job)
        s.flush()
        job_id = job.id
    folder = Path(data_dir) / "jobs" / job_id
    if method == "nerf":
        make_nerf_job(folder)
    elif method == "gaussians":
        make_gaussians_job(folder)
    else:
        write_scene(folder, method)
    register_artifacts(db, job_id, folder)
    return job_id
