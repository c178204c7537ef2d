"""Files on disk: content-addressed blobs, scene folders, job folders. Paths never come from clients."""

from __future__ import annotations

import hashlib
import os
import re
import secrets
import shutil
from collections.abc import Callable
from pathlib import Path

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def safe_name(name: str, fallback: str = "file") -> str:
    """A client-supplied file name reduced to a harmless base name (for display and render naming only)."""
    base = name.replace("\\", "/").rsplit("/", 1)[-1]
    base = _SAFE.sub("_", base).strip("._") or fallback
    return base[:120]


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


class Storage:
    def __init__(self, root: Path):
        self.root = Path(root)

    def blob_path(self, sha: str) -> Path:
        if not re.fullmatch(r"[0-9a-f]{64}", sha):
            raise ValueError("bad content hash")
        return self.root / "blobs" / sha[:2] / sha

    def put_blob(self, src: Path, sha: str | None = None) -> str:
        """Move a finished temporary file into the blob store under its content hash."""
        sha = sha or sha256_file(src)
        dst = self.blob_path(sha)
        if dst.exists():
            src.unlink(missing_ok=True)
        else:
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
        return sha

    def tmp_path(self, name: str) -> Path:
        p = self.root / "tmp" / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def scene_dir(self, scene_id: str) -> Path:
        return self.root / "scenes" / scene_id

    def job_dir(self, job_id: str) -> Path:
        return self.root / "jobs" / job_id

    def upload_dir(self, upload_id: str) -> Path:
        return self.root / "uploads" / upload_id

    def free_bytes(self) -> int:
        self.root.mkdir(parents=True, exist_ok=True)
        return shutil.disk_usage(self.root).free

    def remove_tree(self, path: Path) -> None:
        if path.resolve().is_relative_to(self.root.resolve()):
            shutil.rmtree(path, ignore_errors=True)


def secret_file(path: Path, make: Callable[[], bytes]) -> bytes:
    """The bytes of a secret kept in `path` (mode 0600), made by `make` the first time. Of two processes
    creating it at once, one secret wins: each writes its own temporary file and hard-links it into place."""
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(make())
        try:
            os.link(tmp, path)
        except FileExistsError:
            pass
        finally:
            tmp.unlink()
    return path.read_bytes()
