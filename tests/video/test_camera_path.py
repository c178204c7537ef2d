"""Camera paths: orbits keep their distance from the centre, splines pass through what they interpolate,
rotations stay rotations."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from tests.video.jobs import ring_cameras
from worker.video.camera_path import (
    Keyframe,
    VideoConfig,
    camera_path,
    keyframe_path,
    matrix_to_quat,
    pose_spline,
    quat_to_matrix,
    rig_of,
    slerp,
)

REPO = Path(__file__).resolve().parents[2]


def is_rotation(m: np.ndarray) -> bool:
    r = m[:3, :3]
    return np.allclose(r.T @ r, np.eye(3), atol=1e-9) and abs(np.linalg.det(r) - 1) < 1e-9


def test_orbit_frames_are_equidistant_from_the_centre_and_look_at_it():
    cams = ring_cameras(12, radius=3.0, height=0.8)
    rig = rig_of(cams)
    assert np.allclose(rig.centre, 0, atol=1e-6) and np.allclose(rig.up, [0, 0, 1], atol=1e-6)
    assert rig.height == pytest.approx(0.8) and rig.distance == pytest.approx(3.0)
    poses = camera_path(VideoConfig(path="orbit", seconds=2, fps=12), cams)
    assert len(poses) == 24
    eyes = np.stack([p[:3, 3] for p in poses])
    d = np.linalg.norm(eyes - rig.centre, axis=1)
    assert np.allclose(d, math.hypot(3.0, 0.8), atol=1e-9)
    assert np.allclose(eyes[:, 2], 0.8)
    steps = np.linalg.norm(np.diff(eyes, axis=0), axis=1)
    assert np.allclose(steps, steps[0])  # evenly spaced round the circle
    assert np.allclose(eyes[0], cams[0].c2w_np[:3, 3], atol=1e-9)  # starts at the first camera
    for p in poses:
        assert is_rotation(p)
        to_centre = (rig.centre - p[:3, 3]) / np.linalg.norm(rig.centre - p[:3, 3])
        assert np.dot(p[:3, 2], to_centre) == pytest.approx(1.0)
        assert np.dot(-p[:3, 1], rig.up) > 0  # the image's up is the cameras' up


def test_spiral_varies_height_and_keeps_looking_at_the_centre():
    cams = ring_cameras(8)
    poses = camera_path(VideoConfig(path="spiral", seconds=2, fps=24), cams)
    z = np.array([p[2, 3] for p in poses])
    assert z.max() - z.min() > 0.5
    for p in poses:
        assert is_rotation(p) and np.dot(p[:3, 2], -p[:3, 3] / np.linalg.norm(p[:3, 3])) == pytest.approx(1.0)


def test_training_path_passes_through_every_training_camera_in_name_order():
    cams = ring_cameras(6)
    shuffled = [cams[i] for i in (3, 0, 5, 1, 4, 2)]
    n = 5 * 8 + 1  # the knots fall on frames 0, 8, …, 40
    poses = camera_path(VideoConfig(path="training", seconds=n, fps=1), shuffled)
    assert len(poses) == n
    for k, cam in enumerate(cams):
        assert np.allclose(poses[8 * k], cam.c2w_np, atol=1e-9)
    assert all(is_rotation(p) for p in poses)


def test_keyframe_spline_passes_through_keyframes_at_their_times():
    rng = np.random.default_rng(1)
    keys = []
    for t in (0.0, 1.0, 3.0, 4.0):
        q = rng.normal(size=4)
        keys.append(Keyframe(position=tuple(rng.normal(size=3)), rotation=tuple(q / np.linalg.norm(q)), time=t))
    poses = keyframe_path(keys, 41, np.array([0, 0, 1.0]))  # frame i is at time i/10
    for k in keys:
        i = round(k.time * 10)
        assert np.allclose(poses[i][:3, 3], k.position, atol=1e-9)
        assert np.allclose(poses[i][:3, :3], quat_to_matrix(np.asarray(k.rotation)), atol=1e-9)
    assert all(is_rotation(p) for p in poses)
    eyes = np.stack([p[:3, 3] for p in poses])
    assert np.linalg.norm(np.diff(eyes, 2, axis=0), axis=1).max() < 0.5  # smooth: no jumps between frames


def test_keyframes_with_look_at_face_their_point():
    keys = [Keyframe(position=(3, 0, 1), look_at=(0, 0, 0)), Keyframe(position=(0, 3, 1), look_at=(0, 0, 0))]
    a, b = keyframe_path(keys, 2, np.array([0, 0, 1.0]))
    for p in (a, b):
        assert np.dot(p[:3, 2], -p[:3, 3] / np.linalg.norm(p[:3, 3])) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        keyframe_path(keys[:1], 4, np.array([0, 0, 1.0]))


def test_slerp_gives_unit_quaternions_on_the_short_arc():
    rng = np.random.default_rng(2)
    for _ in range(20):
        a, b = rng.normal(size=4), rng.normal(size=4)
        a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        qs = [slerp(a, b, u) for u in np.linspace(0, 1, 11)]
        assert all(abs(np.linalg.norm(q) - 1) < 1e-12 for q in qs)
        assert np.allclose(qs[0], a) and (np.allclose(qs[-1], b) or np.allclose(qs[-1], -b))
        angles = [2 * math.acos(min(1.0, abs(float(np.dot(qs[i], qs[i + 1]))))) for i in range(10)]
        assert np.allclose(angles, angles[0], atol=1e-9)  # constant angular speed
        assert sum(angles) <= math.pi + 1e-9  # the short way round


def test_quaternion_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q2 = matrix_to_quat(quat_to_matrix(q))
        assert np.allclose(q2, q) or np.allclose(q2, -q)


def test_the_viewer_preview_uses_the_same_spline():
    """web/src/lib/campath.test.ts samples this case and must get these numbers (written here, read there)."""
    case = json.loads((REPO / "web" / "src" / "lib" / "campath.fixture.json").read_text())
    keys = [Keyframe(position=tuple(k["position"]), rotation=tuple(k["rotation"]), time=k.get("time"))
            for k in case["keyframes"]]
    poses = pose_spline([np.block([[quat_to_matrix(np.asarray(k.rotation)), np.asarray(k.position)[:, None]],
                                   [np.zeros((1, 3)), np.ones((1, 1))]]) for k in keys], case["n"],
                        [k.time for k in keys])
    assert np.allclose([p[:3, 3] for p in poses], case["positions"], atol=1e-9)
    assert np.allclose([matrix_to_quat(p[:3, :3]) * np.sign(matrix_to_quat(p[:3, :3])[0]) for p in poses],
                       case["quaternions"], atol=1e-9)
