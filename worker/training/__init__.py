"""What both training methods share: the loop skeleton (budget, evaluation and checkpoint cadence, cancel,
progress), atomic checkpoints, and the cost profile (phase timer, peak memory, load average)."""

from worker.training.checkpoint import furthest_state, save_atomic
from worker.training.loop import RETRY, Budget, Cadence, TrainingLoop
from worker.training.profile import Timer, load_average, peak_rss_bytes

__all__ = ["RETRY", "Budget", "Cadence", "Timer", "TrainingLoop", "furthest_state", "load_average",
           "peak_rss_bytes", "save_atomic"]
