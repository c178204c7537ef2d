"""Exports: field.onnx (input frame, parity-checked with onnxruntime), mesh.glb/.ply, cameras.json."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from worker.context import StageContext
from worker.errors import PipelineError
from worker.nerf.config import ExportConfig
from worker.nerf.field import OnnxField
from worker.scene import Scene


def onnx_module(model, scene: Scene) -> OnnxField:
    """The field as exported: a CPU copy on the torch path, in the input frame."""
    import copy

    f = copy.deepcopy(model.field).cpu().eval()
    f.use_native = False
    return OnnxField(f, scene.to_input, model.space).eval()


def export_onnx(model, scene: Scene, path: Path, n_check: int = 100_000, render_check: bool = True,
                seed: int = 0) -> dict[str, Any]:
    import onnxruntime as ort

    t0 = time.perf_counter()
    mod = onnx_module(model, scene)
    ex_p = torch.zeros(16, 3)
    ex_d = torch.nn.functional.normalize(torch.ones(16, 3), dim=1)
    torch.onnx.export(mod, (ex_p, ex_d), str(path), input_names=["positions", "directions"],
                      output_names=["density", "rgb"], opset_version=17, dynamo=False,
                      dynamic_axes={"positions": {0: "N"}, "directions": {0: "N"}, "density": {0: "N"},
                                    "rgb": {0: "N"}})
    export_s = time.perf_counter() - t0
    # parity on random points of the field's cube (contracted: all of space, the far shell included), mapped to
    # the input frame
    g = torch.Generator().manual_seed(seed)
    xn = model.space.from_unit(torch.rand(n_check, 3, generator=g).clamp(0.0, 0.999))
    T = torch.tensor(np.asarray(scene.to_input), dtype=torch.float32)
    pos = xn @ T[:3, :3].T + T[:3, 3]
    dirs = torch.nn.functional.normalize(torch.randn(n_check, 3, generator=g), dim=1)
    with torch.no_grad():
        d_t, c_t = mod(pos, dirs)
    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, torch.get_num_threads())
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    t1 = time.perf_counter()
    d_o, c_o = sess.run(["density", "rgb"], {"positions": pos.numpy(), "directions": dirs.numpy()})
    ort_s = time.perf_counter() - t1
    # density is unbounded above: compare it relative to its scale, colour absolutely
    dd = np.abs(d_o - d_t.numpy())
    rel = dd / np.maximum(1.0, np.abs(d_t.numpy()))
    out: dict[str, Any] = {
        "opset": 17, "n_points": n_check, "inputs": ["positions", "directions"], "outputs": ["density", "rgb"],
        "max_abs_diff_density": float(dd.max()), "max_rel_diff_density": float(rel.max()),
        "max_abs_diff_rgb": float(np.abs(c_o - c_t.numpy()).max()),
        "export_seconds": export_s, "ort_seconds": ort_s, "bytes": path.stat().st_size,
        "min_density": float(d_o.min()), "rgb_range": [float(c_o.min()), float(c_o.max())],
    }
    out["max_abs_diff"] = max(out["max_rel_diff_density"], out["max_abs_diff_rgb"])
    out["ok"] = bool(out["max_abs_diff"] <= 1e-4 and out["min_density"] >= 0)
    if render_check and scene.test:
        out.update(_render_check(model, scene, sess))
    return out


def _render_check(model, scene: Scene, sess) -> dict[str, Any]:
    """One held-out view rendered with the field evaluated by onnxruntime vs torch (same sampler)."""
    from worker.evaluate import psnr
    from worker.nerf.render import render_image
    from worker.scene import load_image

    cam = scene.test[0].scaled(0.5)
    T = np.asarray(scene.to_input, np.float64)
    s = float(np.cbrt(abs(np.linalg.det(T[:3, :3]))))
    A = torch.tensor(T[:3, :3], dtype=torch.float32)
    t = torch.tensor(T[:3, 3], dtype=torch.float32)
    space = model.space

    def ort_field(x01, dirs):
        xn = space.from_unit(x01)
        pos = (xn @ A.T + t).numpy()
        dd = (dirs @ (A / s).T).numpy()
        dens, rgb = sess.run(["density", "rgb"], {"positions": pos, "directions": dd})
        return torch.from_numpy(dens) * s, torch.from_numpy(rgb)  # input units -> normalised

    grid, args = model.render_grid(), model._infer_args()
    t0 = time.perf_counter()
    a = render_image(ort_field, cam, grid, model.dt, model.bg, **args)
    t_ort = time.perf_counter() - t0
    field = model.field
    with torch.no_grad():  # the torch graph with the same sampler (no colour skipping)
        b = render_image(lambda x, d: field(x, d), cam, grid, model.dt, model.bg, **args)
    gt = torch.from_numpy(load_image(cam, scene.background, (cam.width, cam.height)))
    pa, pb = psnr(torch.from_numpy(a), gt), psnr(torch.from_numpy(b), gt)
    return {"render_view": cam.name, "render_psnr_ort": pa, "render_psnr_torch": pb,
            "render_psnr_diff_db": abs(pa - pb), "render_ort_seconds": t_ort}


def export_mesh(model, scene: Scene, exports: Path, cfg: ExportConfig) -> dict[str, Any]:
    """Marching cubes over the occupied part of the field's linear cube (a contracted field: the cameras'
    region, not the background shell), coloured by the field, decimated to mesh_faces."""
    from worker.mesh import extract_mesh, save_mesh

    space, field = model.space, model.field

    def dens(p: np.ndarray) -> np.ndarray:
        x01 = space.to_unit(torch.from_numpy(p.astype(np.float32))).to(model.device)
        with torch.no_grad():
            return field.density_only(x01).cpu().numpy()

    def col(p: np.ndarray, d: np.ndarray) -> np.ndarray:
        x01 = space.to_unit(torch.from_numpy(p.astype(np.float32))).to(model.device)
        dt = torch.nn.functional.normalize(torch.from_numpy(d.astype(np.float32)), dim=1).to(model.device)
        with torch.no_grad():
            return field(x01, dt)[1].cpu().numpy()

    lo, hi = mesh_box(model.grid.occ, space)
    mesh, stats = extract_mesh(dens, lo.tolist(), hi.tolist(), cfg.mesh_resolution, cfg.mesh_threshold, col,
                               to_output=np.asarray(scene.to_input), max_faces=cfg.mesh_faces)
    formats = ["glb", "ply"] + (["obj"] if cfg.mesh_obj else [])
    if len(mesh.faces):
        stats["files"] = save_mesh(mesh, exports, formats)
    return stats


def mesh_box(occ: torch.Tensor, space) -> tuple[torch.Tensor, torch.Tensor]:
    """The box (scene frame) of the occupied cells in the linear part of grid space: the whole cube when
    bounded, the inner cube |u| <= 1/2 (the cameras' region) when contracted."""
    G = occ.shape[0]
    lin = 1.0 if space.kind == "bounded" else 0.5
    occ = occ.clone()
    if lin < 1.0:
        a, b = int(round(G * (1 - lin) / 2)), int(round(G * (1 + lin) / 2))
        inner = torch.zeros_like(occ)
        inner[a:b, a:b, a:b] = True
        occ &= inner
    nz = torch.nonzero(occ)
    if len(nz):
        lo = (nz.min(0).values.float() / G * 2 - 1) * space.scale
        hi = ((nz.max(0).values.float() + 1) / G * 2 - 1) * space.scale
    else:
        lo, hi = torch.full((3,), -lin * space.scale), torch.full((3,), lin * space.scale)
    return lo, hi


def write_exports(model, scene: Scene, exports: Path, cfg: ExportConfig, ctx: StageContext) -> dict[str, Any]:
    """The exports cfg asks for, under exports/: {"onnx_check": ..., "mesh": ...} for those written. A failure
    other than a PipelineError is EXPORT_FAILED."""
    exports.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {}
    try:
        if cfg.export_onnx:
            ctx.progress(1.0, "exporting ONNX")
            out["onnx_check"] = export_onnx(model, scene, exports / "field.onnx", render_check=cfg.onnx_render_check)
        if cfg.export_mesh:
            ctx.progress(1.0, "extracting mesh")
            out["mesh"] = export_mesh(model, scene, exports, cfg)
    except PipelineError:
        raise
    except Exception as e:
        raise PipelineError("EXPORT_FAILED", f"export failed: {e!r}") from e
    return out
