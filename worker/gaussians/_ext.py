"""Build (once, cached outside the repo) and load the native CPU rasterizer.

The build directory is ~/.cache/photofield/torch_ext/<hash> (or $PHOTOFIELD_EXT_CACHE/<hash>), keyed by the
sources, the compiler flags, the torch version and the CPU's instruction-set flags, so a copy of the cache on
another machine never loads code built for a CPU it lacks.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from types import ModuleType

from worker.native import build_digest, build_extension, march_flags

CSRC = Path(__file__).with_name("csrc")
SOURCES = [CSRC / "raster.cpp", CSRC / "project.cpp", CSRC / "loss.cpp"]
HEADERS = [CSRC / "simd.h"]  # in the build key, not compiled on their own
_lock = threading.Lock()
_module: ModuleType | None = None

# libgomp's default spin-wait fights torch's own threads on a small machine (measured 3x slower on 2 vCPUs).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def cache_root() -> Path:
    root = os.environ.get("PHOTOFIELD_EXT_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "photofield" / "torch_ext"


def build_spec() -> tuple[str, Path, list[str]]:
    """The extension's module name, build folder and compiler flags on this machine."""
    cflags = ["-O3", *march_flags(), "-fopenmp", "-ffp-contract=fast", "-fno-math-errno", "-std=c++17"]
    digest = build_digest(SOURCES + HEADERS, cflags)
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
