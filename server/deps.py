"""Shared request helpers: state access, ownership checks (another owner's ids answer 404)."""

from __future__ import annotations

from fastapi import Request
from sqlalchemy.orm import Session

from server.auth import Principal
from server.problems import Problem
from worker.store import Job, Scene


def state(request: Request):
    return request.app.state.pf


def owned_scene(s: Session, p: Principal, scene_id: str) -> Scene:
    scene = s.get(Scene, scene_id)
    if scene is None or (scene.owner_id != p.owner_id and not p.operator):
        raise Problem(404, f"No scene {scene_id}.", "NOT_FOUND", "List your scenes with GET /api/v1/scenes.")
    return scene


def owned_job(s: Session, p: Principal, job_id: str) -> Job:
    job = s.get(Job, job_id)
    if job is None or (job.owner_id != p.owner_id and not p.operator):
        raise Problem(404, f"No job {job_id}.", "NOT_FOUND", "List your jobs with GET /api/v1/jobs.")
    return job
