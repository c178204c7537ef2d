"""Structure-from-Motion with pycolmap 4: features -> matching (chosen by input) -> mapping (global GLOMAP by
default, incremental as fallback) -> undistortion to PINHOLE -> a normalised Scene.

    run_sfm(ingested, out_dir, config, ctx) -> Scene      writes out_dir/sparse/0, out_dir/images, report.json
    assign_split(scene, eval_split)                        "every-8th" | "none" | "test"
"""

from __future__ import annotations

import shutil
import threading
import time

# Load the system libz before pycolmap: pycolmap's extension carries its own zlib symbols, and a libz.so.1
# first loaded as *its* dependency binds deflateInit2_ to them, so every later PNG write (cv2, Pillow)
# aborts in deflateEnd ("free(): invalid pointer"). Python's zlib module loads libz.so.1 cleanly first.
import zlib  # noqa: F401  (see above)
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from worker.context import StageContext, free_cores, write_json
from worker.errors import Canceled, PipelineError, Warning_
from worker.options import option
from worker.scene import Scene


@dataclass
class SfmConfig:
    feature_max_size: int = option(1600, "long side (px) features are extracted at (0: the working copy's size)",
                                   offered=False)
    # matching cost grows with its square; 4096 suffices on every shared set
    max_features: int = option(4096, "most SIFT features extracted per image", offered=False)
    # "auto": -1 (upsampled: the many small features GLOMAP's tracks need; with 0, lund's ~2000 keypoints per
    # image gave no reconstruction) up to 1600 px long side, else 0
    first_octave: str = option("auto", "SIFT first octave: auto, -1 (upsampled) or 0", offered=False)
    peak_threshold: float = option(0.0066667, "SIFT contrast threshold (COLMAP's default 0.02/3)", offered=False)
    # "yes": extract on contrast-equalised (CLAHE) copies with a 4x lower SIFT threshold; "auto": when
    # pre-flight finds the set textureless (median FAST corners < 300). Not the default: on dino it gives more
    # keypoints but no better registration, at 20x the matching time.
    low_texture: str = option("no", "extract on contrast-equalised copies: no, yes or auto (textureless sets)",
                              offered=False)
    camera_model: str = option("SIMPLE_RADIAL", "COLMAP camera model (one camera per device + resolution + focal)",
                               offered=False)
    refine_principal_point: str = option(
        "auto", "refine the principal point: auto (when >= 10 images share a camera, kept only when it lowers "
        "the reprojection error measurably and stays plausible), yes or no", offered=False)
    pp_significance: float = option(0.001, "p-value of the likelihood-ratio test a refined principal point must "
                                    "pass to be kept (auto)", offered=False)
    pp_max_offset: float = option(0.1, "farthest a refined principal point may lie from the image centre, as a "
                                  "fraction of the width / height (auto)", offered=False)
    focal_prior_tolerance: float = option(0.2, "relative distance from the EXIF focal prior beyond which refined "
                                          "intrinsics are implausible (auto)", offered=False)
    matcher: str = option("auto", "pair selection: auto, exhaustive, sequential or retrieval", offered=False)
    exhaustive_max_images: int = option(250, "above this many images, a retrieval shortlist instead of all pairs",
                                        offered=False)
    sequential_overlap: int = option(12, "neighbours each image is matched with (sequential matcher)",
                                     offered=False)
    retrieval_neighbors: int = option(30, "shortlist size per image (retrieval matcher)", offered=False)
    guided_matching: bool = option(False, "re-match each pair guided by its two-view geometry", offered=False)
    mapper: str = option("global", "mapper: global (GLOMAP) or incremental", offered=False)
    fallback: bool = option(True, "try the other mapper when registration is under fallback_ratio",
                            offered=False)
    fallback_ratio: float = option(0.95, "registered fraction under which the other mapper is tried",
                                   offered=False)
    warn_ratio: float = option(0.8, "registered fraction under which SFM_LOW_REGISTRATION warns", offered=False)
    fail_ratio: float = option(0.4, "registered fraction under which SFM_LOW_REGISTRATION fails", offered=False)
    min_model_size: int = option(3, "fewest registered images a model may have", offered=False)
    seed: int = option(0, "random seed", offered=False)
    threads: int = option(0, "threads (0: the context's threads, or the free cores)", offered=False)
    undistort: bool = option(True, "undistort the images to PINHOLE cameras for training", offered=False)
    # default off: background texture helps SfM; masks still travel to the Scene, undistorted, for training
    use_masks: bool = option(False, "restrict features to the masks", offered=False)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


