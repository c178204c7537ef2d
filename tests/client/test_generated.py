"""photofield_client's models are what the spec makes, and the package stands alone (no server, no worker)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
PKG = REPO / "photofield_client"


def test_regenerating_the_models_is_a_no_op():
    r = subprocess.run([sys.executable, "scripts/gen_client.py", "--check"], cwd=REPO, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr


def test_every_operation_and_schema_of_the_spec_is_generated():
    from photofield_client import models

    spec = yaml.safe_load((REPO / "api-spec" / "openapi.yaml").read_text())
    ops = {op["operationId"]: (m.upper(), p) for p, item in spec["paths"].items() for m, op in item.items()
           if isinstance(op, dict) and "operationId" in op}
    assert models.OPERATIONS == ops
    assert set(spec["components"]["schemas"]) <= set(vars(models))
    # Required properties are required keys; the others are not.
    assert models.Job.__required_keys__ == set(spec["components"]["schemas"]["Job"]["required"])
    assert "secret" in models.ShareCreated.__required_keys__ and "id" in models.ShareCreated.__required_keys__


def test_the_client_imports_neither_server_nor_worker():
    for f in PKG.rglob("*.py"):
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            for n in names:
                assert n.split(".")[0] not in ("server", "worker"), f"{f.name} imports {n}"
    code = ("import sys, photofield_client, photofield_client.client; "
            "assert not any(m.split('.')[0] in ('server', 'worker') for m in sys.modules), sorted(sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], cwd=REPO).returncode == 0


def test_token_comes_from_env_or_config_never_a_flag(tmp_path, monkeypatch):
    from photofield_client.config import resolve_server, resolve_token

    cfg = tmp_path / "config.toml"
    cfg.write_text('server = "http://a:1"\ntoken = "pf_top"\n[servers."http://b:2"]\ntoken = "pf_b"\n')
    monkeypatch.setenv("PHOTOFIELD_CONFIG", str(cfg))
    monkeypatch.delenv("PHOTOFIELD_TOKEN", raising=False)
    monkeypatch.delenv("PHOTOFIELD_SERVER", raising=False)
    assert resolve_server(None) == "http://a:1"
    assert resolve_token("http://b:2") == "pf_b" and resolve_token("http://b:2/") == "pf_b"
    assert resolve_token("http://a:1") == "pf_top"
    monkeypatch.setenv("PHOTOFIELD_TOKEN", "pf_env")
    assert resolve_token("http://b:2") == "pf_env"
    for verb in ("submit", "jobs", "get"):
        out = subprocess.run([sys.executable, "-m", "server.cli", verb, "--help"], cwd=REPO, capture_output=True,
                             text=True, env={"COLUMNS": "200", "PATH": "/usr/bin:/bin"})
        assert out.returncode == 0 and "--server" in out.stdout and "--token" not in out.stdout, verb
