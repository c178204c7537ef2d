"""Shared pieces of the benchmark suites: the machine they ran on, one isolated reconstruction per run,
the rows every suite writes (CSV column names are the contract of issue 8)."""

from __future__ import annotations

import csv
import hashlib
import json
import multiprocessing as mp
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from worker.options import flat

COLUMNS = ["suite", "dataset", "method", "preset", "condition", "seed", "status", "error_code", "train_seconds",
           "psnr", "ssim", "peak_rss_bytes", "model_bytes", "primitives", "stopped_because", "wall_seconds", "fallback"]


def machine_info() -> dict[str, Any]:
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = None
    try:
        import torch

        if torch.cuda.is_available():
            gpu = torch.cuda.get_device_name(0)
    except Exception:
        pass
    return {"cores": os.cpu_count(), "cpu": cpu, "gpu": gpu, "python": platform.python_version(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


_SCORE: dict[str, Any] | None = None


def machine_score(seconds: float = 3.0) -> dict[str, Any]:
    """Steps per second of a fixed gaussians workload (20k synthetic gaussians, 256×256, SH 3, render and
    backward on the native CPU kernels, or gsplat on a GPU): the CPU model string of these VMs names no model,
    so rows from different machines compare through this figure."""
    import numpy as np
    import torch

    from worker.gaussians import backends as B

    backend = B.pick_backend("auto")
    if backend == "cpu":
        from worker.context import free_cores
        from worker.gaussians import _ext

        _ext.load().set_num_threads(max(1, free_cores()))
    dev = "cuda" if backend == "cuda" else "cpu"
    g = torch.Generator().manual_seed(0)
    n = 20_000
    params = {"means": torch.randn(n, 3, generator=g) * 0.6, "quats": torch.randn(n, 4, generator=g),
              "scales": torch.log(torch.rand(n, 3, generator=g) * 0.05 + 0.005),
              "opacities": torch.randn(n, generator=g), "sh0": torch.randn(n, 1, 3, generator=g) * 0.5,
              "shN": torch.randn(n, 15, 3, generator=g) * 0.2}
    params = {k: v.to(dev).requires_grad_(True) for k, v in params.items()}
    vm = np.eye(4, dtype=np.float32)
    vm[2, 3] = 3.0
    cam = B.CamT(torch.tensor(vm, device=dev), 220.0, 220.0, 128.0, 128.0, 256, 256)
    bg = torch.zeros(3, device=dev)
    steps, t0 = 0, time.perf_counter()
    while steps < 2 or time.perf_counter() - t0 < seconds:
        img, _ = B.render(params, cam, backend, bg, 3)
        img.sum().backward()
        for v in params.values():
            v.grad = None
        steps += 1
    return {"workload": f"gaussians 20k 256px sh3 {backend}",
            "steps_per_second": round(steps / (time.perf_counter() - t0), 2)}


def datasets_dir() -> Path:
    from worker.datasets import datasets_dir as d

    return d()


def quick_lego(work: Path, n_train: int = 30, n_test: int = 6) -> Path:
    """A trimmed copy of the lego set (a few train and test views) for --quick runs; made once per folder."""
    import shutil

    if (work / "transforms_test.json").exists():
        return work
    src = datasets_dir() / "nerf_synthetic_lego"
    for split, n in (("train", n_train), ("test", n_test)):
        meta = json.loads((src / f"transforms_{split}.json").read_text())
        meta["frames"] = meta["frames"][:n]
        (work / split).mkdir(parents=True, exist_ok=True)
        for f in meta["frames"]:
            shutil.copyfile(src / (f["file_path"] + ".png"), work / split / (Path(f["file_path"]).name + ".png"))
        (work / f"transforms_{split}.json").write_text(json.dumps(meta))
    return work


# the engine code a method's result depends on (worker/ relative): its own package and the stages before it
_ENGINE_SOURCES = {"gaussians": ("gaussians",), "nerf": ("nerf",)}
_ENGINE_SHARED = ("ingest", "sfm", "pipeline.py", "scene.py", "evaluate.py", "pointcloud.py", "mesh.py", "datasets.py")
_SOURCE_EXT = {".py", ".cpp", ".cc", ".h", ".hpp", ".cu", ".cuh"}


def engine_fingerprint(method: str) -> str:
    """A hash of the engine source a method's result depends on: a run made by other code is another run,
    whatever its config says (a kernel or a rule changed without a config field)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for name in (*_ENGINE_SOURCES.get(method, ()), *_ENGINE_SHARED):
        p = root / name
        files = sorted(f for f in p.rglob("*") if f.suffix in _SOURCE_EXT) if p.is_dir() else [p]
        for f in files:
            if f.is_file() and "__pycache__" not in f.parts:
                rel = f"{name}/{f.relative_to(p)}" if p.is_dir() else name
                h.update(rel.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _git_commit() -> str | None:
    import subprocess

    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).resolve().parents[2],
                           capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() or None


def _child(kw: dict[str, Any], q) -> None:
    """Runs in a fresh process so peak RSS and threads belong to this run alone."""
    from worker.context import StageContext, free_cores, pick_device
    from worker.pipeline import ReconstructRequest, reconstruct

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    threads = free_cores()
    torch.set_num_threads(threads)
    ctx = StageContext(out_dir=Path(kw["out_dir"]), device=pick_device(kw.pop("device", "auto")), threads=threads,
                       seed=kw.pop("seed", 0))
    try:
        reconstruct(ReconstructRequest(**kw), ctx)
    except Exception:  # the outcome, failures included, is in report.json
        pass
    q.put("done")


def _config_api(method: str) -> tuple[Callable[..., Any], type]:
    """A method's (make_config, config dataclass)."""
    if method == "gaussians":
        from worker.gaussians.config import GaussiansConfig, make_config

        return make_config, GaussiansConfig
    from worker.nerf import NerfConfig, make_config

    return make_config, NerfConfig


def request_config(method: str, preset: str, options: dict | None, seed: int) -> dict[str, Any] | None:
    """The trainer's config for a request before it is sized to a scene (JSON-normal): a run made with another
    definition of the same preset name is not the same run."""
    import dataclasses

    opts = dict(options or {})
    if method not in ("gaussians", "nerf"):
        return None
    make_config, _ = _config_api(method)
    try:
        cfg = make_config(preset, opts)
    except (KeyError, ValueError):
        return None
    if opts.get("seed") is None and hasattr(cfg, "seed") and seed:
        cfg = dataclasses.replace(cfg, seed=int(seed))
    return json.loads(json.dumps(flat(cfg)))


# Fields added with a default that is *not* the old behaviour: a run made before the field existed ran with
# this value.
_BEFORE_FIELD: dict[str, dict[str, Any]] = {"gaussians": {"init_points": "random"}}


def _same_config(have: dict, want: dict, method: str) -> bool:
    """A field added to the config since the run was made counts as the same when its value now is what
    runs did before it existed (the field's default, unless _BEFORE_FIELD says otherwise)."""

    _, config_class = _config_api(method)
    before = {**json.loads(json.dumps(flat(config_class()))), **_BEFORE_FIELD.get(method, {})}
    return all(have[k] == v if k in have else v == before.get(k) for k, v in want.items())


def finished_run(out_dir: Path, method: str, preset: str, options: dict | None, seed: int,
                 engine: str | None = None) -> dict | None:
    """A run already in out_dir with the same request (a suite resumes where it stopped; results are
    committed, so a suite can be completed over several sessions). None when it must run. engine: also
    require the run to have been made by this engine code (engine_fingerprint); None accepts any."""
    report, metrics = _read(out_dir / "report.json"), _read(out_dir / "eval" / "metrics.json")
    if not report or report.get("status") not in ("succeeded", "failed"):
        return None
    same = (report.get("method"), report.get("preset"), report.get("options") or {}, report.get("seed", 0)) == \
        (method, preset, dict(options or {}), seed)
    if not same or (report["status"] == "succeeded" and not metrics):
        return None
    # the preset's definition must not have changed since (older runs: the config their metrics recorded;
    # a gaussians config is not sized to the scene, so it compares as it is)
    want = request_config(method, preset, options, seed)
    have = report.get("request_config")
    if have is None and method == "gaussians" and metrics:
        have = metrics.get("config")
    if want is not None and have is not None and not _same_config(have, want, method):
        return None
    if engine is not None and (report.get("engine") or {}).get("source_sha") != engine:
        return None
    return {"report": report, "metrics": metrics or {}, "wall_seconds": report.get("wall_seconds"), "reused": True}


def run_reconstruct(input_path: Path, out_dir: Path, method: str, preset: str, options: dict | None = None,
                    eval_split: str = "auto", seed: int = 0, timeout: float = 7200, sfm_cache: Path | None = None,
                    reuse: bool = True, keep_stale: bool = False) -> dict[str, Any]:
    """One reconstruction in its own process. Returns its report.json and eval/metrics.json merged.

    reuse: return a finished run of the same request found in out_dir instead of running it again, if the
    same engine code made it (keep_stale: whatever code made it).
    sfm_cache: a folder shared by the runs of one dataset, so every preset trains on the same cameras."""
    engine = engine_fingerprint(method)  # the code as the run starts (it may be edited or committed during it)
    commit = _git_commit()
    if reuse and (done := finished_run(Path(out_dir), method, preset, options, seed,
                                       None if keep_stale else engine)):
        return done
    if Path(out_dir).exists():  # an unfinished or different run: start clean, never resume its checkpoint
        import shutil

        shutil.rmtree(out_dir)
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    kw = {"input_path": Path(input_path), "out_dir": Path(out_dir), "method": method, "preset": preset,
          "options": dict(options or {}), "eval_split": eval_split, "seed": seed, "sfm_cache": sfm_cache}
    req = request_config(method, preset, options, seed)  # the definition the run starts with
    global _SCORE
    if _SCORE is None:  # once per suite, before its first run, while the machine is quiet
        _SCORE = {**machine_info(), "score": machine_score()}
    t0 = time.perf_counter()
    p = ctx.Process(target=_child, args=(kw, q))
    p.start()
    p.join(timeout)
    if p.is_alive():
        p.kill()
        p.join()
    wall = time.perf_counter() - t0
    report = _read(out_dir / "report.json") or {"status": "failed", "error": {"code": "TIMEOUT"}}
    if report.get("status") in ("succeeded", "failed"):  # the run's wall time, kept for a later resume
        report["wall_seconds"] = wall
        report["request_config"] = req
        report["machine"] = _SCORE
        report["engine"] = {"source_sha": engine, "commit": commit}
        report["input"] = portable_path(report.get("input"))  # committed reports name no machine's folders
        (Path(out_dir) / "report.json").write_text(json.dumps(report, indent=1, default=str))
    metrics = _read(out_dir / "eval" / "metrics.json") or {}
    return {"report": report, "metrics": metrics, "wall_seconds": wall}


def run_or_reuse(run: bool, make_input: Callable[[], tuple[Path, str]], out_dir: Path, method: str, preset: str,
                 options: dict, seed: int = 0, sfm_cache: Path | None = None,
                 keep_stale: bool = False) -> dict[str, Any] | None:
    """A suite's one case. run: run it unless a finished run of the same request, made by this engine code
    (or by any, with keep_stale), is in out_dir (make_input is called only then, giving the input folder and
    eval split). Otherwise only a finished run, by whatever code, or None: charts show every finished run."""
    if not run:
        return finished_run(out_dir, method, preset, options, seed)
    if done := finished_run(out_dir, method, preset, options, seed,
                            None if keep_stale else engine_fingerprint(method)):
        return done
    inp, split = make_input()
    return run_reconstruct(inp, out_dir, method, preset, options, split, seed=seed, sfm_cache=sfm_cache,
                           reuse=False)


def portable_path(path: str | None) -> str | None:
    """A path under the datasets folder as `$PHOTOFIELD_DATASETS/...` (other paths unchanged)."""
    if not path:
        return path
    try:
        return "$PHOTOFIELD_DATASETS/" + str(Path(path).resolve().relative_to(datasets_dir().resolve()))
    except ValueError:
        return path


def _read(p: Path) -> dict | None:
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def fallback_of(report: dict[str, Any], metrics: dict[str, Any] | None = None) -> str | None:
    """Which fallbacks ran, if any: SfM's second mapper after the first one placed too few images; the
    gaussians' pose refinement where the known poses' triangulated points showed them off."""
    out = []
    attempts = (report.get("sfm") or {}).get("mapping") or []
    if len(attempts) > 1:
        out.append(f"sfm mapper {attempts[0]['mapper']} -> {attempts[-1]['mapper']} "
                   f"(kept {report['sfm'].get('mapper')})")
    pr = (metrics or {}).get("pose_refine") or {}
    if pr.get("refined") and pr.get("mode") == "auto":
        out.append(f"pose refinement (points reprojected {pr['reproj_px']:.2f} px; views moved "
                   f"{pr.get('mean_deg', 0):.2f} deg on average)")
    return "; ".join(out) or None


def row_from(run: dict[str, Any], **fields: Any) -> dict[str, Any]:
    rep, m = run["report"], run["metrics"]
    err = rep.get("error") or {}
    return {**fields, "status": rep.get("status"), "error_code": err.get("code"),
            "train_seconds": m.get("train_seconds"), "psnr": m.get("psnr"), "ssim": m.get("ssim"),
            "peak_rss_bytes": m.get("peak_rss_bytes") or rep.get("peak_rss_bytes"), "model_bytes": m.get("model_bytes"),
            "primitives": m.get("n_gaussians") or m.get("n_params"), "stopped_because": m.get("stopped_because"),
            "wall_seconds": run["wall_seconds"], "curve": m.get("curve", []),
            "warnings": [w.get("code") for w in rep.get("warnings", [])], "reused": bool(run.get("reused")), "fallback": fallback_of(rep, m),
            "engine": (rep.get("engine") or {}).get("commit")}


def pick(values: tuple[str, ...] | list[str], only: str | None) -> list[str]:
    """The values named in a comma-separated --only-style filter (all when it is empty)."""
    if not only:
        return list(values)
    want = [x.strip() for x in only.split(",") if x.strip()]
    unknown = [x for x in want if x not in values]
    if unknown:
        raise ValueError(f"unknown {unknown}; choose from {', '.join(values)}")
    return [v for v in values if v in want]


def write_rows(out: Path, name: str, rows: list[dict[str, Any]], extra: dict[str, Any] | None = None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"{name}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k)) for k in COLUMNS})
    (out / f"{name}.json").write_text(json.dumps({"machine": machine_info(), **(extra or {}), "rows": rows},
                                                 indent=1, default=str))


def _fmt(v: Any) -> Any:
    return f"{v:.4f}" if isinstance(v, float) else ("" if v is None else v)


def plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as p

    return p


def save_chart(fig: Any, ax: Any, path: Path, xlabel: str, ylabel: str, dpi: int = 110, legend: int = 8) -> None:
    """Labels, grid and legend of a one-axis chart, then writes it and frees the figure."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt().close(fig)
