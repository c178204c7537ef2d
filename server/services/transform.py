"""A job's view transform (worker/frame.py): read it (the estimated one until one is saved) and save it; the
artifact downloads serve the exports in its aligned frame (worker/reframe.py)."""

from __future__ import annotations

import math

from server import schemas
from server.app import AppState
from server.auth import Principal
from server.problems import Problem
from server.services.common import ensure_job
from worker.frame import Box, ViewTransform, job_transform, save_transform

NO_SCENE_HINT = "The transform needs the job's cameras: wait until the job has run its SfM (or ingest) stage."


def out(vt: ViewTransform) -> schemas.ViewTransform:
    crop = None if vt.crop is None else schemas.CropBox(min=list(vt.crop.min), max=list(vt.crop.max))
    return schemas.ViewTransform(up=list(vt.up), scale=vt.scale, translation=list(vt.translation), crop=crop,
                                 source=vt.source, matrix=vt.matrix().tolist(), key=vt.key(),
                                 estimate=vt.estimate or {})


def current(st: AppState, job_id: str) -> ViewTransform:
    vt = job_transform(st.storage.job_dir(job_id))
    if vt is None:
        raise Problem(409, "The job has no scene yet.", "CONFLICT", NO_SCENE_HINT)
    return vt


def get_transform(st: AppState, p: Principal, job_id: str) -> schemas.ViewTransform:
    ensure_job(st.db, p, job_id)
    return out(current(st, job_id))


def _finite(name: str, v: list[float]) -> None:
    if not all(math.isfinite(x) for x in v):
        raise Problem(422, f"{name} must be finite numbers.", "VALIDATION_ERROR")


def put_transform(st: AppState, p: Principal, job_id: str, body: schemas.ViewTransformIn) -> schemas.ViewTransform:
    """Saves the transform (422 for a zero or non-finite up, or a crop box that is empty on an axis); fields
    left out keep the current transform's up and the defaults (no shift, no crop)."""
    ensure_job(st.db, p, job_id)
    base = current(st, job_id)
    fields = body.model_fields_set
    up = list(body.up) if "up" in fields and body.up is not None else list(base.up)
    _finite("up", up)
    if math.sqrt(sum(x * x for x in up)) < 1e-9:
        raise Problem(422, "up must not be the zero vector.", "VALIDATION_ERROR",
                      "Give the direction that should point up, e.g. the normal of the floor.")
    translation = list(body.translation) if "translation" in fields and body.translation is not None else [0, 0, 0]
    _finite("translation", translation)
    crop = None
    if "crop" in fields and body.crop is not None:
        _finite("crop", [*body.crop.min, *body.crop.max])
        if not all(a < b for a, b in zip(body.crop.min, body.crop.max, strict=True)):
            raise Problem(422, "The crop box's min must be below its max on every axis.", "VALIDATION_ERROR",
                          "min and max are opposite corners in the aligned frame (+Z up).")
        crop = Box(tuple(body.crop.min), tuple(body.crop.max))
    vt = ViewTransform.from_json({"up": up, "scale": body.scale, "translation": translation, "source": "user",
                                  "crop": None if crop is None else {"min": crop.min, "max": crop.max}})
    save_transform(st.storage.job_dir(job_id), vt)
    return out(vt)
