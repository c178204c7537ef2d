"""The shared loop skeleton (worker/training/loop.py) on a toy method: when it stops and why, what a verdict does,
which time counts, the cadences, and cancel."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest

from worker.context import StageContext
from worker.errors import Canceled
from worker.training import RETRY, Budget, Cadence, TrainingLoop


class Toy(TrainingLoop):
    """Counts steps; evaluations give the verdicts of `verdicts` (step -> verdict) once each; the steps in
    `undo` are undone the first time (train_step False); `slow` (seconds) is spent where a test needs it."""

    def __init__(self, budget: Budget, ctx: StageContext | None = None, verdicts: dict | None = None,
                 undo: tuple[int, ...] = (), slow: dict[str, float] | None = None):
        self.ctx = ctx or StageContext(out_dir=Path("."))
        self.budget = budget
        self.verdicts = dict(verdicts or {})
        self.undo = set(undo)
        self.slow = slow or {}
        self.log: list[tuple[str, int]] = []
        self.saves: list[int] = []
        self.fractions: list[float] = []
        self.checkpoint_seconds = math.inf

    def fraction(self) -> float:
        return self.budget.fraction(self.elapsed, self.step)

    def stop_reason(self) -> str:
        return self.budget.reason(self.step)

    def before_step(self, f: float) -> None:
        self.log.append(("before", self.step))

    def eval_due(self, f: float) -> bool:
        return self.step in self.verdicts

    def evaluate(self, f: float) -> str | None:
        self.log.append(("eval", self.step))
        time.sleep(self.slow.get("evaluate", 0.0))
        verdict = self.verdicts.pop(self.step)
        if verdict == RETRY:
            self.step -= 1  # "the state was restored" to an earlier one
        return verdict

    def train_step(self, f: float) -> bool:
        time.sleep(self.slow.get("step", 0.0))
        if self.step in self.undo:
            self.undo.discard(self.step)
            time.sleep(self.slow.get("undone", 0.0))
            self.log.append(("undone", self.step))
            return False
        self.step += 1
        return True

    def after_step(self, f: float) -> None:
        self.log.append(("after", self.step))

    def checkpoint(self) -> None:
        self.saves.append(self.step)

    def progress(self, f: float) -> None:
        self.fractions.append(f)


def test_a_step_cap_stops_the_run_as_max_steps():
    loop = Toy(Budget(max_seconds=3600, max_steps=5))
    assert loop.run_loop() == "max_steps"
    assert loop.step == 5
    assert [e for e in loop.log if e[0] == "after"] == [("after", i) for i in range(1, 6)]
    assert loop.fractions[0] == pytest.approx(0.2, abs=1e-3)  # progress after the first step


def test_the_time_budget_stops_the_run_as_budget():
    loop = Toy(Budget(max_seconds=0.05), slow={"step": 0.01})
    assert loop.run_loop() == "budget"
    assert loop.elapsed >= 0.05 and 3 <= loop.step <= 6
    assert loop.fraction() == 1.0


def test_evaluation_time_is_not_counted():
    loop = Toy(Budget(max_seconds=3600, max_steps=4), verdicts={0: None, 2: None}, slow={"evaluate": 0.05})
    assert loop.run_loop() == "max_steps"
    assert [e for e in loop.log if e[0] == "eval"] == [("eval", 0), ("eval", 2)]
    assert loop.elapsed < 0.05


def test_retry_goes_round_again_without_counting_time():
    loop = Toy(Budget(max_seconds=3600, max_steps=4), verdicts={3: RETRY}, slow={"evaluate": 0.05})
    assert loop.run_loop() == "max_steps"
    # at step 3 the evaluation restored step 2: the loop went round again from there, no step in between
    i = loop.log.index(("eval", 3))
    assert loop.log[i + 1] == ("before", 2) and loop.log[i + 2] == ("after", 3)
    assert loop.step == 4 and loop.elapsed < 0.05


def test_an_undone_step_is_neither_counted_nor_followed_by_after_step():
    loop = Toy(Budget(max_seconds=3600, max_steps=3), undo=(1,), slow={"undone": 0.05})
    assert loop.run_loop() == "max_steps"
    i = loop.log.index(("undone", 1))
    assert loop.log[i + 1] == ("before", 1) and loop.log[i + 2] == ("after", 2)
    assert loop.elapsed < 0.05


def test_a_verdict_string_stops_the_run_with_it():
    loop = Toy(Budget(max_seconds=3600, max_steps=100), verdicts={2: None, 7: "plateau"})
    assert loop.run_loop() == "plateau"
    assert loop.step == 7 and loop.log[-1] == ("eval", 7)


def test_checkpoints_follow_checkpoint_seconds():
    loop = Toy(Budget(max_seconds=3600, max_steps=3))
    loop.checkpoint_seconds = 0.0  # every step
    loop.run_loop()
    assert loop.saves == [1, 2, 3]
    never = Toy(Budget(max_seconds=3600, max_steps=3))  # math.inf: never (the method saves at the end)
    never.run_loop()
    assert never.saves == []


def test_budget_fraction_and_reason():
    b = Budget(max_seconds=100, max_steps=10)
    assert b.fraction(50, 2) == 0.5 and b.fraction(10, 5) == 0.5 and b.fraction(500, 0) == 1.0
    assert b.reason(10) == "max_steps" and b.reason(3) == "budget"
    assert Budget(max_seconds=100).fraction(25, 10**6) == 0.25 and Budget(100).reason(10**6) == "budget"


def test_cadence_after_a_resume_is_due_at_the_next_multiple():
    assert Cadence.after(60, 0.0, started=False).next == 0.0  # nothing ran yet: due at once
    assert Cadence.after(60, 130.0, started=True).next == 180.0
    assert Cadence.after(60, 120.0, started=True).next == 180.0  # an evaluation at 120 already ran
    assert Cadence.after(0, 130.0, started=True).next == 0.0
    c = Cadence.after(60, 130.0, started=True)
    assert not c.due(179.9) and c.due(180.0)
    c.advance()
    assert c.next == 240.0
    c.restart(250.0)
    assert c.next == 310.0


class _PollEveryCall(StageContext):
    """A job's context whose cancel source is read on every call (the real one polls every 0.5 s)."""

    def check_cancel(self, force: bool = False) -> None:
        super().check_cancel(force=True)


def test_cancel_raises_through_check_cancel():
    canceled = [False]
    ctx = _PollEveryCall(out_dir=Path("."), cancel_check=lambda: canceled[0])
    loop = Toy(Budget(max_seconds=3600, max_steps=100), ctx=ctx)
    loop.after_step = lambda f: canceled.__setitem__(0, loop.step >= 3)
    with pytest.raises(Canceled):
        loop.run_loop()
    assert loop.step == 3  # no step after the cancel
    with pytest.raises(Canceled):  # canceled before the first step: none runs
        Toy(Budget(max_seconds=3600, max_steps=100), ctx=StageContext(out_dir=Path("."),
                                                                      cancel_check=lambda: True)).run_loop()
