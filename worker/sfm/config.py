"""SfM configuration: the options of each stage, the presets, and the held-out split."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from worker.options import option
from worker.scene import Scene


@dataclass
class SfmConfig:
    feature_max_size: int = option(1600, "long side (px) features are extracted at (0: the working copy's size)",
                                   offered=False)
    # matching cost grows with its square; 4096 suffices on every shared set
    max_features: int = option(4096, "most SIFT features extracted per image", offered=False)
    # "auto": -1 (upsampled: the many small features GLOMAP's tracks need; with 0, lund's ~2000 keypoints per
    # image gave no reconstruction) up to 1600 px long side, else 0
    first_octave: str = option("auto", "SIFT first octave: auto, -1 (upsampled) or 0", offered=False)
    peak_threshold: float = option(0.0066667, "SIFT contrast threshold (COLMAP's default 0.02/3)", offered=False)
    # "yes": extract on contrast-equalised (CLAHE) copies with a 4x lower SIFT threshold; "auto": when
    # pre-flight finds the set textureless (median FAST corners < 300). Not the default: on dino it gives more
    # keypoints but no better registration, at 20x the matching time.
    low_texture: str = option("no", "extract on contrast-equalised copies: no, yes or auto (textureless sets)",
                              offered=False)
    camera_model: str = option("SIMPLE_RADIAL", "COLMAP camera model (one camera per device + resolution + focal)",
                               offered=False)
    refine_principal_point: str = option(
        "auto", "refine the principal point: auto (when >= 10 images share a camera, kept only when it lowers "
        "the reprojection error measurably and stays plausible), yes or no", offered=False)
    pp_significance: float = option(0.001, "p-value of the likelihood-ratio test a refined principal point must "
                                    "pass to be kept (auto)", offered=False)
    pp_max_offset: float = option(0.1, "farthest a refined principal point may lie from the image centre, as a "
                                  "fraction of the width / height (auto)", offered=False)
    focal_prior_tolerance: float = option(0.2, "relative distance from the EXIF focal prior beyond which refined "
                                          "intrinsics are implausible (auto)", offered=False)
    matcher: str = option("auto", "pair selection: auto, exhaustive, sequential or retrieval", offered=False)
    exhaustive_max_images: int = option(250, "above this many images, a retrieval shortlist instead of all pairs",
                                        offered=False)
    sequential_overlap: int = option(12, "neighbours each image is matched with (sequential matcher)",
                                     offered=False)
    retrieval_neighbors: int = option(30, "shortlist size per image (retrieval matcher)", offered=False)
    guided_matching: bool = option(False, "re-match each pair guided by its two-view geometry", offered=False)
    mapper: str = option("global", "mapper: global (GLOMAP) or incremental", offered=False)
    fallback: bool = option(True, "try the other mapper when registration is under fallback_ratio",
                            offered=False)
    fallback_ratio: float = option(0.95, "registered fraction under which the other mapper is tried",
                                   offered=False)
    warn_ratio: float = option(0.8, "registered fraction under which SFM_LOW_REGISTRATION warns", offered=False)
    fail_ratio: float = option(0.4, "registered fraction under which SFM_LOW_REGISTRATION fails", offered=False)
    min_model_size: int = option(3, "fewest registered images a model may have", offered=False)
    # the consistency check (worker.sfm.consistency): off with consistency_check=False
    consistency_check: bool = option(True, "fail SFM_INCONSISTENT when the model disagrees with its image pairs",
                                     offered=False)
    consistency_pair_deg: float = option(10.0, "relative-rotation disagreement (deg) over which a pair disagrees",
                                         offered=False)
    consistency_max_share: float = option(0.5, "share of disagreeing pairs over which the model is inconsistent",
                                          offered=False)
    consistency_min_inliers: int = option(15, "fewest inlier matches a pair needs to be compared", offered=False)
    consistency_near_fraction: float = option(0.1, "a point nearer a camera than this fraction of its median "
                                              "depth counts as near it", offered=False)
    consistency_near_share: float = option(0.01, "share of all points near a camera over which it sits inside "
                                           "them", offered=False)
    seed: int = option(0, "random seed", offered=False)
    threads: int = option(0, "threads (0: the context's threads, or the free cores)", offered=False)
    undistort: bool = option(True, "undistort the images to PINHOLE cameras for training", offered=False)
    # default off: background texture helps SfM; masks still travel to the Scene, undistorted, for training
    use_masks: bool = option(False, "Restrict SfM's features to the uploaded masks (for an object turned in front "
                                    "of a still background).")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


PRESETS: dict[str, SfmConfig] = {
    "preview": SfmConfig(feature_max_size=1024, max_features=2048, fallback=False),
    "balanced": SfmConfig(),
    "quality": SfmConfig(feature_max_size=2400, max_features=8192, first_octave="-1", guided_matching=True),
}
PRESETS["auto"] = PRESETS["balanced"]
PRESETS["default"] = PRESETS["balanced"]


def assign_split(scene: Scene, eval_split: str) -> None:
    """Mark held-out views: "every-8th" (of the name-sorted cameras, index % 8 == 0, except the two ends of
    a walk: see `is_walk`), "none" (all train), "test" (keep the known split; a scene without one gets
    every-8th)."""
    if eval_split == "none":
        for c in scene.cameras:
            c.split = "train"
    elif eval_split == "every-8th":
        cams = sorted(scene.cameras, key=lambda c: c.name)
        ends = {0, len(cams) - 1} if is_walk([c.c2w_np[:3, 3] for c in cams]) else set()
        for i, c in enumerate(cams):
            c.split = "test" if i % 8 == 0 and i not in ends else "train"
    elif eval_split == "test":
        if not scene.test:
            assign_split(scene, "every-8th")
    else:
        raise ValueError(f"unknown eval split {eval_split!r}")


def is_walk(centres: list[np.ndarray]) -> bool:
    """Whether cameras in capture (name) order trace an open path: neighbours close together compared with
    the capture's spread, and the two ends far apart. A held-out view at an end of a walk is an
    extrapolation, which says nothing about the model, so those two always train."""
    if len(centres) < 8:
        return False
    c = np.asarray(centres, dtype=np.float64)
    step = float(np.median(np.linalg.norm(np.diff(c, axis=0), axis=1)))
    spread = float(np.linalg.norm(c - c.mean(0), axis=1).mean())
    ordered = step < 0.3 * spread
    return bool(ordered and np.linalg.norm(c[0] - c[-1]) > 0.5 * spread)


def config_from(preset: str | None = None, **overrides: Any) -> SfmConfig:
    base = PRESETS.get(preset or "balanced", PRESETS["balanced"])
    return replace(base, **{k: v for k, v in overrides.items() if v is not None})
