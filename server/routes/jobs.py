"""Jobs: create, list, follow (SSE), cancel, retry, delete; artifacts (Range) and single-frame renders."""

from __future__ import annotations

import asyncio
import json
from typing import Any, Literal

from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse, Response, StreamingResponse
from pydantic import BaseModel, Field
from sqlalchemy import func, select

from server.auth import Principal, authenticate
from server.deps import owned_job, owned_scene, state
from server.problems import Problem
from server.render import render_jpeg
from worker.runtime import jobs as jobstate
from worker.runtime import queue
from worker.store import Artifact, Image, Job, JobEvent, utcnow

router = APIRouter(tags=["jobs"], responses={429: {}})  # 429: failed-auth rate limit

PRESETS = ("preview", "balanced", "quality", "auto")


class JobCreate(BaseModel):
    method: Literal["sfm", "gaussians", "nerf"]
    preset: str = "balanced"
    options: dict[str, Any] = Field(default_factory=dict)


def job_json(job: Job) -> dict[str, Any]:
    def iso(d):
        return d.isoformat() if d else None

    return {"id": job.id, "scene_id": job.scene_id, "method": job.method, "preset": job.preset,
            "options": job.options or {}, "state": job.state, "stage": job.stage,
            "progress": float(min(1.0, max(0.0, job.progress or 0.0))), "eta_seconds": job.eta_seconds,
            "attempts": job.attempts, "cancel_requested": bool(job.cancel_requested), "worker_id": job.worker_id,
            "created_at": iso(job.created_at), "started_at": iso(job.started_at),
            "finished_at": iso(job.finished_at), "metrics": job.metrics or {}, "warnings": job.warnings or [],
            "error": job.error}


