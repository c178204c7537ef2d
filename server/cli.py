"""The `photofield` command: serve, worker, reconstruct, render, bench, token, webhook-secret; and, against a
running service, submit, jobs, get (server/cli_remote.py)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import typer

app = typer.Typer(help="Photofield: photos to 3D (SfM, Gaussian splatting, NeRF).", no_args_is_help=True,
                  pretty_exceptions_enable=False)
token_app = typer.Typer(help="API tokens.", no_args_is_help=True)
app.add_typer(token_app, name="token")


def _settings(data: Path | None):
    from worker.settings import Settings

    if data is not None:
        os.environ["PHOTOFIELD_DATA_DIR"] = str(data.resolve())
    s = Settings()
    s.ensure_dirs()
    return s


@app.command()
def serve(host: str = "127.0.0.1", port: int = 8000, data: Path | None = typer.Option(None, help="Data folder"),
          workers: int | None = typer.Option(None, help="Embedded worker processes (default from settings)")):
    """Run the API, the web client and an embedded worker pool in one process tree."""
    import uvicorn

    from server.app import create_app
    from server.security import uvicorn_log_config

    settings = _settings(data)
    app_ = create_app(settings)  # migrates the database before workers start
    _first_signin(app_.state.pf.db, host, port)
    n = settings.embedded_workers if workers is None else workers
    env = {**os.environ, "PHOTOFIELD_DATA_DIR": str(settings.data_dir.resolve()),
           "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}
    from worker.runtime.procs import die_with_parent

    procs = [subprocess.Popen([sys.executable, "-m", "server.cli", "worker"], env=env, preexec_fn=die_with_parent)
             for _ in range(n)]

    def stop(*_):
        for p in procs:
            p.terminate()

    try:
        # the access log and the WebSocket lines go through RedactSecrets: no token or ticket is written
        uvicorn.run(app_, host=host, port=port, log_level="info", ws="websockets", log_config=uvicorn_log_config())
    finally:
        stop()
        for p in procs:
            try:
                p.wait(timeout=settings.cancel_grace_seconds * 2 + 5)
            except subprocess.TimeoutExpired:
                p.kill()


def _first_signin(db, host: str, port: int) -> None:
    """While no owner exists, a one-time sign-in link (the code is not a token: server/signin.py)."""
    from server import signin

    if signin.has_owner(db):
        return
    link = signin.signin_link(host, port, signin.create_code(db))
    typer.echo(f"\nNo owner yet. Open this link within {signin.CODE_SECONDS // 60} minutes to sign in (it works "
               f"once):\n\n    {link}\n", err=True)


@app.command()
def worker(pool: str = typer.Option("all", help="cpu | gpu | all"), concurrency: int = 1,
           data: Path | None = typer.Option(None, help="Data folder")):
    """Run a worker against the configured database and queue."""
    import logging

    from worker.runtime.worker import Worker
    from worker.store import Database

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    settings = _settings(data)
    Database(settings.db_url).migrate()
    pools = ("cpu", "gpu") if pool == "all" else (pool,)
    Worker(settings, pools=pools, concurrency=concurrency).run()


def _parse_opts(items: list[str]) -> dict:
    out = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep:
            raise typer.BadParameter(f"--option takes KEY=VALUE, got {it!r}")
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


@app.command()
def reconstruct(input: Path = typer.Argument(..., help="Folder of images, zip, video, or dataset folder"),
                out: Path = typer.Option(..., "--out", help="Output folder"),
                method: str = typer.Option("gaussians", help="gaussians | nerf | sfm"),
                preset: str = typer.Option("balanced", help="preview | balanced | quality | auto"),
                poses: Path | None = typer.Option(None, help="Known poses: transforms.json or COLMAP sparse/"),
                eval_split: str = typer.Option("auto", help="auto | test | every-8th | none"),
                device: str = typer.Option("auto", help="auto | cpu | cuda"),
                seed: int = 0,
                downscale: float | None = typer.Option(None, help="Train/evaluate at 1/N resolution (e.g. 2)"),
                max_seconds: float | None = typer.Option(None, help="Training time budget (overrides preset)"),
                option: list[str] = typer.Option([], "--option", "-o", help="Extra option KEY=VALUE")):
    """Run the whole pipeline in-process and write DESIGN.md §3's layout under --out."""
    from worker.context import StageContext, free_cores, pick_device
    from worker.errors import Canceled, PipelineError
    from worker.pipeline import ReconstructRequest
    from worker.pipeline import reconstruct as run

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if not input.exists():
        typer.echo(f"error: {input} does not exist", err=True)
        raise typer.Exit(2)
    if method not in ("sfm", "gaussians", "nerf"):
        typer.echo(f"error: unknown method {method!r}", err=True)
        raise typer.Exit(2)
    opts = _parse_opts(option)
    if downscale:
        opts["downscale"] = downscale
    if max_seconds:
        opts["max_seconds"] = max_seconds
    import torch

    threads = free_cores()
    torch.set_num_threads(threads)
    t0 = time.monotonic()

    def on_event(kind: str, data: dict) -> None:
        if kind == "stage":
            typer.echo(f"[{time.monotonic() - t0:7.1f}s] stage {data['stage']}", err=True)
        elif kind == "warning":
            typer.echo(f"[{time.monotonic() - t0:7.1f}s] warning {data['code']}: {data['message']}", err=True)
        elif kind == "progress" and data.get("message"):
            typer.echo(f"[{time.monotonic() - t0:7.1f}s]   {data['progress'] * 100:5.1f}% {data['message']}", err=True)

    ctx = StageContext(out_dir=out, device=pick_device(device), threads=threads, seed=seed, on_event=on_event)
    req = ReconstructRequest(input_path=input, out_dir=out, method=method, preset=preset, options=opts,
                             eval_split=eval_split, poses=poses)
    try:
        report = run(req, ctx)
    except PipelineError as e:
        typer.echo(f"error {e.code}: {e.message}\nhint: {e.hint}", err=True)
        raise typer.Exit(1) from None
    except Canceled:
        typer.echo("canceled", err=True)
        raise typer.Exit(130) from None
    except Exception as e:  # report.json holds the traceback
        typer.echo(f"error INTERNAL: {type(e).__name__}: {e} (details in {out / 'report.json'})", err=True)
        raise typer.Exit(1) from None
    m = report.get("metrics") or {}
    summary = {k: m.get(k) for k in ("psnr", "ssim", "train_seconds", "n_gaussians", "n_params", "model_bytes")
               if k in m}
    typer.echo(json.dumps({"status": report["status"], "out": str(out), **summary}))


