"""`photofield bench gaussians`: 3DGS on lego (400×400, 100 train, all 200 test views, white background) per
preset, plus the OpenSplat comparison run at 200×200: held-out PSNR/SSIM, train seconds, gaussians, bytes,
peak RSS, per-step profile, the PSNR-vs-time curve, and the viewer's render rate (320×240).

Writes OUT/gaussians_bench.json, OUT/gaussians_bench.csv, OUT/gaussians_curve.png and each run's output under
OUT/runs/NAME/ (metrics.json, renders, exports).
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from worker.context import StageContext, write_json
from worker.datasets import datasets_dir

# issue 4 targets: (psnr, train seconds); "opensplat200" = OpenSplat CPU 29.2 dB at 200×200 in 1424 s, ÷5
TARGETS = {"preview": (25.0, 90.0), "balanced": (30.0, 600.0), "opensplat200": (29.2, 285.0)}
RUNS = {
    "preview": ("preview", {}),
    "balanced": ("balanced", {}),
    "opensplat200": ("balanced", {"resolution": 200, "max_seconds": 270.0}),
}


def _quick_scene():
    from worker.scene import Scene, load_transforms

    full = load_transforms(datasets_dir() / "nerf_synthetic_lego")
    cams = [c.scaled(0.25) for c in full.train[::5] + full.test[::40]]
    return Scene(cameras=cams, to_input=full.to_input, background=full.background, radius=full.radius,
                 source=full.source)


def _log(name: str, kind: str, data: dict[str, Any], last: dict[str, float]) -> None:
    now = time.monotonic()
    if kind == "progress" and now - last.get(name, 0.0) < 15:
        return
    last[name] = now
    m = data.get("metrics", {})
    print(f"[{name}] {kind} {data.get('progress', '')} {m}", file=sys.stderr, flush=True)


def render_fps(run_dir: Path, n_gaussians: int | None = None, seconds: float = 5.0) -> dict[str, Any]:
    """Frames per second of the viewer renderer at 320×240 on this run's checkpoint."""
    import numpy as np

    from worker.gaussians import open_renderer
    from worker.scene import Camera

    r = open_renderer(run_dir, "cpu")
    c2w = np.eye(4)
    c2w[:3, 3] = [0, 0, -3.5]
    cam = Camera("orbit", "", 320, 240, 300.0, 300.0, 160.0, 120.0, c2w.tolist(), "test")
    r.render(cam)
    frames, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        ang = frames * 0.05
        R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
        m = np.eye(4)
        m[:3, :3] = R
        m[:3, 3] = R @ np.array([0, 0, -3.5])
        cam.c2w = m.tolist()
        r.render(cam)
        frames += 1
    dt = time.perf_counter() - t0
    return {"fps_320x240": frames / dt, "frames": frames, "n_gaussians": r.n_gaussians}


def run_gaussians_bench(out_dir: Path, quick: bool = False,
                        presets: tuple[str, ...] = ("preview", "balanced", "opensplat200"),
                        threads: int | None = None, options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train each run on lego and collect its figures. quick: 20 train / 5 test views at 100×100 and a 20 s
    budget (a smoke run of the whole path, not the benchmark)."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if isinstance(presets, str):  # the CLI's --presets a,b
        presets = tuple(p for p in presets.split(",") if p)
    import worker.gaussians as gaussians
    from worker.context import free_cores
    from worker.scene import load_transforms

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    threads = threads or min(2, free_cores())
    scene = _quick_scene() if quick else load_transforms(datasets_dir() / "nerf_synthetic_lego")
    rows = []
    last: dict[str, float] = {}
    for name in presets:
        preset, extra = RUNS.get(name, (name, {}))
        run_dir = out_dir / "runs" / name
        ctx = StageContext(out_dir=run_dir, threads=threads, resume=False,
                           on_event=lambda k, d, n=name: _log(n, k, d, last))
        opts = {**extra, **(options or {})}
        if quick:
            opts["max_seconds"] = 20.0
        t0 = time.perf_counter()
        m = gaussians.train(scene, run_dir, preset, opts, ctx)
        wall = time.perf_counter() - t0
        fps = render_fps(run_dir, seconds=2.0 if quick else 5.0)
        tgt = TARGETS.get(name)
        rows.append({
            "name": name, "preset": preset, "options": opts, "psnr": m["psnr"], "ssim": m["ssim"],
            "n_views": m["n_views"], "resolution": m["resolution"], "train_seconds": m["train_seconds"],
            "steps": m["steps"], "n_gaussians": m["n_gaussians"], "model_bytes": m["model_bytes"],
            "splat_bytes": m["splat_bytes"], "peak_rss_bytes": m["peak_rss_bytes"],
            "stopped_because": m["stopped_because"], "eval_seconds": m["eval_seconds"], "wall_seconds": wall,
            "threads": threads, "quick": quick, "device": m["device"],
            "profile_ms_per_step": m["profile_ms_per_step"], "render": fps,
            "target_psnr": tgt[0] if tgt else None, "target_train_seconds": tgt[1] if tgt else None,
            "meets_target": (None if not tgt or quick else bool(m["psnr"] >= tgt[0] and m["train_seconds"] <= tgt[1])),
            "curve": m["curve"],
        })
        write_json(out_dir / "gaussians_bench.json", _report(rows, quick))
    report = _report(rows, quick)
    write_json(out_dir / "gaussians_bench.json", report)
    _write_csv(out_dir / "gaussians_bench.csv", rows)
    _plot(out_dir / "gaussians_curve.png", rows)
    return report


def _report(rows: list[dict[str, Any]], quick: bool) -> dict[str, Any]:
    from worker.bench.common import machine_info

    try:
        load = os.getloadavg()
    except OSError:
        load = None
    return {"suite": "gaussians", "dataset": "nerf_synthetic_lego", "quick": quick, "machine": machine_info(),
            "load_average": load, "runs": rows}


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    cols = ["name", "preset", "psnr", "ssim", "train_seconds", "steps", "n_gaussians", "model_bytes",
            "splat_bytes", "peak_rss_bytes", "stopped_because", "target_psnr", "target_train_seconds",
            "meets_target", "wall_seconds"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols + ["fps_320x240", "resolution"])
        for r in rows:
            w.writerow([r[c] for c in cols] + [round(r["render"]["fps_320x240"], 2), json.dumps(r["resolution"])])


def _plot(path: Path, rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from worker.bench.common import save_chart

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for r in rows:
        ts = [c["t"] for c in r["curve"]]
        ps = [c["psnr"] for c in r["curve"]]
        ax.plot(ts, ps, marker="o", ms=3, label=f"{r['name']} ({r['psnr']:.2f} dB all test views)")
        if r["target_psnr"]:
            ax.scatter([r["target_train_seconds"]], [r["target_psnr"]], marker="x", color="k")
    ax.set_title("gaussians on lego: PSNR vs time (x = targets)")
    save_chart(fig, ax, path, "train seconds (2 CPU cores)", "held-out PSNR (dB, subset)")


if __name__ == "__main__":  # pragma: no cover
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("bench-out/gaussians")
    names = tuple(sys.argv[2].split(",")) if len(sys.argv) > 2 else ("preview", "balanced", "opensplat200")
    rep = run_gaussians_bench(out, quick=os.environ.get("QUICK") == "1", presets=names)
    print(json.dumps([{k: v for k, v in r.items() if k != "curve"} for r in rep["runs"]], indent=1))
