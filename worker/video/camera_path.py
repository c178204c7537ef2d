"""Camera paths for fly-through videos: one camera-to-world pose (4×4, OpenCV axes, the scene's normalised
frame) per frame. `orbit` and `spiral` circle the point the cameras look at; `training` and `keyframes` run a
Catmull-Rom spline through positions (it passes through every one) and slerp the rotations between them.
web/src/lib/campath.ts holds the same keyframe spline for the viewer's preview; tests keep the two alike.

Quaternions are [w, x, y, z] of the camera-to-world rotation (columns: right, down, forward)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from worker.scene import Camera, axes_focus

PathKind = Literal["orbit", "spiral", "training", "keyframes"]
PATH_KINDS: tuple[str, ...] = ("orbit", "spiral", "training", "keyframes")


@dataclass(frozen=True)
class Keyframe:
    """A recorded pose: its position, and its rotation (a quaternion) or a point it looks at; `time` orders it
    on the video's clock (any unit: only the ratios count; None spaces the keyframes evenly)."""

    position: tuple[float, float, float]
    rotation: tuple[float, float, float, float] | None = None
    look_at: tuple[float, float, float] | None = None
    time: float | None = None


@dataclass(frozen=True)
class VideoConfig:
    """What a fly-through renders: the path, its length and the frame size."""

    path: PathKind = "orbit"
    keyframes: tuple[Keyframe, ...] = ()
    seconds: float = 4.0
    fps: int = 24
    width: int = 640
    height: int = 360
    fov_deg: float | None = None  # vertical; None: the training cameras' mean
    turns: float = 1.0  # orbit and spiral: turns around the centre over the video

    @property
    def frames(self) -> int:
        return max(1, round(self.seconds * self.fps))


@dataclass(frozen=True)
class Rig:
    """What the cameras say about the scene: the point they look at, their mean up, and where they sit
    relative to it (height along up, distance across it)."""

    centre: np.ndarray
    up: np.ndarray
    height: float
    distance: float
    height_spread: float
    start: np.ndarray = field(repr=False)  # unit vector across `up` towards the first camera


def rig_of(cameras: Sequence[Camera]) -> Rig:
    c2w = np.stack([c.c2w_np for c in cameras])
    pos, fwd = c2w[:, :3, 3], c2w[:, :3, 2]
    up = _unit(-c2w[:, :3, 1].mean(0))  # OpenCV's y points down in the image
    centre = axes_focus(pos, fwd) if len(cameras) > 1 else None
    if centre is None or not np.all(np.isfinite(centre)) or np.linalg.norm(centre - pos.mean(0)) > \
            10 * (np.linalg.norm(pos - pos.mean(0), axis=1).mean() + 1e-9) + 1e-9:
        centre = pos.mean(0) + fwd.mean(0)
    rel = pos - centre
    heights = rel @ up
    across = rel - np.outer(heights, up)
    dist = np.linalg.norm(across, axis=1)
    start = across[0] / dist[0] if dist[0] > 1e-9 else _basis(up)[0]
    return Rig(centre, up, float(heights.mean()), float(max(dist.mean(), 1e-3)), float(heights.std()), start)


def mean_fov(cameras: Sequence[Camera]) -> float:
    return float(np.mean([math.degrees(2 * math.atan(0.5 * c.height / c.fy)) for c in cameras]))


def camera_path(cfg: VideoConfig, cameras: Sequence[Camera]) -> list[np.ndarray]:
    """The pose of every frame of the video."""
    n = cfg.frames
    if cfg.path == "keyframes":
        return keyframe_path(cfg.keyframes, n, rig_of(cameras).up if cameras else np.array([0.0, -1.0, 0.0]))
    if not cameras:
        raise ValueError(f"a {cfg.path} path needs the job's cameras")
    if cfg.path == "training":
        ordered = sorted(cameras, key=lambda c: c.name)  # capture order: the photos' names
        return pose_spline([c.c2w_np for c in ordered], n)
    rig = rig_of(cameras)
    if cfg.path == "orbit":
        return [_circle_pose(rig, cfg.turns * i / n, rig.height, rig.distance) for i in range(n)]
    if cfg.path == "spiral":
        amp = max(rig.height_spread, 0.15 * rig.distance)
        return [_circle_pose(rig, cfg.turns * 2 * s, rig.height + amp * math.sin(2 * math.pi * s),
                             rig.distance * (1 - 0.15 * math.sin(math.pi * s)))
                for s in (i / max(1, n - 1) for i in range(n))]
    raise ValueError(f"unknown path {cfg.path!r}")


def _circle_pose(rig: Rig, turn: float, height: float, distance: float) -> np.ndarray:
    e1 = rig.start
    e2 = np.cross(rig.up, e1)
    a = 2 * math.pi * turn
    eye = rig.centre + rig.up * height + distance * (math.cos(a) * e1 + math.sin(a) * e2)
    return look_at(eye, rig.centre, rig.up)


