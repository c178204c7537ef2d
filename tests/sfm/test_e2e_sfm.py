"""The foundation's round trip, by HTTP only: token from the CLI, scene, 16 temple images in one request,
an sfm job followed to the end over SSE and polling, every artifact listed and downloaded."""

import io
import json
import zipfile

import httpx
import pytest


@pytest.mark.slow
def test_sfm_round_trip_over_http(live_server, datasets):
    base, h = live_server.url, {"Authorization": f"Bearer {live_server.token}"}
    with httpx.Client(base_url=base, timeout=60) as c:
        assert c.get("/api/v1/scenes").status_code == 401
        scene = c.post("/api/v1/scenes", json={"name": "temple"}, headers=h).json()
        pngs = sorted((datasets / "middlebury_templeSparseRing").glob("*.png"))
        assert len(pngs) == 16
        r = c.post(f"/api/v1/scenes/{scene['id']}/images", headers=h,
                   files=[("files", (p.name, p.read_bytes(), "image/png")) for p in pngs])
        assert r.status_code == 200 and r.json()["accepted"] == 16
        job = c.post(f"/api/v1/scenes/{scene['id']}/jobs", json={"method": "sfm"}, headers=h)
        assert job.status_code == 201, job.text
        job = job.json()
        assert job["state"] == "queued"

        # follow the job's events until it ends
        events = []
        with c.stream("GET", f"/api/v1/jobs/{job['id']}/events", headers=h, timeout=600) as s:
            kind = None
            for line in s.iter_lines():
                if line.startswith("event: "):
                    kind = line[7:]
                elif line.startswith("data: ") and kind:
                    events.append((kind, json.loads(line[6:])))
                    if kind == "end":
                        break
        states = [d["state"] for k, d in events if k == "state"]
        assert states[:2] == ["queued", "running"] and states[-1] == "succeeded", states
        assert any(k == "progress" for k, _ in events)
        final = c.get(f"/api/v1/jobs/{job['id']}", headers=h).json()
        assert final["state"] == "succeeded" and final["progress"] == 1.0 and final["error"] is None

        arts = c.get(f"/api/v1/jobs/{job['id']}/artifacts", headers=h).json()["items"]
        names = {a["name"] for a in arts}
        assert {"sparse.zip", "cameras.json", "points.ply", "report.json", "sfm_report.json"} <= names
        for a in arts:
            # the listing's size is the original's (cameras.json downloads in the aligned frame by default)
            r = c.get(f"/api/v1/jobs/{job['id']}/artifacts/{a['name']}", headers=h, params={"frame": "original"})
            assert r.status_code == 200 and len(r.content) == a["bytes"] > 0
        cams = json.loads(c.get(f"/api/v1/jobs/{job['id']}/artifacts/cameras.json", headers=h).content)
        assert len(cams["cameras"]) == 16
        sfm = json.loads(c.get(f"/api/v1/jobs/{job['id']}/artifacts/sfm_report.json", headers=h).content)
        assert sfm["registered"] == 16
        z = zipfile.ZipFile(io.BytesIO(c.get(f"/api/v1/jobs/{job['id']}/artifacts/sparse.zip", headers=h).content))
        assert {"sparse/0/cameras.bin", "sparse/0/images.bin", "sparse/0/points3D.bin"} <= set(z.namelist())
        part = c.get(f"/api/v1/jobs/{job['id']}/artifacts/cameras.json", headers={**h, "Range": "bytes=0-9"})
        assert part.status_code == 206 and len(part.content) == 10

        # names that try to leave the job folder, other owners, single-frame render
        for evil in ("../../etc/passwd", "..%2F..%2Fetc%2Fpasswd", "%2e%2e/%2e%2e/etc/passwd"):
            assert c.get(f"/api/v1/jobs/{job['id']}/artifacts/{evil}", headers=h).status_code == 404
        other = live_server.cli("token", "create", "mallory").stdout.strip().splitlines()[-1]
        ho = {"Authorization": f"Bearer {other}"}
        assert c.get(f"/api/v1/jobs/{job['id']}", headers=ho).status_code == 404
        assert c.get(f"/api/v1/jobs/{job['id']}/artifacts/cameras.json", headers=ho).status_code == 404
        assert c.get(f"/api/v1/scenes/{scene['id']}", headers=ho).status_code == 404
        frame = c.get(f"/api/v1/jobs/{job['id']}/render", params={"pose": "train:0", "w": 160, "h": 120},
                      headers=h)
        assert frame.status_code == 200 and frame.content[:2] == b"\xff\xd8"
        log = c.get(f"/api/v1/jobs/{job['id']}/log", headers=h).text
        assert "succeeded" in log
        assert c.get("/").status_code == 200
