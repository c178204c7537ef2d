"""Jobs: create (queued on the pool of its method), list, read, cancel, retry, delete; their events as
server-sent events, their log as text and their webhook deliveries."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server import schemas
from server.app import AppState
from server.auth import Principal
from server.problems import Problem
from server.services.common import Page, ensure_job, ensure_scene, owned_job, owned_scene, paged, visible
from worker.runtime import jobs as jobstate
from worker.runtime import queue, webhooks
from worker.store import Image, Job, JobEvent, WebhookDelivery, utcnow

PRESETS = ("preview", "balanced", "quality", "auto")
ACTIVE = ("queued", "running")
OptionsValidator = Callable[[str, dict[str, Any]], dict[str, Any]]


CALLBACK_HINT = ("Give an http(s) URL whose host resolves only to public addresses. Loopback, private and "
                 "link-local targets are refused unless the deployment sets PHOTOFIELD_ALLOW_PRIVATE_CALLBACKS.")


def _iso(d) -> str | None:
    return d.isoformat() if d else None


def job_out(job: Job) -> schemas.Job:
    # the same document a webhook delivery carries (worker/runtime/jobs.py builds both)
    return schemas.Job(**jobstate.document(job))


def check_callback(st: AppState, url: str) -> None:
    """422 CALLBACK_URL_REFUSED unless the URL may be called back (worker/runtime/webhooks.py)."""
    try:
        webhooks.check_target(url, st.settings.allow_private_callbacks)
    except webhooks.TargetRefused as e:
        raise Problem(422, f"The callback_url is refused: {e.reason}.", "CALLBACK_URL_REFUSED",
                      CALLBACK_HINT) from None


def create_job(st: AppState, p: Principal, scene_id: str, body: schemas.JobCreate,
               validate_options: OptionsValidator, seed: Callable[[str], None] | None = None) -> schemas.Job:
    """Queues a job on the scene: 404 for another owner's scene, 422 for an unknown preset or invalid options
    (checked by `validate_options`), 409 for a scene without images, 429 past the owner's concurrent jobs.
    `seed(job_id)` fills the new job's folder before it is queued (a continued job's checkpoint)."""
    ensure_scene(st.db, p, scene_id)
    if body.preset not in PRESETS:
        raise Problem(422, f"Unknown preset {body.preset!r}; one of {', '.join(PRESETS)}.", "VALIDATION_ERROR")
    options = validate_options(body.method, body.options)
    if body.callback_url is not None:
        check_callback(st, body.callback_url)
    with st.db.session() as s:
        owned_scene(s, p, scene_id)
        n_images = s.scalar(select(func.count(Image.id)).where(Image.scene_id == scene_id))
        if n_images == 0:
            raise Problem(409, "The scene has no images yet.", "TOO_FEW_IMAGES", "Upload images first.")
        active = s.scalar(select(func.count(Job.id)).where(Job.owner_id == p.owner_id, Job.state.in_(ACTIVE)))
        if active >= st.settings.limits.owner_max_concurrent_jobs:
            raise Problem(429, f"You have {active} jobs queued or running (the limit).", "RATE_LIMITED",
                          "Wait for a job to finish or cancel one.")
        job = Job(scene_id=scene_id, owner_id=p.owner_id, method=body.method, preset=body.preset, options=options,
                  pool=queue.pool_for(body.method), state="queued", created_at=utcnow(), metrics={}, warnings=[],
                  callback_url=body.callback_url)
        s.add(job)
        s.flush()
        jobstate.add_event(s, job.id, "state", {"state": "queued"})
        out = job_out(job)
    if seed is not None:
        seed(job.id)  # queued in the table, but on no queue yet: no worker can have claimed it
    # after the commit: a worker may claim it at once. With the broker down the job stays queued in the
    # table (the truth) and the workers' queue sweeper enqueues it when the broker is back.
    queue.try_enqueue(st.settings.queue, job.pool, job.id)
    return out


def list_jobs(s: Session, p: Principal, scene_id: str | None, state: str | None, page: Page) -> schemas.JobList:
    q = visible(select(Job), Job, p)
    if scene_id:
        q = q.where(Job.scene_id == scene_id)
    if state:
        q = q.where(Job.state == state)
    rows, total = paged(s, q, Job.created_at.desc(), page)
    return schemas.JobList(items=[job_out(j) for j in rows], total=total)


def get_job(st: AppState, p: Principal, job_id: str) -> schemas.Job:
    return job_out(ensure_job(st.db, p, job_id))


def delete_job(st: AppState, p: Principal, job_id: str) -> None:
    with st.db.session() as s:
        job = owned_job(s, p, job_id)
        if job.state in ACTIVE:
            raise Problem(409, f"The job is {job.state}; cancel it first.", "CONFLICT")
        s.delete(job)
    st.storage.remove_tree(st.storage.job_dir(job_id))
    st.renderers.pop(job_id, None)


def _transition(st: AppState, p: Principal, job_id: str, change: Callable[[], Any]) -> schemas.Job:
    ensure_job(st.db, p, job_id)
    try:
        change()
    except jobstate.TransitionError as e:
        raise Problem(409, str(e), "CONFLICT") from e
    return get_job(st, p, job_id)


def cancel_job(st: AppState, p: Principal, job_id: str) -> schemas.Job:
    """Asks the job to stop (cooperatively, then SIGTERM, then SIGKILL); 409 when it has finished."""
    return _transition(st, p, job_id, lambda: jobstate.request_cancel(st.db, job_id))


def retry_job(st: AppState, p: Principal, job_id: str) -> schemas.Job:
    """Re-queues a failed or canceled job (it resumes from its last checkpoint); 409 otherwise."""
    def requeue() -> None:
        job = jobstate.retry(st.db, job_id)
        queue.try_enqueue(st.settings.queue, job.pool, job.id)

    return _transition(st, p, job_id, requeue)


def job_log(st: AppState, p: Principal, job_id: str) -> str:
    """The job's events (but progress) as lines, then the tail of its process output."""
    with st.db.session() as s:
        owned_job(s, p, job_id)
        events = s.scalars(select(JobEvent).where(JobEvent.job_id == job_id).order_by(JobEvent.id)).all()
        lines = [f"{e.ts.isoformat()} {e.kind} {json.dumps(e.data, default=str)}" for e in events
                 if e.kind != "progress"]
    path = st.storage.job_dir(job_id) / "log.txt"
    text = "\n".join(lines) + "\n"
    if path.exists():
        text += "\n--- process output ---\n" + path.read_text(errors="replace")[-200_000:]
    return text


