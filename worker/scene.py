"""The scene: posed pinhole cameras, their images, sparse points, and the frame they live in.

This is the hand-off between SfM/ingest and training. Conventions:
- Cameras are PINHOLE (fx, fy, cx, cy in pixels of `width`×`height`) with OpenCV axes
  (x right, y down, z forward). `c2w` is 4×4 camera-to-world in the *normalised* scene frame
  (centred on the region of interest, scaled so the cameras lie at radius ~1-4; `radius` says).
- `to_input` is the 4×4 similarity that maps normalised coordinates back to the input's frame
  (the SfM model's or the pose file's), so exports can be written in the user's frame.
- `split` is "train" or "test" (held-out for evaluation).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np


@dataclass
class Camera:
    name: str  # the source image's file name (renders are saved as Path(name).stem + ".png")
    image_path: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    c2w: list[list[float]]  # 4×4, OpenCV axes, normalised frame
    split: str = "train"
    mask_path: str | None = None
    # OpenCV lens distortion of the image on disk: [k1, k2, p1, p2] or [k1, k2, p1, p2, k3]. Ingest undistorts
    # such images to pinhole ones (worker/ingest/poses.py); the engines only ever see None
    distortion: list[float] | None = None

    @property
    def c2w_np(self) -> np.ndarray:
        return np.asarray(self.c2w, dtype=np.float64)

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    def scaled(self, factor: float) -> Camera:
        """The same camera at `factor` × resolution (factor < 1 downsamples)."""
        w, h = max(1, round(self.width * factor)), max(1, round(self.height * factor))
        sx, sy = w / self.width, h / self.height
        return Camera(self.name, self.image_path, w, h, self.fx * sx, self.fy * sy, self.cx * sx,
                      self.cy * sy, self.c2w, self.split, self.mask_path, self.distortion)


@dataclass
class Scene:
    cameras: list[Camera]
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))  # [N,3] normalised
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))  # [N,3] uint8
    to_input: np.ndarray = field(default_factory=lambda: np.eye(4))  # normalised -> input frame
    background: str | None = None  # "white" | "black" for synthetic RGBA sets, None for real captures
    bounded: bool = True  # an object inside the cameras' ring (False: unbounded outdoor/indoor capture)
    radius: float = 1.0  # scene extent in normalised units (the region to reconstruct)
    source: str = ""  # "sfm", "transforms", "colmap"

    @property
    def train(self) -> list[Camera]:
        return [c for c in self.cameras if c.split == "train"]

    @property
    def test(self) -> list[Camera]:
        return [c for c in self.cameras if c.split == "test"]

    @property
    def val(self) -> list[Camera]:
        """Views held out of training for a method's own rules (hold_out_validation), never test views."""
        return [c for c in self.cameras if c.split == "val"]

    def save(self, directory: Path) -> None:
        """cameras.json + points.npz, readable by `Scene.load`."""
        directory.mkdir(parents=True, exist_ok=True)
        meta = {
            "cameras": [asdict(c) for c in self.cameras],
            "to_input": np.asarray(self.to_input).tolist(),
            "background": self.background,
            "bounded": self.bounded,
            "radius": float(self.radius),
            "source": self.source,
        }
        (directory / "cameras.json").write_text(json.dumps(meta, indent=1))
        np.savez_compressed(directory / "points.npz", points=self.points.astype(np.float32),
                            colors=self.colors.astype(np.uint8))

    @classmethod
    def load(cls, directory: Path) -> Scene:
        meta = json.loads((directory / "cameras.json").read_text())
        pts = np.load(directory / "points.npz") if (directory / "points.npz").exists() else None
        return cls(
            cameras=[Camera(**c) for c in meta["cameras"]],
            points=pts["points"] if pts is not None else np.zeros((0, 3), np.float32),
            colors=pts["colors"] if pts is not None else np.zeros((0, 3), np.uint8),
            to_input=np.asarray(meta["to_input"]),
            background=meta.get("background"),
            bounded=meta.get("bounded", True),
            radius=meta.get("radius", 1.0),
            source=meta.get("source", ""),
        )


