"""A video job: the job runtime's child runs it instead of the pipeline when the job's method is `video`.
Its options name the finished job it renders (`source_job_id`, `source_method`) and the video (`path`,
`keyframes`, `seconds`, `fps`, `width`, `height`, `fov_deg`); it writes `video.mp4` and `report.json` in its
own folder, so the worker registers the video as its artifact and cancel, lease and memory watch apply."""

from __future__ import annotations

import time
import traceback
from pathlib import Path
from typing import Any

from worker.context import StageContext, write_json
from worker.errors import Canceled, PipelineError
from worker.video.camera_path import Keyframe, VideoConfig
from worker.video.flythrough import render_video

METHOD = "video"
VIDEO_FILE = "video.mp4"


def config_from_options(options: dict[str, Any]) -> VideoConfig:
    keys = tuple(Keyframe(position=tuple(k["position"]), rotation=tuple(k["rotation"]) if k.get("rotation") else None,
                          look_at=tuple(k["look_at"]) if k.get("look_at") else None, time=k.get("time"))
                 for k in options.get("keyframes") or [])
    return VideoConfig(path=options.get("path", "orbit"), keyframes=keys, seconds=float(options.get("seconds", 4)),
                       fps=int(options.get("fps", 24)), width=int(options.get("width", 640)),
                       height=int(options.get("height", 360)), fov_deg=options.get("fov_deg"))


def run_video_job(source_dir: Path, out_dir: Path, options: dict[str, Any], ctx: StageContext) -> dict[str, Any]:
    """Renders the video of `source_dir` into out_dir; report.json says how it went (as the pipeline's does)."""
    report: dict[str, Any] = {"method": METHOD, "source_job_id": options.get("source_job_id"), "options": options,
                              "stages": [], "status": "running", "error": None}
    t0 = time.perf_counter()
    try:
        if not (source_dir / "scene").is_dir():
            raise PipelineError("SOURCE_MISSING", f"The job {options.get('source_job_id')} has no scene to render.")
        ctx.begin("render")
        stats = render_video(source_dir, config_from_options(options), out_dir / VIDEO_FILE, ctx,
                             method=options.get("source_method"), device=ctx.device)
        report["stages"].append({"name": "render", "seconds": round(time.perf_counter() - t0, 3)})
        report["metrics"] = stats
        report["status"] = "succeeded"
    except Canceled:
        report["status"] = "canceled"
        raise
    except PipelineError as e:
        report["status"], report["error"] = "failed", e.to_dict()
        raise
    except Exception as e:
        report["status"] = "failed"
        report["error"] = {"code": "INTERNAL", "message": f"{type(e).__name__}: {e}",
                           "details": {"traceback": traceback.format_exc(limit=8)}}
        raise
    finally:
        report["total_seconds"] = round(time.perf_counter() - t0, 3)
        write_json(out_dir / "report.json", report)
    return report
