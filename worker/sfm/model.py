"""COLMAP reconstruction <-> Scene: PINHOLE cameras, c2w in OpenCV axes, points and colours; the scene
is oriented (mean camera up -> +z), centred and scaled, with `to_input` mapping back to the model's frame."""

from __future__ import annotations

# Load the system libz before pycolmap: pycolmap's extension carries its own zlib symbols, and a libz.so.1
# first loaded as *its* dependency binds deflateInit2_ to them, so every later PNG write (cv2, Pillow)
# aborts in deflateEnd ("free(): invalid pointer"). Python's zlib module loads libz.so.1 cleanly first.
import zlib  # noqa: F401  (see above)
from pathlib import Path

import numpy as np

from worker.errors import PipelineError
from worker.scene import Camera, Scene, axes_focus, normalise

FISHEYE_MODELS = {"SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "OPENCV_FISHEYE", "FOV", "THIN_PRISM_FISHEYE",
                  "RAD_TAN_THIN_PRISM_FISHEYE"}
PINHOLE_MODELS = {"PINHOLE", "SIMPLE_PINHOLE"}


def check_camera_models(rec) -> None:
    for cam in rec.cameras.values():
        name = cam.model_name if hasattr(cam, "model_name") else str(cam.model).split(".")[-1]
        spherical = getattr(cam, "is_spherical", None)
        spherical = spherical() if callable(spherical) else bool(spherical)
        if name in FISHEYE_MODELS or spherical:
            raise PipelineError("CAMERA_MODEL_UNSUPPORTED", f"Camera {cam.camera_id} uses the {name} model; only "
                                "perspective cameras (pinhole with radial/tangential distortion) are supported.",
                                details={"camera_id": cam.camera_id, "model": name})


def needs_undistortion(rec) -> bool:
    return any(c.model_name not in PINHOLE_MODELS for c in rec.cameras.values())


def rec_to_scene(rec, image_dir: Path, names: dict[str, str] | None = None,
                 masks: dict[str, str | None] | None = None, source: str = "sfm",
                 cameras: dict | None = None, image_paths: dict[str, str] | None = None) -> Scene:
    """Scene in the reconstruction's own frame (not yet normalised). `names` maps COLMAP image names to the
    names reported on cameras (default: the COLMAP name). Cameras must be (SIMPLE_)PINHOLE, or be replaced
    by the (undistorted) pycolmap cameras in `cameras` {camera_id: Camera}; `image_paths` overrides
    image_dir / name per image."""
    cams: list[Camera] = []
    for iid in sorted(rec.reg_image_ids(), key=lambda i: rec.images[i].name):
        im = rec.images[iid]
        cam = (cameras or {}).get(im.camera_id) or rec.cameras[im.camera_id]
        p = cam.params
        if cam.model_name == "SIMPLE_PINHOLE":
            fx = fy = float(p[0])
            cx, cy = float(p[1]), float(p[2])
        elif cam.model_name == "PINHOLE":
            fx, fy, cx, cy = (float(x) for x in p[:4])
        else:
            raise PipelineError("CAMERA_MODEL_UNSUPPORTED", f"camera model {cam.model_name} was not undistorted")
        w2c = np.eye(4)
        w2c[:3, :4] = im.cam_from_world().matrix()
        c2w = np.linalg.inv(w2c)
        nm = (names or {}).get(im.name, Path(im.name).name)
        path = (image_paths or {}).get(im.name) or str(Path(image_dir) / im.name)
        cams.append(Camera(nm, path, int(cam.width), int(cam.height), fx, fy, cx, cy,
                           c2w.tolist(), "train", (masks or {}).get(im.name)))
    if rec.num_points3D():
        pts = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64)
        cols = np.array([p.color for p in rec.points3D.values()], dtype=np.uint8)
    else:
        pts, cols = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    return Scene(cameras=cams, points=pts.astype(np.float32), colors=cols, source=source)


