"""The rules that size and stop a run from its held-out curve. Each reads curve points (dicts with t, step,
psnr, n_gaussians and, where rules judge at the resolution trained, judge_scale and judge_psnr), keeps its
own record (reported in metrics.json) and returns its decision; none renders or trains. The trainer calls
them at each evaluation (trainer.Trainer.evaluate) and acts on what they decide."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

Point = dict[str, Any]


@dataclass
class GrowthGate:
    """Freezes the gaussian count where growth stopped paying: over the last `window` evaluations (both ends
    at one resolution) the count grew and held-out PSNR gained under `min_db` a round, `patience` windows in
    a row. Also records where the count stopped for other reasons (the budget filled, the schedule ended).
    A window that ends within one window's growth of the ceiling does not count: the freeze would save less
    than the window grew."""

    min_db: float
    window: int = 1
    patience: int = 1
    judge: str = "full"  # "full": full-resolution PSNR, "train": PSNR at the resolution trained
    until_frac: float = 0.5
    record: dict[str, Any] = field(default_factory=dict)

    @property
    def stopped(self) -> str | None:
        return self.record.get("stopped")

    def decide(self, curve: list[Point], n: int, budget: int, f: float,
               full_res_at: Callable[[float], bool]) -> str | None:
        """"psnr" where the count freezes now (the budget becomes n), else None. `full_res_at(t)`: whether
        training ran at full resolution at training time t (judge="full")."""
        rec = self.record
        if rec.get("stopped") or len(curve) < 2:
            return None
        cur = curve[-1]
        if n >= 0.98 * budget:
            rec.update(stopped="budget", n=n, t=cur["t"])
            return None
        if f >= self.until_frac:
            rec.update(stopped="schedule", n=n, t=cur["t"])
            return None
        w = max(1, self.window)
        if len(curve) < w + 1:
            return None
        prev = curve[-1 - w]
        if self.judge == "train":
            same_res = "judge_psnr" in prev and prev.get("judge_scale") == cur.get("judge_scale")
            gain = cur.get("judge_psnr", cur["psnr"]) - prev.get("judge_psnr", prev["psnr"])
        else:
            same_res = full_res_at(prev["t"])
            gain = cur["psnr"] - prev["psnr"]
        if not (same_res and cur["n_gaussians"] > prev["n_gaussians"]):
            return None
        if gain >= self.min_db * w:
            rec["misses"] = 0
            return None
        if budget - n <= cur["n_gaussians"] - prev["n_gaussians"]:
            rec["near_ceiling"] = rec.get("near_ceiling", 0) + 1
            return None
        rec["misses"] = rec.get("misses", 0) + 1
        if rec["misses"] < self.patience:
            return None
        rec.update(stopped="psnr", n=n, t=cur["t"], gain_db=round(gain, 4), grew_from=prev["n_gaussians"],
                   window=w)
        return "psnr"


@dataclass
class ResolutionGate:
    """Switches to full resolution before the schedule does: "gap" once the validation views at the
    resolution trained read `gap_db` over their full-resolution PSNR (from `gap_from` of the schedule: the
    scene has detail the reduced resolution cannot show), or "gain" once `window` evaluations all made at
    one reduced scale gained under `switch_db` a round at full resolution."""

    switch_db: float = 0.0
    gap_db: float = 0.0
    gap_from: float = 0.25
    window: int = 1
    switch: dict[str, Any] | None = None

    def decide(self, curve: list[Point], f: float, step: int, scale_now: float,
               trained_scale: Callable[[Point], float]) -> dict[str, Any] | None:
        """The switch record where full resolution starts now, else None."""
        w = max(1, self.window)
        if self.switch is not None or len(curve) < w + 1 or scale_now >= 1.0:
            return None
        cur = curve[-1]
        if self.gap_db > 0 and f >= self.gap_from and "judge_psnr" in cur and trained_scale(cur) < 1.0:
            gap = cur["judge_psnr"] - cur["psnr"]
            if gap >= self.gap_db:
                self.switch = {"t": cur["t"], "step": step, "frac": round(f, 4), "rule": "gap",
                               "gap_db": round(gap, 4), "bar_db": self.gap_db, "from_scale": trained_scale(cur)}
                return self.switch
        last = curve[-(w + 1):]
        scales = {trained_scale(x) for x in last}
        if len(scales) > 1:  # a window across a change of training scale says nothing of either
            return None
        gain = last[-1]["psnr"] - last[0]["psnr"]
        if gain < self.switch_db * w:
            self.switch = {"t": last[-1]["t"], "step": step, "frac": round(f, 4), "rule": "gain",
                           "gain_db": round(gain, 4), "from_scale": next(iter(scales)), "window": w}
        return self.switch


@dataclass
class TimeCheck:
    """Decides once whether the planned time (seconds per view) is enough: at the first window of `window`
    rounds, all at full resolution and after growth, a gain of `min_db` a round or more means the model is
    still being made, not polished: the run gets `extend_to` × its planned time, at most `cap` seconds."""

    min_db: float
    extend_to: float
    cap: float
    window: int = 1
    extension: dict[str, Any] | None = None

    def decide(self, curve: list[Point], f: float, planned: float, grown_at: float | None,
               scale_now: float, trained_scale: Callable[[Point], float]) -> dict[str, Any] | None:
        """The extension record once decided (extended or not), else None. `grown_at`: the training time the
        count stopped growing (None: it still grows)."""
        if self.extension is not None or len(curve) < 2 or grown_at is None or planned >= self.cap:
            return None
        w = max(1, self.window)
        if len(curve) < w + 1:
            return None
        window = curve[-1 - w:]
        prev, cur = window[0], window[-1]
        if scale_now < 1.0 or not all(trained_scale(x) >= 1.0 and x["t"] > 0 for x in window):
            return None
        if prev["t"] < grown_at:  # the window starts once the count is fixed
            return None
        gain = (cur["psnr"] - prev["psnr"]) / w
        ext: dict[str, Any] = {"extended": gain >= self.min_db, "gain_db": round(gain, 4), "bar_db": self.min_db,
                               "t": cur["t"], "frac": round(f, 6), "planned": round(planned, 3)}
        if w > 1:
            ext["window"] = w
        if ext["extended"]:
            ext["until"] = round(min(self.cap, self.extend_to * planned), 3)
        self.extension = ext
        return ext


@dataclass
class Plateau:
    """Stops training where held-out PSNR gained under `min_db` over the last `patience` evaluations (read at
    the resolution trained, and only across evaluations at one scale, where judge="train")."""

    min_db: float
    patience: int
    judge: str = "full"

    def decide(self, curve: list[Point]) -> bool:
        if len(curve) < self.patience + 1:
            return False
        last = curve[-(self.patience + 1):]
        if self.judge == "train":
            if len({x.get("judge_scale") for x in last}) > 1:
                return False
            recent = [x.get("judge_psnr", x["psnr"]) for x in last]
        else:
            recent = [x["psnr"] for x in last]
        return max(recent[1:]) - recent[0] < self.min_db


@dataclass
class Divergence:
    """A held-out PSNR `drop_db` under the run's best (or not finite) is divergence: the run returns to the
    state saved at its last best evaluation with every learning rate halved, at most `max_returns` times.
    The state is saved at a new best unless the saved one is under `save_every` seconds of training old."""

    drop_db: float
    max_returns: int
    save_every: float
    lr_mult: float = 1.0
    returns: list[dict[str, Any]] = field(default_factory=list)
    good_t: float | None = None  # training time of the saved state

    @staticmethod
    def best(curve: list[Point]) -> float | None:
        """The best held-out PSNR of the curve, the point just measured excluded."""
        vals = [p["psnr"] for p in curve[:-1] if p["psnr"] is not None]
        return max(vals) if vals else None

    def diverged(self, curve: list[Point], psnr: float | None) -> bool:
        if self.drop_db <= 0 or psnr is None:
            return False
        best = self.best(curve)
        return not math.isfinite(psnr) or (best is not None and psnr < best - self.drop_db)

    def keep(self, curve: list[Point], psnr: float | None, elapsed: float) -> bool:
        """Whether to save the state now as the one to return to."""
        if self.drop_db <= 0 or psnr is None:
            return False
        best = self.best(curve)
        return (best is None or psnr >= best) and (self.good_t is None or elapsed - self.good_t >= self.save_every)

    def may_return(self) -> bool:
        return self.drop_db > 0 and len(self.returns) < self.max_returns

    def state_dict(self) -> dict[str, Any]:
        return {"lr_mult": self.lr_mult, "returns": self.returns, "good_t": self.good_t}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.lr_mult, self.returns, self.good_t = sd["lr_mult"], list(sd["returns"]), sd["good_t"]


def keep_degree(full: float, loss_at: Callable[[int], float], degree: int, bar_db: float,
                all_or_none: bool) -> tuple[int, float]:
    """The lowest SH degree whose held-out loss against the full degree is under `bar_db`, trying from the
    top down (all_or_none: only degree 0 is tried): (degree kept, its loss)."""
    keep, cost = degree, 0.0
    for d in ([0] if all_or_none else range(degree - 1, -1, -1)):
        loss = full - loss_at(d)
        if loss >= bar_db:
            break
        keep, cost = d, loss
    return keep, cost


def first_share(shares: tuple[float, ...], loss_at: Callable[[float], float], bar_db: float
                ) -> tuple[float | None, dict[str, float]]:
    """The smallest share of view-dependent energy whose held-out loss is under `bar_db` (None: none is),
    and the loss measured at each share tried."""
    tried: dict[str, float] = {}
    for share in sorted(shares):
        loss = loss_at(share)
        tried[str(share)] = round(loss, 4)
        if loss < bar_db:
            return share, tried
    return None, tried


def rejoin_due(f: float, at: float, growth_done: bool, time_decided: bool, sh_decided: bool) -> bool:
    """Whether the validation views join training now: at fraction `at`, once every rule that reads them
    (growth, the time check, SH pruning) has decided, so their pixels are not lost to the model."""
    return f >= at and growth_done and time_decided and sh_decided
