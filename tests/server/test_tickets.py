"""No secrets where they leak: tokens never in URLs (stream tickets instead), none in the access log, and the
security headers on every response."""

from __future__ import annotations

import asyncio
import base64
import json
import re
import time

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from starlette.websockets import WebSocketDisconnect

from worker.store import Database, Job, Owner, utcnow


def make_job(db: Database, client: TestClient, headers: dict, owner: str, state: str = "failed") -> str:
    """A finished job of `owner` (stored directly: nothing is queued or run)."""
    scene = client.post("/api/v1/scenes", json={"name": "s"}, headers=headers).json()
    with db.session() as s:
        owner_id = s.scalars(select(Owner.id).where(Owner.name == owner)).one()
        job = Job(scene_id=scene["id"], owner_id=owner_id, method="sfm", preset="balanced", options={}, pool="cpu",
                  state=state, created_at=utcnow(), finished_at=utcnow(), metrics={}, warnings=[])
        s.add(job)
        s.flush()
        return job.id


@pytest.fixture
def alice(make_token):
    return {"Authorization": f"Bearer {make_token('alice')}"}


@pytest.fixture
def bob(make_token):
    return {"Authorization": f"Bearer {make_token('bob')}"}


def ticket(client: TestClient, headers: dict, job_id: str, scope: str) -> str:
    r = client.post(f"/api/v1/jobs/{job_id}/tickets", json={"scope": scope}, headers=headers)
    assert r.status_code == 201, r.text
    return r.json()["ticket"]


def events(client: TestClient, url: str, headers: dict | None = None) -> tuple[int, list[str], dict]:
    """(status, the event names up to `end`, the problem when refused) of one SSE request."""
    with client.stream("GET", url, headers=headers or {}) as r:
        if r.status_code != 200:
            r.read()
            return r.status_code, [], r.json()
        kinds = []
        for line in r.iter_lines():
            if line.startswith("event: "):
                kinds.append(line[7:])
                if line == "event: end":
                    break
        return 200, kinds, {}


def ws_close_code(client: TestClient, url: str, headers: dict | None = None) -> int | None:
    """None when the WebSocket is accepted, else the code it was closed with."""
    try:
        with client.websocket_connect(url, headers=headers or {}):
            return None
    except WebSocketDisconnect as e:
        return e.code


# ------------------------------------------------------------------------------------------------ tickets

def test_ticket_is_issued_by_header_and_is_not_a_token(client, app, alice):
    job = make_job(app.state.pf.db, client, alice, "alice")
    before = time.time()
    r = client.post(f"/api/v1/jobs/{job}/tickets", json={"scope": "stream"}, headers=alice)
    assert r.status_code == 201 and r.headers["cache-control"] == "no-store"
    body = r.json()
    assert set(body) == {"ticket", "expires_at", "job_id", "scope"}
    assert body["job_id"] == job and body["scope"] == "stream"
    from datetime import datetime

    ttl = datetime.fromisoformat(body["expires_at"]).timestamp() - before
    assert 55 <= ttl <= 61
    t = body["ticket"]
    assert t.startswith("pft_") and alice["Authorization"][7:] not in t
    # Not a bearer token anywhere, not accepted as a query parameter on other routes.
    assert client.get(f"/api/v1/jobs/{job}", headers={"Authorization": f"Bearer {t}"}).status_code == 401
    assert client.get(f"/api/v1/jobs/{job}?ticket={t}").status_code == 401
    assert client.post(f"/api/v1/jobs/{job}/tickets", json={"scope": "stream"},
                       headers={"Authorization": f"Bearer {t}"}).status_code == 401
    # Only by the header: no header, no ticket; an unknown scope is invalid.
    assert client.post(f"/api/v1/jobs/{job}/tickets", json={"scope": "stream"}).status_code == 401
    assert client.post(f"/api/v1/jobs/{job}/tickets", json={"scope": "admin"}, headers=alice).status_code == 422


