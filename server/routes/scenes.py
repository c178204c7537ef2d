"""Scenes: create, list, read (with images and warnings), delete."""

from __future__ import annotations

from fastapi import APIRouter, Response

from server import schemas
from server.deps import CurrentUser, PageDep, SessionDep, StateDep
from server.services import scenes

router = APIRouter(tags=["scenes"], responses={429: {}})  # 429: failed-auth rate limit


@router.post("/scenes", operation_id="createScene", status_code=201, responses={401: {}, 422: {}})
def create_scene(p: CurrentUser, session: SessionDep, body: schemas.SceneCreate | None = None) -> schemas.Scene:
    return scenes.create_scene(session, p, body)


@router.get("/scenes", operation_id="listScenes", responses={401: {}, 422: {}})
def list_scenes(p: CurrentUser, session: SessionDep, page: PageDep) -> schemas.SceneList:
    return scenes.list_scenes(session, p, page)


@router.get("/scenes/{scene_id}", operation_id="getScene", responses={401: {}, 404: {}})
def get_scene(scene_id: str, p: CurrentUser, session: SessionDep) -> schemas.SceneDetail:
    return scenes.get_scene(session, p, scene_id)


@router.delete("/scenes/{scene_id}", operation_id="deleteScene", status_code=204, responses={401: {}, 404: {}})
def delete_scene(scene_id: str, p: CurrentUser, st: StateDep) -> Response:
    scenes.delete_scene(st, p, scene_id)
    return Response(status_code=204)
