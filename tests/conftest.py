"""Shared fixtures: real SQLite files, real subprocesses, real datasets (read through PHOTOFIELD_DATASETS)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def datasets_dir() -> Path:
    return Path(os.environ.get("PHOTOFIELD_DATASETS", REPO.parent / "shared" / "datasets")).resolve()


@pytest.fixture(scope="session")
def datasets() -> Path:
    d = datasets_dir()
    if not d.is_dir():
        pytest.fail(f"datasets not found at {d}: set PHOTOFIELD_DATASETS")
    return d


@pytest.fixture
def settings(tmp_path):
    from worker.settings import Settings

    s = Settings(data_dir=tmp_path / "data", lease_seconds=4.0, heartbeat_seconds=0.5, reaper_seconds=0.5,
                 cancel_grace_seconds=2.0)
    s.ensure_dirs()
    return s


@pytest.fixture
def app(settings):
    from server.app import create_app

    return create_app(settings)


@pytest.fixture
def client(app):
    from fastapi.testclient import TestClient

    with TestClient(app) as c:
        yield c


@pytest.fixture
def make_token(app):
    from server.auth import create_token

    def make(owner: str = "alice", role: str | None = None) -> str:
        return create_token(app.state.pf.db, owner, role=role)

    return make


@pytest.fixture
def auth(make_token):
    return {"Authorization": f"Bearer {make_token('alice')}"}


from server.launch import LiveServer, free_port, start_server  # noqa: E402,F401


@pytest.fixture
def live_server(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    srv = start_server(data)
    yield srv
    srv.stop()


def wait_job(client_get, job_id: str, timeout: float = 600, states=("succeeded", "failed", "canceled")) -> dict:
    deadline = time.monotonic() + timeout
    job = {}
    while time.monotonic() < deadline:
        job = client_get(f"/api/v1/jobs/{job_id}").json()
        if job["state"] in states:
            return job
        time.sleep(0.5)
    raise AssertionError(f"job {job_id} still {job.get('state')} after {timeout}s: {job}")


# ------------------------------------------------------------------ scale-out shape: PostgreSQL + Redis
PG_ADMIN_URL = os.environ.get("PHOTOFIELD_TEST_PG", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
REDIS_URL = os.environ.get("PHOTOFIELD_TEST_REDIS", "redis://127.0.0.1:6379")


@pytest.fixture
def pg_url():
    """A fresh PostgreSQL database for one test, dropped afterwards."""
    import uuid

    from sqlalchemy import create_engine, text

    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    name = f"pf_test_{uuid.uuid4().hex[:10]}"
    try:
        with admin.connect() as c:
            c.execute(text(f'CREATE DATABASE "{name}"'))
    except Exception as e:  # the suite must run against real PostgreSQL: make test starts it
        pytest.fail(f"PostgreSQL not reachable at {PG_ADMIN_URL}: {e}")
    url = PG_ADMIN_URL.rsplit("/", 1)[0] + "/" + name
    yield url
    with admin.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture
def redis_url():
    """A Redis database number of its own, flushed before and after."""
    import random

    import redis

    n = random.randint(1, 15)
    url = f"{REDIS_URL}/{n}"
    try:
        r = redis.Redis.from_url(url)
        r.flushdb()
    except Exception as e:
        pytest.fail(f"Redis not reachable at {url}: {e}")
    yield url
    r.flushdb()


@pytest.fixture(params=["sqlite", "postgres"])
def any_settings(request, tmp_path):
    """Settings for the embedded shape and for the scale-out shape (PostgreSQL + Redis)."""
    from worker.settings import Settings

    kw = {}
    if request.param == "postgres":
        kw = {"database_url": request.getfixturevalue("pg_url"), "queue_url": request.getfixturevalue("redis_url")}
    s = Settings(data_dir=tmp_path / "data", lease_seconds=4.0, heartbeat_seconds=0.5, reaper_seconds=0.5,
                 cancel_grace_seconds=2.0, **kw)
    s.ensure_dirs()
    return s