PRESETS: dict[str, SfmConfig] = {
    "preview": SfmConfig(feature_max_size=1024, max_features=2048, fallback=False),
    "balanced": SfmConfig(),
    "quality": SfmConfig(feature_max_size=2400, max_features=8192, first_octave="-1", guided_matching=True),
}
PRESETS["auto"] = PRESETS["balanced"]
PRESETS["default"] = PRESETS["balanced"]


def assign_split(scene: Scene, eval_split: str) -> None:
    """Mark held-out views: "every-8th" (of the name-sorted cameras, index % 8 == 0), "none" (all train),
    "test" (keep the known split; a scene without one gets every-8th)."""
    if eval_split == "none":
        for c in scene.cameras:
            c.split = "train"
    elif eval_split == "every-8th":
        for i, c in enumerate(sorted(scene.cameras, key=lambda c: c.name)):
            c.split = "test" if i % 8 == 0 else "train"
    elif eval_split == "test":
        if not scene.test:
            assign_split(scene, "every-8th")
    else:
        raise ValueError(f"unknown eval split {eval_split!r}")


# --------------------------------------------------------------------------------------------- helpers

class _Canceller:
    """A pycolmap CancellationToken that a watcher thread trips when the job is canceled."""

    def __init__(self, ctx: StageContext):
        import pycolmap

        self.ctx = ctx
        self.token = pycolmap.CancellationToken()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)

    def _watch(self) -> None:
        while not self._stop.wait(0.5):
            if self.ctx.canceled():
                self.token.cancel()
                return

    def __enter__(self):
        self._thread.start()
        return self.token

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        if self.token.is_cancelled:
            raise Canceled()


def _quiet_logs() -> None:
    import pycolmap

    try:
        pycolmap.logging.minloglevel = 1  # warnings and errors only
        pycolmap.logging.logtostderr = True
    except Exception:  # noqa: BLE001
        pass


def remove_database(db: Path) -> None:
    """A COLMAP database and its SQLite journal files."""
    for p in (db, Path(str(db) + "-wal"), Path(str(db) + "-shm")):
        p.unlink(missing_ok=True)


def _threads(config: SfmConfig, ctx: StageContext) -> int:
    if config.threads > 0:
        return config.threads
    return max(1, ctx.threads if ctx.threads and ctx.threads > 1 else free_cores())


def _camera_params(model: str, w: int, h: int, f: float) -> str:
    cx, cy = w / 2.0, h / 2.0
    if model == "SIMPLE_PINHOLE":
        return f"{f},{cx},{cy}"
    if model == "PINHOLE":
        return f"{f},{f},{cx},{cy}"
    if model == "SIMPLE_RADIAL":
        return f"{f},{cx},{cy},0"
    if model == "RADIAL":
        return f"{f},{cx},{cy},0,0"
    if model == "OPENCV":
        return f"{f},{f},{cx},{cy},0,0,0,0"
    raise PipelineError("CAMERA_MODEL_UNSUPPORTED", f"camera model {model} is not supported for SfM")


# ------------------------------------------------------------------------------------------------ stages

def _is_low_texture(ingested, config: SfmConfig) -> bool:
    if config.low_texture in ("yes", "no"):
        return config.low_texture == "yes"
    import numpy as np

    feats = [im.stats.get("features") for im in ingested.images if im.stats.get("features") is not None]
    return bool(feats) and float(np.median(feats)) < 300


