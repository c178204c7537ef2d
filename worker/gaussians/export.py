"""Exports: INRIA-layout binary splat.ply, antimatter15 scene.splat (32-byte rows), Niantic scene.spz
(version 2, gzip; 6.4× smaller than splat.ply for the lego preview run, 13.2× for balanced), cameras.json.

Everything is written in the input frame: `to_input` is a similarity (s·R, t) applied to positions, scales
(log + log s), rotations (R·q) and camera poses; the SH bands are rotated with their Wigner-D matrices
(worker/reframe.py; R is the identity for our normalisation, which only scales and shifts).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

SH_C0 = 0.28209479177387814


def _similarity(to_input: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    M = np.asarray(to_input, dtype=np.float64)
    A = M[:3, :3]
    s = float(np.cbrt(np.linalg.det(A))) if np.linalg.det(A) > 0 else float(np.linalg.norm(A[:, 0]))
    R = A / s
    return s, R, M[:3, 3]


def _rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    w = np.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
    y = np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2
    z = np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2
    x = np.copysign(x, R[2, 1] - R[1, 2])
    y = np.copysign(y, R[0, 2] - R[2, 0])
    z = np.copysign(z, R[1, 0] - R[0, 1])
    return np.array([w, x, y, z])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def to_input_frame(g: dict[str, np.ndarray], to_input: np.ndarray) -> dict[str, np.ndarray]:
    """g: means [N,3], scales (log) [N,3], quats (wxyz) [N,4], opacities (logit) [N], sh0 [N,1,3], shN [N,K,3]."""
    s, R, t = _similarity(to_input)
    out = dict(g)
    out["means"] = (g["means"].astype(np.float64) @ (s * R).T + t).astype(np.float32)
    out["scales"] = (g["scales"] + np.log(s)).astype(np.float32)
    q = g["quats"] / np.maximum(np.linalg.norm(g["quats"], axis=1, keepdims=True), 1e-12)
    out["quats"] = _quat_mul(_rotmat_to_quat(R)[None], q).astype(np.float32)
    if not np.allclose(R, np.eye(3), atol=1e-6) and g["shN"].shape[1]:
        from worker.reframe import sh_rotation

        D = sh_rotation(R, g["shN"].shape[1])  # every band, with its Wigner-D matrix
        out["shN"] = np.einsum("ij,njc->nic", D, g["shN"].astype(np.float64)).astype(np.float32)
    return out


def ply_properties(n_rest: int) -> list[str]:
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * n_rest)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    return names


def write_ply(path: Path, g: dict[str, Any]) -> int:
    """INRIA-layout binary PLY. With g["sh_rows"] (sparse SH: only the first sh_rows gaussians carry bands above
    0) the vertex element has no f_rest, and an `sh_rest` element after it holds f_rest for those rows alone:
    a reader that knows only the vertex element gets a valid degree-0 model."""
    n = g["means"].shape[0]
    shN = g["shN"]
    k = shN.shape[1]
    sparse = g.get("sh_rows")
    # INRIA layout: f_rest is channel-major (all R coefficients, then G, then B)
    rest = shN.transpose(0, 2, 1).reshape(n, 3 * k)
    cols = [g["means"], np.zeros((n, 3), np.float32), g["sh0"].reshape(n, 3),
            rest if sparse is None else rest[:, :0], g["opacities"].reshape(n, 1), g["scales"], g["quats"]]
    data = np.ascontiguousarray(np.concatenate(cols, axis=1).astype("<f4"))
    names = ply_properties(k if sparse is None else 0)
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
    header += "".join(f"property float {nm}\n" for nm in names)
    tail = b""
    if sparse is not None and k:
        m = int(sparse)
        header += f"element sh_rest {m}\n" + "".join(f"property float f_rest_{i}\n" for i in range(3 * k))
        tail = np.ascontiguousarray(rest[:m].astype("<f4")).tobytes()
    header += "end_header\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(data.tobytes())
        f.write(tail)
    tmp.replace(path)
    return path.stat().st_size


def read_ply(path: Path) -> dict[str, np.ndarray]:
    """Reads a binary little-endian float-only PLY (our export) into {property: array} over the vertices; an
    `sh_rest` element (sparse SH) fills f_rest for its first rows, zero for the rest."""
    raw = Path(path).read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    if header[0] != "ply" or "binary_little_endian" not in header[1]:
        raise ValueError("not a binary little-endian PLY")
    elements: list[tuple[str, int, list[str]]] = []
    for line in header:
        parts = line.split()
        if parts and parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts and parts[0] == "property":
            if parts[1] != "float":
                raise ValueError(f"unsupported property type {parts[1]}")
            elements[-1][2].append(parts[2])
    out: dict[str, np.ndarray] = {}
    off, n = end, 0
    for name, count, props in elements:
        data = np.frombuffer(raw, dtype="<f4", count=count * len(props), offset=off).reshape(count, len(props))
        off += data.nbytes
        if name == "vertex":
            n = count
            out.update({nm: data[:, i] for i, nm in enumerate(props)})
        elif name == "sh_rest":
            for i, nm in enumerate(props):
                col = np.zeros(n, np.float32)
                col[:count] = data[:, i]
                out[nm] = col
    return out


def write_splat(path: Path, g: dict[str, np.ndarray]) -> int:
    """antimatter15 .splat: per gaussian position f32×3, scale f32×3 (linear), RGBA u8×4, rotation u8×4
    (w, x, y, z mapped from [-1, 1] to [0, 255]); rows sorted by importance (size × opacity, descending)."""
    n = g["means"].shape[0]
    scales = np.exp(g["scales"]).astype(np.float32)
    opac = 1 / (1 + np.exp(-g["opacities"].reshape(n)))
    rgb = np.clip(0.5 + SH_C0 * g["sh0"].reshape(n, 3), 0, 1)
    order = np.argsort(-(np.prod(scales, axis=1) * opac), kind="stable")
    q = g["quats"] / np.maximum(np.linalg.norm(g["quats"], axis=1, keepdims=True), 1e-12)
    rows = np.zeros(n, dtype=[("pos", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rot", "u1", 4)])
    rows["pos"] = g["means"][order]
    rows["scale"] = scales[order]
    rgba = np.concatenate([rgb, opac[:, None]], axis=1)[order]
    rows["rgba"] = np.clip(rgba * 255 + 0.5, 0, 255).astype(np.uint8)
    rows["rot"] = np.clip(q[order] * 128 + 128, 0, 255).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(rows.tobytes())
    tmp.replace(path)
    return path.stat().st_size


def read_splat(path: Path) -> dict[str, np.ndarray]:
    raw = np.frombuffer(Path(path).read_bytes(), dtype=[("pos", "<f4", 3), ("scale", "<f4", 3),
                                                       ("rgba", "u1", 4), ("rot", "u1", 4)])
    return {"means": raw["pos"], "scales": raw["scale"], "rgba": raw["rgba"],
            "quats": (raw["rot"].astype(np.float32) - 128) / 128}


SPZ_MAGIC = 0x5053474E  # "NGSP"
SPZ_COLOR_SCALE = 0.15  # DC coefficients are stored as 0.5 + 0.15·f_dc (room for out-of-range base colours)


def write_spz(path: Path, g: dict[str, np.ndarray]) -> int:
    """Niantic .spz version 2: a gzipped 16-byte header, then per attribute for all gaussians: positions
    (24-bit fixed point), alphas, colours (DC), log-scales, rotations (x, y, z of the w ≥ 0 unit quaternion),
    higher SH bands (coefficient-major, 5 bits for band 1 and 4 for the rest, as the reference packer).
    Coordinates are written as they are (the input frame, like splat.ply): no axis conversion."""
    import gzip
    import struct

    n = g["means"].shape[0]
    shN = g["shN"].astype(np.float32)
    k = shN.shape[1]
    degree = {0: 0, 3: 1, 8: 2, 15: 3}[k]
    extent = float(np.abs(g["means"]).max()) if n else 0.0
    frac = int(np.clip(23 - np.ceil(np.log2(extent + 1.0)), 0, 12))  # 24-bit signed range must hold the scene

    def u8(x: np.ndarray) -> np.ndarray:
        return np.clip(np.round(x), 0, 255).astype(np.uint8)

    fixed = np.round(g["means"].astype(np.float64) * (1 << frac)).astype(np.int64).reshape(-1)
    pos = np.stack([fixed & 0xFF, (fixed >> 8) & 0xFF, (fixed >> 16) & 0xFF], axis=1).astype(np.uint8)
    alphas = u8(255.0 / (1.0 + np.exp(-g["opacities"].reshape(n).astype(np.float64))))
    colors = u8(g["sh0"].reshape(n, 3) * (SPZ_COLOR_SCALE * 255.0) + 127.5)
    scales = u8((g["scales"].astype(np.float64) + 10.0) * 16.0)
    q = g["quats"].astype(np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    q = np.where(q[:, :1] < 0, -q, q)  # w >= 0, so w is implied by x, y, z
    rots = u8(q[:, 1:] * 127.5 + 127.5)
    sh = np.zeros((n, k, 3), np.uint8)
    if k:
        qs = np.round(shN * 128.0 + 128.0)
        for lo, hi, bucket in ((0, min(3, k), 8), (3, k, 16)):
            if hi > lo:
                b = qs[:, lo:hi]
                sh[:, lo:hi] = np.clip((b + bucket // 2) // bucket * bucket, 0, 255).astype(np.uint8)
    body = b"".join([struct.pack("<IIIBBBB", SPZ_MAGIC, 2, n, degree, frac, 0, 0), pos.tobytes(),
                     alphas.tobytes(), colors.tobytes(), scales.tobytes(), rots.tobytes(), sh.tobytes()])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(gzip.compress(body, compresslevel=6, mtime=0))
    tmp.replace(path)
    return path.stat().st_size


def read_spz(path: Path) -> dict[str, np.ndarray]:
    """Decodes a version-2 .spz into the trainer's parameterisation (means, log-scales, wxyz quats,
    opacity logits, sh0 [N,1,3], shN [N,K,3])."""
    import gzip
    import struct

    raw = gzip.decompress(Path(path).read_bytes())
    magic, version, n, degree, frac, _flags, _ = struct.unpack_from("<IIIBBBB", raw)
    if magic != SPZ_MAGIC or version != 2:
        raise ValueError(f"not a version-2 .spz (magic {magic:#x}, version {version})")
    k = {0: 0, 1: 3, 2: 8, 3: 15}[degree]
    off = 16

    def take(count: int) -> np.ndarray:
        nonlocal off
        a = np.frombuffer(raw, np.uint8, count, off)
        off += count
        return a

    p = take(n * 9).reshape(-1, 3).astype(np.int64)
    fixed = p[:, 0] | (p[:, 1] << 8) | (p[:, 2] << 16)
    fixed = np.where(fixed & 0x800000, fixed - (1 << 24), fixed)
    means = (fixed.astype(np.float64) / (1 << frac)).reshape(n, 3).astype(np.float32)
    a = take(n).astype(np.float64) / 255.0
    opac = np.log(np.clip(a, 1e-6, 1 - 1e-6) / np.clip(1 - a, 1e-6, 1)).astype(np.float32)
    sh0 = ((take(n * 3).reshape(n, 1, 3) / 255.0 - 0.5) / SPZ_COLOR_SCALE).astype(np.float32)
    scales = (take(n * 3).reshape(n, 3) / 16.0 - 10.0).astype(np.float32)
    xyz = take(n * 3).reshape(n, 3) / 127.5 - 1.0
    w = np.sqrt(np.clip(1.0 - (xyz ** 2).sum(1, keepdims=True), 0.0, 1.0))
    quats = np.concatenate([w, xyz], axis=1).astype(np.float32)
    shN = ((take(n * k * 3).reshape(n, k, 3).astype(np.float32) - 128.0) / 128.0)
    return {"means": means, "scales": scales, "quats": quats, "opacities": opac, "sh0": sh0, "shN": shN}


def export_all(out_dir: Path, g: dict[str, np.ndarray], scene: Any) -> dict[str, int]:
    ex = out_dir / "exports"
    gi = to_input_frame(g, scene.to_input)
    sizes = {"splat.ply": write_ply(ex / "splat.ply", gi), "scene.splat": write_splat(ex / "scene.splat", gi),
             "scene.spz": write_spz(ex / "scene.spz", gi)}
    return sizes  # cameras.json is the pipeline's (one writer for every method)
