"""Compiling the engines' C++ kernels (torch.utils.cpp_extension) without hanging on a dead build.

torch serialises builds of one folder with a lock file that only the process holding it deletes, and the
others wait for it forever: a build killed part-way (a job cancelled or timed out while the kernels compile)
left every later job waiting. Builds here also hold an flock on the folder, which the kernel releases when the
holder dies, so whoever holds it knows that any torch lock file left in the folder is stale.
"""

from __future__ import annotations

import fcntl
from pathlib import Path
from types import ModuleType
from typing import Any


def build_extension(name: str, sources: list[Path], build_dir: Path, **kwargs: Any) -> ModuleType:
    """cpp_extension.load(name, sources, build_directory=build_dir, **kwargs), one process at a time per folder,
    clearing the lock of a build that died."""
    from torch.utils import cpp_extension

    build_dir.mkdir(parents=True, exist_ok=True)
    with open(build_dir / ".build.flock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)  # waits only for a live build
        try:
            (build_dir / "lock").unlink(missing_ok=True)  # torch's FileBaton of a build that died
            return cpp_extension.load(name=name, sources=[str(s) for s in sources],
                                      build_directory=str(build_dir), **kwargs)
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
