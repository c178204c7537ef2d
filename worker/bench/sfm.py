"""`photofield bench sfm`: SfM accuracy against ground truth (temple, dino, dtu_scan65), registration on
the other shared sets, wall time per stage; optionally COLMAP's own CLI side by side.

Accuracy after a similarity (Sim(3), Umeyama) alignment of the estimated camera centres to the GT ones:
rotation error per camera (degrees) and centre error relative to the GT cameras' spread (RMS distance of the
GT centres from their centroid)."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import time

# Load the system libz before pycolmap: pycolmap's extension carries its own zlib symbols, and a libz.so.1
# first loaded as *its* dependency binds deflateInit2_ to them, so every later PNG write (cv2, Pillow)
# aborts in deflateEnd ("free(): invalid pointer"). Python's zlib module loads libz.so.1 cleanly first.
import zlib  # noqa: F401  (see above)
from pathlib import Path
from typing import Any

import numpy as np

from worker.bench.common import machine_info
from worker.datasets import datasets_dir

# ------------------------------------------------------------------------------------------- ground truth


def load_middlebury_par(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """{image name: {K, R, t}} from a Middlebury *_par.txt (P = K [R | t], world -> camera)."""
    lines = Path(path).read_text().split("\n")
    n = int(lines[0].split()[0])
    out = {}
    for line in lines[1:n + 1]:
        parts = line.split()
        v = np.array([float(x) for x in parts[1:22]])
        out[parts[0]] = {"K": v[:9].reshape(3, 3), "R": v[9:18].reshape(3, 3), "t": v[18:21]}
    return out


def load_dtu_cameras(npz_path: Path, names: list[str] | None = None) -> dict[str, dict[str, np.ndarray]]:
    """{image name: {K, R, t}} from an IDR/NeuS cameras.npz (world_mat_i = K [R | t]); names default to
    000000.png ... in index order."""
    import cv2

    d = np.load(npz_path)
    n = len([k for k in d.files if k.startswith("world_mat_") and not k.startswith("world_mat_inv")])
    out = {}
    for i in range(n):
        P = d[f"world_mat_{i}"][:3, :4].astype(np.float64)
        K, Rc, c, *_ = cv2.decomposeProjectionMatrix(P)
        K = K / K[2, 2]
        C = (c[:3] / c[3]).ravel()
        R = Rc
        t = -R @ C
        name = names[i] if names else f"{i:06d}.png"
        out[name] = {"K": K, "R": R, "t": t}
    return out


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """s, R, t minimising |dst - (s R src + t)|² (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var_s = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / max(var_s, 1e-18))
    t = mu_d - s * R @ mu_s
    return s, R, t


def compare_to_gt(est: dict[str, np.ndarray], gt: dict[str, dict[str, np.ndarray]],
                  focals: dict[str, float] | None = None) -> dict[str, Any]:
    """est: {name: 4×4 c2w (OpenCV axes, any similarity frame)}. Returns registered/total, rotation and
    centre errors after Sim(3) alignment of the centres, per-camera errors, and focal error if given."""
    common = sorted(set(est) & set(gt))
    res: dict[str, Any] = {"registered": len(common), "total": len(gt),
                           "missing": sorted(set(gt) - set(est))}
    if len(common) < 3:
        res.update(rot_err_median_deg=float("nan"), rot_err_max_deg=float("nan"),
                   centre_err_median_rel=float("nan"), centre_err_max_rel=float("nan"))
        return res
    C_est = np.stack([np.asarray(est[n])[:3, 3] for n in common])
    C_gt = np.stack([-gt[n]["R"].T @ gt[n]["t"] for n in common])
    s, R, t = umeyama(C_est, C_gt)
    aligned = (s * (R @ C_est.T)).T + t
    spread = float(np.sqrt(((C_gt - C_gt.mean(0)) ** 2).sum(1).mean()))
    cerr = np.linalg.norm(aligned - C_gt, axis=1) / max(spread, 1e-12)
    rerr = []
    for n in common:
        R_c2w_est = R @ np.asarray(est[n])[:3, :3]
        R_c2w_gt = gt[n]["R"].T
        dR = R_c2w_gt.T @ R_c2w_est
        rerr.append(float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))))
    rerr_a = np.array(rerr)
    res.update(rot_err_median_deg=float(np.median(rerr_a)), rot_err_max_deg=float(rerr_a.max()),
               rot_err_mean_deg=float(rerr_a.mean()),
               centre_err_median_rel=float(np.median(cerr)), centre_err_max_rel=float(cerr.max()),
               per_camera={n: {"rot_deg": round(r, 4), "centre_rel": round(float(c), 5)}
                           for n, r, c in zip(common, rerr, cerr, strict=True)})
    if focals:
        ferr = [abs(focals[n] - gt[n]["K"][0, 0]) / gt[n]["K"][0, 0] for n in common if n in focals]
        if ferr:
            res["focal_err_median_rel"] = float(np.median(ferr))
    return res


