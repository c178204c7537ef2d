"""Operations: readiness, Prometheus metrics, the server's info, workers and queue depths."""

from __future__ import annotations

import platform

from prometheus_client import CollectorRegistry, Gauge, generate_latest
from sqlalchemy import func, select, text
from sqlalchemy.orm import Session

from server import schemas
from server.app import AppState
from server.auth import Principal
from server.problems import Problem
from worker.runtime import queue
from worker.settings import Settings
from worker.store import Job, WorkerRow, utcnow
from worker.store.db import aware

VERSION = "0.1.0"
METHODS = ["sfm", "gaussians", "nerf"]


def _check(probe) -> str:
    try:
        probe()
        return "ok"
    except Exception as e:
        return f"error: {e}"


def readiness(st: AppState) -> schemas.Health:
    """The database answers and the queue is reachable, or a 503 problem that says which is not."""
    def database() -> None:
        with st.db.session() as s:
            s.execute(text("SELECT 1"))

    checks = {"database": _check(database), "queue": _check(lambda: queue.depth(st.settings.queue, "cpu"))}
    if any(v != "ok" for v in checks.values()):
        raise Problem(503, f"Not ready: {checks}", "NOT_READY", checks=checks)
    return schemas.Health(status="ok", checks=checks)


def live_workers(s: Session) -> int:
    """Workers that are not stopped and sent a heartbeat in the last minute."""
    rows = s.scalars(select(WorkerRow).where(WorkerRow.state != "stopped")).all()
    now = utcnow()
    return sum(1 for r in rows if (now - aware(r.heartbeat_at)).total_seconds() < 60)


def metrics_text(st: AppState) -> str:
    """Jobs by state, queue depth per pool and live workers in Prometheus' text format."""
    reg = CollectorRegistry()
    g_jobs = Gauge("photofield_jobs", "Jobs by state", ["state"], registry=reg)
    g_queue = Gauge("photofield_queue_depth", "Messages waiting per pool", ["pool"], registry=reg)
    g_workers = Gauge("photofield_workers", "Workers seen in the last minute", registry=reg)
    with st.db.session() as s:
        for state, n in s.execute(select(Job.state, func.count(Job.id)).group_by(Job.state)):
            g_jobs.labels(state).set(n)
        g_workers.set(live_workers(s))
    for pool in queue.POOLS:
        try:
            g_queue.labels(pool).set(queue.depth(st.settings.queue, pool))
        except Exception:
            pass
    return generate_latest(reg).decode()


def _queue_backend(settings: Settings) -> str:
    return "redis" if settings.queue.startswith("redis") else "sqlite"


def info(st: AppState, p: Principal) -> schemas.Info:
    import pycolmap
    import torch

    with st.db.session() as s:
        workers = live_workers(s)
    return schemas.Info(
        version=VERSION, owner=schemas.InfoOwner(id=p.owner_id, name=p.name, role=p.role),
        devices=["cpu"] + [f"cuda:{i}" for i in range(torch.cuda.device_count())],
        queue_backend=_queue_backend(st.settings), database=st.db.kind, methods=list(METHODS),
        versions={"photofield": VERSION, "python": platform.python_version(), "torch": str(torch.__version__),
                  "pycolmap": pycolmap.__version__},
        capacity={"workers": workers, "free_disk_bytes": st.storage.free_bytes()},
        limits=st.settings.limits.model_dump())


def list_workers(s: Session) -> schemas.WorkerList:
    now = utcnow()
    rows = s.scalars(select(WorkerRow).order_by(WorkerRow.started_at.desc()).limit(200)).all()
    return schemas.WorkerList(items=[
        schemas.Worker(id=r.id, pool=r.pool, host=r.host, pid=r.pid, device=r.device, state=r.state,
                       current_job=r.current_job, heartbeat_age_seconds=(now - aware(r.heartbeat_at)).total_seconds())
        for r in rows])


def queue_status(s: Session, settings: Settings) -> schemas.Queue:
    """Per pool: jobs queued and running (the database's view) and messages waiting (the queue's)."""
    pools = {}
    for pool in queue.POOLS:
        queued = s.scalar(select(func.count(Job.id)).where(Job.pool == pool, Job.state == "queued"))
        running = s.scalar(select(func.count(Job.id)).where(Job.pool == pool, Job.state == "running"))
        pools[pool] = schemas.QueuePool(queued=queued, running=running, messages=queue.depth(settings.queue, pool))
    return schemas.Queue(backend=_queue_backend(settings), pools=pools)
