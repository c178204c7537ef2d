"""Jobs: create, list, read, follow (SSE), cancel, retry, delete, log, webhook deliveries."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import PlainTextResponse, Response, StreamingResponse

from server import schemas, tickets
from server.deps import CurrentUser, EventsViewer, PageDep, SessionDep, StateDep
from server.routes.ops import validate_options
from server.services import jobs
from server.services.common import ensure_job

router = APIRouter(tags=["jobs"], responses={429: {}})  # 429: failed-auth rate limit
_JOB = {401: {}, 404: {}, 409: {}}


@router.post("/scenes/{scene_id}/jobs", operation_id="createJob", status_code=201,
             responses={**_JOB, 422: {}, 429: {}})
def create_job(scene_id: str, body: schemas.JobCreate, p: CurrentUser, st: StateDep) -> schemas.Job:
    return jobs.create_job(st, p, scene_id, body, validate_options)


@router.get("/jobs", operation_id="listJobs", responses={401: {}, 422: {}})
def list_jobs(p: CurrentUser, session: SessionDep, page: PageDep, scene_id: str | None = None,
              state: schemas.JobState | None = None) -> schemas.JobList:
    return jobs.list_jobs(session, p, scene_id, state, page)


@router.get("/jobs/{job_id}", operation_id="getJob", response_model=schemas.Job, responses={401: {}, 404: {}})
async def get_job(job_id: str, p: CurrentUser, st: StateDep) -> Response:
    # The hottest endpoint (clients poll it): one primary-key read done on the event loop (well under a
    # millisecond; a threadpool hop costs more than the query under CPU contention), serialised once.
    job = jobs.get_job(st, p, job_id)
    return Response(job.model_dump_json(), media_type="application/json")


@router.delete("/jobs/{job_id}", operation_id="deleteJob", status_code=204, responses=_JOB)
def delete_job(job_id: str, p: CurrentUser, st: StateDep) -> Response:
    jobs.delete_job(st, p, job_id)
    return Response(status_code=204)


@router.post("/jobs/{job_id}/cancel", operation_id="cancelJob", responses=_JOB)
def cancel_job(job_id: str, p: CurrentUser, st: StateDep) -> schemas.Job:
    return jobs.cancel_job(st, p, job_id)


@router.post("/jobs/{job_id}/retry", operation_id="retryJob", responses=_JOB)
def retry_job(job_id: str, p: CurrentUser, st: StateDep) -> schemas.Job:
    return jobs.retry_job(st, p, job_id)


@router.post("/jobs/{job_id}/continue", operation_id="continueJob", status_code=201,
             responses={**_JOB, 422: {}, 429: {}})
def continue_job(job_id: str, body: schemas.ContinueCreate, p: CurrentUser, st: StateDep) -> schemas.Job:
    """Train longer: a new job on the same scene resuming from this finished job's model."""
    return jobs.continue_job(st, p, job_id, body, validate_options)


@router.get("/jobs/{job_id}/events", operation_id="jobEvents", response_class=StreamingResponse,
            responses={200: {"content": {"text/event-stream": {"schema": {"type": "string"}}}}, 401: {}, 404: {}})
async def job_events(job_id: str, request: Request, p: EventsViewer, st: StateDep,
                     last_event_id: Annotated[str | None, Header(alias="Last-Event-ID")] = None,
                     last_event_query: Annotated[str | None, Query(alias="last_event_id",
                                                                   include_in_schema=False)] = None) -> Response:
    """Resumes after the Last-Event-ID header (EventSource sends it on reconnect) or the query parameter.
    Authenticated by the Authorization header, or by `?ticket=` (an `events` ticket for this job)."""
    ensure_job(st.db, p, job_id)
    try:
        after = int(last_event_id or last_event_query or 0)
    except ValueError:
        after = 0
    return StreamingResponse(jobs.event_stream(st, job_id, after, request.is_disconnected),
                             media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


@router.get("/jobs/{job_id}/deliveries", operation_id="listDeliveries", responses={401: {}, 404: {}})
def list_deliveries(job_id: str, p: CurrentUser, st: StateDep) -> schemas.WebhookDeliveryList:
    """The job's webhook deliveries (one per terminal transition, oldest first), each with every try."""
    return jobs.list_deliveries(st, p, job_id)


@router.post("/jobs/{job_id}/tickets", operation_id="createTicket", status_code=201,
             responses={401: {}, 404: {}, 422: {}})
def create_ticket(job_id: str, body: schemas.TicketCreate, p: CurrentUser, st: StateDep,
                  response: Response) -> schemas.Ticket:
    """A 60-second, read-only ticket for one job's stream or events, to put in the URL of a WebSocket or an
    EventSource instead of the bearer token (which only ever travels in the Authorization header)."""
    ensure_job(st.db, p, job_id)
    issued = tickets.issue(st.ticket_key, p, job_id, body.scope)
    response.headers["Cache-Control"] = "no-store"
    return schemas.Ticket(ticket=issued.ticket, expires_at=issued.expires_at, job_id=job_id, scope=issued.scope)


@router.get("/jobs/{job_id}/log", operation_id="jobLog", response_class=PlainTextResponse,
            responses={401: {}, 404: {}})
def job_log(job_id: str, p: CurrentUser, st: StateDep) -> PlainTextResponse:
    return PlainTextResponse(jobs.job_log(st, p, job_id))
