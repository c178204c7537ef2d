"""After training: the final held-out evaluation, the exports, and metrics.json (what the run scored and
what it cost)."""

from __future__ import annotations

import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from worker.context import write_json
from worker.errors import PipelineError, Warning_
from worker.evaluate import evaluate_views
from worker.gaussians import export as gexport
from worker.gaussians.model import model_arrays
from worker.training import load_average, peak_rss_bytes

if TYPE_CHECKING:
    from worker.gaussians.trainer import Trainer

NOT_PER_STEP = ("compile", "eval", "checkpoint", "load_images")


def finish(tr: Trainer) -> dict[str, Any]:
    """Evaluates on the test views, writes the exports and eval/metrics.json, warns where the result is
    poor or some training views could not be fit, and returns the metrics."""
    scene, out = tr.scene, tr.out_dir
    t0 = time.perf_counter()
    test = [c.scaled(tr.base) if tr.base != 1 else c for c in scene.test]
    final_deg = tr.sh_degree(tr.fraction())
    ev = evaluate_views(lambda c: tr.render_np(c, final_deg), scene, out, cameras=test,
                        appearance=tr.appearance is not None) if test else {
        "psnr": None, "ssim": None, "views": [], "n_views": 0}
    eval_s = time.perf_counter() - t0
    try:
        sizes = gexport.export_all(out, model_arrays(tr.params, tr.sh_rows), scene)
    except Exception as e:  # pragma: no cover
        raise PipelineError("EXPORT_FAILED", f"export failed: {e}") from e
    mesh_stats = _export_mesh(tr, _train_cameras(tr), final_deg)
    metrics = _metrics(tr, ev, eval_s, sizes, test, final_deg)
    if mesh_stats is not None:
        metrics["mesh"] = mesh_stats
    if tr.resumed_from is not None:
        metrics["resumed_from_step"] = tr.resumed_from
    if getattr(tr, "continued", None):
        metrics["continued"] = tr.continued  # from_job, from_step, from_psnr, until (worker/gaussians/state.py)
    metrics["view_fit"] = fit = view_fit(tr.view_loss, [c.name for c in tr.views.cams])
    _warn(tr, fit, ev["psnr"])
    write_json(out / "eval" / "metrics.json", metrics)
    tr.ctx.progress(1.0, "done", step=tr.step, psnr=ev["psnr"], n_gaussians=tr.n)
    return metrics


def _train_cameras(tr: Trainer) -> list:
    """The training cameras, with their refined poses where poses were refined (also written as their own
    cameras document)."""
    cams = tr.views.cams
    if tr.poses is None:
        return cams
    from worker.pipeline import cameras_document

    cams = [replace(c, c2w=tr.poses.corrected_c2w(i).tolist()) for i, c in enumerate(cams)]
    others = [c for c in tr.scene.cameras if c.split != "train"]
    write_json(tr.out_dir / "exports" / "cameras_refined.json",
               cameras_document(replace(tr.scene, cameras=cams + others)))
    return cams


def _export_mesh(tr: Trainer, train_cams: list, degree: int) -> dict[str, Any] | None:
    x = tr.cfg.export
    if not x.export_mesh:
        return None
    from worker.gaussians.tsdf import TsdfConfig, export_tsdf_mesh

    tr.ctx.progress(1.0, "extracting mesh")
    try:
        return export_tsdf_mesh(tr.params, train_cams, np.asarray(tr.scene.to_input), tr.out_dir / "exports",
                                TsdfConfig(resolution=x.mesh_resolution, views=x.mesh_views), tr.backend, degree)
    except Exception as e:  # a mesh is a bonus: the splats are the result
        tr.ctx.warn(Warning_("EXPORT_FAILED", f"mesh extraction failed: {e!r}", severity="info"))
        return None