def test_tickets_open_the_websocket_and_the_events_of_their_job_only(client, app, alice):
    db = app.state.pf.db
    job, other = make_job(db, client, alice, "alice"), make_job(db, client, alice, "alice")
    stream_t, events_t = ticket(client, alice, job, "stream"), ticket(client, alice, job, "events")

    with client.websocket_connect(f"/api/v1/jobs/{job}/stream?ticket={stream_t}") as ws:
        ws.send_text(json.dumps({"pose": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 3, 0, 0, 0, 1], "w": 32, "h": 24,
                                 "seq": 7}))
        reply = json.loads(ws.receive_text())
        assert reply["seq"] == 7  # answered (here: the job has nothing to render yet)
    status, kinds, _ = events(client, f"/api/v1/jobs/{job}/events?ticket={events_t}")
    assert status == 200 and kinds[-1] == "end"
    # A ticket is reusable until it expires (EventSource reconnects with the same URL).
    assert events(client, f"/api/v1/jobs/{job}/events?ticket={events_t}")[0] == 200

    # Another job of the same owner: refused.
    assert ws_close_code(client, f"/api/v1/jobs/{other}/stream?ticket={stream_t}") == 4401
    status, _, problem = events(client, f"/api/v1/jobs/{other}/events?ticket={events_t}")
    assert status == 401 and problem["code"] == "TICKET_INVALID" and "another job" in problem["detail"]
    # The other purpose: refused.
    assert ws_close_code(client, f"/api/v1/jobs/{job}/stream?ticket={events_t}") == 4401
    assert events(client, f"/api/v1/jobs/{job}/events?ticket={stream_t}")[0] == 401
    # Garbage: refused; the header alone still works, as before.
    assert ws_close_code(client, f"/api/v1/jobs/{job}/stream?ticket=pft_x.y") == 4401
    assert events(client, f"/api/v1/jobs/{job}/events?ticket=nope")[0] == 401
    assert ws_close_code(client, f"/api/v1/jobs/{job}/stream", headers=alice) is None
    assert events(client, f"/api/v1/jobs/{job}/events", headers=alice)[0] == 200


def test_expired_ticket_is_refused(client, app, alice):
    from server import tickets
    from server.auth import lookup

    st = app.state.pf
    job = make_job(st.db, client, alice, "alice")
    p = lookup(st.db, alice["Authorization"][7:])
    old = tickets.issue(st.ticket_key, p, job, "events", now=time.time() - tickets.TTL_SECONDS - 2).ticket
    fresh = tickets.issue(st.ticket_key, p, job, "events", now=time.time() - tickets.TTL_SECONDS + 5).ticket
    status, _, problem = events(client, f"/api/v1/jobs/{job}/events?ticket={old}")
    assert status == 401 and problem["code"] == "TICKET_EXPIRED" and "tickets" in problem["hint"]
    assert events(client, f"/api/v1/jobs/{job}/events?ticket={fresh}")[0] == 200
    stream_old = tickets.issue(st.ticket_key, p, job, "stream", now=time.time() - tickets.TTL_SECONDS - 2).ticket
    assert ws_close_code(client, f"/api/v1/jobs/{job}/stream?ticket={stream_old}") == 4401


def test_tickets_are_bound_to_their_owner_and_token(client, app, alice, bob):
    from server.auth import list_tokens, revoke_token

    db = app.state.pf.db
    bobs = make_job(db, client, bob, "bob")
    # Alice cannot get a ticket for Bob's job (it answers 404 like every id she may not see).
    r = client.post(f"/api/v1/jobs/{bobs}/tickets", json={"scope": "events"}, headers=alice)
    assert r.status_code == 404 and r.json()["code"] == "NOT_FOUND"
    t = ticket(client, bob, bobs, "events")
    # Rewriting a ticket's claims (its owner, its job) breaks its signature.
    body, sig = t[4:].split(".")
    claims = json.loads(base64.urlsafe_b64decode(body + "=" * (-len(body) % 4)))
    with db.session() as s:
        alice_id = s.scalars(select(Owner.id).where(Owner.name == "alice")).one()
    forged = "pft_" + base64.urlsafe_b64encode(json.dumps({**claims, "o": alice_id}).encode()).decode().rstrip("=")
    assert events(client, f"/api/v1/jobs/{bobs}/events?ticket={forged}.{sig}")[0] == 401
    assert events(client, f"/api/v1/jobs/{bobs}/events?ticket={t}")[0] == 200
    # A ticket dies with the token it was issued through.
    (row,) = [x for x in list_tokens(db) if x["owner"] == "bob"]
    assert revoke_token(db, row["id"])
    status, _, problem = events(client, f"/api/v1/jobs/{bobs}/events?ticket={t}")
    assert status == 401 and problem["code"] == "TICKET_INVALID"


def test_operator_tickets_for_other_owners_jobs(client, app, alice, make_token):
    op = {"Authorization": f"Bearer {make_token('ops', role='operator')}"}
    job = make_job(app.state.pf.db, client, alice, "alice")
    t = ticket(client, op, job, "stream")
    assert ws_close_code(client, f"/api/v1/jobs/{job}/stream?ticket={t}") is None