@router.post("/scenes/{scene_id}/jobs", status_code=201, responses={401: {}, 404: {}, 409: {}, 422: {}, 429: {}})
def create_job(scene_id: str, body: JobCreate, request: Request, p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        owned_scene(s, p, scene_id)
    if body.preset not in PRESETS:
        raise Problem(422, f"Unknown preset {body.preset!r}; one of {', '.join(PRESETS)}.", "VALIDATION_ERROR")
    from server.routes.ops import validate_options

    options = validate_options(body.method, body.options)
    with st.db.session() as s:
        owned_scene(s, p, scene_id)
        n_images = s.scalar(select(func.count(Image.id)).where(Image.scene_id == scene_id))
        if n_images == 0:
            raise Problem(409, "The scene has no images yet.", "TOO_FEW_IMAGES", "Upload images first.")
        active = s.scalar(select(func.count(Job.id)).where(Job.owner_id == p.owner_id,
                                                           Job.state.in_(("queued", "running"))))
        if active >= st.settings.limits.owner_max_concurrent_jobs:
            raise Problem(429, f"You have {active} jobs queued or running (the limit).", "RATE_LIMITED",
                          "Wait for a job to finish or cancel one.")
        job = Job(scene_id=scene_id, owner_id=p.owner_id, method=body.method, preset=body.preset, options=options,
                  pool=queue.pool_for(body.method), state="queued", created_at=utcnow(), metrics={}, warnings=[])
        s.add(job)
        s.flush()
        jobstate.add_event(s, job.id, "state", {"state": "queued"})
        out = job_json(job)
    queue.enqueue(st.settings.queue, job.pool, job.id)
    return out


@router.get("/jobs", responses={401: {}, 422: {}})
def list_jobs(request: Request, scene_id: str | None = None,
              state_: Literal["queued", "running", "succeeded", "failed", "canceled"] | None = Query(None, alias="state"),
              limit: int = Query(100, ge=1, le=500), offset: int = Query(0, ge=0, le=1_000_000_000),
              p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        q = select(Job)
        if not p.operator:
            q = q.where(Job.owner_id == p.owner_id)
        if scene_id:
            q = q.where(Job.scene_id == scene_id)
        if state_:
            q = q.where(Job.state == state_)
        total = s.scalar(select(func.count()).select_from(q.subquery()))
        rows = s.scalars(q.order_by(Job.created_at.desc()).limit(limit).offset(offset)).all()
        return {"items": [job_json(j) for j in rows], "total": total}


@router.get("/jobs/{job_id}", responses={401: {}, 404: {}})
async def get_job(job_id: str, request: Request, p: Principal = Depends(authenticate)):
    # The hottest endpoint (clients poll it): one primary-key read done on the event loop (well under a
    # millisecond; a threadpool hop costs more than the query under CPU contention), and a ready
    # JSONResponse that skips FastAPI's re-encoding.
    with state(request).db.session() as s:
        return JSONResponse(job_json(owned_job(s, p, job_id)))


@router.delete("/jobs/{job_id}", status_code=204, responses={401: {}, 404: {}, 409: {}})
def delete_job(job_id: str, request: Request, p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        job = owned_job(s, p, job_id)
        if job.state in ("queued", "running"):
            raise Problem(409, f"The job is {job.state}; cancel it first.", "CONFLICT")
        s.delete(job)
    st.storage.remove_tree(st.storage.job_dir(job_id))
    st.renderers.pop(job_id, None)
    return Response(status_code=204)


@router.post("/jobs/{job_id}/cancel", responses={401: {}, 404: {}, 409: {}})
def cancel_job(job_id: str, request: Request, p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        owned_job(s, p, job_id)
    try:
        jobstate.request_cancel(st.db, job_id)
    except jobstate.TransitionError as e:
        raise Problem(409, str(e), "CONFLICT") from e
    with st.db.session() as s:
        return job_json(s.get(Job, job_id))


@router.post("/jobs/{job_id}/retry", responses={401: {}, 404: {}, 409: {}})
def retry_job(job_id: str, request: Request, p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        owned_job(s, p, job_id)
    try:
        job = jobstate.retry(st.db, job_id)
    except jobstate.TransitionError as e:
        raise Problem(409, str(e), "CONFLICT") from e
    queue.enqueue(st.settings.queue, job.pool, job.id)
    with st.db.session() as s:
        return job_json(s.get(Job, job_id))


@router.get("/jobs/{job_id}/events", responses={401: {}, 404: {}})
async def job_events(job_id: str, request: Request, p: Principal = Depends(authenticate),
                     last_event_id: str | None = Header(None, alias="Last-Event-ID")):
    st = state(request)
    with st.db.session() as s:
        owned_job(s, p, job_id)
    try:
        after = int(last_event_id or request.query_params.get("last_event_id") or 0)
    except ValueError:
        after = 0

    async def stream():
        nonlocal after
        yield "retry: 2000\n\n"
        idle = 0.0
        while True:
            if await request.is_disconnected():
                return
            with st.db.session() as s:
                rows = s.scalars(select(JobEvent).where(JobEvent.job_id == job_id, JobEvent.id > after)
                                 .order_by(JobEvent.id).limit(500)).all()
                job = s.get(Job, job_id)
                snapshot = job_json(job) if (rows and job) else None
                terminal = job is None or job.state in jobstate.TERMINAL
            for ev in rows:
                after = ev.id
                yield f"id: {ev.id}\nevent: {ev.kind}\ndata: {json.dumps(ev.data, default=str)}\n\n"
            if snapshot is not None:
                yield f"event: job\ndata: {json.dumps(snapshot, default=str)}\n\n"
            if terminal and not rows:
                yield "event: end\ndata: {}\n\n"
                return
            idle = 0.0 if rows else idle + 0.5
            if idle >= 15:
                yield ": keep-alive\n\n"
                idle = 0.0
            await asyncio.sleep(0.5)

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


@router.get("/jobs/{job_id}/log", responses={401: {}, 404: {}})
def job_log(job_id: str, request: Request, p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        owned_job(s, p, job_id)
        events = s.scalars(select(JobEvent).where(JobEvent.job_id == job_id).order_by(JobEvent.id)).all()
        lines = [f"{e.ts.isoformat()} {e.kind} {json.dumps(e.data, default=str)}" for e in events
                 if e.kind != "progress"]
    path = st.storage.job_dir(job_id) / "log.txt"
    text = "\n".join(lines) + "\n"
    if path.exists():
        text += "\n--- process output ---\n" + path.read_text(errors="replace")[-200_000:]
    return PlainTextResponse(text)


@router.get("/jobs/{job_id}/artifacts", tags=["artifacts"], responses={401: {}, 404: {}})
async def list_artifacts(job_id: str, request: Request, p: Principal = Depends(authenticate)):
    # Polled with the job status: two indexed reads on the event loop, as get_job.
    st = state(request)
    with st.db.session() as s:
        owned_job(s, p, job_id)
        rows = s.scalars(select(Artifact).where(Artifact.job_id == job_id).order_by(Artifact.name)).all()
        return JSONResponse({"items": [{"name": a.name, "bytes": a.bytes, "media_type": a.media_type,
                                        "kind": a.kind} for a in rows]})


@router.get("/jobs/{job_id}/artifacts/{name}", tags=["artifacts"], responses={206: {}, 401: {}, 404: {}, 416: {}})
def get_artifact(job_id: str, name: str, request: Request, p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        owned_job(s, p, job_id)
        a = s.scalars(select(Artifact).where(Artifact.job_id == job_id, Artifact.name == name)).first()
        if a is None:
            raise Problem(404, f"No artifact {name!r} for this job.", "NOT_FOUND",
                          "List artifacts with GET /api/v1/jobs/{id}/artifacts.")
    root = st.storage.job_dir(job_id).resolve()
    path = (root / a.relpath).resolve()
    if not path.is_relative_to(root) or not path.is_file():
        raise Problem(404, f"No artifact {name!r} for this job.", "NOT_FOUND")
    size = path.stat().st_size
    rng = request.headers.get("range")
    if rng:
        start, end = _parse_range(rng, size)
        with open(path, "rb") as f:
            f.seek(start)
            data = f.read(end - start + 1)
        return Response(data, status_code=206, media_type=a.media_type,
                        headers={"Content-Range": f"bytes {start}-{end}/{size}", "Accept-Ranges": "bytes",
                                 "Content-Disposition": f'attachment; filename="{a.name}"'})
    return FileResponse(path, media_type=a.media_type, filename=a.name, headers={"Accept-Ranges": "bytes"})


def _parse_range(header: str, size: int) -> tuple[int, int]:
    bad = Problem(416, f"Range {header!r} not satisfiable for {size} bytes.", "RANGE_NOT_SATISFIABLE",
                  headers={"Content-Range": f"bytes */{size}"})
    if not header.startswith("bytes=") or "," in header:
        raise bad
    a, _, b = header[6:].partition("-")
    try:
        if a == "":
            n = int(b)
            start, end = max(0, size - n), size - 1
        else:
            start = int(a)
            end = int(b) if b else size - 1
    except ValueError:
        raise bad from None
    end = min(end, size - 1)
    if start > end or start >= size:
        raise bad
    return start, end


@router.get("/jobs/{job_id}/render", tags=["artifacts"], responses={401: {}, 404: {}, 409: {}, 422: {}})
def render_view(job_id: str, request: Request, pose: str, w: int = Query(320, ge=16, le=1920),
                h: int = Query(240, ge=16, le=1920), fov: float = Query(50.0, ge=5, le=150),
                p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        job = owned_job(s, p, job_id)
        method = job.method
    data = render_jpeg(st, job_id, method, pose, w, h, fov)
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "no-store"})


