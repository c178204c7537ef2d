"""Sparse points for a scene whose poses are known (transforms.json, or a COLMAP model without points):
SIFT on the training views, matches between pose neighbours only (no exhaustive pairs: the poses say which
views overlap), then COLMAP's triangulation with every pose held fixed. Gaussians start from these points
instead of random ones in the frustums.

    triangulate_known(scene, work_dir, config, ctx, cache) -> (points [N,3] float32, colours [N,3] uint8, report)

Test views are never used: their pixels must not reach the model before it is evaluated on them.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time

# Load the system libz before pycolmap (see worker/sfm/__init__.py).
import zlib  # noqa: F401  (see above)
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from worker.context import StageContext, write_json
from worker.scene import Camera, Scene


@dataclass
class TriangulateConfig:
    feature_max_size: int = 1024  # long side (px) features are extracted at
    max_features: int = 4096
    neighbors: int = 8  # each view is matched with this many nearest views (position and viewing direction)
    max_views: int = 200  # more training views than this: an even subset is used (cost grows with views)
    min_points: int = 300  # fewer points than this: the result is not used (the caller keeps its random init)
    threads: int = 0  # 0: the context's threads (or the free cores)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


_VERSION = 2  # bump when the triangulation's fixed settings change: cached points are keyed by it


def _key(cams: list[Camera], config: TriangulateConfig) -> str:
    h = hashlib.sha256(f"v{_VERSION}".encode())
    for c in cams:
        p = Path(c.image_path)
        st = p.stat()
        h.update(f"{c.name}:{p}:{st.st_size}:{st.st_mtime_ns}:{c.width}x{c.height}:{c.fx:.4f},{c.fy:.4f},"
                 f"{c.cx:.4f},{c.cy:.4f}:{np.round(c.c2w_np, 6).tobytes().hex()};".encode())
    h.update(json.dumps(config.to_dict(), sort_keys=True).encode())
    return h.hexdigest()[:16]


def _even_subset(cams: list[Camera], n: int) -> list[Camera]:
    if len(cams) <= n:
        return cams
    idx = np.linspace(0, len(cams) - 1, n).round().astype(int)
    return [cams[i] for i in sorted(set(idx.tolist()))]


def neighbor_pairs(cams: list[Camera], k: int) -> list[tuple[int, int]]:
    """Each view with its k nearest views: distance between centres (over the scene's median spacing)
    plus the angle between viewing directions (radians), so that views looking the same way from nearby
    are paired and views back to back are not."""
    c2w = np.stack([c.c2w_np for c in cams])
    centre = c2w[:, :3, 3]
    look = c2w[:, :3, 2]  # OpenCV axes: +z looks forward
    d = np.linalg.norm(centre[:, None] - centre[None], axis=-1)
    spacing = float(np.median(np.sort(d, axis=1)[:, 1])) if len(cams) > 1 else 1.0
    ang = np.arccos(np.clip(look @ look.T, -1.0, 1.0))
    cost = d / max(spacing, 1e-9) * 0.25 + ang * 4.0
    np.fill_diagonal(cost, np.inf)
    pairs: set[tuple[int, int]] = set()
    for i in range(len(cams)):
        for j in np.argsort(cost[i])[: min(k, len(cams) - 1)]:
            if ang[i, j] < np.pi / 2:  # views more than 90° apart share (almost) nothing
                pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def triangulate_known(scene: Scene, work_dir: Path, config: TriangulateConfig, ctx: StageContext,
                      cache: Path | None = None) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Points triangulated from scene.train's known poses, in the scene's (normalised) frame; report["used"]
    says whether there are at least config.min_points. `cache`: a folder shared by the jobs of one scene,
    where the result is kept under a key of the images, cameras and config."""
    cams = _even_subset(sorted(scene.train, key=lambda c: c.name), config.max_views)
    report: dict[str, Any] = {"views": len(cams), "config": config.to_dict()}
    if len(cams) < 2:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), \
            {**report, "points": 0, "used": False, "reason": "fewer than 2 training views"}
    key = _key(cams, config)
    report["key"] = key
    cached = (cache / f"points-{key}.npz") if cache else None
    work_dir = Path(work_dir)
    mine = work_dir / f"points-{key}.npz"  # keyed here too: a work dir kept from other views is not reused
    for f in (mine, cached):
        if f is not None and f.exists():
            z = np.load(f)
            return z["points"], z["colors"], {**json.loads(str(z["report"])), "reused": str(f)}
    t0 = time.perf_counter()
    pts, cols, rep = _triangulate(cams, work_dir, config, ctx)
    report.update(rep)
    report["seconds"] = round(time.perf_counter() - t0, 2)
    report["points"] = len(pts)
    report["used"] = len(pts) >= config.min_points
    if not report["used"]:
        report["reason"] = f"{len(pts)} points triangulated (< {config.min_points})"
    work_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(mine, points=pts, colors=cols, report=json.dumps(report))
    if cached is not None:
        cached.parent.mkdir(parents=True, exist_ok=True)
        tmp = cached.with_suffix(".tmp.npz")
        shutil.copyfile(mine, tmp)
        tmp.replace(cached)
    write_json(work_dir / "report.json", report)
    return pts, cols, report


