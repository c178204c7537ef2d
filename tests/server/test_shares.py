"""Share links: a share opens exactly one job's viewer and public artifacts, nothing else; revoking or
expiry answers 404 at once; the secret is never a token."""

from __future__ import annotations

import json
import re
from datetime import timedelta

import pytest
from fastapi.routing import APIRoute, APIWebSocketRoute, iter_route_contexts
from fastapi.testclient import TestClient
from sqlalchemy import select
from starlette.websockets import WebSocketDisconnect

from worker.store import Artifact, Database, Job, Owner, Share, utcnow

FILES = {  # name -> (relpath, kind, bytes)
    "scene.splat": ("exports/scene.splat", "splat", b"S" * 3200),
    "cameras.json": ("exports/cameras.json", "cameras", b'{"cameras": []}'),
    "mesh.glb": ("exports/mesh.glb", "mesh", b"glTF" + b"\0" * 60),
    "videos/orbit.mp4": ("videos/orbit.mp4", "video", b"\0\0\0\x18ftypmp42" + b"\0" * 40),
    "log.txt": ("log.txt", "report", b"secret log line\n"),
    "report.json": ("report.json", "report", b"{}"),
    "sparse.zip": ("exports/sparse.zip", "model", b"PK"),
    "points.ply": ("exports/points.ply", "points", b"ply"),
    "field.onnx": ("exports/field.onnx", "onnx", b"onnx"),
}
PUBLIC = {"scene.splat", "cameras.json", "mesh.glb", "videos/orbit.mp4"}


def routes(app) -> list[tuple[str, set[str] | None, bool]]:
    """(path, methods, is a WebSocket) of every route the app serves, included routers flattened."""
    out = []
    for rc in iter_route_contexts(app.routes):
        route = rc.original_route
        if isinstance(route, APIRoute | APIWebSocketRoute) or hasattr(route, "methods"):
            out.append((rc.path, set(rc.methods or ()), isinstance(route, APIWebSocketRoute)))
    return out


def make_job(db: Database, storage, client: TestClient, headers: dict, owner: str, tag: bytes = b"") -> str:
    """A succeeded job of `owner` with every kind of artifact on disk (stored directly: nothing runs)."""
    scene = client.post("/api/v1/scenes", json={"name": "s"}, headers=headers).json()
    with db.session() as s:
        owner_id = s.scalars(select(Owner.id).where(Owner.name == owner)).one()
        job = Job(scene_id=scene["id"], owner_id=owner_id, method="gaussians", preset="preview", options={},
                  pool="cpu", state="succeeded", progress=1.0, created_at=utcnow(), finished_at=utcnow(),
                  metrics={"psnr": 25.5, "train_seconds": 3.0}, warnings=[])
        s.add(job)
        s.flush()
        root = storage.job_dir(job.id)
        for name, (rel, kind, data) in FILES.items():
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_bytes(tag + data)
            s.add(Artifact(job_id=job.id, name=name, relpath=rel, bytes=len(tag + data),
                           media_type="application/octet-stream", kind=kind))
        return job.id


@pytest.fixture
def alice(make_token):
    return {"Authorization": f"Bearer {make_token('alice')}"}


@pytest.fixture
def bob(make_token):
    return {"Authorization": f"Bearer {make_token('bob')}"}


@pytest.fixture
def st(app):
    st = app.state.pf
    st.auth_limiter.per_minute = 10**6  # these tests fail authentication on purpose, many times
    return st


def share(client, headers, job_id, **body) -> dict:
    r = client.post(f"/api/v1/jobs/{job_id}/shares", json=body, headers=headers)
    assert r.status_code == 201, r.text
    return r.json()


def ws_close_code(client: TestClient, url: str, headers: dict | None = None) -> int | None:
    try:
        with client.websocket_connect(url, headers=headers or {}):
            return None
    except WebSocketDisconnect as e:
        return e.code


