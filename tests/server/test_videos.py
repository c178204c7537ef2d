"""Fly-through videos through the API: the path's ranges and the source job's state are checked before
anything is queued; a video job runs in a real worker process, is listed on its source job, serves an H.264
MP4 of the frames asked for, and stops on cancel leaving no video behind."""

import os
import signal
import time

import av
import pytest

from tests.conftest import wait_job
from tests.server.test_jobs import start_worker
from tests.video.jobs import add_finished_job

KEYS = [{"position": [3, 0, 1], "look_at": [0, 0, 0]}, {"position": [0, 3, 1], "look_at": [0, 0, 0]},
        {"position": [-3, 0, 0.6], "rotation": [0.5, -0.5, 0.5, -0.5]}]


@pytest.fixture
def scene_id(client, auth) -> str:
    return client.post("/api/v1/scenes", json={"name": "fly"}, headers=auth).json()["id"]


@pytest.fixture
def gaussians_job(app, settings, scene_id) -> str:
    return add_finished_job(app.state.pf.db, settings.data_dir, "alice", scene_id, "gaussians")


@pytest.mark.parametrize("body, where", [
    ({"fps": 0}, "fps"), ({"fps": 61}, "fps"), ({"width": 32}, "width"), ({"height": 2000}, "height"),
    ({"width": 641}, "width"), ({"seconds": 0.1}, "seconds"), ({"seconds": 121}, "seconds"),
    ({"path": "zigzag"}, "path"), ({"path": "keyframes", "keyframes": [{"position": [1, 2]}]}, "position"),
])
def test_out_of_range_videos_are_422_problems(client, auth, gaussians_job, body, where):
    r = client.post(f"/api/v1/jobs/{gaussians_job}/videos", json=body, headers=auth)
    assert r.status_code == 422 and r.headers["content-type"].startswith("application/problem+json"), r.text
    assert where in r.text


@pytest.mark.parametrize("body, says", [
    ({"seconds": 120, "fps": 31}, "over 3600"),
    ({"path": "keyframes", "keyframes": KEYS[:1]}, "at least two keyframes"),
    ({"path": "keyframes", "keyframes": [{"position": [0, 0, 3]}, {"position": [0, 3, 0], "look_at": [0, 0, 0]}]},
     "rotation or a look_at"),
    ({"path": "keyframes", "keyframes": [{**KEYS[0], "time": 2}, {**KEYS[1], "time": 1}]}, "increase"),
])
def test_paths_that_cannot_be_rendered_are_422(client, auth, gaussians_job, body, says):
    r = client.post(f"/api/v1/jobs/{gaussians_job}/videos", json=body, headers=auth)
    assert r.status_code == 422 and r.json()["code"] == "VALIDATION_ERROR" and says in r.json()["detail"], r.text
    assert client.get(f"/api/v1/jobs/{gaussians_job}/videos", headers=auth).json()["items"] == []


def test_sfm_and_unfinished_jobs_are_409_and_others_jobs_404(client, auth, app, settings, scene_id, make_token,
                                                            gaussians_job):
    from worker.store import Job

    sfm = add_finished_job(app.state.pf.db, settings.data_dir, "alice", scene_id, "sfm")
    r = client.post(f"/api/v1/jobs/{sfm}/videos", json={}, headers=auth)
    assert r.status_code == 409 and r.json()["code"] == "NOT_RENDERABLE", r.text
    with app.state.pf.db.session() as s:
        s.get(Job, gaussians_job).state = "running"
    r = client.post(f"/api/v1/jobs/{gaussians_job}/videos", json={}, headers=auth)
    assert r.status_code == 409 and r.json()["code"] == "JOB_NOT_FINISHED", r.text
    bob = {"Authorization": f"Bearer {make_token('bob')}"}
    assert client.post(f"/api/v1/jobs/{gaussians_job}/videos", json={}, headers=bob).status_code == 404
    assert client.get(f"/api/v1/jobs/{gaussians_job}/videos", headers=bob).status_code == 404


def test_a_video_job_renders_the_keyframes_path_into_an_mp4(client, auth, settings, gaussians_job, tmp_path):
    body = {"path": "keyframes", "keyframes": KEYS, "seconds": 1, "fps": 5, "width": 96, "height": 64}
    r = client.post(f"/api/v1/jobs/{gaussians_job}/videos", json=body, headers=auth)
    assert r.status_code == 201, r.text
    video = r.json()
    assert video["method"] == "video" and video["state"] == "queued"
    assert video["options"]["source_job_id"] == gaussians_job and video["options"]["source_method"] == "gaussians"
    listed = client.get(f"/api/v1/jobs/{gaussians_job}/videos", headers=auth).json()
    assert [j["id"] for j in listed["items"]] == [video["id"]] and listed["total"] == 1
    w = start_worker(settings)
    try:
        done = wait_job(lambda p: client.get(p, headers=auth), video["id"], timeout=300)
    finally:
        os.killpg(w.pid, signal.SIGTERM)
        w.wait(timeout=30)
    assert done["state"] == "succeeded", client.get(f"/api/v1/jobs/{video['id']}/log", headers=auth).text
    assert done["progress"] == 1.0 and done["metrics"]["frames"] == 5
    arts = {a["name"]: a for a in client.get(f"/api/v1/jobs/{video['id']}/artifacts", headers=auth).json()["items"]}
    assert arts["video.mp4"]["media_type"] == "video/mp4" and arts["video.mp4"]["kind"] == "video"
    mp4 = client.get(f"/api/v1/jobs/{video['id']}/artifacts/video.mp4", headers=auth)
    assert mp4.status_code == 200 and len(mp4.content) == arts["video.mp4"]["bytes"]
    (tmp_path / "v.mp4").write_bytes(mp4.content)
    with av.open(str(tmp_path / "v.mp4")) as c:
        assert c.streams.video[0].codec_context.name == "h264"
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 5 and all(f.shape == (64, 96, 3) and f.std() > 8 for f in frames)
    # a video job is not a view of its own
    assert client.post(f"/api/v1/jobs/{video['id']}/videos", json={}, headers=auth).json()["code"] == "NOT_RENDERABLE"


def test_cancel_stops_a_rendering_video_job_and_keeps_no_video(client, auth, settings, gaussians_job):
    body = {"path": "orbit", "seconds": 120, "fps": 30, "width": 320, "height": 240}
    video = client.post(f"/api/v1/jobs/{gaussians_job}/videos", json=body, headers=auth).json()
    w = start_worker(settings)
    get = lambda p: client.get(p, headers=auth)  # noqa: E731
    try:
        deadline = time.monotonic() + 300
        j = {}
        while time.monotonic() < deadline:
            j = get(f"/api/v1/jobs/{video['id']}").json()
            if j["stage"] == "render" and j["progress"] > 0:
                break
            time.sleep(0.3)
        assert j["stage"] == "render" and 0 < j["progress"] < 1, j
        assert client.post(f"/api/v1/jobs/{video['id']}/cancel", headers=auth).json()["cancel_requested"]
        j = wait_job(get, video["id"], timeout=30)
    finally:
        os.killpg(w.pid, signal.SIGTERM)
        w.wait(timeout=30)
    assert j["state"] == "canceled" and j["error"]["code"] == "CANCELED", j
    folder = settings.data_dir / "jobs" / video["id"]
    assert not (folder / "video.mp4").exists() and not list(folder.glob("*.tmp"))
    assert "video.mp4" not in {a["name"] for a in get(f"/api/v1/jobs/{video['id']}/artifacts").json()["items"]}
