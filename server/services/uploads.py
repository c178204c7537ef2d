"""Accepting files into a scene: images (sniffed and decoded), zips (expanded), videos (sampled into sharp
frames); multipart requests and chunked, resumable uploads (init -> parts -> commit)."""

from __future__ import annotations

import hashlib
import shutil
import tempfile
import uuid
from collections.abc import AsyncIterator, Sequence
from pathlib import Path
from typing import Protocol

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server import schemas
from server.app import AppState
from server.auth import Principal
from server.problems import Problem
from server.services.common import ensure_scene, owned, owned_scene
from server.services.scenes import image_out, scene_warnings
from worker.ingest import IngestConfig, _looks_like_video, probe_image
from worker.ingest.archive import extract_zip
from worker.storage import safe_name
from worker.store import Image, Scene, Upload, utcnow


class UploadedFile(Protocol):
    """A file of a multipart request (Starlette's UploadFile)."""

    filename: str | None

    async def read(self, size: int = -1) -> bytes: ...


def check_request(st: AppState, p: Principal, scene_id: str, declared: int) -> None:
    """Before anything is read: the scene is the caller's, the request is within the size limit (413) and
    the disk has room for it (507)."""
    ensure_scene(st.db, p, scene_id)
    _check_size(st, declared)


def _check_size(st: AppState, size: int) -> None:
    lim = st.settings.limits
    if size > lim.max_request_bytes:
        raise Problem(413, f"The upload is {size} bytes; the limit is {lim.max_request_bytes}.", "UPLOAD_TOO_LARGE")
    if st.storage.free_bytes() - size < lim.min_free_bytes:
        raise Problem(507, "The server's disk is nearly full; nothing was written.", "DISK_FULL")


def _owner_bytes(s: Session, owner_id: str) -> int:
    return int(s.scalar(select(func.coalesce(func.sum(Image.bytes), 0)).join(Scene, Image.scene_id == Scene.id)
                        .where(Scene.owner_id == owner_id)) or 0)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(1 << 20):
            h.update(b)
    return h.hexdigest()


class Ingestor:
    """Accepts files into one scene: sniff + decode check, content-addressed blob, unique display name."""

    def __init__(self, st: AppState, s: Session, scene: Scene, owner_id: str):
        self.st, self.s, self.scene = st, s, scene
        self.lim = st.settings.limits
        self.cfg = IngestConfig(max_pixels=self.lim.max_pixels)
        self.results: list[schemas.FileResult] = []
        existing = s.scalars(select(Image).where(Image.scene_id == scene.id)).all()
        self.names = {i.name for i in existing}
        self.by_sha = {i.sha256: i.name for i in existing}
        self.count = len(existing)
        self.owner_bytes = _owner_bytes(s, owner_id)

    def reject(self, name: str, code: str, reason: str) -> None:
        self.results.append(schemas.FileResult(name=name, accepted=False, code=code, reason=reason, image=None))

    def add_file(self, name: str, path: Path, sha: str | None = None) -> None:
        size = path.stat().st_size
        if size > self.lim.max_file_bytes:
            return self.reject(name, "UPLOAD_TOO_LARGE",
                               f"{size} bytes exceeds the per-file limit of {self.lim.max_file_bytes}")
        if size == 0:
            return self.reject(name, "UPLOAD_INVALID", "empty file")
        with open(path, "rb") as f:
            head = f.read(12)
        if head[:4] == b"PK\x03\x04":
            return self.add_zip(name, path)
        if _looks_like_video(head):
            return self.add_video(name, path)
        probe = probe_image(path, self.cfg)
        if not probe.ok:
            return self.reject(name, probe.code or "UPLOAD_INVALID", probe.reason or "not an image")
        refusal = self._refusal(size)
        if refusal:
            return self.reject(name, "UPLOAD_TOO_LARGE", refusal)
        sha = sha or _sha256(path)
        if sha in self.by_sha:
            return self.reject(name, "UPLOAD_INVALID", f"duplicate of {self.by_sha[sha]} (identical content)")
        self._store(name, path, sha, size, probe)

    def _refusal(self, size: int) -> str | None:
        if self.count >= self.lim.max_images_per_scene:
            return f"the scene already has {self.count} images (the limit)"
        if self.owner_bytes + size > self.lim.owner_max_bytes:
            return "your storage quota is used up"
        return None

    def _display_name(self, name: str) -> str:
        stem = safe_name(name, "image")
        display, i = stem, 1
        while display in self.names:
            p = Path(stem)
            display = f"{p.stem}_{i}{p.suffix}"
            i += 1
        return display

    def _store(self, name: str, path: Path, sha: str, size: int, probe) -> None:
        display = self._display_name(name)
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
        self.results.append(schemas.FileResult(name=name, accepted=True, code=None, reason=None,
                                               image=image_out(im)))

    def add_zip(self, name: str, path: Path) -> None:
        lim = self.lim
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

        with tempfile.TemporaryDirectory(dir=self.st.storage.root / "tmp") as d:
            cfg = IngestConfig(max_pixels=self.lim.max_pixels, preflight=False)
            try:
                res = ingest_video(path, Path(d), cfg, StageContext(out_dir=Path(d)))
            except PipelineError as e:
                return self.reject(name, e.code, e.message)
            stem = Path(safe_name(name, "video")).stem
            for im in res.images:
                self.add_file(f"{stem}__{Path(im.name).name}", Path(im.path))

    def summary(self) -> schemas.UploadResult:
        acc = sum(1 for r in self.results if r.accepted)
        return schemas.UploadResult(files=self.results, accepted=acc, rejected=len(self.results) - acc,
                                    warnings=scene_warnings(self.count))


