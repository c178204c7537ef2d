"""Build (once, cached outside the repo) and load the native CPU rasterizer.

The build directory is ~/.cache/photofield/torch_ext/<hash> (or $PHOTOFIELD_EXT_CACHE/<hash>), keyed by the
sources, the compiler flags, the torch version and the CPU's instruction-set flags, so a copy of the cache on
another machine never loads code built for a CPU it lacks.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
import threading
from pathlib import Path
from types import ModuleType

from worker.native import build_extension

CSRC = Path(__file__).with_name("csrc")
SOURCES = [CSRC / "raster.cpp", CSRC / "project.cpp", CSRC / "loss.cpp"]
_lock = threading.Lock()
_module: ModuleType | None = None

# libgomp's default spin-wait fights torch's own threads on a small machine (measured 3x slower on 2 vCPUs).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def _march_flags() -> list[str]:
    """-march=native when the compiler accepts it, else AVX2+FMA when the CPU has them, else the default."""
    cxx = os.environ.get("CXX", "c++")
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "t.cpp"
        src.write_text("int main(){return 0;}\n")
        for flags in (["-march=native"], ["-mavx2", "-mfma"]):
            if flags[0] == "-mavx2" and not {"avx2", "fma"} <= set(_cpu_flags().split()):
                continue
            try:
                r = subprocess.run([cxx, *flags, str(src), "-o", str(Path(tmp) / "t")], capture_output=True,
                                   timeout=60)
            except (OSError, subprocess.TimeoutExpired):
                continue
            if r.returncode == 0:
                return flags
    return []


def cache_root() -> Path:
    root = os.environ.get("PHOTOFIELD_EXT_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "photofield" / "torch_ext"


def build_spec() -> tuple[str, Path, list[str]]:
    """The extension's module name, build folder and compiler flags on this machine."""
    import torch

    cflags = ["-O3", *_march_flags(), "-fopenmp", "-ffp-contract=fast", "-fno-math-errno", "-std=c++17"]
    h = hashlib.sha256()
    for s in SOURCES:
        h.update(s.read_bytes())
    h.update(" ".join(cflags).encode())
    h.update(torch.__version__.encode())
    h.update(_cpu_flags().encode())
    digest = h.hexdigest()[:16]
    return f"photofield_gs_{digest}", cache_root() / digest, cflags


def load(verbose: bool = False) -> ModuleType:
    """The compiled extension (builds it on first use; later calls load the cached build)."""
    global _module
    if _module is not None:
        return _module
    with _lock:
        if _module is not None:
            return _module
        name, build, cflags = build_spec()
        _module = build_extension(name, SOURCES, build, extra_cflags=cflags, extra_ldflags=["-fopenmp"],
                                  verbose=verbose)
        return _module
