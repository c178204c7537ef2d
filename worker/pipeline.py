"""The stages in order: ingest → sfm → train (gaussians | nerf) → export → evaluate.

`reconstruct` is what `photofield reconstruct` and every job run. It writes DESIGN.md §3's layout under
out_dir and returns the report (also written to out_dir/report.json). Stages are idempotent: SfM output
already present under out_dir (or in the scene's SfM cache) is reused, training resumes from checkpoints.
"""

from __future__ import annotations

import errno
import json
import shutil
import time
import traceback
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from worker.context import StageContext, write_json
from worker.errors import Canceled, PipelineError
from worker.options import option
from worker.scene import Scene
from worker.training.profile import peak_rss_bytes

REPORT_VERSION = 1


@dataclass
class ReconstructRequest:
    input_path: Path
    out_dir: Path
    method: str = "gaussians"  # sfm | gaussians | nerf
    preset: str = "balanced"
    options: dict[str, Any] = field(default_factory=dict)
    eval_split: str = "auto"  # auto: the dataset's test split if it has one, else every-8th (none for sfm)
    poses: Path | None = None  # known poses (transforms.json or a COLMAP sparse folder): SfM is skipped
    sfm_cache: Path | None = None  # a folder shared by jobs of one scene, holding a finished SfM


@dataclass(frozen=True)
class RequestOptions:
    """The options every request takes whatever its method (sfm, gaussians, nerf): the working copy's size,
    the held-out split, the seed, the training resolution and the device. `describe(RequestOptions())` is their
    options document."""

    max_size: int = option(1600, "Long side (px) of the working copy of each image.", min=256, max=8192)
    eval_split: Literal["auto", "test", "every-8th", "none"] = option(
        "auto", "Held-out views for evaluation: the dataset's test split, every 8th image, or none.")
    seed: int = option(0, "Random seed.", min=0, max=2**31 - 1)
    downscale: float = option(1.0, "Train and evaluate at 1/N of the input resolution (training methods).",
                              min=1.0, max=16.0)
    device: Literal["auto", "cpu", "cuda"] = option("auto", "Where to train; auto picks a GPU when the worker has one.")



def reconstruct(req: ReconstructRequest, ctx: StageContext) -> dict[str, Any]:
    out = req.out_dir
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {
        "version": REPORT_VERSION, "input": str(req.input_path), "method": req.method, "preset": req.preset,
        "options": req.options, "eval_split": req.eval_split, "seed": ctx.seed, "device": ctx.device,
        "stages": [], "warnings": [], "status": "running", "error": None,
    }
    t_all = time.perf_counter()
    if req.sfm_cache is not None and ctx.scene_cache is None:
        ctx.scene_cache = req.sfm_cache

    try:
        _run_stages(req, ctx, report)
        report["status"] = "succeeded"
    except Canceled:
        report["status"] = "canceled"
        report["error"] = {"code": "CANCELED", "message": "Canceled on request.", "hint": ""}
        raise
    except PipelineError as e:
        report["status"] = "failed"
        report["error"] = e.to_dict()
        raise
    except MemoryError as e:
        report["status"] = "failed"
        report["error"] = PipelineError("OUT_OF_MEMORY", f"Ran out of memory: {e}").to_dict()
        raise PipelineError("OUT_OF_MEMORY", "Ran out of memory.") from e
    except OSError as e:
        if e.errno != errno.ENOSPC:
            report["status"] = "failed"
            report["error"] = {"code": "INTERNAL", "message": f"{type(e).__name__}: {e}",
                               "hint": "An unexpected error: report the job id."}
            raise
        # the checkpoints were written atomically: the last whole one stays, and a retry resumes from it
        err = PipelineError("DISK_FULL", f"The disk filled up: {e}",
                            hint="Free space on the data volume, then retry the job: it resumes from its last "
                                 "checkpoint.")
        report["status"], report["error"] = "failed", err.to_dict()
        raise err from e
    except Exception as e:
        report["status"] = "failed"
        report["error"] = {"code": "INTERNAL", "message": f"{type(e).__name__}: {e}",
                           "hint": "An unexpected error: report the job id.",
                           "details": {"traceback": traceback.format_exc(limit=8)}}
        raise
    finally:
        report["warnings"] = [w.to_dict() for w in ctx.warnings]
        report["total_seconds"] = time.perf_counter() - t_all
        report["peak_rss_bytes"] = peak_rss_bytes()
        try:
            write_json(out / "report.json", report)
        except OSError as e:  # a full disk: the job's outcome still reaches the job table
            if e.errno != errno.ENOSPC:
                raise
    return report


