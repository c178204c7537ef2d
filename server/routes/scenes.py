"""Scenes and uploads: multipart (many files, zips expanded) and chunked/resumable (init → parts → commit)."""

from __future__ import annotations

import hashlib
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi import Path as PathParam
from fastapi.responses import Response
from pydantic import BaseModel, Field
from sqlalchemy import func, select

from server.auth import Principal, authenticate
from server.deps import owned_scene, state
from server.problems import Problem
from worker.ingest import IngestConfig, _looks_like_video, probe_image
from worker.ingest.archive import extract_zip
from worker.runtime import jobs as jobstate
from worker.storage import safe_name
from worker.store import Image, Job, Scene, Upload, utcnow

router = APIRouter(tags=["scenes"], responses={429: {}})  # 429: failed-auth rate limit


class SceneCreate(BaseModel):
    name: str = Field(default="", max_length=200)


class UploadCreate(BaseModel):
    name: str = Field(max_length=255, min_length=1)
    size: int = Field(ge=1)
    part_size: int = Field(default=8 * 1024**2, ge=65536, le=64 * 1024**2)


def scene_json(s, scene: Scene) -> dict[str, Any]:
    n, total = s.execute(select(func.count(Image.id), func.coalesce(func.sum(Image.bytes), 0))
                         .where(Image.scene_id == scene.id)).one()
    return {"id": scene.id, "name": scene.name, "created_at": scene.created_at.isoformat(), "n_images": n,
            "bytes": int(total)}


def image_json(im: Image) -> dict[str, Any]:
    return {"id": im.id, "name": im.name, "sha256": im.sha256, "width": im.width, "height": im.height,
            "bytes": im.bytes, "format": im.format}