def _rot_a_to_b(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -0.999999:
        axis = np.cross(a, [1.0, 0, 0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def is_bounded(scene: Scene) -> bool:
    """An object inside the cameras' ring: optical axes converge on a point that the cameras surround."""
    c2ws = np.stack([c.c2w_np for c in scene.cameras])
    centres, dirs = c2ws[:, :3, 3], c2ws[:, :3, 2]
    if len(centres) < 3:
        return False
    focus = axes_focus(centres, dirs)
    if focus is None:
        return False
    to_f = focus - centres
    dist = np.linalg.norm(to_f, axis=1)
    cosang = np.sum(to_f * dirs, axis=1) / np.maximum(dist, 1e-12)
    spread = np.linalg.norm(centres - centres.mean(0), axis=1).mean()
    # looking at the focus (within ~25°) and spread around it (not a forward-facing capture)
    return bool(np.median(cosang) > np.cos(np.radians(25)) and spread > 0.35 * np.median(dist))


def orient_and_normalise(scene: Scene, bounded: bool | None = None) -> Scene:
    """Rotate so the cameras' mean up (-y in OpenCV axes) is +z, then `normalise`; to_input maps back."""
    if not scene.cameras:
        raise PipelineError("SFM_NO_RECONSTRUCTION", "no registered cameras")
    scene.bounded = is_bounded(scene) if bounded is None else bounded
    ups = np.stack([-c.c2w_np[:3, 1] for c in scene.cameras])
    up = ups.mean(0)
    R = _rot_a_to_b(up, np.array([0.0, 0.0, 1.0])) if np.linalg.norm(up) > 1e-6 else np.eye(3)
    M = np.eye(4)
    M[:3, :3] = R
    for c in scene.cameras:
        c.c2w = (M @ c.c2w_np).tolist()
    if len(scene.points):
        scene.points = (scene.points.astype(np.float64) @ R.T).astype(np.float32)
    base = np.asarray(scene.to_input, dtype=np.float64)
    scene.to_input = np.eye(4)
    normalise(scene)
    # normalised -> rotated (normalise's inverse) -> model frame (inverse rotation) -> whatever was before
    scene.to_input = base @ np.linalg.inv(M) @ scene.to_input
    return scene


def validate_scene(scene: Scene, what: str) -> None:
    """POSES_INVALID unless poses are finite, proper rotations, distinct, and every image is present."""
    if len(scene.cameras) == 0:
        raise PipelineError("POSES_INVALID", f"{what}: no cameras.")
    bad: list[str] = []
    missing: list[str] = []
    for c in scene.cameras:
        m = c.c2w_np
        R = m[:3, :3]
        if (m.shape != (4, 4) or not np.all(np.isfinite(m)) or abs(np.linalg.det(R) - 1) > 1e-3
                or np.abs(R.T @ R - np.eye(3)).max() > 1e-3):
            bad.append(c.name)
        if not all(np.isfinite([c.fx, c.fy, c.cx, c.cy])) or c.fx <= 0 or c.fy <= 0 or c.width <= 0:
            bad.append(c.name)
        if not Path(c.image_path).is_file():
            missing.append(c.name)
    if bad:
        raise PipelineError("POSES_INVALID", f"{what}: {len(bad)} camera(s) have non-finite or non-rigid poses "
                            "or intrinsics.", details={"cameras": sorted(set(bad))[:50]})
    if missing:
        raise PipelineError("POSES_INVALID", f"{what}: {len(missing)} image(s) named in the pose file are missing.",
                            details={"missing": missing[:50]})
    centres = np.stack([c.c2w_np[:3, 3] for c in scene.cameras])
    ext = np.linalg.norm(centres - centres.mean(0), axis=1).max()
    if len(centres) > 1:
        d = np.linalg.norm(centres[:, None] - centres[None], axis=2) + np.eye(len(centres)) * 1e9
        i, j = np.unravel_index(np.argmin(d), d.shape)
        R_i, R_j = scene.cameras[i].c2w_np[:3, :3], scene.cameras[j].c2w_np[:3, :3]
        same_rot = np.abs(R_i - R_j).max() < 1e-6
        if ext <= 1e-9 or (d[i, j] <= 1e-9 * max(ext, 1e-9) and same_rot):
            raise PipelineError("POSES_INVALID", f"{what}: cameras are not distinct "
                                f"({scene.cameras[i].name} and {scene.cameras[j].name} have the same pose).",
                                details={"cameras": [scene.cameras[i].name, scene.cameras[j].name]})


def undistort_maps(cam):
    """(PINHOLE pycolmap camera, map_x, map_y) for cv2.remap from the distorted image of `cam`."""
    import pycolmap

    if cam.model_name in PINHOLE_MODELS:
        return cam, None, None
    und = pycolmap.undistort_camera(pycolmap.UndistortCameraOptions(), cam)
    W, H = int(und.width), int(und.height)
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float64) + 0.5, np.arange(H, dtype=np.float64) + 0.5)
    pix = np.stack([xs.ravel(), ys.ravel()], 1)
    rays = und.cam_from_img(pix)
    rays = np.concatenate([rays, np.ones((len(rays), 1))], 1)
    dist = cam.img_from_cam(rays, check_cheirality=False) - 0.5  # COLMAP pixel centres are at +0.5
    mx = dist[:, 0].reshape(H, W).astype(np.float32)
    my = dist[:, 1].reshape(H, W).astype(np.float32)
    return und, mx, my


def undistort_file(src: Path, dst: Path, mx, my, nearest: bool = False) -> None:
    import cv2

    img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileNotFoundError(str(src))
    if mx is not None:
        img = cv2.remap(img, mx, my, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
    dst.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(dst), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])


