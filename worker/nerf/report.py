"""After training: the final held-out evaluation and the metrics document (eval/metrics.json)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from worker.context import StageContext
from worker.errors import Warning_
from worker.evaluate import evaluate_views
from worker.nerf import kernels
from worker.nerf.config import NerfConfig
from worker.nerf.data import HeldOut
from worker.nerf.model import Model
from worker.scene import Scene
from worker.training import load_average, peak_rss_bytes


def curve_point(state: dict[str, Any], psnr: float) -> dict[str, Any]:
    """A point of the held-out PSNR curve at the loop's state now."""
    return {"t": round(state["train_time"], 2), "step": state["step"], "psnr": round(psnr, 3)}


def final_evaluation(model: Model, scene: Scene, out_dir: Path, cfg: NerfConfig, held: HeldOut,
                     state: dict[str, Any]) -> dict[str, Any]:
    """The curve's last point (unless an evaluation at this step made it), then the test views (at most
    eval_max_views, evenly spaced) rendered under eval/renders and scored."""
    if held and (not state["curve"] or state["curve"][-1]["step"] != state["step"]):
        state["curve"].append(curve_point(state, held.psnr(model)))
    test_cams = scene.test
    n = cfg.eval.eval_max_views
    if n and len(test_cams) > n:
        test_cams = test_cams[:: max(1, len(test_cams) // n)][:n]
    if not test_cams:
        return {"psnr": None, "ssim": None, "n_views": 0, "views": [], "render_seconds": 0.0}
    return evaluate_views(model.render, scene, out_dir, cameras=test_cams)


def metrics_document(cfg: NerfConfig, model: Model, state: dict[str, Any], ev: dict[str, Any], *, stopped: str,
                     weights: Path, run: dict[str, Any]) -> dict[str, Any]:
    """eval/metrics.json's figures before the exports: quality, cost, the curve, the model's size and config.
    run: device, threads, val_views, masked_pixels, resumed_from (None: a fresh run)."""
    train_seconds = state["train_time"]
    field = model.field
    metrics: dict[str, Any] = {
        "method": "nerf",
        "preset": cfg.preset,
        "psnr": ev["psnr"], "ssim": ev["ssim"], "n_views": ev["n_views"], "views": ev["views"],
        "render_seconds": ev["render_seconds"],
        "train_seconds": train_seconds, "steps": state["step"], "stopped_because": stopped,
        "samples_per_second": state["samples"] / max(1e-9, train_seconds), "train_samples": state["samples"],
        "peak_rss_bytes": peak_rss_bytes(), "model_bytes": weights.stat().st_size, "n_params": field.n_params(),
        "curve": state["curve"], "val_views": run["val_views"], "device": run["device"], "threads": run["threads"],
        "scene_model": model.space.kind, "contraction_radius": model.space.radius,
        "masked_pixels": run.get("masked_pixels", 0),
        "native_kernels": kernels.native() is not None,
        "hash_levels": cfg.field.n_levels, "hash_table_log2": cfg.field.log2_hashmap_size,
        "max_resolution": model.max_res, "occupancy_resolution": cfg.sampling.occupancy_resolution,
        "occupied_fraction": model.grid.occupied_fraction(),
        "config": cfg.to_dict(),
        "load_average": load_average(),
    }
    if run["resumed_from"] is not None:
        metrics["resumed_from_step"] = run["resumed_from"]
    return metrics


def warn_low_quality(ctx: StageContext, cfg: NerfConfig, psnr: float | None) -> None:
    """LOW_QUALITY when the final held-out PSNR is under the preset's floor."""
    floor = cfg.eval.min_psnr
    if psnr is not None and floor and psnr < floor:
        ctx.warn(Warning_("LOW_QUALITY", f"held-out PSNR {psnr:.2f} dB is under the preset floor {floor}"))


def metrics_summary(metrics: dict) -> str:
    keys = ("psnr", "ssim", "train_seconds", "samples_per_second", "stopped_because")
    return json.dumps({k: metrics.get(k) for k in keys})