def test_share_opens_the_viewer_and_public_artifacts_only(client, st, alice):
    job = make_job(st.db, st.storage, client, alice, "alice")
    made = share(client, alice, job, label="for grandma", expires_in_seconds=3600)
    secret = made["secret"]
    assert secret.startswith("pfs_") and len(secret) >= 40
    assert made["url"].endswith(f"/s/{secret}") and made["embed_url"].endswith(f"/s/{secret}/embed")
    assert made["label"] == "for grandma" and not made["revoked"] and made["expires_at"]
    # Stored hashed; the listing never shows the secret.
    with st.db.session() as s:
        row = s.get(Share, made["id"])
        assert row.secret_hash != secret and secret not in row.secret_hash and row.prefix == secret[:10]
    listing = client.get(f"/api/v1/jobs/{job}/shares", headers=alice)
    assert listing.status_code == 200 and secret not in listing.text
    assert [x["id"] for x in listing.json()["items"]] == [made["id"]]

    page = client.get(f"/s/{secret}")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    doc = client.get(f"/s/{secret}/api/job").json()
    assert doc["method"] == "gaussians" and doc["state"] == "succeeded" and doc["label"] == "for grandma"
    assert {a["name"] for a in doc["artifacts"]} == PUBLIC
    assert doc["video"] == "videos/orbit.mp4" and doc["metrics"] == {"psnr": 25.5}
    assert "id" not in doc and "scene_id" not in doc and "options" not in doc

    for name in PUBLIC:
        r = client.get(f"/s/{secret}/api/artifacts/{name}")
        assert r.status_code == 200 and r.content == FILES[name][2], name
    r = client.get(f"/s/{secret}/api/artifacts/scene.splat", headers={"Range": "bytes=100-199"})
    assert r.status_code == 206 and r.content == b"S" * 100 and r.headers["content-range"] == "bytes 100-199/3200"
    for name in set(FILES) - PUBLIC:
        r = client.get(f"/s/{secret}/api/artifacts/{name}")
        assert r.status_code == 404 and r.json()["code"] == "NOT_FOUND", name
    for name in ("../report.json", "..%2Flog.txt", "exports/scene.splat", "model/ckpt.pt", "%2e%2e/log.txt"):
        assert client.get(f"/s/{secret}/api/artifacts/{name}").status_code == 404, name

    embed = client.get(f"/s/{secret}/embed", params={"width": 640, "height": 360}).json()
    assert re.fullmatch(r'<iframe src="[^"]+/s/pfs_[^"]+" width="640" height="360" .*></iframe>', embed["html"])
    assert embed["url"].endswith(f"/s/{secret}")


def test_another_jobs_artifacts_are_out_of_reach(client, app, st, alice):
    mine = make_job(st.db, st.storage, client, alice, "alice", tag=b"A")
    other = make_job(st.db, st.storage, client, alice, "alice", tag=b"B")
    secret = share(client, alice, mine)["secret"]
    got = client.get(f"/s/{secret}/api/artifacts/scene.splat").content
    assert got.startswith(b"A")  # the shared job's file, never the other's
    for name in (f"../{other}/exports/scene.splat", f"../../jobs/{other}/exports/scene.splat", other,
                 f"{other}/scene.splat"):
        assert client.get(f"/s/{secret}/api/artifacts/{name}").status_code == 404, name
    # Nothing under /s/ takes a job id: the share's routes are the share's job's only.
    share_paths = [p for p, _, _ in routes(app) if p.startswith("/s/")]
    assert share_paths and not any("job_id" in p or "scene_id" in p for p in share_paths)


def _fill(path: str, values: dict) -> str:
    return re.sub(r"{(\w+)(?::\w+)?}", lambda m: values.get(m.group(1), "x"), path)