def _triangulate(cams: list[Camera], work_dir: Path, config: TriangulateConfig, ctx: StageContext):
    from worker.sfm.features import _quiet_logs, _threads, remove_database

    _quiet_logs()
    threads = _threads(config, ctx)  # reads config.threads, as SfmConfig's
    work_dir.mkdir(parents=True, exist_ok=True)
    db = work_dir / "database.db"
    remove_database(db)
    paths = [Path(c.image_path).resolve() for c in cams]
    root = Path(os.path.commonpath([str(p.parent) for p in paths]))
    names = [str(p.relative_to(root)) for p in paths]
    timings: dict[str, float] = {}

    timings["features"] = _extract_pinhole(db, root, cams, paths, names, config, ctx, threads)
    ctx.progress(0.4, "points: matching pose neighbours")

    pairs = neighbor_pairs(cams, config.neighbors)
    timings["matching"] = _match_pairs(db, work_dir, names, pairs, ctx, threads)
    ctx.progress(0.7, "points: triangulating")

    rec, verified = _posed_model(db, cams, names)
    t = time.perf_counter()
    rec = _triangulate_model(rec, db, root, work_dir, ctx, threads)
    timings["triangulation"] = round(time.perf_counter() - t, 2)
    pts, cols, track, err = _model_points(rec)
    remove_database(db)
    shutil.rmtree(work_dir / "sparse", ignore_errors=True)
    return pts, cols, {"pairs": len(pairs), "verified_pairs": verified, "timings": timings,
                       "mean_reproj_error": err, "mean_track_length": float(track.mean()) if len(track) else 0.0}


def _extract_pinhole(db: Path, root: Path, cams: list[Camera], paths: list[Path], names: list[str],
                     config: TriangulateConfig, ctx: StageContext, threads: int) -> float:
    """Extract SIFT features into db with one PINHOLE camera per intrinsics, at the image file's own
    resolution (the scene's cameras may be scaled), so the known intrinsics are kept. Returns the
    extraction's seconds."""
    import pycolmap
    from PIL import Image as PILImage

    from worker.sfm.features import _Canceller

    groups: dict[tuple, list[int]] = {}
    for i, (c, p) in enumerate(zip(cams, paths, strict=True)):
        with PILImage.open(p) as im:
            w, h = im.size
        s = w / c.width
        groups.setdefault((w, h, round(c.fx * s, 4), round(c.fy * (h / c.height), 4), round(c.cx * s, 4),
                           round(c.cy * (h / c.height), 4)), []).append(i)
    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = threads
    opts.use_gpu = False
    opts.max_image_size = config.feature_max_size
    opts.sift.max_num_features = config.max_features
    opts.sift.first_octave = 0
    t = time.perf_counter()
    for (_w, _h, fx, fy, cx, cy), idx in groups.items():
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{fx},{fy},{cx},{cy}"
        with _Canceller(ctx) as token:
            pycolmap.extract_features(str(db), str(root), image_names=[names[i] for i in idx],
                                      camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                      extraction_options=opts, device=pycolmap.Device.cpu, cancellation_token=token)
    return round(time.perf_counter() - t, 2)


