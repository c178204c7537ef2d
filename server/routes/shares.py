"""Share links: the owner's routes under /api/v1 (make, list, revoke) and the share's own surface under /s/
(the viewer page, its embed snippet, the job's summary, public artifacts, renders, the frame stream)."""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request, WebSocket
from fastapi.responses import FileResponse, HTMLResponse, Response

from server import schemas
from server.deps import CurrentUser, StateDep
from server.routes.artifacts import _BINARY, file_response
from server.routes.stream import _FrameStream
from server.services import shares

router = APIRouter(tags=["shares"], responses={429: {}})  # 429: failed-auth rate limit
public = APIRouter(prefix="/s/{share}", tags=["shares"])  # authenticated by the share in the path only
_NO_STORE = {"Cache-Control": "no-store"}


@router.post("/jobs/{job_id}/shares", operation_id="createShare", status_code=201,
             responses={401: {}, 404: {}, 422: {}})
def create_share(job_id: str, body: schemas.ShareCreate, p: CurrentUser, st: StateDep, request: Request,
                 response: Response) -> schemas.ShareCreated:
    """The secret is in this answer only: the server keeps its SHA-256."""
    response.headers["Cache-Control"] = "no-store"
    return shares.create_share(st, p, job_id, body, str(request.base_url))


@router.get("/jobs/{job_id}/shares", operation_id="listShares", responses={401: {}, 404: {}})
def list_shares(job_id: str, p: CurrentUser, st: StateDep) -> schemas.ShareList:
    return shares.list_shares(st, p, job_id)


@router.delete("/jobs/{job_id}/shares/{share_id}", operation_id="revokeShare", status_code=204,
               responses={401: {}, 404: {}})
def revoke_share(job_id: str, share_id: str, p: CurrentUser, st: StateDep) -> Response:
    shares.revoke_share(st, p, job_id, share_id)
    return Response(status_code=204)


@public.get("", operation_id="sharePage", response_class=HTMLResponse,
            responses={200: {"content": {"text/html": {"schema": {"type": "string"}}}}, 404: {}})
def share_page(share: str, st: StateDep) -> Response:
    """The built web client, which opens in share mode on /s/…; 404 once the share is revoked or expired."""
    from server.app import FALLBACK_PAGE, WEB_DIST

    shares.active_share(st, share)
    index = WEB_DIST / "index.html"
    if index.exists():
        return FileResponse(index, media_type="text/html", headers=_NO_STORE)
    return HTMLResponse(FALLBACK_PAGE, headers=_NO_STORE)


@public.get("/embed", operation_id="shareEmbed", responses={404: {}})
def share_embed(share: str, st: StateDep, request: Request,
                width: Annotated[int, Query(ge=100, le=4096)] = 800,
                height: Annotated[int, Query(ge=100, le=4096)] = 600) -> schemas.ShareEmbed:
    return shares.embed(st, share, str(request.base_url), width, height)


@public.get("/api/job", operation_id="sharedJob", responses={404: {}})
def shared_job(share: str, st: StateDep, response: Response) -> schemas.SharedJob:
    response.headers["Cache-Control"] = "no-store"
    return shares.shared_job(st, share)


@public.get("/api/artifacts/{name:path}", operation_id="sharedArtifact", response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": _BINARY}},
                       206: {"description": "Partial content", "content": {"application/octet-stream": _BINARY}},
                       404: {}, 416: {}})
def shared_artifact(share: str, name: str, st: StateDep,
                    range_: Annotated[str | None, Header(alias="range", include_in_schema=False)] = None) -> Response:
    return file_response(shares.shared_artifact(st, share, name), range_)


@public.get("/api/render", operation_id="sharedRender", response_class=Response,
            responses={200: {"content": {"image/jpeg": _BINARY}}, 404: {}, 409: {}})
def shared_render(share: str, pose: str, st: StateDep,
                  w: Annotated[int, Query(ge=16, le=1920)] = 320, h: Annotated[int, Query(ge=16, le=1920)] = 240,
                  fov: Annotated[float, Query(ge=5, le=150)] = 50.0) -> Response:
    return Response(shares.shared_render(st, share, pose, w, h, fov), media_type="image/jpeg", headers=_NO_STORE)


@public.post("/api/tickets", operation_id="createShareTicket", status_code=201, responses={404: {}})
def share_ticket(share: str, body: schemas.ShareTicketCreate, st: StateDep, response: Response) -> schemas.Ticket:
    issued = shares.share_ticket(st, share)
    response.headers["Cache-Control"] = "no-store"
    return schemas.Ticket(ticket=issued.ticket, expires_at=issued.expires_at, job_id=issued.job_id,
                          scope=issued.scope)


@public.websocket("/api/stream")
async def share_stream(websocket: WebSocket, share: str, st: StateDep):
    """Frames of the shared job, as WS /api/v1/jobs/{id}/stream, for a `stream` ticket this share issued
    (`?ticket=`); closed with 4404 when the share is dead, 4401 without a valid ticket."""
    ticket = websocket.query_params.get("ticket") or ""
    close_code, job_id, method = await asyncio.to_thread(shares.stream_share, st, share, ticket)
    if close_code is not None:
        await websocket.close(code=close_code)
        return
    await websocket.accept()
    await _FrameStream(websocket, st, job_id, method).run()
