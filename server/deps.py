"""Typed dependencies for the routes (`def route(user: CurrentUser, session: SessionDep)`).

The cheap ones are async so that FastAPI calls them on the event loop: a sync dependency costs a threadpool
hop, and the polled routes (a job's status, its artifacts) are kept free of those.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Query
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from server.app import AppState
from server.auth import Principal, authenticate, require_operator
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


async def get_operator(user: CurrentUser) -> Principal:
    require_operator(user)
    return user


OperatorUser = Annotated[Principal, Depends(get_operator)]


async def get_page(limit: Annotated[int, Query(ge=1, le=500)] = 100,
                   offset: Annotated[int, Query(ge=0, le=1_000_000_000)] = 0) -> Page:
    return Page(limit, offset)


PageDep = Annotated[Page, Depends(get_page)]
