"""Webhooks with real processes: a worker runs real jobs to their end and a real receiver on 127.0.0.1 (an
http.server in a thread; the deployment allows private callbacks) gets the job document, signed; answers of
500 are retried with backoff and every try is listed; private targets are refused when the job is created;
a terminal state reached by the reaper or a cancel is delivered too, once per terminal transition."""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import signal
import threading
import time
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
from pydantic import SecretStr
from sqlalchemy import select

from tests.conftest import wait_job
from tests.server.test_jobs import new_job, start_worker, upload_temple
from worker.runtime import jobs, webhooks
from worker.store import Database, Job, WebhookDelivery

SECRET = "whsec_test_0123456789abcdef"


@dataclass
class Request:
    path: str
    headers: dict[str, str]  # names lower-cased
    body: bytes
    at: float  # time.monotonic() when it arrived


class Receiver:
    """An HTTP server on 127.0.0.1 that records every POST and answers the given status codes in turn (then
    200)."""

    def __init__(self, answers: tuple[int, ...] = ()):
        self.answers = list(answers)
        self.requests: list[Request] = []
        self.cond = threading.Condition()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802 - http.server's name
                body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                with outer.cond:
                    outer.requests.append(Request(self.path, {k.lower(): v for k, v in self.headers.items()},
                                                  body, time.monotonic()))
                    code = outer.answers.pop(0) if outer.answers else 200
                    outer.cond.notify_all()
                self.send_response(code)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *_):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}/hooks/photofield?src=test"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self) -> Receiver:
        self.thread.start()
        return self

    def __exit__(self, *_) -> None:
        self.server.shutdown()
        self.server.server_close()

    def wait(self, n: int, timeout: float = 30) -> list[Request]:
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.requests) >= n, timeout), \
                f"{len(self.requests)} of {n} deliveries arrived in {timeout} s"
            return list(self.requests)


def verified(req: Request) -> dict:
    """The body as a receiver checks it: the signature over `t.body` with the secret, a fresh timestamp."""
    fields = dict(kv.split("=", 1) for kv in req.headers["photofield-signature"].split(","))
    want = hmac.new(SECRET.encode(), f"{fields['t']}.".encode() + req.body, hashlib.sha256).hexdigest()
    assert hmac.compare_digest(fields["v1"], want), "the signature does not verify"
    assert abs(time.time() - int(fields["t"])) < 300
    assert req.headers["content-type"] == "application/json"
    assert webhooks.verify(SECRET, req.headers["photofield-signature"], req.body)
    assert not webhooks.verify("another secret", req.headers["photofield-signature"], req.body)
    return json.loads(req.body)


@pytest.fixture
def settings(settings):
    """The suite's settings, with callbacks to 127.0.0.1 allowed, a known secret and quick sweeps."""
    settings.allow_private_callbacks = True
    settings.webhook_secret = SecretStr(SECRET)
    settings.webhook_sweep_seconds = 0.2
    return settings


@pytest.fixture
def worker(settings):
    w = start_worker(settings)
    yield w
    os.killpg(w.pid, signal.SIGTERM)
    w.wait(timeout=30)


def lego_scene(client, auth, datasets, n: int = 8) -> str:
    """A scene with known poses: an sfm job on it skips SfM (ingest and export only, seconds)."""
    lego = datasets / "nerf_synthetic_lego"
    meta = json.loads((lego / "transforms_train.json").read_text())
    meta["frames"] = meta["frames"][:n]
    scene = client.post("/api/v1/scenes", json={"name": "lego"}, headers=auth).json()
    files = [("files", (f"{f['file_path'].rsplit('/', 1)[-1]}.png",
                        (lego / (f["file_path"] + ".png")).read_bytes(), "image/png")) for f in meta["frames"]]
    assert client.post(f"/api/v1/scenes/{scene['id']}/images", files=files, headers=auth).json()["accepted"] == n
    assert client.post(f"/api/v1/scenes/{scene['id']}/poses", json=meta, headers=auth).json()["matched"] == n
    return scene["id"]


def create_job(client, auth, scene_id: str, callback_url: str | None = None) -> dict:
    body = {"method": "sfm"} | ({"callback_url": callback_url} if callback_url else {})
    r = client.post(f"/api/v1/scenes/{scene_id}/jobs", json=body, headers=auth)
    assert r.status_code == 201, r.text
    return r.json()


def deliveries(client, auth, job_id: str) -> list[dict]:
    r = client.get(f"/api/v1/jobs/{job_id}/deliveries", headers=auth)
    assert r.status_code == 200, r.text
    return r.json()["items"]


