"""The scale-out shape with real processes: PostgreSQL job store, Huey on Redis, a server without
embedded workers, and separate `photofield worker` processes. A worker SIGKILLed in the middle of a job
loses its lease; another worker's reaper re-queues the job and runs it to the end; nothing is lost."""

import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager

import httpx
import pytest

from tests.conftest import REPO, start_server, wait_job


def start_worker(env: dict, pool: str = "all") -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "server.cli", "worker", "--pool", pool], env=env, cwd=REPO,
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


@contextmanager
def scaleout(tmp_path, pg_url: str, redis_url: str, pools: tuple[str, ...] = ("all", "all")):
    """A server without embedded workers plus one `photofield worker` per pool, on PostgreSQL + Redis."""
    data = tmp_path / "data"
    data.mkdir()
    srv = start_server(data, extra_env={"PHOTOFIELD_DATABASE_URL": pg_url, "PHOTOFIELD_QUEUE_URL": redis_url},
                       workers=0)
    workers = [start_worker(srv.env, pool) for pool in pools]
    try:
        yield srv, workers
    finally:
        for w in workers:
            stop(w)
        srv.stop()


def kill_holder(workers: list[subprocess.Popen], job: dict) -> None:
    """SIGKILL the worker that holds the job: the worker and, through PDEATHSIG, its job process."""
    victim = next(w for w in workers if w.pid == int(job["worker_id"].split("-")[-2]))
    os.killpg(victim.pid, signal.SIGKILL)
    victim.wait()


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
    with scaleout(tmp_path, pg_url, redis_url) as (srv, workers), \
            httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {srv.token}"}, timeout=60) as c:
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
        kill_holder(workers, j)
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


@pytest.mark.slow
@pytest.mark.scaleout
def test_worker_killed_mid_training_resumes_on_another_worker(tmp_path, pg_url, redis_url, datasets):
    from tests.server.test_training_service import FAST, N_IMAGES, lego_scene

    # the gpu pool runs on CPU workers in a CPU-only deployment
    with scaleout(tmp_path, pg_url, redis_url, ("gpu", "all")) as (srv, workers), \
            httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {srv.token}"}, timeout=60) as c:
        scene_id = lego_scene(c, datasets)
        job = c.post(f"/api/v1/scenes/{scene_id}/jobs", json={
            "method": "gaussians", "preset": "preview", "options": {**FAST, "max_seconds": 30}}).json()
        ckpt = srv.data_dir / "jobs" / job["id"] / "model"
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and not (ckpt / "ckpt.pt").exists():
            time.sleep(0.3)
        j = c.get(f"/api/v1/jobs/{job['id']}").json()
        assert j["state"] == "running" and (ckpt / "ckpt.pt").exists(), j
        time.sleep(1)
        kill_holder(workers, j)  # mid-training
        final = wait_job(lambda p: c.get(p), job["id"], timeout=600)
        assert final["state"] == "succeeded", final
        assert final["attempts"] >= 2 and final["worker_id"] != j["worker_id"]
        assert final["metrics"].get("resumed_from_step", 0) > 0, final["metrics"]
        assert c.get(f"/api/v1/scenes/{scene_id}").json()["n_images"] == N_IMAGES
        names = {a["name"] for a in c.get(f"/api/v1/jobs/{job['id']}/artifacts").json()["items"]}
        assert {"splat.ply", "scene.splat", "metrics.json"} <= names
