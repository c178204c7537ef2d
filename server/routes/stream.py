"""WS /api/v1/jobs/{id}/stream: the client sends cameras, the server answers JPEG frames of the latest
checkpoint. Only the newest request is rendered (stale ones are dropped); while the client says it is
moving, frames are rendered at a resolution that keeps up; when training writes a new checkpoint the last
view is re-rendered unasked."""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from server.auth import lookup
from server.problems import Problem
from server.render import _checkpoint_stamp, parse_pose, render_frame
from worker.store import Job

router = APIRouter(tags=["artifacts"])


@router.websocket("/jobs/{job_id}/stream")
async def stream(websocket: WebSocket, job_id: str):
    st = websocket.app.state.pf
    token = websocket.query_params.get("access_token") or ""
    auth = websocket.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        token = auth[7:].strip()
    principal = lookup(st.db, token) if token else None
    with st.db.session() as s:
        job = s.get(Job, job_id)
        allowed = principal is not None and job is not None and (
            job.owner_id == principal.owner_id or principal.operator)
        method = job.method if job else ""
    if not allowed:
        await websocket.close(code=4404 if principal else 4401)
        return
    await websocket.accept()
    latest: dict | None = None
    wake = asyncio.Event()
    closed = False

    async def reader():
        nonlocal latest, closed
        try:
            while True:
                msg = await websocket.receive_text()
                try:
                    req = json.loads(msg)
                except ValueError:
                    await websocket.send_text(json.dumps({"error": "messages must be JSON"}))
                    continue
                latest = req  # a newer request replaces one not yet rendered
                wake.set()
        except (WebSocketDisconnect, RuntimeError):
            closed = True
            wake.set()

    task = asyncio.create_task(reader())
    job_dir = st.storage.job_dir(job_id)
    last_req: dict | None = None
    last_stamp = None
    avg_ms = 30.0
    try:
        while not closed:
            try:
                await asyncio.wait_for(wake.wait(), timeout=2.0)
            except TimeoutError:
                pass
            wake.clear()
            if closed:
                break
            req = latest
            latest = None
            if req is None:
                stamp = _checkpoint_stamp(job_dir)
                if last_req is None or stamp == last_stamp:
                    continue
                req = last_req  # new checkpoint: refresh the current view
            try:
                pose = req.get("pose")
                pose_s = ",".join(str(float(x)) for x in pose) if isinstance(pose, list) else str(pose)
                c2w = parse_pose(pose_s, job_dir)
                w = int(np.clip(int(req.get("w", 320)), 16, 1920))
                h = int(np.clip(int(req.get("h", 240)), 16, 1920))
                fov = float(np.clip(float(req.get("fov", 50.0)), 5, 150))
                if req.get("moving") and avg_ms > 70:  # keep up while the user drags
                    s = max(0.35, (70 / avg_ms) ** 0.5)
                    w, h = max(16, int(w * s)), max(16, int(h * s))
                t0 = time.perf_counter()
                frame = await asyncio.to_thread(render_frame, st, job_id, method, c2w, w, h, fov)
                avg_ms = 0.7 * avg_ms + 0.3 * (time.perf_counter() - t0) * 1000
                last_req, last_stamp = req, _checkpoint_stamp(job_dir)
                await websocket.send_text(json.dumps({"seq": req.get("seq"), "w": w, "h": h,
                                                      "render_ms": round(avg_ms, 1)}))
                await websocket.send_bytes(frame)
            except Problem as e:
                await websocket.send_text(json.dumps({"seq": req.get("seq"), "error": e.detail, "code": e.code}))
            except (TypeError, ValueError) as e:
                await websocket.send_text(json.dumps({"seq": req.get("seq"), "error": str(e),
                                                      "code": "VALIDATION_ERROR"}))
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        task.cancel()
