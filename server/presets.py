"""What each preset typically costs, read from the committed benchmark results (docs/benchmarks/).

The speed-accuracy suite (several datasets) is preferred; for a preset it has not run yet, the per-method
lego benchmarks on the quiet machine answer, and say so in `source`.
"""

from __future__ import annotations

import csv
from functools import lru_cache
from pathlib import Path
from typing import Any

from worker.settings import REPO_ROOT

BENCH = REPO_ROOT / "docs" / "benchmarks"
BENCH_CSV = BENCH / "suites" / "speed-accuracy.csv"
# method -> (committed per-method benchmark CSV, dataset it ran on)
METHOD_CSV = {"gaussians": (BENCH / "gaussians-quiet" / "gaussians_bench.csv", "nerf_synthetic_lego"),
              "nerf": (BENCH / "nerf-quiet" / "nerf_bench.csv", "nerf_synthetic_lego")}


def _read(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path) as f:
        return list(csv.DictReader(f))


@lru_cache
def _rows(method: str, preset: str) -> tuple[list[dict[str, str]], str]:
    rows = [r for r in _read(BENCH_CSV) if r.get("method") == method and r.get("preset") == preset
            and r.get("status") == "succeeded"]
    if rows:
        return rows, str(BENCH_CSV.relative_to(REPO_ROOT))
    path, dataset = METHOD_CSV.get(method, (None, ""))
    if path is None:
        return [], ""
    # the per-method benchmarks name their runs; only runs of a preset at its defaults count
    rows = [dict(r, dataset=dataset) for r in _read(path) if r.get("name", r.get("preset")) == r.get("preset")
            and r.get("preset") == preset]
    return rows, str(path.relative_to(REPO_ROOT))


def typical_costs(method: str, preset: str) -> dict[str, Any]:
    """Medians over the suite's finished runs of this preset (all its datasets); the per-method lego benchmark
    answers for a preset the suite has not run yet."""
    rows, source = _rows(method, preset)
    if not rows:
        return {}

    def med(key: str) -> float | None:
        vals = sorted(float(r[key]) for r in rows if r.get(key) not in (None, ""))
        return vals[len(vals) // 2] if vals else None

    return {"train_seconds": med("train_seconds"), "psnr": med("psnr"), "ssim": med("ssim"),
            "model_bytes": med("model_bytes"), "source": source, "runs": len(rows),
            "datasets": sorted({r.get("dataset", "") for r in rows} - {""})}