def _metrics(tr: Trainer, ev: dict[str, Any], eval_s: float, sizes: dict[str, int], test: list,
             final_deg: int) -> dict[str, Any]:
    cfg = tr.cfg
    prof = dict(tr.timer.total)
    steps = max(1, tr.steps_here)
    per_step = {k: v / steps * 1000 for k, v in prof.items() if k not in NOT_PER_STEP}
    d = tr.divergence
    return {
        "method": "gaussians", "preset": cfg.preset, "device": tr.backend,
        "psnr": ev["psnr"], "ssim": ev["ssim"], "n_views": ev.get("n_views", 0), "views": ev["views"],
        "train_seconds": round(tr.elapsed, 3), "eval_seconds": round(eval_s, 3),
        # CPU seconds of this process over the training steps (all threads): with the wall time it shows how
        # much of the machine the run actually got when other processes share it
        "train_cpu_seconds": round(tr.cpu_seconds, 3), "load_average": load_average(),
        "steps": tr.step, "n_gaussians": tr.n, "budget_gaussians": tr.budget, "sizing": tr.sizing,
        "init": tr.init, "val_views": tr.val_views, "val_rejoined": tr.rejoined,
        "res_switch": tr.res_gate.switch, "extension": tr.time_check.extension,
        "growth": tr.growth.record, "sh_pruning": tr.sh_pruning,
        "lr_backoff": {"returns": d.returns, "lr_mult": d.lr_mult} if d.returns else None,
        "pose_refine": {"mode": cfg.optim.pose_refine, "refined": tr.poses is not None,
                        "reproj_px": tr.pose_reproj_px,
                        **(tr.poses.summary(tr.extent) if tr.poses is not None else {})},
        "model_bytes": sizes["splat.ply"], "splat_bytes": sizes["scene.splat"], "spz_bytes": sizes["scene.spz"],
        "peak_rss_bytes": peak_rss_bytes(), "curve": tr.curve, "stopped_because": tr.stopped,
        "resolution": [test[0].width, test[0].height] if test else None, "background": tr.bg_name,
        "sh_degree": final_deg, "threads": tr.threads,
        "profile_ms_per_step": {k: round(v, 3) for k, v in sorted(per_step.items())},
        "profile_seconds": {k: round(v, 3) for k, v in sorted(prof.items())},
        "images": images_report(tr, ev),
        "config": cfg.to_dict(),
    }


def images_report(tr: Trainer, ev: dict[str, Any]) -> dict[str, Any]:
    """What the images group did: its resolved modes, the appearance transforms learnt and the held-out
    protocol's two numbers (right halves without and with a fit on the left), masked PSNR, culled counts."""
    out: dict[str, Any] = {**tr.modes, "culled": dict(tr.culled)}
    if tr.appearance is not None:
        out["appearance_transforms"] = tr.appearance.summary()
    for key in ("psnr_right", "psnr_right_fit", "psnr_masked"):
        if ev.get(key) is not None:
            out[key] = ev[key]
    return out


def _warn(tr: Trainer, fit: dict[str, Any], psnr: float | None) -> None:
    if fit["outliers"]:
        names = [o["name"] for o in fit["outliers"]]
        tr.ctx.warn(Warning_(
            "OUTLIER_VIEWS", f"{len(names)} training image(s) are reproduced far worse than the rest "
                             f"({', '.join(names[:5])}{', ...' if len(names) > 5 else ''}): they may show "
                             "something else, or their poses are off.",
            hint="Remove photos that do not show the scene, or check their poses.",
            details={"images": names, "loss": {o["name"]: o["loss"] for o in fit["outliers"]},
                     "median_loss": fit["median_loss"]}))
    if psnr is not None and psnr < tr.cfg.eval.min_psnr:
        tr.ctx.warn(Warning_("LOW_QUALITY", f"held-out PSNR {psnr:.2f} dB is under the preset's floor of "
                                            f"{tr.cfg.eval.min_psnr} dB", details={"psnr": psnr}))


def view_fit(view_loss: dict[int, tuple[float, float]], names: list[str], ratio: float = 3.0,
             mads: float = 5.0) -> dict[str, Any]:
    """Training views the model could not fit: each view's latest training loss against the others' (only
    those last trained at the same, final resolution). An outlier is over `ratio` × the median loss and over
    `mads` robust deviations above it. A photo of something else, or one whose pose is off, cannot be fit by
    the gaussians every other view agrees on; a blurred view of the scene is fit nearly as well as the rest."""
    if not view_loss:
        return {"median_loss": None, "views": 0, "outliers": []}
    final = max(sc for _, sc in view_loss.values())
    same = {i: lo for i, (lo, sc) in view_loss.items() if sc == final}
    vals = np.array(list(same.values()))
    med = float(np.median(vals))
    mad = float(np.median(np.abs(vals - med))) * 1.4826
    out = [] if len(vals) < 5 else [  # too few views to say what the rest look like
        {"name": names[i], "loss": round(lo, 5), "ratio": round(lo / max(med, 1e-12), 2)}
        for i, lo in sorted(same.items()) if lo > ratio * med and lo > med + mads * mad]
    return {"median_loss": round(med, 5), "views": len(same), "scale": final, "outliers": out}