def _run_stages(req: ReconstructRequest, ctx: StageContext, report: dict[str, Any]) -> None:
    """The stages in order: ingest, sfm (or the known poses), the held-out split, export, then training for
    every method but sfm. Fills report as it goes; errors go to the caller, which records them."""
    out = req.out_dir
    scene = _ingest_and_pose(req, ctx, report)
    _assign_eval_split(scene, req, report)

    with _Stage("export", ctx, report):
        scene.save(out / "scene")  # normalised cameras + points: what the renderers and the stream use
        export_scene(scene, out / "exports")
    if req.method != "sfm":
        _train(scene, req, ctx, report)


def _ingest_and_pose(req: ReconstructRequest, ctx: StageContext, report: dict[str, Any]) -> Scene:
    """Ingest the input, then pose it: its known poses when it has them, else SfM (run or reused)."""
    from worker import ingest as ingest_mod

    out = req.out_dir
    with _Stage("ingest", ctx, report):
        source = req.poses or req.input_path
        ingested = ingest_mod.ingest(Path(source), out / "ingest", ingest_mod.IngestConfig(
            **_pick(req.options, ingest_mod.IngestConfig)), ctx)
        report["ingest"] = {"kind": ingested.kind, "images": len(ingested.images),
                            "rejected": ingested.rejected}

    scene: Scene
    if ingested.known_poses is not None:
        scene = ingested.known_poses
        report["sfm"] = {"skipped": True, "reason": f"known poses ({ingested.kind})"}
    else:
        from worker import sfm as sfm_mod

        with _Stage("sfm", ctx, report):
            scene = _run_or_reuse_sfm(sfm_mod, ingested, req, ctx)
            report["sfm"] = json.loads((out / "sfm" / "report.json").read_text()) \
                if (out / "sfm" / "report.json").exists() else {}
    return scene


def _assign_eval_split(scene: Scene, req: ReconstructRequest, report: dict[str, Any]) -> None:
    """Resolve the "auto" split (the dataset's test split, else none for sfm and every-8th otherwise) and
    mark the held-out views."""
    split = req.eval_split
    if split == "auto":
        has_test = any(c.split == "test" for c in scene.cameras)
        split = "test" if has_test else ("none" if req.method == "sfm" else "every-8th")
    from worker.sfm import assign_split

    assign_split(scene, split)
    report["eval_split"] = split


def _train(scene: Scene, req: ReconstructRequest, ctx: StageContext, report: dict[str, Any]) -> None:
    """Train the request's method, at 1/downscale of the cameras' size, and record its metrics."""
    from worker.methods import get_method

    method = get_method(req.method)
    options = dict(req.options)
    factor = float(options.pop("downscale", 1.0) or 1.0)
    if factor > 1.0:
        # One place for every method: train and evaluate on cameras (and images) at 1/factor size.
        scene.cameras = [c.scaled(1.0 / factor) for c in scene.cameras]
        report["downscale"] = factor
    with _Stage("train", ctx, report):
        metrics = method.train(scene, req.out_dir, req.preset, options, ctx)
    report["metrics"] = {k: v for k, v in metrics.items() if k not in ("views", "curve")}


class _Stage:
    def __init__(self, name: str, ctx: StageContext, report: dict):
        self.name, self.ctx, self.report = name, ctx, report

    def __enter__(self):
        self.t0 = time.perf_counter()
        self.ctx.begin(self.name)
        self.ctx.check_cancel()
        return self

    def __exit__(self, exc_type, exc, tb):
        self.report["stages"].append({"name": self.name, "seconds": time.perf_counter() - self.t0,
                                      "ok": exc_type is None, "peak_rss_bytes": peak_rss_bytes()})
        return False


