"""The view transform: how a finished job's result is cropped, stood upright and sized for its exports.

Frames. The *input* frame is the one exports are written in by the methods (`Scene.to_input`: the SfM model's
or the pose file's). The *aligned* frame is the input frame after the job's `ViewTransform`:
`aligned = scale · R · input + translation`, right-handed, with **+Z up** (the chosen up maps to +Z) and the
crop box an axis-aligned box in aligned coordinates. Cameras keep OpenCV axes (x right, y down, z forward).

The estimated up (`estimate_up`) is where a job starts before anyone sets one: the cameras' mean up (an OpenCV
camera's up is its -Y axis) when the views agree on it, else (cameras rolled by 90° or 180°, as on a gantry)
the normal of the plane the camera centres lie on, on the cameras' side of the points; then refined by a
ground plane fitted to the sparse points with RANSAC, among planes whose normal lies near that up, oriented
toward the cameras.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

UP_AGREEMENT = 0.5  # |mean of the cameras' unit ups| at or above which the views agree on their up
RING_FLATNESS = 0.25  # smallest / middle singular value of the camera centres: under it they lie on a plane
PLANE_NEAR_DEG = 30.0  # a ground plane's normal must lie this close to the cameras' up
PLANE_MIN_SHARE = 0.15  # ... and hold this share of the points
PLANE_TRIALS = 400


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in the aligned frame."""

    min: tuple[float, float, float]
    max: tuple[float, float, float]

    def contains(self, pts: np.ndarray) -> np.ndarray:
        p = np.asarray(pts, np.float64)
        return np.all((p >= np.asarray(self.min)) & (p <= np.asarray(self.max)), axis=1)


@dataclass(frozen=True)
class ViewTransform:
    """input → aligned: `aligned = scale · rotation @ input + translation`; `up` is the input-frame direction
    the rotation takes to +Z; `crop` (aligned frame) keeps what lies inside it; `source` says who set it."""

    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    scale: float = 1.0
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    crop: Box | None = None
    source: str = "estimated"  # "estimated" | "user"
    estimate: dict[str, Any] = field(default_factory=dict, compare=False)  # how the estimated up was found

    @property
    def rotation(self) -> np.ndarray:
        return rotation_to_z(np.asarray(self.up, np.float64))

    def matrix(self) -> np.ndarray:
        """The 4×4 similarity input → aligned."""
        M = np.eye(4)
        M[:3, :3] = self.scale * self.rotation
        M[:3, 3] = self.translation
        return M

    def inverse_matrix(self) -> np.ndarray:
        """The 4×4 similarity aligned → input."""
        Rt = self.rotation.T
        M = np.eye(4)
        M[:3, :3] = Rt / self.scale
        M[:3, 3] = -Rt @ np.asarray(self.translation) / self.scale
        return M

    def apply(self, pts: np.ndarray) -> np.ndarray:
        """Input-frame points [N,3] → aligned."""
        p = np.asarray(pts, np.float64)
        return p @ (self.scale * self.rotation).T + np.asarray(self.translation)

    def then(self, scale: float = 1.0, translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
             ) -> ViewTransform:
        """This transform followed by a further scale and shift in the aligned frame (the up is kept; the crop
        box moves with the content)."""
        t = scale * np.asarray(self.translation) + np.asarray(translation)
        crop = None if self.crop is None else Box(
            tuple(scale * np.asarray(self.crop.min) + translation), tuple(scale * np.asarray(self.crop.max)
                                                                          + translation))
        return ViewTransform(self.up, self.scale * scale, tuple(float(x) for x in t), crop, "user")

    def to_json(self) -> dict[str, Any]:
        return {"up": list(self.up), "scale": self.scale, "translation": list(self.translation),
                "crop": None if self.crop is None else {"min": list(self.crop.min), "max": list(self.crop.max)},
                "source": self.source, "estimate": self.estimate}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ViewTransform:
        c = d.get("crop")
        return cls(up=_unit(d.get("up", (0, 0, 1))), scale=float(d.get("scale", 1.0)),
                   translation=tuple(float(x) for x in d.get("translation", (0, 0, 0))),
                   crop=None if not c else Box(tuple(map(float, c["min"])), tuple(map(float, c["max"]))),
                   source=d.get("source", "user"), estimate=dict(d.get("estimate") or {}))

    def key(self) -> str:
        """A short hash of what shapes the exports (not who set it): the name of their cache."""
        doc = {"m": [round(float(x), 9) for x in self.matrix().ravel()],
               "crop": None if self.crop is None else [round(float(x), 9) for x in (*self.crop.min, *self.crop.max)]}
        text = json.dumps(doc)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _unit(v: Any) -> tuple[float, float, float]:
    a = np.asarray(v, np.float64).reshape(3)
    n = np.linalg.norm(a)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError("up must be a finite, non-zero vector")
    return tuple(float(x) for x in a / n)