def settled(client, auth, job_id: str, n: int = 1, timeout: float = 30) -> list[dict]:
    """The job's deliveries once `n` of them are no longer pending."""
    deadline = time.monotonic() + timeout
    while True:
        items = deliveries(client, auth, job_id)
        if len(items) >= n and all(d["status"] != "pending" for d in items):
            return items
        assert time.monotonic() < deadline, items
        time.sleep(0.2)


def test_succeeded_and_failed_jobs_post_the_signed_job_document(client, auth, datasets, worker):
    get = lambda path: client.get(path, headers=auth)  # noqa: E731
    with Receiver() as rx:
        ok = create_job(client, auth, lego_scene(client, auth, datasets), rx.url)
        assert ok["callback_url"] == rx.url
        two_images = upload_temple(client, auth, datasets, n=2)  # too few: fails in ingest
        bad = create_job(client, auth, two_images, rx.url)
        silent = create_job(client, auth, two_images)
        assert "callback_url" not in silent
        finals = {j["id"]: wait_job(get, j["id"], timeout=300) for j in (ok, bad, silent)}
        assert finals[ok["id"]]["state"] == "succeeded", finals[ok["id"]]
        assert finals[bad["id"]]["state"] == "failed" and finals[bad["id"]]["error"]["code"] == "TOO_FEW_IMAGES"
        assert finals[silent["id"]]["state"] == "failed"

        got = {}
        for req in rx.wait(2):
            doc = verified(req)
            got[doc["id"]] = (req, doc)
        assert set(got) == {ok["id"], bad["id"]}
        for job_id, state in ((ok["id"], "succeeded"), (bad["id"], "failed")):
            req, doc = got[job_id]
            assert doc == get(f"/api/v1/jobs/{job_id}").json()  # the job document, as GET answers it
            assert req.path == "/hooks/photofield?src=test"
            assert req.headers["photofield-event"] == f"job.{state}" and req.headers["photofield-attempt"] == "1"
            [d] = settled(client, auth, job_id)
            assert d["id"] == req.headers["photofield-delivery"] and d["event"] == f"job.{state}"
            assert d["status"] == "succeeded" and d["url"] == rx.url and d["delivered_at"]
            assert [(a["attempt"], a["status_code"], a["error"]) for a in d["attempts"]] == [(1, 200, None)]
        assert deliveries(client, auth, silent["id"]) == []
        time.sleep(1)  # several sweeps later: still one POST per terminal job, none for the job without a URL
        assert len(rx.requests) == 2


def test_a_failing_receiver_is_retried_with_backoff_and_every_try_listed(client, auth, datasets, worker):
    with Receiver(answers=(500, 500)) as rx:
        job = create_job(client, auth, upload_temple(client, auth, datasets, n=2), rx.url)
        assert wait_job(lambda p: client.get(p, headers=auth), job["id"], timeout=300)["state"] == "failed"
        reqs = rx.wait(3)
        assert [r.headers["photofield-attempt"] for r in reqs] == ["1", "2", "3"]
        assert len({r.headers["photofield-delivery"] for r in reqs}) == 1  # one delivery, three tries
        assert all(verified(r)["id"] == job["id"] for r in reqs)
        assert reqs[1].at - reqs[0].at >= 0.9 and reqs[2].at - reqs[1].at >= 1.9  # 1 s, then 2 s
        [d] = settled(client, auth, job["id"])
        assert d["status"] == "succeeded" and d["next_attempt_at"] is None
        assert [(a["attempt"], a["status_code"], a["error"]) for a in d["attempts"]] == [
            (1, 500, "HTTP 500"), (2, 500, "HTTP 500"), (3, 200, None)]
        assert all(a["duration_ms"] >= 0 and a["at"] for a in d["attempts"])
        log = client.get(f"/api/v1/jobs/{job['id']}/log", headers=auth).text
        events = [json.loads(line.split(" webhook ", 1)[1]) for line in log.splitlines() if " webhook {" in line]
        assert [(e["attempt"], e["outcome"], e["status_code"]) for e in events] == [
            (1, "retrying", 500), (2, "retrying", 500), (3, "delivered", 200)]
        time.sleep(1)
        assert len(rx.requests) == 3