# --------------------------------------------------------------------------------------- tokens in URLs

def test_access_token_in_a_url_is_refused_everywhere(client, app, alice):
    token = alice["Authorization"][7:]
    job = make_job(app.state.pf.db, client, alice, "alice")
    for url in ("/api/v1/scenes", f"/api/v1/jobs/{job}", "/healthz", "/"):
        r = client.get(f"{url}?access_token={token}")
        assert r.status_code == 401, url
        assert r.headers["content-type"].startswith("application/problem+json")
        p = r.json()
        assert p["code"] == "TOKEN_IN_URL" and "Authorization" in p["hint"] and "ticket" in p["hint"]
        assert token not in r.text
    # Even alongside a valid header, and with any case or encoding of the name.
    assert client.get(f"/api/v1/scenes?access_token={token}", headers=alice).status_code == 401
    assert client.get(f"/api/v1/scenes?limit=5&ACCESS%5FTOKEN={token}").status_code == 401
    # The SSE and the WebSocket.
    status, _, problem = events(client, f"/api/v1/jobs/{job}/events?access_token={token}")
    assert status == 401 and problem["code"] == "TOKEN_IN_URL"
    assert ws_close_code(client, f"/api/v1/jobs/{job}/stream?access_token={token}") == 4401
    assert ws_close_code(client, f"/api/v1/jobs/{job}/stream?access_token={token}", headers=alice) == 4401
    # The header still works.
    assert client.get("/api/v1/scenes", headers=alice).status_code == 200


# ---------------------------------------------------------------------------------------------- headers

def _assert_strict(r: httpx.Response) -> None:
    csp = r.headers["content-security-policy"]
    directives = dict(d.strip().split(" ", 1) for d in csp.split(";"))
    assert directives["script-src"] == "'self' 'wasm-unsafe-eval'"
    assert directives["default-src"] == "'self'" and directives["object-src"] == "'none'"
    assert directives["frame-ancestors"] == "'none'" and "unsafe-inline" not in csp
    assert "blob:" in directives["worker-src"]
    assert r.headers["x-content-type-options"] == "nosniff"
    assert r.headers["referrer-policy"] == "no-referrer"
    assert r.headers["x-frame-options"] == "DENY"


def test_security_headers_on_every_response(client, alice):
    for r in (client.get("/"), client.get("/jobs/123"), client.get("/healthz"), client.get("/api/v1/scenes"),
              client.get("/api/v1/scenes", headers=alice), client.get("/api/v1/nope", headers=alice),
              client.get("/api/openapi.json"), client.get("/api/v1/scenes?access_token=pf_x")):
        _assert_strict(r)
    docs = client.get("/api/docs")
    assert docs.status_code == 200 and "cdn.jsdelivr.net" in docs.headers["content-security-policy"]
    assert docs.headers["x-frame-options"] == "DENY"


def test_an_unhandled_error_carries_the_headers_too(app):
    def boom():
        raise RuntimeError("boom")

    app.add_api_route("/api/v1/boom-for-test", boom, include_in_schema=False)
    app.router.routes.insert(0, app.router.routes.pop())  # ahead of the web client's catch-all
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.get("/api/v1/boom-for-test")
    assert r.status_code == 500 and r.json()["code"] == "INTERNAL"
    _assert_strict(r)


def test_framing_is_a_per_path_choice():
    from starlette.applications import Starlette
    from starlette.responses import PlainTextResponse
    from starlette.routing import Route

    from server.security import HeaderPolicy, SecurityHeaders

    ok = lambda _: PlainTextResponse("ok")  # noqa: E731
    toy = Starlette(routes=[Route("/embed/{x}", ok), Route("/mine/{x}", ok), Route("/other", ok)])
    toy.add_middleware(SecurityHeaders, policy=HeaderPolicy(framing={"/embed/": "*", "/mine/": "'self'"}))
    with TestClient(toy) as c:
        embed, mine, other = c.get("/embed/1"), c.get("/mine/1"), c.get("/other")
    assert "frame-ancestors *" in embed.headers["content-security-policy"] and "x-frame-options" not in embed.headers
    assert mine.headers["x-frame-options"] == "SAMEORIGIN"
    assert "frame-ancestors 'none'" in other.headers["content-security-policy"]
    assert other.headers["x-frame-options"] == "DENY"
    assert embed.headers["x-content-type-options"] == "nosniff"