def rotation_to_z(up: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the unit vector `up` to +Z (Rodrigues); for up ≈ -Z, a half turn about +X."""
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    c = float(u @ z)
    if c < -1 + 1e-9:
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(u, z)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


# ------------------------------------------------------------------------------------------ estimation
def _camera_up(c2ws: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """The up the cameras give: their mean -Y where they agree, else the normal of their centres' plane."""
    ups = -c2ws[:, :3, 1]
    ups = ups / np.linalg.norm(ups, axis=1, keepdims=True)
    mean = ups.mean(0)
    agreement = float(np.linalg.norm(mean))
    centres = c2ws[:, :3, 3]
    info: dict[str, Any] = {"camera_agreement": round(agreement, 3)}
    if agreement >= UP_AGREEMENT or len(centres) < 3:
        info["from"] = "camera_up"
        return mean / max(agreement, 1e-12), info
    _, s, vt = np.linalg.svd(centres - centres.mean(0))
    normal = vt[2]
    info["ring_flatness"] = round(float(s[2] / max(s[1], 1e-12)), 3)
    # the cameras look down at the subject more often than up at it: the subject lies below their plane
    subject = points.mean(0) if len(points) else _look_at(c2ws)
    if normal @ (centres.mean(0) - subject) < 0:
        normal = -normal
    info["from"] = "camera_ring"
    return normal, info


def _look_at(c2ws: np.ndarray) -> np.ndarray:
    """The point nearest every camera's optical axis (least squares)."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for M in c2ws:
        d = M[:3, 2] / np.linalg.norm(M[:3, 2])
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ M[:3, 3]
    return np.linalg.lstsq(A, b, rcond=None)[0]


def ground_plane(points: np.ndarray, up: np.ndarray, centres: np.ndarray, seed: int = 0
                 ) -> tuple[np.ndarray, float, float] | None:
    """RANSAC: the plane holding the most points among those whose normal lies within PLANE_NEAR_DEG of `up`,
    refined by least squares on its inliers, its normal toward the cameras. (normal, offset, share) or None
    when no such plane holds PLANE_MIN_SHARE of the points."""
    pts = np.asarray(points, np.float64)
    if len(pts) < 30:
        return None
    rng = np.random.default_rng(seed)
    if len(pts) > 20_000:
        pts = pts[rng.choice(len(pts), 20_000, replace=False)]
    extent = np.percentile(pts, 95, axis=0) - np.percentile(pts, 5, axis=0)
    tol = 0.01 * float(np.linalg.norm(extent))
    cos_near = math.cos(math.radians(PLANE_NEAR_DEG))
    best, best_count = None, 0
    tri = rng.integers(0, len(pts), (PLANE_TRIALS, 3))
    for i, j, k in tri:
        n = np.cross(pts[j] - pts[i], pts[k] - pts[i])
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        if abs(n @ up) < cos_near:
            continue
        count = int(np.count_nonzero(np.abs((pts - pts[i]) @ n) < tol))
        if count > best_count:
            best, best_count = (n, pts[i]), count
    if best is None or best_count < PLANE_MIN_SHARE * len(pts):
        return None
    n, p0 = best  # (cameras pitched down at a subject tilt their mean up away from it: hence the wide cone)
    inl = pts[np.abs((pts - p0) @ n) < tol]
    c = inl.mean(0)
    n = np.linalg.svd(inl - c)[2][2]
    if n @ (centres.mean(0) - c) < 0:
        n = -n
    if n @ up < cos_near:  # the refit left the cone: keep the cameras' up
        return None
    return n, float(n @ c), best_count / len(pts)


def estimate_up(c2ws: np.ndarray, points: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """The estimated up in the frame of `c2ws` (camera-to-world, OpenCV axes, [N,4,4]) and `points` ([M,3]);
    with the record of how it was found."""
    c2ws = np.asarray(c2ws, np.float64)
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, np.float64).reshape(-1, 3)
    up, info = _camera_up(c2ws, pts)
    plane = ground_plane(pts, up, c2ws[:, :3, 3])
    if plane is not None:
        n, _, share = plane
        info.update(ground_plane=True, ground_share=round(share, 3), ground_vs_cameras_deg=round(angle_deg(n, up), 2))
        up = n
    else:
        info["ground_plane"] = False
    return up / np.linalg.norm(up), info


def estimated_transform(scene: Any) -> ViewTransform:
    """The default view transform of a job's scene (`worker.scene.Scene`): the estimated up in the input
    frame, no crop, scale 1, no shift."""
    T = np.asarray(scene.to_input, np.float64)
    c2ws = np.stack([T @ np.asarray(c.c2w, np.float64) for c in scene.cameras])
    pts = np.asarray(scene.points, np.float64).reshape(-1, 3)
    pts = pts @ T[:3, :3].T + T[:3, 3] if len(pts) else pts
    up, info = estimate_up(c2ws, pts)
    return ViewTransform(up=_unit(up), source="estimated", estimate=info)


# ------------------------------------------------------------------------------------------ per job
SAVED = "view_transform.json"  # in the job folder, written atomically by PUT /jobs/{id}/transform
ESTIMATED = "view_transform.estimated.json"  # the estimate, computed once from the job's scene/


def job_transform(job_dir: Any) -> ViewTransform | None:
    """The job's saved transform, else its estimated one (cached beside it); None without a scene/."""
    from pathlib import Path

    from worker.scene import Scene

    d = Path(job_dir)
    for name in (SAVED, ESTIMATED):
        if (d / name).is_file():
            return ViewTransform.from_json(json.loads((d / name).read_text()))
    if not (d / "scene" / "cameras.json").is_file():
        return None
    vt = estimated_transform(Scene.load(d / "scene"))
    _write_json(d / ESTIMATED, vt.to_json())
    return vt


def save_transform(job_dir: Any, vt: ViewTransform) -> None:
    from pathlib import Path

    _write_json(Path(job_dir) / SAVED, vt.to_json())


def _write_json(path: Any, doc: dict[str, Any]) -> None:
    import os

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)
