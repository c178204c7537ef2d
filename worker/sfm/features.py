"""Features and matching: SIFT into a COLMAP database, then the matcher the input calls for; the
cancellation watcher and thread count the stages share."""

from __future__ import annotations

import shutil
import threading
from pathlib import Path
from typing import Any

from worker.context import StageContext, free_cores
from worker.errors import Canceled, PipelineError
from worker.sfm.config import SfmConfig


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
