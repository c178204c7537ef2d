"""What a stage sees of the job it runs in: progress, events, warnings, cancel, device and threads.

Stages take a StageContext and never know whether they run under the CLI (`photofield reconstruct`)
or under the job runtime, which subclasses it to write to the job table.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from worker.errors import Canceled, Warning_


def pick_device(requested: str = "auto") -> str:
    """'auto' → 'cuda' when a GPU is visible, else 'cpu'."""
    if requested != "auto":
        return requested
    try:
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    except Exception:
        return "cpu"


def free_cores() -> int:
    """Cores this process may use: affinity, capped by PHOTOFIELD_THREADS."""
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    cap = os.environ.get("PHOTOFIELD_THREADS")
    return max(1, min(n, int(cap))) if cap else n


@dataclass
class StageContext:
    """Progress sink and cancel source for one run of the pipeline."""

    out_dir: Path
    device: str = "cpu"
    threads: int = 1
    seed: int = 0
    stage: str = ""
    cancel_check: Callable[[], bool] | None = None
    on_event: Callable[[str, dict[str, Any]], None] | None = None
    warnings: list[Warning_] = field(default_factory=list)
    resume: bool = True  # resume from checkpoints under out_dir when present
    scene_cache: Path | None = None  # a folder shared by the jobs of one scene (SfM, triangulated points)
    _last_cancel_poll: float = 0.0

    def begin(self, stage: str) -> None:
        self.stage = stage
        self.emit("stage", {"stage": stage})

    def progress(self, fraction: float, message: str = "", **metrics: Any) -> None:
        """Report progress of the current stage, 0..1, with optional metrics (psnr, step, n_gaussians…)."""
        self.emit("progress", {"stage": self.stage, "progress": max(0.0, min(1.0, float(fraction))),
                               "message": message, "metrics": metrics})

    def warn(self, warning: Warning_) -> None:
        self.warnings.append(warning)
        self.emit("warning", warning.to_dict())

    def emit(self, kind: str, data: dict[str, Any]) -> None:
        if self.on_event is not None:
            self.on_event(kind, data)

    def check_cancel(self, force: bool = False) -> None:
        """Cooperative stop point: raises Canceled when the job was canceled. Cheap to call often (polls
        at most every 0.5 s); force=True always polls (at stage boundaries, so that a cancel that arrived
        during a step is not answered with that step's failure)."""
        if self.cancel_check is None:
            return
        now = time.monotonic()
        if not force and now - self._last_cancel_poll < 0.5:
            return
        self._last_cancel_poll = now
        if self.cancel_check():
            raise Canceled()

    def canceled(self) -> bool:
        """Non-raising form for callbacks (e.g. pycolmap's cancellation)."""
        try:
            self.check_cancel()
            return False
        except Canceled:
            return True


def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (tmp + rename) so a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default))
    os.replace(tmp, path)


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")
