"""The scale-out shape with real processes: PostgreSQL job store, Huey on Redis, a server without
embedded workers, and separate `photofield worker` processes. A worker SIGKILLed in the middle of a job
loses its lease; another worker's reaper re-queues the job and runs it to the end; nothing is lost."""

import os
import signal
import subprocess
import sys
import time

import httpx
import pytest

from tests.conftest import REPO, start_server, wait_job


def start_worker(env: dict, pool: str = "all") -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "server.cli", "worker", "--pool", pool], env=env, cwd=REPO,
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)


@pytest.mark.slow
@pytest.mark.scaleout
def test_killed_worker_is_replaced_on_postgres_and_redis(tmp_path, pg_url, redis_url, datasets):
    data = tmp_path / "data"
    data.mkdir()
    extra = {"PHOTOFIELD_DATABASE_URL": pg_url, "PHOTOFIELD_QUEUE_URL": redis_url}
    srv = start_server(data, extra_env=extra, workers=0)
    workers = [start_worker(srv.env), start_worker(srv.env)]
    h = {"Authorization": f"Bearer {srv.token}"}
    try:
        with httpx.Client(base_url=srv.url, headers=h, timeout=60) as c:
            info = c.get("/api/v1/info").json()
            assert info["database"] == "postgresql" and info["queue_backend"] == "redis"
            scene = c.post("/api/v1/scenes", json={"name": "temple"}).json()
            pngs = sorted((datasets / "middlebury_templeSparseRing").glob("*.png"))
            up = c.post(f"/api/v1/scenes/{scene['id']}/images",
                        files=[("files", (p.name, p.read_bytes(), "image/png")) for p in pngs]).json()
            assert up["accepted"] == 16
            job = c.post(f"/api/v1/scenes/{scene['id']}/jobs", json={"method": "sfm"}).json()
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                j = c.get(f"/api/v1/jobs/{job['id']}").json()
                if j["state"] == "running" and j["stage"] in ("ingest", "sfm"):
                    break
                time.sleep(0.3)
            holder_pid = int(j["worker_id"].split("-")[-2])
            victim = next(w for w in workers if w.pid == holder_pid)
            os.killpg(victim.pid, signal.SIGKILL)  # the worker and, through PDEATHSIG, its job process
            victim.wait()
            final = wait_job(lambda p: c.get(p), job["id"], timeout=400)
            assert final["state"] == "succeeded", final
            assert final["attempts"] >= 2 and final["worker_id"] != j["worker_id"]
            log = c.get(f"/api/v1/jobs/{job['id']}/log").text
            assert "lease expired" in log
            names = {a["name"] for a in c.get(f"/api/v1/jobs/{job['id']}/artifacts").json()["items"]}
            assert {"sparse.zip", "cameras.json"} <= names
            assert c.get(f"/api/v1/scenes/{scene['id']}").json()["n_images"] == 16
            ops = srv.cli("token", "create", "ops", "--role", "operator").stdout.strip().splitlines()[-1]
            ws = c.get("/api/v1/workers", headers={"Authorization": f"Bearer {ops}"}).json()["items"]
            assert len(ws) == 2
    finally:
        for w in workers:
            stop(w)
        srv.stop()
