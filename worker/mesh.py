"""Field → mesh: sample a density callable on a grid, marching cubes, clean up, colour, decimate, save.

Any method can call `extract_mesh` with its own callables (NeRF: the field's density; gaussians: a TSDF
volume), and `save_mesh` to write GLB/PLY/OBJ. Coordinates given to the callables are in the frame of
`bounds`; `to_output` (4×4 similarity) maps the finished mesh to the frame it is written in.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

DensityFn = Callable[[np.ndarray], np.ndarray]  # points [N,3] float32 -> density [N]
ColorFn = Callable[[np.ndarray, np.ndarray], np.ndarray]  # points [N,3], view dirs [N,3] -> rgb [N,3] in [0,1]


def sample_grid(density_fn: DensityFn, bounds_min: Sequence[float], bounds_max: Sequence[float],
                resolution: int, chunk: int = 1 << 18) -> np.ndarray:
    """density on the resolution^3 grid of cell centres' corners spanning the bounds -> [R,R,R] (x,y,z)."""
    lo, hi = np.asarray(bounds_min, np.float64), np.asarray(bounds_max, np.float64)
    axes = [np.linspace(lo[i], hi[i], resolution, dtype=np.float32) for i in range(3)]
    out = np.empty(resolution**3, np.float32)
    # slab by slab (x), to keep memory flat
    yz = np.stack(np.meshgrid(axes[1], axes[2], indexing="ij"), -1).reshape(-1, 2)
    per = yz.shape[0]
    for i, x in enumerate(axes[0]):
        pts = np.concatenate([np.full((per, 1), x, np.float32), yz], 1)
        vals = [np.asarray(density_fn(c), np.float32).reshape(-1) for c in np.array_split(pts, max(1, per // chunk))]
        out[i * per:(i + 1) * per] = np.concatenate(vals)
    return out.reshape(resolution, resolution, resolution)


def keep_large_components(mesh: trimesh.Trimesh, min_fraction: float = 0.02) -> trimesh.Trimesh:
    """Drop connected components with fewer faces than min_fraction of the largest one."""
    if len(mesh.faces) == 0:
        return mesh
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    sizes = np.bincount(labels)
    keep = np.nonzero(sizes >= max(1, min_fraction * sizes.max()))[0]
    mask = np.isin(labels, keep)
    m = mesh.submesh([np.nonzero(mask)[0]], append=True, repair=False)
    return m


def decimate(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    """Reduce to at most max_faces: quadric decimation when fast-simplification is installed, else vertex
    clustering on a uniform grid (coarsened until under budget)."""
    if max_faces <= 0 or len(mesh.faces) <= max_faces:
        return mesh
    try:
        import fast_simplification  # noqa: F401

        m = mesh.simplify_quadric_decimation(face_count=max_faces)
        if len(m.faces) <= max_faces and len(m.faces) > 0:
            return m
    except Exception:
        pass
    v, f = mesh.vertices, mesh.faces
    colors = _vertex_colors(mesh)
    extent = float(np.max(v.max(0) - v.min(0))) or 1.0
    cell = extent / max(8.0, np.sqrt(max_faces / 2.0))  # faces ~ 2 * (surface cells)
    for _ in range(12):
        key = np.floor((v - v.min(0)) / cell).astype(np.int64)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        nv = inv.max() + 1
        cnt = np.bincount(inv, minlength=nv).astype(np.float64)[:, None]
        nv_pos = np.zeros((nv, 3))
        np.add.at(nv_pos, inv, v)
        nv_pos /= cnt
        nf = inv[f]
        ok = (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])
        nf = nf[ok]
        if len(nf) <= max_faces:
            out = trimesh.Trimesh(nv_pos, nf, process=True)
            if colors is not None:
                c = np.zeros((nv, 4))
                np.add.at(c, inv, colors.astype(np.float64))
                c /= cnt
                full = np.clip(c, 0, 255).astype(np.uint8)
                # process=True may have merged/reindexed vertices: recolour by nearest source cluster
                if len(out.vertices) == nv:
                    out.visual.vertex_colors = full
                else:
                    from scipy.spatial import cKDTree

                    _, nn = cKDTree(nv_pos).query(out.vertices)
                    out.visual.vertex_colors = full[nn]
            return out
        cell *= 1.3
    return mesh


def _vertex_colors(mesh: trimesh.Trimesh) -> np.ndarray | None:
    vis = mesh.visual
    if getattr(vis, "kind", None) == "vertex":
        return np.asarray(vis.vertex_colors)
    return None


def extract_mesh(density_fn: DensityFn, bounds_min: Sequence[float], bounds_max: Sequence[float],
                 resolution: int = 256, threshold: float = 10.0, color_fn: ColorFn | None = None,
                 to_output: np.ndarray | None = None, max_faces: int = 300_000,
                 min_component_fraction: float = 0.02) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """Marching cubes of density_fn at `threshold` -> cleaned, coloured, decimated trimesh (+ stats)."""
    from skimage import measure

    t0 = time.perf_counter()
    lo, hi = np.asarray(bounds_min, np.float64), np.asarray(bounds_max, np.float64)
    vol = sample_grid(density_fn, lo, hi, resolution)
    t_grid = time.perf_counter() - t0
    stats: dict[str, Any] = {"resolution": resolution, "threshold": threshold, "grid_seconds": t_grid}
    if vol.max() <= threshold and vol.max() > vol.min():
        # A faint field (short training) never reaches the configured level: take the surface at a
        # quarter of its peak density instead of answering with no mesh, and say so.
        threshold = float(vol.min() + 0.25 * (vol.max() - vol.min()))
        stats.update(threshold=threshold, threshold_adapted=True)
    if not (vol.max() > threshold > vol.min()):
        stats.update(faces=0, vertices=0, seconds=time.perf_counter() - t0, empty=True)
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64)), stats
    spacing = (hi - lo) / (resolution - 1)
    verts, faces, _, _ = measure.marching_cubes(vol, level=threshold, spacing=tuple(spacing))
    verts = verts + lo
    mesh = trimesh.Trimesh(verts, faces, process=True)
    if len(mesh.faces) and mesh.volume < 0:  # orient outwards (density grows inwards)
        mesh.invert()
    stats["faces_marching_cubes"] = int(len(mesh.faces))
    mesh = keep_large_components(mesh, min_component_fraction)
    stats["faces_after_cleanup"] = int(len(mesh.faces))
    if color_fn is not None and len(mesh.vertices):
        n = np.asarray(mesh.vertex_normals, np.float32)
        pts = np.asarray(mesh.vertices, np.float32)
        # colour as seen from outside along the normal, sampled a little inside the surface
        rgb = np.concatenate([color_fn(p - 0.5 * float(spacing.min()) * nn, -nn) for p, nn in
                              zip(np.array_split(pts, max(1, len(pts) // (1 << 17))),
                                  np.array_split(n, max(1, len(pts) // (1 << 17))), strict=True)])
        rgba = np.concatenate([np.clip(rgb, 0, 1) * 255, np.full((len(rgb), 1), 255)], 1).astype(np.uint8)
        mesh.visual.vertex_colors = rgba
    mesh = decimate(mesh, max_faces)
    if to_output is not None:
        mesh.apply_transform(np.asarray(to_output, np.float64))
    stats.update(faces=int(len(mesh.faces)), vertices=int(len(mesh.vertices)), seconds=time.perf_counter() - t0)
    return mesh, stats


def save_mesh(mesh: trimesh.Trimesh, out_dir: Path, formats: Sequence[str] = ("glb", "ply"),
              stem: str = "mesh") -> dict[str, str]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for fmt in formats:
        p = out_dir / f"{stem}.{fmt}"
        mesh.export(p, file_type=fmt)
        paths[fmt] = str(p)
    return paths
