"""`photofield bench video`: seconds per frame of a fly-through at 640×360 (H.264 MP4, orbit path) for a
gaussians and a nerf job on lego. Each source job is trained once (the preview preset, in its own process) under
OUT/runs/METHOD/ and reused by later runs of the suite made by the same engine code; the video's frames go
through the same renderer and writer a video job uses (worker/video/flythrough.py).

Writes OUT/video_bench.json (one row per method: seconds per frame, of which rendering, the model's size).
quick: a trimmed lego (12 views), 20 s of training, 3 frames: a smoke run of the path, not the benchmark."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from worker.bench.common import datasets_dir, machine_info, quick_lego, run_reconstruct

WIDTH, HEIGHT, FPS = 640, 360, 24
FRAMES = 48  # two seconds
METHODS = ("gaussians", "nerf")


def run_video_bench(out_dir: Path, quick: bool = False, methods: str = "") -> dict[str, Any]:
    from worker.context import StageContext, free_cores
    from worker.video import VideoConfig, render_video

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    out_dir = Path(out_dir)
    wanted = [m for m in (methods.split(",") if methods else METHODS) if m]
    bad = [m for m in wanted if m not in METHODS]
    if bad:
        raise ValueError(f"unknown methods {bad}; choose from {', '.join(METHODS)}")
    frames = 3 if quick else FRAMES
    if quick:
        source, split = quick_lego(out_dir / "quick-lego", 12, 2), "test"
    else:
        source, split = datasets_dir() / "nerf_synthetic_lego", "auto"
    options = {"max_seconds": 20, "downscale": 4} if quick else {}
    rows = []
    for method in wanted:
        job_dir = out_dir / "runs" / method
        run = run_reconstruct(source, job_dir, method, "preview", options, split)
        if run["report"].get("status") != "succeeded":
            rows.append({"method": method, "error": run["report"].get("error")})
            continue
        cfg = VideoConfig(path="orbit", seconds=frames / FPS, fps=FPS, width=WIDTH, height=HEIGHT)
        ctx = StageContext(out_dir=job_dir, threads=free_cores())
        import torch

        torch.set_num_threads(ctx.threads)
        stats = render_video(job_dir, cfg, job_dir / "videos" / "orbit.mp4", ctx, method=method)
        m = run["metrics"]
        rows.append({**stats, "threads": ctx.threads, "psnr": m.get("psnr"),
                     "n_gaussians": m.get("n_gaussians"), "n_params": m.get("n_params"),
                     "train_seconds": m.get("train_seconds"), "source_reused": bool(run.get("reused"))})
    result = {"suite": "video", "quick": quick, "size": [WIDTH, HEIGHT], "fps": FPS, "frames": frames,
              "machine": (rows and _machine(out_dir)) or machine_info(), "rows": rows}
    (out_dir / "video_bench.json").write_text(json.dumps(result, indent=1, default=str))
    return result


def _machine(out_dir: Path) -> dict[str, Any]:
    """The machine the source runs recorded (with its score), else this one's description."""
    for method in METHODS:
        p = out_dir / "runs" / method / "report.json"
        if p.exists() and (m := json.loads(p.read_text()).get("machine")):
            return m
    return machine_info()
