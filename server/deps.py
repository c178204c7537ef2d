"""Typed dependencies for the routes (`def route(user: CurrentUser, session: SessionDep)`).

The cheap ones are async so that FastAPI calls them on the event loop: a sync dependency costs a threadpool
hop, and the polled routes (a job's status, its artifacts) are kept free of those.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Query, Request
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection

from server import tickets
from server.app import AppState
from server.auth import Principal, authenticate, bearer, require_operator
from server.problems import Problem
from server.services.common import Page
from worker.settings import Settings


async def get_state(conn: HTTPConnection) -> AppState:
    return conn.app.state.pf


StateDep = Annotated[AppState, Depends(get_state)]


async def get_settings(st: StateDep) -> Settings:
    return st.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]


def get_session(st: StateDep) -> Iterator[Session]:
    """One transaction around the route function: committed before the response is sent, rolled back if
    the route raises. For routes whose work is one transaction; the others open their own sessions."""
    with st.db.session() as s:
        yield s


SessionDep = Annotated[Session, Depends(get_session, scope="function")]

CurrentUser = Annotated[Principal, Depends(authenticate)]


TICKET_QUERY = Query(description="A ticket from POST /api/v1/jobs/{job_id}/tickets with scope `events`, for "
                                 "clients that cannot send the Authorization header (EventSource).")


async def events_viewer(request: Request, job_id: str,
                        ticket: Annotated[str | None, TICKET_QUERY] = None) -> Principal:
    """The caller of a job's event stream: by the Authorization header, or else by an `events` ticket for
    this job (401 TICKET_INVALID / TICKET_EXPIRED otherwise)."""
    if ticket is None or bearer(request.headers.get("authorization", "")):
        return await authenticate(request)
    return await ticket_principal(request.app.state.pf, request, ticket, job_id, "events")


async def ticket_principal(st: AppState, request: Request, ticket: str, job_id: str, scope: str) -> Principal:
    client = request.client.host if request.client else "?"
    if st.auth_limiter.blocked(client):
        raise Problem(429, "Too many failed authentications; wait a minute.", "RATE_LIMITED",
                      headers={"Retry-After": "60"})
    try:
        claims = tickets.verify(st.ticket_key, ticket, job_id, scope)
    except tickets.TicketError as e:
        st.auth_limiter.fail(client)
        raise Problem(401, e.detail, e.code, tickets.HINT, headers={"WWW-Authenticate": "Bearer"}) from None
    p = await run_in_threadpool(tickets.principal, st.db, claims)
    if p is None:
        st.auth_limiter.fail(client)
        raise Problem(401, "The token the ticket was issued through is revoked.", "TICKET_INVALID", tickets.HINT,
                      headers={"WWW-Authenticate": "Bearer"})
    return p


EventsViewer = Annotated[Principal, Depends(events_viewer)]


async def get_operator(user: CurrentUser) -> Principal:
    require_operator(user)
    return user


OperatorUser = Annotated[Principal, Depends(get_operator)]


async def get_page(limit: Annotated[int, Query(ge=1, le=500)] = 100,
                   offset: Annotated[int, Query(ge=0, le=1_000_000_000)] = 0) -> Page:
    return Page(limit, offset)


PageDep = Annotated[Page, Depends(get_page)]
