"""Known poses: NeRF / Instant-NGP transforms*.json, or a COLMAP sparse model (binary or text). SfM is then
skipped; the poses are validated (finite, distinct, images present), else POSES_INVALID."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from worker.context import StageContext
from worker.errors import PipelineError

MODEL_FILES = ("cameras.bin", "cameras.txt")


def _colmap_model_dir(folder: Path) -> Path | None:
    for cand in (folder, folder / "sparse" / "0", folder / "sparse", folder / "colmap" / "sparse" / "0",
                 folder / "sfm" / "sparse" / "0"):
        if any((cand / f).is_file() for f in MODEL_FILES):
            return cand
    sp = folder / "sparse"
    if sp.is_dir():
        for sub in sorted(sp.iterdir()):
            if any((sub / f).is_file() for f in MODEL_FILES):
                return sub
    return None


def detect_known_poses(path: Path) -> tuple[str, Path] | None:
    """("transforms", folder) | ("colmap", model_dir) | None."""
    path = Path(path)
    if path.is_file():
        if path.suffix.lower() == ".json":
            return "transforms", path
        if path.name in ("cameras.bin", "cameras.txt", "images.bin", "images.txt"):
            return "colmap", path.parent
        return None
    if any(path.glob("transforms*.json")):
        return "transforms", path
    m = _colmap_model_dir(path)
    if m is not None:
        return "colmap", m
    return None


def _image_root(images_root: Path, model_dir: Path, probe: str | None = None) -> Path:
    """Where the COLMAP model's image names resolve: the first of <root>/images, <root>, the model's
    dataset folder's images/ that holds the image `probe`."""
    cands = [images_root / "images", images_root, model_dir.parent.parent / "images", model_dir.parent / "images",
             model_dir.parent.parent.parent / "images"]
    for cand in cands:
        if cand.is_dir() and (probe is None or (cand / probe).is_file()):
            return cand
    return images_root


def ingest_known_poses(poses: Path, images_root: Path, work_dir: Path, config: Any, ctx: StageContext):
    from worker.ingest import IngestedImage, IngestResult

    det = detect_known_poses(poses)
    if det is None:
        raise PipelineError("POSES_INVALID", f"{poses} is neither a transforms*.json file nor a COLMAP model.")
    kind, where = det
    ctx.progress(0.1, f"reading {kind} poses")
    if kind == "transforms":
        scene = _undistort_transforms(_load_transforms(where, config), work_dir, ctx)
    else:
        scene = _load_colmap(where, images_root, work_dir, ctx)
    from worker.sfm.model import validate_scene

    validate_scene(scene, f"{kind} poses in {where}")
    from worker.ingest import imageio

    images = []
    bad = []
    for c in scene.cameras:
        if imageio.sniff_file(Path(c.image_path)) is None:
            bad.append(c.name)
        images.append(IngestedImage(c.name, Path(c.image_path), c.width, c.height, "", f"known|{c.width}x{c.height}",
                                    c.fx, Path(c.mask_path) if c.mask_path else None, source=c.image_path))
    if bad:
        raise PipelineError("POSES_INVALID", f"{len(bad)} image(s) named in the poses are not decodable images.",
                            details={"images": bad[:50]})
    from worker.ingest.preflight import check_count

    warnings = check_count(len(scene.train))
    info = {"input": str(where), "train": len(scene.train), "test": len(scene.test)}
    return IngestResult(kind, images, [], warnings, scene, info)


def _load_transforms(where: Path, config: Any):
    from worker.scene import load_transforms

    folder = where if where.is_dir() else where.parent
    tmp = None
    if where.is_file() and where.name not in ("transforms.json", "transforms_train.json"):
        # a single pose file with another name: read it as transforms.json of its folder
        tmp = folder / "transforms.json"
        if tmp.exists():
            tmp = None
    try:
        if where.is_file():
            meta = json.loads(where.read_text())
            if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
                raise PipelineError("POSES_INVALID", f"{where.name} has no 'frames' list.")
        else:
            for f in sorted(folder.glob("transforms*.json")):
                meta = json.loads(f.read_text())
                if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
                    raise PipelineError("POSES_INVALID", f"{f.name} has no 'frames' list.")
        if tmp is not None:
            shutil.copyfile(where, tmp)
        try:
            return load_transforms(folder, eval_split=config.eval_split if config.eval_split != "none" else "test")
        finally:
            if tmp is not None:
                tmp.unlink(missing_ok=True)
    except PipelineError:
        raise
    except json.JSONDecodeError as e:
        raise PipelineError("POSES_INVALID", f"The pose file is not valid JSON: {e}") from e
    except FileNotFoundError as e:
        raise PipelineError("POSES_INVALID", f"An image named in the pose file is missing: {e}") from e
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise PipelineError("POSES_INVALID", f"The pose file is malformed ({type(e).__name__}: {e}).") from e


