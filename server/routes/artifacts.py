"""A job's artifacts: the list, downloads (Range requests) and single-frame renders."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Header, Query
from fastapi.responses import FileResponse, Response

from server import schemas
from server.deps import CurrentUser, StateDep
from server.services import artifacts, transform

router = APIRouter(tags=["artifacts"], responses={429: {}})  # 429: failed-auth rate limit
_BINARY = {"schema": {"type": "string", "format": "binary"}}


@router.get("/jobs/{job_id}/artifacts", operation_id="listArtifacts", response_model=schemas.ArtifactList,
            responses={401: {}, 404: {}})
async def list_artifacts(job_id: str, p: CurrentUser, st: StateDep) -> Response:
    # Polled with the job's status: two indexed reads on the event loop, as GET /jobs/{id}.
    return Response(artifacts.list_artifacts(st, p, job_id).model_dump_json(), media_type="application/json")


@router.get("/jobs/{job_id}/artifacts/{name}", operation_id="getArtifact", response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": _BINARY}},
                       206: {"description": "Partial content", "content": {"application/octet-stream": _BINARY}},
                       401: {}, 404: {}, 416: {}})
def get_artifact(job_id: str, name: str, p: CurrentUser, st: StateDep,
                 frame: Literal["aligned", "original"] = "aligned",
                 range_: Annotated[str | None, Header(alias="range", include_in_schema=False)] = None) -> Response:
    """splat.ply, scene.splat, scene.spz, the meshes and cameras.json in the aligned frame of the job's view
    transform, unless frame=original."""
    return file_response(artifacts.artifact_file(st, p, job_id, name, frame), range_)


def file_response(f: artifacts.ArtifactFile, range_: str | None) -> Response:
    """The whole file, or the one byte range asked for (206)."""
    if not range_:
        return FileResponse(f.path, media_type=f.media_type, filename=f.name, headers={"Accept-Ranges": "bytes"})
    start, end = artifacts.byte_range(range_, f.size)
    return Response(artifacts.read_range(f, start, end), status_code=206, media_type=f.media_type,
                    headers={"Content-Range": f"bytes {start}-{end}/{f.size}", "Accept-Ranges": "bytes",
                             "Content-Disposition": f'attachment; filename="{f.name}"'})


@router.get("/jobs/{job_id}/render", operation_id="renderView", response_class=Response,
            responses={200: {"content": {"image/jpeg": _BINARY}}, 401: {}, 404: {}, 409: {}, 422: {}})
def render_view(job_id: str, pose: str, p: CurrentUser, st: StateDep,
                w: Annotated[int, Query(ge=16, le=1920)] = 320, h: Annotated[int, Query(ge=16, le=1920)] = 240,
                fov: Annotated[float, Query(ge=5, le=150)] = 50.0) -> Response:
    data = artifacts.render_view(st, p, job_id, pose, w, h, fov)
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "no-store"})


@router.get("/jobs/{job_id}/transform", operation_id="getTransform", responses={401: {}, 404: {}, 409: {}})
def get_transform(job_id: str, p: CurrentUser, st: StateDep) -> schemas.ViewTransform:
    return transform.get_transform(st, p, job_id)


@router.put("/jobs/{job_id}/transform", operation_id="putTransform", responses={401: {}, 404: {}, 409: {}, 422: {}})
def put_transform(job_id: str, body: schemas.ViewTransformIn, p: CurrentUser, st: StateDep) -> schemas.ViewTransform:
    return transform.put_transform(st, p, job_id, body)