# ------------------------------------------------------------------------------------------------- logs

def test_log_filter_redacts_tokens_and_tickets():
    import logging

    from server.security import RedactSecrets

    rec = logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
                            ("1.2.3.4:5", "GET", "/api/v1/jobs/j/events?ticket=pft_abc.def&x=1", "1.1", 200),
                            None)
    RedactSecrets().filter(rec)
    assert rec.args[2] == "/api/v1/jobs/j/events?ticket=***&x=1" and rec.args[4] == 200
    rec = logging.LogRecord("uvicorn.error", logging.INFO, __file__, 1, "x /s?access_token=pf_secretsecret %s",
                            ("Bearer pf_anothersecret1",), None)
    RedactSecrets().filter(rec)
    assert "secret" not in rec.getMessage()


def test_live_server_log_holds_no_token_or_ticket(live_server):
    """A WebSocket viewer (and an SSE follower, and a client that puts its token in a URL) against a real
    `photofield serve`; then the server's own log is searched for the token and the tickets."""
    import websockets

    url, token = live_server.url, live_server.token
    log = live_server.data_dir.parent / f"server-{url.rsplit(':', 1)[1]}.log"
    h = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=url, headers=h, timeout=60) as c:
        scene = c.post("/api/v1/scenes", json={"name": "log"}).json()
        owner_id = c.get("/api/v1/info").json()["owner"]["id"]
        db = Database(f"sqlite:///{(live_server.data_dir / 'photofield.db').resolve()}")
        with db.session() as s:
            job = Job(scene_id=scene["id"], owner_id=owner_id, method="sfm", preset="balanced", options={},
                      pool="cpu", state="failed", created_at=utcnow(), finished_at=utcnow(), metrics={},
                      warnings=[])
            s.add(job)
            s.flush()
            job_id = job.id
        db.dispose()
        stream_t = c.post(f"/api/v1/jobs/{job_id}/tickets", json={"scope": "stream"}).json()["ticket"]
        events_t = c.post(f"/api/v1/jobs/{job_id}/tickets", json={"scope": "events"}).json()["ticket"]
        with httpx.Client(base_url=url, timeout=60) as anon:
            refused = anon.get(f"/api/v1/scenes?access_token={token}")
            assert refused.status_code == 401 and refused.json()["code"] == "TOKEN_IN_URL"
            with anon.stream("GET", f"/api/v1/jobs/{job_id}/events?ticket={events_t}") as r:
                assert r.status_code == 200
                assert any(line == "event: end" for line in r.iter_lines())

    async def view() -> dict:
        ws_url = url.replace("http://", "ws://") + f"/api/v1/jobs/{job_id}/stream?ticket={stream_t}"
        async with websockets.connect(ws_url) as ws:
            await ws.send(json.dumps({"pose": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 3, 0, 0, 0, 1], "w": 32, "h": 24,
                                      "seq": 1}))
            return json.loads(await asyncio.wait_for(ws.recv(), 60))

    assert asyncio.run(view())["seq"] == 1

    async def refused_ws() -> int:
        ws_url = url.replace("http://", "ws://") + f"/api/v1/jobs/{job_id}/stream?access_token={token}"
        try:
            async with websockets.connect(ws_url) as ws:
                await ws.recv()
        except websockets.InvalidStatus as e:
            return e.response.status_code
        except websockets.ConnectionClosed as e:
            return e.rcvd.code if e.rcvd else 0
        return 0

    assert asyncio.run(refused_ws()) in (403, 4401)
    deadline = time.monotonic() + 10
    text = ""
    while time.monotonic() < deadline:  # the access log line of the stream is written when it closes
        text = log.read_text(errors="replace")
        if f"/api/v1/jobs/{job_id}/stream?ticket=***" in text and "/api/v1/scenes?access_token=***" in text:
            break
        time.sleep(0.3)
    assert f"/api/v1/jobs/{job_id}/stream?ticket=***" in text, text[-3000:]
    assert f"/api/v1/jobs/{job_id}/events?ticket=***" in text, text[-3000:]
    assert "/api/v1/scenes?access_token=***" in text, text[-3000:]
    for secret in (token, stream_t, events_t, stream_t.split(".")[1], events_t.split(".")[1]):
        assert secret not in text
    assert not re.search(r"pft?_[A-Za-z0-9]{8}", text), "something shaped like a token or ticket was logged"
