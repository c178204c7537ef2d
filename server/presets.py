"""What each preset typically costs, read from the committed benchmark results (docs/benchmarks/)."""

from __future__ import annotations

import csv
from functools import lru_cache
from typing import Any

from worker.settings import REPO_ROOT

BENCH_CSV = REPO_ROOT / "docs" / "benchmarks" / "speed-accuracy.csv"


@lru_cache
def _rows() -> list[dict[str, str]]:
    if not BENCH_CSV.exists():
        return []
    with open(BENCH_CSV) as f:
        return list(csv.DictReader(f))


def typical_costs(method: str, preset: str) -> dict[str, Any]:
    rows = [r for r in _rows() if r.get("method") == method and r.get("preset") == preset]
    if not rows:
        return {}
    def med(key: str) -> float | None:
        vals = sorted(float(r[key]) for r in rows if r.get(key) not in (None, ""))
        return vals[len(vals) // 2] if vals else None
    return {"train_seconds": med("train_seconds"), "psnr": med("psnr"), "model_bytes": med("model_bytes"),
            "source": "docs/benchmarks/speed-accuracy.csv", "runs": len(rows)}
