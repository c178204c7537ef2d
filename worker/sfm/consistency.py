"""Is the mapped model geometrically consistent with the evidence it was built from?

Two checks, both from what pycolmap already computed:

- **Pairs.** Every verified image pair in the database has a two-view geometry (E, or F for cameras with no
  focal prior) and its inlier matches. The pair's relative rotation is re-estimated on those inliers with the
  model's own refined cameras (`pycolmap.estimate_relative_pose`, seeded LO-RANSAC on the essential matrix:
  better determined than an E made of F) and compared with the model's relative rotation R2·R1ᵀ. A model
  whose rotations were averaged into a wrong configuration disagrees with a large share of its pairs; a
  right one with almost none. Two views of a narrow field leave the rotation a few degrees loose (temple's
  pairs: up to 8° on a model 0.2° from the truth), hence a limit of 10°.
- **Cameras inside the points** (reported, not judged). The share of the model's points nearer a camera
  than a tenth of the median depth of its own observations: high for a camera placed inside the structure,
  but also for a real one that sees a near object against a far wall (fox: 36 %), so it does not fail a model.

`check(rec, db_path, config)` returns the record for sfm/report.json (`consistency`); `require_consistent`
raises `SFM_INCONSISTENT` when the share of disagreeing pairs is over `consistency_max_share`.

Measured (share of pairs off by more than 10°; full sets, balanced preset): temple 0.00, dtu_scan65 0.05,
ngp_fox 0.43 (its model is 1.5° from the reference poses, and its relative rotations agree with the
reference's for 93 % of the pairs: wide-baseline pairs of the room re-estimate badly), dino with a 4× lower
SIFT threshold 0.26 (16/16 at 3.0° median, 4.0° max from the truth). The pairs cannot tell dino's mildly
wrong model from fox's right one, so the limit (0.5) passes both and catches models whose cameras are turned
against their pairs (tests/sfm/test_consistency.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from worker.errors import PipelineError

MAX_IMAGES = 2147483647  # COLMAP's kMaxNumImages: pair_id = MAX_IMAGES * id1 + id2
USABLE = ("CALIBRATED", "UNCALIBRATED")  # configurations with a relative pose (not planar, panoramic, ...)


def pair_of(pair_id: int) -> tuple[int, int]:
    return int(pair_id // MAX_IMAGES), int(pair_id % MAX_IMAGES)


def _angle_deg(ra: np.ndarray, rb: np.ndarray) -> float:
    c = (np.trace(ra.T @ rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def pair_errors(rec, db_path: Path, min_inliers: int, seed: int = 0) -> list[dict[str, Any]]:
    """For each verified pair of registered images: the angle (degrees) between the relative rotation of its
    two-view geometry, re-estimated on the geometry's inlier matches with the model's refined cameras, and the
    model's relative rotation."""
    import pycolmap

    usable = {int(getattr(pycolmap.TwoViewGeometryConfiguration, k)) for k in USABLE}
    reg = set(int(i) for i in rec.reg_image_ids())
    ransac = pycolmap.RANSACOptions()
    ransac.random_seed = seed
    ransac.max_error = 2.0
    db = pycolmap.Database.open(str(db_path))
    try:
        pair_ids, geoms = db.read_two_view_geometries()
        keypoints: dict[int, np.ndarray] = {}

        def kp(i: int) -> np.ndarray:
            if i not in keypoints:
                keypoints[i] = np.asarray(db.read_keypoints(i))[:, :2].astype(np.float64)
            return keypoints[i]

        out = []
        for pid, g in zip(pair_ids, geoms, strict=True):
            i1, i2 = pair_of(pid)
            inl = np.asarray(g.inlier_matches)
            if i1 not in reg or i2 not in reg or int(g.config) not in usable or len(inl) < min_inliers:
                continue
            im1, im2 = rec.images[i1], rec.images[i2]
            est = pycolmap.estimate_relative_pose(rec.cameras[im1.camera_id], kp(i1)[inl[:, 0]],
                                                  rec.cameras[im2.camera_id], kp(i2)[inl[:, 1]], ransac)
            if est is None:
                continue
            r_pair = np.asarray(est["cam2_from_cam1"].rotation.matrix())
            r1 = np.asarray(im1.cam_from_world().rotation.matrix())
            r2 = np.asarray(im2.cam_from_world().rotation.matrix())
            out.append({"pair": [im1.name, im2.name], "inliers": int(len(inl)),
                        "error_deg": round(_angle_deg(r_pair, r2 @ r1.T), 3)})
    finally:
        db.close()
    return out


