"""`photofield bench load`: the service under concurrent clients, in the embedded and the scale-out shape.

1. N clients poll a job's status and list its artifacts for D seconds while a training job runs on the
   same machine, each once every POLL_INTERVAL seconds as a dashboard or client library does (an open
   loop: a slow answer does not slow the offered load): p50/p95/p99 latency and error rate per shape.
2. M concurrent uploads of the 49-image dtu_scan65 set (one multipart request each): MB/s, and every
   stored image checked against the local file's SHA-256 (nothing lost).
Writes load.json, load.csv and load.png under --out.
"""

from __future__ import annotations

import asyncio
import csv
import hashlib
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from server.launch import start_server
from worker.bench.common import machine_info
from worker.settings import get_settings


def _datasets() -> Path:
    return Path(os.environ.get("PHOTOFIELD_DATASETS", get_settings().datasets_dir)).resolve()


POLL_INTERVAL = 1.0  # seconds between one client's requests


async def _poll(client: httpx.AsyncClient, job_id: str, until: float, lat: list[float], errors: list[str],
                offset: float):
    paths = [f"/api/v1/jobs/{job_id}", f"/api/v1/jobs/{job_id}/artifacts"]
    i = 0
    await asyncio.sleep(offset)  # clients spread over the interval, not in lockstep
    nxt = time.monotonic()
    while time.monotonic() < until:
        nxt += POLL_INTERVAL
        t0 = time.perf_counter()
        try:
            r = await client.get(paths[i % 2])
            if r.status_code != 200:
                errors.append(str(r.status_code))
        except httpx.HTTPError as e:
            errors.append(type(e).__name__)
        lat.append((time.perf_counter() - t0) * 1000)
        i += 1
        await asyncio.sleep(max(0.0, nxt - time.monotonic()))


async def _poll_all(url: str, token: str, job_id: str, clients: int, seconds: float) -> dict[str, Any]:
    lat: list[float] = []
    errors: list[str] = []
    limits = httpx.Limits(max_connections=clients + 10, max_keepalive_connections=clients + 10)
    async with httpx.AsyncClient(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=30,
                                 limits=limits) as c:
        until = time.monotonic() + seconds
        await asyncio.gather(*[_poll(c, job_id, until, lat, errors, i * POLL_INTERVAL / clients)
                               for i in range(clients)])
    a = np.asarray(lat)
    return {"poll_interval_s": POLL_INTERVAL, "requests": len(lat), "errors": len(errors), "error_rate": len(errors) / max(1, len(lat)),
            "rps": len(lat) / seconds, "p50_ms": float(np.percentile(a, 50)), "p95_ms": float(np.percentile(a, 95)),
            "p99_ms": float(np.percentile(a, 99)), "latencies_ms": a.tolist()}


async def _upload_one(c: httpx.AsyncClient, files: list[Path]) -> tuple[int, int, int]:
    scene = (await c.post("/api/v1/scenes", json={"name": "load"})).json()
    payload = [("files", (p.name, p.read_bytes(), "image/png")) for p in files]
    r = await c.post(f"/api/v1/scenes/{scene['id']}/images", files=payload)
    body = r.json()
    detail = (await c.get(f"/api/v1/scenes/{scene['id']}")).json()
    want = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in files}
    got = {i["name"]: i["sha256"] for i in detail["images"]}
    lost = sum(1 for n, h in want.items() if got.get(n) != h)
    return body["accepted"], lost, sum(p.stat().st_size for p in files)


async def _uploads(url: str, token: str, files: list[Path], concurrent: int) -> dict[str, Any]:
    async with httpx.AsyncClient(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=600) as c:
        t0 = time.perf_counter()
        res = await asyncio.gather(*[_upload_one(c, files) for _ in range(concurrent)])
        dt = time.perf_counter() - t0
    total = sum(r[2] for r in res)
    return {"concurrent": concurrent, "files_each": len(files), "accepted": sum(r[0] for r in res),
            "lost": sum(r[1] for r in res), "seconds": dt, "mb_per_s": total / dt / 1e6}


def _start_training(url: str, token: str, datasets: Path) -> str:
    """A gaussians job on a few temple views (a real training process competing for the cores)."""
    h = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=url, headers=h, timeout=120) as c:
        scene = c.post("/api/v1/scenes", json={"name": "bg"}).json()
        pngs = sorted((datasets / "middlebury_templeSparseRing").glob("*.png"))
        c.post(f"/api/v1/scenes/{scene['id']}/images",
               files=[("files", (p.name, p.read_bytes(), "image/png")) for p in pngs])
        job = c.post(f"/api/v1/scenes/{scene['id']}/jobs", json={"method": "gaussians", "preset": "balanced"})
        job_id = job.json()["id"]
        # measure against training itself, not the SfM that precedes it
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            j = c.get(f"/api/v1/jobs/{job_id}").json()
            if j["stage"] == "train" or j["state"] not in ("queued", "running"):
                break
            time.sleep(1)
        return job_id


