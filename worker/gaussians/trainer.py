"""The gaussians' training loop under a wall-time budget: a TrainingLoop (worker/training) whose step renders
one view and optimises, whose evaluations feed the rules (rules.py) and whose densification is the budgeted
strategy (strategy.py). Checkpoints resume exactly; the final evaluation and the exports are report.py's."""

from __future__ import annotations

import random
import time
from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from worker.context import StageContext, free_cores
from worker.errors import Canceled, PipelineError
from worker.gaussians import background, culling, rules, sizing
from worker.gaussians.appearance import Appearance
from worker.gaussians.backends import BLUR, CamT, l1_ssim_loss, pick_backend, render
from worker.gaussians.config import GaussiansConfig, make_config
from worker.gaussians.model import Adam, init_params
from worker.gaussians.ops import keep_rows
from worker.gaussians.poses import PoseRefiner
from worker.gaussians.state import GOOD, apply_continuation, back_off, restore, snapshot
from worker.gaussians.strategy import BudgetedGrowth
from worker.gaussians.views import HeldOut, Views, base_factor
from worker.native import heap_reuse
from worker.scene import Camera, Scene, hold_out_validation
from worker.training import RETRY, Budget, Cadence, Timer, TrainingLoop, furthest_state, save_atomic

CKPT = "ckpt.pt"


def _bg_tensor(name: str, gen: torch.Generator) -> torch.Tensor:
    if name == "white":
        return torch.ones(3)
    if name == "random":
        return torch.rand(3, generator=gen)
    return torch.zeros(3)


