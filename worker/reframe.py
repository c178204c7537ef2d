"""A job's exports in the aligned frame of its view transform (worker/frame.py), made on demand from the
untouched originals under `exports/` and cached under `exports/aligned/KEY/` (KEY: the transform's hash), so
changing the transform never rewrites or loses an original.

Gaussians (splat.ply, scene.splat, scene.spz; all three from splat.ply, which holds every SH band at full
precision): centres transformed, centres outside the crop box dropped, log-scales + log(scale), rotations
R·q, SH bands 1 to 3 rotated with their Wigner-D matrices. Meshes (mesh.glb/.ply/.obj): vertices transformed,
faces with a vertex outside the box dropped. cameras.json: poses in the aligned frame, `frame: "aligned"`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from worker.frame import ViewTransform

GAUSSIAN_NAMES = ("splat.ply", "scene.splat", "scene.spz")
MESH_NAMES = ("mesh.glb", "mesh.ply", "mesh.obj")
REFRAMED = (*GAUSSIAN_NAMES, *MESH_NAMES, "cameras.json")

# 3DGS's real SH basis for bands 1..3, coefficient by coefficient (the order shN holds them in)
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
       1.445305721320277, -0.5900435899266435)


def sh_basis(d: np.ndarray) -> np.ndarray:
    """[N,3] unit directions → [N,15] the band 1..3 basis functions as the renderers evaluate them."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    xx, yy, zz = x * x, y * y, z * z
    return np.stack([
        -_C1 * y, _C1 * z, -_C1 * x,
        _C2[0] * x * y, _C2[1] * y * z, _C2[2] * (2 * zz - xx - yy), _C2[3] * x * z, _C2[4] * (xx - yy),
        _C3[0] * y * (3 * xx - yy), _C3[1] * x * y * z, _C3[2] * y * (4 * zz - xx - yy),
        _C3[3] * z * (2 * zz - 3 * xx - 3 * yy), _C3[4] * x * (4 * zz - xx - yy), _C3[5] * z * (xx - yy),
        _C3[6] * x * (xx - 3 * yy)], axis=1)


