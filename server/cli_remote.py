"""`photofield submit | jobs | get`: the CLI verbs that drive a running service over HTTP, through
photofield_client. The token comes from PHOTOFIELD_TOKEN or the config file (photofield_client/config.py),
never from a flag."""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

import typer

from photofield_client import ApiError, Client, Event
from photofield_client.config import config_path, resolve_server

UPLOADABLE = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".heic", ".heif", ".webp", ".exr", ".bmp", ".zip",
              ".mp4", ".mov", ".m4v", ".webm", ".mkv", ".avi"}
SERVER_HELP = "The service's URL (default: PHOTOFIELD_SERVER, the config file's `server`, http://127.0.0.1:8000)"


def _client(server: str | None) -> Client:
    c = Client(resolve_server(server))
    if not c.token:
        typer.echo(f"error: no token for {c.server}: set PHOTOFIELD_TOKEN or put `token = \"pf_…\"` in "
                   f"{config_path()} (a [servers.\"{c.server}\"] table for this server); create one with "
                   "`photofield token create NAME`", err=True)
        raise typer.Exit(2)
    return c


def _fail(e: Exception) -> typer.Exit:
    typer.echo(f"error: {e}", err=True)
    return typer.Exit(1)


def photo_files(paths: list[Path]) -> list[Path]:
    """The files to upload: each file given, and the uploadable files under each folder given (sorted)."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            out += sorted(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in UPLOADABLE)
        elif p.is_file():
            out.append(p)
        else:
            raise typer.BadParameter(f"{p} does not exist")
    if not out:
        raise typer.BadParameter("no photos, zip or video found in what was given")
    return out


class SubmitState:
    """What an interrupted `submit` of the same files to the same server had done (scene, uploads, job), so
    running it again resumes instead of starting over. Kept under $XDG_STATE_HOME/photofield/submits/."""

    def __init__(self, server: str, files: list[Path]):
        key = hashlib.sha256(json.dumps([server] + [[str(f.resolve()), f.stat().st_size] for f in files])
                             .encode()).hexdigest()[:24]
        base = Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state")
        self.path = base / "photofield" / "submits" / f"{key}.json"
        self.data: dict = json.loads(self.path.read_text()) if self.path.is_file() else {}
        self.data.setdefault("uploads", {})
        self.data.setdefault("done", [])

    def save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text(json.dumps(self.data))

    def clear(self) -> None:
        self.path.unlink(missing_ok=True)


def _upload_all(c: Client, state: SubmitState, files: list[Path]) -> tuple[int, int]:
    accepted = rejected = 0
    todo = [f for f in files if str(f.resolve()) not in state.data["done"]]
    with typer.progressbar(length=sum(f.stat().st_size for f in todo) or 1, label="upload", file=sys.stderr) as bar:
        for f in todo:
            key = str(f.resolve())

            def remember(upload_id: str, key: str = key) -> None:
                state.data["uploads"][key] = upload_id
                state.save()

            res = c.upload(state.data["scene_id"], f, upload_id=state.data["uploads"].get(key),
                           on_bytes=bar.update, on_session=remember)
            for r in res["files"]:
                if not r["accepted"]:
                    typer.echo(f"\nrejected {r['name']}: {r.get('code')}: {r.get('reason')}", err=True)
            accepted, rejected = accepted + res["accepted"], rejected + res["rejected"]
            state.data["done"].append(key)
            state.data["uploads"].pop(key, None)
            state.save()
    return accepted, rejected


def _follow(c: Client, job_id: str) -> dict:
    last = {"stage": None}
    tty = sys.stderr.isatty()

    def show(ev: Event) -> None:
        d = ev.data if isinstance(ev.data, dict) else {}
        if ev.event == "stage" and d.get("stage") != last["stage"]:
            last["stage"] = d.get("stage")
            typer.echo(("\n" if tty else "") + f"stage {d.get('stage')}", err=True)
        elif ev.event == "progress":
            frac = float(d.get("progress") or 0)
            bar = "#" * int(frac * 30)
            line = f"  [{bar:<30}] {frac * 100:5.1f}% {str(d.get('message') or '')[:60]}"
            if tty:
                sys.stderr.write("\r" + line.ljust(100))
                sys.stderr.flush()
            elif int(frac * 100) % 25 == 0:
                typer.echo(line, err=True)
        elif ev.event == "warning":
            typer.echo(f"\nwarning {d.get('code')}: {d.get('message')}", err=True)
        elif ev.event == "state":
            typer.echo(("\n" if tty else "") + f"state {d.get('state')}", err=True)

    return dict(c.wait(job_id, show))


def submit(photos: list[Path] = typer.Argument(..., help="Photos, folders of photos, a zip or a video"),
           server: str | None = typer.Option(None, help=SERVER_HELP),
           method: str = typer.Option("gaussians", help="gaussians | nerf | sfm"),
           preset: str = typer.Option("balanced", help="preview | balanced | quality | auto"),
           option: list[str] = typer.Option([], "--option", "-o", help="Job option KEY=VALUE"),
           name: str | None = typer.Option(None, help="Scene name (default: the first folder's name)"),
           get: list[str] = typer.Option([], "--get", help="An artifact to download when the job succeeds"),
           out: Path = typer.Option(Path("."), "--out", help="Where --get puts the artifacts"),
           follow: bool = typer.Option(True, help="Follow the job's events until it finishes")):
    """Upload photos (chunked, resumable: run it again after an interruption), start a job, follow its
    progress and download the artifacts named by --get. Prints the job as JSON on the last line."""
    from server.cli import _parse_opts

    files = photo_files(photos)
    c = _client(server)
    state = SubmitState(c.server, files)
    try:
        if "scene_id" not in state.data:
            state.data["scene_id"] = c.create_scene(name or photos[0].resolve().name)["id"]
            state.save()
        if "job_id" not in state.data:
            accepted, rejected = _upload_all(c, state, files)
            typer.echo(f"scene {state.data['scene_id']}: {accepted} accepted, {rejected} rejected", err=True)
            job = c.create_job(state.data["scene_id"], method, preset, _parse_opts(option))
            state.data["job_id"] = job["id"]
            state.save()
        job_id = state.data["job_id"]
        typer.echo(f"job {job_id}", err=True)
        if not follow:
            state.clear()
            typer.echo(json.dumps(dict(c.get_job(job_id))))
            return
        job = _follow(c, job_id)
        state.clear()
        if job["state"] != "succeeded":
            err = job.get("error") or {}
            typer.echo(f"\njob {job['state']}: {err.get('code')}: {err.get('message')}"
                       + (f"\nhint: {err['hint']}" if err.get("hint") else ""), err=True)
            typer.echo(json.dumps(job))
            raise typer.Exit(1)
        job["downloaded"] = [str(_download(c, job_id, g, out / Path(g).name)) for g in get]
        typer.echo(json.dumps(job))
    except ApiError as e:
        raise _fail(e) from None
    except OSError as e:  # the server is unreachable, or a file could not be read
        raise _fail(e) from None


def _download(c: Client, job_id: str, name: str, dest: Path) -> Path:
    with typer.progressbar(length=1, label=name, file=sys.stderr) as bar:
        def progress(done: int, total: int) -> None:
            bar.length = max(total, 1)
            bar.update(done - bar.pos)

        return c.download(job_id, name, dest, on_bytes=progress)


def jobs(server: str | None = typer.Option(None, help=SERVER_HELP),
         state: str | None = typer.Option(None, help="queued | running | succeeded | failed | canceled"),
         limit: int = 50, as_json: bool = typer.Option(False, "--json", help="The JobList document")):
    """List your jobs on the service, newest first."""
    c = _client(server)
    try:
        listing = c.list_jobs(state=state, limit=limit)
    except (ApiError, OSError) as e:
        raise _fail(e) from None
    if as_json:
        typer.echo(json.dumps(listing))
        return
    for j in listing["items"]:
        typer.echo(f"{j['id']}  {j['state']:<9} {j['method']:<9} {j['preset']:<9} {j['progress'] * 100:5.1f}%  "
                   f"{j['created_at']}")


def get(job: str = typer.Argument(..., help="Job id"), artifact: str = typer.Argument(..., help="Artifact name"),
        server: str | None = typer.Option(None, help=SERVER_HELP),
        out: Path | None = typer.Option(None, "--out", help="File to write (default: the artifact's name)")):
    """Download one artifact of a job (an interrupted download resumes where it stopped)."""
    c = _client(server)
    try:
        typer.echo(str(_download(c, job, artifact, out or Path(Path(artifact).name))))
    except (ApiError, OSError) as e:
        raise _fail(e) from None
