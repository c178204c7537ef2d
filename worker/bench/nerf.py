"""`photofield bench nerf`: the NeRF method on lego 400×400 (all 200 test views), per preset: held-out PSNR/SSIM,
train seconds, training samples/s against the ~1-2 M samples/s fp32 limit estimate of 2 CPU cores, the
PSNR-vs-time curve, ONNX parity figures and the mesh's face count and time.

Writes OUT/nerf_bench.json, OUT/nerf_bench.csv, OUT/nerf_curve.png, and each run's full output under
OUT/runs/PRESET/ (metrics.json, renders, exports).
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from worker.bench.common import machine_info, save_chart
from worker.context import StageContext, write_json
from worker.datasets import datasets_dir

TARGETS = {"preview": {"psnr": 23.0, "train_seconds": 120.0}, "balanced": {"psnr": 28.0, "train_seconds": 600.0}}
LIMIT_SAMPLES_PER_S = (1.0e6, 2.0e6)  # issue 5: fp32 limit estimate for 2 cores, 64-wide MLP + encoding


def _quick_scene():
    from worker.scene import Scene, load_transforms

    full = load_transforms(datasets_dir() / "nerf_synthetic_lego")
    train = full.train[::5]
    test = full.test[::40]
    return Scene(cameras=[c.scaled(0.5) for c in train + test], to_input=full.to_input,
                 background=full.background, radius=full.radius, source=full.source)


def run_nerf_bench(out_dir: Path, quick: bool = False, presets: tuple[str, ...] = ("preview", "balanced"),
                   threads: int | None = None, options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train each preset on lego and collect its figures. quick: 20 train / 5 test views at 200×200 and a
    30 s budget (a smoke run of the whole path, not the benchmark)."""
    if isinstance(presets, str):  # the CLI's --presets a,b
        presets = tuple(p for p in presets.split(",") if p)
    import worker.nerf as nerf
    from worker.context import free_cores
    from worker.scene import load_transforms

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    threads = threads or min(2, free_cores())
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    scene = _quick_scene() if quick else load_transforms(datasets_dir() / "nerf_synthetic_lego")
    rows = []
    for preset in presets:
        run_dir = out_dir / "runs" / preset
        ctx = StageContext(out_dir=run_dir, threads=threads, resume=False,
                           on_event=lambda k, d, p=preset: _log(p, k, d))
        opts = dict(options or {})
        if quick:
            opts.setdefault("max_seconds", 30)
            opts.setdefault("eval_every_seconds", 10)
        t0 = time.perf_counter()
        m = nerf.train(scene, run_dir, preset, opts, ctx)
        wall = time.perf_counter() - t0
        onnx = m.get("onnx_check") or {}
        mesh = m.get("mesh") or {}
        tgt = TARGETS.get(preset, {})
        rows.append({
            "preset": preset, "psnr": m["psnr"], "ssim": m["ssim"], "n_views": m["n_views"],
            "train_seconds": m["train_seconds"], "steps": m["steps"], "stopped_because": m["stopped_because"],
            "samples_per_second": m["samples_per_second"],
            "fraction_of_limit_low": m["samples_per_second"] / LIMIT_SAMPLES_PER_S[1],
            "fraction_of_limit_high": m["samples_per_second"] / LIMIT_SAMPLES_PER_S[0],
            "render_seconds": m["render_seconds"], "render_seconds_per_view": m["render_seconds"] / max(1, m["n_views"]),
            "peak_rss_bytes": m["peak_rss_bytes"], "model_bytes": m["model_bytes"], "n_params": m["n_params"],
            "onnx_max_abs_diff": onnx.get("max_abs_diff"), "onnx_ok": onnx.get("ok"),
            "onnx_render_psnr_diff_db": onnx.get("render_psnr_diff_db"),
            "mesh_faces": mesh.get("faces"), "mesh_seconds": mesh.get("seconds"),
            "wall_seconds": wall, "threads": threads, "quick": quick,
            "target_psnr": tgt.get("psnr"), "target_train_seconds": tgt.get("train_seconds"),
            "meets_target": (None if not tgt or quick else bool(m["psnr"] >= tgt["psnr"]
                                                                and m["train_seconds"] <= tgt["train_seconds"])),
            "curve": m["curve"],
        })
    result = {"suite": "nerf", "dataset": "nerf_synthetic_lego" + (" (quick subset)" if quick else ""),
              "limit_samples_per_second": LIMIT_SAMPLES_PER_S, "machine": machine_info(), "runs": rows,
              "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    write_json(out_dir / "nerf_bench.json", result)
    with (out_dir / "nerf_bench.csv").open("w", newline="") as f:
        keys = [k for k in rows[0] if k != "curve"] if rows else []
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: r[k] for k in keys})
    _plot(rows, out_dir / "nerf_curve.png")
    return result


