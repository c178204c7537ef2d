"""Training jobs through the service with real processes: known poses uploaded over HTTP, a gaussians job
followed to the end, frames over the WebSocket stream, and a serve process tree SIGKILLed mid-training that
resumes from its checkpoint after a restart."""

import asyncio
import json
import os
import signal
import time

import httpx
import pytest

from tests.conftest import start_server, wait_job

N_IMAGES = 24
FAST = {"max_seconds": 15, "downscale": 4, "checkpoint_seconds": 2}


def lego_scene(c: httpx.Client, datasets) -> str:
    lego = datasets / "nerf_synthetic_lego"
    meta = json.loads((lego / "transforms_train.json").read_text())
    meta["frames"] = meta["frames"][:N_IMAGES]
    scene = c.post("/api/v1/scenes", json={"name": "lego"}).json()
    files = [("files", (f"{f['file_path'].rsplit('/', 1)[-1]}.png",
                        (lego / (f["file_path"] + ".png")).read_bytes(), "image/png")) for f in meta["frames"]]
    assert c.post(f"/api/v1/scenes/{scene['id']}/images", files=files).json()["accepted"] == N_IMAGES
    bad = c.post(f"/api/v1/scenes/{scene['id']}/poses", json={"frames": [{"file_path": "x"}]})
    assert bad.status_code == 422 and bad.json()["code"] == "POSES_INVALID"
    fisheye = c.post(f"/api/v1/scenes/{scene['id']}/poses", json={**meta, "is_fisheye": True})
    assert fisheye.status_code == 422 and fisheye.json()["code"] == "CAMERA_MODEL_UNSUPPORTED"
    r = c.post(f"/api/v1/scenes/{scene['id']}/poses", json=meta).json()
    assert r["matched"] == N_IMAGES and r["images_without_pose"] == []
    return scene["id"]


def run_job(c: httpx.Client, scene_id: str, method: str, options: dict, timeout: float = 600) -> dict:
    """Create a preview job and follow it to its end; returns the final job."""
    job = c.post(f"/api/v1/scenes/{scene_id}/jobs", json={"method": method, "preset": "preview", "options": options})
    assert job.status_code == 201, job.text
    assert job.json()["options"] == {**job.json()["options"], **options}  # the options were kept as sent
    return wait_job(lambda p: c.get(p), job.json()["id"], timeout=timeout)


async def stream_one_frame(url: str, token: str, job_id: str, pose: list[float]) -> tuple[dict, bytes]:
    import websockets

    # As the browser does: a short-lived ticket from the header-authenticated POST, never the token, in the URL.
    r = httpx.post(f"{url}/api/v1/jobs/{job_id}/tickets", json={"scope": "stream"},
                   headers={"Authorization": f"Bearer {token}"}, timeout=60)
    assert r.status_code == 201, r.text
    ws_url = url.replace("http://", "ws://") + f"/api/v1/jobs/{job_id}/stream?ticket={r.json()['ticket']}"
    async with websockets.connect(ws_url) as ws:
        await ws.send(json.dumps({"pose": pose, "w": 96, "h": 72, "fov": 40, "seq": 1}))
        await ws.send(json.dumps({"pose": pose, "w": 128, "h": 96, "fov": 40, "seq": 2}))
        while True:
            head = json.loads(await asyncio.wait_for(ws.recv(), 60))
            assert "error" not in head, head
            frame = await asyncio.wait_for(ws.recv(), 60)
            if head["seq"] == 2:
                return head, frame