def list_deliveries(st: AppState, p: Principal, job_id: str) -> schemas.WebhookDeliveryList:
    """The job's webhook deliveries, oldest first, each with its tries."""
    with st.db.session() as s:
        owned_job(s, p, job_id)
        rows = s.scalars(select(WebhookDelivery).where(WebhookDelivery.job_id == job_id)
                         .order_by(WebhookDelivery.created_at, WebhookDelivery.id)).all()
        items = [schemas.WebhookDelivery(
            id=d.id, job_id=d.job_id, event=d.event, url=d.url, status=d.status, attempts=d.attempts or [],
            created_at=_iso(d.created_at), next_attempt_at=_iso(d.next_attempt_at),
            delivered_at=_iso(d.delivered_at)) for d in rows]
    return schemas.WebhookDeliveryList(items=items)


def _events_after(st: AppState, job_id: str, after: int) -> tuple[list[JobEvent], schemas.Job | None, bool]:
    """Up to 500 events after `after`, the job when there were any, and whether the job is finished."""
    with st.db.session() as s:
        rows = s.scalars(select(JobEvent).where(JobEvent.job_id == job_id, JobEvent.id > after)
                         .order_by(JobEvent.id).limit(500)).all()
        job = s.get(Job, job_id)
        snapshot = job_out(job) if (rows and job) else None
        return list(rows), snapshot, job is None or job.state in jobstate.TERMINAL


async def event_stream(st: AppState, job_id: str, after: int,
                       disconnected: Callable[[], Awaitable[bool]]) -> AsyncIterator[str]:
    """Server-sent events: each stored event after `after` (with its id, to resume from), then the job; `end`
    once the job is finished and every event was sent. Polls twice a second; a comment every 15 idle seconds
    keeps proxies from closing the stream."""
    yield "retry: 2000\n\n"
    idle = 0.0
    while not await disconnected():
        rows, snapshot, terminal = _events_after(st, job_id, after)
        for ev in rows:
            after = ev.id
            yield f"id: {ev.id}\nevent: {ev.kind}\ndata: {json.dumps(ev.data, default=str)}\n\n"
        if snapshot is not None:
            yield f"event: job\ndata: {snapshot.model_dump_json()}\n\n"
        if terminal and not rows:
            yield "event: end\ndata: {}\n\n"
            return
        idle = 0.0 if rows else idle + 0.5
        if idle >= 15:
            yield ": keep-alive\n\n"
            idle = 0.0
        await asyncio.sleep(0.5)


CONTINUABLE = ("gaussians",)


def continue_job(st: AppState, p: Principal, job_id: str, body: schemas.ContinueCreate,
                 validate_options: OptionsValidator) -> schemas.Job:
    """"Train longer": a new job on the same scene with the same method, preset and options, seeded with a copy
    of this job's final checkpoint (model/ckpt.pt, which a finished job keeps) and a model/continue.json that
    says how much longer it trains (worker/gaussians/state.py: apply_continuation). 409 unless the job
    succeeded and kept its checkpoint; 422 for a method that cannot continue."""
    src = ensure_job(st.db, p, job_id)
    if src.method not in CONTINUABLE:
        raise Problem(422, f"A {src.method} job cannot be continued.", "VALIDATION_ERROR",
                      f"Train longer works for {', '.join(CONTINUABLE)} jobs.")
    ckpt = st.storage.job_dir(job_id) / "model" / "ckpt.pt"
    if src.state != "succeeded" or not ckpt.is_file():
        raise Problem(409, f"The job is {src.state}" + ("" if ckpt.is_file() else " and has no checkpoint") + ".",
                      "CONFLICT", "Continue a job that succeeded.")
    options = {k: v for k, v in (src.options or {}).items()}
    new = create_job(st, p, src.scene_id, schemas.JobCreate(method=src.method, preset=src.preset, options=options),
                     validate_options, seed=lambda new_id: _seed_from(st, ckpt, new_id, job_id, body))
    return new


def _seed_from(st: AppState, ckpt: Any, new_id: str, from_job: str, body: schemas.ContinueCreate) -> None:
    """The new job's model folder: the finished job's checkpoint (copied, so either may be deleted) and how
    much longer to train, written before the job is queued."""
    import os
    import shutil

    model = st.storage.job_dir(new_id) / "model"
    model.mkdir(parents=True, exist_ok=True)
    tmp = model / ".ckpt.pt.tmp"
    shutil.copyfile(ckpt, tmp)
    os.replace(tmp, model / "ckpt.pt")
    doc = {"from_job": from_job, "seconds": body.seconds}
    if "max_gaussians" in body.model_fields_set:
        doc["max_gaussians"] = body.max_gaussians
    (model / "continue.json").write_text(json.dumps(doc))
