"""The view transform over HTTP against a real `photofield serve`: a tiny gaussians job on lego, its estimated
transform, validation of PUT, every export downloaded and read back in the aligned frame (cropped, +Z up,
scaled), the originals byte-identical, and "train longer" resuming from the finished model."""

from __future__ import annotations

import hashlib
import io

import httpx
import numpy as np
import pytest

from tests.conftest import start_server, wait_job
from tests.server.test_training_service import lego_scene, run_job

TINY = {"max_seconds": 8, "downscale": 8, "checkpoint_seconds": 2, "mesh_resolution": 48}
GAUSSIAN_FILES = ("splat.ply", "scene.splat", "scene.spz")


@pytest.fixture(scope="module")
def finished(tmp_path_factory, datasets):
    """One live server with one finished tiny gaussians job, shared by the tests of this module."""
    data = tmp_path_factory.mktemp("data")
    srv = start_server(data)
    c = httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {srv.token}"}, timeout=120)
    try:
        scene_id = lego_scene(c, datasets)
        job = run_job(c, scene_id, "gaussians", TINY)
        assert job["state"] == "succeeded", job
        yield c, job
    finally:
        c.close()
        srv.stop()


def _sha(c: httpx.Client, job_id: str, name: str, frame: str = "original") -> str:
    r = c.get(f"/api/v1/jobs/{job_id}/artifacts/{name}", params={"frame": frame})
    assert r.status_code == 200, r.text
    return hashlib.sha256(r.content).hexdigest()


@pytest.mark.slow
def test_transform_validation_and_aligned_exports(finished, tmp_path):
    from worker.gaussians.export import read_ply, read_splat, read_spz

    c, job = finished
    jid = job["id"]
    est = c.get(f"/api/v1/jobs/{jid}/transform")
    assert est.status_code == 200, est.text
    est = est.json()
    assert est["source"] == "estimated" and est["scale"] == 1 and est.get("crop") is None
    assert abs(np.linalg.norm(est["up"]) - 1) < 1e-6
    before = {n: _sha(c, jid, n) for n in (*GAUSSIAN_FILES, "mesh.glb", "cameras.json")}

    for bad in ({"up": [0, 0, 0]}, {"scale": 0}, {"scale": -2}, {"up": [1, 2]},
                {"crop": {"min": [0, 0, 0], "max": [1, -1, 1]}}, {"crop": {"min": [0, 0], "max": [1, 1, 1]}}):
        r = c.put(f"/api/v1/jobs/{jid}/transform", json=bad)
        assert r.status_code == 422, (bad, r.text)
        assert r.headers["content-type"].startswith("application/problem+json") and r.json()["code"]
    assert c.get(f"/api/v1/jobs/{jid}/transform").json()["source"] == "estimated"  # nothing was saved

    # lego's frame is z-up: choose +Y as the up instead (a 90° turn), scale 2, a box around the middle
    orig = read_ply(_save(c, jid, "splat.ply", "original", tmp_path))
    centre = np.median(np.stack([orig["x"], orig["y"], orig["z"]], 1), 0)
    up, scale = [0.0, 1.0, 0.0], 2.0
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # the smallest rotation taking +Y to +Z
    lo, hi = scale * R @ centre - 0.5, scale * R @ centre + 0.5
    body = {"up": up, "scale": scale, "crop": {"min": lo.tolist(), "max": hi.tolist()}}
    r = c.put(f"/api/v1/jobs/{jid}/transform", json=body)
    assert r.status_code == 200, r.text
    saved = c.get(f"/api/v1/jobs/{jid}/transform").json()
    assert saved["source"] == "user" and np.allclose(np.asarray(saved["matrix"])[:3, :3], scale * R)

    pts_in = np.stack([orig["x"], orig["y"], orig["z"]], 1).astype(np.float64)
    want = pts_in @ (scale * R).T
    inside = np.all((want >= lo) & (want <= hi), axis=1)
    assert 0 < inside.sum() < len(want)
    ply = read_ply(_save(c, jid, "splat.ply", "aligned", tmp_path))
    got = np.stack([ply["x"], ply["y"], ply["z"]], 1)
    assert len(got) == inside.sum()
    assert np.allclose(np.sort(got, 0), np.sort(want[inside], 0), atol=1e-4)
    assert np.allclose(ply["scale_0"], orig["scale_0"][inside] + np.log(scale), atol=1e-5)
    spl = read_splat(_save(c, jid, "scene.splat", "aligned", tmp_path))
    spz = read_spz(_save(c, jid, "scene.spz", "aligned", tmp_path))
    for means, tol in ((spl["means"], 1e-5), (spz["means"], 1e-2)):
        assert len(means) == inside.sum() and np.all(means >= lo - tol) and np.all(means <= hi + tol)

    import trimesh

    mesh = trimesh.load(io.BytesIO(c.get(f"/api/v1/jobs/{jid}/artifacts/mesh.glb").content), file_type="glb",
                        force="mesh")
    mesh_in = trimesh.load(io.BytesIO(c.get(f"/api/v1/jobs/{jid}/artifacts/mesh.glb",
                                            params={"frame": "original"}).content), file_type="glb", force="mesh")
    assert 0 < len(mesh.faces) < len(mesh_in.faces)
    assert np.all(mesh.vertices >= lo - 1e-4) and np.all(mesh.vertices <= hi + 1e-4)
    cams = c.get(f"/api/v1/jobs/{jid}/artifacts/cameras.json").json()
    assert cams["frame"] == "aligned" and cams["view_transform"]["source"] == "user"
    assert c.get(f"/api/v1/jobs/{jid}/artifacts/cameras.json", params={"frame": "original"}).json()["frame"] == "input"

    after = {n: _sha(c, jid, n) for n in before}
    assert after == before, "an original changed"


def _save(c: httpx.Client, jid: str, name: str, frame: str, tmp_path) -> str:
    r = c.get(f"/api/v1/jobs/{jid}/artifacts/{name}", params={"frame": frame})
    assert r.status_code == 200, r.text
    p = tmp_path / f"{frame}-{name}"
    p.write_bytes(r.content)
    return str(p)


@pytest.mark.slow
def test_continue_resumes_from_the_finished_model(finished):
    c, job = finished
    jid = job["id"]
    bad = c.post(f"/api/v1/jobs/{jid}/continue", json={"seconds": 0})
    assert bad.status_code == 422 and bad.headers["content-type"].startswith("application/problem+json")
    r = c.post(f"/api/v1/jobs/{jid}/continue", json={"seconds": 8})
    assert r.status_code == 201, r.text
    new = wait_job(lambda p: c.get(p), r.json()["id"], timeout=600)
    assert new["state"] == "succeeded", new
    assert new["scene_id"] == job["scene_id"] and new["id"] != jid
    first, second = job["metrics"], new["metrics"]
    cont = second["continued"]
    assert cont["from_job"] == jid and cont["from_step"] == first["steps"] == second["resumed_from_step"]
    assert second["steps"] > first["steps"], "the step count did not go on"
    assert second["psnr"] >= first["psnr"] - 1e-6, (first["psnr"], second["psnr"])
    # the finished job keeps its model: it can be continued again
    assert c.post(f"/api/v1/jobs/{jid}/continue", json={"seconds": 1}).status_code == 201