def _enhanced_copies(ingested, image_root: Path, dst_root: Path, threads: int) -> None:
    """Contrast-equalised (CLAHE on luminance) copies for feature extraction only."""
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    clahe_args = {"clipLimit": 3.0, "tileGridSize": (8, 8)}

    def one(im) -> None:
        img = cv2.imread(str(im.path), cv2.IMREAD_COLOR)
        lab = cv2.cvtColor(img, cv2.COLOR_BGR2LAB)
        lab[..., 0] = cv2.createCLAHE(**clahe_args).apply(lab[..., 0])
        out = dst_root / im.path.relative_to(image_root)
        out.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out), cv2.cvtColor(lab, cv2.COLOR_LAB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])

    if dst_root.exists():
        shutil.rmtree(dst_root)
    dst_root.mkdir(parents=True)
    with ThreadPoolExecutor(max(1, threads)) as pool:
        list(pool.map(one, ingested.images))


def extract(db: Path, image_root: Path, ingested, config: SfmConfig, ctx: StageContext, threads: int) -> dict:
    import numpy as np
    import pycolmap

    low = _is_low_texture(ingested, config)
    info: dict[str, Any] = {"cameras": [], "low_texture": low}
    src_root = image_root
    if low:
        src_root = Path(db).parent / "extract_images"
        _enhanced_copies(ingested, image_root, src_root, threads)

    groups: dict[str, list] = {}
    for im in ingested.images:
        groups.setdefault(im.camera_key, []).append(im)
    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = threads
    opts.use_gpu = False
    long_side = max(max(im.width, im.height) for im in ingested.images)
    opts.max_image_size = config.feature_max_size if config.feature_max_size > 0 else long_side
    opts.sift.max_num_features = config.max_features
    opts.sift.peak_threshold = config.peak_threshold / (4.0 if low else 1.0)
    work_side = min(long_side, opts.max_image_size) if opts.max_image_size > 0 else long_side
    opts.sift.first_octave = (-1 if work_side <= 1600 else 0) if config.first_octave == "auto" \
        else int(config.first_octave)
    info["first_octave"] = opts.sift.first_octave
    info["peak_threshold"] = opts.sift.peak_threshold
    pycolmap.Database.open(str(db)).close()  # import_images needs the file
    done = 0
    for key, ims in groups.items():
        ctx.check_cancel()
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = config.camera_model
        w, h = ims[0].width, ims[0].height
        priors = [im.focal_prior_px for im in ims if im.focal_prior_px]
        if priors:
            reader.camera_params = _camera_params(config.camera_model, w, h, float(np.median(priors)))
        masks = [im for im in ims if im.mask_path is not None]
        if masks and config.use_masks:
            reader.mask_path = str(masks[0].mask_path.parent)
        names = sorted(str(im.path.relative_to(image_root)) for im in ims)
        # Image ids in name order: the extractor's writer thread otherwise numbers images in the order their
        # SIFT finishes, which varies run to run with threads > 1, and the two-view RANSAC (which image is
        # first in a pair) and the global mapper depend on the ids. Pre-registering costs ~0.1 s on temple.
        pycolmap.import_images(str(db), str(src_root), camera_mode=pycolmap.CameraMode.SINGLE,
                               image_names=names, options=reader)
        with _Canceller(ctx) as token:
            pycolmap.extract_features(str(db), str(src_root), image_names=names,
                                      camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                      extraction_options=opts, device=pycolmap.Device.cpu, cancellation_token=token)
        done += len(ims)
        info["cameras"].append({"key": key, "images": len(ims), "size": [w, h],
                                "focal_prior_px": float(np.median(priors)) if priors else None})
        ctx.progress(0.05 + 0.25 * done / len(ingested.images), f"features: {done}/{len(ingested.images)} images")
    if low:
        shutil.rmtree(src_root, ignore_errors=True)
    dbh = pycolmap.Database.open(str(db))
    try:
        kp = [dbh.num_keypoints_for_image(im.image_id) for im in dbh.read_all_images()]
    finally:
        dbh.close()
    info["keypoints_median"] = int(np.median(kp)) if kp else 0
    return info


