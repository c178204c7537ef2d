"""The Python client and `photofield submit` against a live `photofield serve`: a temple SfM job end to end,
uploads that resume from the parts the server has, events that resume after Last-Event-ID, downloads that
resume with a Range request."""

from __future__ import annotations

import json
import subprocess
import sys

import httpx
import pytest

from photofield_client import Client
from server.launch import start_server
from tests.conftest import REPO

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = tmp_path_factory.mktemp("client") / "data"
    data.mkdir()
    srv = start_server(data, workers=1)
    yield srv
    srv.stop()


def counting_client(srv) -> tuple[Client, list[tuple[str, str, int]]]:
    """A Client whose requests are recorded as (method, path, status)."""
    seen: list[tuple[str, str, int]] = []
    c = Client(srv.url, token=srv.token, timeout=120)
    c.http.event_hooks["response"] = [lambda r: seen.append((r.request.method, r.request.url.path, r.status_code))]
    return c, seen


def test_client_runs_a_temple_job_end_to_end(server, datasets, tmp_path):
    pngs = sorted((datasets / "middlebury_templeSparseRing").glob("*.png"))
    c, seen = counting_client(server)
    scene = c.create_scene("temple")

    # An interrupted upload: the first part arrived, then the client went away. Resuming sends the rest only.
    first = pngs[0]
    part = 65536
    session = c.call("createUpload", json_body={"name": first.name, "size": first.stat().st_size,
                                                "part_size": part}, scene_id=scene["id"])
    c.call("putUploadPart", content=first.read_bytes()[:part], upload_id=session["id"], part=0)
    seen.clear()
    res = c.upload(scene["id"], first, upload_id=session["id"], part_size=part)
    assert res["accepted"] == 1, res
    puts = [p for m, p, _ in seen if m == "PUT"]
    n_parts = -(-first.stat().st_size // part)
    assert n_parts >= 3 and len(puts) == n_parts - 1 and not any(p.endswith("/parts/0") for p in puts)
    for png in pngs[1:]:
        assert c.upload(scene["id"], png)["accepted"] == 1

    job = c.create_job(scene["id"], "sfm", "balanced")
    events = list(c.events(job["id"]))
    assert events[-1].event == "end"
    ids = [e.id for e in events if e.id is not None]
    assert ids == sorted(set(ids)) and len(ids) >= 3
    kinds = {e.event for e in events}
    assert {"stage", "progress", "job"} <= kinds
    # Resuming after an event id gives exactly the events after it.
    mid = ids[len(ids) // 2]
    again = [e.id for e in c.events(job["id"], last_event_id=mid) if e.id is not None]
    assert again == [i for i in ids if i > mid]

    done = c.get_job(job["id"])
    assert done["state"] == "succeeded", done
    listed = c.list_jobs(scene_id=scene["id"])
    assert [j["id"] for j in listed["items"]] == [job["id"]]
    names = {a["name"] for a in c.list_artifacts(job["id"])}
    assert "cameras.json" in names

    whole = c.download(job["id"], "cameras.json", tmp_path / "cameras.json")
    data = whole.read_bytes()
    assert len(json.loads(data)["cameras"]) == 16
    # An interrupted download resumes with a Range request and ends byte-identical.
    resumed = tmp_path / "again" / "cameras.json"
    resumed.parent.mkdir()
    (resumed.parent / "cameras.json.part").write_bytes(data[: len(data) // 3])
    seen.clear()
    c.download(job["id"], "cameras.json", resumed)
    assert resumed.read_bytes() == data and not (resumed.parent / "cameras.json.part").exists()
    assert [s for m, p, s in seen if p.endswith("/artifacts/cameras.json")] == [206]


def test_submit_jobs_get_cli(server, datasets, tmp_path):
    temple = datasets / "middlebury_templeSparseRing"
    cfg = tmp_path / "config.toml"
    cfg.write_text(f'[servers."{server.url}"]\ntoken = "{server.token}"\n')
    env = {**server.env, "PHOTOFIELD_CONFIG": str(cfg), "XDG_STATE_HOME": str(tmp_path / "state")}
    env.pop("PHOTOFIELD_TOKEN", None)

    def cli(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "server.cli", *args], env=env, capture_output=True, text=True,
                              timeout=timeout, cwd=REPO)

    out = tmp_path / "out"
    r = cli("submit", str(temple), "--server", server.url, "--method", "sfm", "--get", "cameras.json",
            "--get", "points.ply", "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    job = json.loads(r.stdout.strip().splitlines()[-1])
    assert job["state"] == "succeeded" and sorted(job["downloaded"]) == [str(out / "cameras.json"),
                                                                         str(out / "points.ply")]
    assert len(json.loads((out / "cameras.json").read_text())["cameras"]) == 16
    assert (out / "points.ply").read_bytes().startswith(b"ply")
    assert "16 accepted, 0 rejected" in r.stderr and "stage sfm" in r.stderr
    assert not list((tmp_path / "state").rglob("*.json"))  # a finished submit leaves no resume state

    listing = cli("jobs", "--server", server.url, "--json")
    assert listing.returncode == 0, listing.stderr
    assert job["id"] in {j["id"] for j in json.loads(listing.stdout)["items"]}
    got = cli("get", job["id"], "sparse.zip", "--server", server.url, "--out", str(tmp_path / "m.zip"))
    assert got.returncode == 0 and (tmp_path / "m.zip").read_bytes()[:2] == b"PK", got.stderr
    # Without a token: a clear refusal that says where the token goes.
    env["PHOTOFIELD_CONFIG"] = str(tmp_path / "none.toml")
    bare = cli("jobs", "--server", server.url)
    assert bare.returncode == 2 and "PHOTOFIELD_TOKEN" in bare.stderr
    # A wrong token: the server's problem, not a traceback.
    env["PHOTOFIELD_TOKEN"] = "pf_wrong"
    wrong = cli("jobs", "--server", server.url)
    assert wrong.returncode == 1 and "UNAUTHORIZED" in wrong.stderr
    assert httpx.get(server.url + "/healthz").status_code == 200
