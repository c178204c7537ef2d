"""POST /api/v1/auth/exchange: a one-time sign-in code (server/signin.py) for a bearer token."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from starlette.concurrency import run_in_threadpool

from server import schemas, signin
from server.deps import StateDep
from server.problems import Problem

router = APIRouter(tags=["auth"])


@router.post("/auth/exchange", operation_id="exchangeSigninCode", responses={401: {}, 429: {}})
async def exchange(body: schemas.SigninExchange, st: StateDep, request: Request,
                   response: Response) -> schemas.SigninToken:
    client = request.client.host if request.client else "?"
    if st.auth_limiter.blocked(client):
        raise Problem(429, "Too many failed authentications; wait a minute.", "RATE_LIMITED",
                      headers={"Retry-After": "60"})
    got = await run_in_threadpool(signin.exchange, st.db, body.code)
    if got is None:
        st.auth_limiter.fail(client)
        raise Problem(401, "This sign-in code is used, expired or unknown.", "SIGNIN_CODE_INVALID",
                      "Restart `photofield serve` for a new link while no owner exists, or create a token with "
                      "`photofield token create NAME`.")
    response.headers["Cache-Control"] = "no-store"
    token, owner, role = got
    return schemas.SigninToken(token=token, owner=owner, role=role)
