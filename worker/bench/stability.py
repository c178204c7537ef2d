"""`photofield bench stability`: where methods fail. Per method: seeds, image subsets, pose noise, blur in
20% of the images, one unrelated image, textureless sets. Success rate, PSNR mean ± std, failure codes.

Hard cases are synthesised in code from the known-pose lego set (never written into the repo)."""

from __future__ import annotations

import json
import shutil
from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from worker.bench.common import datasets_dir, pick, plt, row_from, run_or_reuse, write_rows

QUICK_OPTIONS = {"max_seconds": 6, "downscale": 8}


def conditions(quick: bool) -> list[dict[str, Any]]:
    if quick:
        return [{"name": "seed", "seed": 0}, {"name": "pose-noise-2deg", "noise_deg": 2.0}]
    out: list[dict[str, Any]] = [{"name": "seed", "seed": s} for s in range(5)]
    out += [{"name": f"subset-{f}", "fraction": f} for f in ("100%", "50%", "25%", "12")]
    out += [{"name": f"pose-noise-{d}deg", "noise_deg": d} for d in (0.5, 1.0, 2.0)]
    out += [{"name": "blur-20%", "blur": 0.2}, {"name": "unrelated-image", "unrelated": True}]
    out += [{"name": "textureless-dino", "images": "middlebury_dinoSparseRing"},
            {"name": "textureless-dtu", "images": "dtu_scan65/image"}]
    return out


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    return cv2.Rodrigues((axis / np.linalg.norm(axis) * np.radians(deg)).reshape(3, 1))[0]


def make_input(cond: dict[str, Any], work: Path, quick: bool, rng: np.random.Generator) -> tuple[Path, str]:
    """A dataset folder for one condition; returns (input, eval split)."""
    root = datasets_dir()
    if "images" in cond:
        return root / cond["images"], "every-8th"
    lego = root / "nerf_synthetic_lego"
    work.mkdir(parents=True, exist_ok=True)
    train = json.loads((lego / "transforms_train.json").read_text())
    test = json.loads((lego / "transforms_test.json").read_text())
    # held-out: every 8th of the 200 test views (25), enough to rank conditions at a fraction of the eval time
    train["frames"], test["frames"] = (train["frames"][:30], test["frames"][:6]) if quick else \
        (train["frames"], test["frames"][::8])
    frames = train["frames"]
    frac = cond.get("fraction")
    if frac and frac != "100%":
        n = 12 if frac == "12" else int(len(frames) * int(frac[:-1]) / 100)
        idx = np.sort(rng.choice(len(frames), n, replace=False))
        frames = [frames[i] for i in idx]
    (work / "train").mkdir(exist_ok=True)
    (work / "test").mkdir(exist_ok=True)
    out_frames = []
    blur_idx = set(rng.choice(len(frames), max(1, int(len(frames) * cond.get("blur", 0))), replace=False)) \
        if cond.get("blur") else set()
    for i, f in enumerate(frames):
        src = lego / (f["file_path"] + ".png")
        dst = work / "train" / src.name
        if i in blur_idx:
            img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(dst), cv2.GaussianBlur(img, (0, 0), 3.0))
        else:
            shutil.copyfile(src, dst)
        m = np.asarray(f["transform_matrix"], np.float64)
        if cond.get("noise_deg"):
            m[:3, :3] = _rot(rng.normal(size=3), cond["noise_deg"]) @ m[:3, :3]
        out_frames.append({**f, "file_path": f"./train/{src.stem}", "transform_matrix": m.tolist()})
    if cond.get("unrelated"):
        other = sorted((root / "hard_sacre_coeur_internet").rglob("*.jpg"))[0]
        img = cv2.resize(cv2.imread(str(other)), (400, 400), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(work / "train" / "unrelated.png"), img)
        # an unrelated photo has no right pose: give it one near a real view's (an identical one would be
        # rejected up front as duplicate cameras, which is not the condition measured here)
        m = np.asarray(frames[0]["transform_matrix"], np.float64)
        m[:3, :3] = _rot(rng.normal(size=3), 15.0) @ m[:3, :3]
        out_frames.append({"file_path": "./train/unrelated", "transform_matrix": m.tolist()})
    for f in test["frames"]:
        src = lego / (f["file_path"] + ".png")
        shutil.copyfile(src, work / "test" / src.name)
    (work / "transforms_train.json").write_text(json.dumps({**train, "frames": out_frames}))
    (work / "transforms_test.json").write_text(json.dumps(test))
    return work, "test"


def run_stability_bench(out: Path, quick: bool = False, methods: str | None = None,
                        charts_only: bool = False, keep_stale: bool = False) -> dict[str, Any]:
    """Runs the selected methods' conditions that have no finished run under out/runs (so the suite can be
    completed in parts), then summarises every finished run there."""
    chosen = pick(("gaussians", "nerf"), methods) if methods else (["gaussians"] if quick else ["gaussians", "nerf"])
    rows = []
    for method in ("gaussians", "nerf"):
        for i, cond in enumerate(conditions(quick)):
            seed = cond.get("seed", 0)
            tag = f"{method}-{cond['name']}-{seed}"
            opts = dict(QUICK_OPTIONS) if quick else {}

            def inputs(cond: dict[str, Any] = cond, tag: str = tag, i: int = i) -> tuple[Path, str]:
                return make_input(cond, out / "inputs" / tag, quick, np.random.default_rng(1000 + i))

            run = run_or_reuse(method in chosen and not charts_only, inputs, out / "runs" / tag, method, "preview",
                               opts, seed=seed, sfm_cache=out / "sfm-cache", keep_stale=keep_stale)
            if run is None:
                continue
            rows.append(row_from(run, suite="stability", dataset="nerf_synthetic_lego" if "images" not in cond
                                 else cond["images"], method=method, preset="preview", condition=cond["name"],
                                 seed=seed))
        shutil.rmtree(out / "inputs", ignore_errors=True)
    summary = summarise(rows)
    write_rows(out, "stability", rows, {"quick": quick, "summary": summary})
    chart(rows, out)
    return summary


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["method"], r["condition"])].append(r)
    out = {}
    for (method, cond), rs in groups.items():
        ok = [r for r in rs if r["status"] == "succeeded" and r.get("psnr") is not None]
        ps = np.array([r["psnr"] for r in ok]) if ok else np.array([])
        out[f"{method}/{cond}"] = {
            "runs": len(rs), "success_rate": len(ok) / len(rs),
            "psnr_mean": float(ps.mean()) if len(ps) else None, "psnr_std": float(ps.std()) if len(ps) else None,
            "failure_codes": sorted({r["error_code"] for r in rs if r.get("error_code")}),
            "fallbacks": sorted({r["fallback"] for r in rs if r.get("fallback")}),
            "warnings": sorted({w for r in rs for w in r.get("warnings", [])})}
    return out


def chart(rows: list[dict[str, Any]], out: Path) -> None:
    p = plt()
    conds = sorted({(r["method"], r["condition"]) for r in rows})
    fig, ax = p.subplots(figsize=(max(6, len(conds) * 0.7), 4.5))
    data = [[r["psnr"] for r in rows if (r["method"], r["condition"]) == c and r.get("psnr") is not None] or [0]
            for c in conds]
    ax.boxplot(data, tick_labels=[f"{m[0]}:{c}" for m, c in conds])
    ax.set_ylabel("held-out PSNR (dB)")
    ax.set_title("PSNR spread per condition (a condition with no successful run is drawn at 0)")
    p.setp(ax.get_xticklabels(), rotation=45, ha="right", fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "stability.png", dpi=110)
    p.close(fig)