def mesh_vs_gaussians(mesh_path: Path, splat_ply: Path, min_opacity: float = 0.5) -> dict[str, Any]:
    """Sanity check of a NeRF mesh against a gaussians job on the same scene (both in the input frame):
    distances from the opaque gaussians' centres to the nearest mesh surface point, and back from mesh
    vertices to the nearest centre, relative to the mesh's bounding-box diagonal."""
    import numpy as np
    import trimesh
    from scipy.spatial import cKDTree

    from worker.gaussians.export import read_ply

    mesh = trimesh.load(mesh_path, force="mesh")
    g = read_ply(splat_ply)
    xyz = np.stack([g["x"], g["y"], g["z"]], 1).astype(np.float64)
    xyz = xyz[1 / (1 + np.exp(-g["opacity"])) >= min_opacity]
    surface, _ = trimesh.sample.sample_surface(mesh, 200_000, seed=0)
    diag = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    d_g = cKDTree(surface).query(xyz)[0] / diag
    d_m = cKDTree(xyz).query(np.asarray(mesh.vertices))[0] / diag
    return {"mesh": str(mesh_path), "gaussians": str(splat_ply), "mesh_faces": int(len(mesh.faces)),
            "opaque_gaussians": int(len(xyz)), "bbox_diagonal": diag,
            "gaussians_to_mesh_median_rel": float(np.median(d_g)), "gaussians_to_mesh_p90_rel": float(np.percentile(d_g, 90)),
            "mesh_to_gaussians_median_rel": float(np.median(d_m)), "mesh_to_gaussians_p90_rel": float(np.percentile(d_m, 90))}


def _log(preset: str, kind: str, data: dict) -> None:
    if kind == "progress" and data.get("metrics", {}).get("psnr") is not None:
        print(f"[nerf {preset}] step {data['metrics'].get('step')} psnr {data['metrics']['psnr']:.2f}",
              file=sys.stderr, flush=True)


def _plot(rows: list[dict], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except Exception:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    for r in rows:
        c = r["curve"]
        if c:
            ax.plot([p["t"] for p in c], [p["psnr"] for p in c], marker="o", label=f"{r['preset']} (held-out subset)")
        ax.scatter([r["train_seconds"]], [r["psnr"]], marker="*", s=120, label=f"{r['preset']} final, all test views")
    save_chart(fig, ax, path, "train seconds", "PSNR (dB)", dpi=120, legend=7)


if __name__ == "__main__":  # python -m worker.bench.nerf OUT [--quick] [preset ...]
    args = sys.argv[1:]
    if args and args[0] == "--mesh-check":  # python -m worker.bench.nerf --mesh-check MESH SPLAT_PLY OUT_JSON
        res = mesh_vs_gaussians(Path(args[1]), Path(args[2]))
        write_json(Path(args[3]), res)
        print(json.dumps(res, indent=1))
        raise SystemExit(0)
    quick = "--quick" in args
    args = [a for a in args if a != "--quick"]
    out = Path(args[0]) if args else Path("bench_out/nerf")
    ps = tuple(args[1:]) or ("preview", "balanced")
    res = run_nerf_bench(out, quick=quick, presets=ps)
    print(json.dumps([{k: v for k, v in r.items() if k != "curve"} for r in res["runs"]], indent=1))
