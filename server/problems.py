"""RFC 9457 problem+json errors with a stable `code`."""

from __future__ import annotations

from typing import Any

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from worker.errors import HINTS

TITLES = {400: "Bad Request", 401: "Unauthorized", 403: "Forbidden", 404: "Not Found", 405: "Method Not Allowed",
          409: "Conflict", 413: "Content Too Large", 416: "Range Not Satisfiable", 422: "Unprocessable Content",
          429: "Too Many Requests", 500: "Internal Server Error", 503: "Service Unavailable",
          507: "Insufficient Storage"}
DEFAULT_CODES = {400: "BAD_REQUEST", 401: "UNAUTHORIZED", 403: "FORBIDDEN", 404: "NOT_FOUND",
                 405: "METHOD_NOT_ALLOWED", 409: "CONFLICT", 413: "UPLOAD_TOO_LARGE", 416: "RANGE_NOT_SATISFIABLE",
                 422: "VALIDATION_ERROR", 429: "RATE_LIMITED", 500: "INTERNAL", 503: "NOT_READY", 507: "DISK_FULL"}


class Problem(Exception):
    def __init__(self, status: int, detail: str, code: str | None = None, hint: str | None = None,
                 headers: dict[str, str] | None = None, **extra: Any):
        self.status, self.detail = status, detail
        self.code = code or DEFAULT_CODES.get(status, "ERROR")
        self.hint = hint if hint is not None else HINTS.get(self.code)
        self.headers, self.extra = headers, extra


def problem_response(status: int, detail: str, code: str, hint: str | None = None,
                     headers: dict[str, str] | None = None, **extra: Any) -> JSONResponse:
    body: dict[str, Any] = {"type": f"https://photofield.dev/problems/{code.lower()}",
                            "title": TITLES.get(status, "Error"), "status": status, "detail": detail, "code": code}
    if hint:
        body["hint"] = hint
    body.update(extra)
    return JSONResponse(body, status_code=status, media_type="application/problem+json", headers=headers)


async def on_problem(_: Request, exc: Problem) -> JSONResponse:
    return problem_response(exc.status, exc.detail, exc.code, exc.hint, exc.headers, **exc.extra)


async def on_http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
    code = DEFAULT_CODES.get(exc.status_code, "ERROR")
    return problem_response(exc.status_code, str(exc.detail), code, headers=getattr(exc, "headers", None))


async def on_validation(_: Request, exc: RequestValidationError) -> JSONResponse:
    errors = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
              for e in exc.errors()]
    return problem_response(422, "The request is not valid.", "VALIDATION_ERROR", errors=errors)


async def on_unhandled(request: Request, exc: Exception) -> JSONResponse:
    import logging

    logging.getLogger("photofield.server").exception("unhandled error")
    # This answer is made outside the middleware stack, so it adds the security headers itself.
    policy = getattr(getattr(request.app.state, "pf", None), "header_policy", None)
    headers = policy.as_dict(request.url.path) if policy else None
    return problem_response(500, "An unexpected error occurred.", "INTERNAL", "Report the request time and path.",
                            headers=headers)


def database_unreachable(exc: BaseException) -> bool:
    """A lost or refused database connection (a restart, a failover), as opposed to a bad query."""
    from sqlalchemy import exc as sa

    return isinstance(exc, (sa.OperationalError, sa.InterfaceError)) or (
        isinstance(exc, sa.DBAPIError) and bool(exc.connection_invalidated))


async def on_database_error(request: Request, exc: Exception) -> JSONResponse:
    """503 with Retry-After while the database cannot be reached: the client should retry, nothing is lost
    (the pool's pre-ping reconnects once it is back). Other database errors stay 500s."""
    if not database_unreachable(exc):
        return await on_unhandled(request, exc)
    import logging

    logging.getLogger("photofield.server").warning("database unreachable: %s", str(exc).splitlines()[0][:200])
    return problem_response(503, "The database is unreachable; retry shortly.", "DATABASE_UNAVAILABLE",
                            "The service's database is restarting or unreachable; retry in a few seconds.",
                            headers={"Retry-After": "5"})