def keyframe_path(keys: Sequence[Keyframe], n: int, up: np.ndarray) -> list[np.ndarray]:
    """The spline through the keyframes' poses, sampled at n frames on their clock."""
    if len(keys) < 2:
        raise ValueError("a keyframes path needs at least two keyframes")
    poses = []
    for k in keys:
        if k.rotation is not None:
            m = np.eye(4)
            m[:3, :3] = quat_to_matrix(np.asarray(k.rotation, np.float64))
            m[:3, 3] = k.position
        elif k.look_at is not None:
            m = look_at(np.asarray(k.position, np.float64), np.asarray(k.look_at, np.float64), up)
        else:
            raise ValueError("each keyframe needs a rotation or a look_at point")
        poses.append(m)
    times = None if any(k.time is None for k in keys) else [float(k.time) for k in keys]
    return pose_spline(poses, n, times)


def knots(times: Sequence[float] | None, count: int) -> np.ndarray:
    """Where each pose lies on the path's clock, rescaled to [0, 1] (evenly spaced without times)."""
    if times is None:
        return np.linspace(0.0, 1.0, count)
    t = np.asarray(times, np.float64)
    if np.any(np.diff(t) <= 0):
        raise ValueError("keyframe times must increase")
    return (t - t[0]) / (t[-1] - t[0])


def pose_spline(poses: Sequence[np.ndarray], n: int, times: Sequence[float] | None = None) -> list[np.ndarray]:
    """n poses along a Catmull-Rom spline through the positions, rotations slerped between neighbours."""
    pts = np.stack([np.asarray(p, np.float64)[:3, 3] for p in poses])
    quats = continuous(np.stack([matrix_to_quat(np.asarray(p, np.float64)[:3, :3]) for p in poses]))
    if len(poses) == 1:
        return [np.asarray(poses[0], np.float64).copy() for _ in range(n)]
    ks = knots(times, len(poses))
    out = []
    for s in (np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)):
        i, u = segment(ks, float(s))
        m = np.eye(4)
        m[:3, :3] = quat_to_matrix(slerp(quats[i], quats[i + 1], u))
        m[:3, 3] = catmull_rom(pts, i, u)
        out.append(m)
    return out


def segment(ks: np.ndarray, s: float) -> tuple[int, float]:
    """The segment [ks[i], ks[i+1]] holding s, and where in it s lies (0..1)."""
    i = int(np.clip(np.searchsorted(ks, s, side="right") - 1, 0, len(ks) - 2))
    return i, float(np.clip((s - ks[i]) / (ks[i + 1] - ks[i]), 0.0, 1.0))


def catmull_rom(pts: np.ndarray, i: int, u: float) -> np.ndarray:
    """The uniform Catmull-Rom spline between pts[i] and pts[i+1]; the end tangents mirror the neighbour."""
    p1, p2 = pts[i], pts[i + 1]
    p0 = pts[i - 1] if i > 0 else 2 * p1 - p2
    p3 = pts[i + 2] if i + 2 < len(pts) else 2 * p2 - p1
    u2, u3 = u * u, u * u * u
    return 0.5 * (2 * p1 + (p2 - p0) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u2 + (3 * p1 - p0 - 3 * p2 + p3) * u3)


def slerp(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    d = float(np.dot(a, b))
    if d < 0:
        b, d = -b, -d
    if d > 0.9995:  # nearly equal: the lerp is exact enough and avoids dividing by sin(0)
        q = a + u * (b - a)
        return q / np.linalg.norm(q)
    th = math.acos(d)
    return (math.sin((1 - u) * th) * a + math.sin(u * th) * b) / math.sin(th)


def continuous(quats: np.ndarray) -> np.ndarray:
    """Each quaternion on the side of its predecessor (q and -q are one rotation), so slerps take the short way."""
    out = quats.copy()
    for i in range(1, len(out)):
        if np.dot(out[i - 1], out[i]) < 0:
            out[i] = -out[i]
    return out


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """The unit quaternion of a rotation matrix (Shepperd's method: the largest diagonal term first)."""
    u, _, vt = np.linalg.svd(r)  # the nearest rotation, for matrices with a little scale or shear
    r = u @ vt
    tr = np.trace(r)
    if tr > 0:
        s = 2 * math.sqrt(tr + 1)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2 * math.sqrt(1 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2 * math.sqrt(1 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2 * math.sqrt(1 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera-to-world (OpenCV axes) at `eye` looking at `target`, its image's up along `up`."""
    z = _unit(target - eye)
    x = np.cross(z, up)
    x = _unit(x) if np.linalg.norm(x) > 1e-9 else _basis(z)[0]
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else np.array([0.0, 0.0, 1.0])


def _basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0, 0]) if abs(u[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = _unit(np.cross(helper, u))
    return e1, np.cross(u, e1)
