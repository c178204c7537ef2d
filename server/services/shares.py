"""Share links: a secret that opens one job's read-only viewer and its public artifacts, nothing else.

The secret (`pfs_` + 256 random bits) is shown once; only its SHA-256 is stored, as for tokens. Every request
under /s/{share} looks the share up again (no cache), so a revoked or expired share answers 404 at once. A
share is never a Principal of the API: it cannot authenticate any /api/v1 route, and the stream tickets it
gets are bound to the share, which no /api/v1 route accepts (server/tickets.py looks their token up and finds
none).
"""

from __future__ import annotations

import hashlib
import html
import secrets
from datetime import timedelta

from sqlalchemy import select

from server import schemas, tickets
from server.app import AppState
from server.auth import Principal
from server.problems import Problem
from server.render import render_jpeg
from server.services.artifacts import ArtifactFile, file_of
from server.services.common import owned_job
from worker.store import Artifact, Job, Share, utcnow
from worker.store.db import aware

SHARE_PREFIX = "pfs_"
# What a share may download: what the viewer shows, nothing that holds the model's state or the job's
# internals (checkpoints, the SfM model, the ONNX field, reports, logs, the sparse points).
PUBLIC_KINDS = frozenset({"splat", "mesh", "cameras", "render", "video"})
TICKET_TOKEN_PREFIX = "share:"  # a share ticket's token id: never a token's, so /api/v1 refuses it


