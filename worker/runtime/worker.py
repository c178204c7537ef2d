"""A worker process: pulls "run job J" messages, claims J in the job table, runs it in a child process
group, heartbeats its lease, relays cancel (cooperative → SIGTERM → SIGKILL) and records the outcome.
Every worker also runs the reaper, so a lost worker's jobs come back as long as any worker lives."""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import psutil
from sqlalchemy import select

from worker.context import pick_device
from worker.runtime import jobs, queue
from worker.runtime.child import DISK_FULL_EXIT
from worker.runtime.procs import die_with_parent
from worker.settings import Settings
from worker.storage import Storage
from worker.store import Artifact, Database, Job, Upload, WorkerRow, utcnow

log = logging.getLogger("photofield.worker")

# Artifacts a job offers for download: name -> (path under the job dir, media type, kind).
ARTIFACTS = {
    "report.json": ("report.json", "application/json", "report"),
    "metrics.json": ("eval/metrics.json", "application/json", "report"),
    "sfm_report.json": ("sfm/report.json", "application/json", "report"),
    "sparse.zip": ("exports/sparse.zip", "application/zip", "model"),
    "cameras.json": ("exports/cameras.json", "application/json", "cameras"),
    # the training views' poses as the trainer refined them (gaussians with pose_refine), same layout
    "cameras_refined.json": ("exports/cameras_refined.json", "application/json", "cameras"),
    "points.ply": ("exports/points.ply", "application/octet-stream", "points"),
    "splat.ply": ("exports/splat.ply", "application/octet-stream", "splat"),
    "scene.splat": ("exports/scene.splat", "application/octet-stream", "splat"),
    "scene.spz": ("exports/scene.spz", "application/octet-stream", "splat"),
    "mesh.glb": ("exports/mesh.glb", "model/gltf-binary", "mesh"),
    "mesh.ply": ("exports/mesh.ply", "application/octet-stream", "mesh"),
    "mesh.obj": ("exports/mesh.obj", "text/plain", "mesh"),
    "field.onnx": ("exports/field.onnx", "application/octet-stream", "onnx"),
    "video.mp4": ("video.mp4", "video/mp4", "video"),  # a video job's fly-through (worker/video/)
    "log.txt": ("log.txt", "text/plain", "report"),
}


def register_artifacts(db: Database, job_id: str, job_dir: Path) -> None:
    with db.session() as s:
        s.query(Artifact).filter(Artifact.job_id == job_id).delete()
        for name, (rel, media, kind) in ARTIFACTS.items():
            p = job_dir / rel
            if p.is_file() and p.stat().st_size > 0:
                s.add(Artifact(job_id=job_id, name=name, relpath=rel, bytes=p.stat().st_size,
                               media_type=media, kind=kind))


