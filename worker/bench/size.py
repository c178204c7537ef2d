"""`photofield bench size`: the `auto` preset against fixed capacity budgets per dataset — the size-vs-PSNR
curve and where `auto` lands on it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from worker.bench.common import datasets_dir, pick, plt, quick_lego, row_from, run_or_reuse, write_rows
from worker.bench.speed_accuracy import DATASETS

BUDGETS = {"gaussians": ("max_gaussians", [10_000, 30_000, 100_000, 300_000]),
           "nerf": ("log2_hashmap_size", [14, 16, 18, 19])}
QUICK = {"gaussians": ("max_gaussians", [3_000])}
QUICK_OPTIONS = {"max_seconds": 6, "downscale": 8}


def run_size_bench(out: Path, quick: bool = False, datasets: str | None = None,
                   methods: str | None = None, charts_only: bool = False, keep_stale: bool = False) -> dict[str, Any]:
    """Runs the selected (dataset, method) budgets that have no finished run under out/runs, then charts every
    finished one. The auto runs are named as the speed-accuracy suite names them: with the same --out, the
    two suites share them."""
    root = datasets_dir()
    all_sets = ("nerf_synthetic_lego",) if quick else ("nerf_synthetic_lego", "ngp_fox")
    budgets = QUICK if quick else BUDGETS
    want_sets, want_methods = set(pick(all_sets, datasets)), set(pick(tuple(budgets), methods))
    rows = []
    for ds in all_sets:
        rel, split = DATASETS[ds]
        for method, (opt, values) in budgets.items():
            base = dict(QUICK_OPTIONS) if quick else {}
            chosen = ds in want_sets and method in want_methods and not charts_only
            runs = [(f"{ds}-{method}-{opt}-{v}", "balanced", {**base, opt: v}, f"{opt}={v}") for v in values]
            runs.append((f"{ds}-{method}-auto", "auto", base, "auto"))
            def make_input(rel: str = rel, split: str = split) -> tuple[Path, str]:
                return (quick_lego(out / "quick-lego") if quick else root / rel), split

            for name, preset, opts, cond in runs:
                run = run_or_reuse(chosen, make_input, out / "runs" / name, method, preset, opts,
                                   sfm_cache=out / "sfm-cache", keep_stale=keep_stale)
                if run is None:
                    continue
                rows.append(row_from(run, suite="size", dataset=ds, method=method, preset=preset, condition=cond,
                                     seed=0))
    write_rows(out, "size", rows, {"quick": quick})
    chart(rows, out)
    return {"runs": len(rows), "rows": [{k: r[k] for k in ("dataset", "method", "condition", "psnr", "model_bytes")}
                                        for r in rows]}


_SHORT = {"nerf_synthetic_lego": "lego", "ngp_fox": "fox"}


def _budget_label(condition: str) -> str:
    value = condition.partition("=")[2]
    if condition.startswith("max_gaussians") and value.isdigit():
        return f"{int(value) / 1000:g}k"
    return f"2^{value}" if condition.startswith("log2_hashmap_size") else value


def _seconds(rows: list[dict[str, Any]]) -> str:
    """The fixed budgets' training time (one budget for all of them, or their range)."""
    secs = sorted({round(r["train_seconds"]) for r in rows if r["preset"] != "auto" and r.get("train_seconds")})
    return f"{secs[0]} s" if len(secs) == 1 else f"{secs[0]}-{secs[-1]} s" if secs else "?"


def chart(rows: list[dict[str, Any]], out: Path) -> None:
    p = plt()
    fig, ax = p.subplots(figsize=(7, 4.5))
    for i, key in enumerate(sorted({(r["dataset"], r["method"]) for r in rows})):
        rs = [r for r in rows if (r["dataset"], r["method"]) == key and r.get("psnr") and r.get("model_bytes")]
        colour, name = f"C{i % 10}", f"{_SHORT.get(key[0], key[0])} {key[1]}"
        fixed = sorted((r["model_bytes"] / 1e6, r["psnr"], r["condition"]) for r in rs if r["preset"] != "auto")
        if fixed:
            ax.plot([f[0] for f in fixed], [f[1] for f in fixed], marker="o", color=colour,
                    label=f"{name}: fixed budgets, {_seconds(rs)}")
            for mb, psnr, cond in fixed:  # the budget beside its point: "max_gaussians=30000" -> "30k"
                ax.annotate(_budget_label(cond), (mb, psnr), textcoords="offset points", xytext=(4, -10),
                            fontsize=7, color=colour)
        for r in rs:
            if r["preset"] == "auto":
                ax.scatter(r["model_bytes"] / 1e6, r["psnr"], marker="*", s=150, zorder=5, color=colour,
                           edgecolors="black", linewidths=0.5, label=f"{name}: auto" + (f", {r['train_seconds']:.0f} s" if r.get("train_seconds") else ""))
    ax.set(xlabel="model MB (log scale)", ylabel="held-out PSNR (dB)", xscale="log",
           title="size vs accuracy: fixed budgets (balanced preset) and auto")
    from matplotlib.ticker import FuncFormatter, NullFormatter

    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x:g}"))
    ax.xaxis.set_minor_formatter(NullFormatter())
    lo, hi = ax.get_xlim()
    ax.set_xticks([t for t in (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000) if lo <= t <= hi])
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "size.png", dpi=110)
    p.close(fig)
