"""Scenes: create, list, read with their images, delete (with their jobs and files)."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server import schemas
from server.app import AppState
from server.auth import Principal
from server.services.common import Page, owned_scene, paged, visible
from worker.runtime import jobs as jobstate
from worker.store import Image, Job, Scene, utcnow

_PHOTO_HINT = "Take 20+ photos with about 60% overlap between neighbouring shots."


def scene_out(s: Session, scene: Scene) -> schemas.Scene:
    n, total = s.execute(select(func.count(Image.id), func.coalesce(func.sum(Image.bytes), 0))
                         .where(Image.scene_id == scene.id)).one()
    return schemas.Scene(id=scene.id, name=scene.name, created_at=scene.created_at.isoformat(), n_images=n,
                         bytes=int(total))


def image_out(im: Image) -> schemas.Image:
    return schemas.Image(id=im.id, name=im.name, sha256=im.sha256, width=im.width, height=im.height,
                         bytes=im.bytes, format=im.format)


def scene_warnings(n_images: int) -> list[schemas.Warning]:
    if n_images < 8:
        return [schemas.Warning(code="TOO_FEW_IMAGES", severity="error", hint=_PHOTO_HINT,
                                message=f"{n_images} images; reconstruction needs at least 8.")]
    if n_images < 20:
        return [schemas.Warning(code="TOO_FEW_IMAGES", severity="warning", hint=_PHOTO_HINT,
                                message=f"Only {n_images} images; 20+ give much more reliable results.")]
    return []


def create_scene(s: Session, p: Principal, body: schemas.SceneCreate | None) -> schemas.Scene:
    scene = Scene(owner_id=p.owner_id, name=(body.name if body else "") or "", created_at=utcnow(), warnings=[])
    s.add(scene)
    s.flush()
    return scene_out(s, scene)


def list_scenes(s: Session, p: Principal, page: Page) -> schemas.SceneList:
    rows, total = paged(s, visible(select(Scene), Scene, p), Scene.created_at.desc(), page)
    return schemas.SceneList(items=[scene_out(s, r) for r in rows], total=total)


def get_scene(s: Session, p: Principal, scene_id: str) -> schemas.SceneDetail:
    scene = owned_scene(s, p, scene_id)
    images = s.scalars(select(Image).where(Image.scene_id == scene_id).order_by(Image.name)).all()
    return schemas.SceneDetail(**dict(scene_out(s, scene)), images=[image_out(i) for i in images],
                               warnings=scene_warnings(len(images)))


def delete_scene(st: AppState, p: Principal, scene_id: str) -> None:
    """Cancels the scene's queued and running jobs first, then deletes the rows and the folders. Blobs are
    content-addressed and may be shared with other scenes: they stay."""
    with st.db.session() as s:
        owned_scene(s, p, scene_id)
        active = list(s.scalars(select(Job.id).where(Job.scene_id == scene_id,
                                                     Job.state.in_(("queued", "running")))))
    for job_id in active:
        try:
            jobstate.request_cancel(st.db, job_id)
        except jobstate.TransitionError:
            pass
    with st.db.session() as s:
        all_jobs = list(s.scalars(select(Job.id).where(Job.scene_id == scene_id)))
        s.delete(s.get(Scene, scene_id))
    for job_id in all_jobs:
        st.storage.remove_tree(st.storage.job_dir(job_id))
    st.storage.remove_tree(st.storage.scene_dir(scene_id))
