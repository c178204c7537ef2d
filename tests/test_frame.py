"""The view transform (worker/frame.py) and the exports made in its aligned frame (worker/reframe.py): the
estimated up on real sets against their reference frames, SH rotation against the renderer's basis, crops."""

from __future__ import annotations

import json

import numpy as np
import pytest

from worker.frame import Box, ViewTransform, angle_deg, estimate_up, rotation_to_z
from worker.reframe import sh_rotation, transform_gaussians


def _c2w(R_w2c: np.ndarray, t: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = R_w2c.T
    M[:3, 3] = -R_w2c.T @ t
    return M


# ------------------------------------------------------------------ the estimated up on the shared sets
def test_up_temple_gt_frame(datasets):
    """Middlebury's gantry frame: the temple stands along +Y (the 0.16 m side of the README's bounding box;
    the images, rolled 90° on the gantry, show the pediment toward +Y). The views disagree on their own up
    (rolled), so the estimate is the normal of the cameras' ring, on the cameras' side."""
    lines = (datasets / "middlebury_templeSparseRing" / "templeSR_par.txt").read_text().split("\n")[1:]
    c2ws = [_c2w(np.array(p[10:19], float).reshape(3, 3), np.array(p[19:22], float))
            for p in (ln.split() for ln in lines) if len(p) >= 21]
    up, info = estimate_up(np.stack(c2ws))
    assert info["from"] == "camera_ring"
    assert angle_deg(up, [0, 1, 0]) < 5, (up, info)


def test_up_fox_reference_frame(datasets):
    """instant-ngp's colmap2nerf writes transforms.json with the cameras' up rotated to +Z (its documented
    frame). Poses are OpenGL camera-to-world: flip y and z to OpenCV axes."""
    doc = json.loads((datasets / "ngp_fox" / "transforms.json").read_text())
    c2ws = np.stack([np.array(f["transform_matrix"], float) @ np.diag([1, -1, -1, 1]) for f in doc["frames"]])
    up, info = estimate_up(c2ws)
    assert angle_deg(up, [0, 0, 1]) < 5, (up, info)


def _colmap(model_dir):
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    c2ws = []
    for im in rec.images.values():
        pose = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        M = np.eye(4)
        M[:3, :4] = pose.matrix()
        c2ws.append(np.linalg.inv(M))
    return np.stack(c2ws), np.array([p.xyz for p in rec.points3D.values()])


def test_up_beer_can_no_reference(datasets):
    """beer_can's COLMAP model is in COLMAP's arbitrary frame: there is no reference up to hold the estimate
    to, and its points are mostly the can itself (the tiled floor gives few), so no test of the 5° kind is
    possible here. What is checked: the estimate stays within the cone around the cameras' up that the ground
    plane is searched in, and the phone, held upright, looks across it (its forward axes are near level)."""
    c2ws, pts = _colmap(datasets / "beer_can_colmap" / "sparse" / "0")
    up, info = estimate_up(c2ws, pts)
    cam_up, _ = estimate_up(c2ws)
    assert info["camera_agreement"] > 0.9 and angle_deg(up, cam_up) <= 30, info
    assert np.all(np.abs(c2ws[:, :3, 2] @ up) < np.sin(np.radians(60)))


def test_ground_plane_on_synthetic_floor():
    """Cameras pitched 22° down at a box on a floor: their mean up is far off for a one-sided arc; the floor
    puts it right."""
    rng = np.random.default_rng(1)
    g = np.array([0.2, 0.1, 1.0])
    g /= np.linalg.norm(g)
    Rg = rotation_to_z(g).T  # world (z up) -> this frame
    floor = np.c_[rng.uniform(-2, 2, (3000, 2)), rng.normal(0, 0.003, 3000)]
    obj = rng.uniform(-0.3, 0.3, (800, 3)) + [0, 0, 0.35]
    pts = np.r_[floor, obj] @ Rg.T
    c2ws = []
    for a in np.linspace(-0.6, 0.6, 9):  # a one-sided arc
        pos = np.array([3 * np.cos(a), 3 * np.sin(a), 1.2])
        f = -pos / np.linalg.norm(pos)
        x = np.cross(f, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(f, x)
        M = np.eye(4)
        M[:3, :3] = Rg @ np.stack([x, y, f], 1)
        M[:3, 3] = Rg @ pos
        c2ws.append(M)
    up, info = estimate_up(np.stack(c2ws), pts)
    assert info["ground_plane"] and info["ground_vs_cameras_deg"] > 10, info
    assert angle_deg(up, g) < 1.0


# ------------------------------------------------------------------ the transform and SH rotation
def test_transform_round_trip_and_json():
    vt = ViewTransform(up=tuple(np.array([1.0, 2, 3]) / np.linalg.norm([1, 2, 3])), scale=2.5,
                       translation=(1, -2, 0.5), crop=Box((-1, -1, -1), (1, 1, 1)), source="user")
    R = vt.rotation
    assert np.allclose(R @ np.asarray(vt.up), [0, 0, 1]) and np.allclose(R @ R.T, np.eye(3))
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(vt.inverse_matrix() @ vt.matrix(), np.eye(4))
    back = ViewTransform.from_json(json.loads(json.dumps(vt.to_json())))
    assert np.allclose(back.matrix(), vt.matrix()) and np.allclose(back.crop.max, vt.crop.max) and back.key() == vt.key()
    assert ViewTransform(up=(0, 0, -1.0)).rotation @ np.array([0, 0, -1.0]) == pytest.approx([0, 0, 1])
    more = vt.then(scale=2.0, translation=(0, 0, 1))
    p = np.array([[0.3, 0.2, 0.1]])
    assert np.allclose(more.apply(p), 2 * vt.apply(p) + [0, 0, 1])


def test_sh_rotation_matches_the_renderers_basis():
    """The colour a rotated gaussian shows from a rotated direction is the original's, for every band, as the
    renderer (backends.eval_sh) evaluates it."""
    import torch

    from worker.gaussians.backends import eval_sh

    rng = np.random.default_rng(3)
    R = rotation_to_z(rng.normal(size=3))
    sh = rng.normal(size=(50, 16, 3))
    d = rng.normal(size=(50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rot = sh.copy()
    rot[:, 1:] = np.einsum("ij,njc->nic", sh_rotation(R, 15), sh[:, 1:])
    before = eval_sh(3, torch.tensor(sh), torch.tensor(d)).numpy()
    after = eval_sh(3, torch.tensor(rot), torch.tensor(d @ R.T)).numpy()
    assert np.abs(before - after).max() < 1e-9


def test_transform_gaussians_crops_and_rotates():
    rng = np.random.default_rng(0)
    n = 400
    g = {"means": rng.uniform(-2, 2, (n, 3)).astype(np.float32), "scales": np.full((n, 3), -3.0, np.float32),
         "quats": np.tile([1.0, 0, 0, 0], (n, 1)).astype(np.float32), "opacities": np.zeros(n, np.float32),
         "sh0": np.zeros((n, 1, 3), np.float32), "shN": rng.normal(size=(n, 15, 3)).astype(np.float32),
         "sh_rows": 100}
    vt = ViewTransform(up=(0.0, 1.0, 0.0), scale=2.0, crop=Box((-1, -1, 0), (1, 1, 3)))
    out = transform_gaussians(g, vt)
    aligned = vt.apply(g["means"])
    keep = vt.crop.contains(aligned)
    assert 0 < len(out["means"]) == keep.sum() < n
    assert np.allclose(out["means"], aligned[keep], atol=1e-5)
    assert np.allclose(out["scales"], -3.0 + np.log(2.0))
    assert out["sh_rows"] == keep[:100].sum()
    # +Y (the up) went to +Z: the identity rotation became the up's rotation
    import torch

    from worker.gaussians.backends import quat_to_rotmat

    Rq = quat_to_rotmat(torch.tensor(out["quats"][:1], dtype=torch.float64))[0].numpy()
    assert np.allclose(Rq, vt.rotation, atol=1e-6)


def test_input_frame_export_rotates_every_sh_band():
    """export.to_input_frame with a rotating to_input keeps each gaussian's view-dependent colour: seen from
    the rotated direction it is what it was (bands 1 to 3, no longer dropped)."""
    import torch

    from worker.gaussians.backends import eval_sh
    from worker.gaussians.export import to_input_frame

    rng = np.random.default_rng(5)
    n = 20
    g = {"means": rng.normal(size=(n, 3)).astype(np.float32), "scales": np.zeros((n, 3), np.float32),
         "quats": np.tile([1.0, 0, 0, 0], (n, 1)).astype(np.float32), "opacities": np.zeros(n, np.float32),
         "sh0": rng.normal(size=(n, 1, 3)).astype(np.float32), "shN": rng.normal(size=(n, 15, 3)).astype(np.float32)}
    R = rotation_to_z(rng.normal(size=3))
    T = np.eye(4)
    T[:3, :3] = 1.5 * R
    out = to_input_frame(g, T)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    sh = lambda x: torch.tensor(np.concatenate([x["sh0"], x["shN"]], 1), dtype=torch.float64)  # noqa: E731
    before = eval_sh(3, sh(g), torch.tensor(d)).numpy()
    after = eval_sh(3, sh(out), torch.tensor(d @ R.T)).numpy()
    assert np.abs(before - after).max() < 1e-4
