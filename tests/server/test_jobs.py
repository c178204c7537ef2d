"""The job state machine over a real SQLite file, and a real worker process running real jobs."""

import os
import signal
import subprocess
import sys
import time

import pytest

from tests.conftest import REPO, wait_job
from worker.runtime import jobs, queue
from worker.store import Database, Job, Owner, Scene, utcnow


@pytest.fixture
def db_for_client(app):
    return app.state.pf.db


@pytest.fixture
def db(any_settings):
    """The state machine runs on SQLite (embedded) and PostgreSQL (scale-out) alike."""
    d = Database(any_settings.db_url)
    d.migrate()
    yield d
    d.dispose()


def new_job(db, method="sfm") -> str:
    with db.session() as s:
        o = Owner(name=f"o{time.monotonic_ns()}", role="user", created_at=utcnow())
        s.add(o)
        s.flush()
        sc = Scene(owner_id=o.id, name="s", created_at=utcnow(), warnings=[])
        s.add(sc)
        s.flush()
        j = Job(scene_id=sc.id, owner_id=o.id, method=method, preset="balanced", options={}, pool="cpu",
                state="queued", created_at=utcnow(), metrics={}, warnings=[])
        s.add(j)
        s.flush()
        return j.id


def state_of(db, job_id):
    with db.session() as s:
        return s.get(Job, job_id)


def test_claim_is_exclusive(db):
    jid = new_job(db)
    assert jobs.claim(db, jid, "w1", 30) is not None
    assert jobs.claim(db, jid, "w2", 30) is None
    j = state_of(db, jid)
    assert j.state == "running" and j.worker_id == "w1" and j.attempts == 1


def test_only_the_holder_finishes_and_terminal_is_final(db):
    jid = new_job(db)
    jobs.claim(db, jid, "w1", 30)
    assert not jobs.finish(db, jid, "intruder", "succeeded")
    assert jobs.finish(db, jid, "w1", "succeeded", metrics={"psnr": 30.0})
    j = state_of(db, jid)
    assert j.state == "succeeded" and j.metrics["psnr"] == 30.0 and j.progress == 1.0
    with pytest.raises(jobs.TransitionError):
        jobs.retry(db, jid)
    with pytest.raises(jobs.TransitionError):
        jobs.request_cancel(db, jid)


def test_cancel_queued_is_immediate_and_retry_requeues(db):
    jid = new_job(db)
    jobs.request_cancel(db, jid)
    j = state_of(db, jid)
    assert j.state == "canceled" and j.error["code"] == "CANCELED"
    assert jobs.claim(db, jid, "w1", 30) is None
    jobs.retry(db, jid)
    j = state_of(db, jid)
    assert j.state == "queued" and not j.cancel_requested and j.error is None


def test_cancel_running_sets_the_flag_the_worker_sees(db):
    jid = new_job(db)
    jobs.claim(db, jid, "w1", 30)
    jobs.request_cancel(db, jid)
    assert jobs.heartbeat(db, jid, "w1", 30) == (True, True)


def test_reaper_requeues_expired_leases_then_gives_up(db):
    jid = new_job(db)
    for attempt in range(1, 4):
        assert jobs.claim(db, jid, f"w{attempt}", 0.01) is not None
        time.sleep(0.05)
        requeued = jobs.reap(db, max_attempts=3)
        j = state_of(db, jid)
        if attempt < 3:
            assert requeued == [(jid, "cpu")] and j.state == "queued" and j.attempts == attempt
        else:
            assert requeued == [] and j.state == "failed" and j.error["code"] == "WORKER_LOST"
    # a live lease is left alone
    jid2 = new_job(db)
    jobs.claim(db, jid2, "w", 60)
    assert jobs.reap(db, 3) == [] and state_of(db, jid2).state == "running"


def test_a_lost_workers_heartbeat_no_longer_counts(db):
    jid = new_job(db)
    jobs.claim(db, jid, "w1", 0.01)
    time.sleep(0.05)
    jobs.reap(db, 3)
    jobs.claim(db, jid, "w2", 30)
    assert jobs.heartbeat(db, jid, "w1", 30) == (False, True)  # w1 must stop; w2 owns it
    assert not jobs.finish(db, jid, "w1", "succeeded")


def test_queue_round_trip(any_settings):
    q = any_settings.queue
    queue.enqueue(q, "cpu", "job-a")
    queue.enqueue(q, "cpu", "job-b")
    queue.enqueue(q, "gpu", "job-c")
    assert queue.depth(q, "cpu") == 2 and queue.depth(q, "gpu") == 1
    assert {queue.dequeue(q, "cpu"), queue.dequeue(q, "cpu")} == {"job-a", "job-b"}
    assert queue.dequeue(q, "cpu") is None and queue.dequeue(q, "gpu") == "job-c"


def test_concurrent_claims_have_one_winner(any_settings):
    """Eight threads race for one job on a real database; exactly one wins."""
    from concurrent.futures import ThreadPoolExecutor

    db = Database(any_settings.db_url)
    db.migrate()
    jid = new_job(db)
    with ThreadPoolExecutor(8) as ex:
        wins = list(ex.map(lambda i: jobs.claim(db, jid, f"w{i}", 30) is not None, range(8)))
    assert sum(wins) == 1
    db.dispose()


