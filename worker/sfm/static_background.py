"""A capture whose background stays still while the object turns (a turntable, or an object turned by hand
in front of a fixed camera) cannot be reconstructed from its photos alone: the matches that hold across
views lie on the static background, so SfM puts every camera in one place and training makes fog. Found
after matching, before mapping: in most verified pairs, most inlier matches have not moved in the image."""

from __future__ import annotations

from typing import Any

import numpy as np

from worker.errors import PipelineError

STILL_SHARE = 0.005  # a match "has not moved" under this share of the image diagonal
PAIR_STATIC = 0.6  # a pair is static when this share of its inliers has not moved
CAPTURE_STATIC = 0.5  # the capture is when this share of its verified pairs is


def still_shares(db_path: str) -> list[float]:
    """Per verified image pair: the share of its inlier matches whose keypoints lie at the same place in
    both images."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        images = {im.image_id: im for im in db.read_all_images()}
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        kps: dict[int, np.ndarray] = {}
        pair_ids, geoms = db.read_two_view_geometries()
        out = []
        for pid, g in zip(pair_ids, geoms, strict=True):
            m = np.asarray(g.inlier_matches)
            if len(m) < 15:
                continue
            i1, i2 = pycolmap.pair_id_to_image_pair(pid)
            for i in (i1, i2):
                if i not in kps:
                    kps[i] = np.asarray(db.read_keypoints(i))[:, :2]
            cam = cams[images[i1].camera_id]
            diag = float(np.hypot(cam.width, cam.height))
            d = np.linalg.norm(kps[i1][m[:, 0]] - kps[i2][m[:, 1]], axis=1)
            out.append(float(np.mean(d < STILL_SHARE * diag)))
        return out
    finally:
        db.close()


def check_static_background(db_path: str, has_masks: bool, uses_masks: bool) -> dict[str, Any]:
    """The report's `static_background` entry; fails STATIC_BACKGROUND where the capture is one (masks used
    in matching are the cure, so a run that already uses them is let through)."""
    shares = still_shares(db_path)
    static = [s for s in shares if s >= PAIR_STATIC]
    rep = {"pairs": len(shares), "static_pairs": len(static),
           "median_still_share": round(float(np.median(shares)), 4) if shares else None}
    if shares and len(static) >= CAPTURE_STATIC * len(shares) and not uses_masks:
        hint = ("The masks you uploaded can fix this: run again with the SfM option use_masks=true."
                if has_masks else
                "Upload a mask per photo (a masks/ folder, or images with an alpha channel) that keeps only the "
                "object, or photograph the object by moving the camera around it instead of turning it.")
        raise PipelineError(
            "STATIC_BACKGROUND",
            f"In {len(static)} of {len(shares)} matched photo pairs most matches lie on a background that "
            "does not move: the object turns in front of a fixed camera, so the photos cannot be posed "
            "around it.", hint=hint, details=rep)
    return rep
