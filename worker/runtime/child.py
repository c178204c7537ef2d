"""One job's process: `python -m worker.runtime.child JOB_ID`. Started in its own process group by the
worker so that cancel/kill reaches everything it spawned. Reports through the job table; leaves its
outcome in JOB_DIR/result.json for the supervising worker, which owns the final state transition."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import Any

from worker.context import StageContext, free_cores, pick_device, write_json
from worker.errors import Canceled, PipelineError
from worker.runtime.jobs import add_event
from worker.settings import get_settings
from worker.storage import Storage
from worker.store import Database, Image, Job, Scene, utcnow

DISK_FULL_EXIT = 28  # ENOSPC: the exit status of a child that could not write result.json on a full disk


class JobContext(StageContext):
    """StageContext that writes progress and events to the job table (throttled)."""

    def __init__(self, db: Database, job_id: str, **kw: Any):
        super().__init__(**kw)
        self.db, self.job_id = db, job_id
        self._last_write = 0.0
        self._stage_t0 = time.monotonic()
        self._unsent: list[tuple[str, dict[str, Any], float]] = []
        self._db_away = False
        self.on_event = self._record

    def _record(self, kind: str, data: dict[str, Any]) -> None:
        now = time.monotonic()
        if kind == "progress" and now - self._last_write < 1.0 and data.get("progress", 0) < 1.0:
            return  # at most one progress write a second
        self._last_write = now
        from sqlalchemy.exc import DBAPIError

        try:
            while self._unsent:
                self._write(*self._unsent[0])
                self._unsent.pop(0)
            self._write(kind, data, now)
        except DBAPIError as e:
            # The database is away (a restart): the job goes on. Progress is dropped (the next one replaces
            # it); stages, warnings and log lines are kept and written once it answers again.
            if kind != "progress":
                self._unsent.append((kind, data, now))
            if not self._db_away:
                print(f"database unreachable, job continues: {str(e).splitlines()[0][:200]}", flush=True)
            self._db_away = True
            return
        self._db_away = False

    def _write(self, kind: str, data: dict[str, Any], now: float) -> None:
        with self.db.session() as s:
            job = s.get(Job, self.job_id)
            if kind == "stage":
                job.stage, job.progress, job.eta_seconds = data["stage"], 0.0, None
                job.stage_started_at = utcnow()
                self._stage_t0 = now
            elif kind == "progress":
                p = data["progress"]
                job.progress = p
                elapsed = now - self._stage_t0
                job.eta_seconds = elapsed * (1 - p) / p if p > 0.02 else None
                if data.get("metrics"):
                    m = dict(job.metrics or {})
                    m.update(data["metrics"])
                    if "psnr" in data["metrics"]:
                        curve = list(m.get("curve", []))
                        curve.append({"t": data["metrics"].get("t", elapsed), "psnr": data["metrics"]["psnr"],
                                      "step": data["metrics"].get("step")})
                        m["curve"] = curve[-500:]
                    job.metrics = m
            elif kind == "warning":
                job.warnings = [*(job.warnings or []), data]
            add_event(s, self.job_id, kind, data)

    def _cancel_requested(self) -> bool:
        from sqlalchemy.exc import DBAPIError

        try:
            with self.db.session() as s:
                return bool(s.get(Job, self.job_id).cancel_requested)
        except DBAPIError:
            return False  # database away: a cancel reaches the job through its worker's heartbeat as well


def materialise_inputs(db: Database, storage: Storage, job: Job) -> Path:
    """The scene's images as a folder of links to their blobs, named after the (sanitised) client names."""
    folder = storage.scene_dir(job.scene_id) / "images"
    folder.mkdir(parents=True, exist_ok=True)
    with db.session() as s:
        images = s.query(Image).filter(Image.scene_id == job.scene_id).all()
    wanted = set()
    for im in images:
        dst = folder / im.name
        wanted.add(im.name)
        if not dst.exists():
            try:
                os.link(storage.blob_path(im.sha256), dst)
            except OSError:
                os.symlink(storage.blob_path(im.sha256), dst)
    poses = storage.scene_dir(job.scene_id) / "poses" / "transforms.json"
    if poses.exists():  # known cameras uploaded for this scene: ingest reads them and skips SfM
        shutil.copyfile(poses, folder / "transforms.json")
        wanted.add("transforms.json")
    for f in folder.iterdir():  # images deleted from the scene since
        if f.name not in wanted:
            f.unlink()
    return folder