def _pick(options: dict[str, Any], cls: type) -> dict[str, Any]:
    names = getattr(cls, "__dataclass_fields__", {})
    return {k: v for k, v in options.items() if k in names}


def _run_or_reuse_sfm(sfm_mod, ingested, req: ReconstructRequest, ctx: StageContext) -> Scene:
    out_sfm = req.out_dir / "sfm"
    cfg_kwargs = _pick(req.options, sfm_mod.SfmConfig)
    preset = req.options.get("sfm_preset")
    base = sfm_mod.PRESETS.get(preset) if preset else None
    config = sfm_mod.SfmConfig(**{**(base.__dict__ if base else {}), **cfg_kwargs})
    key = _sfm_key(ingested, config)
    cached = req.sfm_cache / key if req.sfm_cache else None
    if (out_sfm / "scene" / "cameras.json").exists():
        return Scene.load(out_sfm / "scene")
    if cached is not None and (cached / "scene" / "cameras.json").exists():
        shutil.copytree(cached, out_sfm, dirs_exist_ok=True)
        ctx.emit("log", {"message": f"reused the scene's SfM ({key})"})
        return Scene.load(out_sfm / "scene")
    scene = sfm_mod.run_sfm(ingested, out_sfm, config, ctx)
    scene.save(out_sfm / "scene")
    if cached is not None:
        tmp = cached.with_name(cached.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(out_sfm, tmp)
        if not cached.exists():
            tmp.rename(cached)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    return scene


def _sfm_key(ingested, config) -> str:
    import hashlib

    h = hashlib.sha256()
    for im in sorted(ingested.images, key=lambda i: i.name):
        h.update(f"{im.name}:{im.sha256};".encode())
    h.update(repr(sorted(config.__dict__.items())).encode())
    return h.hexdigest()[:16]


def cameras_document(scene: Scene) -> dict[str, Any]:
    """The cameras.json export: every camera in the input's frame (OpenCV axes), plus `to_input` so a viewer
    can map poses back to the normalised frame the render stream takes (normalised = inv(to_input) · input,
    rotation columns renormalised)."""
    T = np.asarray(scene.to_input, np.float64)
    cams = []
    for c in scene.cameras:
        m = T @ c.c2w_np
        m[:3, :3] /= np.linalg.norm(m[:3, :3], axis=0, keepdims=True)
        cams.append({"name": c.name, "split": c.split, "width": c.width, "height": c.height, "fx": c.fx,
                     "fy": c.fy, "cx": c.cx, "cy": c.cy, "c2w": m.tolist(), "axes": "opencv"})
    return {"frame": "input", "to_input": T.tolist(), "background": scene.background, "bounded": scene.bounded,
            "radius": float(scene.radius), "source": scene.source, "cameras": cams}


def export_scene(scene: Scene, exports: Path) -> None:
    """cameras.json (normalised frame + to_input), points.ply (input frame), sparse.zip when SfM ran.
    Expects scene.save(exports.parent / "scene") to have run."""
    import trimesh

    exports.mkdir(parents=True, exist_ok=True)
    write_json(exports / "cameras.json", cameras_document(scene))
    if len(scene.points):
        T = np.asarray(scene.to_input)
        pts = scene.points @ T[:3, :3].T + T[:3, 3]
        cols = np.concatenate([scene.colors, np.full((len(scene.colors), 1), 255, np.uint8)], 1)
        trimesh.PointCloud(pts, colors=cols).export(exports / "points.ply")
    sparse = exports.parent / "sfm" / "sparse" / "0"
    if sparse.is_dir():
        with zipfile.ZipFile(exports / "sparse.zip", "w", zipfile.ZIP_DEFLATED) as z:
            for f in sorted(sparse.iterdir()):
                z.write(f, f"sparse/0/{f.name}")