def load_image(cam: Camera, background: str | None = None, size: tuple[int, int] | None = None) -> np.ndarray:
    """The camera's image as float32 RGB in [0,1], H×W×3, alpha composited on `background`.

    `size` (w, h) resizes with area averaging (for downscaled training); default is (cam.width, cam.height).
    """
    import cv2

    img = cv2.imread(cam.image_path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileNotFoundError(cam.image_path)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    img = img.astype(np.float32) / scale
    if img.shape[2] == 4:
        rgb, alpha = img[..., 2::-1], img[..., 3:4]
        bg = 1.0 if background == "white" else 0.0
        img = rgb * alpha + bg * (1.0 - alpha)
    else:
        img = img[..., 2::-1]
    w, h = size or (cam.width, cam.height)
    if (img.shape[1], img.shape[0]) != (w, h):
        interp = cv2.INTER_AREA if w < img.shape[1] else cv2.INTER_LINEAR
        img = cv2.resize(img, (w, h), interpolation=interp)
    return np.ascontiguousarray(img, dtype=np.float32)


def load_mask(cam: Camera, size: tuple[int, int] | None = None) -> np.ndarray | None:
    """The camera's mask as float32 H×W×1 in [0,1] (1 = the object): its mask file (white = keep), else the
    image's own alpha channel; None where it has neither. `size` (w, h) resizes as load_image does."""
    import cv2

    src = cam.mask_path or cam.image_path
    m = cv2.imread(src, cv2.IMREAD_UNCHANGED)
    if m is None:
        if cam.mask_path:
            raise FileNotFoundError(cam.mask_path)
        return None
    if cam.mask_path is None:
        if m.ndim != 3 or m.shape[2] != 4:
            return None
        m = m[..., 3]
    elif m.ndim == 3:
        m = m[..., :3].max(axis=2)
    m = m.astype(np.float32) / (65535.0 if m.dtype == np.uint16 else 255.0)
    w, h = size or (cam.width, cam.height)
    if (m.shape[1], m.shape[0]) != (w, h):
        m = cv2.resize(m, (w, h), interpolation=cv2.INTER_AREA if w < m.shape[1] else cv2.INTER_LINEAR)
    return np.ascontiguousarray(m[..., None], dtype=np.float32)


_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # Blender/OpenGL camera axes -> OpenCV


def load_transforms(folder: Path, eval_split: str = "test") -> Scene:
    """A NeRF / Instant-NGP dataset folder (transforms_{train,val,test}.json or transforms.json).

    eval_split: "test" uses the dataset's test split as held-out views; "every-8th" holds out every 8th
    training image; "none" trains on all.
    """
    folder = Path(folder)
    splits: list[tuple[str, dict]] = []
    if (folder / "transforms_train.json").exists():
        splits.append(("train", json.loads((folder / "transforms_train.json").read_text())))
        if eval_split == "test" and (folder / "transforms_test.json").exists():
            splits.append(("test", json.loads((folder / "transforms_test.json").read_text())))
    elif (folder / "transforms.json").exists():
        splits.append(("train", json.loads((folder / "transforms.json").read_text())))
    else:
        raise FileNotFoundError(f"no transforms*.json in {folder}")

    cams: list[Camera] = []
    for split, meta in splits:
        for frame in meta["frames"]:
            rel = frame["file_path"]
            path = (folder / rel).resolve()
            if not path.suffix:
                for ext in (".png", ".jpg", ".jpeg", ".PNG", ".JPG"):
                    if path.with_suffix(ext).exists():
                        path = path.with_suffix(ext)
                        break
            w = int(frame.get("w", meta.get("w", 0)))
            h = int(frame.get("h", meta.get("h", 0)))
            if not w or not h:
                import cv2

                im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
                if im is None:
                    raise FileNotFoundError(str(path))
                h, w = im.shape[:2]
            fl_x = frame.get("fl_x", meta.get("fl_x"))
            fl_y = frame.get("fl_y", meta.get("fl_y"))
            if fl_x is None:
                fl_x = 0.5 * w / np.tan(0.5 * meta["camera_angle_x"])
            if fl_y is None:
                fl_y = (0.5 * h / np.tan(0.5 * meta["camera_angle_y"])) if "camera_angle_y" in meta else fl_x
            # Instant-NGP files may be written for another resolution than the image on disk.
            mw, mh = meta.get("w"), meta.get("h")
            sx = w / mw if mw else 1.0
            sy = h / mh if mh else 1.0
            cx = frame.get("cx", meta.get("cx", (mw or w) / 2)) * sx
            cy = frame.get("cy", meta.get("cy", (mh or h) / 2)) * sy
            c2w = np.asarray(frame["transform_matrix"], dtype=np.float64) @ _GL_TO_CV
            cams.append(Camera(path.name, str(path), w, h, float(fl_x) * sx, float(fl_y) * sy, float(cx),
                               float(cy), c2w.tolist(), split, distortion=lens_distortion(frame, meta)))
    if eval_split == "every-8th":
        for i, c in enumerate(cams):
            c.split = "test" if i % 8 == 0 else "train"
    rgba = _has_alpha(cams[0].image_path)
    scene = Scene(cameras=cams, background="white" if rgba else None, source="transforms")
    return normalise(scene)


def lens_distortion(frame: dict, meta: dict) -> list[float] | None:
    """Instant-NGP's lens terms (a frame's own, else the file's) as OpenCV [k1, k2, p1, p2(, k3)]; None when
    all are zero. Fisheye lenses are refused: CAMERA_MODEL_UNSUPPORTED."""
    from worker.errors import PipelineError

    def get(k: str) -> float:
        return float(frame.get(k, meta.get(k, 0.0)) or 0.0)

    model = str(frame.get("camera_model", meta.get("camera_model", ""))).upper()
    if frame.get("is_fisheye", meta.get("is_fisheye", False)) or "FISHEYE" in model or get("k4"):
        raise PipelineError("CAMERA_MODEL_UNSUPPORTED", "The pose file describes a fisheye lens.")
    d = [get("k1"), get("k2"), get("p1"), get("p2")]
    if get("k3"):
        d.append(get("k3"))
    return d if any(d) else None


def _has_alpha(path: str) -> bool:
    import cv2

    im = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    return im is not None and im.ndim == 3 and im.shape[2] == 4


def axes_focus(centres: np.ndarray, dirs: np.ndarray) -> np.ndarray | None:
    """The least-squares point closest to every optical axis (origin `centres`, unit `dirs`); None when the
    axes are parallel."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for o, d in zip(centres, dirs, strict=True):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    try:
        return np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        return None


def normalise(scene: Scene) -> Scene:
    """Centre on the point the cameras look at and scale so cameras sit at mean distance ~ 3 (bounded
    scenes) or the points' robust extent is ~1 (unbounded). Records the inverse in `to_input`."""
    c2ws = np.stack([c.c2w_np for c in scene.cameras])
    centres = c2ws[:, :3, 3]
    dirs = c2ws[:, :3, 2]
    focus = axes_focus(centres, dirs)
    if focus is None:
        focus = centres.mean(0)
    if not np.all(np.isfinite(focus)) or np.linalg.norm(focus - centres.mean(0)) > 10 * np.linalg.norm(
            centres - centres.mean(0), axis=1).mean() + 1e-9:
        focus = centres.mean(0)
    dist = np.linalg.norm(centres - focus, axis=1).mean()
    scale = 3.0 / max(dist, 1e-9)
    T = np.eye(4)
    T[:3, :3] *= scale
    T[:3, 3] = -focus * scale  # input -> normalised
    for c in scene.cameras:
        m = T @ c.c2w_np
        m[:3, :3] /= scale
        c.c2w = m.tolist()
    if len(scene.points):
        scene.points = ((scene.points - focus) * scale).astype(np.float32)
    scene.to_input = np.linalg.inv(T) @ np.asarray(scene.to_input)
    # Bounded objects live within ~1 of the focus when cameras are at ~3.
    scene.radius = 1.5 if scene.bounded else 3.0
    return scene


def hold_out_validation(scene: Scene, max_views: int) -> tuple[Scene, list[str]]:
    """A copy of the scene in which ~10 % of the training views (3 to max_views, evenly spread by name) have
    split "val": not trained on, read by a method's held-out rules (growth, plateau, early stop), never part
    of the test views the final PSNR is measured on. Never more than 15 % of them (a 9-view capture gives
    one, not a third of its views), and under 6 training views: the scene as it is."""
    train = sorted(scene.train, key=lambda c: c.name)
    if len(train) < 6:
        return scene, []
    n = max(1, int(min(max_views, max(3, round(0.1 * len(train))), int(0.15 * len(train)))))
    names = {train[int((i + 0.5) * len(train) / n)].name for i in range(n)}
    cams = [replace(c, split="val") if c.split == "train" and c.name in names else c for c in scene.cameras]
    return replace(scene, cameras=cams), sorted(names)