class Worker:
    def __init__(self, settings: Settings, pools: tuple[str, ...] = ("cpu", "gpu"), concurrency: int = 1):
        self.settings = settings
        self.pools = pools
        self.concurrency = max(1, concurrency)
        self.db = Database(settings.db_url)
        self.storage = Storage(settings.data_dir)
        self.id = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.device = pick_device(settings.device)
        self.stop = threading.Event()
        self.running: dict[str, threading.Thread] = {}
        self._missing: set[str] = set()  # queued jobs not on the queue at the last sweep
        self.lock = threading.Lock()

    # -- lifecycle -----------------------------------------------------------------------------------
    def run(self) -> None:
        self.settings.ensure_dirs()
        self._register()
        signal.signal(signal.SIGTERM, lambda *_: self.stop.set())
        signal.signal(signal.SIGINT, lambda *_: self.stop.set())
        last_reap = 0.0
        last_beat = 0.0
        try:
            while not self.stop.is_set():
                now = time.monotonic()
                try:
                    if now - last_beat >= self.settings.heartbeat_seconds:
                        last_beat = now
                        self._beat()
                    if now - last_reap >= self.settings.reaper_seconds:
                        last_reap = now
                        self.reap()
                    if not self._take_one():
                        self.stop.wait(0.5)
                except Exception as e:
                    # The broker or the database is away (restarting): keep the jobs running here, try again
                    # shortly; a message taken but not claimed comes back through the queue sweeper.
                    log.warning("worker loop: %s: %s; retrying", type(e).__name__, e)
                    self.stop.wait(1.0)
        finally:
            for t in list(self.running.values()):
                t.join(timeout=self.settings.cancel_grace_seconds * 2 + 5)
            with self.db.session() as s:
                row = s.get(WorkerRow, self.id)
                if row:
                    row.state, row.current_job = "stopped", None

    def reap(self) -> None:
        for step in (self._reap_leases, self._sweep_queue, self._sweep_uploads):
            try:  # each on its own: a broker that is away must not stop the leases' reaping
                step()
            except Exception as e:
                log.warning("reaper: %s: %s: %s", step.__name__, type(e).__name__, e)

    def _reap_leases(self) -> None:
        for job_id, pool in jobs.reap(self.db, self.settings.max_attempts):
            queue.try_enqueue(self.settings.queue, pool, job_id)

    def _sweep_queue(self) -> None:
        """Queued jobs the queue does not hold (a broker restarted without persistence, an enqueue made while
        it was down, a message taken by a worker that died before its claim) go back on it. A job is put back
        only when it was missing at two sweeps in a row, so one taken a moment ago and being claimed is left
        alone; a duplicate message is harmless anyway (the claim is a guarded UPDATE)."""
        want = jobs.queued(self.db)
        held: dict[str, set[str]] = {}
        missing: set[str] = set()
        for job_id, pool in want:
            if pool not in held:
                held[pool] = queue.pending_ids(self.settings.queue, pool)
            if job_id in held[pool]:
                continue
            missing.add(job_id)
            if job_id in self._missing:
                queue.enqueue(self.settings.queue, pool, job_id)
                jobs.note(self.db, job_id, f"queued but not on the {pool} queue: re-enqueued by the sweeper")
        self._missing = missing - self._missing  # put back now: not again at the next sweep

    def _sweep_uploads(self) -> None:
        """Chunked uploads abandoned for longer than upload_ttl_seconds: their parts are deleted."""
        from datetime import timedelta

        cutoff = utcnow() - timedelta(seconds=self.settings.upload_ttl_seconds)
        with self.db.session() as s:
            stale = s.scalars(select(Upload).where(Upload.state == "open", Upload.created_at < cutoff)).all()
            for u in stale:
                self.storage.remove_tree(self.storage.upload_dir(u.id))
                s.delete(u)

    def _register(self) -> None:
        with self.db.session() as s:
            s.merge(WorkerRow(id=self.id, pool=",".join(self.pools), host=socket.gethostname(), pid=os.getpid(),
                              device=self.device, state="idle", heartbeat_at=utcnow(), started_at=utcnow()))

    def _beat(self) -> None:
        with self.db.session() as s:
            row = s.get(WorkerRow, self.id)
            if row is None:
                return
            row.heartbeat_at = utcnow()
            busy = list(self.running)
            row.state = "busy" if busy else "idle"
            row.current_job = busy[0] if busy else None

    def _take_one(self) -> bool:
        with self.lock:
            if len(self.running) >= self.concurrency:
                return False
        order = self.pools if self.device == "cuda" else tuple(reversed(self.pools))
        for pool in order:
            job_id = queue.dequeue(self.settings.queue, pool)
            if job_id is None:
                continue
            job = jobs.claim(self.db, job_id, self.id, self.settings.lease_seconds)
            if job is None:
                continue  # canceled meanwhile, or another worker had it (duplicate message)
            t = threading.Thread(target=self._supervise, args=(job_id,), name=f"job-{job_id}", daemon=True)
            with self.lock:
                self.running[job_id] = t
            t.start()
            return True
        return False

    # -- one job ------------------------------------------------------------------------------------
    def _supervise(self, job_id: str) -> None:
        try:
            self._run_child(job_id)
        except Exception:
            log.exception("supervising %s failed", job_id)
        finally:
            with self.lock:
                self.running.pop(job_id, None)

    def _run_child(self, job_id: str) -> None:
        job_dir = self.storage.job_dir(job_id)
        job_dir.mkdir(parents=True, exist_ok=True)
        (job_dir / "result.json").unlink(missing_ok=True)
        env = dict(os.environ)
        env.update({
            "PHOTOFIELD_DATA_DIR": str(self.settings.data_dir.resolve()),
            "PHOTOFIELD_DATABASE_URL": self.settings.db_url,
            "PHOTOFIELD_QUEUE_URL": self.settings.queue,
            "OMP_WAIT_POLICY": env.get("OMP_WAIT_POLICY", "PASSIVE"),
        })
        logf = open(job_dir / "log.txt", "ab")
        proc = subprocess.Popen([sys.executable, "-m", "worker.runtime.child", job_id], stdout=logf,
                                stderr=subprocess.STDOUT, env=env, start_new_session=True,
                                preexec_fn=die_with_parent)
        cancel_at: float | None = None
        term_at: float | None = None
        oom: int | None = None
        grace = self.settings.cancel_grace_seconds
        budget = self.settings.job_memory_bytes or int(psutil.virtual_memory().total * 0.8)
        last_beat = 0.0
        while proc.poll() is None:
            now = time.monotonic()
            if oom is None and (rss := _tree_rss(proc.pid)) > budget:
                # Over its memory budget: kill now (before the kernel's OOM killer picks a victim) and do
                # not retry, since the same job would only die the same way.
                oom = rss
                _signal_group(proc.pid, signal.SIGKILL)
            if now - last_beat >= self.settings.heartbeat_seconds:
                last_beat = now
                try:
                    ours, cancel = jobs.heartbeat(self.db, job_id, self.id, self.settings.lease_seconds)
                except Exception:
                    log.exception("heartbeat failed")
                    ours, cancel = True, False
                if not ours:
                    cancel = True  # the reaper gave the job away: stop working on it
                if cancel and cancel_at is None:
                    cancel_at = now
            if cancel_at is not None and term_at is None and now - cancel_at > grace:
                _signal_group(proc.pid, signal.SIGTERM)
                term_at = now
            if term_at is not None and now - term_at > grace:
                _signal_group(proc.pid, signal.SIGKILL)
            if self.stop.is_set() and cancel_at is None:
                # Worker shutting down: stop the child; the job's lease runs out and another worker resumes.
                _signal_group(proc.pid, signal.SIGTERM)
                cancel_at = now - grace
                term_at = now
            time.sleep(0.2)
        _signal_group(proc.pid, signal.SIGKILL)  # anything the child left behind in its group
        logf.close()
        if self.stop.is_set() and cancel_at is not None and not self._cancel_requested(job_id):
            return  # leave the job to the reaper (resumable)
        result = _read_result(job_dir)
        if oom is not None:
            result = {"state": "failed", "error": {
                "code": "OUT_OF_MEMORY",
                "message": f"The job used {oom / 2**20:.0f} MiB, over its budget of {budget / 2**20:.0f} MiB.",
                "hint": "Use a smaller preset or a lower resolution, or give workers more memory "
                        "(PHOTOFIELD_JOB_MEMORY_BYTES).",
                "details": {"budget_bytes": budget, "rss_bytes": oom}}}
        if result is None:
            result = self._exit_result(proc.returncode, cancel_at is not None)
        if result["state"] == "canceled":
            _clean_partial(job_dir)
        def record() -> None:
            register_artifacts(self.db, job_id, job_dir)
            jobs.finish(self.db, job_id, self.id, result["state"], error=result.get("error"),
                        metrics=result.get("metrics"))

        _while_database_away(record, self.settings.lease_seconds * 4)

    def _exit_result(self, returncode: int, canceled: bool) -> dict:
        """The outcome of a child that left no result.json."""
        if canceled:
            return {"state": "canceled", "error": {"code": "CANCELED", "message": "Canceled on request.",
                                                   "hint": ""}}
        if returncode == DISK_FULL_EXIT:
            return {"state": "failed", "error": {
                "code": "DISK_FULL", "message": "The disk filled up (the job could not even write its result).",
                "hint": "Free space on the data volume, then retry the job: it resumes from its last checkpoint."}}
        if returncode == -signal.SIGKILL:
            return {"state": "failed", "error": {
                "code": "OUT_OF_MEMORY", "message": "The job's process was killed (out of memory).",
                "hint": "Use a smaller preset or a lower resolution.",
                "details": {"budget_bytes": self.settings.job_memory_bytes}}}
        return {"state": "failed", "error": {
            "code": "INTERNAL", "message": f"The job's process exited with {returncode}.",
            "hint": "See the job's log."}}

    def _cancel_requested(self, job_id: str) -> bool:
        with self.db.session() as s:
            return bool(s.execute(select(Job.cancel_requested).where(Job.id == job_id)).scalar_one_or_none())


