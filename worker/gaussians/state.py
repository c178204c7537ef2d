"""What a gaussians checkpoint holds, how a run resumes from one, and how a diverged run returns to its last
good state (good.pt) with halved learning rates."""

from __future__ import annotations

import random
from typing import TYPE_CHECKING, Any

import torch

from worker.errors import PipelineError
from worker.gaussians.appearance import Appearance
from worker.gaussians.model import Adam
from worker.gaussians.strategy import BudgetedGrowth

if TYPE_CHECKING:
    from worker.gaussians.trainer import Trainer

GOOD = "good.pt"  # the state at the last best held-out evaluation (divergence returns there)
VERSION = 2


def snapshot(tr: Trainer) -> dict[str, Any]:
    """Everything an exact resume needs: parameters, optimizer, clocks, RNGs, the rules' records."""
    return {"params": {k: v.detach().cpu() for k, v in tr.params.items()}, "opt": tr.opt.state_dict(),
            "step": tr.step, "elapsed": tr.elapsed, "cpu_seconds": tr.cpu_seconds, "curve": tr.curve,
            "gen": tr.gen.get_state(), "pyrng": tr.pyrng.getstate(), "perm": tr.perm,
            "strategy": tr.strategy.state_dict(), "budget": tr.budget, "growth": tr.growth.record,
            "res_switch": tr.res_gate.switch, "extension": tr.time_check.extension,
            "divergence": tr.divergence.state_dict(), "sh_cap": tr.sh_cap, "sh_rows": tr.sh_rows,
            "sh_pruning": tr.sh_pruning, "rejoined": tr.rejoined, "view_loss": tr.view_loss,
            "poses": tr.poses.state_dict() if tr.poses else None, "config": tr.cfg.to_dict(),
            "sh_degree": tr.sh_degree(tr.fraction()), "bg": tr.bg_name, "culled": dict(tr.culled),
            "appearance": tr.appearance.state_dict() if tr.appearance is not None else None, "version": VERSION}


def restore(tr: Trainer, st: dict[str, Any]) -> None:
    """Puts a snapshot back into the trainer (whose fresh() objects it is loaded into)."""
    tr.params = {k: v.to(tr.dev).contiguous().requires_grad_(True) for k, v in st["params"].items()}
    tr.opt = Adam(tr.params, tr.lrs(0.0), native=tr.backend == "cpu")
    tr.opt.load_state_dict(st["opt"])
    tr.step, tr.elapsed, tr.cpu_seconds = st["step"], st["elapsed"], float(st["cpu_seconds"])
    tr.curve, tr.perm, tr.budget = list(st["curve"]), list(st["perm"]), int(st["budget"])
    tr.gen = torch.Generator()
    tr.gen.set_state(st["gen"])
    tr.pyrng = random.Random()
    tr.pyrng.setstate(st["pyrng"])
    tr.strategy = BudgetedGrowth(tr.cfg.growth, tr.n, tr.far)
    tr.strategy.load_state_dict(st["strategy"])
    tr.growth.record = dict(st["growth"])
    tr.res_gate.switch, tr.time_check.extension = st["res_switch"], st["extension"]
    tr.divergence.load_state_dict(st["divergence"])
    tr.sh_cap, tr.sh_rows, tr.sh_pruning = st["sh_cap"], st["sh_rows"], st["sh_pruning"]
    tr.rejoined = st["rejoined"]  # the views themselves are appended once the images are loaded
    tr.view_loss = dict(st["view_loss"])
    tr.culled = dict(st.get("culled") or {"masked": 0, "near": 0})
    tr.appearance = None
    if tr.modes["appearance"]:
        im = tr.cfg.images
        tr.appearance = Appearance(len(tr.scene.train) + len(tr.val_views), im.appearance_lr, im.appearance_reg,
                                   tr.dev)
        if st.get("appearance"):
            tr.appearance.load_state_dict(st["appearance"])
    tr.resumed_from = tr.step
    tr.poses = tr.pose_refiner()
    if tr.poses is not None and st.get("poses"):
        tr.poses.load_state_dict(st["poses"])
    ext = tr.time_check.extension
    if ext and ext.get("extended"):
        tr.max_seconds = float(ext["until"])


def back_off(tr: Trainer, why: str, psnr_now: float | None = None) -> None:
    """Return to the last good state (good.pt, else a fresh start) with every learning rate halved, keeping
    the clock and the decisions about it; or fail TRAINING_DIVERGED after backoff_max returns. The curve
    becomes the restored state's: the points measured since are kept in the record."""
    d = tr.divergence
    best = d.best(tr.curve)
    record = {"t": round(tr.elapsed, 3), "step": tr.step, "why": why,
              "psnr": None if psnr_now is None else round(psnr_now, 3),
              "best_psnr": None if best is None else round(best, 3)}
    if not d.may_return():
        raise PipelineError("TRAINING_DIVERGED", f"training diverged ({why}) at step {tr.step}"
                            + (f", after {len(d.returns)} return(s) with lower learning rates"
                               if d.returns else ""), details={"step": tr.step, "backoffs": d.returns + [record]})
    keep = {"elapsed": tr.elapsed, "cpu_seconds": tr.cpu_seconds, "max_seconds": tr.max_seconds,
            "resumed_from": tr.resumed_from, "rejoined": tr.rejoined}
    decided = (tr.time_check.extension, tr.res_gate.switch)
    curve, mult, returns = list(tr.curve), d.lr_mult * 0.5, list(d.returns)
    good = tr.out_dir / "model" / GOOD
    if good.exists():
        restore(tr, torch.load(good, weights_only=False))
    else:
        tr.fresh()
    for k, v in keep.items():
        setattr(tr, k, v)
    tr.time_check.extension, tr.res_gate.switch = decided
    d = tr.divergence
    record.update(to_step=tr.step, to_t=d.good_t if good.exists() else 0.0, lr_mult=mult,
                  dropped=[p for p in curve if p["step"] > tr.step])
    d.lr_mult, d.returns = mult, returns + [record]
    d.good_t = tr.elapsed  # what was saved is now this state: the next good one is a later best



CONTINUE = "continue.json"  # a job seeded from another job's final checkpoint: how much longer it trains


def apply_continuation(tr: Trainer) -> dict[str, Any] | None:
    """A continued job ("train longer") starts from a copy of the finished job's ckpt.pt with model/continue.json
    beside it: {"from_job", "seconds", "max_gaussians"}. The first resume fixes the clock it trains to (`until`:
    the finished job's elapsed + seconds) in that file, so a crash and a resume of the continued job keep it;
    a larger `max_gaussians` raises the ceiling. Returns the record for metrics.json (None: not continued)."""
    import json
    import os

    path = tr.out_dir / "model" / CONTINUE
    if not path.is_file():
        return None
    doc = json.loads(path.read_text())
    if "until" not in doc:
        doc.update(until=round(tr.elapsed + float(doc.get("seconds", 0.0)), 3), from_step=tr.step,
                   from_psnr=tr.curve[-1]["psnr"] if tr.curve else None)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(doc))
        os.replace(tmp, path)
    tr.max_seconds = max(tr.max_seconds, float(doc["until"]))
    if doc.get("max_gaussians"):
        tr.budget = max(tr.budget, int(doc["max_gaussians"]))
    return doc
