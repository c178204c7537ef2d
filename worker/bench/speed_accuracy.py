"""`photofield bench speed-accuracy`: methods × presets × datasets, each run's time, PSNR/SSIM on held-out
views, memory, bytes and primitives; charts of PSNR against time (curves and the presets' Pareto front) and
PSNR against model size."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from worker.bench.common import datasets_dir, pick, plt, quick_lego, row_from, run_or_reuse, write_rows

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


def run_speed_accuracy_bench(out: Path, quick: bool = False, datasets: str | None = None,
                             methods: str | None = None, presets: str | None = None,
                             charts_only: bool = False, keep_stale: bool = False) -> dict[str, Any]:
    """Runs the cases the filters select (comma lists; all by default) that have no finished run in out/runs,
    then writes the CSV, JSON and charts of every finished run there: a full grid can be completed in parts.
    charts_only: run nothing, redraw from the finished runs."""
    root = datasets_dir()
    want = (set(pick(tuple(DATASETS), datasets)), set(pick(METHODS, methods)), set(pick(PRESETS, presets)))
    rows = []
    for case in cases(quick):
        rel, split = DATASETS[case["dataset"]]
        run_dir = out / "runs" / f"{case['dataset']}-{case['method']}-{case['preset']}"
        opts = {k: v for k, v in case["options"].items() if not (k == "export_mesh" and case["method"] != "nerf")}
        chosen = not charts_only and case["dataset"] in want[0] and case["method"] in want[1] \
            and case["preset"] in want[2]

        def make_input(rel: str = rel, split: str = split) -> tuple[Path, str]:
            return (quick_lego(out / "quick-lego") if quick else root / rel), split

        run = run_or_reuse(chosen, make_input, run_dir, case["method"], case["preset"], opts,
                           sfm_cache=out / "sfm-cache", keep_stale=keep_stale)
        if run is None:
            continue
        rows.append(row_from(run, suite="speed-accuracy", dataset=case["dataset"], method=case["method"],
                             preset=case["preset"], condition="default", seed=0))
    targets = auto_targets(rows)
    write_rows(out, "speed-accuracy", rows, {"quick": quick, "auto_targets": targets})
    chart(rows, out)
    write_table(rows, targets, out / "speed-accuracy.md")
    return {"runs": len(rows), "ok": sum(r["status"] == "succeeded" for r in rows), "auto_targets": targets,
            "rows": [{k: r[k] for k in ("dataset", "method", "preset", "psnr", "train_seconds")} for r in rows]}


# issue 8: `auto` within 0.3 dB of the best fixed preset, with <= 1/3 of its bytes and <= 1/2 of its time
TARGET = {"psnr_within_db": 0.3, "bytes_ratio": 1 / 3, "time_ratio": 1 / 2}


def auto_targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (dataset, method): `auto` against the fixed preset of the best held-out PSNR."""
    out = []
    for ds, method in sorted({(r["dataset"], r["method"]) for r in rows}):
        ok = {r["preset"]: r for r in rows if (r["dataset"], r["method"]) == (ds, method)
              and r["status"] == "succeeded" and r.get("psnr") is not None}
        fixed = [ok[p] for p in PRESETS if p != "auto" and p in ok]
        auto = ok.get("auto")
        if not auto or not fixed:
            continue
        best = max(fixed, key=lambda r: r["psnr"])
        d = auto["psnr"] - best["psnr"]
        br = auto["model_bytes"] / best["model_bytes"] if auto.get("model_bytes") and best.get("model_bytes") else None
        tr = auto["train_seconds"] / best["train_seconds"]
        holds = d >= -TARGET["psnr_within_db"] and br is not None and br <= TARGET["bytes_ratio"] + 1e-9 \
            and tr <= TARGET["time_ratio"] + 1e-9
        out.append({"dataset": ds, "method": method, "best_fixed": best["preset"], "psnr_delta_db": round(d, 3),
                    "bytes_ratio": None if br is None else round(br, 3), "time_ratio": round(tr, 3),
                    "holds": bool(holds), "fixed_presets_run": [r["preset"] for r in fixed],
                    "complete": len(fixed) == len(PRESETS) - 1, "auto_stopped_because": auto.get("stopped_because")})
    return out


