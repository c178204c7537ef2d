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