def _match_pairs(db: Path, work_dir: Path, names: list[str], pairs: list, ctx: StageContext,
                 threads: int) -> float:
    """Match and verify only the given pose-neighbour pairs (written to work_dir/pairs.txt). Returns the
    matching's seconds."""
    import pycolmap

    from worker.sfm.features import _Canceller

    pairs_file = work_dir / "pairs.txt"
    pairs_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
    mopts = pycolmap.FeatureMatchingOptions()
    mopts.num_threads = threads
    mopts.use_gpu = False
    vopts = pycolmap.TwoViewGeometryOptions()
    vopts.ransac.random_seed = ctx.seed
    iopts = pycolmap.ImportedPairingOptions()
    iopts.match_list_path = str(pairs_file)
    t = time.perf_counter()
    with _Canceller(ctx) as token:
        pycolmap.match_image_pairs(str(db), matching_options=mopts, pairing_options=iopts,
                                   verification_options=vopts, device=pycolmap.Device.cpu, cancellation_token=token)
    return round(time.perf_counter() - t, 2)


def _posed_model(db: Path, cams: list[Camera], names: list[str]):
    """The model the triangulator fills: the database's own cameras, rigs, frames and images (their ids must
    match), with each frame's pose from the known camera. Returns (reconstruction, verified pair count)."""
    import pycolmap

    pose = {n: np.linalg.inv(c.c2w_np)[:3, :4] for n, c in zip(names, cams, strict=True)}
    rec = pycolmap.Reconstruction()
    dbh = pycolmap.Database.open(str(db))
    try:
        for cam in dbh.read_all_cameras():
            rec.add_camera(cam)
        for rig in dbh.read_all_rigs():
            rec.add_rig(rig)
        images = {im.image_id: im for im in dbh.read_all_images()}
        frames = dbh.read_all_frames()
        verified = int(dbh.num_verified_image_pairs())
    finally:
        dbh.close()
    frame_of = {im.frame_id: im for im in images.values()}
    for fr in frames:
        fr.rig_from_world = pycolmap.Rigid3d(pose[frame_of[fr.frame_id].name])
        rec.add_frame(fr)
    for im in images.values():
        rec.add_image(im)
    return rec, verified


def _triangulate_model(rec, db: Path, root: Path, work_dir: Path, ctx: StageContext, threads: int):
    """Triangulate points into the posed model (poses and intrinsics fixed), keeping two-view tracks."""
    import pycolmap

    from worker.sfm.features import _Canceller

    tri_opts = pycolmap.IncrementalPipelineOptions()
    tri_opts.num_threads = threads
    tri_opts.triangulation.ignore_two_view_tracks = False  # an init wants every point the poses support
    with _Canceller(ctx) as token:
        return pycolmap.triangulate_points(rec, str(db), str(root), str(work_dir / "sparse"), clear_points=True,
                                           options=tri_opts, refine_intrinsics=False, cancellation_token=token)


def _model_points(rec):
    """The model's points as arrays: (xyz float32, colours uint8, track lengths, mean reprojection error or
    None when it has no points)."""
    if rec.num_points3D():
        pts = np.array([p.xyz for p in rec.points3D.values()], np.float32)
        cols = np.array([p.color for p in rec.points3D.values()], np.uint8)
        track = np.array([p.track.length() for p in rec.points3D.values()])
        err = float(rec.compute_mean_reprojection_error())
    else:
        pts, cols, track, err = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0), None
    return pts, cols, track, err


__all__ = ["TriangulateConfig", "neighbor_pairs", "triangulate_known"]
