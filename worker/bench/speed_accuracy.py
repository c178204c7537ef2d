"""`photofield bench speed-accuracy`: methods × presets × datasets, each run's time, PSNR/SSIM on held-out
views, memory, bytes and primitives; charts of PSNR against time (curves and the presets' Pareto front) and
PSNR against model size."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from worker.bench.common import datasets_dir, plt, quick_lego, row_from, run_reconstruct, write_rows

# dataset -> (input folder relative to the datasets dir, eval split)
DATASETS = {
    "nerf_synthetic_lego": ("nerf_synthetic_lego", "test"),
    "ngp_fox": ("ngp_fox", "every-8th"),
    "sceaux_castle": ("sceaux_castle", "every-8th"),
    "beer_can_colmap": ("beer_can_colmap", "every-8th"),
    "dtu_scan65": ("dtu_scan65/image", "every-8th"),
}
METHODS = ("gaussians", "nerf")
PRESETS = ("preview", "balanced", "quality", "auto")
QUICK_OPTIONS = {"max_seconds": 6, "downscale": 8, "export_mesh": False}


def cases(quick: bool) -> list[dict[str, Any]]:
    if quick:
        return [{"dataset": "nerf_synthetic_lego", "method": m, "preset": "preview", "options": QUICK_OPTIONS}
                for m in METHODS]
    return [{"dataset": d, "method": m, "preset": p, "options": {}} for d in DATASETS for m in METHODS
            for p in PRESETS]


def run_speed_accuracy_bench(out: Path, quick: bool = False) -> dict[str, Any]:
    root = datasets_dir()
    rows = []
    for case in cases(quick):
        rel, split = DATASETS[case["dataset"]]
        inp = quick_lego(out / "quick-lego") if quick else root / rel
        run_dir = out / "runs" / f"{case['dataset']}-{case['method']}-{case['preset']}"
        opts = {k: v for k, v in case["options"].items() if not (k == "export_mesh" and case["method"] != "nerf")}
        run = run_reconstruct(inp, run_dir, case["method"], case["preset"], opts, split)
        rows.append(row_from(run, suite="speed-accuracy", dataset=case["dataset"], method=case["method"],
                             preset=case["preset"], condition="default", seed=0))
    write_rows(out, "speed-accuracy", rows, {"quick": quick})
    chart(rows, out)
    return {"runs": len(rows), "ok": sum(r["status"] == "succeeded" for r in rows),
            "rows": [{k: r[k] for k in ("dataset", "method", "preset", "psnr", "train_seconds")} for r in rows]}


def pareto(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The points no other point beats on both time (lower) and PSNR (higher), sorted by time."""
    front = []
    for t, q in sorted(points):
        if not front or q > front[-1][1]:
            front.append((t, q))
    return front


def chart(rows: list[dict[str, Any]], out: Path) -> None:
    p = plt()
    ok = [r for r in rows if r.get("psnr") is not None and r.get("train_seconds")]
    fig, axes = p.subplots(1, 3, figsize=(16, 4.5))
    for r in ok:
        c = r.get("curve") or []
        if c:
            axes[0].plot([x["t"] for x in c], [x["psnr"] for x in c], lw=1,
                         label=f"{r['dataset'][:10]} {r['method']} {r['preset']}")
    axes[0].set(xlabel="train seconds", ylabel="held-out PSNR (dB)", title="PSNR during training")
    for method, marker in (("gaussians", "o"), ("nerf", "s")):
        pts = [(r["train_seconds"], r["psnr"], r) for r in ok if r["method"] == method]
        for t, q, r in pts:
            axes[1].scatter(t, q, marker=marker, label=None)
            axes[1].annotate(f"{r['preset']}", (t, q), fontsize=7)
            if r.get("model_bytes"):
                axes[2].scatter(r["model_bytes"] / 1e6, q, marker=marker)
                axes[2].annotate(f"{method[0]}:{r['preset']}", (r["model_bytes"] / 1e6, q), fontsize=7)
        front = pareto([(t, q) for t, q, _ in pts])
        if front:
            axes[1].plot(*zip(*front, strict=True), marker=marker, label=f"{method} Pareto front")
    axes[1].set(xlabel="train seconds", ylabel="PSNR (dB)", title="speed vs accuracy", xscale="log")
    axes[2].set(xlabel="model MB", ylabel="PSNR (dB)", title="size vs accuracy", xscale="log")
    for a in axes[:2]:
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "speed-accuracy.png", dpi=110)
    p.close(fig)
