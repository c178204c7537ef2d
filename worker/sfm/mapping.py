"""Mapping: the global or incremental mapper in a child process, the best of the models, the principal
point's decision and what of it repeats."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from worker.context import StageContext
from worker.sfm.config import SfmConfig
from worker.sfm.features import _Canceller


def _refine_pp(config: SfmConfig, ingested) -> bool:
    if config.refine_principal_point == "yes":
        return True
    if config.refine_principal_point == "no":
        return False
    counts: dict[str, int] = {}
    for im in ingested.images:
        counts[im.camera_key] = counts.get(im.camera_key, 0) + 1
    return min(counts.values()) >= 10


def map_sparse(db: Path, image_root: Path, out: Path, mapper: str, config: SfmConfig, ctx: StageContext,
               threads: int, refine_pp: bool) -> list:
    """Reconstructions (largest first) written under out/<k>."""
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    if mapper == "global":
        from worker.sfm.child import run_in_child

        run_in_child("global", {"db": str(db), "images": str(image_root), "out": str(out), "threads": threads,
                                "seed": config.seed, "refine_pp": refine_pp,
                                "min_model_size": config.min_model_size}, ctx)
    else:
        import pycolmap

        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = threads
        opts.random_seed = config.seed
        opts.min_model_size = config.min_model_size
        opts.ba_refine_principal_point = refine_pp
        with _Canceller(ctx) as token:
            pycolmap.incremental_mapping(str(db), str(image_root), str(out), options=opts,
                                         cancellation_token=token)
    import pycolmap

    recs = []
    for sub in sorted(out.iterdir()):
        if sub.is_dir() and (sub / "images.bin").exists():
            recs.append(pycolmap.Reconstruction(str(sub)))
    recs.sort(key=lambda r: (-r.num_reg_images(), r.compute_mean_reprojection_error()))
    return recs


def _settle_intrinsics(rec, image_root: Path, ingested, config: SfmConfig, ctx: StageContext, threads: int,
                       refine_pp: bool, report: dict[str, Any]):
    """Keep a refined principal point only where it measurably helps and is plausible (worker.sfm.intrinsics);
    report which in report["intrinsics"]."""
    from worker.sfm.intrinsics import settle_principal_point

    by_rel = {str(im.path.relative_to(image_root)): im for im in ingested.images}
    priors: dict[int, float | None] = {}
    for iid in rec.reg_image_ids():
        im = rec.images[iid]
        src = by_rel.get(im.name)
        if src is not None and priors.get(int(im.camera_id)) is None:
            priors[int(im.camera_id)] = src.focal_prior_px
    ctx.progress(0.8, "checking the intrinsics")
    with _Canceller(ctx) as token:
        rec, report["intrinsics"] = settle_principal_point(rec, config, priors, refine_pp, threads, token)
    return rec


def repeatability(config: SfmConfig, threads: int, mapper: str | None) -> dict[str, Any]:
    """What a rerun with the same images, options and seed reproduces (measured on temple, 1 and 2 threads)."""
    seeded = config.seed >= 0
    return {
        "seed": config.seed,
        "deterministic": seeded,
        "threads": threads,
        "single_threaded": [],
        "image_ids": "name order: images are registered in the database before the threaded extraction, "
                     "which otherwise numbers them as their SIFT finishes (the run-to-run noise: the two-view "
                     "RANSAC and the global mapper depend on the ids); costs ~0.1 s on temple, where "
                     "single-threaded extraction would have cost 1.1 s (2.4 vs 1.3 s)",
        "features": "bit-identical run to run",
        "matching": ("bit-identical run to run, 1 or 2 threads (two-view RANSAC seeded)" if seeded
                     else "not repeatable: seed < 0 seeds RANSAC from the clock"),
        "mapper": {"used": mapper, "seeded": seeded,
                   "global": "deterministic: bit-identical with 1 thread; with more, Ceres' parallel sums "
                             "change the last bits (poses ~1e-13, intrinsics ~1e-10 relative; ~1e-8 after the "
                             "intrinsics check's bundle adjustments), far under 1e-3 deg",
                   "incremental": "deterministic: bit-identical, 2 threads"},
        "intrinsics_check": "two bundle adjustments from the mapped model: as repeatable as the mapper",
        "measured": "temple, 6 runs at seed 0: the same 16 images, poses within 1e-5 deg after alignment, "
                    "focal and principal point within 1e-5 px, k within 1e-7; 1 thread vs 2: the same",
        "not_repeatable": ["bitwise, with threads > 1 or across machines: Ceres sums in another order (~1e-8); "
                           "a decision that sits on its threshold (an outlier filter, the principal point "
                           "test) could flip",
                           "across pycolmap versions",
                           "runs with seed < 0"],
    }


def _rec_summary(rec) -> dict[str, Any]:
    return {"registered": int(rec.num_reg_images()), "points": int(rec.num_points3D()),
            "mean_reproj_error": float(rec.compute_mean_reprojection_error()),
            "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0}


def _map_best(db: Path, image_root: Path, out_dir: Path, config: SfmConfig, ctx: StageContext, threads: int,
              refine_pp: bool, n: int, report: dict[str, Any], stage: Callable) -> tuple[Any, list, list]:
    """Run the configured mapper, then (with fallback) the other one until enough images register; keep
    the best reconstruction. Returns (best or None, its components, the attempts' summaries)."""
    attempts = []
    mappers = [config.mapper]
    if config.fallback:
        mappers.append("incremental" if config.mapper == "global" else "global")
    best = None
    best_recs: list = []
    for k, mapper in enumerate(mappers):
        ctx.progress(0.5 + 0.15 * k, f"mapping ({mapper})")
        recs = stage(f"mapping_{mapper}", lambda m=mapper: map_sparse(
            db, image_root, out_dir / "mapping" / m, m, config, ctx, threads, refine_pp))
        ctx.check_cancel(force=True)
        comp = [_rec_summary(r) for r in recs]
        attempts.append({"mapper": mapper, "components": comp,
                         "registered": comp[0]["registered"] if comp else 0})
        if recs and (best is None or _better(recs[0], best)):
            best, best_recs = recs[0], recs
            report["mapper"] = mapper
        if best is not None and best.num_reg_images() >= config.fallback_ratio * n:
            break
    return best, best_recs, attempts


def _better(a, b) -> bool:
    if a.num_reg_images() != b.num_reg_images():
        return a.num_reg_images() > b.num_reg_images()
    return a.compute_mean_reprojection_error() < b.compute_mean_reprojection_error()
