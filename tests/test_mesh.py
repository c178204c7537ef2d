"""worker/mesh.py: marching cubes of a density callable -> cleaned, coloured, decimated, saved mesh."""

import numpy as np
import trimesh

from worker.mesh import extract_mesh, save_mesh


def _density(p: np.ndarray) -> np.ndarray:
    big = 50.0 * (np.linalg.norm(p, axis=1) < 0.6)
    blob = 50.0 * (np.linalg.norm(p - np.array([0.9, 0.9, 0.9]), axis=1) < 0.05)  # a small floater
    return (big + blob).astype(np.float32)


def _color(p: np.ndarray, d: np.ndarray) -> np.ndarray:
    return np.clip(0.5 + 0.5 * p, 0, 1).astype(np.float32)


def test_extract_mesh_sphere_cleanup_colours_decimation(tmp_path):
    to_out = np.diag([2.0, 2.0, 2.0, 1.0])
    to_out[:3, 3] = [1.0, 0.0, -1.0]
    mesh, stats = extract_mesh(_density, [-1, -1, -1], [1, 1, 1], resolution=64, threshold=10.0,
                               color_fn=_color, to_output=to_out, max_faces=2000)
    assert stats["faces_after_cleanup"] < stats["faces_marching_cubes"]  # the floater was dropped
    assert 0 < len(mesh.faces) <= 2000
    r = np.linalg.norm(mesh.vertices - np.array([1.0, 0.0, -1.0]), axis=1)
    assert abs(np.median(r) - 1.2) < 0.1  # radius 0.6 scaled by 2 into the output frame
    assert mesh.visual.vertex_colors.shape[0] == len(mesh.vertices)
    paths = save_mesh(mesh, tmp_path, ("glb", "ply", "obj"))
    loaded = trimesh.load(paths["glb"], force="mesh")
    assert len(loaded.faces) > 0
    assert len(trimesh.load(paths["ply"], force="mesh").faces) == len(mesh.faces)


def test_extract_mesh_empty_field_gives_empty_mesh():
    mesh, stats = extract_mesh(lambda p: np.zeros(len(p), np.float32), [-1] * 3, [1] * 3, resolution=16)
    assert stats["empty"] and len(mesh.faces) == 0