def test_the_secret_is_no_credential_on_any_other_route(client, app, st, alice):
    """Every route of the app outside /s/ (enumerated, so new routes are covered) answers the share secret,
    as a bearer token or as a ticket, exactly as it answers no credential at all: 401 for the API."""
    job = make_job(st.db, st.storage, client, alice, "alice")
    made = share(client, alice, job)
    secret = made["secret"]
    with st.db.session() as s:
        scene_id = s.get(Job, job).scene_id
    values = {"job_id": job, "scene_id": scene_id, "share_id": made["id"], "upload_id": "x", "name": "scene.splat",
              "part": "0", "path": "index.html"}
    checked = 0
    for path, methods, websocket in routes(app):
        if path.startswith("/s/"):
            continue
        url = _fill(path, values)
        if websocket:
            assert ws_close_code(client, url, {"Authorization": f"Bearer {secret}"}) == 4401, url
            assert ws_close_code(client, f"{url}?ticket={secret}") == 4401, url
            checked += 1
            continue
        for method in methods - {"HEAD"}:
            kw = {"json": {"code": secret, "scope": "stream", "name": "x", "size": 1, "method": "sfm"}} \
                if method in ("POST", "PUT", "PATCH") else {}
            anon = client.request(method, url, **kw)
            as_bearer = client.request(method, url, headers={"Authorization": f"Bearer {secret}"}, **kw)
            as_ticket = client.request(method, url, params={"ticket": secret}, **kw)
            assert as_bearer.status_code == anon.status_code == as_ticket.status_code, (method, url)
            if url.startswith("/api/v1/"):
                assert anon.status_code == 401, (method, url, anon.status_code)
            else:
                assert anon.status_code in (200, 404), (method, url, anon.status_code)
            checked += 1
    assert checked >= 30
    # The owner's own routes still work: the share changed nothing for them.
    assert client.get(f"/api/v1/jobs/{job}", headers=alice).status_code == 200


def test_share_routes_are_read_only(client, app, st, alice):
    job = make_job(st.db, st.storage, client, alice, "alice")
    secret = share(client, alice, job)["secret"]
    methods = {p: m for p, m, ws in routes(app) if p.startswith("/s/") and not ws}
    assert set().union(*methods.values()) <= {"GET", "HEAD", "POST"}
    assert [p for p, m in methods.items() if "POST" in m] == ["/s/{share}/api/tickets"]
    for path in methods:
        url = _fill(path, {"share": secret, "name": "scene.splat"})
        for method in ("PUT", "PATCH", "DELETE", "POST"):
            if path.endswith("/tickets") and method == "POST":
                continue
            r = client.request(method, url, content=b"x")
            assert r.status_code in (401, 404, 405), (method, url, r.status_code)
    # The share's ticket is for its stream only.
    assert client.post(f"/s/{secret}/api/tickets", json={"scope": "events"}).status_code == 422
    # Nothing was changed.
    assert client.get(f"/s/{secret}/api/artifacts/scene.splat").status_code == 200
    assert client.get(f"/api/v1/jobs/{job}", headers=alice).json()["state"] == "succeeded"


def test_share_stream_ticket_is_bound_to_the_share(client, st, alice):
    job = make_job(st.db, st.storage, client, alice, "alice")
    a, b = share(client, alice, job), share(client, alice, job)
    t = client.post(f"/s/{a['secret']}/api/tickets", json={"scope": "stream"})
    assert t.status_code == 201 and t.headers["cache-control"] == "no-store"
    ticket = t.json()["ticket"]
    with client.websocket_connect(f"/s/{a['secret']}/api/stream?ticket={ticket}") as ws:
        ws.send_text(json.dumps({"pose": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 3, 0, 0, 0, 1], "w": 32, "h": 24,
                                 "seq": 3}))
        assert json.loads(ws.receive_text())["seq"] == 3
    assert ws_close_code(client, f"/s/{b['secret']}/api/stream?ticket={ticket}") == 4401  # another share's
    assert ws_close_code(client, f"/s/{a['secret']}/api/stream") == 4401
    # A share's ticket opens no /api/v1 route, not even its job's own stream.
    assert ws_close_code(client, f"/api/v1/jobs/{job}/stream?ticket={ticket}") == 4401
    assert client.get(f"/api/v1/jobs/{job}/events", params={"ticket": ticket}).status_code == 401
    # Revoked: the ticket made before opens nothing.
    client.delete(f"/api/v1/jobs/{job}/shares/{a['id']}", headers=alice)
    assert ws_close_code(client, f"/s/{a['secret']}/api/stream?ticket={ticket}") == 4404


