"""WS /api/v1/jobs/{id}/stream: the client sends cameras, the server answers JPEG frames of the latest
checkpoint. Only the newest request is rendered (stale ones are dropped); while the client says it is
moving, frames are rendered at a resolution that keeps up; when training writes a new checkpoint the last
view is re-rendered unasked."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from server.app import AppState
from server.auth import bearer
from server.deps import StateDep
from server.problems import Problem
from server.render import _checkpoint_stamp, parse_pose, render_frame
from server.services.common import stream_access

router = APIRouter(tags=["artifacts"])


@router.websocket("/jobs/{job_id}/stream")
async def stream(websocket: WebSocket, job_id: str, st: StateDep):
    """Authenticated by the Authorization header, or (browsers) by `?ticket=`, a `stream` ticket for this job
    from POST /api/v1/jobs/{job_id}/tickets. A token in the URL (`?access_token=`) is refused with 4401."""
    token = bearer(websocket.headers.get("authorization", ""))
    ticket = websocket.query_params.get("ticket") or ""
    close_code, method = await asyncio.to_thread(stream_access, st, job_id, token, ticket)
    if close_code is not None:
        await websocket.close(code=close_code)
        return
    await websocket.accept()
    await _FrameStream(websocket, st, job_id, method).run()


def _frame_args(req: dict[str, Any], job_dir: Path, avg_ms: float) -> tuple[np.ndarray, int, int, float]:
    """The request's camera-to-world, size and field of view; smaller while the user drags and frames take
    longer than 70 ms."""
    pose = req.get("pose")
    c2w = parse_pose(",".join(str(float(x)) for x in pose) if isinstance(pose, list) else str(pose), job_dir)
    w = int(np.clip(int(req.get("w", 320)), 16, 1920))
    h = int(np.clip(int(req.get("h", 240)), 16, 1920))
    fov = float(np.clip(float(req.get("fov", 50.0)), 5, 150))
    if req.get("moving") and avg_ms > 70:
        s = max(0.35, (70 / avg_ms) ** 0.5)
        w, h = max(16, int(w * s)), max(16, int(h * s))
    return c2w, w, h, fov


class _FrameStream:
    def __init__(self, websocket: WebSocket, st: AppState, job_id: str, method: str):
        self.ws, self.st, self.job_id, self.method = websocket, st, job_id, method
        self.job_dir = st.storage.job_dir(job_id)
        self.latest: dict | None = None  # a newer request replaces one not yet rendered
        self.wake = asyncio.Event()
        self.closed = False
        self.last_req: dict | None = None
        self.last_stamp: float | None = None
        self.avg_ms = 30.0

    async def run(self) -> None:
        task = asyncio.create_task(self.read())
        try:
            while not self.closed:
                req = await self.next_request()
                if req is not None:
                    await self.answer(req)
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            task.cancel()

    async def read(self) -> None:
        try:
            while True:
                msg = await self.ws.receive_text()
                try:
                    self.latest = json.loads(msg)
                except ValueError:
                    await self.ws.send_text(json.dumps({"error": "messages must be JSON"}))
                    continue
                self.wake.set()
        except (WebSocketDisconnect, RuntimeError):
            self.closed = True
            self.wake.set()

    async def next_request(self) -> dict | None:
        """The newest request, or the last one again once a new checkpoint has landed (checked every 2 s)."""
        try:
            await asyncio.wait_for(self.wake.wait(), timeout=2.0)
        except TimeoutError:
            pass
        self.wake.clear()
        if self.closed:
            return None
        req, self.latest = self.latest, None
        if req is None and self.last_req is not None and _checkpoint_stamp(self.job_dir) != self.last_stamp:
            return self.last_req
        return req

    async def answer(self, req: dict) -> None:
        try:
            c2w, w, h, fov = _frame_args(req, self.job_dir, self.avg_ms)
            t0 = time.perf_counter()
            frame = await asyncio.to_thread(render_frame, self.st, self.job_id, self.method, c2w, w, h, fov)
            self.avg_ms = 0.7 * self.avg_ms + 0.3 * (time.perf_counter() - t0) * 1000
            self.last_req, self.last_stamp = req, _checkpoint_stamp(self.job_dir)
            await self.ws.send_text(json.dumps({"seq": req.get("seq"), "w": w, "h": h,
                                                "render_ms": round(self.avg_ms, 1)}))
            await self.ws.send_bytes(frame)
        except Problem as e:
            await self.ws.send_text(json.dumps({"seq": req.get("seq"), "error": e.detail, "code": e.code}))
        except (TypeError, ValueError) as e:
            await self.ws.send_text(json.dumps({"seq": req.get("seq"), "error": str(e), "code": "VALIDATION_ERROR"}))