def undistort_reconstruction(rec, sources: dict[str, Path], out_images: Path, threads: int = 1,
                             masks: dict[str, Path] | None = None, out_masks: Path | None = None,
                             on_done=None) -> tuple[dict, dict[str, str], dict[str, str]]:
    """Undistort every registered image of `rec` (COLMAP name -> source file in `sources`) to PINHOLE PNGs
    in out_images (named after the source's stem). Returns ({camera_id: PINHOLE camera},
    {COLMAP name: image path}, {COLMAP name: mask path})."""
    from concurrent.futures import ThreadPoolExecutor

    maps = {cid: undistort_maps(cam) for cid, cam in rec.cameras.items()}
    out_images.mkdir(parents=True, exist_ok=True)
    jobs = []
    paths: dict[str, str] = {}
    mpaths: dict[str, str] = {}
    for iid in rec.reg_image_ids():
        im = rec.images[iid]
        src = Path(sources[im.name])
        _, mx, my = maps[im.camera_id]
        flat = Path(im.name.replace("/", "__")).stem
        dst = out_images / (flat + ".png")
        paths[im.name] = str(dst)
        jobs.append((src, dst, mx, my, False))
        if masks and masks.get(im.name) is not None and out_masks is not None:
            mdst = out_masks / (flat + ".png")
            mpaths[im.name] = str(mdst)
            jobs.append((Path(masks[im.name]), mdst, mx, my, True))
    done = 0
    with ThreadPoolExecutor(max(1, threads)) as pool:
        for _ in pool.map(lambda j: undistort_file(*j), jobs):
            done += 1
            if on_done is not None:
                on_done(done, len(jobs))
    return {cid: m[0] for cid, m in maps.items()}, paths, mpaths


def scene_to_reconstruction(scene: Scene, frame: str = "input"):
    """A COLMAP model (PINHOLE cameras, poses, points without tracks) of a Scene, in the input's frame
    ("input", through scene.to_input) or the normalised one. For known-pose inputs, so that sparse/0
    always exists."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    M = np.asarray(scene.to_input, dtype=np.float64) if frame == "input" else np.eye(4)
    s = float(np.cbrt(abs(np.linalg.det(M[:3, :3])))) or 1.0
    keys: dict[tuple, int] = {}
    for iid, c in enumerate(sorted(scene.cameras, key=lambda c: c.name), start=1):
        key = (c.width, c.height, round(c.fx, 6), round(c.fy, 6), round(c.cx, 6), round(c.cy, 6))
        if key not in keys:
            cid = len(keys) + 1
            cam = pycolmap.Camera.create_from_model_name(cid, "PINHOLE", c.fx, c.width, c.height)
            cam.params = [c.fx, c.fy, c.cx, c.cy]
            rec.add_camera_with_trivial_rig(cam)
            keys[key] = cid
        c2w = M @ c.c2w_np
        c2w[:3, :3] /= s
        w2c = np.linalg.inv(c2w)
        im = pycolmap.Image(name=c.name, camera_id=keys[key], image_id=iid)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(w2c[:3, :4]))
    if len(scene.points):
        pts = (M[:3, :3] @ scene.points.astype(np.float64).T).T + M[:3, 3]
        cols = scene.colors if len(scene.colors) == len(pts) else np.full((len(pts), 3), 128, np.uint8)
        for p, col in zip(pts, cols, strict=True):
            rec.add_point3D(p, pycolmap.Track(), np.asarray(col, dtype=np.uint8))
    return rec
