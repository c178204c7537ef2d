"""Fly-through videos of a finished job: make one (a video job on the queue), list those made."""

from __future__ import annotations

from fastapi import APIRouter

from server import schemas
from server.deps import CurrentUser, StateDep
from server.services import videos

router = APIRouter(tags=["videos"], responses={429: {}})  # 429: failed-auth rate limit


@router.post("/jobs/{job_id}/videos", operation_id="createVideo", status_code=201,
             responses={401: {}, 404: {}, 409: {}, 422: {}})
def create_video(job_id: str, body: schemas.VideoCreate, p: CurrentUser, st: StateDep) -> schemas.Job:
    return videos.create_video(st, p, job_id, body)


@router.get("/jobs/{job_id}/videos", operation_id="listVideos", responses={401: {}, 404: {}})
def list_videos(job_id: str, p: CurrentUser, st: StateDep) -> schemas.JobList:
    return videos.list_videos(st, p, job_id)