@router.post("/scenes", status_code=201, responses={401: {}, 422: {}})
def create_scene(request: Request, body: SceneCreate | None = None, p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        scene = Scene(owner_id=p.owner_id, name=(body.name if body else "") or "", created_at=utcnow(), warnings=[])
        s.add(scene)
        s.flush()
        return scene_json(s, scene)


@router.get("/scenes", responses={401: {}, 422: {}})
def list_scenes(request: Request, limit: int = Query(100, ge=1, le=500), offset: int = Query(0, ge=0, le=1_000_000_000),
                p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        q = select(Scene)
        if not p.operator:
            q = q.where(Scene.owner_id == p.owner_id)
        total = s.scalar(select(func.count()).select_from(q.subquery()))
        rows = s.scalars(q.order_by(Scene.created_at.desc()).limit(limit).offset(offset)).all()
        return {"items": [scene_json(s, r) for r in rows], "total": total}


@router.get("/scenes/{scene_id}", responses={401: {}, 404: {}})
def get_scene(scene_id: str, request: Request, p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        scene = owned_scene(s, p, scene_id)
        images = s.scalars(select(Image).where(Image.scene_id == scene_id).order_by(Image.name)).all()
        return {**scene_json(s, scene), "images": [image_json(i) for i in images],
                "warnings": scene_warnings(len(images))}


@router.delete("/scenes/{scene_id}", status_code=204, responses={401: {}, 404: {}})
def delete_scene(scene_id: str, request: Request, p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        owned_scene(s, p, scene_id)
        job_ids = s.scalars(select(Job.id).where(Job.scene_id == scene_id, Job.state.in_(("queued", "running"))))
        job_ids = list(job_ids)
    for jid in job_ids:
        try:
            jobstate.request_cancel(st.db, jid)
        except jobstate.TransitionError:
            pass
    with st.db.session() as s:
        all_jobs = list(s.scalars(select(Job.id).where(Job.scene_id == scene_id)))
        s.delete(s.get(Scene, scene_id))
    for jid in all_jobs:
        st.storage.remove_tree(st.storage.job_dir(jid))
    st.storage.remove_tree(st.storage.scene_dir(scene_id))
    # Blobs are content-addressed and may be shared with other scenes: they stay.
    return Response(status_code=204)


def scene_warnings(n_images: int) -> list[dict[str, Any]]:
    if n_images < 8:
        return [{"code": "TOO_FEW_IMAGES", "severity": "error",
                 "message": f"{n_images} images; reconstruction needs at least 8.",
                 "hint": "Take 20+ photos with about 60% overlap between neighbouring shots."}]
    if n_images < 20:
        return [{"code": "TOO_FEW_IMAGES", "severity": "warning",
                 "message": f"Only {n_images} images; 20+ give much more reliable results.",
                 "hint": "Take 20+ photos with about 60% overlap between neighbouring shots."}]
    return []


# -------------------------------------------------------------------------------------------- uploads

def _precheck(st, request: Request, declared: int | None) -> None:
    lim = st.settings.limits
    size = declared if declared is not None else int(request.headers.get("content-length") or 0)
    if size > lim.max_request_bytes:
        raise Problem(413, f"The upload is {size} bytes; the limit is {lim.max_request_bytes}.", "UPLOAD_TOO_LARGE")
    if st.storage.free_bytes() - size < lim.min_free_bytes:
        raise Problem(507, "The server's disk is nearly full; nothing was written.", "DISK_FULL")


def _owner_bytes(s, owner_id: str) -> int:
    return int(s.scalar(select(func.coalesce(func.sum(Image.bytes), 0)).join(Scene, Image.scene_id == Scene.id)
                        .where(Scene.owner_id == owner_id)) or 0)


class _Ingestor:
    """Accepts files into one scene: sniff + decode check, content-addressed blob, unique display name."""

    def __init__(self, st, s, scene: Scene, owner_id: str):
        self.st, self.s, self.scene = st, s, scene
        self.cfg = IngestConfig(max_pixels=st.settings.limits.max_pixels)
        self.results: list[dict[str, Any]] = []
        existing = s.scalars(select(Image).where(Image.scene_id == scene.id)).all()
        self.names = {i.name for i in existing}
        self.by_sha = {i.sha256: i.name for i in existing}
        self.count = len(existing)
        self.owner_bytes = _owner_bytes(s, owner_id)

    def reject(self, name: str, code: str, reason: str) -> None:
        self.results.append({"name": name, "accepted": False, "code": code, "reason": reason, "image": None})

    def add_file(self, name: str, path: Path, sha: str | None = None) -> None:
        lim = self.st.settings.limits
        size = path.stat().st_size
        if size > lim.max_file_bytes:
            return self.reject(name, "UPLOAD_TOO_LARGE", f"{size} bytes exceeds the per-file limit of {lim.max_file_bytes}")
        if size == 0:
            return self.reject(name, "UPLOAD_INVALID", "empty file")
        with open(path, "rb") as f:
            head = f.read(4)
        if head == b"PK\x03\x04":
            return self.add_zip(name, path)
        with open(path, "rb") as f:
            head12 = f.read(12)
        if _looks_like_video(head12):
            return self.add_video(name, path)
        probe = probe_image(path, self.cfg)
        if not probe.ok:
            return self.reject(name, probe.code or "UPLOAD_INVALID", probe.reason or "not an image")
        if self.count >= lim.max_images_per_scene:
            return self.reject(name, "UPLOAD_TOO_LARGE", f"the scene already has {self.count} images (the limit)")
        if self.owner_bytes + size > lim.owner_max_bytes:
            return self.reject(name, "UPLOAD_TOO_LARGE", "your storage quota is used up")
        sha = sha or _sha256(path)
        if sha in self.by_sha:
            return self.reject(name, "UPLOAD_INVALID", f"duplicate of {self.by_sha[sha]} (identical content)")
        stem = safe_name(name, "image")
        display = stem
        i = 1
        while display in self.names:
            p = Path(stem)
            display = f"{p.stem}_{i}{p.suffix}"
            i += 1
        tmp = self.st.storage.tmp_path(uuid.uuid4().hex)
        shutil.copyfile(path, tmp)
        self.st.storage.put_blob(tmp, sha)
        im = Image(scene_id=self.scene.id, name=display, sha256=sha, bytes=size, width=probe.width,
                   height=probe.height, format=probe.format, created_at=utcnow())
        self.s.add(im)
        self.s.flush()
        self.names.add(display)
        self.by_sha[sha] = display
        self.count += 1
        self.owner_bytes += size
        self.results.append({"name": name, "accepted": True, "code": None, "reason": None, "image": image_json(im)})

    def add_zip(self, name: str, path: Path) -> None:
        lim = self.st.settings.limits
        cfg = IngestConfig(max_files=lim.max_zip_entries, max_total_bytes=lim.max_zip_bytes, max_pixels=lim.max_pixels)
        with tempfile.TemporaryDirectory(dir=self.st.storage.root / "tmp") as d:
            try:
                root, rejected = extract_zip(path, Path(d) / "x", cfg)
            except Exception as e:  # PipelineError for unreadable archives
                return self.reject(name, getattr(e, "code", "UPLOAD_INVALID"), str(e))
            for r in rejected:
                self.reject(f"{name}/{r['name']}", r.get("code", "UPLOAD_INVALID"), r["reason"])
            for f in sorted(p for p in root.rglob("*") if p.is_file()):
                rel = f.relative_to(root).as_posix()
                self.add_file(rel.replace("/", "__"), f)

    def add_video(self, name: str, path: Path) -> None:
        """A phone video: the sharpest frame of each time slot becomes an image of the scene."""
        from worker.context import StageContext
        from worker.errors import PipelineError
        from worker.ingest.video import ingest_video

        lim = self.st.settings.limits
        with tempfile.TemporaryDirectory(dir=self.st.storage.root / "tmp") as d:
            cfg = IngestConfig(max_pixels=lim.max_pixels, preflight=False)
            try:
                res = ingest_video(path, Path(d), cfg, StageContext(out_dir=Path(d)))
            except PipelineError as e:
                return self.reject(name, e.code, e.message)
            stem = Path(safe_name(name, "video")).stem
            for im in res.images:
                self.add_file(f"{stem}__{Path(im.name).name}", Path(im.path))

    def summary(self) -> dict[str, Any]:
        acc = sum(1 for r in self.results if r["accepted"])
        return {"files": self.results, "accepted": acc, "rejected": len(self.results) - acc,
                "warnings": scene_warnings(self.count)}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(1 << 20):
            h.update(b)
    return h.hexdigest()


@router.post("/scenes/{scene_id}/images", tags=["uploads"], responses={401: {}, 404: {}, 413: {}, 422: {}, 507: {}})
async def upload_images(scene_id: str, request: Request, p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        owned_scene(s, p, scene_id)
    _precheck(st, request, None)
    lim = st.settings.limits
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith("multipart/form-data"):
        raise Problem(422, "Send the images as multipart/form-data in the field 'files'.", "UPLOAD_INVALID")
    try:
        form = await request.form(max_files=lim.max_files_per_request, max_fields=100)
    except Exception as e:
        raise Problem(422, f"The multipart body could not be read: {e}", "UPLOAD_INVALID") from e
    try:
        uploads = [f for f in form.getlist("files") if hasattr(f, "filename")]
        if not uploads:
            raise Problem(422, "No files in the field 'files'.", "UPLOAD_INVALID")
        with st.db.session() as s:
            scene = owned_scene(s, p, scene_id)
            ing = _Ingestor(st, s, scene, p.owner_id)
            for up in uploads:
                name = up.filename or "file"
                with tempfile.NamedTemporaryFile(dir=st.storage.root / "tmp", delete=False) as tmp:
                    h = hashlib.sha256()
                    n = 0
                    too_big = False
                    while chunk := await up.read(1 << 20):
                        n += len(chunk)
                        if n > lim.max_file_bytes:
                            too_big = True
                            break
                        h.update(chunk)
                        tmp.write(chunk)
                tmp_path = Path(tmp.name)
                try:
                    if too_big:
                        ing.reject(name, "UPLOAD_TOO_LARGE", f"larger than the per-file limit of {lim.max_file_bytes} bytes")
                    else:
                        ing.add_file(name, tmp_path, h.hexdigest())
                finally:
                    tmp_path.unlink(missing_ok=True)
            return ing.summary()
    finally:
        await form.close()


def upload_json(u: Upload) -> dict[str, Any]:
    total = -(-u.size // u.part_size)
    received = sorted(set(u.parts))
    got = sum(min(u.part_size, u.size - i * u.part_size) for i in received)
    return {"id": u.id, "scene_id": u.scene_id, "name": u.name, "size": u.size, "part_size": u.part_size,
            "parts_total": total, "parts_received": received, "bytes_received": got,
            "complete": len(received) == total}


@router.post("/scenes/{scene_id}/uploads", status_code=201, tags=["uploads"],
             responses={401: {}, 404: {}, 413: {}, 422: {}, 507: {}})
def create_upload(scene_id: str, body: UploadCreate, request: Request, p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        owned_scene(s, p, scene_id)
    _precheck(st, request, body.size)
    with st.db.session() as s:
        u = Upload(scene_id=scene_id, owner_id=p.owner_id, name=body.name, size=body.size, part_size=body.part_size,
                   parts=[], created_at=utcnow())
        s.add(u)
        s.flush()
        st.storage.upload_dir(u.id).mkdir(parents=True, exist_ok=True)
        return upload_json(u)


def _owned_upload(s, p: Principal, upload_id: str) -> Upload:
    u = s.get(Upload, upload_id)
    if u is None or (u.owner_id != p.owner_id and not p.operator):
        raise Problem(404, f"No upload {upload_id}.", "NOT_FOUND")
    return u


@router.get("/uploads/{upload_id}", tags=["uploads"], responses={401: {}, 404: {}})
def get_upload(upload_id: str, request: Request, p: Principal = Depends(authenticate)):
    with state(request).db.session() as s:
        return upload_json(_owned_upload(s, p, upload_id))


@router.put("/uploads/{upload_id}/parts/{part}", tags=["uploads"],
            responses={401: {}, 404: {}, 413: {}, 422: {}, 507: {}})
async def put_part(upload_id: str, request: Request, part: int = PathParam(..., ge=0, le=100000),
                   p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        u = _owned_upload(s, p, upload_id)
        if u.state != "open":
            raise Problem(422, "This upload was already committed.", "UPLOAD_INVALID")
        total = -(-u.size // u.part_size)
        if part >= total:
            raise Problem(422, f"Part {part} is out of range (0..{total - 1}).", "UPLOAD_INVALID")
        expected = min(u.part_size, u.size - part * u.part_size)
    _precheck(st, request, expected)
    dst = st.storage.upload_dir(upload_id) / f"{part:06d}"
    tmp = dst.with_suffix(".tmp")
    n = 0
    with open(tmp, "wb") as f:
        async for chunk in request.stream():
            n += len(chunk)
            if n > expected:
                break
            f.write(chunk)
    if n != expected:
        tmp.unlink(missing_ok=True)
        raise Problem(413 if n > expected else 422, f"Part {part} must be {expected} bytes, got {n}.",
                      "UPLOAD_TOO_LARGE" if n > expected else "UPLOAD_INVALID")
    tmp.replace(dst)
    with st.db.session() as s:
        u = s.get(Upload, upload_id, with_for_update=True)
        u.parts = sorted(set(u.parts) | {part})
        return upload_json(u)


@router.post("/uploads/{upload_id}/commit", tags=["uploads"], responses={401: {}, 404: {}, 409: {}, 422: {}})
def commit_upload(upload_id: str, request: Request, p: Principal = Depends(authenticate)):
    st = state(request)
    with st.db.session() as s:
        u = _owned_upload(s, p, upload_id)
        info = upload_json(u)
        if u.state != "open":
            raise Problem(409, "This upload was already committed.", "CONFLICT")
        if not info["complete"]:
            missing = sorted(set(range(info["parts_total"])) - set(info["parts_received"]))
            raise Problem(409, f"Parts missing: {missing[:20]}.", "CONFLICT", "Send the missing parts, then commit.")
        folder = st.storage.upload_dir(upload_id)
        assembled = folder / "assembled"
        with open(assembled, "wb") as out:
            for i in range(info["parts_total"]):
                with open(folder / f"{i:06d}", "rb") as f:
                    shutil.copyfileobj(f, out)
        scene = owned_scene(s, p, u.scene_id)
        ing = _Ingestor(st, s, scene, p.owner_id)
        ing.add_file(u.name, assembled)
        u.state = "committed"
        st.storage.remove_tree(folder)
        return ing.summary()


# ------------------------------------------------------------------------------------------ known poses

@router.post("/scenes/{scene_id}/poses", tags=["uploads"], responses={401: {}, 404: {}, 422: {}})
async def upload_poses(scene_id: str, request: Request, p: Principal = Depends(authenticate)):
    """Known cameras as a NeRF/Instant-NGP transforms document: SfM is then skipped for this scene."""
    import json
    import math

    st = state(request)
    with st.db.session() as s:
        owned_scene(s, p, scene_id)
    raw = await request.body()
    if len(raw) > 64 * 1024**2:
        raise Problem(422, "The pose document is larger than 64 MiB.", "POSES_INVALID")
    try:
        doc = json.loads(raw)
    except ValueError as e:
        raise Problem(422, f"The pose document is not JSON: {e}", "POSES_INVALID") from e
    frames = doc.get("frames") if isinstance(doc, dict) else None
    if not isinstance(frames, list) or not frames:
        raise Problem(422, "The pose document has no 'frames' list.", "POSES_INVALID")
    if not any(k in doc for k in ("camera_angle_x", "fl_x")) and not all("fl_x" in f for f in frames):
        raise Problem(422, "Intrinsics missing: give camera_angle_x or fl_x.", "POSES_INVALID")
    from worker.errors import PipelineError
    from worker.scene import lens_distortion

    try:  # a lens the engines cannot undo fails here, not in the job
        for f in frames:
            lens_distortion(f if isinstance(f, dict) else {}, doc)
    except PipelineError as e:
        raise Problem(422, e.message, e.code, e.hint) from e
    except (TypeError, ValueError) as e:
        raise Problem(422, f"Lens terms are not numbers: {e}", "POSES_INVALID") from e
    with st.db.session() as s:
        owned_scene(s, p, scene_id)
        images = s.scalars(select(Image).where(Image.scene_id == scene_id)).all()
    by_stem = {Path(i.name).stem: i.name for i in images}
    matched, unmatched, bad = [], [], []
    for i, f in enumerate(frames):
        m = f.get("transform_matrix") if isinstance(f, dict) else None
        ok = isinstance(m, list) and len(m) in (3, 4) and all(
            isinstance(r, list) and len(r) == 4 and all(isinstance(x, int | float) and math.isfinite(x) for x in r)
            for r in m)
        if not ok:
            bad.append(i)
            continue
        stem = Path(str(f.get("file_path", ""))).name
        stem = Path(stem).stem if Path(stem).suffix.lower() in (".png", ".jpg", ".jpeg", ".tif", ".tiff",
                                                                 ".exr", ".heic", ".webp") else stem
        name = by_stem.get(stem) or by_stem.get(safe_name(stem))
        if name is None:
            unmatched.append(str(f.get("file_path")))
            continue
        matched.append({**f, "file_path": f"./{name}",
                        "transform_matrix": m if len(m) == 4 else [*m, [0, 0, 0, 1]]})
    if bad:
        raise Problem(422, f"{len(bad)} frame(s) have no finite 4x4 transform_matrix (first: {bad[0]}).",
                      "POSES_INVALID")
    if not matched:
        raise Problem(422, "No frame names an uploaded image; upload the images first.", "POSES_INVALID",
                      errors=[{"unmatched": unmatched[:50]}])
    out = {k: v for k, v in doc.items() if k != "frames"}
    out["frames"] = matched
    folder = st.storage.scene_dir(scene_id) / "poses"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "transforms.json").write_text(json.dumps(out))
    return {"frames": len(frames), "matched": len(matched), "unmatched": unmatched[:200],
            "images_without_pose": sorted(set(by_stem.values()) - {m["file_path"][2:] for m in matched})[:200]}
