"""Faults of the parts the scale-out shape stands on, with real processes: workers SIGKILLed on the same job,
the broker (a private Redis) restarted with jobs queued and one running, the database (a private PostgreSQL
cluster) restarted mid-training, two API processes sharing revocations and the failed-auth limit."""

from __future__ import annotations

import json
import os
import signal
import time
from contextlib import contextmanager

import httpx
import pytest

from tests.conftest import start_server, wait_job
from tests.server.test_scaleout import start_worker, stop

pytestmark = [pytest.mark.slow, pytest.mark.scaleout]


def events_of(c: httpx.Client, job_id: str) -> list[tuple[str, dict]]:
    """The job's stored events, read through its SSE stream to the `end` of a finished job."""
    out: list[tuple[str, dict]] = []
    kind = None
    with c.stream("GET", f"/api/v1/jobs/{job_id}/events", timeout=60) as r:
        for line in r.iter_lines():
            if line.startswith("event: "):
                kind = line[7:]
                if kind == "end":
                    break
            elif line.startswith("data: ") and kind not in (None, "job"):
                out.append((kind, json.loads(line[6:])))
    return out


def upload_temple(c: httpx.Client, datasets, n: int = 16) -> str:
    scene = c.post("/api/v1/scenes", json={"name": "temple"}).json()
    pngs = sorted((datasets / "middlebury_templeSparseRing").glob("*.png"))[:n]
    up = c.post(f"/api/v1/scenes/{scene['id']}/images",
                files=[("files", (p.name, p.read_bytes(), "image/png")) for p in pngs]).json()
    assert up["accepted"] == n, up
    return scene["id"]


def wait_running(c: httpx.Client, job_id: str, attempt: int, timeout: float = 120) -> dict:
    """The job once its `attempt`-th child process is at work (past the claim, in a stage of its own)."""
    deadline = time.monotonic() + timeout
    j: dict = {}
    while time.monotonic() < deadline:
        j = c.get(f"/api/v1/jobs/{job_id}").json()
        if j["state"] == "running" and j["attempts"] == attempt and j["stage"] not in (None, "starting",
                                                                                         "requeued"):
            return j
        assert j["state"] in ("queued", "running"), j
        time.sleep(0.2)
    raise AssertionError(f"attempt {attempt} never ran: {j}")


def holder_of(workers: list, job: dict):
    return next(w for w in workers if w.pid == int(job["worker_id"].split("-")[-2]))


@contextmanager
def api_and_workers(tmp_path, db_url: str, queue_url: str, pools=("all", "all"), extra_env=None):
    data = tmp_path / "data"
    data.mkdir(exist_ok=True)
    srv = start_server(data, extra_env={"PHOTOFIELD_DATABASE_URL": db_url, "PHOTOFIELD_QUEUE_URL": queue_url,
                                        **(extra_env or {})}, workers=0)
    workers = [start_worker(srv.env, pool) for pool in pools]
    try:
        yield srv, workers
    finally:
        for w in workers:
            stop(w)
        srv.stop()


def test_worker_killed_three_times_ends_worker_lost_after_max_attempts(tmp_path, pg_url, redis_url, datasets):
    with api_and_workers(tmp_path, pg_url, redis_url, extra_env={"PHOTOFIELD_MAX_ATTEMPTS": "3"}) as (srv, workers), \
            httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {srv.token}"}, timeout=60) as c:
        scene_id = upload_temple(c, datasets)
        job = c.post(f"/api/v1/scenes/{scene_id}/jobs", json={"method": "sfm"}).json()
        holders = []
        for attempt in (1, 2, 3):
            j = wait_running(c, job["id"], attempt, timeout=180)
            victim = holder_of(workers, j)
            holders.append(j["worker_id"])
            os.killpg(victim.pid, signal.SIGKILL)  # the worker and, by PDEATHSIG, its job process
            victim.wait()
            workers.remove(victim)
            workers.append(start_worker(srv.env))  # keep two workers alive
        final = wait_job(lambda p: c.get(p), job["id"], timeout=120)
        assert final["state"] == "failed" and final["error"]["code"] == "WORKER_LOST", final
        assert final["attempts"] == 3
        evs = events_of(c, job["id"])
        starts = [d for k, d in evs if k == "state" and d["state"] == "running"]
        assert [d["attempt"] for d in starts] == [1, 2, 3]
        assert [d["worker"] for d in starts] == holders and len(set(holders)) == 3
        # each attempt reached a stage of its own child before it was killed
        assert sum(1 for k, d in evs if k == "stage" and d.get("stage") == "ingest") == 3
        lost = [d for k, d in evs if k == "log" and "lease expired" in d.get("message", "")]
        assert len(lost) == 2  # attempts 1 and 2 re-queued; the third ends the job
        last = [d for k, d in evs if k == "state"][-1]
        assert last["state"] == "failed" and last["error"]["code"] == "WORKER_LOST"


