"""Operations: health, readiness, Prometheus metrics, info, options, workers, queue."""

from __future__ import annotations

import platform
from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import PlainTextResponse
from prometheus_client import CollectorRegistry, Gauge, generate_latest
from sqlalchemy import func, select, text

from server.auth import Principal, authenticate, require_operator
from server.deps import state
from server.problems import Problem
from worker.runtime import queue
from worker.store import Job, WorkerRow, utcnow
from worker.store.db import aware

root = APIRouter(tags=["operations"])
router = APIRouter(tags=["operations"], responses={429: {}})  # 429: failed-auth rate limit

VERSION = "0.1.0"


@root.get("/healthz")
def healthz():
    return {"status": "ok"}


@root.get("/readyz", responses={503: {}})
def readyz(request: Request):
    st = state(request)
    checks: dict[str, str] = {}
    try:
        with st.db.session() as s:
            s.execute(text("SELECT 1"))
        checks["database"] = "ok"
    except Exception as e:
        checks["database"] = f"error: {e}"
    try:
        queue.depth(st.settings.queue, "cpu")
        checks["queue"] = "ok"
    except Exception as e:
        checks["queue"] = f"error: {e}"
    if any(v != "ok" for v in checks.values()):
        raise Problem(503, f"Not ready: {checks}", "NOT_READY", checks=checks)
    return {"status": "ok", "checks": checks}


@root.get("/metrics")
def metrics(request: Request):
    st = state(request)
    reg = CollectorRegistry()
    g_jobs = Gauge("photofield_jobs", "Jobs by state", ["state"], registry=reg)
    g_queue = Gauge("photofield_queue_depth", "Messages waiting per pool", ["pool"], registry=reg)
    g_workers = Gauge("photofield_workers", "Workers seen in the last minute", registry=reg)
    with st.db.session() as s:
        for state_, n in s.execute(select(Job.state, func.count(Job.id)).group_by(Job.state)):
            g_jobs.labels(state_).set(n)
        g_workers.set(_live_workers(s))
    for pool in queue.POOLS:
        try:
            g_queue.labels(pool).set(queue.depth(st.settings.queue, pool))
        except Exception:
            pass
    return PlainTextResponse(generate_latest(reg).decode(), media_type="text/plain; version=0.0.4")


def _live_workers(s) -> int:
    rows = s.scalars(select(WorkerRow).where(WorkerRow.state != "stopped")).all()
    now = utcnow()
    return sum(1 for r in rows if (now - aware(r.heartbeat_at)).total_seconds() < 60)


@router.get("/info", responses={401: {}})
def info(request: Request, p: Principal = Depends(authenticate)):
    st = state(request)
    import pycolmap
    import torch

    devices = ["cpu"] + [f"cuda:{i}" for i in range(torch.cuda.device_count())]
    with st.db.session() as s:
        workers = _live_workers(s)
    lim = st.settings.limits
    return {
        "version": VERSION, "owner": {"id": p.owner_id, "name": p.name, "role": p.role}, "devices": devices,
        "queue_backend": "redis" if st.settings.queue.startswith("redis") else "sqlite",
        "database": st.db.kind, "methods": ["sfm", "gaussians", "nerf"],
        "versions": {"photofield": VERSION, "python": platform.python_version(), "torch": torch.__version__,
                     "pycolmap": pycolmap.__version__},
        "capacity": {"workers": workers, "free_disk_bytes": st.storage.free_bytes()},
        "limits": lim.model_dump(),
    }


SFM_OPTIONS: list[dict[str, Any]] = [
    {"name": "max_size", "type": "int", "default": 1600, "min": 256, "max": 8192,
     "help": "Long side (px) of the working copy of each image."},
    {"name": "eval_split", "type": "choice", "default": "auto", "choices": ["auto", "test", "every-8th", "none"],
     "help": "Held-out views for evaluation: the dataset's test split, every 8th image, or none."},
    {"name": "seed", "type": "int", "default": 0, "min": 0, "max": 2**31 - 1, "help": "Random seed."},
    {"name": "downscale", "type": "float", "default": 1.0, "min": 1.0, "max": 16.0,
     "help": "Train and evaluate at 1/N of the input resolution (training methods)."},
    {"name": "device", "type": "choice", "default": "auto", "choices": ["auto", "cpu", "cuda"],
     "help": "Where to train; auto picks a GPU when the worker has one."},
]
PRESET_HELP = {
    "preview": "Seconds to a first look; lower quality.",
    "balanced": "Good quality in minutes.",
    "quality": "Best quality; slowest.",
    "auto": "Sized to the scene; stops when held-out quality stops improving.",
}


