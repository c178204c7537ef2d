"""The training loop both methods run: step until the budget is spent or a rule stops it, evaluate held-out
views when due, checkpoint every so many wall seconds, honour cancel, report progress. A method subclasses
TrainingLoop and fills in the hooks; its rules (growth, plateau, divergence, ...) act in `evaluate` and
`before_step`, never inside the loop itself."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

RETRY = "retry"  # evaluate()/step() verdict: the state was restored, go round again without counting time


@dataclass
class Budget:
    """When training ends: `max_seconds` of training (evaluations and checkpoints not counted) and, where
    set, `max_steps` (tests use it for determinism). `fraction` is the progress through both, 0..1."""

    max_seconds: float
    max_steps: int = 0

    def fraction(self, elapsed: float, step: int) -> float:
        f = elapsed / self.max_seconds if self.max_seconds > 0 else 0.0
        if self.max_steps:
            f = max(f, step / self.max_steps)
        return min(1.0, f)

    def reason(self, step: int) -> str:
        """Why a spent budget ended the run."""
        return "max_steps" if self.max_steps and step >= self.max_steps else "budget"


class Cadence:
    """Something due every `every` units of a clock: held-out evaluations on the training clock, checkpoints
    and progress on the wall clock. `next` is the next due time; `advance` moves it by one period."""

    def __init__(self, every: float, next_at: float = 0.0):
        self.every, self.next = every, next_at

    @classmethod
    def after(cls, every: float, now: float, started: bool) -> Cadence:
        """A cadence resumed at `now`: due at the next multiple of `every` (at 0 where nothing ran yet)."""
        return cls(every, (math.floor(now / every) + 1) * every if started and every > 0 else 0.0)

    def due(self, now: float) -> bool:
        return now >= self.next

    def advance(self) -> None:
        self.next += self.every

    def restart(self, now: float) -> None:
        self.next = now + self.every


class TrainingLoop:
    """The loop skeleton. Subclasses set `ctx`, `elapsed`, `cpu_seconds`, `step` and implement the hooks:

    fraction() -> float            progress through the schedules, 0..1 (1 ends the run)
    stop_reason() -> str           why a fraction of 1 ended it
    before_step(f)                 rules that act at a point of the schedule
    eval_due(f) -> bool            whether a held-out evaluation runs before this step
    evaluate(f) -> str | None      one evaluation and the rules that read it: None goes on, RETRY goes round
                                   again (the state was restored), any other string stops the run with it
    train_step(f) -> bool          one optimisation step; False: it was undone (its time is not counted)
    after_step(f)                  bookkeeping inside the step's timed span (densification, ...)
    checkpoint()                   save the state (atomic)
    progress(f)                    report progress to the job
    """

    checkpoint_seconds: float = 60.0
    progress_seconds: float = 0.5

    def run_loop(self) -> str:
        """Runs until the budget is spent or a rule stops it; returns why it stopped."""
        last_ckpt = time.perf_counter()
        last_progress = 0.0
        while True:
            f = self.fraction()
            if f >= 1.0:
                return self.stop_reason()
            self.ctx.check_cancel()
            self.before_step(f)
            if self.eval_due(f):
                verdict = self.evaluate(f)
                if verdict == RETRY:
                    continue
                if verdict:
                    return verdict
            t_step, c_step = time.perf_counter(), time.process_time()
            if not self.train_step(f):
                continue
            self.after_step(self.fraction())
            self.elapsed += time.perf_counter() - t_step
            self.cpu_seconds += time.process_time() - c_step
            now = time.perf_counter()
            if now - last_ckpt >= self.checkpoint_seconds:
                self.checkpoint()
                last_ckpt = time.perf_counter()
            if now - last_progress >= self.progress_seconds:
                last_progress = now
                self.progress(self.fraction())

    # hooks (see the class docstring)
    ctx: Any
    elapsed: float = 0.0
    cpu_seconds: float = 0.0
    step: int = 0

    def fraction(self) -> float:
        raise NotImplementedError

    def stop_reason(self) -> str:
        return "budget"

    def before_step(self, f: float) -> None:
        pass

    def eval_due(self, f: float) -> bool:
        return False

    def evaluate(self, f: float) -> str | None:
        return None

    def train_step(self, f: float) -> bool:
        raise NotImplementedError

    def after_step(self, f: float) -> None:
        pass

    def checkpoint(self) -> None:
        pass

    def progress(self, f: float) -> None:
        pass
