"""Video input: frames sampled by time and sharpness (the sharpest frame of each time slot), blurred
slots dropped, up to a target frame count."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from worker.context import StageContext
from worker.errors import PipelineError


def _sharpness(rgb: np.ndarray) -> float:
    import cv2

    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    s = 480.0 / max(grey.shape)
    if s < 1:
        grey = cv2.resize(grey, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def ingest_video(path: Path, work_dir: Path, config: Any, ctx: StageContext):
    import av

    from worker.ingest import IngestResult, make_working_copy, run_preflight

    try:
        container = av.open(str(path))
    except Exception as e:  # noqa: BLE001
        raise PipelineError("UPLOAD_INVALID", f"{path.name} is not a readable video: {e}") from e
    with container:
        if not container.streams.video:
            raise PipelineError("UPLOAD_INVALID", f"{path.name} has no video stream.")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        duration = None
        if stream.duration is not None and stream.time_base is not None:
            duration = float(stream.duration * stream.time_base)
        elif container.duration is not None:
            duration = container.duration / 1e6
        if duration is not None and duration > config.video_max_seconds:
            raise PipelineError("UPLOAD_TOO_LARGE", f"The video is {duration:.0f} s long; the limit is "
                                f"{config.video_max_seconds:.0f} s.")
        n_frames = stream.frames or 0
        fps = float(stream.average_rate) if stream.average_rate else 30.0
        if not n_frames and duration:
            n_frames = int(duration * fps)
        target = max(1, min(config.video_frames, config.max_files))
        # time slots; keep the sharpest decoded frame of each slot
        slot_len = max(1, n_frames // target) if n_frames else max(1, int(fps // 2))
        best: dict[int, tuple[float, np.ndarray, float]] = {}
        i = 0
        for frame in container.decode(stream):
            ctx.check_cancel()
            slot = i // slot_len
            i += 1
            if slot >= target and n_frames:
                continue
            rgb = frame.to_ndarray(format="rgb24")
            sc = config.max_size / max(rgb.shape[:2])
            if sc < 1:
                import cv2

                rgb = cv2.resize(rgb, (round(rgb.shape[1] * sc), round(rgb.shape[0] * sc)),
                                 interpolation=cv2.INTER_AREA)
            sh = _sharpness(rgb)
            t = float(frame.time) if frame.time is not None else i / fps
            if slot not in best or sh > best[slot][0]:
                best[slot] = (sh, rgb, t)
            if n_frames and i % 10 == 0:
                ctx.progress(0.8 * min(1.0, i / n_frames), f"decoding frame {i}/{n_frames}")
    if not best:
        raise PipelineError("UPLOAD_INVALID", f"No frame of {path.name} could be decoded.")
    slots = sorted(best)
    sharp = np.array([best[s][0] for s in slots])
    med = float(np.median(sharp))
    keep = [s for s in slots if sharp[slots.index(s)] >= 0.35 * med]
    dropped = [s for s in slots if s not in keep]
    img_dir = work_dir / "images"
    if img_dir.exists():
        shutil.rmtree(img_dir)
    img_dir.mkdir(parents=True)
    images = []
    used: set[str] = set()
    for k, s in enumerate(keep):
        _, rgb, t = best[s]
        name = f"frame_{k:05d}.png"
        sha = hashlib.sha256(rgb.tobytes()).hexdigest()
        images.append(make_working_copy(path, name, img_dir, work_dir / "masks", config, used,
                                        pixels=rgb, exif={}, sha=sha))
        images[-1].stats["time_s"] = t
    warnings = run_preflight(images, config, 0, sequential=True)
    info = {"input": str(path), "frames_decoded": i, "fps": fps, "duration_s": duration,
            "slots": len(slots), "blurred_dropped": len(dropped)}
    return IngestResult("video", images, [], warnings, None, info)
