"""Compiling the engines' C++ kernels (torch.utils.cpp_extension) without hanging on a dead build, and the
process's heap while they train.

torch serialises builds of one folder with a lock file that only the process holding it deletes, and the
others wait for it forever: a build killed part-way (a job cancelled or timed out while the kernels compile)
left every later job waiting. Builds here also hold an flock on the folder, which the kernel releases when the
holder dies, so whoever holds it knows that any torch lock file left in the folder is stale.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import functools
import hashlib
import os
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any


def cpu_flags() -> str:
    """This CPU's feature flags (/proc/cpuinfo), "" where they cannot be read."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


@functools.lru_cache(maxsize=1)
def march_flags() -> tuple[str, ...]:
    """-march=native when the compiler accepts it, else AVX2+FMA when the CPU has them, else the default: a
    kernel built for instructions this CPU lacks dies of SIGILL, and the build folder is keyed by these flags
    and the CPU's, so a build is never loaded on a machine it was not made for."""
    cxx = os.environ.get("CXX", "c++")
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "t.cpp"
        src.write_text("int main(){return 0;}\n")
        for flags in (["-march=native"], ["-mavx2", "-mfma"]):
            if flags[0] == "-mavx2" and not {"avx2", "fma"} <= set(cpu_flags().split()):
                continue
            try:
                r = subprocess.run([cxx, *flags, str(src), "-o", str(Path(tmp) / "t")], capture_output=True,
                                   timeout=60)
            except (OSError, subprocess.TimeoutExpired):
                continue
            if r.returncode == 0:
                return tuple(flags)
    return ()


def build_digest(sources: list[Path], cflags: list[str]) -> str:
    """A build's key: its sources (paths and contents), flags, torch version and this CPU's flags (a build
    made for another machine, torch or checkout is never loaded)."""
    import torch

    h = hashlib.sha256()
    for s in sources:
        # the path too: torch's ninja file names the sources, so two checkouts sharing one folder would
        # rebuild it for each other in turn
        h.update(str(Path(s).resolve()).encode())
        h.update(Path(s).read_bytes())
    h.update(" ".join(cflags).encode())
    h.update(torch.__version__.encode())
    h.update(cpu_flags().encode())
    return h.hexdigest()[:16]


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


# glibc's mallopt parameters
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4


@contextlib.contextmanager
def heap_reuse() -> Iterator[bool]:
    """Large blocks come from the heap and are kept for reuse while the block runs (yields whether it could
    arrange that: glibc only). glibc maps every allocation over its mmap threshold (32 MB at most) afresh and
    unmaps it when freed, so a training step's large gradient tensors were new pages every step: page faults,
    each page zeroed by the kernel (the projection's backward at 397k gaussians, SH 3: 48-80 ms a call, 9-21
    with this; docs/benchmarks/kernels/heap.py). Afterwards glibc's default limits come back (its sliding mmap
    threshold does not: mallopt ends it) and the free heap is returned to the system."""
    try:
        libc = ctypes.CDLL(None)
        mallopt, malloc_trim = libc.mallopt, libc.malloc_trim
    except (OSError, AttributeError):  # not glibc (musl, macOS)
        yield False
        return
    ok = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 1 << 30))
    try:
        yield ok
    finally:
        mallopt(_M_MMAP_MAX, 65536)  # glibc's defaults
        mallopt(_M_TRIM_THRESHOLD, 128 * 1024)
        malloc_trim(0)