def reconstruction_poses(rec) -> dict[str, np.ndarray]:
    """Image name → camera-to-world 4×4 of each registered image of a pycolmap reconstruction."""
    est = {}
    for iid in rec.reg_image_ids():
        im = rec.images[iid]
        w2c = np.eye(4)
        w2c[:3, :4] = im.cam_from_world().matrix()
        est[Path(im.name).name] = np.linalg.inv(w2c)
    return est


def scene_poses(scene) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """({name: c2w}, {name: fx}) of a Scene, in its (normalised) frame; fx rescaled to the source size is
    left to the caller (undistortion keeps the working copy's scale here)."""
    return ({c.name: c.c2w_np for c in scene.cameras}, {c.name: float(c.fx) for c in scene.cameras})


# ------------------------------------------------------------------------------------------------- cases

def _cases(quick: bool) -> list[dict[str, Any]]:
    D = datasets_dir()
    gt_cases = [
        {"name": "temple", "input": D / "middlebury_templeSparseRing",
         "gt": lambda: load_middlebury_par(D / "middlebury_templeSparseRing" / "templeSR_par.txt"),
         "target": {"registered": 16, "rot_deg": 0.5, "centre_rel": 0.01}},
        {"name": "dino", "input": D / "middlebury_dinoSparseRing",
         "gt": lambda: load_middlebury_par(D / "middlebury_dinoSparseRing" / "dinoSR_par.txt"),
         "target": {"registered": 14, "rot_deg": 1.0, "or_code": "SFM_LOW_REGISTRATION"}},
        {"name": "dtu_scan65", "input": D / "dtu_scan65" / "image",
         "gt": lambda: load_dtu_cameras(D / "dtu_scan65" / "cameras.npz"),
         "target": {"registered": 49, "rot_deg": 0.3}},
    ]
    reg_cases = [
        {"name": "opensfm_lund", "input": D / "opensfm_lund" / "images", "target": {"registered": 29}},
        {"name": "sceaux_castle", "input": D / "sceaux_castle" / "images"},
        {"name": "ngp_fox", "input": D / "ngp_fox" / "images"},
        {"name": "beer_can", "input": D / "beer_can_colmap" / "images"},
        {"name": "hard_british_museum", "input": D / "hard_british_museum_internet" / "images"},
        {"name": "hard_sacre_coeur", "input": D / "hard_sacre_coeur_internet" / "mapping"},
        {"name": "hard_cake_8views", "input": D / "hard_cake_8views" / "images"},
    ]
    if quick:
        return [gt_cases[0], reg_cases[0]]
    return gt_cases + reg_cases


def run_case(case: dict[str, Any], out: Path, sfm_config=None, threads: int = 0) -> dict[str, Any]:
    from worker.context import StageContext
    from worker.errors import PipelineError
    from worker.ingest import IngestConfig, ingest
    from worker.sfm import PRESETS, run_sfm

    cfg = sfm_config or PRESETS["balanced"]
    ctx = StageContext(out_dir=out, threads=threads or max(1, min(os.cpu_count() or 1, 16)))
    row: dict[str, Any] = {"dataset": case["name"]}
    t0 = time.perf_counter()
    try:
        ing = ingest(case["input"], out / "ingest", IngestConfig(), ctx)
        row["ingest_s"] = round(time.perf_counter() - t0, 2)
        row["total_images"] = len(ing.images)
        row["preflight"] = sorted({w.code for w in ing.warnings})
        scene = run_sfm(ing, out / "sfm", cfg, ctx)
        row["status"] = "ok"
    except PipelineError as e:
        row["status"] = e.code
        row["error"] = e.message
        scene = None
    row["wall_s"] = round(time.perf_counter() - t0, 2)
    rep_path = out / "sfm" / "report.json"
    if rep_path.exists():
        rep = json.loads(rep_path.read_text())
        row.update(registered=rep.get("registered", 0), total=rep.get("total"), matcher=rep.get("matcher"),
                   mapper=rep.get("mapper"), mean_reproj_px=rep.get("mean_reproj_error"),
                   components=rep.get("components"), timings=rep.get("timings", {}),
                   cpu_seconds=rep.get("cpu_seconds", {}),
                   mapping_attempts=[(a["mapper"], a["registered"]) for a in rep.get("mapping", [])])
        row["warnings"] = sorted({w["code"] for w in rep.get("warnings", [])})
    if "gt" in case:
        gt = case["gt"]()
        if scene is not None:
            poses, focals = scene_poses(scene)
            row["gt"] = compare_to_gt(poses, gt, focals)
        else:
            row["gt"] = {"registered": 0, "total": len(gt)}
    if "target" in case:
        row["target"] = case["target"]
        row["meets_target"] = _meets(row, case["target"])
    return row