def job_runs(evs: list[tuple[str, dict]]) -> list[str]:
    """The workers that started the job, in order (one per claim)."""
    return [d["worker"] for k, d in evs if k == "state" and d["state"] == "running"]


def test_redis_restart_loses_no_job_and_runs_none_twice(tmp_path, pg_url, datasets):
    from tests.server.private_services import PrivateRedis

    broker = PrivateRedis(tmp_path)
    broker.start()
    try:
        with api_and_workers(tmp_path, pg_url, broker.url) as (srv, workers), \
                httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {srv.token}"}, timeout=60) as c:
            scenes = [upload_temple(c, datasets) for _ in range(2)]
            ids = [c.post(f"/api/v1/scenes/{scenes[k % 2]}/jobs", json={"method": "sfm"}).json()["id"]
                   for k in range(4)]
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                states = [c.get(f"/api/v1/jobs/{i}").json() for i in ids]
                if any(j["state"] == "running" and j["stage"] in ("ingest", "sfm") for j in states):
                    break
                time.sleep(0.2)
            assert sum(j["state"] == "queued" for j in states) >= 1, states
            broker.kill()  # the queued jobs' messages are gone with it (--save '')
            down = c.post(f"/api/v1/scenes/{scenes[0]}/jobs", json={"method": "sfm"})
            assert down.status_code == 201, down.text  # the job table takes it; the sweeper enqueues it
            ids.append(down.json()["id"])
            time.sleep(3)
            broker.start()  # empty
            finals = [wait_job(lambda p: c.get(p), i, timeout=400) for i in ids]
            assert [(f["state"], f["error"]) for f in finals] == [("succeeded", None)] * len(ids), finals
            assert all(w.poll() is None for w in workers), "a worker died with the broker"
            for f in finals:
                evs = events_of(c, f["id"])
                assert f["attempts"] == 1 and len(job_runs(evs)) == 1, (f, evs)
            swept = sum(any(k == "log" and "re-enqueued by the sweeper" in d.get("message", "")
                            for k, d in events_of(c, f["id"])) for f in finals)
            assert swept >= 2  # at least the one queued before the restart, and the one made while down
    finally:
        broker.kill()


