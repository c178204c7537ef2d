"""Training on the shared loop skeleton (worker/training/loop.py): the step, the occupancy updates, the held-out
curve and its plateau rule, checkpoints with exact resume; then the final evaluation and the exports."""

from __future__ import annotations

import math
import os
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from worker.context import StageContext, free_cores, pick_device, write_json
from worker.errors import Canceled, PipelineError, Warning_
from worker.nerf import export, kernels
from worker.nerf.config import NerfConfig, config_from_dict, resume_key
from worker.nerf.data import HeldOut, RayData, eval_subset, training_cameras
from worker.nerf.model import CKPT, Model, finest_resolution, fixed_background, save_checkpoint, scene_space
from worker.nerf.render import render_rays_train
from worker.nerf.report import curve_point, final_evaluation, metrics_document, warn_low_quality
from worker.scene import Scene, hold_out_validation
from worker.training import Budget, Cadence, Timer, TrainingLoop, furthest_state

__all__ = ["CKPT", "NerfTraining", "train"]


class NerfTraining(TrainingLoop):
    """One NeRF run's loop: `state` (step, clocks, samples, ray-count estimate, curve, plateau counters) is
    what a checkpoint saves and a resume restores, with the model, the optimiser and the RNG."""

    progress_seconds = 2.0

    def __init__(self, cfg: NerfConfig, ctx: StageContext, model: Model, data: RayData, held: HeldOut,
                 ck_path: Path):
        self.cfg, self.ctx, self.model, self.data, self.held, self.ck_path = cfg, ctx, model, data, held, ck_path
        self.opt = model.optimizer()
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.state: dict[str, Any] = {"step": 0, "train_time": 0.0, "samples": 0, "ema_spr": 256.0, "curve": [],
                                      "best_psnr": -1.0, "since_best": 0, "rng": self.gen.get_state()}
        self.budget = Budget(cfg.budget.max_seconds, cfg.budget.max_steps)
        # 0: no periodic checkpoints (the run still saves when it ends or is canceled)
        self.checkpoint_seconds = cfg.eval.checkpoint_every_seconds or math.inf
        self.eval_cadence = Cadence(cfg.eval.eval_every_seconds)  # on the training clock; due at once
        self.losses: deque[float] = deque(maxlen=20)
        self.timer = Timer()
        self.resumed_from: int | None = None

    # the skeleton's clocks are the saved state's
    @property
    def elapsed(self) -> float:
        return self.state["train_time"]

    @elapsed.setter
    def elapsed(self, value: float) -> None:
        self.state["train_time"] = value

    @property
    def step(self) -> int:
        return self.state["step"]

    @step.setter
    def step(self, value: int) -> None:
        self.state["step"] = value

    def resume(self) -> None:
        """Continue from the checkpoint when its config differs from this run's in budget keys only."""
        ck = furthest_state([self.ck_path], map_location=self.model.device, step_of=lambda ck: ck["state"]["step"])
        if ck is None:
            return
        if resume_key(config_from_dict(ck["config"])) != resume_key(self.cfg):
            self.ctx.warn(Warning_("INTERNAL", "checkpoint from another configuration ignored; training from "
                                   "scratch", severity="info"))
            return
        self.model.load_state(ck)
        self.opt.load_state_dict(ck["optimizer"])
        self.state = ck["state"]
        self.gen.set_state(self.state["rng"])
        self.resumed_from = int(self.state["step"])
        self.eval_cadence.restart(self.state["train_time"])

    def fraction(self) -> float:
        return self.budget.fraction(self.elapsed, self.step)

    def stop_reason(self) -> str:
        return self.budget.reason(self.step)

    def eval_due(self, f: float) -> bool:
        return bool(self.held) and self.eval_cadence.due(self.elapsed) and self.step >= 50 \
            and self.model.grid.occupied_fraction() < 0.5

    def evaluate(self, f: float) -> str | None:
        """A point of the held-out curve; "plateau" after early_stop_patience points without a gain."""
        st, b = self.state, self.cfg.budget
        self.eval_cadence.restart(st["train_time"])
        with self.timer("held_out"):
            p = self.held.psnr(self.model)
        st["curve"].append(curve_point(st, p))
        if p > st["best_psnr"] + b.early_stop_min_delta:
            st["best_psnr"], st["since_best"] = p, 0
        else:
            st["since_best"] += 1
        self.ctx.progress(f, "training", step=st["step"], psnr=p, loss=self.losses[-1] if self.losses else None)
        if b.early_stop_patience and st["since_best"] >= b.early_stop_patience:
            return "plateau"
        return None

    def train_step(self, f: float) -> bool:
        """Rays drawn at random from every training pixel, as many as the samples target allows, rendered and
        fit (mean squared error; on random backgrounds for RGBA sets)."""
        cfg, st, gen, model, data = self.cfg, self.state, self.gen, self.model, self.data
        warm = min(1.0, (st["step"] + 1) / cfg.optim.warmup_steps) if cfg.optim.warmup_steps else 1.0
        lr = cfg.optim.lr * warm * (cfg.optim.lr_final_factor ** f)
        for g in self.opt.param_groups:
            g["lr"] = lr
        sp = cfg.sampling
        n_rays = int(min(sp.max_rays_per_step, max(256, sp.samples_per_step / max(1.0, st["ema_spr"]))))
        idx = torch.randint(0, data.total, (n_rays,), generator=gen).to(model.device)
        jitter = torch.rand(n_rays, generator=gen).to(model.device)
        o, d, gt = data.rays(idx)
        bg = model.bg
        if data.transparency is not None:
            # random backgrounds force empty space to be transparent (no white "fog" in front of white)
            bg = torch.rand(n_rays, 3, generator=gen).to(model.device)
            gt = data.target(idx, gt, bg)
        pred, _, n_s = render_rays_train(model.field, o, d, model.grid, model.dt, bg, jitter, cone=model.cone)
        loss = torch.mean((pred - gt) ** 2)
        if n_s:
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
        lv = float(loss.item())
        if not math.isfinite(lv):
            raise PipelineError("TRAINING_DIVERGED", f"loss became {lv} at step {st['step']}",
                                details={"step": st["step"]})
        st["step"] += 1
        st["samples"] += n_s
        st["ema_spr"] = 0.9 * st["ema_spr"] + 0.1 * max(1.0, n_s / n_rays)
        self.losses.append(lv)
        return True

    def after_step(self, f: float) -> None:
        """Occupancy grid update: every occupancy_update_every steps, after the first, and every 4th early on."""
        step, every = self.state["step"], self.cfg.sampling.occupancy_update_every
        early = step < 8 * every and step % 4 == 0
        if step % every == 0 or step == 1 or early:
            self.model.grid.update(self.model.density01, self.cfg.sampling.occupancy_samples, self.gen)

    def checkpoint(self) -> None:
        self.state["rng"] = self.gen.get_state()
        save_checkpoint(self.ck_path, self.model, self.opt, self.state)

    def progress(self, f: float) -> None:
        st = self.state
        self.ctx.progress(f, "training", step=st["step"], loss=float(np.mean(self.losses)),
                          samples_per_second=st["samples"] / max(1e-9, st["train_time"]),
                          occupancy=self.model.grid.occupied_fraction())