def execute(db: Database, storage: Storage, job: Job, scene_row: Scene, ctx: JobContext) -> dict[str, Any]:
    """What the job is: a video of a finished job (worker/video/job.py), else the pipeline on its scene."""
    out = storage.job_dir(job.id)
    if job.method == "video":
        from worker.video.job import run_video_job

        return run_video_job(storage.job_dir(job.options["source_job_id"]), out, dict(job.options), ctx)
    from worker.pipeline import ReconstructRequest, reconstruct

    images = materialise_inputs(db, storage, job)
    req = ReconstructRequest(input_path=images, out_dir=out, method=job.method, preset=job.preset,
                             options=dict(job.options), eval_split=job.options.get("eval_split", "auto"),
                             sfm_cache=storage.scene_dir(scene_row.id) / "sfm")
    return reconstruct(req, ctx)


def _memory_budget(budget: int | None) -> int:
    """The budget the supervising worker enforces on this process tree (it kills the tree above it)."""
    import psutil

    return budget or int(psutil.virtual_memory().total * 0.8)


def main(job_id: str) -> int:
    # Jobs are batch work: let the API and the stream stay responsive on the same cores.
    try:
        os.nice(10)
    except OSError:
        pass
    settings = get_settings()
    db = Database(settings.db_url)
    storage = Storage(settings.data_dir)
    with db.session() as s:
        job = s.get(Job, job_id)
        scene_row = s.get(Scene, job.scene_id)
    out = storage.job_dir(job_id)
    out.mkdir(parents=True, exist_ok=True)
    budget = _memory_budget(settings.job_memory_bytes)
    device = pick_device(job.options.get("device", settings.device))
    threads = free_cores()
    try:
        import torch

        torch.set_num_threads(threads)
    except Exception:
        pass
    ctx = JobContext(db, job_id, out_dir=out, device=device, threads=threads,
                     seed=int(job.options.get("seed", 0)))
    ctx.cancel_check = ctx._cancel_requested
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(Canceled()))
    result: dict[str, Any]
    try:
        report = execute(db, storage, job, scene_row, ctx)
        result = {"state": "succeeded", "metrics": report.get("metrics", {}), "error": None}
    except Canceled:
        result = {"state": "canceled", "error": {"code": "CANCELED", "message": "Canceled on request.",
                                                 "hint": ""}}
    except PipelineError as e:
        err = e.to_dict()
        if e.code == "OUT_OF_MEMORY":
            err["details"] = {**err.get("details", {}), "budget_bytes": budget}
        result = {"state": "failed", "error": err}
    except OSError as e:
        import errno

        if e.errno == errno.ENOSPC:
            result = {"state": "failed", "error": {"code": "DISK_FULL", "message": f"The disk filled up: {e}",
                                                   "hint": "Free space on the data volume, then retry the job."}}
        else:
            import traceback

            traceback.print_exc()
            result = {"state": "failed", "error": {"code": "INTERNAL", "message": f"{type(e).__name__}: {e}",
                                                   "hint": "An unexpected error: report the job id."}}
    except MemoryError:
        result = {"state": "failed", "error": {"code": "OUT_OF_MEMORY", "message": "Ran out of memory.",
                                               "hint": "Use a smaller preset or a lower resolution.",
                                               "details": {"budget_bytes": budget}}}
    except Exception as e:
        import traceback

        traceback.print_exc()
        result = {"state": "failed", "error": {"code": "INTERNAL", "message": f"{type(e).__name__}: {e}",
                                               "hint": "An unexpected error: report the job id."}}
    report_path = out / "report.json"
    if report_path.exists():
        result["report"] = json.loads(report_path.read_text()).get("status")
    _write_result(out, result)
    return 0


def _write_result(out: Path, result: dict[str, Any]) -> None:
    """result.json for the supervising worker; on a full disk, the exit status says DISK_FULL instead."""
    try:
        write_json(out / "result.json", result)
    except OSError as e:
        import errno

        if e.errno == errno.ENOSPC:
            # os._exit: flushing the log's buffer on the way out would fail as well and make the status 120
            os._exit(DISK_FULL_EXIT)
        raise


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