def hash_secret(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def is_public(a: Artifact) -> bool:
    return a.kind in PUBLIC_KINDS or is_video(a.name)


def is_video(name: str) -> bool:
    return name == "video" or (name.startswith("videos/") and name.endswith(".mp4"))


def _not_found() -> Problem:
    return Problem(404, "No such share.", "NOT_FOUND", "The link was revoked, has expired or was mistyped.")


def _doc(sh: Share) -> schemas.Share:
    exp = aware(sh.expires_at)
    return schemas.Share(id=sh.id, job_id=sh.job_id, label=sh.label, prefix=sh.prefix,
                         created_at=aware(sh.created_at).isoformat(), expires_at=exp.isoformat() if exp else None,
                         revoked=sh.revoked_at is not None, expired=exp is not None and exp <= utcnow())


def create_share(st: AppState, p: Principal, job_id: str, body: schemas.ShareCreate,
                 base_url: str) -> schemas.ShareCreated:
    secret = SHARE_PREFIX + secrets.token_urlsafe(32)
    with st.db.session() as s:
        job = owned_job(s, p, job_id)
        if job.owner_id != p.owner_id:  # operators may list and revoke others' shares, not make them
            raise Problem(404, f"No job {job_id}.", "NOT_FOUND", "Only the job's owner can share it.")
        now = utcnow()
        expires = now + timedelta(seconds=body.expires_in_seconds) if body.expires_in_seconds else None
        sh = Share(job_id=job_id, owner_id=job.owner_id, secret_hash=hash_secret(secret), prefix=secret[:10],
                   label=body.label, created_at=now, expires_at=expires)
        s.add(sh)
        s.flush()
        doc = _doc(sh)
    url = f"{base_url.rstrip('/')}/s/{secret}"
    return schemas.ShareCreated(**doc.model_dump(), secret=secret, url=url, embed_url=url + "/embed")


def list_shares(st: AppState, p: Principal, job_id: str) -> schemas.ShareList:
    with st.db.session() as s:
        owned_job(s, p, job_id)
        rows = s.scalars(select(Share).where(Share.job_id == job_id).order_by(Share.created_at.desc())).all()
        return schemas.ShareList(items=[_doc(r) for r in rows])


def revoke_share(st: AppState, p: Principal, job_id: str, share_id: str) -> None:
    with st.db.session() as s:
        owned_job(s, p, job_id)
        sh = s.get(Share, share_id)
        if sh is None or sh.job_id != job_id:
            raise Problem(404, f"No share {share_id} for this job.", "NOT_FOUND",
                          "List the job's shares with GET /api/v1/jobs/{job_id}/shares.")
        if sh.revoked_at is None:
            sh.revoked_at = utcnow()


def active_share(st: AppState, secret: str) -> Share:
    """The share this secret opens, while it is neither revoked nor expired and its job exists; else 404."""
    if not secret.startswith(SHARE_PREFIX) or len(secret) > 100:
        raise _not_found()
    with st.db.session() as s:
        sh = s.scalars(select(Share).where(Share.secret_hash == hash_secret(secret))).first()
        if sh is None or sh.revoked_at is not None or s.get(Job, sh.job_id) is None:
            raise _not_found()
        exp = aware(sh.expires_at)
        if exp is not None and exp <= utcnow():
            raise _not_found()
        return sh


def _public_artifacts(s, job_id: str) -> list[Artifact]:
    rows = s.scalars(select(Artifact).where(Artifact.job_id == job_id).order_by(Artifact.name)).all()
    return [a for a in rows if is_public(a)]


def shared_job(st: AppState, secret: str) -> schemas.SharedJob:
    sh = active_share(st, secret)
    with st.db.session() as s:
        job = s.get(Job, sh.job_id)
        arts = _public_artifacts(s, sh.job_id)
        m = job.metrics or {}
        video = next((a.name for a in arts if a.kind == "video" or is_video(a.name)), None)
        exp = aware(sh.expires_at)
        fin = aware(job.finished_at)
        return schemas.SharedJob(
            method=job.method, preset=job.preset, state=job.state, progress=job.progress,
            finished_at=fin.isoformat() if fin else None, label=sh.label,
            expires_at=exp.isoformat() if exp else None,
            metrics={k: m[k] for k in ("psnr", "ssim", "n_gaussians") if isinstance(m.get(k), int | float)},
            artifacts=[schemas.Artifact(name=a.name, bytes=a.bytes, media_type=a.media_type, kind=a.kind)
                       for a in arts], video=video)


def shared_artifact(st: AppState, secret: str, name: str) -> ArtifactFile:
    sh = active_share(st, secret)
    with st.db.session() as s:
        a = s.scalars(select(Artifact).where(Artifact.job_id == sh.job_id, Artifact.name == name)).first()
        if a is None or not is_public(a):
            raise Problem(404, f"No shared artifact {name!r}.", "NOT_FOUND",
                          "GET /s/{share}/api/job lists what the share offers.")
    return file_of(st, sh.job_id, a)


def shared_render(st: AppState, secret: str, pose: str, w: int, h: int, fov: float) -> bytes:
    sh = active_share(st, secret)
    with st.db.session() as s:
        method = s.get(Job, sh.job_id).method
    return render_jpeg(st, sh.job_id, method, pose, w, h, fov)


def share_ticket(st: AppState, secret: str) -> tickets.Issued:
    sh = active_share(st, secret)
    p = Principal(sh.owner_id, "share", "share", TICKET_TOKEN_PREFIX + sh.id)
    return tickets.issue(st.ticket_key, p, sh.job_id, "stream")


def stream_share(st: AppState, secret: str, ticket: str) -> tuple[int | None, str, str]:
    """For the share's WebSocket: (None, job id, method) when the share is active and the ticket is a stream
    ticket it issued; else (4404 for a dead share, 4401 for a bad ticket, "", "")."""
    try:
        sh = active_share(st, secret)
    except Problem:
        return 4404, "", ""
    try:
        claims = tickets.verify(st.ticket_key, ticket, sh.job_id, "stream")
    except tickets.TicketError:
        return 4401, "", ""
    if claims.token_id != TICKET_TOKEN_PREFIX + sh.id:
        return 4401, "", ""
    with st.db.session() as s:
        return None, sh.job_id, s.get(Job, sh.job_id).method


def embed(st: AppState, secret: str, base_url: str, width: int, height: int) -> schemas.ShareEmbed:
    active_share(st, secret)
    url = f"{base_url.rstrip('/')}/s/{secret}"
    snippet = (f'<iframe src="{html.escape(url)}" width="{width}" height="{height}" style="border:0" '
               f'allow="fullscreen" loading="lazy" referrerpolicy="no-referrer" title="Photofield viewer"></iframe>')
    return schemas.ShareEmbed(html=snippet, url=url, width=width, height=height)