def run_load_bench(out: Path, quick: bool = False) -> dict[str, Any]:
    datasets = _datasets()
    clients, seconds, uploads = (20, 8.0, 4) if quick else (100, 60.0, 20)
    dtu = sorted((datasets / "dtu_scan65" / "image").glob("*.png")) or sorted((datasets / "dtu_scan65").rglob("*.png"))
    dtu = [p for p in dtu if "mask" not in p.parts and "mask" not in p.name][:49]
    if quick:
        dtu = dtu[:8]
    shapes = {"embedded": {}}
    pg = os.environ.get("PHOTOFIELD_TEST_PG", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
    redis = os.environ.get("PHOTOFIELD_TEST_REDIS", "redis://127.0.0.1:6379")
    if not quick:
        shapes["postgres+redis"] = {"pg": pg, "redis": redis}
    results: dict[str, Any] = {"machine": machine_info(), "clients": clients, "seconds": seconds, "shapes": {}}
    for shape, cfg in shapes.items():
        tmp = Path(tempfile.mkdtemp(prefix="pf-load-"))
        data = tmp / "data"
        data.mkdir()
        extra: dict[str, str] = {}
        dbname = None
        if cfg:
            from sqlalchemy import create_engine, text

            dbname = f"pf_load_{int(time.time())}"
            admin = create_engine(cfg["pg"], isolation_level="AUTOCOMMIT")
            with admin.connect() as conn:
                conn.execute(text(f'CREATE DATABASE "{dbname}"'))
            import redis as redis_mod

            redis_mod.Redis.from_url(cfg["redis"] + "/9").flushdb()
            extra = {"PHOTOFIELD_DATABASE_URL": cfg["pg"].rsplit("/", 1)[0] + "/" + dbname,
                     "PHOTOFIELD_QUEUE_URL": cfg["redis"] + "/9"}
        srv = start_server(data, extra_env=extra, workers=1, fast_leases=False)
        try:
            job_id = _start_training(srv.url, srv.token, datasets)
            with httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {srv.token}"}) as c:
                stage_before = c.get(f"/api/v1/jobs/{job_id}").json()["stage"]
            poll = asyncio.run(_poll_all(srv.url, srv.token, job_id, clients, seconds))
            up = asyncio.run(_uploads(srv.url, srv.token, dtu, uploads))
            with httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {srv.token}"}) as c:
                j = c.get(f"/api/v1/jobs/{job_id}").json()
            results["shapes"][shape] = {"poll": poll, "uploads": up, "training_job_state": j["state"],
                                        "training_stage_during_poll": [stage_before, j["stage"]]}
        finally:
            srv.stop()
            shutil.rmtree(tmp, ignore_errors=True)
            if dbname:
                with admin.connect() as conn:
                    conn.execute(text(f'DROP DATABASE IF EXISTS "{dbname}" WITH (FORCE)'))
    _write(out, results)
    return {s: {k: v for k, v in r["poll"].items() if k != "latencies_ms"} | {"uploads": r["uploads"]}
            for s, r in results["shapes"].items()}


def _write(out: Path, results: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    slim = json.loads(json.dumps(results))
    for r in slim["shapes"].values():
        r["poll"].pop("latencies_ms", None)
    (out / "load.json").write_text(json.dumps(slim, indent=2))
    with open(out / "load.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["shape", "clients", "seconds", "requests", "rps", "p50_ms", "p95_ms", "p99_ms", "error_rate",
                    "uploads_concurrent", "upload_mb_per_s", "files_accepted", "files_lost"])
        for s, r in slim["shapes"].items():
            p, u = r["poll"], r["uploads"]
            w.writerow([s, results["clients"], results["seconds"], p["requests"], f"{p['rps']:.1f}",
                        f"{p['p50_ms']:.2f}", f"{p['p95_ms']:.2f}", f"{p['p99_ms']:.2f}", f"{p['error_rate']:.4f}",
                        u["concurrent"], f"{u['mb_per_s']:.2f}", u["accepted"], u["lost"]])
    fig, ax = plt.subplots(figsize=(7, 4))
    for s, r in results["shapes"].items():
        a = np.sort(np.asarray(r["poll"]["latencies_ms"]))
        ax.plot(a, np.linspace(0, 1, len(a)), label=f"{s}: p95 {r['poll']['p95_ms']:.1f} ms")
    ax.axvline(50, color="grey", ls="--", lw=0.8, label="target p95 50 ms")
    ax.set_xscale("log")
    ax.set_xlabel("latency (ms)")
    ax.set_ylabel("fraction of requests")
    ax.set_title(f"{results['clients']} clients polling every {POLL_INTERVAL:g} s, training running")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "load.png", dpi=110)
    plt.close(fig)