def test_postgres_restart_mid_training_the_job_finishes_and_the_api_answers_503(tmp_path, redis_url, datasets):
    from tests.server.private_services import PrivatePostgres
    from tests.server.test_training_service import FAST, lego_scene

    pg = PrivatePostgres()
    pg.start()
    try:
        with api_and_workers(tmp_path, pg.url, redis_url, ("gpu", "all")) as (srv, workers), \
                httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {srv.token}"}, timeout=60) as c:
            scene_id = lego_scene(c, datasets)
            job = c.post(f"/api/v1/scenes/{scene_id}/jobs", json={
                "method": "gaussians", "preset": "preview", "options": {**FAST, "max_seconds": 30}}).json()
            ckpt = srv.data_dir / "jobs" / job["id"] / "model" / "ckpt.pt"
            deadline = time.monotonic() + 300
            while time.monotonic() < deadline and not ckpt.exists():
                time.sleep(0.3)
            before = c.get(f"/api/v1/jobs/{job['id']}").json()
            assert before["state"] == "running" and before["stage"] == "train", before
            pg.stop()  # every connection of the API, the workers and the job's process is cut
            try:
                for path in (f"/api/v1/jobs/{job['id']}", "/api/v1/scenes", f"/api/v1/jobs/{job['id']}/log"):
                    r = c.get(path)
                    assert r.status_code == 503, (path, r.status_code, r.text)
                    assert r.headers["content-type"].startswith("application/problem+json")
                    assert r.json()["code"] == "DATABASE_UNAVAILABLE" and r.headers["retry-after"]
                assert c.post("/api/v1/scenes", json={"name": "x"}).status_code == 503
                time.sleep(3)
            finally:
                pg.start()
            assert c.get(f"/api/v1/jobs/{job['id']}").status_code == 200  # the API reconnected
            final = wait_job(lambda p: c.get(p), job["id"], timeout=600)
            assert final["state"] == "succeeded", final
            assert all(w.poll() is None for w in workers), "a worker died with the database"
            if final["attempts"] > 1:  # the lease ran out while the database was away: resumed, not restarted
                assert final["metrics"].get("resumed_from_step", 0) > 0, final["metrics"]
            names = {a["name"] for a in c.get(f"/api/v1/jobs/{job['id']}/artifacts").json()["items"]}
            assert {"splat.ply", "metrics.json"} <= names
    finally:
        pg.destroy()


def test_two_api_processes_share_revocation_and_the_failed_auth_limit(tmp_path, pg_url):
    from tests.server.private_services import PrivateRedis

    broker = PrivateRedis(tmp_path)
    broker.start()
    env = {"PHOTOFIELD_DATABASE_URL": pg_url, "PHOTOFIELD_QUEUE_URL": broker.url,
           "PHOTOFIELD_LIMIT_FAILED_AUTH_PER_MINUTE": "6"}
    data = tmp_path / "data"
    data.mkdir()
    a = start_server(data, extra_env=env, workers=0)
    b = start_server(data, extra_env=env, workers=0)
    try:
        token = a.new_token("bob")
        both = [httpx.Client(base_url=s.url, timeout=30) for s in (a, b)]
        me = {"Authorization": f"Bearer {token}"}
        from server.auth import revoke_token
        from worker.store import Database

        db = Database(pg_url)
        assert [c.get("/api/v1/scenes", headers=me).status_code for c in both] == [200, 200]  # both cache it
        assert revoke_token(db, token[:10], broker.url)  # what `photofield token revoke` does, at once
        revoked_at = time.monotonic()
        db.dispose()
        seen: dict[int, float] = {}
        while len(seen) < 2 and time.monotonic() - revoked_at < 5:
            for k, c in enumerate(both):
                if k not in seen and c.get("/api/v1/scenes", headers=me).status_code == 401:
                    seen[k] = time.monotonic() - revoked_at
            time.sleep(0.05)
        print("revocation effective after (s):", seen)
        assert sorted(seen) == [0, 1] and max(seen.values()) < 2.0, seen

        # the revoked token's two 401s and 2 more failures on each process: 6 from this address in all, the
        # limit (each process's own window holds 3)
        bad = {"Authorization": "Bearer pf_not-a-token"}
        for c in both:
            for _ in range(2):
                assert c.get("/api/v1/scenes", headers=bad).status_code == 401
        good = {"Authorization": f"Bearer {a.token}"}
        for c in both:
            r = c.get("/api/v1/scenes", headers=good)
            assert r.status_code == 429 and r.json()["code"] == "RATE_LIMITED", r.text
        # with Redis away the limiter falls back to each process's own window: no 500s
        broker.kill()
        assert both[1].get("/api/v1/scenes", headers=good).status_code == 200  # its own 3 < 6
        for c in both:
            c.close()
    finally:
        a.stop()
        b.stop()
        broker.kill()
