"""`photofield bench SUITE --quick` keeps working: each suite runs end to end on real data and writes its
CSV (issue 8's column names), JSON and PNG chart. Figures are not asserted (benchmarks, not tests)."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO
from worker.bench.common import COLUMNS


def run_suite(suite: str, out, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server.cli", "bench", suite, "--out", str(out), "--quick", *extra],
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
    # --charts runs nothing: the same rows come back from the finished runs, marked reused
    (tmp_path / f"{suite}.png").unlink()
    r = run_suite(suite, tmp_path, "--charts")
    assert r.returncode == 0, r.stderr[-3000:]
    again = json.loads((tmp_path / f"{suite}.json").read_text())["rows"]
    assert [(x["condition"], x["psnr"]) for x in again] == [(x["condition"], x["psnr"]) for x in doc["rows"]]
    assert all(x["reused"] for x in again) and (tmp_path / f"{suite}.png").exists()


def test_pareto_front_keeps_only_undominated_points():
    from worker.bench.speed_accuracy import pareto

    assert pareto([(10, 20.0), (5, 22.0), (30, 25.0), (40, 24.0), (20, 21.0)]) == [(5, 22.0), (30, 25.0)]


def _row(preset, psnr, mb, s, status="succeeded"):
    return {"dataset": "d", "method": "gaussians", "preset": preset, "status": status, "psnr": psnr,
            "model_bytes": mb * 1e6, "train_seconds": s, "stopped_because": "plateau" if preset == "auto" else "budget"}


def test_auto_targets_compare_against_the_best_fixed_preset():
    from worker.bench.speed_accuracy import auto_targets

    rows = [_row("preview", 28.0, 10, 80), _row("balanced", 32.5, 36, 540), _row("quality", 33.0, 90, 1800),
            _row("auto", 32.8, 29, 850)]
    (t,) = auto_targets(rows)
    assert t["best_fixed"] == "quality" and t["psnr_delta_db"] == -0.2 and t["complete"]
    assert t["holds"] and t["bytes_ratio"] == round(29 / 90, 3) and t["time_ratio"] == round(850 / 1800, 3)
    # 0.4 dB short of the best, or a third of the bytes exceeded: the target does not hold
    assert not auto_targets(rows[:3] + [_row("auto", 32.6, 29, 850)])[0]["holds"]
    assert not auto_targets(rows[:3] + [_row("auto", 33.1, 31, 850)])[0]["holds"]
    # a failed fixed run is not the best; no auto run, no verdict
    (t,) = auto_targets(rows[:2] + [_row("quality", None, 0, 0, "failed"), _row("auto", 32.4, 10, 200)])
    assert t["best_fixed"] == "balanced" and not t["complete"] and t["holds"]
    assert auto_targets(rows[:3]) == []


def test_a_finished_run_is_reused_only_for_the_same_request(tmp_path):
    from worker.bench.common import engine_fingerprint, finished_run, run_reconstruct

    report = {"status": "succeeded", "method": "gaussians", "preset": "preview", "options": {"max_seconds": 5},
              "seed": 0, "wall_seconds": 12.5, "engine": {"source_sha": engine_fingerprint("gaussians")}}
    (tmp_path / "eval").mkdir()
    (tmp_path / "report.json").write_text(json.dumps(report))
    (tmp_path / "eval" / "metrics.json").write_text(json.dumps({"psnr": 25.0}))
    run = run_reconstruct(Path("/nonexistent"), tmp_path, "gaussians", "preview", {"max_seconds": 5})
    assert run["reused"] and run["metrics"]["psnr"] == 25.0 and run["wall_seconds"] == 12.5
    assert finished_run(tmp_path, "gaussians", "preview", {"max_seconds": 6}, 0) is None
    assert finished_run(tmp_path, "gaussians", "preview", {"max_seconds": 5}, 1) is None
    assert finished_run(tmp_path, "nerf", "preview", {"max_seconds": 5}, 0) is None
    (tmp_path / "report.json").write_text(json.dumps({**report, "status": "running"}))  # killed mid-run: rerun
    assert finished_run(tmp_path, "gaussians", "preview", {"max_seconds": 5}, 0) is None


def test_a_run_made_by_other_engine_code_runs_again_but_still_charts(tmp_path, monkeypatch):
    from worker.bench import common

    engine = tmp_path / "engine"
    engine.mkdir()
    (engine / "kernel.cpp").write_text("int step() { return 1; }")
    monkeypatch.setattr(common, "_ENGINE_SOURCES", {"gaussians": (str(engine),)})
    before = common.engine_fingerprint("gaussians")
    assert common.engine_fingerprint("gaussians") == before
    run_dir = tmp_path / "run"
    (run_dir / "eval").mkdir(parents=True)
    (run_dir / "report.json").write_text(json.dumps(
        {"status": "succeeded", "method": "gaussians", "preset": "preview", "options": {}, "seed": 0,
         "engine": {"source_sha": before, "commit": "abc1234"}}))
    (run_dir / "eval" / "metrics.json").write_text(json.dumps({"psnr": 25.0}))

    class WouldRun(Exception):
        pass

    def make_input():
        raise WouldRun

    assert common.run_or_reuse(True, make_input, run_dir, "gaussians", "preview", {})["metrics"]["psnr"] == 25.0
    (engine / "kernel.cpp").write_text("int step() { return 2; }")  # a kernel changed, no config field did
    assert common.engine_fingerprint("gaussians") != before
    with pytest.raises(WouldRun):
        common.run_or_reuse(True, make_input, run_dir, "gaussians", "preview", {})
    kept = common.run_or_reuse(True, make_input, run_dir, "gaussians", "preview", {}, keep_stale=True)
    charted = common.run_or_reuse(False, make_input, run_dir, "gaussians", "preview", {})
    assert kept["reused"] and charted["reused"]
    assert common.row_from(charted, suite="s")["engine"] == "abc1234"
    # a run from before fingerprints were recorded was made by unknown code: it runs again too
    (run_dir / "report.json").write_text(json.dumps(
        {"status": "succeeded", "method": "gaussians", "preset": "preview", "options": {}, "seed": 0}))
    with pytest.raises(WouldRun):
        common.run_or_reuse(True, make_input, run_dir, "gaussians", "preview", {})


def test_a_run_made_with_another_definition_of_the_preset_is_not_reused(tmp_path):

    from worker.bench.common import finished_run, request_config

    want = request_config("gaussians", "auto", {}, 0)
    assert want["preset"] == "auto" and want["seconds_per_view"] > 0
    report = {"status": "succeeded", "method": "gaussians", "preset": "auto", "options": {}, "seed": 0}
    (tmp_path / "eval").mkdir()
    (tmp_path / "report.json").write_text(json.dumps(report))

    def with_config(cfg: dict) -> dict | None:
        (tmp_path / "eval" / "metrics.json").write_text(json.dumps({"psnr": 30.0, "config": cfg}))
        return finished_run(tmp_path, "gaussians", "auto", {}, 0)

    assert with_config(want) is not None
    assert with_config({**want, "grow_min_db": want["grow_min_db"] * 2}) is None  # the preset changed since
    # a field added since the run, at the default that keeps the old behaviour, is the same run...
    from worker.gaussians.config import GaussiansConfig

    old = {k: v for k, v in want.items() if k != "seconds_per_view"}
    assert with_config(old) is None  # ...but auto's seconds_per_view is not the default: auto changed
    balanced = request_config("gaussians", "balanced", {}, 0)
    assert GaussiansConfig().to_dict()["seconds_per_view"] == balanced["seconds_per_view"] == 0
    report["preset"] = "balanced"
    (tmp_path / "report.json").write_text(json.dumps(report))
    (tmp_path / "eval" / "metrics.json").write_text(json.dumps(
        {"psnr": 30.0, "config": {k: v for k, v in balanced.items() if k != "refine_frac"}}))
    assert finished_run(tmp_path, "gaussians", "balanced", {}, 0) is not None
    # a nerf run records the unsized request config in its report
    nerf = request_config("nerf", "auto", {}, 3)
    assert nerf["seed"] == 3 and nerf["preset"] == "auto"


def test_the_machine_score_is_a_rate_of_the_fixed_workload():
    from worker.bench.common import machine_score

    a = machine_score(seconds=0.2)
    assert a["workload"].startswith("gaussians 20k 256px sh3") and a["steps_per_second"] > 0
