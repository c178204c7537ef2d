"""A finished job's artifacts over HTTP: the list, whole downloads, byte ranges, and 404s for what the caller
may not see or the job's folder does not hold. The job and its files are written as a worker writes them."""

import pytest
from sqlalchemy import select

from worker.store import Artifact, Job, Owner, utcnow

DATA = bytes(range(256)) * 4  # 1024 bytes


@pytest.fixture
def finished_job(client, auth, app, settings) -> str:
    scene = client.post("/api/v1/scenes", json={}, headers=auth).json()
    with app.state.pf.db.session() as s:
        owner = s.scalars(select(Owner).where(Owner.name == "alice")).one()
        job = Job(scene_id=scene["id"], owner_id=owner.id, method="sfm", preset="balanced", options={}, pool="cpu",
                  state="succeeded", created_at=utcnow(), finished_at=utcnow(), metrics={}, warnings=[])
        s.add(job)
        s.flush()
        s.add_all([Artifact(job_id=job.id, name="points.ply", relpath="exports/points.ply", bytes=len(DATA),
                            media_type="application/octet-stream", kind="points"),
                   Artifact(job_id=job.id, name="escape.txt", relpath="../../escape.txt", bytes=1,
                            media_type="text/plain", kind="report"),
                   Artifact(job_id=job.id, name="gone.bin", relpath="exports/gone.bin", bytes=1,
                            media_type="application/octet-stream", kind="model")])
        job_id = job.id
    folder = settings.data_dir / "jobs" / job_id / "exports"
    folder.mkdir(parents=True)
    (folder / "points.ply").write_bytes(DATA)
    (settings.data_dir / "escape.txt").write_text("x")
    return job_id


def test_artifacts_are_listed_by_name(client, auth, finished_job):
    r = client.get(f"/api/v1/jobs/{finished_job}/artifacts", headers=auth)
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    items = r.json()["items"]
    assert [a["name"] for a in items] == ["escape.txt", "gone.bin", "points.ply"]
    assert items[2] == {"name": "points.ply", "bytes": len(DATA), "media_type": "application/octet-stream",
                        "kind": "points"}


def test_whole_and_partial_downloads(client, auth, finished_job):
    url = f"/api/v1/jobs/{finished_job}/artifacts/points.ply"
    whole = client.get(url, headers=auth)
    assert whole.status_code == 200 and whole.content == DATA and whole.headers["accept-ranges"] == "bytes"
    for header, (start, end) in {"bytes=10-19": (10, 19), "bytes=1000-": (1000, 1023), "bytes=-24": (1000, 1023),
                                 "bytes=1020-5000": (1020, 1023)}.items():
        r = client.get(url, headers={**auth, "Range": header})
        assert r.status_code == 206, header
        assert r.content == DATA[start:end + 1], header
        assert r.headers["content-range"] == f"bytes {start}-{end}/{len(DATA)}"
    for header in ("bytes=2000-", "bytes=5-1", "bytes=0-1,4-5", "items=0-1", "bytes=a-b"):
        r = client.get(url, headers={**auth, "Range": header})
        assert r.status_code == 416 and r.json()["code"] == "RANGE_NOT_SATISFIABLE", header
        assert r.headers["content-range"] == f"bytes */{len(DATA)}"


def test_missing_escaping_and_other_owners_artifacts_are_404(client, auth, make_token, finished_job):
    for name in ("nope.bin", "gone.bin", "escape.txt"):
        r = client.get(f"/api/v1/jobs/{finished_job}/artifacts/{name}", headers=auth)
        assert r.status_code == 404 and r.json()["code"] == "NOT_FOUND", name
    bob = {"Authorization": f"Bearer {make_token('bob')}"}
    assert client.get(f"/api/v1/jobs/{finished_job}/artifacts", headers=bob).status_code == 404
    assert client.get(f"/api/v1/jobs/{finished_job}/artifacts/points.ply", headers=bob).status_code == 404
    ops = {"Authorization": f"Bearer {make_token('ops', role='operator')}"}
    assert client.get(f"/api/v1/jobs/{finished_job}/artifacts/points.ply", headers=ops).content == DATA
