"""Structure-from-Motion with pycolmap 4: features -> matching (chosen by input) -> mapping (global GLOMAP by
default, incremental as fallback) -> undistortion to PINHOLE -> a normalised Scene.

    run_sfm(ingested, out_dir, config, ctx) -> Scene      writes out_dir/sparse/0, out_dir/images, report.json
    assign_split(scene, eval_split)                        "every-8th" | "none" | "test"
"""

from __future__ import annotations

import shutil
import time

# Load the system libz before pycolmap: pycolmap's extension carries its own zlib symbols, and a libz.so.1
# first loaded as *its* dependency binds deflateInit2_ to them, so every later PNG write (cv2, Pillow)
# aborts in deflateEnd ("free(): invalid pointer"). Python's zlib module loads libz.so.1 cleanly first.
import zlib  # noqa: F401  (see above)
from collections.abc import Callable
from dataclasses import field
from pathlib import Path
from typing import Any

from worker.context import StageContext, write_json
from worker.errors import Canceled, PipelineError, Warning_
from worker.scene import Scene
from worker.sfm.config import PRESETS, SfmConfig, assign_split, config_from
from worker.sfm.features import _quiet_logs, _threads, extract, match, remove_database
from worker.sfm.mapping import (
    _map_best,
    _refine_pp,
    _settle_intrinsics,
    repeatability,
)
from worker.sfm.static_background import check_static_background

# --------------------------------------------------------------------------------------------- helpers


# ------------------------------------------------------------------------------------------------ stages


def run_sfm(ingested, out_dir: Path, config: SfmConfig, ctx: StageContext) -> Scene:
    import pycolmap

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _quiet_logs()
    pycolmap.set_random_seed(config.seed)
    threads = _threads(config, ctx)
    timings: dict[str, float] = {}
    n = len(ingested.images)
    report: dict[str, Any] = {"total": n, "registered": 0, "seed": config.seed, "options": config.to_dict(),
                              "threads": threads, "pycolmap": pycolmap.__version__, "timings": timings,
                              "input_kind": ingested.kind}
    if ingested.known_poses is not None:
        return _known_poses(ingested, out_dir, report, ctx)
    if n < 2:
        raise PipelineError("TOO_FEW_IMAGES", f"{n} image(s) cannot be reconstructed.", details={"images": n})
    roots = {im.path.parent for im in ingested.images}
    image_root = roots.pop() if len(roots) == 1 else Path(_common_parent([im.path for im in ingested.images]))
    db = out_dir / "database.db"
    remove_database(db)
    names = {str(im.path.relative_to(image_root)): im.name for im in ingested.images}

    cpu: dict[str, float] = {}
    report["cpu_seconds"] = cpu
    stage = _stage_timer(timings, cpu)
    try:
        ctx.progress(0.02, "extracting features")
        report["features"] = stage("features", lambda: extract(db, image_root, ingested, config, ctx, threads))
        ctx.check_cancel()
        report["matching"] = stage("matching", lambda: match(db, ingested, config, ctx, threads))
        report["matcher"] = report["matching"]["matcher"]
        report["static_background"] = check_static_background(
            str(db), any(im.mask_path is not None for im in ingested.images), config.use_masks)
        ctx.check_cancel()
        refine_pp = _refine_pp(config, ingested)
        best, best_recs, attempts = _map_best(db, image_root, out_dir, config, ctx, threads, refine_pp, n,
                                              report, stage)
        report["mapping"] = attempts
        _require_reconstruction(best, n, report)
        best = stage("intrinsics", lambda: _settle_intrinsics(best, image_root, ingested, config, ctx, threads,
                                                              refine_pp, report))
        report["repeatability"] = repeatability(config, threads, report.get("mapper"))
        reg_names, warnings = _check_registration(best, best_recs, names, n, config, out_dir, report)
        if config.consistency_check:
            stage("consistency", lambda: _check_consistency(best, db, config, report, ctx))
        ctx.progress(0.85, "undistorting")
        scene = stage("undistort", lambda: _undistort_to_scene(best, out_dir / "sparse" / "0", image_root,
                                                               out_dir, names, ingested, ctx, threads))
        _finish_report(scene, best, warnings, timings, cpu, out_dir, report, ctx)
        ctx.progress(1.0, f"registered {len(reg_names)}/{n}")
        return scene
    except PipelineError as e:
        cpu["total"] = round(sum(v for k, v in cpu.items() if k != "total"), 3)
        report["error"] = e.to_dict()
        write_json(out_dir / "report.json", report)
        raise
    except Canceled:
        report["error"] = {"code": "CANCELED", "message": "canceled"}
        write_json(out_dir / "report.json", report)
        raise