def _while_database_away(fn, seconds: float) -> None:
    """Run fn, retrying while the database cannot be reached (a restart), for up to `seconds`. Past that the
    job's lease has run out and the reaper gives it to another worker, which resumes it."""
    from sqlalchemy.exc import DBAPIError

    deadline = time.monotonic() + seconds
    while True:
        try:
            fn()
            return
        except DBAPIError as e:
            if time.monotonic() > deadline:
                raise
            log.warning("database unreachable (%s); retrying", str(e).splitlines()[0][:200])
            time.sleep(1.0)


def _tree_rss(pid: int) -> int:
    """Resident memory of a process and all its descendants."""
    try:
        p = psutil.Process(pid)
        procs = [p, *p.children(recursive=True)]
    except psutil.Error:
        return 0
    total = 0
    for q in procs:
        try:
            total += q.memory_info().rss
        except psutil.Error:
            pass
    return total


def _signal_group(pid: int, sig: int) -> None:
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _read_result(job_dir: Path) -> dict | None:
    p = job_dir / "result.json"
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def _clean_partial(job_dir: Path) -> None:
    """A canceled job keeps its report and log, not half-written exports or temporary files."""
    import shutil

    for sub in ("exports", "ingest", "tmp"):
        shutil.rmtree(job_dir / sub, ignore_errors=True)
    for f in job_dir.rglob("*.tmp"):
        f.unlink(missing_ok=True)
