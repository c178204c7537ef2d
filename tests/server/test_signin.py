"""First start: `photofield serve` prints a one-time sign-in link while no owner exists; its code (not a
token, stored hashed) trades once, within 10 minutes, for a bearer token."""

from __future__ import annotations

import re
from datetime import timedelta

import httpx
from sqlalchemy import select

from server import signin
from server.app import WEB_DIST
from server.launch import start_server
from worker.store import SigninCode, utcnow


def test_code_works_once(client, app):
    db = app.state.pf.db
    assert not signin.has_owner(db)
    code = signin.create_code(db)
    with db.session() as s:
        row = s.scalars(select(SigninCode)).one()
        assert code not in row.code_hash and row.used_at is None
        assert timedelta(minutes=9) < row.expires_at - row.created_at <= timedelta(minutes=10)
    r = client.post("/api/v1/auth/exchange", json={"code": code})
    assert r.status_code == 200 and r.headers["cache-control"] == "no-store", r.text
    body = r.json()
    assert body["token"].startswith("pf_") and body["token"] != code and body["role"] == "operator"
    info = client.get("/api/v1/info", headers={"Authorization": f"Bearer {body['token']}"})
    assert info.status_code == 200 and info.json()["owner"]["name"] == body["owner"]
    assert signin.has_owner(db)
    again = client.post("/api/v1/auth/exchange", json={"code": code})
    assert again.status_code == 401 and again.json()["code"] == "SIGNIN_CODE_INVALID"
    # The code is no bearer token either.
    assert client.get("/api/v1/info", headers={"Authorization": f"Bearer {code}"}).status_code == 401


def test_expired_and_unknown_codes_are_refused(client, app):
    db = app.state.pf.db
    code = signin.create_code(db)
    with db.session() as s:
        s.scalars(select(SigninCode)).one().expires_at = utcnow() - timedelta(seconds=1)
    assert client.post("/api/v1/auth/exchange", json={"code": code}).status_code == 401
    assert client.post("/api/v1/auth/exchange", json={"code": "nope"}).status_code == 401
    assert client.post("/api/v1/auth/exchange", json={"code": ""}).status_code == 422
    assert not signin.has_owner(db)


def test_serve_prints_the_link_while_there_is_no_owner(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    srv = start_server(data, workers=0)
    try:
        log = (tmp_path / f"server-{srv.url.rsplit(':', 1)[1]}.log").read_text()
        m = re.search(r"(http://127\.0\.0\.1:\d+)/signin\?code=([A-Za-z0-9_\-]+)", log)
        assert m and m.group(1) == srv.url, log[-2000:]
        code = m.group(2)
        # The page exchanges it (the sign-in page's request), once.
        r = httpx.post(srv.url + "/api/v1/auth/exchange", json={"code": code})
        assert r.status_code == 200, r.text
        token = r.json()["token"]
        assert httpx.get(srv.url + "/api/v1/info", headers={"Authorization": f"Bearer {token}"},
                         timeout=120).status_code == 200
        assert httpx.post(srv.url + "/api/v1/auth/exchange", json={"code": code}).status_code == 401
        # The link's page is the web client (when it is built: tests/server/test_browser.py signs in by it).
        if (WEB_DIST / "index.html").exists():
            page = httpx.get(f"{srv.url}/signin?code=x", timeout=60)
            assert page.status_code == 200 and "html" in page.headers["content-type"]
    finally:
        srv.stop()
    # The access log keeps no code; a second start with an owner prints no link.
    log = (tmp_path / f"server-{srv.url.rsplit(':', 1)[1]}.log").read_text()
    assert code not in log.split("/signin?code=" + code, 1)[1]
    again = start_server(data, workers=0)
    try:
        log2 = (tmp_path / f"server-{again.url.rsplit(':', 1)[1]}.log").read_text()
        assert "/signin?code=" not in log2
    finally:
        again.stop()