# ------------------------------------------------------------------------------------------- multipart

async def accept_files(st: AppState, p: Principal, scene_id: str,
                       files: Sequence[UploadedFile]) -> schemas.UploadResult:
    """The files of one multipart request, each spooled to a temporary file (stopping at the per-file
    limit) and ingested."""
    with st.db.session() as s:
        ing = Ingestor(st, s, owned_scene(s, p, scene_id), p.owner_id)
        for up in files:
            name = up.filename or "file"
            path, sha = await _spool(up, st.storage.root / "tmp", st.settings.limits.max_file_bytes)
            try:
                if sha is None:
                    ing.reject(name, "UPLOAD_TOO_LARGE",
                               f"larger than the per-file limit of {st.settings.limits.max_file_bytes} bytes")
                else:
                    ing.add_file(name, path, sha)
            finally:
                path.unlink(missing_ok=True)
        return ing.summary()


async def _spool(up: UploadedFile, folder: Path, limit: int) -> tuple[Path, str | None]:
    """The upload in a temporary file and its SHA-256; no hash when it is larger than `limit` (the file
    then holds only what was read up to the limit)."""
    with tempfile.NamedTemporaryFile(dir=folder, delete=False) as tmp:
        h = hashlib.sha256()
        n = 0
        while chunk := await up.read(1 << 20):
            n += len(chunk)
            if n > limit:
                return Path(tmp.name), None
            h.update(chunk)
            tmp.write(chunk)
    return Path(tmp.name), h.hexdigest()


# ------------------------------------------------------------------------------------ chunked uploads

def upload_out(u: Upload) -> schemas.UploadSession:
    total = -(-u.size // u.part_size)
    received = sorted(set(u.parts))
    got = sum(min(u.part_size, u.size - i * u.part_size) for i in received)
    return schemas.UploadSession(id=u.id, scene_id=u.scene_id, name=u.name, size=u.size, part_size=u.part_size,
                                 parts_total=total, parts_received=received, bytes_received=got,
                                 complete=len(received) == total)


def create_upload(st: AppState, p: Principal, scene_id: str, body: schemas.UploadCreate) -> schemas.UploadSession:
    check_request(st, p, scene_id, body.size)
    with st.db.session() as s:
        u = Upload(scene_id=scene_id, owner_id=p.owner_id, name=body.name, size=body.size, part_size=body.part_size,
                   parts=[], created_at=utcnow())
        s.add(u)
        s.flush()
        st.storage.upload_dir(u.id).mkdir(parents=True, exist_ok=True)
        return upload_out(u)


def get_upload(s: Session, p: Principal, upload_id: str) -> schemas.UploadSession:
    return upload_out(owned(s, p, Upload, upload_id))


def _expected_part_bytes(st: AppState, p: Principal, upload_id: str, part: int) -> int:
    with st.db.session() as s:
        u = owned(s, p, Upload, upload_id)
        if u.state != "open":
            raise Problem(422, "This upload was already committed.", "UPLOAD_INVALID")
        total = -(-u.size // u.part_size)
        if part >= total:
            raise Problem(422, f"Part {part} is out of range (0..{total - 1}).", "UPLOAD_INVALID")
        return min(u.part_size, u.size - part * u.part_size)


async def put_part(st: AppState, p: Principal, upload_id: str, part: int,
                   chunks: AsyncIterator[bytes]) -> schemas.UploadSession:
    """One part, written to a temporary file and moved into place only when it has exactly its size."""
    expected = _expected_part_bytes(st, p, upload_id, part)
    _check_size(st, expected)
    dst = st.storage.upload_dir(upload_id) / f"{part:06d}"
    tmp = dst.with_suffix(".tmp")
    n = 0
    with open(tmp, "wb") as f:
        async for chunk in chunks:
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
        return upload_out(u)


def commit_upload(st: AppState, p: Principal, upload_id: str) -> schemas.UploadResult:
    """Assembles the parts in order and ingests the file as if it came in one request."""
    with st.db.session() as s:
        u = owned(s, p, Upload, upload_id)
        info = upload_out(u)
        if u.state != "open":
            raise Problem(409, "This upload was already committed.", "CONFLICT")
        if not info.complete:
            missing = sorted(set(range(info.parts_total)) - set(info.parts_received))
            raise Problem(409, f"Parts missing: {missing[:20]}.", "CONFLICT", "Send the missing parts, then commit.")
        folder = st.storage.upload_dir(upload_id)
        assembled = folder / "assembled"
        with open(assembled, "wb") as out:
            for i in range(info.parts_total):
                with open(folder / f"{i:06d}", "rb") as f:
                    shutil.copyfileobj(f, out)
        ing = Ingestor(st, s, owned_scene(s, p, u.scene_id), p.owner_id)
        ing.add_file(u.name, assembled)
        u.state = "committed"
        st.storage.remove_tree(folder)
        return ing.summary()
