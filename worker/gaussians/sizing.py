"""How big and how long a run is, from the scene: the gaussian budget, the time budget, the scene's extent,
where the gaussians start and the background."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from worker.context import StageContext
from worker.errors import Canceled
from worker.gaussians.config import GaussiansConfig
from worker.scene import Scene


def gaussian_budget(scene: Scene, cfg: GaussiansConfig) -> tuple[int, dict[str, Any]]:
    """The gaussian count the scene gets, and what it was sized from (reported): max_gaussians where set;
    else budget_per_view × the views the model is fit to (validation views too: they rejoin training or
    inform its rules); else budget_factor × SfM points; else (no points) the preset's ceiling."""
    b = cfg.budget
    if b.max_gaussians:
        return int(b.max_gaussians), {"from": "max_gaussians"}

    def clamp(x: float) -> int:
        return int(min(b.max_budget, max(b.min_budget, x)))

    if b.budget_per_view > 0 and scene.train:
        views = len(scene.train) + len(scene.val)
        return clamp(b.budget_per_view * views), {"from": "views", "views": views, "factor": b.budget_per_view}
    n = len(scene.points)
    if n >= 100:
        return clamp(b.budget_factor * n), {"from": "sfm_points", "points": n, "factor": b.budget_factor}
    return int(b.max_budget), {"from": "max_budget"}


def time_budget(scene: Scene, cfg: GaussiansConfig) -> float:
    """Training seconds: max_seconds, or seconds_per_view × the views the model is fit to, under it."""
    b = cfg.budget
    if b.seconds_per_view > 0:
        return min(b.max_seconds, b.seconds_per_view * (len(scene.train) + len(scene.val)))
    return b.max_seconds


def scene_extent(scene: Scene) -> float:
    """1.1 × the largest camera distance from the cameras' centre: the unit of positional learning rates."""
    cs = np.stack([c.c2w_np[:3, 3] for c in scene.train or scene.cameras])
    return float(1.1 * np.linalg.norm(cs - cs.mean(0), axis=1).max()) or 1.0


def background(cfg: GaussiansConfig, scene: Scene) -> str:
    return cfg.model.background if cfg.model.background != "auto" else (scene.background or "black")


def initial_points(scene: Scene, cfg: GaussiansConfig, out_dir: Path, ctx: StageContext
                   ) -> tuple[tuple[np.ndarray, np.ndarray] | None, dict[str, Any]]:
    """Where the gaussians start (reported as metrics["init"]): the SfM points; for known poses without
    points, points triangulated from the training views' poses (cached under out_dir/points and in the
    scene's shared cache), so the model starts on the surfaces instead of in random fog; else random."""
    if len(scene.points) >= 100:
        return None, {"from": "sfm_points", "points": len(scene.points)}
    if cfg.init.init_points != "triangulate":
        return None, {"from": "random", "points": cfg.init.init_random}
    from worker.sfm.triangulate import TriangulateConfig, triangulate_known

    try:
        pts, cols, rep = triangulate_known(scene, out_dir / "points", TriangulateConfig(), ctx,
                                           cache=ctx.scene_cache)
    except (Canceled, MemoryError):
        raise
    except Exception as e:  # noqa: BLE001  (a better start is a bonus: random points still train)
        ctx.emit("log", {"message": f"triangulating points from the poses failed ({e!r}); "
                                    "starting from random points"})
        rep = {"used": False, "reason": f"failed: {type(e).__name__}: {e}"[:300]}
        pts = cols = None
    info = {k: rep.get(k) for k in ("points", "views", "pairs", "seconds", "mean_reproj_error",
                                    "mean_track_length", "reused", "reason") if rep.get(k) is not None}
    if rep.get("used"):
        return (pts, cols), {"from": "triangulated", **info}
    return None, {"from": "random", "points": cfg.init.init_random, "triangulation": info}


def pose_evidence(init: dict[str, Any]) -> float | None:
    """Mean reprojection error (px) of the points triangulated from known poses, where at least 50 were
    found (poses off by 2° triangulate fewer; none at all is no evidence)."""
    tri = init if "mean_reproj_error" in init else (init.get("triangulation") or {})
    return tri.get("mean_reproj_error") if (tri.get("points") or 0) >= 50 else None


def image_modes(cfg: GaussiansConfig, scene: Scene) -> dict[str, Any]:
    """What the `images` group's auto settings resolve to for this scene (reported as metrics["images"]).
    Photos are scenes without a known background (not synthetic renders on white or black)."""
    im = cfg.images
    photos = scene.background is None
    has_masks = any(c.mask_path for c in scene.train)
    masks = "loss" if im.masks != "off" and has_masks else "off"
    return {"photos": photos, "masks": masks, "prune_masked": bool(im.prune_masked and masks == "loss"),
            "appearance": im.appearance == "affine" or (im.appearance == "auto" and photos),
            "background_sphere": im.background_model == "sphere" or (
                im.background_model == "auto" and photos and masks == "off"),
            "prune_near": im.prune_near == "on" or (im.prune_near == "auto" and photos)}