def method_options(method: str) -> list[dict[str, Any]]:
    if method == "sfm":
        return list(SFM_OPTIONS)
    from worker.methods import get_method

    own = list(get_method(method).OPTIONS)
    names = {o["name"] for o in own}
    return own + [o for o in SFM_OPTIONS if o["name"] not in names]


def validate_options(method: str, options: dict[str, Any]) -> dict[str, Any]:
    """Reject unknown options and values of the wrong type or out of range (422)."""
    spec = {o["name"]: o for o in method_options(method)}
    errors = []
    clean: dict[str, Any] = {}
    for k, v in (options or {}).items():
        o = spec.get(k)
        if o is None:
            errors.append({"loc": ["body", "options", k], "msg": f"unknown option for {method}"})
            continue
        t = o["type"]
        ok = (t == "int" and isinstance(v, int) and not isinstance(v, bool)) or \
             (t == "float" and isinstance(v, int | float) and not isinstance(v, bool)) or \
             (t == "bool" and isinstance(v, bool)) or (t in ("string",) and isinstance(v, str)) or \
             (t == "choice" and v in (o.get("choices") or []))
        if ok and t in ("int", "float"):
            if o.get("min") is not None and v < o["min"] or o.get("max") is not None and v > o["max"]:
                ok = False
        if not ok:
            errors.append({"loc": ["body", "options", k], "msg": f"invalid value {v!r} ({t}, range "
                                                                 f"{o.get('min')}..{o.get('max')}, choices {o.get('choices')})"})
            continue
        clean[k] = v
    if errors:
        raise Problem(422, "Invalid job options.", "VALIDATION_ERROR", errors=errors)
    return clean


@router.get("/options", responses={401: {}})
def options(p: Principal = Depends(authenticate)):
    from server.presets import typical_costs

    out = []
    for method in ("sfm", "gaussians", "nerf"):
        try:
            opts = method_options(method)
        except Exception:  # a method whose module fails to import is not offered
            continue
        presets = [{"name": n, "help": PRESET_HELP[n], "typical": typical_costs(method, n)}
                   for n in PRESET_HELP] if method != "sfm" else [{"name": "balanced", "help": "Standard SfM.",
                                                                   "typical": {}}]
        out.append({"method": method, "presets": presets, "options": opts})
    return {"methods": out}


@router.get("/workers", responses={401: {}, 403: {}})
def workers(request: Request, p: Principal = Depends(authenticate)):
    require_operator(p)
    st = state(request)
    now = utcnow()
    with st.db.session() as s:
        rows = s.scalars(select(WorkerRow).order_by(WorkerRow.started_at.desc()).limit(200)).all()
        return {"items": [{"id": r.id, "pool": r.pool, "host": r.host, "pid": r.pid, "device": r.device,
                           "state": r.state, "current_job": r.current_job,
                           "heartbeat_age_seconds": (now - aware(r.heartbeat_at)).total_seconds()} for r in rows]}


@router.get("/queue", responses={401: {}, 403: {}})
def queue_depth(request: Request, p: Principal = Depends(authenticate)):
    require_operator(p)
    st = state(request)
    pools = {}
    with st.db.session() as s:
        for pool in queue.POOLS:
            queued = s.scalar(select(func.count(Job.id)).where(Job.pool == pool, Job.state == "queued"))
            running = s.scalar(select(func.count(Job.id)).where(Job.pool == pool, Job.state == "running"))
            pools[pool] = {"queued": queued, "running": running, "messages": queue.depth(st.settings.queue, pool)}
    return {"backend": "redis" if st.settings.queue.startswith("redis") else "sqlite", "pools": pools}
