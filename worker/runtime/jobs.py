"""The job state machine. The job row is the source of truth; every transition is a guarded UPDATE
so that two workers (or a worker and the reaper) can never both win."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from worker.runtime import webhooks
from worker.store import Database, Job, JobEvent, utcnow
from worker.store.db import aware

STATES = ("queued", "running", "succeeded", "failed", "canceled")
TERMINAL = frozenset({"succeeded", "failed", "canceled"})
ALLOWED = {
    "queued": {"running", "canceled"},
    "running": {"succeeded", "failed", "canceled", "queued"},  # queued: re-queued by the reaper
    "failed": {"queued"},  # retry
    "canceled": {"queued"},  # retry
    "succeeded": set(),
}
NO_RETRY_CODES = frozenset({"OUT_OF_MEMORY", "CANCELED"})  # retrying would only repeat the failure


class TransitionError(Exception):
    pass


def add_event(s: Session, job_id: str, kind: str, data: dict[str, Any]) -> None:
    s.add(JobEvent(job_id=job_id, ts=utcnow(), kind=kind, data=data))


def _iso(d) -> str | None:
    return d.isoformat() if d else None


def document(job: Job) -> dict[str, Any]:
    """The Job document of the API (GET /api/v1/jobs/{id}) as plain JSON values: what the server answers
    and what a webhook delivery carries. Times are the stored ones; `callback_url` only when set."""
    doc: dict[str, Any] = {
        "id": job.id, "scene_id": job.scene_id, "method": job.method, "preset": job.preset,
        "options": job.options or {}, "state": job.state, "stage": job.stage,
        "progress": float(min(1.0, max(0.0, job.progress or 0.0))), "eta_seconds": job.eta_seconds,
        "attempts": job.attempts, "cancel_requested": bool(job.cancel_requested), "worker_id": job.worker_id,
        "created_at": _iso(job.created_at), "started_at": _iso(job.started_at),
        "finished_at": _iso(job.finished_at), "metrics": job.metrics or {}, "warnings": job.warnings or [],
        "error": job.error}
    if job.callback_url:
        doc["callback_url"] = job.callback_url
    return doc


def _set_state(s: Session, job: Job, new: str, **fields: Any) -> None:
    if new not in ALLOWED[job.state]:
        raise TransitionError(f"job {job.id}: {job.state} -> {new} not allowed")
    old = job.state
    job.state = new
    for k, v in fields.items():
        setattr(job, k, v)
    add_event(s, job.id, "state", {"state": new, "from": old, "error": job.error})
    if new in TERMINAL and job.callback_url:
        # The delivery is written with the transition (the same transaction): every terminal transition,
        # whoever makes it (the worker, the reaper, a cancel), gets exactly one, sent later by a sweeper.
        s.flush()
        s.refresh(job)  # the document as GET /jobs/{id} will read it (the stored times)
        webhooks.enqueue(s, job.id, job.callback_url, new, document(job))


def claim(db: Database, job_id: str, worker_id: str, lease_seconds: float) -> Job | None:
    """queued → running for this worker, atomically. None when another worker won or it was canceled."""
    now = utcnow()
    with db.session() as s:
        res = s.execute(
            update(Job)
            .where(Job.id == job_id, Job.state == "queued", Job.cancel_requested.is_(False))
            .values(state="running", worker_id=worker_id, attempts=Job.attempts + 1,
                    lease_expires_at=now + timedelta(seconds=lease_seconds), started_at=now,
                    stage="starting", error=None)
        )
        if res.rowcount != 1:
            return None
        job = s.get(Job, job_id)
        add_event(s, job_id, "state", {"state": "running", "from": "queued", "worker": worker_id,
                                       "attempt": job.attempts})
        return job


def heartbeat(db: Database, job_id: str, worker_id: str, lease_seconds: float) -> tuple[bool, bool]:
    """Extend the lease. Returns (still_ours, cancel_requested)."""
    with db.session() as s:
        res = s.execute(
            update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.state == "running")
            .values(lease_expires_at=utcnow() + timedelta(seconds=lease_seconds))
        )
        if res.rowcount != 1:
            return False, True
        cancel = s.execute(select(Job.cancel_requested).where(Job.id == job_id)).scalar_one()
        return True, bool(cancel)


def finish(db: Database, job_id: str, worker_id: str, state: str, error: dict | None = None,
           metrics: dict | None = None) -> bool:
    """running → succeeded | failed | canceled, only by the worker that holds the job (fencing)."""
    with db.session() as s:
        job = s.get(Job, job_id, with_for_update=True)
        if job is None or job.state != "running" or job.worker_id != worker_id:
            return False
        merged = dict(job.metrics or {})
        merged.update(metrics or {})
        _set_state(s, job, state, error=error, finished_at=utcnow(), lease_expires_at=None,
                   metrics=merged, progress=1.0 if state == "succeeded" else job.progress, eta_seconds=None)
        return True


def request_cancel(db: Database, job_id: str) -> Job:
    with db.session() as s:
        job = s.get(Job, job_id, with_for_update=True)
        if job.state in TERMINAL:
            raise TransitionError(f"job is {job.state}")
        job.cancel_requested = True
        if job.state == "queued":
            _set_state(s, job, "canceled", finished_at=utcnow(),
                       error={"code": "CANCELED", "message": "Canceled before it started.", "hint": ""})
        else:
            add_event(s, job.id, "log", {"message": "cancel requested"})
        return job


def retry(db: Database, job_id: str) -> Job:
    with db.session() as s:
        job = s.get(Job, job_id, with_for_update=True)
        if job.state not in ("failed", "canceled"):
            raise TransitionError(f"job is {job.state}; only failed or canceled jobs can be retried")
        _set_state(s, job, "queued", cancel_requested=False, error=None, finished_at=None, worker_id=None,
                   progress=0.0, stage=None, attempts=0)
        return job


def reap(db: Database, max_attempts: int) -> list[tuple[str, str]]:
    """Running jobs whose lease expired: re-queue (bounded), else fail WORKER_LOST.
    Returns [(job_id, pool)] that must be put back on the queue."""
    now = utcnow()
    requeue: list[tuple[str, str]] = []
    with db.session() as s:
        stale = s.scalars(select(Job).where(Job.state == "running", Job.lease_expires_at < now)).all()
        for job in stale:
            if aware(job.lease_expires_at) >= now:
                continue
            if job.cancel_requested:
                _set_state(s, job, "canceled", finished_at=now, lease_expires_at=None,
                           error={"code": "CANCELED", "message": "Canceled (its worker was lost).", "hint": ""})
            elif job.attempts >= max_attempts:
                _set_state(s, job, "failed", finished_at=now, lease_expires_at=None,
                           error={"code": "WORKER_LOST",
                                  "message": f"The worker stopped answering {job.attempts} times.",
                                  "hint": "Check the workers' logs and memory; retry the job."})
            else:
                _set_state(s, job, "queued", worker_id=None, lease_expires_at=None, stage="requeued")
                add_event(s, job.id, "log", {"message": f"lease expired (worker {job.worker_id} lost); re-queued"})
                requeue.append((job.id, job.pool))
    return requeue


def queued(db: Database) -> list[tuple[str, str]]:
    """[(job_id, pool)] of every queued job, oldest first: what the queue should hold."""
    with db.session() as s:
        return [(i, p) for i, p in s.execute(select(Job.id, Job.pool).where(Job.state == "queued")
                                              .order_by(Job.created_at)).all()]


def note(db: Database, job_id: str, message: str) -> None:
    """A log event on the job (what the runtime did to it)."""
    with db.session() as s:
        add_event(s, job_id, "log", {"message": message})
