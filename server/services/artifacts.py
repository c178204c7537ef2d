"""A job's artifacts (the files its stages wrote), byte ranges of them, and rendered views of its latest
checkpoint."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import select

from server import schemas
from server.app import AppState
from server.auth import Principal
from server.problems import Problem
from server.render import render_jpeg
from server.services.common import ensure_job, owned_job
from worker.frame import job_transform
from worker.reframe import REFRAMED, reframed
from worker.store import Artifact


def list_artifacts(st: AppState, p: Principal, job_id: str) -> schemas.ArtifactList:
    with st.db.session() as s:
        owned_job(s, p, job_id)
        rows = s.scalars(select(Artifact).where(Artifact.job_id == job_id).order_by(Artifact.name)).all()
        return schemas.ArtifactList(items=[schemas.Artifact(name=a.name, bytes=a.bytes, media_type=a.media_type,
                                                            kind=a.kind) for a in rows])


@dataclass(frozen=True)
class ArtifactFile:
    path: Path
    name: str
    media_type: str
    size: int


def artifact_file(st: AppState, p: Principal, job_id: str, name: str, frame: str = "aligned") -> ArtifactFile:
    """The artifact's file on disk; 404 when the job has no such artifact or its file is gone (or would lie
    outside the job's folder). The exports worker/reframe.py knows come in the aligned frame of the job's view
    transform unless `frame` is "original"."""
    with st.db.session() as s:
        owned_job(s, p, job_id)
        a = s.scalars(select(Artifact).where(Artifact.job_id == job_id, Artifact.name == name)).first()
        if a is None:
            raise Problem(404, f"No artifact {name!r} for this job.", "NOT_FOUND",
                          "List artifacts with GET /api/v1/jobs/{id}/artifacts.")
    return file_of(st, job_id, a, frame)


def file_of(st: AppState, job_id: str, a: Artifact, frame: str = "aligned") -> ArtifactFile:
    """An artifact row's file, which must lie inside the job's folder (else 404), in the aligned frame where
    it is an export worker/reframe.py knows (unless `frame` is "original")."""
    root = st.storage.job_dir(job_id).resolve()
    path = (root / a.relpath).resolve()
    if not path.is_relative_to(root) or not path.is_file():
        raise Problem(404, f"No artifact {a.name!r} for this job.", "NOT_FOUND")
    if frame == "aligned" and a.name in REFRAMED and path == (root / "exports" / a.name).resolve():
        vt = job_transform(root)
        aligned = reframed(root, a.name, vt) if vt is not None else None
        path = aligned or path
    return ArtifactFile(path, a.name, a.media_type, path.stat().st_size)


def byte_range(header: str, size: int) -> tuple[int, int]:
    """The first and last byte of a single `bytes=` range (suffix ranges too), clipped to the file; a 416
    problem when it is malformed, has several ranges or lies past the end."""
    bad = Problem(416, f"Range {header!r} not satisfiable for {size} bytes.", "RANGE_NOT_SATISFIABLE",
                  headers={"Content-Range": f"bytes */{size}"})
    if not header.startswith("bytes=") or "," in header:
        raise bad
    a, _, b = header[6:].partition("-")
    try:
        if a == "":
            start, end = max(0, size - int(b)), size - 1
        else:
            start = int(a)
            end = int(b) if b else size - 1
    except ValueError:
        raise bad from None
    end = min(end, size - 1)
    if start > end or start >= size:
        raise bad
    return start, end


def read_range(f: ArtifactFile, start: int, end: int) -> bytes:
    with open(f.path, "rb") as fh:
        fh.seek(start)
        return fh.read(end - start + 1)


def render_view(st: AppState, p: Principal, job_id: str, pose: str, w: int, h: int, fov: float) -> bytes:
    """One JPEG view of the job's latest checkpoint (server/render.py)."""
    job = ensure_job(st.db, p, job_id)
    return render_jpeg(st, job_id, job.method, pose, w, h, fov)