def _meets(row: dict[str, Any], target: dict[str, Any]) -> bool:
    if target.get("or_code") and row.get("status") == target["or_code"]:
        return True  # an honest failure is an accepted answer
    g = row.get("gt", {})
    reg = g.get("registered", row.get("registered", 0)) if g else row.get("registered", 0)
    ok = reg >= target.get("registered", 0)
    if "rot_deg" in target:
        ok = ok and g.get("rot_err_median_deg", 1e9) <= target["rot_deg"]
    if "centre_rel" in target:
        ok = ok and g.get("centre_err_median_rel", 1e9) <= target["centre_rel"]
    return bool(ok)


# ----------------------------------------------------------------------------------------- COLMAP CLI


def run_colmap_cli(case: dict[str, Any], out: Path, threads: int, timeout: float | None = None) -> dict[str, Any]:
    """COLMAP's `automatic_reconstructor` on the same images (when the `colmap` binary is installed; Debian's
    package is `colmap`). Killed after `timeout` s (PHOTOFIELD_COLMAP_TIMEOUT, default 1800)."""
    if timeout is None:
        timeout = float(os.environ.get("PHOTOFIELD_COLMAP_TIMEOUT", 1800))
    exe = shutil.which("colmap")
    if exe is None:
        return {"status": "not installed"}
    ws = out / "colmap_cli"
    shutil.rmtree(ws, ignore_errors=True)
    ws.mkdir(parents=True)
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    cmd = [exe, "automatic_reconstructor", "--workspace_path", str(ws), "--image_path", str(case["input"]),
           "--dense", "0", "--use_gpu", "0", "--num_threads", str(threads)]
    import resource

    t0 = time.perf_counter()
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
        status = "ok" if p.returncode == 0 else f"exit {p.returncode}"
        # COLMAP exits 0 even when the mapper gives up: keep its verdict lines for the report
        said = [ln.strip() for ln in (p.stdout + p.stderr).splitlines()
                if "=>" in ln and ("No good" in ln or "failed" in ln.lower()) or ln.startswith("ERROR")]
    except subprocess.TimeoutExpired:
        status = "timeout"
        said = []
    wall = time.perf_counter() - t0
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    res: dict[str, Any] = {"status": status, "wall_s": round(wall, 2), "registered": 0,
                           "cpu_s": round(c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime, 2),
                           "messages": sorted(set(said))[:5]}
    import pycolmap

    best = None
    for sub in sorted((ws / "sparse").glob("*")) if (ws / "sparse").exists() else []:
        try:
            r = pycolmap.Reconstruction(str(sub))
        except Exception:  # noqa: BLE001
            continue
        if best is None or r.num_reg_images() > best.num_reg_images():
            best = r
    if best is not None:
        res["registered"] = int(best.num_reg_images())
        if "gt" in case:
            g = compare_to_gt(reconstruction_poses(best), case["gt"]())
            res["rot_err_median_deg"] = g.get("rot_err_median_deg")
            res["centre_err_median_rel"] = g.get("centre_err_median_rel")
    (ws / "database.db").unlink(missing_ok=True)
    return res


# ------------------------------------------------------------------------------------------------ bench


