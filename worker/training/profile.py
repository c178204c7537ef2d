"""What a training run cost: wall seconds per phase, peak resident memory, the machine's load."""

from __future__ import annotations

import os
import resource
import time
from collections import defaultdict
from contextlib import contextmanager


class Timer:
    """Accumulates wall seconds per named phase (the per-step profile in metrics.json)."""

    def __init__(self) -> None:
        self.total: dict[str, float] = defaultdict(float)

    @contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.total[name] += time.perf_counter() - t0

    def add(self, name: str, seconds: float) -> None:
        self.total[name] += seconds


def peak_rss_bytes() -> int:
    """This process's peak resident set size."""
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def load_average() -> list[float] | None:
    """1, 5 and 15-minute load averages: whether other work shared the machine during a run."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None
