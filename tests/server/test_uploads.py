"""Uploads: per-file accept/reject with reasons, zips, chunked + resumable, limits, disk full."""

import io
import zipfile

import cv2
import numpy as np
import pytest


@pytest.fixture
def scene(client, auth):
    return client.post("/api/v1/scenes", json={"name": "t"}, headers=auth).json()


def jpeg_bytes(seed: int = 0, size=(320, 240)) -> bytes:
    rng = np.random.default_rng(seed)
    img = (rng.random((size[1], size[0], 3)) * 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    return buf.tobytes()


def upload(client, auth, scene_id, files):
    return client.post(f"/api/v1/scenes/{scene_id}/images", headers=auth,
                       files=[("files", (n, d, "application/octet-stream")) for n, d in files])


def test_per_file_accept_and_reject_reasons(client, auth, scene, datasets):
    temple = sorted((datasets / "middlebury_templeSparseRing").glob("*.png"))[:2]
    good = [(p.name, p.read_bytes()) for p in temple]
    text_as_jpg = ("notes.jpg", b"this is not an image at all, just text\n" * 10)
    truncated = ("broken.jpg", jpeg_bytes(1)[:300])
    tiny = ("tiny.png", cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    dup = ("copy.png", temple[0].read_bytes())
    r = upload(client, auth, scene["id"], [*good, text_as_jpg, truncated, tiny, dup])
    assert r.status_code == 200
    body = r.json()
    by = {f["name"]: f for f in body["files"]}
    assert body["accepted"] == 2 and body["rejected"] == 4
    assert by[temple[0].name]["accepted"] and by[temple[0].name]["image"]["width"] == 640
    assert not by["notes.jpg"]["accepted"] and "not an image" in by["notes.jpg"]["reason"]
    assert not by["broken.jpg"]["accepted"] and by["broken.jpg"]["code"] == "UPLOAD_INVALID"
    assert not by["tiny.png"]["accepted"] and "too small" in by["tiny.png"]["reason"]
    assert not by["copy.png"]["accepted"] and "duplicate" in by["copy.png"]["reason"]
    assert body["warnings"][0]["code"] == "TOO_FEW_IMAGES"
    detail = client.get(f"/api/v1/scenes/{scene['id']}", headers=auth).json()
    assert detail["n_images"] == 2 and len(detail["images"]) == 2


def test_client_file_names_never_become_paths(client, auth, scene, settings):
    r = upload(client, auth, scene["id"], [("../../../etc/evil.jpg", jpeg_bytes(2))])
    f = r.json()["files"][0]
    assert f["accepted"] and f["image"]["name"] == "evil.jpg"
    blobs = list((settings.data_dir / "blobs").rglob("*"))
    assert any(b.name == f["image"]["sha256"] for b in blobs)
    assert not (settings.data_dir.parent / "etc").exists()


def test_zip_is_expanded_and_escaping_members_rejected(client, auth, scene):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("set/a.jpg", jpeg_bytes(3))
        z.writestr("set/nested/b.jpg", jpeg_bytes(4))
        z.writestr("../evil.jpg", jpeg_bytes(5))
        z.writestr("readme.txt", "hello")
    body = upload(client, auth, scene["id"], [("photos.zip", buf.getvalue())]).json()
    accepted = sorted(f["image"]["name"] for f in body["files"] if f["accepted"])
    assert accepted == ["set__a.jpg", "set__nested__b.jpg"]
    rejected = {f["name"]: f["reason"] for f in body["files"] if not f["accepted"]}
    assert any("evil" in n and "unsafe" in reason for n, reason in rejected.items())
    assert any("readme" in n for n in rejected)


def test_chunked_upload_resumes_and_commits(client, auth, scene):
    data = jpeg_bytes(6, size=(900, 700)) + b""
    part = 65536
    s = client.post(f"/api/v1/scenes/{scene['id']}/uploads", json={"name": "big.jpg", "size": len(data),
                                                                    "part_size": part}, headers=auth)
    assert s.status_code == 201
    up = s.json()
    n = up["parts_total"]
    assert n >= 2
    # send all but the first part, "lose the connection", then ask what arrived and finish
    for i in range(1, n):
        r = client.put(f"/api/v1/uploads/{up['id']}/parts/{i}", content=data[i * part:(i + 1) * part], headers=auth)
        assert r.status_code == 200
    early = client.post(f"/api/v1/uploads/{up['id']}/commit", headers=auth)
    assert early.status_code == 409
    status = client.get(f"/api/v1/uploads/{up['id']}", headers=auth).json()
    assert status["parts_received"] == list(range(1, n)) and not status["complete"]
    bad = client.put(f"/api/v1/uploads/{up['id']}/parts/0", content=b"short", headers=auth)
    assert bad.status_code == 422
    client.put(f"/api/v1/uploads/{up['id']}/parts/0", content=data[:part], headers=auth)
    done = client.post(f"/api/v1/uploads/{up['id']}/commit", headers=auth).json()
    assert done["accepted"] == 1 and done["files"][0]["image"]["width"] == 900


def test_too_large_and_disk_full_refused_before_writing(client, auth, scene, app, settings):
    lim = app.state.pf.settings.limits
    lim.max_request_bytes = 1000
    r = upload(client, auth, scene["id"], [("a.jpg", jpeg_bytes(7))])
    assert r.status_code == 413 and r.json()["code"] == "UPLOAD_TOO_LARGE"
    lim.max_request_bytes = 10**12
    lim.min_free_bytes = 10**15  # more than any disk has
    before = sorted((settings.data_dir / "blobs").rglob("*"))
    r = upload(client, auth, scene["id"], [("a.jpg", jpeg_bytes(7))])
    assert r.status_code == 507 and r.json()["code"] == "DISK_FULL"
    assert sorted((settings.data_dir / "blobs").rglob("*")) == before


def test_non_multipart_is_422(client, auth, scene):
    r = client.post(f"/api/v1/scenes/{scene['id']}/images", content=b"xx", headers={**auth,
                                                                                    "content-type": "image/jpeg"})
    assert r.status_code == 422 and r.json()["code"] == "UPLOAD_INVALID"


def test_abandoned_chunked_uploads_are_swept(client, auth, scene, settings):
    from worker.runtime.worker import Worker

    up = client.post(f"/api/v1/scenes/{scene['id']}/uploads", json={"name": "x.jpg", "size": 200000,
                                                                    "part_size": 65536}, headers=auth).json()
    client.put(f"/api/v1/uploads/{up['id']}/parts/0", content=b"\0" * 65536, headers=auth)
    folder = settings.data_dir / "uploads" / up["id"]
    assert any(folder.iterdir())
    settings.upload_ttl_seconds = 0
    Worker(settings).reap()
    assert not folder.exists()
    assert client.get(f"/api/v1/uploads/{up['id']}", headers=auth).status_code == 404


def test_a_video_upload_becomes_sharp_frames(client, auth, scene, datasets, tmp_path):
    frames = sorted((datasets / "ngp_fox").rglob("*.jpg"))[:24]
    first = cv2.imread(str(frames[0]))
    h, w = first.shape[:2]
    path = tmp_path / "walk.mp4"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 8, (w, h))
    for f in frames:
        vw.write(cv2.resize(cv2.imread(str(f)), (w, h)))
    vw.release()
    body = upload(client, auth, scene["id"], [("walk.mp4", path.read_bytes())]).json()
    names = [f["image"]["name"] for f in body["files"] if f["accepted"]]
    assert len(names) >= 8 and all(n.startswith("walk__") for n in names)
    assert body["rejected"] == 0
