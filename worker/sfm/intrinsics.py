"""Whether a reconstruction keeps a refined principal point, or has it fixed at the image centre.

With few views or a narrow field of view, the principal point and the radial distortion trade off against
the rotations at almost the same reprojection error: a refined principal point can wander (on a 560x420
crop of 16 dtu_scan65 views it went 37 px right of the centre, the truth being 12 px right, and the median
rotation error doubled to 1.5 deg). It is a wrong model unless the data ask for it. So, after mapping with
the principal point refined, two bundle adjustments start from the mapped model: one refines it (A), one
fixes it at the centre (B). A is kept only when

  - it lowers the reprojection error measurably: a likelihood-ratio test, T = n_points * ((e_B / e_A)^2 - 1)
    with e the mean reprojection error (robust to the outliers that dominate an RMS) and the 3D points as
    the independent units (a track's observations share its point), against chi-square with 2 degrees of
    freedom per camera at p = `pp_significance` (13.8 for one camera at 0.001); and
  - its intrinsics are plausible: principal point within `pp_max_offset` of the width / height from the
    centre, focal within `focal_prior_tolerance` of the EXIF prior where there is one;

otherwise B. Measured (T; median rotation error against ground truth, A vs B):
temple 45 (0.19 vs 0.83 deg): refined; dtu_scan65 (49 views) 36 (0.23 vs 0.66 deg): refined;
dtu_scan65 crop 560x420 3.0 (1.47 vs 0.67 deg): fixed; crop 480x360 0.7 (0.95 vs 0.81 deg): fixed.
A relative drop in mean error does not separate these (0.53 % on dtu, where refining is right, 0.28 % on
the crop, where it is wrong); the test does, by 2.6x and 4.6x. Four cases calibrate it: a rule, not a proof.
"""

from __future__ import annotations

from typing import Any


def _centre(cam) -> tuple[float, float]:
    return cam.width / 2.0, cam.height / 2.0


def _pp_indices(cam) -> tuple[int, int]:
    idx = list(cam.principal_point_idxs())
    return int(idx[0]), int(idx[1])


def assess_camera(cam, focal_prior: float | None, max_offset: float, focal_tol: float) -> dict[str, Any]:
    """The camera's intrinsics and whether they are plausible: principal point within max_offset (a
    fraction of the width / height) of the centre, focal within focal_tol (relative) of the prior."""
    ix, iy = _pp_indices(cam)
    cx, cy = float(cam.params[ix]), float(cam.params[iy])
    ox, oy = _centre(cam)
    off = [(cx - ox) / cam.width, (cy - oy) / cam.height]
    focal = float(cam.mean_focal_length())
    why = []
    if max(abs(off[0]), abs(off[1])) > max_offset:
        why.append(f"principal point {max(abs(off[0]), abs(off[1])):.1%} of the image size from the centre "
                   f"(> {max_offset:.0%})")
    if focal_prior:
        rel = focal / focal_prior - 1.0
        if abs(rel) > focal_tol:
            why.append(f"focal {focal:.1f} px is {rel:+.1%} from the EXIF prior {focal_prior:.1f} px "
                       f"(> {focal_tol:.0%})")
    return {"camera_id": int(cam.camera_id), "size": [int(cam.width), int(cam.height)], "focal": focal,
            "focal_prior": focal_prior, "principal_point": [cx, cy], "pp_offset": [round(o, 5) for o in off],
            "plausible": not why, "why": why}


def _bundle_adjust(rec, refine_pp: bool, threads: int, token=None) -> None:
    import pycolmap

    o = pycolmap.BundleAdjustmentOptions()
    o.refine_principal_point = refine_pp
    o.print_summary = False
    # as the global mapper's own bundle adjustment
    o.ceres.loss_function_type = pycolmap.LossFunctionType.HUBER
    o.ceres.use_gpu = False
    o.ceres.solver_options.num_threads = threads
    pycolmap.bundle_adjustment(rec, o, cancellation_token=token)


def _centred(rec):
    import pycolmap

    out = pycolmap.Reconstruction(rec)
    for cam in out.cameras.values():
        ix, iy = _pp_indices(cam)
        p = cam.params.copy()
        p[ix], p[iy] = _centre(cam)
        cam.params = p
    return out


def settle_principal_point(rec, config, priors: dict[int, float | None], refine_pp: bool, threads: int,
                           token=None) -> tuple[Any, dict[str, Any]]:
    """(the reconstruction to keep, the report's `intrinsics` section). rec was mapped with the principal
    point refined when refine_pp."""
    import pycolmap

    rule = {"significance": config.pp_significance, "max_offset": config.pp_max_offset,
            "focal_prior_tolerance": config.focal_prior_tolerance,
            "auto_min_images_per_camera": 10}
    info: dict[str, Any] = {"mode": config.refine_principal_point, "rule": rule}

    def cams(r) -> list[dict[str, Any]]:
        return [assess_camera(c, priors.get(int(cid)), config.pp_max_offset, config.focal_prior_tolerance)
                for cid, c in sorted(r.cameras.items())]

    if not refine_pp:
        why = ("refine_principal_point=no" if config.refine_principal_point == "no"
               else "fewer than 10 images share a camera: too few to refine it")
        info.update(principal_point="fixed", reason=why, cameras=cams(rec))
        return rec, info
    if config.refine_principal_point == "yes":
        info.update(principal_point="refined", reason="refine_principal_point=yes (forced)", cameras=cams(rec))
        return rec, info
    a = pycolmap.Reconstruction(rec)
    _bundle_adjust(a, True, threads, token)
    b = _centred(rec)
    _bundle_adjust(b, False, threads, token)
    err_a, err_b = float(a.compute_mean_reprojection_error()), float(b.compute_mean_reprojection_error())
    stat, limit = lr_test(err_a, err_b, int(a.num_points3D()), 2 * a.num_cameras(), config.pp_significance)
    cams_a, cams_b = cams(a), cams(b)
    implausible = [w for c in cams_a for w in c["why"]]
    info.update(test={"statistic": round(stat, 3), "limit": round(limit, 3), "points": int(a.num_points3D()),
                      "dof": 2 * a.num_cameras(), "p": config.pp_significance},
                gain=round((err_b - err_a) / err_b, 5) if err_b > 0 else 0.0,
                refined={"mean_reproj_error": err_a, "cameras": cams_a},
                fixed={"mean_reproj_error": err_b, "cameras": cams_b})
    drop = f"{err_b:.4f} -> {err_a:.4f} px, T = {stat:.1f}"
    if implausible:
        info.update(principal_point="fixed", reason="refined intrinsics implausible: " + "; ".join(implausible),
                    cameras=cams_b)
        return b, info
    if stat <= limit:
        info.update(principal_point="fixed", cameras=cams_b,
                    reason=f"refining it lowers the reprojection error too little to be measurable ({drop}, "
                           f"needs > {limit:.1f})")
        return b, info
    info.update(principal_point="refined", cameras=cams_a,
                reason=f"refining it lowers the reprojection error measurably ({drop} > {limit:.1f}) and it "
                       f"stays plausible")
    return a, info


def lr_test(err_a: float, err_b: float, n_points: int, dof: int, p: float) -> tuple[float, float]:
    """(T, the chi-square limit): T = n_points ((err_b / err_a)^2 - 1), the likelihood-ratio statistic of
    the refined model A against the fixed B with the mean errors as the noise scale."""
    from scipy.stats import chi2

    if err_a <= 0 or n_points <= 0:
        return 0.0, float(chi2.isf(p, dof))
    return n_points * ((err_b / err_a) ** 2 - 1.0), float(chi2.isf(p, dof))