def _compute(ctx: StageContext) -> tuple[str, int]:
    """The device and thread count the run uses; native kernels loaded before any timing starts."""
    device = pick_device(ctx.device if ctx.device else "auto")
    threads = max(1, min(ctx.threads or free_cores(), free_cores()))
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    kernels.set_threads(threads)
    if device == "cpu":
        kernels.native()
    return device, threads


def train(scene: Scene, out_dir: Path, cfg: NerfConfig, ctx: StageContext) -> dict[str, Any]:
    """Train (resuming from out_dir's checkpoint when ctx.resume and it matches), evaluate, export; returns
    the metrics document also written to eval/metrics.json."""
    out_dir = Path(out_dir)
    device, threads = _compute(ctx)
    ctx.progress(0.0, "loading images")
    # eval_from="train": early stop reads views held out of training, so the final PSNR on the test views is
    # blind to when training stopped
    scene, val_views = hold_out_validation(scene, cfg.eval.eval_views) if cfg.eval.eval_from == "train" \
        else (scene, [])
    cams = training_cameras(scene, cfg)
    if not cams:
        raise PipelineError("TOO_FEW_IMAGES", "no training cameras in the scene")
    # a fixed background (synthetic RGBA sets) uses the alpha to fit transparency; real captures honour masks
    data = RayData(cams, scene.background, device, bool(cfg.data.random_background and scene.background is not None),
                   use_masks=cfg.data.use_masks and scene.background is None)
    if data.total == 0:
        raise PipelineError("TOO_FEW_IMAGES", "the masks leave no pixel to train on",
                            hint="masks are white where the object is; check that they are not inverted")
    space = scene_space(scene, cfg.sampling.scene_model)
    model = Model(cfg, space, finest_resolution(cfg, scene, space.scale), device, fixed_background(scene))
    loop = NerfTraining(cfg, ctx, model, data, eval_subset(scene, cfg), out_dir / "model" / CKPT)
    if ctx.resume:
        loop.resume()
    ctx.progress(0.0, "training", step=loop.step)
    try:
        stopped = loop.run_loop()
    except Canceled:
        loop.checkpoint()
        raise
    loop.checkpoint()
    return _finish(loop, scene, out_dir, stopped, {"device": device, "threads": threads, "val_views": val_views,
                                         "masked_pixels": data.masked_pixels, "scene_model": space.kind})


def _finish(loop: NerfTraining, scene: Scene, out_dir: Path, stopped: str, run: dict[str, Any]) -> dict[str, Any]:
    cfg, ctx, model = loop.cfg, loop.ctx, loop.model
    ctx.progress(1.0, "evaluating")
    with loop.timer("final_evaluation"):
        ev = final_evaluation(model, scene, out_dir, cfg, loop.held, loop.state)
    weights = out_dir / "model" / "field.pt"
    torch.save(model.field.state_dict(), weights)
    metrics = metrics_document(cfg, model, loop.state, ev, stopped=stopped, weights=weights,
                               run={**run, "resumed_from": loop.resumed_from})
    warn_low_quality(ctx, cfg, ev["psnr"])
    with loop.timer("exports"):
        metrics.update(export.write_exports(model, scene, out_dir / "exports", cfg.export, ctx))
    metrics["phase_seconds"] = dict(loop.timer.total)
    metrics["warnings"] = [w.to_dict() for w in ctx.warnings]
    write_json(out_dir / "eval" / "metrics.json", metrics)
    return metrics