def match(db: Path, ingested, config: SfmConfig, ctx: StageContext, threads: int) -> dict:
    import pycolmap

    n = len(ingested.images)
    kind = config.matcher
    if kind == "auto":
        if ingested.kind == "video":
            kind = "sequential"
        elif n <= config.exhaustive_max_images:
            kind = "exhaustive"
        else:
            kind = "retrieval"
    mopts = pycolmap.FeatureMatchingOptions()
    mopts.num_threads = threads
    mopts.use_gpu = False
    mopts.guided_matching = config.guided_matching
    vopts = pycolmap.TwoViewGeometryOptions()
    vopts.ransac.random_seed = config.seed
    info: dict[str, Any] = {"matcher": kind}
    ctx.progress(0.32, f"matching ({kind})")
    with _Canceller(ctx) as token:
        if kind == "exhaustive":
            pycolmap.match_exhaustive(str(db), matching_options=mopts, verification_options=vopts,
                                      device=pycolmap.Device.cpu, cancellation_token=token)
        elif kind == "sequential":
            popts = pycolmap.SequentialPairingOptions()
            popts.overlap = config.sequential_overlap
            popts.quadratic_overlap = True
            popts.num_threads = threads
            pycolmap.match_sequential(str(db), matching_options=mopts, pairing_options=popts,
                                      verification_options=vopts, device=pycolmap.Device.cpu,
                                      cancellation_token=token)
            # loop closure without a vocabulary tree: retrieval pairs between distant frames
            from worker.sfm.retrieval import write_pairs

            pairs = Path(db).parent / "pairs_loop.txt"
            npairs = write_pairs(db, pairs, config.retrieval_neighbors // 3 or 5,
                                 min_index_gap=config.sequential_overlap)
            info["loop_pairs"] = npairs
            if npairs:
                iopts = pycolmap.ImportedPairingOptions()
                iopts.match_list_path = str(pairs)
                pycolmap.match_image_pairs(str(db), matching_options=mopts, pairing_options=iopts,
                                           verification_options=vopts, device=pycolmap.Device.cpu,
                                           cancellation_token=token)
        elif kind == "retrieval":
            from worker.sfm.retrieval import write_pairs

            pairs = Path(db).parent / "pairs_retrieval.txt"
            info["pairs"] = write_pairs(db, pairs, config.retrieval_neighbors)
            iopts = pycolmap.ImportedPairingOptions()
            iopts.match_list_path = str(pairs)
            pycolmap.match_image_pairs(str(db), matching_options=mopts, pairing_options=iopts,
                                       verification_options=vopts, device=pycolmap.Device.cpu,
                                       cancellation_token=token)
        else:
            raise ValueError(f"unknown matcher {kind!r}")
    dbh = pycolmap.Database.open(str(db))
    try:
        info["verified_pairs"] = int(dbh.num_verified_image_pairs())
        info["matched_pairs"] = int(dbh.num_matched_image_pairs())
    finally:
        dbh.close()
    return info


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


def _require_reconstruction(best, n: int, report: dict[str, Any]) -> None:
    """Fail with SFM_NO_RECONSTRUCTION when no model with at least two registered images was made."""
    if best is None or best.num_reg_images() < 2:
        raise PipelineError("SFM_NO_RECONSTRUCTION", f"No reconstruction could be made from the {n} images: "
                            f"{report['matching'].get('verified_pairs', 0)} image pairs matched.",
                            details={"verified_pairs": report["matching"].get("verified_pairs", 0),
                                     "total": n})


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


def _better(a, b) -> bool:
    if a.num_reg_images() != b.num_reg_images():
        return a.num_reg_images() > b.num_reg_images()
    return a.compute_mean_reprojection_error() < b.compute_mean_reprojection_error()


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


def config_from(preset: str | None = None, **overrides: Any) -> SfmConfig:
    base = PRESETS.get(preset or "balanced", PRESETS["balanced"])
    return replace(base, **{k: v for k, v in overrides.items() if v is not None})


__all__ = ["PRESETS", "SfmConfig", "assign_split", "config_from", "run_sfm", "field"]