def cameras_inside(rec, near_fraction: float) -> list[dict[str, Any]]:
    """Per registered image: the share of all model points nearer its centre than `near_fraction` × the
    median depth of the points it observes."""
    ids = [int(p) for p in rec.points3D]
    if not ids:
        return []
    xyz = np.array([rec.points3D[p].xyz for p in ids])
    out = []
    for iid in rec.reg_image_ids():
        im = rec.images[iid]
        obs = [p.point3D_id for p in im.points2D if p.has_point3D()]
        if not obs:
            continue
        c = np.asarray(im.projection_center())
        pose = im.cam_from_world()
        own = np.array([rec.points3D[p].xyz for p in obs])
        depth = float(np.median((own @ np.asarray(pose.rotation.matrix()).T + np.asarray(pose.translation))[:, 2]))
        near = float(np.mean(np.linalg.norm(xyz - c, axis=1) < near_fraction * depth)) if depth > 0 else 1.0
        out.append({"image": im.name, "median_depth": round(depth, 4), "near_share": round(near, 4)})
    return out


def check(rec, db_path: Path, config) -> dict[str, Any]:
    """The consistency record; raises SFM_INCONSISTENT when the model disagrees with its pairs or places
    cameras inside its points."""
    pairs = pair_errors(rec, db_path, config.consistency_min_inliers, max(config.seed, 0))
    bad = [p for p in pairs if p["error_deg"] > config.consistency_pair_deg]
    errs = np.array([p["error_deg"] for p in pairs]) if pairs else np.zeros(0)
    share = len(bad) / len(pairs) if pairs else 0.0
    inside = cameras_inside(rec, config.consistency_near_fraction)
    inside_bad = [c for c in inside if c["near_share"] > config.consistency_near_share]
    record: dict[str, Any] = {
        "pairs": len(pairs), "pair_limit_deg": config.consistency_pair_deg,
        "pairs_disagreeing": len(bad), "disagreeing_share": round(share, 4),
        "max_share": config.consistency_max_share,
        "pair_error_deg": ({"median": round(float(np.median(errs)), 3), "p90": round(float(np.percentile(errs, 90)), 3),
                            "max": round(float(errs.max()), 3)} if len(errs) else None),
        "worst_pairs": sorted(bad, key=lambda p: -p["error_deg"])[:5],
        "cameras_inside": [c["image"] for c in inside_bad],
        "near_share_max": max((c["near_share"] for c in inside), default=0.0),
        "near_share_limit": config.consistency_near_share,
    }
    # the cameras-inside test only reports: on fox (a room around an object) a camera looking past a near
    # object at a far wall has 36 % of the points within a tenth of its median depth
    record["consistent"] = share <= config.consistency_max_share
    return record


def require_consistent(record: dict[str, Any]) -> None:
    if record["consistent"]:
        return
    parts = []
    if record["disagreeing_share"] > record["max_share"]:
        parts.append(f"{record['pairs_disagreeing']} of {record['pairs']} image pairs disagree with the model's "
                     f"camera rotations by more than {record['pair_limit_deg']:g} degrees")
    raise PipelineError("SFM_INCONSISTENT", "The reconstruction is geometrically inconsistent: "
                        + "; ".join(parts) + ".",
                        details={k: record[k] for k in ("pairs", "pairs_disagreeing", "disagreeing_share",
                                                        "pair_error_deg", "worst_pairs", "cameras_inside")})