def test_a_receiver_that_never_answers_2xx_gets_bounded_tries(client, auth, app, datasets):
    app.state.pf.settings.webhook_max_attempts = 3
    app.state.pf.settings.webhook_backoff_seconds = 0.1
    with Receiver(answers=(302, 503, 500, 500)) as rx:
        job = create_job(client, auth, upload_temple(client, auth, datasets, n=1), rx.url)
        client.post(f"/api/v1/jobs/{job['id']}/cancel", headers=auth)  # queued: canceled at once
        assert len(rx.wait(3)) == 3
        [d] = settled(client, auth, job["id"])
        assert d["status"] == "failed" and d["event"] == "job.canceled" and d["delivered_at"] is None
        assert [(a["status_code"], a["error"]) for a in d["attempts"]] == [
            (302, "redirects are not followed"), (503, "HTTP 503"), (500, "HTTP 500")]
        time.sleep(1)
        assert len(rx.requests) == 3


def test_private_targets_are_refused_when_the_job_is_created(client, auth, app, datasets):
    app.state.pf.settings.allow_private_callbacks = False  # the default
    scene_id = upload_temple(client, auth, datasets, n=1)
    for url in ("http://127.0.0.1:8080/hook", "http://localhost/hook", "http://10.1.2.3/", "http://192.168.0.10/",
                "http://172.16.0.1/", "http://169.254.169.254/latest/meta-data/", "http://100.64.0.1/",
                "http://0.0.0.0/", "http://[::1]/", "http://[::ffff:127.0.0.1]/", "http://[fe80::1]/",
                "http://[fd00::1]/", "https://2130706433/", "ftp://93.184.216.34/", "http://u:p@93.184.216.34/",
                "not a url"):
        r = client.post(f"/api/v1/scenes/{scene_id}/jobs", json={"method": "sfm", "callback_url": url},
                        headers=auth)
        assert r.status_code == 422, (url, r.text)
        assert r.headers["content-type"].startswith("application/problem+json")
        assert r.json()["code"] == "CALLBACK_URL_REFUSED" and r.json()["hint"], url
    assert client.get("/api/v1/jobs", headers=auth).json()["total"] == 0
    public = create_job(client, auth, scene_id, "http://93.184.216.34/hook")  # an address literal: no lookup
    assert public["callback_url"] == "http://93.184.216.34/hook"


def test_public_address_checks():
    for a in ("93.184.216.34", "8.8.8.8", "2606:4700:4700::1111"):
        assert webhooks.is_public(a), a
    for a in ("127.0.0.1", "10.0.0.1", "172.31.255.255", "192.168.1.1", "169.254.1.1", "100.64.0.1", "0.0.0.0",
              "224.0.0.1", "240.0.0.1", "255.255.255.255", "::1", "::", "fe80::1%eth0", "fc00::1",
              "::ffff:10.0.0.1", "2002:0a00:0001::1", "64:ff9b::7f00:1", "ff02::1", "bogus"):
        assert not webhooks.is_public(a), a


def test_each_terminal_transition_is_delivered_once(any_settings):
    """On SQLite and PostgreSQL: a job the reaper fails (its worker lost) is delivered once however many
    sweeps and reaper rounds follow; retried and finished, it is delivered again, once."""
    any_settings.allow_private_callbacks = True
    any_settings.webhook_secret = SecretStr(SECRET)
    db = Database(any_settings.db_url)
    db.migrate()
    sweeper = webhooks.Sweeper(any_settings, db)  # not started: sweep() sends in this thread
    try:
        with Receiver() as rx:
            jid = new_job(db)
            with db.session() as s:
                s.get(Job, jid).callback_url = rx.url
            assert jobs.claim(db, jid, "w1", 0.01) is not None
            time.sleep(0.05)
            assert jobs.reap(db, max_attempts=1) == []  # lost for good: failed WORKER_LOST
            assert sweeper.sweep() == 1 and sweeper.sweep() == 0
            assert jobs.reap(db, max_attempts=1) == [] and sweeper.sweep() == 0
            jobs.retry(db, jid)
            assert jobs.claim(db, jid, "w2", 30) is not None
            assert jobs.finish(db, jid, "w2", "succeeded")
            assert not jobs.finish(db, jid, "w2", "succeeded")
            assert sweeper.sweep() == 1 and sweeper.sweep() == 0
            docs = [verified(r) for r in rx.wait(2)]
            assert [(d["state"], (d["error"] or {}).get("code")) for d in docs] == [
                ("failed", "WORKER_LOST"), ("succeeded", None)]
            assert len(rx.requests) == 2
        with db.session() as s:
            rows = s.scalars(select(WebhookDelivery).where(WebhookDelivery.job_id == jid)
                             .order_by(WebhookDelivery.created_at)).all()
            assert [(r.event, r.status, len(r.attempts)) for r in rows] == [
                ("job.failed", "succeeded", 1), ("job.succeeded", "succeeded", 1)]
    finally:
        db.dispose()