def _stage_timer(timings: dict[str, float], cpu: dict[str, float]) -> Callable[[str, Callable[[], Any]], Any]:
    """A `stage(name, fn)` runner that records each stage's wall and CPU seconds into timings and cpu."""

    def stage(name: str, fn: Callable[[], Any]) -> Any:
        import resource

        t0 = time.perf_counter()
        c0 = time.process_time() + resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime
        try:
            return fn()
        finally:
            timings[name] = round(time.perf_counter() - t0, 3)
            # CPU seconds (all threads, and the mapping child): comparable across machine load
            cpu[name] = round(time.process_time() + resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime - c0, 3)

    return stage


def _require_reconstruction(best, n: int, report: dict[str, Any]) -> None:
    """Fail with SFM_NO_RECONSTRUCTION when no model with at least two registered images was made."""
    if best is None or best.num_reg_images() < 2:
        raise PipelineError("SFM_NO_RECONSTRUCTION", f"No reconstruction could be made from the {n} images: "
                            f"{report['matching'].get('verified_pairs', 0)} image pairs matched.",
                            details={"verified_pairs": report["matching"].get("verified_pairs", 0),
                                     "total": n})


def _check_consistency(best, db: Path, config: SfmConfig, report: dict[str, Any], ctx: StageContext) -> None:
    """SFM_INCONSISTENT, rather than training on them, when the cameras disagree with the image pairs'
    two-view geometries or sit inside the points (worker.sfm.consistency); the record in report.json."""
    from worker.sfm.consistency import check, require_consistent

    ctx.progress(0.83, "checking the model against its image pairs")
    report["consistency"] = check(best, db, config)
    require_consistent(report["consistency"])


def _check_registration(best, best_recs: list, names: dict[str, str], n: int, config: SfmConfig,
                        out_dir: Path, report: dict[str, Any]) -> tuple[set[str], list[Warning_]]:
    """Record the best model's registration in the report, write it to sparse/0, and judge it: fail under
    fail_ratio, warn under warn_ratio or when the photos form several groups. Returns (registered names,
    warnings)."""
    reg_names = {best.images[i].name for i in best.reg_image_ids()}
    unregistered = sorted(names[k] for k in names if k not in reg_names)
    ratio = len(reg_names) / n
    report.update(registered=len(reg_names), ratio=round(ratio, 4), unregistered=unregistered,
                  mean_reproj_error=float(best.compute_mean_reprojection_error()),
                  points=int(best.num_points3D()),
                  components=[r.num_reg_images() for r in best_recs])
    sparse0 = out_dir / "sparse" / "0"
    if sparse0.exists():
        shutil.rmtree(sparse0)
    sparse0.mkdir(parents=True)
    best.write_binary(str(sparse0))
    warnings: list[Warning_] = []
    if ratio < config.fail_ratio:
        raise PipelineError("SFM_LOW_REGISTRATION", f"Only {len(reg_names)}/{n} images could be placed "
                            f"({ratio:.0%}).", details={"registered": len(reg_names), "total": n,
                                                        "ratio": ratio, "unregistered": unregistered})
    if ratio < config.warn_ratio:
        warnings.append(Warning_("SFM_LOW_REGISTRATION", f"Only {len(reg_names)}/{n} images could be placed "
                                 f"({ratio:.0%}); the others are left out.",
                                 details={"registered": len(reg_names), "total": n, "ratio": ratio,
                                          "unregistered": unregistered}))
    big = [r.num_reg_images() for r in best_recs if r.num_reg_images() >= config.min_model_size]
    if len(big) > 1:
        warnings.append(Warning_("SFM_MULTIPLE_COMPONENTS", f"The photos form {len(big)} separate groups "
                                 f"(sizes {big}); the largest ({big[0]}) is used.", details={"sizes": big}))
    return reg_names, warnings


