"""`photofield bench opensplat`: the gaussians on a real capture at OpenSplat's CPU setting (beer_can_colmap,
downscale 4, every 8th view held out, 466 s of training, the time OpenSplat 1.1.5 took for its 25.04 dB /
SSIM 0.874 on the same machine type), with the `images` group's photo mechanisms on (the default) and off.
Writes opensplat.json and opensplat.csv under --out; each run's folder under runs/."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from worker.bench.common import datasets_dir, row_from, run_or_reuse, write_rows

SETTING = {"downscale": 4, "max_seconds": 466.0, "export_mesh": False}
OPENSPLAT = {"psnr": 25.04, "ssim": 0.874, "train_seconds": 466, "version": "1.1.5"}
CONDITIONS = {
    "photos": {},
    "plain": {"appearance": "off", "background_model": "off", "prune_near": "off"},
}


def run_opensplat_bench(out: Path, quick: bool = False, keep_stale: bool = False) -> dict[str, Any]:
    setting = {**SETTING, "max_seconds": 20.0, "downscale": 16} if quick else SETTING
    rows = []
    for name, extra in CONDITIONS.items():
        run = run_or_reuse(True, lambda: (datasets_dir() / "beer_can_colmap", "every-8th"),
                           out / "runs" / f"beer_can_colmap-gaussians-balanced-{name}", "gaussians", "balanced",
                           {**setting, **extra}, keep_stale=keep_stale)
        if run is not None:
            rows.append(row_from(run, suite="opensplat", dataset="beer_can_colmap", method="gaussians",
                                 preset="balanced", condition=name, seed=0,
                                 images=(run["metrics"] or {}).get("images")))
    write_rows(out, "opensplat", rows, {"setting": setting, "opensplat": OPENSPLAT})
    return {"opensplat": OPENSPLAT,
            "rows": [{k: r.get(k) for k in ("condition", "psnr", "ssim", "train_seconds", "primitives")}
                     for r in rows]}