def write_table(rows: list[dict[str, Any]], targets: list[dict[str, Any]], path: Path) -> None:
    """The suite's figures as a markdown table (regenerated with the CSV)."""
    def f(v: Any, fmt: str) -> str:
        return "" if v is None else format(v, fmt)

    lines = ["| dataset | method | preset | status | train s | PSNR | SSIM | model MB | primitives | peak RSS GB | "
             "stopped |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['dataset']} | {r['method']} | {r['preset']} | {r['status']}"
                     f"{' ' + r['error_code'] if r.get('error_code') else ''} | {f(r.get('train_seconds'), '.0f')} | "
                     f"{f(r.get('psnr'), '.2f')} | {f(r.get('ssim'), '.3f')} | "
                     f"{f(r['model_bytes'] / 1e6 if r.get('model_bytes') else None, '.1f')} | "
                     f"{f(r.get('primitives'), ',')} | "
                     f"{f(r['peak_rss_bytes'] / 2**30 if r.get('peak_rss_bytes') else None, '.2f')} | "
                     f"{r.get('stopped_because') or ''} |")
    lines += ["", "`auto` against the best fixed preset (target: within 0.3 dB, <= 1/3 of the bytes, <= 1/2 of the time):",
              "", "| dataset | method | best fixed | PSNR delta dB | bytes ratio | time ratio | holds | fixed presets run |",
              "|---|---|---|---|---|---|---|---|"]
    for t in targets:
        lines.append(f"| {t['dataset']} | {t['method']} | {t['best_fixed']} | {t['psnr_delta_db']:+.2f} | "
                     f"{t['bytes_ratio']} | {t['time_ratio']} | {'yes' if t['holds'] else 'no'} | "
                     f"{', '.join(t['fixed_presets_run'])} |")
    path.write_text("\n".join(lines) + "\n")


def pareto(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The points no other point beats on both time (lower) and PSNR (higher), sorted by time."""
    front = []
    for t, q in sorted(points):
        if not front or q > front[-1][1]:
            front.append((t, q))
    return front


COLORS = {"gaussians": "tab:blue", "nerf": "tab:orange"}


def chart(rows: list[dict[str, Any]], out: Path) -> None:
    """A row per dataset: PSNR during training, PSNR against train time (with each method's Pareto front of
    presets) and PSNR against model size."""
    p = plt()
    ok = [r for r in rows if r.get("psnr") is not None and r.get("train_seconds")]
    sets = sorted({r["dataset"] for r in ok}) or ["(no finished runs)"]
    fig, grid = p.subplots(len(sets), 3, figsize=(16, 3.8 * len(sets)), squeeze=False)
    for axes, ds in zip(grid, sets, strict=True):
        here = [r for r in ok if r["dataset"] == ds]
        for r in here:
            # points after the validation views joined training (val_trained) read views being fit: not held out
            c = [x for x in r.get("curve") or [] if not x.get("val_trained")]
            if c:
                axes[0].plot([x["t"] for x in c], [x["psnr"] for x in c], lw=1, color=COLORS.get(r["method"]),
                             ls={"preview": ":", "balanced": "--", "quality": "-", "auto": "-."}.get(r["preset"]),
                             label=f"{r['method']} {r['preset']}")
        for method, marker in (("gaussians", "o"), ("nerf", "s")):
            pts = [r for r in here if r["method"] == method]
            for r in pts:
                axes[1].scatter(r["train_seconds"], r["psnr"], marker=marker, color=COLORS[method])
                axes[1].annotate(r["preset"], (r["train_seconds"], r["psnr"]), fontsize=7)
                if r.get("model_bytes"):
                    axes[2].scatter(r["model_bytes"] / 1e6, r["psnr"], marker=marker, color=COLORS[method])
                    axes[2].annotate(r["preset"], (r["model_bytes"] / 1e6, r["psnr"]), fontsize=7)
            front = pareto([(r["train_seconds"], r["psnr"]) for r in pts])
            if front:
                axes[1].plot(*zip(*front, strict=True), color=COLORS[method], lw=1, label=f"{method} Pareto front")
        axes[0].set(xlabel="train seconds", ylabel="held-out PSNR (dB)", title=f"{ds}: PSNR during training")
        axes[1].set(xlabel="train seconds", ylabel="PSNR (dB)", title=f"{ds}: speed vs accuracy", xscale="log")
        axes[2].set(xlabel="model MB", ylabel="PSNR (dB)", title=f"{ds}: size vs accuracy", xscale="log")
        for a in axes[:2]:
            if a.get_legend_handles_labels()[0]:
                a.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "speed-accuracy.png", dpi=100)
    p.close(fig)