def test_revoke_answers_404_at_once(client, st, alice):
    job = make_job(st.db, st.storage, client, alice, "alice")
    made = share(client, alice, job)
    secret, urls = made["secret"], [f"/s/{made['secret']}{p}" for p in
                                    ("", "/embed", "/api/job", "/api/artifacts/scene.splat", "/api/render?pose=train:0")]
    assert client.get(urls[2]).status_code == 200
    r = client.delete(f"/api/v1/jobs/{job}/shares/{made['id']}", headers=alice)
    assert r.status_code == 204
    for url in urls:
        assert client.get(url).status_code == 404, url
    assert client.post(f"/s/{secret}/api/tickets", json={"scope": "stream"}).status_code == 404
    assert client.get(f"/api/v1/jobs/{job}/shares", headers=alice).json()["items"][0]["revoked"] is True
    # A new share works; revoking twice is fine; an unknown share id is 404.
    again = share(client, alice, job)
    assert client.get(f"/s/{again['secret']}/api/job").status_code == 200
    assert client.delete(f"/api/v1/jobs/{job}/shares/{made['id']}", headers=alice).status_code == 204
    assert client.delete(f"/api/v1/jobs/{job}/shares/nope", headers=alice).status_code == 404


def test_expired_share_answers_404(client, st, alice):
    job = make_job(st.db, st.storage, client, alice, "alice")
    made = share(client, alice, job, expires_in_seconds=60)
    assert client.get(f"/s/{made['secret']}/api/job").status_code == 200
    with st.db.session() as s:
        s.get(Share, made["id"]).expires_at = utcnow() - timedelta(seconds=1)
    assert client.get(f"/s/{made['secret']}/api/job").status_code == 404
    assert client.get(f"/s/{made['secret']}").status_code == 404
    assert client.get(f"/api/v1/jobs/{job}/shares", headers=alice).json()["items"][0]["expired"] is True
    assert client.post(f"/api/v1/jobs/{job}/shares", json={"expires_in_seconds": 5}, headers=alice).status_code == 422


def test_only_the_owner_shares_and_others_see_nothing(client, st, alice, bob, make_token):
    job = make_job(st.db, st.storage, client, alice, "alice")
    made = share(client, alice, job)
    assert client.post(f"/api/v1/jobs/{job}/shares", json={}, headers=bob).status_code == 404
    assert client.get(f"/api/v1/jobs/{job}/shares", headers=bob).status_code == 404
    assert client.delete(f"/api/v1/jobs/{job}/shares/{made['id']}", headers=bob).status_code == 404
    assert client.post(f"/api/v1/jobs/{job}/shares", json={}).status_code == 401
    ops = {"Authorization": f"Bearer {make_token('ops', role='operator')}"}
    assert client.post(f"/api/v1/jobs/{job}/shares", json={}, headers=ops).status_code == 404
    assert client.get(f"/api/v1/jobs/{job}/shares", headers=ops).status_code == 200  # operators may revoke
    for bogus in ("pfs_" + "A" * 43, made["secret"][:-1], made["secret"] + "x", "x" * 200):
        assert client.get(f"/s/{bogus}/api/job").status_code == 404


def test_share_pages_may_be_framed_and_nothing_else(client, st, alice):
    job = make_job(st.db, st.storage, client, alice, "alice")
    secret = share(client, alice, job)["secret"]
    page = client.get(f"/s/{secret}")
    assert "frame-ancestors *" in page.headers["content-security-policy"]
    assert "x-frame-options" not in page.headers
    assert page.headers["referrer-policy"] == "no-referrer"
    api = client.get(f"/api/v1/jobs/{job}", headers=alice)
    assert api.headers["x-frame-options"] == "DENY" and "frame-ancestors 'none'" in api.headers[
        "content-security-policy"]
