"""Bearer tokens, owners and the operator role."""

import subprocess
import sys

from tests.conftest import REPO


def test_no_token_is_401_problem(client):
    r = client.get("/api/v1/scenes")
    assert r.status_code == 401
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["code"] == "UNAUTHORIZED"
    assert r.headers["www-authenticate"] == "Bearer"


def test_bad_and_revoked_tokens_are_401(client, app, make_token):
    from server.auth import list_tokens, revoke_token

    assert client.get("/api/v1/scenes", headers={"Authorization": "Bearer pf_nope"}).status_code == 401
    tok = make_token("bob")
    h = {"Authorization": f"Bearer {tok}"}
    assert client.get("/api/v1/scenes", headers=h).status_code == 200
    (row,) = [t for t in list_tokens(app.state.pf.db) if t["owner"] == "bob"]
    assert revoke_token(app.state.pf.db, row["id"])
    assert client.get("/api/v1/scenes", headers=h).status_code == 401


def test_tokens_are_stored_hashed(app, make_token):
    from sqlalchemy import select

    from worker.store import Token

    secret = make_token("carol")
    with app.state.pf.db.session() as s:
        hashes = s.scalars(select(Token.token_hash)).all()
    assert secret not in hashes and all(len(h) == 64 for h in hashes)


def test_other_owners_ids_are_404(client, make_token):
    a = {"Authorization": f"Bearer {make_token('alice')}"}
    b = {"Authorization": f"Bearer {make_token('bob')}"}
    scene = client.post("/api/v1/scenes", json={"name": "mine"}, headers=a).json()
    assert client.get(f"/api/v1/scenes/{scene['id']}", headers=a).status_code == 200
    r = client.get(f"/api/v1/scenes/{scene['id']}", headers=b)
    assert r.status_code == 404 and r.json()["code"] == "NOT_FOUND"
    assert client.delete(f"/api/v1/scenes/{scene['id']}", headers=b).status_code == 404
    assert client.get("/api/v1/scenes", headers=b).json()["total"] == 0


def test_operator_sees_workers_and_queue_users_do_not(client, make_token):
    user = {"Authorization": f"Bearer {make_token('alice')}"}
    op = {"Authorization": f"Bearer {make_token('ops', role='operator')}"}
    assert client.get("/api/v1/workers", headers=user).status_code == 403
    assert client.get("/api/v1/queue", headers=user).status_code == 403
    assert client.get("/api/v1/workers", headers=op).status_code == 200
    q = client.get("/api/v1/queue", headers=op).json()
    assert set(q["pools"]) == {"cpu", "gpu"}


def test_failed_auth_is_rate_limited(app, client):
    app.state.pf.auth_limiter.per_minute = 5
    codes = [client.get("/api/v1/scenes", headers={"Authorization": "Bearer pf_x"}).status_code for _ in range(7)]
    assert codes[:5] == [401] * 5 and codes[-1] == 429


def test_token_cli_prints_token_on_last_line(tmp_path):
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-m", "server.cli", "token", "create", "dave", "--data",
                          str(tmp_path / "d")], capture_output=True, text=True, cwd=REPO, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    token = out.stdout.strip().splitlines()[-1]
    assert token.startswith("pf_") and len(token) > 30
    listing = subprocess.run([sys.executable, "-m", "server.cli", "token", "list", "--data", str(tmp_path / "d")],
                             capture_output=True, text=True, cwd=REPO, env=env, timeout=120)
    assert "owner=dave" in listing.stdout and token not in listing.stdout


def test_options_say_what_presets_typically_cost(client, make_token):
    """GET /options carries each preset's typical cost from the committed benchmark files."""
    h = {"Authorization": f"Bearer {make_token()}"}
    body = client.get("/api/v1/options", headers=h).json()
    by = {m["method"]: {p["name"]: p for p in m["presets"]} for m in body["methods"]}
    costed = [m for m in ("gaussians", "nerf") if by[m]["preview"]["typical"]]
    assert costed, "no training method's presets are costed"
    for method in costed:
        t = by[method]["preview"]["typical"]
        assert (REPO / t["source"]).is_file(), t["source"]
        assert t["train_seconds"] > 0 and t["psnr"] > 10 and t["model_bytes"] > 0, t
        assert t["source"].startswith("docs/benchmarks/") and t["datasets"]
        assert by[method]["balanced"]["typical"]["train_seconds"] > t["train_seconds"]