def sh_rotation(R: np.ndarray, k: int) -> np.ndarray:
    """The [k,k] block-diagonal Wigner-D matrix D (k = 3, 8 or 15 coefficients) with which the colour of a
    gaussian rotated by R is Σ (D c)·Y(d) = Σ c·Y(Rᵀ d). Each band is closed under rotation, so D is found
    exactly by least squares on sampled directions: Y(d) D = Y(Rᵀ d)."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(64, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    A, B = sh_basis(d), sh_basis(d @ R)  # rows of d @ R are Rᵀ d
    D = np.zeros((k, k))
    for lo, hi in ((0, 3), (3, 8), (8, 15)):
        if hi <= k:
            D[lo:hi, lo:hi] = np.linalg.lstsq(A[:, lo:hi], B[:, lo:hi], rcond=None)[0]
    return D


def _rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    from worker.gaussians.export import _rotmat_to_quat as q

    return q(R)


def transform_gaussians(g: dict[str, np.ndarray], vt: ViewTransform) -> dict[str, np.ndarray]:
    """Input-frame gaussians (means, log-scales, wxyz quats, opacity logits, sh0 [N,1,3], shN [N,K,3]) → the
    aligned frame, cropped; `sh_rows` (sparse SH: only the first rows carry bands) follows the rows kept."""
    from worker.gaussians.export import _quat_mul

    R = vt.rotation
    means = vt.apply(g["means"])
    keep = np.ones(len(means), bool) if vt.crop is None else vt.crop.contains(means)
    out = {k: v[keep] for k, v in g.items() if isinstance(v, np.ndarray) and len(v) == len(keep)}
    out["means"] = means[keep].astype(np.float32)
    out["scales"] = (g["scales"][keep] + np.log(vt.scale)).astype(np.float32)
    q = g["quats"][keep].astype(np.float64)
    q /= np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    out["quats"] = _quat_mul(_rotmat_to_quat(R)[None], q).astype(np.float32)
    k = g["shN"].shape[1]
    if k:
        D = sh_rotation(R, k)
        out["shN"] = np.einsum("ij,njc->nic", D, g["shN"][keep].astype(np.float64)).astype(np.float32)
    if g.get("sh_rows") is not None:
        out["sh_rows"] = int(np.count_nonzero(keep[: int(g["sh_rows"])]))
    return out


def read_gaussians(path: Path) -> dict[str, Any]:
    """splat.ply (worker/gaussians/export.py's layout) → the parameterisation the writers take."""
    from worker.gaussians.export import read_ply

    cols = read_ply(path)
    n = len(cols["x"])
    k = sum(1 for c in cols if c.startswith("f_rest_")) // 3
    rest = np.stack([cols[f"f_rest_{i}"] for i in range(3 * k)], 1) if k else np.zeros((n, 0), np.float32)
    raw = Path(path).read_bytes()[:4096].decode("ascii", "replace")
    sh_rows = None
    for line in raw.splitlines():
        if line.startswith("element sh_rest "):
            sh_rows = int(line.split()[2])
    return {"means": np.stack([cols["x"], cols["y"], cols["z"]], 1),
            "scales": np.stack([cols[f"scale_{i}"] for i in range(3)], 1),
            "quats": np.stack([cols[f"rot_{i}"] for i in range(4)], 1),
            "opacities": cols["opacity"].copy(),
            "sh0": np.stack([cols[f"f_dc_{i}"] for i in range(3)], 1).reshape(n, 1, 3),
            "shN": rest.reshape(n, 3, k).transpose(0, 2, 1).copy(), "sh_rows": sh_rows}


def transform_mesh(mesh: Any, vt: ViewTransform) -> Any:
    """A trimesh in the input frame → the aligned frame, without the faces that reach outside the crop box."""
    m = mesh.copy()
    m.apply_transform(vt.matrix())
    if vt.crop is not None and len(m.faces):
        inside = vt.crop.contains(m.vertices)
        faces = np.all(inside[m.faces], axis=1)
        m.update_faces(faces)
        m.remove_unreferenced_vertices()
    return m


def transform_cameras(doc: dict[str, Any], vt: ViewTransform) -> dict[str, Any]:
    """cameras.json (input frame) → the aligned frame: each c2w is M·c2w with its rotation re-normalised,
    `to_frame` maps the normalised frame to this one (M·to_input), `view_transform` is the transform."""
    M = vt.matrix()
    out = dict(doc)
    cams = []
    for c in doc.get("cameras", []):
        c2w = M @ np.asarray(c["c2w"], np.float64)
        c2w[:3, :3] /= vt.scale
        cams.append({**c, "c2w": c2w.tolist()})
    out.update(cameras=cams, frame="aligned", view_transform={**vt.to_json(), "matrix": M.tolist()},
               to_frame=(M @ np.asarray(doc.get("to_input", np.eye(4)), np.float64)).tolist())
    return out


def _write(path: Path, make: Any) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    make(tmp)
    os.replace(tmp, path)


def reframed(job_dir: Path, name: str, vt: ViewTransform) -> Path | None:
    """The aligned version of export `name` (one of REFRAMED), made once per transform; None when the job has
    no original of it."""
    src = Path(job_dir) / "exports" / name
    if name not in REFRAMED or not src.is_file():
        return None
    dst = Path(job_dir) / "exports" / "aligned" / vt.key() / name
    if dst.is_file():
        return dst
    dst.parent.mkdir(parents=True, exist_ok=True)
    if name in GAUSSIAN_NAMES:
        _reframe_gaussians(Path(job_dir) / "exports", dst, name, vt)
    elif name in MESH_NAMES:
        import trimesh

        mesh = trimesh.load(src, force="mesh", process=False)
        m = transform_mesh(mesh, vt)
        _write(dst, lambda p: m.export(p, file_type=name.rsplit(".", 1)[1]))
    else:
        doc = transform_cameras(json.loads(src.read_text()), vt)
        _write(dst, lambda p: p.write_text(json.dumps(doc, indent=1)))
    return dst


def _reframe_gaussians(exports: Path, dst: Path, name: str, vt: ViewTransform) -> None:
    from worker.gaussians import export as gx

    ply = exports / "splat.ply"
    if not ply.is_file():
        raise FileNotFoundError(ply)
    g = transform_gaussians(read_gaussians(ply), vt)
    if g.get("sh_rows") is None:
        g.pop("sh_rows", None)
    writer = {"splat.ply": gx.write_ply, "scene.splat": gx.write_splat, "scene.spz": gx.write_spz}[name]
    _write(dst, lambda p: writer(p, g))