class Trainer(TrainingLoop):
    def __init__(self, scene: Scene, out_dir: Path, cfg: GaussiansConfig, ctx: StageContext):
        ev = cfg.eval
        # eval_from="train": the rules read views held out of training, not test views
        scene, self.val_views = hold_out_validation(scene, ev.eval_views) if ev.eval_from == "train" \
            else (scene, [])
        self.scene, self.out_dir, self.cfg, self.ctx = scene, Path(out_dir), cfg, ctx
        self.backend = pick_backend(cfg.device if cfg.device != "auto" else (ctx.device or "auto"))
        if self.backend == "cuda" and not torch.cuda.is_available():
            raise PipelineError("INTERNAL", "device cuda requested but no GPU is visible")
        self.dev = "cuda" if self.backend == "cuda" else "cpu"
        if not scene.train:
            raise PipelineError("TOO_FEW_IMAGES", "the scene has no training views")
        self.timer, self.bg_name, self.extent = Timer(), sizing.background(cfg, scene), sizing.scene_extent(scene)
        self.base = base_factor(scene.train[0], cfg)
        self.budget, self.sizing = sizing.gaussian_budget(scene, cfg)
        self.sizing["budget"] = self.budget
        self.max_seconds = sizing.time_budget(scene, cfg)
        if cfg.budget.seconds_per_view > 0:
            self.sizing["seconds"] = round(self.max_seconds, 3)
        self.checkpoint_seconds = cfg.budget.checkpoint_seconds
        self.init_points, self.init = sizing.initial_points(scene, cfg, self.out_dir, ctx)
        self.modes = sizing.image_modes(cfg, scene)
        # a random background needs the images' alpha: they load composited on black, the colour is added per step
        self.views = Views(scene.train, "black" if self.bg_name == "random" else scene.background, self.base,
                           with_masks=self.modes["masks"] == "loss" or self.bg_name == "random")
        self.eval_bg = self.bg_name if self.bg_name != "random" else (scene.background or "black")
        self.culled = {"masked": 0, "near": 0}
        # beyond the cameras, where the background sphere lies: exempt from the pruning of large gaussians
        self.far = 0.5 * background.sphere_radius(scene, cfg.images.background_radius) \
            if self.modes["background_sphere"] else float("inf")
        self.held = HeldOut(scene.val or scene.test, min(ev.eval_views, len(scene.val or scene.test)), self.base,
                            scene.background)
        g, r = cfg.growth, cfg.res
        self.growth = rules.GrowthGate(g.grow_min_db, g.grow_window, g.grow_patience, g.judge_res,
                                       g.densify_until_frac, {"rule": g.growth, "stopped": None})
        self.res_gate = rules.ResolutionGate(r.res_switch_db, r.res_gap_db, r.res_gap_from, g.grow_window)
        self.time_check = rules.TimeCheck(ev.extend_db, ev.extend_to, cfg.budget.max_seconds, ev.extend_window)
        self.plateau = rules.Plateau(ev.plateau_db, ev.plateau_patience, g.judge_res)
        self.sh_cap: int | None = None  # SH degree kept after pruning
        self.sh_rows: int | None = None  # sparse SH: only the first sh_rows gaussians carry bands above 0
        self.sh_pruning: dict[str, Any] | None = None
        self.rejoined: dict[str, Any] | None = None  # where the validation views joined training
        self.pose_reproj_px = sizing.pose_evidence(self.init)
        o = cfg.optim
        self.refine_poses = o.pose_refine == "on" or (o.pose_refine == "auto" and self.pose_reproj_px is not None
                                                      and self.pose_reproj_px > o.pose_refine_px)
        self.steps_here = 0
        self.nears: list[float] | None = None  # each training view's near plane (prune_near), made when first used

    # -- schedules
    def fraction(self) -> float:
        """Progress through the schedules, 0..1; after a time extension the rest runs to the new end."""
        ext = self.time_check.extension
        if ext is not None and ext.get("extended"):
            t0, f0, t1 = ext["t"], ext["frac"], ext["until"]
            return min(1.0, f0 + (1.0 - f0) * (self.elapsed - t0) / max(t1 - t0, 1e-9))
        return Budget(self.max_seconds, self.cfg.budget.max_steps).fraction(self.elapsed, self.step)

    def stop_reason(self) -> str:
        return Budget(self.max_seconds, self.cfg.budget.max_steps).reason(self.step)

    def res_scale(self, f: float) -> float:
        s = 1.0
        for start, scale in self.cfg.res.res_schedule:
            if f >= start:
                s = scale
        return self.floor_scale(1.0 if self.res_gate.switch is not None else s)

    def floor_scale(self, s: float) -> float:
        """Never render below ~64 px on the long side."""
        long_side = max(self.scene.train[0].width, self.scene.train[0].height) * self.base
        return max(s, min(1.0, 64.0 / long_side))

    def trained_scale(self, point: dict[str, Any]) -> float:
        """The resolution scale being trained at a curve point (recorded where judge_res is "train")."""
        return point.get("judge_scale", self.res_scale(point["t"] / max(self.max_seconds, 1e-9)))

    def sh_degree(self, f: float) -> int:
        d = 0
        for i, start in enumerate(self.cfg.model.sh_up_fracs[: self.cfg.model.sh_degree]):
            if f >= start:
                d = i + 1
        return d if self.sh_cap is None else min(d, self.sh_cap)

    def lrs(self, f: float) -> dict[str, float]:
        o = self.cfg.optim
        lrs = {"means": o.lr_means * self.extent * (0.01 ** f), "scales": o.lr_scales, "quats": o.lr_quats,
               "opacities": o.lr_opacities, "sh0": o.lr_sh0, "shN": o.lr_shN}
        m = self.divergence.lr_mult
        return lrs if m == 1.0 else {n: v * m for n, v in lrs.items()}

    @property
    def n(self) -> int:
        return int(self.params["means"].shape[0])

    @property
    def val_trained(self) -> bool:
        """Whether the validation views have joined training (not where the rejoin was skipped)."""
        return self.rejoined is not None and "skipped" not in self.rejoined

    # -- state
    def fresh(self) -> None:
        cfg = self.cfg
        rng = np.random.default_rng(cfg.seed)
        self.params = init_params(self.scene, cfg, rng, self.init_points)
        if self.modes["background_sphere"]:
            self.params = self.with_background(self.params, rng)
        self.params = {k: v.detach().to(self.dev).requires_grad_(True) for k, v in self.params.items()}
        self.appearance = Appearance(len(self.scene.train) + len(self.val_views), cfg.images.appearance_lr,
                                     cfg.images.appearance_reg, self.dev) if self.modes["appearance"] else None
        self.divergence = self.new_divergence()
        self.opt = Adam(self.params, self.lrs(0.0), native=self.backend == "cpu")
        self.step, self.elapsed, self.cpu_seconds, self.curve = 0, 0.0, 0.0, []
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.pyrng = random.Random(cfg.seed)
        self.perm: list[int] = []
        self.strategy = BudgetedGrowth(cfg.growth, self.n, self.far)
        self.resumed_from: int | None = None
        self.poses = self.pose_refiner()
        self.view_loss: dict[int, tuple[float, float]] = {}

    def with_background(self, params: dict[str, torch.Tensor], rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """The initial gaussians plus the background sphere's (budgets count them too: at most a fifth)."""
        im = self.cfg.images
        k = min(im.background_points, self.budget // 5)
        if k < 100:
            return params
        pts, cols = background.sphere_points(self.scene, k, im.background_radius, rng)
        bg = init_params(self.scene, self.cfg, rng, (pts, cols))
        self.sizing["background_sphere"] = {"points": k, "radius": round(background.sphere_radius(
            self.scene, im.background_radius), 4)}
        return {name: torch.cat([params[name].detach(), bg[name].detach()]) for name in params}

    def near_planes(self) -> list[float]:
        pts = self.init_points[0] if self.init_points is not None else self.scene.points
        return culling.near_planes(pts, self.views.cams) if len(pts) >= 100 else []

    def new_divergence(self) -> rules.Divergence:
        ev, b = self.cfg.eval, self.cfg.budget
        return rules.Divergence(ev.backoff_db, ev.backoff_max, b.checkpoint_seconds)

    def pose_refiner(self) -> PoseRefiner | None:
        lr = self.cfg.optim.pose_lr
        return PoseRefiner([c.c2w for c in self.scene.train], lr, lr * self.extent) if self.refine_poses else None


    def checkpoint(self) -> None:
        with self.timer("checkpoint"):
            save_atomic(self.out_dir / "model" / CKPT, snapshot(self))

    def back_off(self, why: str, psnr_now: float | None = None) -> None:
        back_off(self, why, psnr_now)

    # -- rendering and evaluation
    def camt(self, cam: Camera, scale: float = 1.0) -> CamT:
        """`cam` (already at `scale` of the full resolution) for rendering, its dilation scaled with it where
        scale_blur is on."""
        ct = CamT.from_camera(cam, self.dev)
        if self.cfg.res.scale_blur and scale < 1.0:
            ct.blur = BLUR * scale * scale
        return ct

    @torch.no_grad()
    def render_np(self, cam: Camera, sh_degree: int | None = None, scale: float = 1.0) -> np.ndarray:
        bg = torch.ones(3) if self.eval_bg == "white" else torch.zeros(3)
        img, _ = render(self.params, self.camt(cam, scale), self.backend, bg.to(self.dev),
                        self.sh_degree(self.fraction()) if sh_degree is None else sh_degree)
        return img.clamp(0, 1).cpu().numpy()

    def subset_psnr(self, sh_degree: int | None = None, scale: float = 1.0) -> float:
        return self.held.psnr(lambda c: self.render_np(c, sh_degree, scale), scale)

    def measure(self) -> float | None:
        """One point of the curve: held-out PSNR at full resolution and, where the rules judge at the
        training resolution, also at that resolution (judge_psnr at judge_scale)."""
        if not self.held.cams:
            return None
        t0 = time.perf_counter()
        val = self.subset_psnr()
        point = {"t": round(self.elapsed, 3), "step": self.step, "psnr": val, "n_gaussians": self.n}
        if self.val_trained:
            point["val_trained"] = True
        if self.cfg.growth.judge_res == "train":
            s = self.res_scale(self.fraction())
            point.update(judge_scale=round(s, 6), judge_psnr=val if s >= 1.0 else self.subset_psnr(scale=s))
        self.curve.append(point)
        self.timer.add("eval", time.perf_counter() - t0)
        return val

    # -- the loop's hooks
    def before_step(self, f: float) -> None:
        from worker.gaussians.sh_pruning import prune_sh

        m, ev = self.cfg.model, self.cfg.eval
        until = self.cfg.growth.densify_until_frac
        if m.sh_prune_db > 0 and self.sh_pruning is None and f >= m.sh_prune_at and f >= until \
                and self.sh_degree(f) >= self.sh_degree(1.0):
            prune_sh(self)  # every band is on and trained; the rest of the schedule tunes the kept ones
        growth_done = bool(self.growth.stopped) or f >= until
        if self.val_views and self.rejoined is None and rules.rejoin_due(
                f, ev.val_rejoin_at, growth_done, self._time_decided(), m.sh_prune_db <= 0 or self.sh_pruning is not None):
            self.rejoin_validation(f)

    def _time_decided(self) -> bool:
        ev, b = self.cfg.eval, self.cfg.budget
        return (ev.extend_db <= 0 or b.seconds_per_view <= 0 or self.time_check.extension is not None
                or self.max_seconds >= b.max_seconds)

    def eval_due(self, f: float) -> bool:
        return self.evals.due(self.elapsed) and (not self.cfg.eval.eval_before_densify or self.strategy.eval_phase(
            self.step, f, bool(self.growth.stopped)))

    def evaluate(self, f: float) -> str | None:
        cfg = self.cfg
        psnr_now = self.measure()
        self.evals.advance()
        if self.divergence.diverged(self.curve, psnr_now):
            self.back_off("held-out PSNR fell", psnr_now)
            return RETRY  # the rules read the restored curve from the next evaluation on
        if self.divergence.keep(self.curve, psnr_now, self.elapsed):
            self.divergence.good_t = self.elapsed
            with self.timer("checkpoint"):
                save_atomic(self.out_dir / "model" / GOOD, snapshot(self))
        if cfg.growth.growth == "while_improving" and self.growth.decide(
                self.curve, self.n, self.budget, f, lambda t: self.res_scale(t / max(self.max_seconds, 1e-9)) >= 1.0):
            self.budget = self.n
        if cfg.res.early_full_res:
            self.res_gate.decide(self.curve, f, self.step, self.res_scale(f), self.trained_scale)
        if cfg.eval.extend_db > 0:
            self._check_time(f)
        growing = f < cfg.growth.densify_until_frac and self.growth.stopped != "psnr"
        if cfg.eval.early_stop and not self.val_trained and not growing and self.plateau.decide(self.curve):
            return "plateau"
        return None

    def _check_time(self, f: float) -> None:
        if self.val_trained or self.cfg.budget.seconds_per_view <= 0:
            return
        until = self.cfg.growth.densify_until_frac
        grown_at = self.growth.record.get("t") if self.growth.stopped else \
            (until * self.max_seconds if f >= until else None)
        ext = self.time_check.decide(self.curve, f, self.max_seconds, grown_at, self.res_scale(f), self.trained_scale)
        if ext is not None and ext["extended"]:
            self.max_seconds = ext["until"]
            self.ctx.emit("log", {"message": f"held-out PSNR still rising ({ext['gain_db']:+.2f} dB a window): "
                                             f"training time {ext['planned']:.0f} s -> {ext['until']:.0f} s"})

    def rejoin_validation(self, f: float) -> None:
        """The validation views join the training views for the rest of the schedule. Not where poses are
        refined: the refiner holds one pose per training view from the start."""
        if self.poses is not None:
            self.rejoined = {"skipped": "pose refinement holds the training views' poses"}
            return
        cams = self._val_cams()
        self.views.extend(cams)
        self.perm = []  # the next epoch shuffles all of them
        self.rejoined = {"frac": round(f, 4), "t": round(self.elapsed, 3), "step": self.step, "views": len(cams)}
        self.ctx.emit("log", {"message": f"{len(cams)} validation view(s) join training at step {self.step}"})

    def _val_cams(self) -> list[Camera]:
        names = set(self.val_views)
        return [c for c in self.scene.val if c.name in names]  # at the input's scale, as scene.train

    def train_step(self, f: float) -> bool:
        cfg, tm, p = self.cfg, self.timer, self.params
        scale = self.res_scale(f)
        with tm("data"):
            cams, imgs = self.views.level(scale)
            if not self.perm:
                self.perm = list(range(len(cams)))
                self.pyrng.shuffle(self.perm)
            i = self.perm.pop()
            cam, gt = cams[i], imgs[i].to(self.dev)
            camt = self.camt(cam, scale)
            bg = _bg_tensor(self.bg_name, self.gen).to(self.dev)
            self.opt.lrs.update(self.lrs(f))
            masks = self.views.masks(scale)
            m = masks[i].to(self.dev) if masks and masks[i] is not None else None
            if self.bg_name == "random" and m is not None:
                gt = gt + bg * (1.0 - m)  # loaded on black: the step's colour shows through where alpha is < 1
        rp, dpose = self.poses.moved(i, p) if self.poses is not None else (p, None)
        image, info = render(rp, camt, self.backend, bg, self.sh_degree(f), timer=tm, tile_mask=None)
        with tm("loss"):
            if self.appearance is not None:
                image = self.appearance.apply(i, image)
            if self.modes["masks"] == "loss" and m is not None:
                image = image * m + gt * (1.0 - m)  # masked-out pixels cost nothing and pass no gradient
            loss = l1_ssim_loss(image, gt, cfg.optim.ssim_weight if f >= cfg.optim.ssim_from_frac else 0.0,
                                self.backend)
            if self.appearance is not None:
                loss = loss + self.appearance.penalty(i)
        if not torch.isfinite(loss):
            self.back_off(f"loss {loss.item()}")
            return False
        with tm("backward"):
            loss.backward()
        for name, key in (("project_fwd_kernel", "project_s"), ("project_bwd_kernel", "project_bwd_s"),
                          ("bin_sort", "bin_s"), ("raster_fwd_kernel", "raster_s"),
                          ("raster_bwd_kernel", "raster_bwd_s")):
            tm.add(name, info["stats"].get(key, 0.0))
        with tm("densify_stats"):
            if self.strategy.growing(f):
                self.strategy.accumulate(info, cam)
        with tm("optimizer"):
            if self.sh_rows is not None and p["shN"].grad is not None:
                p["shN"].grad[self.sh_rows:] = 0.0  # view-independent rows stay so
            self.opt.step()
            if self.appearance is not None:
                self.appearance.step(self.divergence.lr_mult)
            if dpose is not None:
                self.poses.step(i, dpose.grad, 0.1 ** f)
        self.step += 1
        self.steps_here += 1
        self.view_loss[i] = (float(loss.detach()), scale)  # each view's latest loss: views the model cannot fit
        return True

    def after_step(self, f: float) -> None:
        # sparse SH keeps its rows first: the count no longer changes
        if self.sh_rows is None and self.strategy.due(self.step, f):
            with self.timer("densify"):
                self.params = self.strategy.densify(self.params, self.opt, self.budget, f, self.step, self.extent,
                                                    self.gen)
                self.cull()

    def cull(self) -> None:
        """Drops the gaussians that only masked-out pixels see (prune_masked) and the floaters in front of
        the views' near planes (prune_near), after each densification round."""
        if not (self.modes["prune_masked"] or self.modes["prune_near"]):
            return
        means = self.params["means"].detach()
        drop = torch.zeros(len(means), dtype=torch.bool, device=means.device)
        scale = self.res_scale(0.0)  # the smallest level: a centre's pixel needs no detail
        cams = self.views.level(scale)[0]
        if self.modes["prune_masked"]:
            out = culling.outside_masks(means, cams, self.views.masks(scale))
            self.culled["masked"] += int(out.sum())
            drop |= out
        if self.modes["prune_near"]:
            if self.nears is None:
                self.nears = self.near_planes()
            if self.nears:
                near = culling.before_near(means, self.views.cams[: len(self.nears)], self.nears) & ~drop
                self.culled["near"] += int(near.sum())
                drop |= near
        if drop.any() and not drop.all():
            self.params = keep_rows(self.params, self.opt, ~drop)
            self.strategy.reset(self.n)

    def progress(self, f: float) -> None:
        self.ctx.progress(f, "training", step=self.step, psnr=self.curve[-1]["psnr"] if self.curve else None,
                          n_gaussians=self.n, elapsed=round(self.elapsed, 2))

    # -- a run
    def run(self) -> dict[str, Any]:
        threads = self.ctx.threads if self.ctx.threads and self.ctx.threads >= 1 else free_cores()
        prev_threads = torch.get_num_threads()
        if self.backend == "cpu":
            from worker.gaussians import _ext

            with self.timer("compile"):
                _ext.load().set_num_threads(max(1, threads))
            # the native kernels use all the cores; torch's own ops stay on one thread (its pool's wake-ups
            # cost more than they save on small tensors on a small machine)
            torch.set_num_threads(1)
        else:
            torch.set_num_threads(max(1, threads))
        self.threads = threads
        try:
            # CPU: a step's gradient tensors reuse the last step's memory
            with heap_reuse() if self.backend == "cpu" else nullcontext():
                return self._train_and_report()
        except Canceled:
            if hasattr(self, "params"):  # keep what was learned: the job can be resumed or viewed
                self.checkpoint()
            raise
        finally:
            torch.set_num_threads(prev_threads)

    def _train_and_report(self) -> dict[str, Any]:
        from worker.gaussians.report import finish
        from worker.gaussians.sh_pruning import prune_sh

        model = self.out_dir / "model"
        saved = furthest_state([model / CKPT, model / GOOD]) if self.ctx.resume else None
        if saved is not None and saved.get("version") == 2:
            self.divergence = self.new_divergence()  # the one object restore loads into
            restore(self, saved)
            self.continued = apply_continuation(self)
        else:
            self.fresh()
        with self.timer("load_images"):  # decoded once, before the clock starts (as 3DGS timings do)
            self.views.preload(sorted({self.floor_scale(s) for _, s in self.cfg.res.res_schedule}
                                      | {self.res_scale(0.0)} | {self.floor_scale(1.0)}))
            if self.val_trained:  # resumed after the validation views joined training
                self.views.extend(self._val_cams())
        every = self.max_seconds / max(1, self.cfg.eval.eval_points)
        self.evals = Cadence.after(every, self.elapsed, bool(self.curve))
        self.stopped = self.run_loop()
        (model / GOOD).unlink(missing_ok=True)  # only training returns to it
        if not self.growth.stopped:
            self.growth.record.update(stopped="schedule", n=self.n)
        if not self.curve or self.curve[-1]["step"] != self.step:
            self.measure()
        if self.cfg.model.sh_prune_db > 0 and self.sh_pruning is None:
            prune_sh(self)
        self.checkpoint()
        return finish(self)


def train(scene: Scene, out_dir: Path, preset: str | None = "balanced", options: dict[str, Any] | None = None,
          ctx: StageContext | None = None) -> dict[str, Any]:
    cfg = make_config(preset, options)
    ctx = ctx or StageContext(out_dir=Path(out_dir))
    if (options or {}).get("seed") is None and ctx.seed:
        cfg = replace(cfg, seed=int(ctx.seed))
    ceiling = {"max_gaussians": cfg.budget.max_gaussians or cfg.budget.max_budget}
    try:
        return Trainer(scene, Path(out_dir), cfg, ctx).run()
    except MemoryError as e:
        raise PipelineError("OUT_OF_MEMORY", f"out of host memory while training ({e})", details=ceiling) from e
    except RuntimeError as e:
        msg = str(e)
        if "out of memory" in msg.lower() or "can't allocate memory" in msg.lower():
            raise PipelineError("OUT_OF_MEMORY", f"out of memory while training: {msg[:200]}", details=ceiling) from e
        raise
