"""Safe zip extraction: no path escapes (absolute, '..', drive letters), no symlinks, size/count/ratio limits."""

from __future__ import annotations

import shutil
import stat
import zipfile
from pathlib import Path, PurePosixPath
from typing import Any

from worker.errors import PipelineError


def _safe_rel(name: str) -> PurePosixPath | None:
    n = name.replace("\\", "/")
    if n.startswith("/") or (len(n) > 1 and n[1] == ":"):
        return None
    p = PurePosixPath(n)
    parts = [x for x in p.parts if x not in (".", "")]
    if not parts or ".." in parts:
        return None
    return PurePosixPath(*parts)


def extract_zip(zip_path: Path, dest: Path, config: Any) -> tuple[Path, list[dict[str, Any]]]:
    """Extract the members of `zip_path` that are safe into `dest`. Returns (dest, rejected members)."""
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    rejected: list[dict[str, Any]] = []
    try:
        zf = zipfile.ZipFile(zip_path)
    except (zipfile.BadZipFile, OSError) as e:
        raise PipelineError("UPLOAD_INVALID", f"{zip_path.name} is not a readable zip: {e}") from e
    total = 0
    n = 0
    root = dest.resolve()
    with zf:
        for info in zf.infolist():
            if info.is_dir():
                continue
            rel = _safe_rel(info.filename)
            mode = info.external_attr >> 16
            if rel is None:
                rejected.append({"name": info.filename, "code": "UPLOAD_INVALID",
                                 "reason": "unsafe path in zip (absolute or escaping with '..'): skipped"})
                continue
            if stat.S_ISLNK(mode):
                rejected.append({"name": info.filename, "code": "UPLOAD_INVALID", "reason": "symlink in zip: skipped"})
                continue
            if rel.parts[0] == "__MACOSX" or rel.name.startswith("."):
                continue
            if info.flag_bits & 0x1:
                rejected.append({"name": info.filename, "code": "UPLOAD_INVALID", "reason": "encrypted zip member"})
                continue
            if info.compress_size and info.file_size / max(info.compress_size, 1) > config.max_zip_ratio \
                    and info.file_size > 10 * 1024**2:
                rejected.append({"name": info.filename, "code": "UPLOAD_TOO_LARGE",
                                 "reason": f"compression ratio {info.file_size / info.compress_size:.0f} looks like a zip bomb"})
                continue
            n += 1
            total += info.file_size
            if n > config.max_files:
                raise PipelineError("UPLOAD_TOO_LARGE", f"The zip holds more than {config.max_files} files.",
                                    details={"max_files": config.max_files})
            if total > config.max_total_bytes:
                raise PipelineError("UPLOAD_TOO_LARGE", f"The zip expands to more than "
                                    f"{config.max_total_bytes / 1024**3:.1f} GiB.",
                                    details={"max_total_bytes": config.max_total_bytes})
            target = (dest / Path(*rel.parts)).resolve()
            if root not in target.parents:
                rejected.append({"name": info.filename, "code": "UPLOAD_INVALID", "reason": "unsafe path in zip: skipped"})
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            written = 0
            try:
                with zf.open(info) as src, open(target, "wb") as dst:
                    while chunk := src.read(1 << 20):
                        written += len(chunk)
                        if written > info.file_size + 1024:  # header lied about the size
                            raise PipelineError("UPLOAD_TOO_LARGE", f"zip member {info.filename} is larger than declared")
                        dst.write(chunk)
            except (zipfile.BadZipFile, OSError, EOFError) as e:
                target.unlink(missing_ok=True)
                rejected.append({"name": info.filename, "code": "UPLOAD_INVALID", "reason": f"corrupt zip member: {e}"})
    return dest, rejected
