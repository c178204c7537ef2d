"""Fly-through videos: a `video` job on the queue that renders a finished gaussians or nerf job along a camera
path (worker/video/); the video jobs made from a job."""

from __future__ import annotations

import math

from sqlalchemy import func, select

from server import schemas
from server.app import AppState
from server.auth import Principal
from server.problems import Problem
from server.services.common import ensure_job, owned_job
from server.services.jobs import ACTIVE, job_out
from worker.render import RENDERABLE
from worker.runtime import jobs as jobstate
from worker.runtime import queue
from worker.store import Job, utcnow
from worker.video.job import METHOD

MAX_FRAMES = 3600


def check_path(body: schemas.VideoCreate) -> None:
    """422 for what the schema's ranges cannot say: the frame count, the keyframes a path needs."""
    frames = max(1, round(body.seconds * body.fps))
    if frames > MAX_FRAMES:
        raise Problem(422, f"{body.seconds:g} s at {body.fps} fps is {frames} frames, over {MAX_FRAMES}.",
                      "VALIDATION_ERROR", "Shorten the video or lower its frame rate.")
    if body.path != "keyframes":
        return
    keys = body.keyframes
    if len(keys) < 2:
        raise Problem(422, f"A keyframes path needs at least two keyframes, got {len(keys)}.", "VALIDATION_ERROR",
                      "Add keyframes in the viewer (or send them), or choose the orbit path.")
    for i, k in enumerate(keys):
        vals = [*k.position, *(k.rotation or []), *(k.look_at or [])]
        if not all(math.isfinite(v) for v in vals):
            raise Problem(422, f"Keyframe {i} has a number that is not finite.", "VALIDATION_ERROR")
        if k.rotation is None and k.look_at is None:
            raise Problem(422, f"Keyframe {i} needs a rotation or a look_at point.", "VALIDATION_ERROR")
        if k.rotation is not None and math.hypot(*k.rotation) < 1e-6:
            raise Problem(422, f"Keyframe {i}'s rotation is not a rotation (zero quaternion).", "VALIDATION_ERROR")
    times = [k.time for k in keys]
    if any(t is not None for t in times) and (None in times or any(b <= a for a, b in zip(times, times[1:], strict=False))):
        raise Problem(422, "Keyframe times must be given on every keyframe and increase.", "VALIDATION_ERROR")


def video_options(source: Job, body: schemas.VideoCreate) -> dict:
    opts = body.model_dump(exclude_none=True)
    opts["keyframes"] = [k.model_dump(exclude_none=True) for k in body.keyframes]
    return {"source_job_id": source.id, "source_method": source.method, **opts}


def create_video(st: AppState, p: Principal, job_id: str, body: schemas.VideoCreate) -> schemas.Job:
    """Queues a video job: 404 for a job the caller may not see, 409 for one that cannot be rendered or has
    not succeeded, 422 for a path out of range, 429 past the owner's concurrent jobs."""
    ensure_job(st.db, p, job_id)  # a job the caller may not see is 404 whatever the body says
    check_path(body)
    with st.db.session() as s:
        source = owned_job(s, p, job_id)
        if source.method not in RENDERABLE:
            raise Problem(409, f"A {source.method} job has no trained field to render a video of.", "NOT_RENDERABLE",
                          f"Make videos of {' or '.join(RENDERABLE)} jobs.")
        if source.state != "succeeded":
            raise Problem(409, f"The job is {source.state}; a video needs a finished job.", "JOB_NOT_FINISHED",
                          "Wait until the job has succeeded.")
        active = s.scalar(select(func.count(Job.id)).where(Job.owner_id == p.owner_id, Job.state.in_(ACTIVE)))
        if active >= st.settings.limits.owner_max_concurrent_jobs:
            raise Problem(429, f"You have {active} jobs queued or running (the limit).", "RATE_LIMITED",
                          "Wait for a job to finish or cancel one.")
        job = Job(scene_id=source.scene_id, owner_id=source.owner_id, method=METHOD, preset=body.path,
                  options=video_options(source, body), pool=queue.pool_for(METHOD), state="queued",
                  created_at=utcnow(), metrics={}, warnings=[])
        s.add(job)
        s.flush()
        jobstate.add_event(s, job.id, "state", {"state": "queued"})
        out = job_out(job)
    queue.enqueue(st.settings.queue, queue.pool_for(METHOD), out.id)  # after the commit
    return out


def list_videos(st: AppState, p: Principal, job_id: str) -> schemas.JobList:
    """The video jobs made from the job, newest first (they share its scene; their options name it)."""
    with st.db.session() as s:
        source = owned_job(s, p, job_id)
        rows = s.scalars(select(Job).where(Job.scene_id == source.scene_id, Job.method == METHOD)
                         .order_by(Job.created_at.desc())).all()
        items = [job_out(j) for j in rows if (j.options or {}).get("source_job_id") == job_id]
    return schemas.JobList(items=items, total=len(items))