@app.command()
def render(job_dir: Path = typer.Argument(..., help="A finished gaussians or nerf job's folder (reconstruct --out)"),
           out: Path = typer.Option(Path("fly.mp4"), "--out", help="The MP4 to write"),
           path: str = typer.Option("orbit", help="orbit | spiral | training | keyframes"),
           keyframes: Path | None = typer.Option(None, help="keyframes path: JSON list of {position, rotation | "
                                                            "look_at, time} in the normalised frame"),
           seconds: float = 4.0, fps: int = 24, width: int = 640, height: int = 360,
           fov: float | None = typer.Option(None, help="Vertical field of view (default: the cameras' mean)"),
           device: str = typer.Option("auto", help="auto | cpu | cuda")):
    """Render a fly-through video (H.264 MP4) of a finished job along a camera path, offline."""
    from worker.video.flythrough import render_video
    from worker.video.job import config_from_options

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    opts = {"path": path, "seconds": seconds, "fps": fps, "width": width, "height": height, "fov_deg": fov}
    if keyframes is not None:
        opts["keyframes"] = json.loads(keyframes.read_text())
    started = time.monotonic()
    try:
        stats = render_video(job_dir, config_from_options(opts), out, device=device)
    except (ValueError, FileNotFoundError, KeyError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(json.dumps({"out": str(out), **stats, "wall_seconds": round(time.monotonic() - started, 2)}))


@app.command()
def bench(suite: str = typer.Argument("sfm", help="sfm | gaussians | nerf | speed-accuracy | stability | size | "
                                                  "video | load | stream"),
          out: Path = typer.Option(Path("out/bench"), "--out"), quick: bool = False,
          datasets: str = typer.Option("", help="speed-accuracy, size: comma list of datasets (default all)"),
          methods: str = typer.Option("", help="speed-accuracy, stability, size, video: comma list of methods"),
          presets: str = typer.Option("", help="speed-accuracy: comma list of presets"),
          charts: bool = typer.Option(False, "--charts", help="speed-accuracy, stability, size: run nothing, "
                                                               "redraw the CSV, JSON and charts from --out's runs"),
          keep_stale: bool = typer.Option(False, "--keep-stale", help="speed-accuracy, stability, size: reuse a "
                                          "finished run made by other engine code (by default it runs again)")):
    """Benchmarks: write JSON, CSV and PNG charts under --out. The multi-run suites resume: a run already
    finished under --out by the same engine code is reused, so a grid can be completed in parts with the
    filters."""
    import importlib
    import inspect

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    module_name = {"speed-accuracy": "speed_accuracy"}.get(suite, suite)
    try:
        mod = importlib.import_module(f"worker.bench.{module_name}")
    except ModuleNotFoundError:
        try:
            mod = importlib.import_module(f"server.bench.{module_name}")
        except ModuleNotFoundError:
            typer.echo(f"error: unknown suite {suite!r}", err=True)
            raise typer.Exit(2) from None
    fn = getattr(mod, f"run_{module_name}_bench")
    out.mkdir(parents=True, exist_ok=True)
    filters = {k: v for k, v in (("datasets", datasets), ("methods", methods), ("presets", presets),
                                 ("charts_only", charts), ("keep_stale", keep_stale)) if v}
    accepted = inspect.signature(fn).parameters
    bad = [k for k in filters if k not in accepted]
    if bad:
        flags = ", ".join({"charts_only": "--charts", "keep_stale": "--keep-stale"}.get(k, f"--{k}") for k in bad)
        typer.echo(f"error: suite {suite!r} takes no {flags}", err=True)
        raise typer.Exit(2)
    try:
        result = fn(out, quick=quick, **filters)
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(json.dumps(result, indent=1, default=str)[:4000])


@app.command("webhook-secret")
def webhook_secret(data: Path | None = typer.Option(None, help="Data folder")):
    """Print the secret that signs webhook deliveries (PHOTOFIELD_WEBHOOK_SECRET, else the data folder's)."""
    from worker.runtime.webhooks import signing_secret

    typer.echo(signing_secret(_settings(data)))


@token_app.command("create")
def token_create(name: str, role: str = typer.Option("user", help="user | operator"),
                 data: Path | None = typer.Option(None, help="Data folder")):
    """Create a token for owner NAME (created if new). Prints the token alone on the last line."""
    from server.auth import create_token
    from worker.store import Database

    settings = _settings(data)
    db = Database(settings.db_url)
    db.migrate()
    secret = create_token(db, name, role=role if role != "user" else None)
    typer.echo(f"token for {name} ({role}):", err=True)
    typer.echo(secret)


@token_app.command("list")
def token_list(data: Path | None = typer.Option(None, help="Data folder")):
    from server.auth import list_tokens
    from worker.store import Database

    settings = _settings(data)
    db = Database(settings.db_url)
    db.migrate()
    for t in list_tokens(db):
        typer.echo(f"{t['id']}  {t['prefix']}…  owner={t['owner']} role={t['role']} name={t['name']} "
                   f"{'REVOKED' if t['revoked'] else 'active'}")


@token_app.command("revoke")
def token_revoke(token_id: str, data: Path | None = typer.Option(None, help="Data folder")):
    from server.auth import revoke_token
    from worker.store import Database

    settings = _settings(data)
    db = Database(settings.db_url)
    db.migrate()
    if not revoke_token(db, token_id, settings.queue):
        typer.echo(f"no token {token_id}", err=True)
        raise typer.Exit(1)
    typer.echo("revoked")


def _register_remote() -> None:
    from server import cli_remote

    app.command("submit")(cli_remote.submit)
    app.command("jobs")(cli_remote.jobs)
    app.command("get")(cli_remote.get)


_register_remote()


if __name__ == "__main__":
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    app()