@pytest.mark.slow
def test_gaussians_job_with_known_poses_streams_and_exports(live_server, datasets):
    import cv2
    import numpy as np

    with httpx.Client(base_url=live_server.url, headers={"Authorization": f"Bearer {live_server.token}"},
                      timeout=120) as c:
        scene_id = lego_scene(c, datasets)
        job = run_job(c, scene_id, "gaussians", FAST)
        assert job["state"] == "succeeded", job
        m = job["metrics"]
        assert 0 < m["psnr"] < 100 and m["n_gaussians"] > 0 and m["model_bytes"] > 0 and m["train_seconds"] > 0
        assert len(m.get("curve", [])) >= 1
        names = {a["name"] for a in c.get(f"/api/v1/jobs/{job['id']}/artifacts").json()["items"]}
        assert {"splat.ply", "scene.splat", "cameras.json", "metrics.json", "report.json"} <= names
        doc = json.loads(c.get(f"/api/v1/jobs/{job['id']}/artifacts/cameras.json", params={"frame": "original"}).content)
        assert doc["frame"] == "input" and len(doc["cameras"]) == N_IMAGES
        aligned = json.loads(c.get(f"/api/v1/jobs/{job['id']}/artifacts/cameras.json").content)
        assert aligned["frame"] == "aligned" and len(aligned["cameras"]) == N_IMAGES
        # the stream takes normalised poses: map the first camera back with inv(to_input)
        import numpy as np

        m = np.linalg.inv(np.asarray(doc["to_input"])) @ np.asarray(doc["cameras"][0]["c2w"])
        m[:3, :3] /= np.linalg.norm(m[:3, :3], axis=0, keepdims=True)
        pose = m.reshape(-1).tolist()
        head, frame = asyncio.run(stream_one_frame(live_server.url, live_server.token, job["id"], pose))
        img = cv2.imdecode(np.frombuffer(frame, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape[:2] == (96, 128) and img.std() > 5  # a rendered object, not a blank frame
        r = c.get(f"/api/v1/jobs/{job['id']}/render", params={"pose": "train:0", "w": 64, "h": 64})
        assert r.status_code == 200 and r.content[:2] == b"\xff\xd8"


@pytest.mark.slow
def test_serve_killed_mid_training_resumes_from_checkpoint(tmp_path, datasets):
    data = tmp_path / "data"
    data.mkdir()
    srv = start_server(data)
    try:
        h = {"Authorization": f"Bearer {srv.token}"}
        with httpx.Client(base_url=srv.url, headers=h, timeout=120) as c:
            scene_id = lego_scene(c, datasets)
            job = c.post(f"/api/v1/scenes/{scene_id}/jobs", json={
                "method": "gaussians", "preset": "preview", "options": {**FAST, "max_seconds": 30}}).json()
            ckpt = data / "jobs" / job["id"] / "model"
            deadline = time.monotonic() + 300
            while time.monotonic() < deadline and not (ckpt / "ckpt.pt").exists():
                time.sleep(0.5)
            assert (ckpt / "ckpt.pt").exists(), c.get(f"/api/v1/jobs/{job['id']}").json()
            time.sleep(1)
        os.killpg(srv.proc.pid, signal.SIGKILL)  # server, embedded worker and job process, all at once
        srv.proc.wait()
        srv = start_server(data)  # same data dir: the lease runs out, the reaper re-queues, training resumes
        with httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {srv.token}"}, timeout=120) as c:
            final = wait_job(lambda p: c.get(p), job["id"], timeout=600)
            assert final["state"] == "succeeded", final
            assert final["attempts"] >= 2
            assert final["metrics"].get("resumed_from_step", 0) > 0
            assert c.get(f"/api/v1/scenes/{scene_id}").json()["n_images"] == N_IMAGES
            names = {a["name"] for a in c.get(f"/api/v1/jobs/{job['id']}/artifacts").json()["items"]}
            assert "splat.ply" in names
    finally:
        srv.stop()


@pytest.mark.slow
def test_nerf_job_exports_an_onnx_field_and_a_mesh(live_server, datasets, tmp_path):
    import numpy as np
    import onnxruntime as ort
    import trimesh

    opts = {"max_seconds": 20, "train_scale": 0.25, "eval_max_views": 2, "mesh_resolution": 64,
            "mesh_faces": 5000, "onnx_render_check": False, "checkpoint_every_seconds": 5}
    with httpx.Client(base_url=live_server.url, headers={"Authorization": f"Bearer {live_server.token}"},
                      timeout=120) as c:
        scene_id = lego_scene(c, datasets)
        job = run_job(c, scene_id, "nerf", opts, timeout=900)
        assert job["state"] == "succeeded", job
        m = job["metrics"]
        assert m["psnr"] > 12 and m["n_params"] > 0 and m["model_bytes"] > 0 and m["samples_per_second"] > 0
        assert m["onnx_check"]["ok"] and m["onnx_check"]["max_abs_diff_rgb"] <= 1e-4, m["onnx_check"]
        names = {a["name"] for a in c.get(f"/api/v1/jobs/{job['id']}/artifacts").json()["items"]}
        assert {"field.onnx", "metrics.json", "cameras.json", "report.json"} <= names
        onnx_path = tmp_path / "field.onnx"
        onnx_path.write_bytes(c.get(f"/api/v1/jobs/{job['id']}/artifacts/field.onnx").content)
        sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
        assert [i.name for i in sess.get_inputs()] == ["positions", "directions"]
        rng = np.random.default_rng(0)
        dirs = rng.normal(size=(1000, 3)).astype(np.float32)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        density, rgb = sess.run(None, {"positions": rng.uniform(-1, 1, (1000, 3)).astype(np.float32),
                                       "directions": dirs})
        assert density.shape == (1000,) and rgb.shape == (1000, 3)
        assert (density >= 0).all() and (rgb >= 0).all() and (rgb <= 1).all()
        assert "mesh.glb" in names, m["mesh"]  # a faint 20 s field still gets a surface (adapted level)
        glb = tmp_path / "mesh.glb"
        glb.write_bytes(c.get(f"/api/v1/jobs/{job['id']}/artifacts/mesh.glb").content)
        mesh = trimesh.load(glb, force="mesh")
        assert len(mesh.faces) > 0 and m["mesh"]["faces"] > 0
