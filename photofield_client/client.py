"""`Client`: scenes, chunked resumable uploads, jobs, their server-sent events, artifact downloads.

Routes are addressed by the spec's operationIds (`models.OPERATIONS`), bodies are the generated TypedDicts.
The token travels in the Authorization header only.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast
from urllib.parse import quote

import httpx

from photofield_client import models
from photofield_client.config import resolve_server, resolve_token

PART_SIZE = 8 * 1024 * 1024
TERMINAL = ("succeeded", "failed", "canceled")


class ApiError(Exception):
    """An RFC 9457 problem answered by the server."""

    def __init__(self, status: int, problem: dict):
        self.status, self.problem = status, problem
        self.code = problem.get("code", f"HTTP_{status}")
        msg = problem.get("detail") or problem.get("title") or f"HTTP {status}"
        super().__init__(f"{status} {self.code}: {msg}" + (f" (hint: {problem['hint']})" if problem.get("hint") else ""))


@dataclass(frozen=True)
class Event:
    id: int | None
    event: str
    data: Any


def _raise_for(r: httpx.Response) -> None:
    if r.is_success:
        return
    try:
        body = r.json()
    except ValueError:
        body = {"detail": r.text[:300]}
    raise ApiError(r.status_code, body if isinstance(body, dict) else {"detail": str(body)})


class Client:
    def __init__(self, server: str | None = None, token: str | None = None, timeout: float = 60.0,
                 transport: httpx.BaseTransport | None = None):
        self.server = resolve_server(server)
        self.token = token if token is not None else resolve_token(self.server)
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        self.http = httpx.Client(base_url=self.server, headers=headers, timeout=timeout, transport=transport)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: Any) -> None:
        self.close()

    # -- plumbing --------------------------------------------------------------------------------------
    def _url(self, op: str, **params: Any) -> tuple[str, str]:
        method, path = models.OPERATIONS[op]
        for k, v in params.items():
            path = path.replace("{" + k + "}", quote(str(v), safe="/" if k == "name" else ""))
        return method, path

    def call(self, op: str, *, json_body: Any = None, query: dict | None = None, content: bytes | None = None,
             headers: dict | None = None, **params: Any) -> Any:
        method, path = self._url(op, **params)
        r = self.http.request(method, path, json=json_body, params=query, content=content, headers=headers)
        _raise_for(r)
        return r.json() if r.content and r.headers.get("content-type", "").startswith("application/json") else None

    # -- resources -------------------------------------------------------------------------------------
    def info(self) -> models.Info:
        return cast(models.Info, self.call("getInfo"))

    def create_scene(self, name: str = "") -> models.Scene:
        return cast(models.Scene, self.call("createScene", json_body={"name": name}))

    def create_job(self, scene_id: str, method: str, preset: str = "balanced", options: dict | None = None,
                   callback_url: str | None = None) -> models.Job:
        body: dict[str, Any] = {"method": method, "preset": preset, "options": options or {}}
        if callback_url:
            body["callback_url"] = callback_url
        return cast(models.Job, self.call("createJob", json_body=body, scene_id=scene_id))

    def get_job(self, job_id: str) -> models.Job:
        return cast(models.Job, self.call("getJob", job_id=job_id))

    def list_jobs(self, scene_id: str | None = None, state: str | None = None, limit: int = 100,
                  offset: int = 0) -> models.JobList:
        q = {k: v for k, v in {"scene_id": scene_id, "state": state, "limit": limit, "offset": offset}.items()
             if v is not None}
        return cast(models.JobList, self.call("listJobs", query=q))

    def list_artifacts(self, job_id: str) -> list[models.Artifact]:
        return cast(models.ArtifactList, self.call("listArtifacts", job_id=job_id))["items"]

    # -- chunked, resumable uploads --------------------------------------------------------------------
    def upload(self, scene_id: str, path: Path, upload_id: str | None = None, part_size: int = PART_SIZE,
               on_bytes: Callable[[int], None] | None = None,
               on_session: Callable[[str], None] | None = None) -> models.UploadResult:
        """Uploads one file by parts and commits it. With `upload_id` (an earlier, interrupted session of the
        same file) it asks which parts the server has and sends only the rest. `on_session` hears the
        session id as soon as it exists (to resume from later); `on_bytes` each part's size as it is sent."""
        size = path.stat().st_size
        session: models.UploadSession | None = None
        if upload_id:
            try:
                session = cast(models.UploadSession, self.call("getUpload", upload_id=upload_id))
            except ApiError as e:
                if e.status != 404:
                    raise
            if session and (session["size"] != size or session["name"] != path.name):
                session = None
        if session is None:
            session = cast(models.UploadSession, self.call(
                "createUpload", json_body={"name": path.name, "size": size, "part_size": part_size},
                scene_id=scene_id))
        if on_session:
            on_session(session["id"])
        have = set(session["parts_received"])
        n_parts = session.get("parts_total") or -(-size // session["part_size"])
        with open(path, "rb") as f:
            for part in range(n_parts):
                start = part * session["part_size"]
                length = min(session["part_size"], size - start)
                if part in have:
                    if on_bytes:
                        on_bytes(length)
                    continue
                f.seek(start)
                self.call("putUploadPart", content=f.read(length), upload_id=session["id"], part=part,
                          headers={"Content-Type": "application/octet-stream"})
                if on_bytes:
                    on_bytes(length)
        return cast(models.UploadResult, self.call("commitUpload", upload_id=session["id"]))

    # -- events ----------------------------------------------------------------------------------------
    def events(self, job_id: str, last_event_id: int | None = None, retries: int = 20) -> Iterator[Event]:
        """The job's server-sent events until `end`; a dropped connection is resumed with Last-Event-ID, so
        nothing is missed or repeated."""
        method, path = self._url("jobEvents", job_id=job_id)
        failures = 0
        while True:
            headers = {"Accept": "text/event-stream"}
            if last_event_id is not None:
                headers["Last-Event-ID"] = str(last_event_id)
            try:
                with self.http.stream(method, path, headers=headers, timeout=httpx.Timeout(60, read=120)) as r:
                    if not r.is_success:
                        r.read()
                        _raise_for(r)
                    for ev in _parse_sse(r.iter_lines()):
                        failures = 0
                        if ev.id is not None:
                            last_event_id = ev.id
                        yield ev
                        if ev.event == "end":
                            return
            except (httpx.TransportError, httpx.RemoteProtocolError):
                failures += 1
                if failures > retries:
                    raise
                time.sleep(min(5.0, 0.5 * failures))

    def wait(self, job_id: str, on_event: Callable[[Event], None] | None = None) -> models.Job:
        """Follows the job's events until it is finished; the final Job."""
        for ev in self.events(job_id):
            if on_event:
                on_event(ev)
        return self.get_job(job_id)

    # -- downloads -------------------------------------------------------------------------------------
    def download(self, job_id: str, name: str, dest: Path, on_bytes: Callable[[int, int], None] | None = None,
                 share: str | None = None) -> Path:
        """Streams an artifact to `dest`. A `dest.part` left by an interrupted download is resumed with a
        Range request; `on_bytes(done, total)` hears the progress. With `share`, through a share link."""
        method, path = (self._url("sharedArtifact", share=share, name=name) if share
                        else self._url("getArtifact", job_id=job_id, name=name))
        dest = Path(dest)
        dest.parent.mkdir(parents=True, exist_ok=True)
        part = dest.with_name(dest.name + ".part")
        have = part.stat().st_size if part.exists() else 0
        headers = {"Range": f"bytes={have}-"} if have else {}
        with self.http.stream(method, path, headers=headers) as r:
            if r.status_code == 416 and have:  # the part file is already whole (or longer): start over
                part.unlink()
                return self.download(job_id, name, dest, on_bytes, share)
            if not r.is_success:
                r.read()
                _raise_for(r)
            if r.status_code == 206:
                total = int(r.headers["content-range"].rsplit("/", 1)[1])
                mode = "ab"
            else:
                total, have, mode = int(r.headers.get("content-length") or 0), 0, "wb"
            with open(part, mode) as f:
                for chunk in r.iter_bytes(1 << 20):
                    f.write(chunk)
                    have += len(chunk)
                    if on_bytes:
                        on_bytes(have, total)
        os.replace(part, dest)
        return dest


def _parse_sse(lines: Iterator[str]) -> Iterator[Event]:
    ev_id: int | None = None
    kind, data = "message", []
    for line in lines:
        if line == "":
            if data or kind != "message":
                raw = "\n".join(data)
                try:
                    payload = json.loads(raw) if raw else None
                except ValueError:
                    payload = raw
                yield Event(ev_id, kind, payload)
            ev_id, kind, data = None, "message", []
            continue
        if line.startswith(":"):
            continue
        field, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if field == "id":
            try:
                ev_id = int(value)
            except ValueError:
                ev_id = None
        elif field == "event":
            kind = value
        elif field == "data":
            data.append(value)
