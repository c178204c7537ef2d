"""`photofield bench stream`: frames per second of the viewer stream (WS /jobs/{id}/stream) for a finished
gaussians job, at 320×240, with the pose changing every frame as while orbiting. Writes stream.json."""

from __future__ import annotations

import asyncio
import json
import math
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from server.launch import start_server
from worker.bench.common import datasets_dir, machine_info


def _orbit(c2w: np.ndarray, angle: float) -> list[float]:
    """Rotate a camera about the world z axis through the origin (the normalised scene centre)."""
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    return (R @ c2w).reshape(-1).tolist()


async def _measure(url: str, token: str, job_id: str, c2w: np.ndarray, frames: int, w: int, h: int) -> dict:
    import websockets

    ws_url = url.replace("http://", "ws://") + f"/api/v1/jobs/{job_id}/stream"
    times = []
    async with websockets.connect(ws_url, max_size=None, additional_headers={"Authorization": f"Bearer {token}"}) as ws:
        for i in range(frames + 3):  # the first frames load the checkpoint: not counted
            t0 = time.perf_counter()
            await ws.send(json.dumps({"pose": _orbit(c2w, i * 0.05), "w": w, "h": h, "fov": 40, "seq": i}))
            head = json.loads(await ws.recv())
            if "error" in head:
                raise RuntimeError(head)
            await ws.recv()
            if i >= 3:
                times.append(time.perf_counter() - t0)
    a = np.asarray(times)
    return {"frames": len(a), "fps": float(len(a) / a.sum()), "p50_ms": float(np.median(a) * 1000),
            "p95_ms": float(np.percentile(a, 95) * 1000), "w": w, "h": h}


def run_stream_bench(out: Path, quick: bool = False) -> dict[str, Any]:
    lego = datasets_dir() / "nerf_synthetic_lego"
    meta = json.loads((lego / "transforms_train.json").read_text())
    meta["frames"] = meta["frames"][: 24 if quick else 100]
    tmp = Path(tempfile.mkdtemp(prefix="pf-stream-"))
    (tmp / "data").mkdir()
    srv = start_server(tmp / "data", fast_leases=False)
    try:
        with httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {srv.token}"}, timeout=600) as c:
            scene = c.post("/api/v1/scenes", json={"name": "lego"}).json()
            files = [("files", (Path(f["file_path"]).name + ".png", (lego / (f["file_path"] + ".png")).read_bytes(),
                                "image/png")) for f in meta["frames"]]
            c.post(f"/api/v1/scenes/{scene['id']}/images", files=files)
            c.post(f"/api/v1/scenes/{scene['id']}/poses", json=meta)
            opts = {"max_seconds": 20 if quick else 120}
            job = c.post(f"/api/v1/scenes/{scene['id']}/jobs",
                         json={"method": "gaussians", "preset": "preview", "options": opts}).json()
            deadline = time.monotonic() + 3600
            while time.monotonic() < deadline:
                job = c.get(f"/api/v1/jobs/{job['id']}").json()
                if job["state"] in ("succeeded", "failed", "canceled"):
                    break
                time.sleep(1)
            if job["state"] != "succeeded":
                raise RuntimeError(f"training job ended {job['state']}: {job.get('error')}")
            cams = json.loads(c.get(f"/api/v1/jobs/{job['id']}/artifacts/cameras.json").content)
        scene_cams = json.loads((tmp / "data" / "jobs" / job["id"] / "scene" / "cameras.json").read_text())
        c2w = np.asarray(scene_cams["cameras"][0]["c2w"])
        res = asyncio.run(_measure(srv.url, srv.token, job["id"], c2w, 30 if quick else 120, 320, 240))
        result = {"machine": machine_info(), "n_gaussians": job["metrics"].get("n_gaussians"),
                  "train_psnr": job["metrics"].get("psnr"), "stream": res, "cameras": len(cams.get("cameras", []))}
    finally:
        srv.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "stream.json").write_text(json.dumps(result, indent=2))
    return result