def _undistort_transforms(scene, work_dir: Path, ctx: StageContext):
    """Cameras with lens distortion (Instant-NGP's k1, k2, p1, p2, k3) -> pinhole cameras over undistorted
    PNGs in work_dir/undistorted, as for a COLMAP model (pycolmap's undistorted camera, which crops the border
    the lens leaves empty). Fox's lens moves its edge pixels ~4 px: trained as pinhole, no view agreed with
    another there."""
    import pycolmap

    from worker.context import free_cores
    from worker.sfm.model import undistort_file, undistort_maps

    todo = [c for c in scene.cameras if c.distortion]
    if not todo:
        return scene
    ctx.progress(0.3, f"undistorting {len(todo)} images to pinhole")
    out = Path(work_dir) / "undistorted"
    if out.exists():
        shutil.rmtree(out)
    maps: dict[tuple, tuple] = {}
    jobs = []
    used: set[str] = set()
    for c in todo:
        model = "OPENCV" if len(c.distortion) == 4 else "FULL_OPENCV"
        extra = [] if model == "OPENCV" else [0.0, 0.0, 0.0]  # k4..k6 of the rational model
        params = [c.fx, c.fy, c.cx, c.cy, *c.distortion, *extra]
        key = (c.width, c.height, *params)
        if key not in maps:
            maps[key] = undistort_maps(pycolmap.Camera(model=model, width=c.width, height=c.height, params=params))
        und, mx, my = maps[key]
        stem = Path(c.name).stem
        if stem in used:  # frames in different folders may share a file name
            stem = f"{stem}_{len(used)}"
        used.add(stem)
        dst = out / (stem + ".png")
        jobs.append((Path(c.image_path), dst, mx, my, False))
        if c.mask_path:
            mdst = out / "masks" / (stem + ".png")
            jobs.append((Path(c.mask_path), mdst, mx, my, True))
            c.mask_path = str(mdst)
        fx, fy, cx, cy = (float(v) for v in und.params[:4])
        c.width, c.height, c.fx, c.fy, c.cx, c.cy = int(und.width), int(und.height), fx, fy, cx, cy
        c.image_path, c.distortion = str(dst), None
    from concurrent.futures import ThreadPoolExecutor

    try:
        with ThreadPoolExecutor(max(1, max(ctx.threads, free_cores()))) as pool:
            for _ in pool.map(lambda j: undistort_file(*j), jobs):
                ctx.check_cancel()
    except FileNotFoundError as e:
        raise PipelineError("POSES_INVALID", f"An image named in the pose file is missing: {e}") from e
    return scene


def _load_colmap(model_dir: Path, images_root: Path, work_dir: Path, ctx: StageContext):
    import pycolmap

    from worker.sfm.model import (
        check_camera_models,
        needs_undistortion,
        orient_and_normalise,
        rec_to_scene,
        undistort_reconstruction,
    )

    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # noqa: BLE001
        raise PipelineError("POSES_INVALID", f"Cannot read the COLMAP model in {model_dir}: {e}") from e
    if rec.num_reg_images() == 0:
        raise PipelineError("POSES_INVALID", f"The COLMAP model in {model_dir} has no registered images.")
    check_camera_models(rec)
    first = rec.images[rec.reg_image_ids()[0]].name
    img_root = _image_root(Path(images_root), model_dir, first)
    missing = [rec.images[i].name for i in rec.reg_image_ids() if not (img_root / rec.images[i].name).is_file()]
    if missing:
        raise PipelineError("POSES_INVALID", f"{len(missing)} image(s) of the COLMAP model are missing under "
                            f"{img_root}.", details={"missing": missing[:50]})
    names = {rec.images[i].name: rec.images[i].name.replace("/", "__") for i in rec.reg_image_ids()}
    if needs_undistortion(rec):
        ctx.progress(0.3, "undistorting images to PINHOLE")
        out = Path(work_dir) / "undistorted"
        if out.exists():
            shutil.rmtree(out)
        from worker.context import free_cores

        try:
            cams, paths, _ = undistort_reconstruction(
                rec, {n: img_root / n for n in names}, out, threads=max(ctx.threads, free_cores()),
                on_done=lambda k, n: ctx.check_cancel())
        except Exception as e:  # noqa: BLE001
            raise PipelineError("CAMERA_MODEL_UNSUPPORTED", f"Undistortion of the COLMAP model failed: {e}") from e
        scene = rec_to_scene(rec, out, names, source="colmap", cameras=cams, image_paths=paths)
    else:
        scene = rec_to_scene(rec, img_root, names, source="colmap")
    return orient_and_normalise(scene)