def _finish_report(scene: Scene, best, warnings: list[Warning_], timings: dict[str, float],
                   cpu: dict[str, float], out_dir: Path, report: dict[str, Any], ctx: StageContext) -> None:
    """Emit the warnings, complete and write report.json, and drop the mapping scratch folders."""
    report["bounded"] = scene.bounded
    report["cameras"] = [{"camera_id": c.camera_id, "model": c.model_name, "width": c.width,
                          "height": c.height, "params": [float(x) for x in c.params]}
                         for c in best.cameras.values()]
    for w in warnings:
        ctx.warn(w)
    report["warnings"] = [w.to_dict() for w in warnings]
    report["timings"]["total"] = round(sum(v for k, v in timings.items() if k != "total"), 3)
    cpu["total"] = round(sum(v for k, v in cpu.items() if k != "total"), 3)
    write_json(out_dir / "report.json", report)
    shutil.rmtree(out_dir / "mapping", ignore_errors=True)


def _known_poses(ingested, out_dir: Path, report: dict[str, Any], ctx: StageContext) -> Scene:
    """Known poses (transforms / COLMAP input): SfM is skipped; sparse/0 still holds a COLMAP model of them
    (in the input's frame) so that every job's output has the same layout."""
    from worker.sfm.model import scene_to_reconstruction

    scene = ingested.known_poses
    sparse0 = out_dir / "sparse" / "0"
    shutil.rmtree(sparse0, ignore_errors=True)
    sparse0.mkdir(parents=True)
    scene_to_reconstruction(scene).write_binary(str(sparse0))
    report.update(skipped=True, reason=f"known poses ({ingested.kind})", registered=len(scene.cameras),
                  total=len(scene.cameras), ratio=1.0, unregistered=[], components=[len(scene.cameras)],
                  matcher=None, mapper=None, mean_reproj_error=None, points=int(len(scene.points)))
    write_json(out_dir / "report.json", report)
    ctx.progress(1.0, f"known poses: {len(scene.cameras)} cameras, SfM skipped")
    return scene


def _common_parent(paths: list[Path]) -> Path:
    import os

    return Path(os.path.commonpath([str(p.parent) for p in paths]))


def _undistort_to_scene(rec, sparse0: Path, image_root: Path, out_dir: Path, names: dict[str, str], ingested,
                        ctx: StageContext, threads: int) -> Scene:
    """Undistort the registered images to PINHOLE (cv2.remap over maps from pycolmap's camera models, the
    undistorted camera from pycolmap.undistort_camera) into out_dir/images, masks into out_dir/masks."""
    from worker.sfm.model import (
        check_camera_models,
        orient_and_normalise,
        rec_to_scene,
        undistort_reconstruction,
    )

    check_camera_models(rec)
    img_out = out_dir / "images"
    mask_out = out_dir / "masks"
    for d in (img_out, mask_out):
        if d.exists():
            shutil.rmtree(d)
    by_rel = {str(im.path.relative_to(image_root)): im for im in ingested.images}

    def on_done(k: int, n: int) -> None:
        ctx.check_cancel()
        if k % 10 == 0 or k == n:
            ctx.progress(0.85 + 0.1 * k / n, f"undistorting {k}/{n}")

    cams, paths, masks = undistort_reconstruction(
        rec, {k: v.path for k, v in by_rel.items()}, img_out, threads,
        masks={k: v.mask_path for k, v in by_rel.items() if v.mask_path is not None}, out_masks=mask_out,
        on_done=on_done)
    scene = rec_to_scene(rec, img_out, names, masks=masks, source="sfm", cameras=cams, image_paths=paths)
    return orient_and_normalise(scene)


__all__ = ["PRESETS", "SfmConfig", "assign_split", "config_from", "run_sfm", "field"]