def run_sfm_bench(out_dir: Path, quick: bool = False, colmap: bool | None = None,
                  datasets: list[str] | str | None = None) -> dict[str, Any]:
    """Run the suite; writes out_dir/sfm_bench.{csv,json,png}. Returns the JSON summary."""
    if isinstance(datasets, str):  # the CLI's --datasets a,b
        datasets = [d for d in datasets.split(",") if d]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cases = _cases(quick)
    if datasets:  # in the order given
        by_name = {c["name"]: c for c in _cases(False)}
        unknown = [d for d in datasets if d not in by_name]
        if unknown:
            raise ValueError(f"unknown datasets {unknown}; known: {', '.join(by_name)}")
        cases = [by_name[d] for d in datasets]
    threads = max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
    if os.environ.get("PHOTOFIELD_THREADS"):
        threads = max(1, min(threads, int(os.environ["PHOTOFIELD_THREADS"])))
    use_colmap = (shutil.which("colmap") is not None) if colmap is None else colmap
    rows = []
    for case in cases:
        work = out_dir / "work" / case["name"]
        row = run_case(case, work, threads=threads)
        if use_colmap:
            row["colmap_cli"] = run_colmap_cli(case, work, threads)
            if row["colmap_cli"].get("wall_s"):
                row["time_ratio_vs_colmap"] = round(row["wall_s"] / row["colmap_cli"]["wall_s"], 3)
            if row["colmap_cli"].get("cpu_s") and row.get("cpu_seconds", {}).get("total"):
                row["cpu_ratio_vs_colmap"] = round(row["cpu_seconds"]["total"] / row["colmap_cli"]["cpu_s"], 3)
        rows.append(row)
        shutil.rmtree(work / "sfm" / "images", ignore_errors=True)
        shutil.rmtree(work / "ingest", ignore_errors=True)
        summary = _write_results(out_dir, rows, quick, threads)  # after every case: partial runs still report
    return summary


def _write_results(out_dir: Path, rows: list[dict[str, Any]], quick: bool, threads: int) -> dict[str, Any]:
    import pycolmap

    summary = {"suite": "sfm", "quick": quick, "threads": threads, "pycolmap": pycolmap.__version__,
               "machine": machine_info(), "rows": rows,
               "all_targets_met": all(r.get("meets_target", True) for r in rows)}
    (out_dir / "sfm_bench.json").write_text(json.dumps(summary, indent=2, default=_default))
    _write_csv(rows, out_dir / "sfm_bench.csv")
    _chart(rows, out_dir / "sfm_bench.png")
    return summary


def summarise_workdir(out_dir: Path, quick: bool = False) -> dict[str, Any]:
    """Rebuild the results of a (possibly interrupted) run from out_dir/work/<case>/sfm: report.json, and
    the GT comparison from sparse/0 (Sim(3)-invariant, so the model's own frame serves)."""
    import pycolmap

    rows = []
    for case in _cases(False):
        work = Path(out_dir) / "work" / case["name"]
        rep_path = work / "sfm" / "report.json"
        if not rep_path.exists() or not (work / "sfm" / "sparse").exists() and "error" not in json.loads(
                rep_path.read_text()):
            continue
        rep = json.loads(rep_path.read_text())
        if "registered" not in rep or ("error" not in rep and "warnings" not in rep):
            continue  # still running
        row: dict[str, Any] = {"dataset": case["name"], "status": (rep.get("error") or {}).get("code", "ok"),
                               "registered": rep.get("registered", 0), "total": rep.get("total"),
                               "matcher": rep.get("matcher"), "mapper": rep.get("mapper"),
                               "mean_reproj_px": rep.get("mean_reproj_error"), "components": rep.get("components"),
                               "timings": rep.get("timings", {}), "cpu_seconds": rep.get("cpu_seconds", {}),
                               "wall_s": rep.get("timings", {}).get("total")}
        if "gt" in case:
            gt = case["gt"]()
            sp = work / "sfm" / "sparse" / "0"
            if row["status"] == "ok" and sp.exists():
                row["gt"] = compare_to_gt(reconstruction_poses(pycolmap.Reconstruction(str(sp))), gt)
            else:
                row["gt"] = {"registered": 0, "total": len(gt)}
        if "target" in case:
            row["target"] = case["target"]
            row["meets_target"] = _meets(row, case["target"])
        rows.append(row)
    return _write_results(Path(out_dir), rows, quick, 0)


def _default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))


