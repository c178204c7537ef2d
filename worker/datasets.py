"""Where the shared (never committed) datasets live: $PHOTOFIELD_DATASETS, else <repo>/../shared/datasets."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def datasets_dir() -> Path:
    env = os.environ.get("PHOTOFIELD_DATASETS")
    if env:
        p = Path(env)
        return p if p.is_absolute() else (REPO_ROOT / p).resolve()
    return (REPO_ROOT / ".." / "shared" / "datasets").resolve()