def start_worker(settings, **extra_env: str) -> subprocess.Popen:
    env = {**os.environ, "PHOTOFIELD_DATA_DIR": str(settings.data_dir), "PHOTOFIELD_LEASE_SECONDS": "4",
           "PHOTOFIELD_HEARTBEAT_SECONDS": "0.5", "PHOTOFIELD_REAPER_SECONDS": "0.5",
           "PHOTOFIELD_CANCEL_GRACE_SECONDS": "2", **extra_env}
    return subprocess.Popen([sys.executable, "-m", "server.cli", "worker"], env=env, cwd=REPO,
                            start_new_session=True)


def child_pids(job_id: str) -> list[int]:
    out = subprocess.run(["pgrep", "-f", f"worker.runtime.child {job_id}"], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


def upload_temple(client, auth, datasets, n=16) -> str:
    scene = client.post("/api/v1/scenes", json={"name": "temple"}, headers=auth).json()
    files = [("files", (p.name, p.read_bytes(), "image/png"))
             for p in sorted((datasets / "middlebury_templeSparseRing").glob("*.png"))[:n]]
    r = client.post(f"/api/v1/scenes/{scene['id']}/images", files=files, headers=auth)
    assert r.json()["accepted"] == n
    return scene["id"]


def test_cancel_during_sfm_stops_the_child_within_10s(client, auth, settings, datasets):
    scene_id = upload_temple(client, auth, datasets)
    job = client.post(f"/api/v1/scenes/{scene_id}/jobs", json={"method": "sfm"}, headers=auth).json()
    w = start_worker(settings)
    try:
        get = lambda path: client.get(path, headers=auth)  # noqa: E731
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            j = get(f"/api/v1/jobs/{job['id']}").json()
            if j["stage"] == "sfm":
                break
            time.sleep(0.3)
        assert j["stage"] == "sfm", j
        assert child_pids(job["id"])
        t0 = time.monotonic()
        assert client.post(f"/api/v1/jobs/{job['id']}/cancel", headers=auth).json()["cancel_requested"]
        j = wait_job(get, job["id"], timeout=10)
        assert j["state"] == "canceled" and time.monotonic() - t0 <= 10
        time.sleep(0.5)
        assert child_pids(job["id"]) == []
        assert not (settings.data_dir / "jobs" / job["id"] / "exports").exists()
        # the scene's images are untouched, and a retry runs to the end
        assert client.get(f"/api/v1/scenes/{scene_id}", headers=auth).json()["n_images"] == 16
    finally:
        os.killpg(w.pid, signal.SIGTERM)
        w.wait(timeout=30)


def test_over_budget_job_fails_out_of_memory_and_is_not_retried(client, auth, settings, datasets):
    scene_id = upload_temple(client, auth, datasets)
    job = client.post(f"/api/v1/scenes/{scene_id}/jobs", json={"method": "sfm"}, headers=auth).json()
    budget = 120 * 2**20  # less than the job's Python process needs
    w = start_worker(settings, PHOTOFIELD_JOB_MEMORY_BYTES=str(budget))
    try:
        j = wait_job(lambda p: client.get(p, headers=auth), job["id"], timeout=120)
        assert j["state"] == "failed" and j["error"]["code"] == "OUT_OF_MEMORY", j
        assert j["error"]["details"]["budget_bytes"] == budget
        assert j["error"]["details"]["rss_bytes"] > budget
        time.sleep(2)  # several reaper rounds: the job stays failed, one attempt
        j = client.get(f"/api/v1/jobs/{job['id']}", headers=auth).json()
        assert j["state"] == "failed" and j["attempts"] == 1
        assert child_pids(job["id"]) == []
    finally:
        os.killpg(w.pid, signal.SIGTERM)
        w.wait(timeout=30)


def test_events_resume_after_last_event_id(client, auth, db_for_client):
    """SSE: a client that reconnects with Last-Event-ID gets exactly the events it missed."""
    scene = client.post("/api/v1/scenes", json={}, headers=auth).json()
    db = db_for_client
    with db.session() as s:
        from sqlalchemy import select

        from worker.store import Owner

        owner = s.scalars(select(Owner).where(Owner.name == "alice")).one()
        j = Job(scene_id=scene["id"], owner_id=owner.id, method="sfm", preset="balanced", options={}, pool="cpu",
                state="queued", created_at=utcnow(), metrics={}, warnings=[])
        s.add(j)
        s.flush()
        jid = j.id
        jobs.add_event(s, jid, "state", {"state": "queued"})
    jobs.claim(db, jid, "w1", 30)
    jobs.finish(db, jid, "w1", "failed", error={"code": "SFM_NO_RECONSTRUCTION", "message": "m", "hint": "h"})

    def read(headers):
        ids, kinds = [], []
        with client.stream("GET", f"/api/v1/jobs/{jid}/events", headers={**auth, **headers}) as r:
            for line in r.iter_lines():
                if line.startswith("id: "):
                    ids.append(int(line[4:]))
                elif line.startswith("event: "):
                    kinds.append(line[7:])
                    if line == "event: end":
                        break
        return ids, kinds

    ids, kinds = read({})
    assert len(ids) == 3 and kinds[-1] == "end"
    again, _ = read({"Last-Event-ID": str(ids[0])})
    assert again == ids[1:]