CSV_FIELDS = ["dataset", "status", "registered", "total", "matcher", "mapper", "mean_reproj_px", "components",
              "rot_err_median_deg", "rot_err_max_deg", "centre_err_median_rel", "focal_err_median_rel",
              "ingest_s", "features_s", "matching_s", "mapping_s", "undistort_s", "wall_s", "sfm_cpu_s", "meets_target",
              "colmap_status", "colmap_registered", "colmap_rot_err_median_deg", "colmap_wall_s",
              "colmap_cpu_s", "time_ratio_vs_colmap", "cpu_ratio_vs_colmap"]


def _flat(r: dict[str, Any]) -> dict[str, Any]:
    t = r.get("timings", {})
    g = r.get("gt", {})
    c = r.get("colmap_cli", {})
    return {
        "dataset": r["dataset"], "status": r.get("status"), "registered": r.get("registered"),
        "total": r.get("total", r.get("total_images")), "matcher": r.get("matcher"), "mapper": r.get("mapper"),
        "mean_reproj_px": _r(r.get("mean_reproj_px"), 3), "components": r.get("components"),
        "rot_err_median_deg": _r(g.get("rot_err_median_deg"), 3), "rot_err_max_deg": _r(g.get("rot_err_max_deg"), 3),
        "centre_err_median_rel": _r(g.get("centre_err_median_rel"), 5),
        "focal_err_median_rel": _r(g.get("focal_err_median_rel"), 5), "ingest_s": r.get("ingest_s"),
        "features_s": t.get("features"), "matching_s": t.get("matching"),
        "mapping_s": round(sum(v for k, v in t.items() if k.startswith("mapping")), 3) if t else None,
        "undistort_s": t.get("undistort"), "wall_s": r.get("wall_s"),
        "sfm_cpu_s": r.get("cpu_seconds", {}).get("total"), "meets_target": r.get("meets_target"),
        "colmap_status": c.get("status"), "colmap_registered": c.get("registered"),
        "colmap_rot_err_median_deg": _r(c.get("rot_err_median_deg"), 3), "colmap_wall_s": c.get("wall_s"),
        "colmap_cpu_s": c.get("cpu_s"), "time_ratio_vs_colmap": r.get("time_ratio_vs_colmap"),
        "cpu_ratio_vs_colmap": r.get("cpu_ratio_vs_colmap"),
    }


def _r(v: Any, nd: int) -> Any:
    return None if v is None or (isinstance(v, float) and not np.isfinite(v)) else round(float(v), nd)


def _write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow(_flat(r))


def _chart(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    flat = [_flat(r) for r in rows]
    names = [f["dataset"] for f in flat]
    stages = [("ingest_s", "ingest"), ("features_s", "features"), ("matching_s", "matching"),
              ("mapping_s", "mapping"), ("undistort_s", "undistort")]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 4.8))
    bottom = np.zeros(len(flat))
    for key, label in stages:
        v = np.array([f.get(key) or 0.0 for f in flat], dtype=float)
        ax1.barh(names, v, left=bottom, label=label)
        bottom += v
    for i, f in enumerate(flat):
        ax1.text(bottom[i], i, f"  {f.get('registered') or 0}/{f.get('total') or '?'}", va="center", fontsize=8)
        if f.get("colmap_wall_s"):
            ax1.plot([f["colmap_wall_s"]], [i], "k|", markersize=14)
    ax1.set_xlabel("wall seconds per stage (| = COLMAP CLI)")
    ax1.invert_yaxis()
    ax1.legend(fontsize=8, loc="lower right")
    ax1.set_title("time and registered/total")
    gtf = [f for f in flat if f.get("rot_err_median_deg") is not None]
    if gtf:
        x = np.arange(len(gtf))
        ax2.bar(x - 0.2, [f["rot_err_median_deg"] for f in gtf], 0.4, label="rotation error median (deg)")
        ax2.bar(x + 0.2, [100 * (f["centre_err_median_rel"] or 0) for f in gtf], 0.4,
                label="centre error median (% of spread)")
        ax2.set_xticks(x, [f["dataset"] for f in gtf])
        ax2.legend(fontsize=8)
        ax2.set_title("accuracy vs ground truth (after Sim(3))")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    import sys

    quick = "--quick" in sys.argv
    names = [a for a in sys.argv[2:] if not a.startswith("--")]
    colmap_flag = True if "--colmap" in sys.argv else (False if "--no-colmap" in sys.argv else None)
    res = run_sfm_bench(Path(sys.argv[1]), quick=quick, colmap=colmap_flag, datasets=names or None)
    for r in res["rows"]:
        print(json.dumps(_flat(r)))
