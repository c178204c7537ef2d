"""Operations: health, readiness, Prometheus metrics, info, options, workers, queue."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import PlainTextResponse

from server import schemas
from server.deps import CurrentUser, OperatorUser, SessionDep, SettingsDep, StateDep
from server.problems import Problem
from server.services import ops

root = APIRouter(tags=["operations"])
router = APIRouter(tags=["operations"], responses={429: {}})  # 429: failed-auth rate limit


@root.get("/healthz", operation_id="healthz")
def healthz() -> schemas.Health:
    return schemas.Health(status="ok")


@root.get("/readyz", operation_id="readyz", responses={503: {}})
def readyz(st: StateDep) -> schemas.Health:
    return ops.readiness(st)


@root.get("/metrics", operation_id="metrics", response_class=PlainTextResponse)
def metrics(st: StateDep) -> PlainTextResponse:
    return PlainTextResponse(ops.metrics_text(st), media_type="text/plain; version=0.0.4")


@router.get("/info", operation_id="getInfo", responses={401: {}})
def info(st: StateDep, p: CurrentUser) -> schemas.Info:
    return ops.info(st, p)


PRESET_HELP = {
    "preview": "Seconds to a first look; lower quality.",
    "balanced": "Good quality in minutes.",
    "quality": "Best quality; slowest.",
    "auto": "Sized to the scene; stops when held-out quality stops improving.",
}


def method_options(method: str) -> list[dict[str, Any]]:
    """The options document of a method: its config's options, then the ones every request takes. Both come
    from config metadata (worker/options.py), so this, the CLI's -o and the web form agree."""
    from worker.options import describe
    from worker.pipeline import RequestOptions

    common = describe(RequestOptions())
    if method == "sfm":
        return common
    from worker.methods import get_method

    own = list(get_method(method).OPTIONS)
    names = {o["name"] for o in own}
    return own + [o for o in common if o["name"] not in names]


def validate_options(method: str, options: dict[str, Any]) -> dict[str, Any]:
    """Reject unknown options and values of the wrong type or out of range (422)."""
    from worker.options import validate

    clean, errors = validate(method_options(method), options)
    if errors:
        for e in errors:
            if e["msg"] == "unknown option":
                e["msg"] = f"unknown option for {method}"
        raise Problem(422, "Invalid job options.", "VALIDATION_ERROR", errors=errors)
    return clean


@router.get("/options", operation_id="getOptions", response_model=schemas.Options, responses={401: {}})
def options(p: CurrentUser):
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


@router.get("/workers", operation_id="listWorkers", responses={401: {}, 403: {}})
def workers(session: SessionDep, _: OperatorUser) -> schemas.WorkerList:
    return ops.list_workers(session)


@router.get("/queue", operation_id="getQueue", responses={401: {}, 403: {}})
def queue_depth(session: SessionDep, settings: SettingsDep, _: OperatorUser) -> schemas.Queue:
    return ops.queue_status(session, settings)
