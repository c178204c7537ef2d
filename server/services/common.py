"""Ownership and paging shared by the services. Another owner's ids answer 404; operators see every owner's."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session

from server import tickets
from server.app import AppState
from server.auth import Principal, lookup
from server.problems import Problem
from worker.store import Database, Job, Scene, Upload

_LISTS = {Scene: "List your scenes with GET /api/v1/scenes.", Job: "List your jobs with GET /api/v1/jobs.",
          Upload: None}


def owned(s: Session, p: Principal, model: type, row_id: str) -> Any:
    """The row of `model` with this id if the caller may see it, else a 404 problem."""
    row = s.get(model, row_id)
    if row is None or (row.owner_id != p.owner_id and not p.operator):
        raise Problem(404, f"No {model.__name__.lower()} {row_id}.", "NOT_FOUND", _LISTS[model])
    return row


def owned_scene(s: Session, p: Principal, scene_id: str) -> Scene:
    return owned(s, p, Scene, scene_id)


def owned_job(s: Session, p: Principal, job_id: str) -> Job:
    return owned(s, p, Job, job_id)


def ensure_scene(db: Database, p: Principal, scene_id: str) -> None:
    """A 404 problem unless the caller may see the scene (in a transaction of its own)."""
    with db.session() as s:
        owned_scene(s, p, scene_id)


def ensure_job(db: Database, p: Principal, job_id: str) -> Job:
    """The job (detached) if the caller may see it, else a 404 problem."""
    with db.session() as s:
        return owned_job(s, p, job_id)


@dataclass(frozen=True)
class Page:
    limit: int
    offset: int


def visible(q: Select, model: type, p: Principal) -> Select:
    return q if p.operator else q.where(model.owner_id == p.owner_id)


def paged(s: Session, q: Select, order_by: Any, page: Page) -> tuple[list[Any], int]:
    """One page of the query's rows, and how many rows the whole query has."""
    total = s.scalar(select(func.count()).select_from(q.subquery()))
    rows = s.scalars(q.order_by(order_by).limit(page.limit).offset(page.offset)).all()
    return list(rows), int(total or 0)


def stream_access(st: AppState, job_id: str, token: str = "", ticket: str = "") -> tuple[int | None, str]:
    """For a WebSocket, which cannot answer a problem: (None, the job's method) when the bearer token (from
    the header) or else the `stream` ticket for this job may see the job; else the close code (4401 without
    a valid token or ticket, 4404 for a job it may not see) and ""."""
    principal = None
    if token:
        principal = lookup(st.db, token)
    elif ticket:
        try:
            principal = tickets.principal(st.db, tickets.verify(st.ticket_key, ticket, job_id, "stream"))
        except tickets.TicketError:
            principal = None
    with st.db.session() as s:
        job = s.get(Job, job_id)
        allowed = principal is not None and job is not None and (
            job.owner_id == principal.owner_id or principal.operator)
        method = job.method if job else ""
    if not allowed:
        return (4404 if principal else 4401), ""
    return None, method
