"""Uploads into a scene: multipart (many files, zips expanded, videos sampled), chunked and resumable
(init -> parts -> commit), and known camera poses."""

from __future__ import annotations

from collections.abc import AsyncIterator, Sequence
from contextlib import asynccontextmanager
from typing import Annotated

from fastapi import APIRouter, Path, Request

from server import schemas
from server.deps import CurrentUser, SessionDep, StateDep
from server.problems import Problem
from server.services import poses, uploads
from server.services.common import ensure_scene
from worker.settings import Limits

router = APIRouter(tags=["uploads"], responses={429: {}})  # 429: failed-auth rate limit
_CODES = {401: {}, 404: {}, 413: {}, 422: {}, 507: {}}


@asynccontextmanager
async def multipart_files(request: Request, limits: Limits) -> AsyncIterator[Sequence[uploads.UploadedFile]]:
    """The files of the multipart field `files` (422 when the body is not multipart or has none); the form's
    temporary files are closed afterwards."""
    if not request.headers.get("content-type", "").startswith("multipart/form-data"):
        raise Problem(422, "Send the images as multipart/form-data in the field 'files'.", "UPLOAD_INVALID")
    try:
        form = await request.form(max_files=limits.max_files_per_request, max_fields=100)
    except Exception as e:
        raise Problem(422, f"The multipart body could not be read: {e}", "UPLOAD_INVALID") from e
    try:
        files = [f for f in form.getlist("files") if hasattr(f, "filename")]
        if not files:
            raise Problem(422, "No files in the field 'files'.", "UPLOAD_INVALID")
        yield files
    finally:
        await form.close()


@router.post("/scenes/{scene_id}/images", operation_id="uploadImages", responses=_CODES)
async def upload_images(scene_id: str, request: Request, p: CurrentUser, st: StateDep) -> schemas.UploadResult:
    uploads.check_request(st, p, scene_id, int(request.headers.get("content-length") or 0))
    async with multipart_files(request, st.settings.limits) as files:
        return await uploads.accept_files(st, p, scene_id, files)


@router.post("/scenes/{scene_id}/uploads", operation_id="createUpload", status_code=201, responses=_CODES)
def create_upload(scene_id: str, body: schemas.UploadCreate, p: CurrentUser, st: StateDep) -> schemas.UploadSession:
    return uploads.create_upload(st, p, scene_id, body)


@router.get("/uploads/{upload_id}", operation_id="getUpload", responses={401: {}, 404: {}})
def get_upload(upload_id: str, p: CurrentUser, session: SessionDep) -> schemas.UploadSession:
    return uploads.get_upload(session, p, upload_id)


@router.put("/uploads/{upload_id}/parts/{part}", operation_id="putUploadPart", responses=_CODES)
async def put_part(upload_id: str, part: Annotated[int, Path(ge=0, le=100000)], request: Request, p: CurrentUser,
                   st: StateDep) -> schemas.UploadSession:
    return await uploads.put_part(st, p, upload_id, part, request.stream())


@router.post("/uploads/{upload_id}/commit", operation_id="commitUpload", responses={401: {}, 404: {}, 409: {}, 422: {}})
def commit_upload(upload_id: str, p: CurrentUser, st: StateDep) -> schemas.UploadResult:
    return uploads.commit_upload(st, p, upload_id)


@router.post("/scenes/{scene_id}/poses", operation_id="uploadPoses", responses={401: {}, 404: {}, 422: {}})
async def upload_poses(scene_id: str, request: Request, p: CurrentUser, st: StateDep) -> schemas.PosesResult:
    """Known cameras as a NeRF/Instant-NGP transforms document: SfM is then skipped for this scene."""
    ensure_scene(st.db, p, scene_id)
    return poses.accept_poses(st, p, scene_id, await request.body())
