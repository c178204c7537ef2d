"""`photofield bench SUITE --quick` keeps working: each suite runs end to end on real data and writes its
CSV (issue 8's column names), JSON and PNG chart. Figures are not asserted (benchmarks, not tests)."""

import csv
import json
import subprocess
import sys

import pytest

from tests.conftest import REPO
from worker.bench.common import COLUMNS


def run_suite(suite: str, out) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server.cli", "bench", suite, "--out", str(out), "--quick"],
                          cwd=REPO, capture_output=True, text=True, timeout=1200)


@pytest.mark.slow
@pytest.mark.parametrize("suite", ["speed-accuracy", "stability", "size"])
def test_quick_suite_writes_csv_json_and_chart(suite, tmp_path):
    r = run_suite(suite, tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    with open(tmp_path / f"{suite}.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows and list(rows[0]) == COLUMNS
    assert any(row["status"] == "succeeded" and float(row["psnr"]) > 0 for row in rows), rows
    doc = json.loads((tmp_path / f"{suite}.json").read_text())
    assert doc["machine"]["cores"] >= 1 and len(doc["rows"]) == len(rows)
    assert (tmp_path / f"{suite}.png").stat().st_size > 5000


def test_pareto_front_keeps_only_undominated_points():
    from worker.bench.speed_accuracy import pareto

    assert pareto([(10, 20.0), (5, 22.0), (30, 25.0), (40, 24.0), (20, 21.0)]) == [(5, 22.0), (30, 25.0)]
