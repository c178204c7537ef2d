"""Checkpoints written so that a crash mid-write never leaves a torn file, and the choice among saved states."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch


def save_atomic(path: Path, state: dict[str, Any]) -> None:
    """torch.save to a temporary file beside `path`, fsync it, rename it over `path` (atomic on one
    filesystem) and fsync the folder: after a crash or power loss `path` holds the old state or the new one,
    whole. A failed write (ENOSPC: the disk filled) removes the temporary file and leaves `path` as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)  # the rename itself reaches the disk
    finally:
        os.close(fd)


def furthest_state(paths: list[Path], map_location: str | None = None,
                   step_of: Callable[[dict[str, Any]], int] = lambda st: st["step"]) -> dict[str, Any] | None:
    """The saved state with the highest step (`step_of`: where a state keeps it; its "step" by default)
    among those that exist (None: none does). A job that dies between periodic checkpoints may have a newer
    state in another file (the last best evaluation's)."""
    states = [torch.load(p, map_location=map_location, weights_only=False) for p in paths if Path(p).exists()]
    return max(states, key=step_of, default=None)
