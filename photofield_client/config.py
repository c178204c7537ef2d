"""Where the client finds its server and token: never a command-line flag (shell history keeps those).

Order: the `PHOTOFIELD_TOKEN` environment variable; else the config file's `[servers."URL"]` table for the
server in use; else its top-level `token`. The file is `PHOTOFIELD_CONFIG`, else
`$XDG_CONFIG_HOME/photofield/config.toml` (`~/.config/photofield/config.toml`):

    server = "http://127.0.0.1:8000"      # the default --server
    token = "pf_…"

    [servers."https://photofield.example"]
    token = "pf_…"
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

DEFAULT_SERVER = "http://127.0.0.1:8000"


def config_path() -> Path:
    if os.environ.get("PHOTOFIELD_CONFIG"):
        return Path(os.environ["PHOTOFIELD_CONFIG"])
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "photofield" / "config.toml"


def load_config(path: Path | None = None) -> dict:
    path = path or config_path()
    if not path.is_file():
        return {}
    with open(path, "rb") as f:
        return tomllib.load(f)


def resolve_server(server: str | None, config: dict | None = None) -> str:
    config = load_config() if config is None else config
    return (server or os.environ.get("PHOTOFIELD_SERVER") or config.get("server") or DEFAULT_SERVER).rstrip("/")


def resolve_token(server: str, config: dict | None = None) -> str | None:
    if os.environ.get("PHOTOFIELD_TOKEN"):
        return os.environ["PHOTOFIELD_TOKEN"].strip()
    config = load_config() if config is None else config
    per = (config.get("servers") or {}).get(server.rstrip("/")) or (config.get("servers") or {}).get(server)
    if isinstance(per, dict) and per.get("token"):
        return str(per["token"]).strip()
    tok = config.get("token")
    return str(tok).strip() if tok else None
