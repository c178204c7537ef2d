"""Training loop, checkpoints with exact resume, held-out curve, final evaluation and exports."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import resource
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from worker.context import StageContext, free_cores, pick_device, write_json
from worker.errors import Canceled, PipelineError, Warning_
from worker.evaluate import evaluate_views, psnr
from worker.nerf import kernels
from worker.nerf.field import NerfField
from worker.nerf.render import OccupancyGrid, camera_rays, render_image, render_rays_infer, render_rays_train
from worker.scene import Camera, Scene, hold_out_validation, load_image

CKPT = "ckpt.pt"


def scene_bound(scene: Scene) -> float:
    return float(scene.radius)


def footprint_resolution(scene: Scene, bound: float) -> int:
    """Grid resolution at which one cell of the scene cube covers about one pixel at the object."""
    cams = scene.train or scene.cameras
    dists = [max(1e-3, float(np.linalg.norm(c.c2w_np[:3, 3]))) for c in cams]
    fx = [c.fx for c in cams]
    pix = float(np.median(dists)) / float(np.median(fx))  # world units per pixel at the centre
    return int(math.ceil(2 * bound / pix))


class Model:
    """Field + occupancy grid + render settings; what checkpoints hold and renderers load."""

    def __init__(self, cfg, bound: float, max_res: int, device: str, bg: tuple[float, float, float] | None):
        self.cfg = cfg
        self.bound = bound
        self.max_res = max_res
        self.device = device
        self.field = NerfField(cfg.n_levels, cfg.log2_hashmap_size, cfg.base_resolution, max_res,
                               cfg.hidden, seed=cfg.seed, color_layers=cfg.color_layers).to(device)
        self.dt = 2 * math.sqrt(3) * bound / cfg.steps_per_diagonal
        self.grid = OccupancyGrid(cfg.occupancy_resolution, bound, 0.01 / self.dt, device)
        # synthetic sets: a fixed background; real captures: a learned constant background colour
        self.bg_logit = None if bg is not None else torch.nn.Parameter(torch.zeros(3, device=device))
        self._bg = torch.tensor(bg if bg is not None else (0.5, 0.5, 0.5), dtype=torch.float32, device=device)

    @property
    def bg(self) -> torch.Tensor:
        return torch.sigmoid(self.bg_logit) if self.bg_logit is not None else self._bg

    def density01(self, x01: torch.Tensor) -> torch.Tensor:
        return self.field.density_only(x01)

    def render(self, cam: Camera) -> np.ndarray:
        with torch.no_grad():
            return render_image(self.field, cam, self.grid, self.dt, self.bg.detach(), self.device)

    def render_pixels(self, cam: Camera, pix: torch.Tensor | None) -> np.ndarray:
        """Colours [P,3] of the pixel indices pix (row-major; None = all)."""
        if pix is None:
            return self.render(cam).reshape(-1, 3)
        with torch.no_grad():
            o, d = camera_rays(cam, self.device, pix.to(self.device))
            rgb, _ = render_rays_infer(self.field, o, d, self.grid, self.dt, self.bg.detach())
        return rgb.clamp(0, 1).cpu().numpy().astype(np.float32)


def _bg(scene: Scene) -> tuple[float, float, float] | None:
    if scene.background is None:
        return None
    return (0.0, 0.0, 0.0) if scene.background == "black" else (1.0, 1.0, 1.0)


def _rss_peak() -> int:
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def save_checkpoint(path: Path, model: Model, opt, state: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({"config": dataclasses.asdict(model.cfg), "bound": model.bound, "max_res": model.max_res,
                "bg": model.bg.tolist(), "bg_logit": None if model.bg_logit is None else model.bg_logit.detach().cpu(),
                "field": model.field.state_dict(), "grid": model.grid.state_dict(),
                "optimizer": opt.state_dict() if opt is not None else None, "state": state}, tmp)
    os.replace(tmp, path)


def load_model(out_dir: Path, device: str = "cpu") -> tuple[Model, dict]:
    from worker.nerf import NerfConfig

    ck = torch.load(Path(out_dir) / "model" / CKPT, map_location=device, weights_only=False)
    cfg = NerfConfig(**ck["config"])
    model = Model(cfg, ck["bound"], ck["max_res"], device, tuple(ck["bg"]))
    model.field.load_state_dict(ck["field"])
    model.grid.load_state_dict(ck["grid"])
    return model, ck


class _Data:
    """All training pixels, flattened, plus per-image camera parameters for vectorised ray generation."""

    def __init__(self, cams: list[Camera], background: str | None, device: str, random_bg: bool = False):
        imgs, transp, meta, offs = [], [], [], [0]
        for c in cams:
            img = load_image(c, background, (c.width, c.height))
            if random_bg:  # keep (on black, 1 - alpha) so any background can be composited per ray
                on_black = load_image(c, "black", (c.width, c.height))
                on_white = img if background == "white" else load_image(c, "white", (c.width, c.height))
                transp.append(torch.from_numpy((on_white - on_black)[..., :1].reshape(-1, 1)).half())
                img = on_black
            imgs.append(torch.from_numpy(img.reshape(-1, 3)).half())
            offs.append(offs[-1] + c.width * c.height)
            meta.append([c.fx, c.fy, c.cx, c.cy, c.width])
        self.rgb = torch.cat(imgs).to(device)
        self.transparency = torch.cat(transp).to(device) if random_bg else None
        self.offsets = torch.tensor(offs, dtype=torch.int64, device=device)
        self.meta = torch.tensor(meta, dtype=torch.float32, device=device)
        self.c2w = torch.tensor(np.stack([c.c2w_np for c in cams]), dtype=torch.float32, device=device)
        self.total = offs[-1]

    def rays(self, idx: torch.Tensor):
        img = torch.searchsorted(self.offsets, idx, right=True) - 1
        local = idx - self.offsets[img]
        m = self.meta[img]
        w = m[:, 4].long()
        u = (local % w).float() + 0.5
        v = torch.div(local, w, rounding_mode="floor").float() + 0.5
        dc = torch.stack([(u - m[:, 2]) / m[:, 0], (v - m[:, 3]) / m[:, 1], torch.ones_like(u)], 1)
        c2w = self.c2w[img]
        d = torch.einsum("nij,nj->ni", c2w[:, :3, :3], dc)
        d = d / d.norm(dim=1, keepdim=True)
        return c2w[:, :3, 3].contiguous(), d.contiguous(), self.rgb[idx].float()

    def target(self, idx: torch.Tensor, rgb: torch.Tensor, bg: torch.Tensor) -> torch.Tensor:
        """Ground truth composited on per-ray backgrounds bg [R,3] (random_bg mode)."""
        return rgb + self.transparency[idx].float() * bg


class HeldOut:
    """The held-out views the curve and the early stop read, each through a fixed random subset of its pixels
    (eval_pixels; 0 = all): the same pixels every time, so evaluations compare like with like, and their PSNR
    estimates the full view's at a fraction of its rays (fox: 4 views at half resolution took ~30 s an
    evaluation on 2 cores, more than the training between two of them)."""

    def __init__(self, cams: list[Camera], background: str | None, pixels: int, seed: int):
        self.cams = cams
        self.pix: list[torch.Tensor | None] = []
        self.gt: list[torch.Tensor] = []
        g = torch.Generator().manual_seed(seed)
        for c in cams:
            gt = torch.from_numpy(load_image(c, background, (c.width, c.height))).reshape(-1, 3)
            n = c.width * c.height
            pix = torch.randperm(n, generator=g)[:pixels].sort().values if 0 < pixels < n else None
            self.pix.append(pix)
            self.gt.append(gt[pix] if pix is not None else gt)

    def __iter__(self):
        return iter(self.cams)

    def __len__(self) -> int:
        return len(self.cams)

    def psnr(self, model: Model) -> float:
        vals = [psnr(torch.from_numpy(model.render_pixels(c, pix)), gt)
                for c, pix, gt in zip(self.cams, self.pix, self.gt, strict=True)]
        return float(np.mean(vals)) if vals else float("nan")


def _eval_subset(scene: Scene, cfg) -> HeldOut:
    test = scene.val or scene.test or scene.train
    n = max(1, min(cfg.eval_views, len(test))) if test else 0
    pick = [test[round(i * (len(test) - 1) / max(1, n - 1))] for i in range(n)] if n > 1 else test[:n]
    cams = [c.scaled(cfg.eval_scale) if cfg.eval_scale != 1 else c for c in pick]
    return HeldOut(cams, scene.background, cfg.eval_pixels, cfg.seed)


def _heldout_psnr(model: Model, held: HeldOut) -> float:
    """Held-out PSNR now (one seam for the curve, the early stop and the final point)."""
    return held.psnr(model)


_BUDGET_KEYS = {"max_seconds", "max_steps", "eval_every_seconds", "checkpoint_every_seconds", "eval_max_views", "export_onnx",
                "export_mesh", "onnx_render_check", "mesh_resolution", "mesh_faces", "mesh_threshold",
                "mesh_obj", "min_psnr", "early_stop_patience", "preset"}


def _resume_key(cfg: dict) -> dict:
    return {k: v for k, v in cfg.items() if k not in _BUDGET_KEYS}


def train(scene: Scene, out_dir: Path, cfg, ctx: StageContext) -> dict[str, Any]:
    out_dir = Path(out_dir)
    device = pick_device(ctx.device if ctx.device else "auto")
    threads = max(1, min(ctx.threads or free_cores(), free_cores()))
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    kernels.set_threads(threads)
    if device == "cpu":
        kernels.native()  # compile/load before timing starts
    ctx.progress(0.0, "loading images")
    # eval_from="train": early stop reads views held out of training, so the final PSNR on the test views is
    # blind to when training stopped
    scene, val_views = hold_out_validation(scene, cfg.eval_views) if cfg.eval_from == "train" else (scene, [])
    train_cams = scene.train
    if cfg.max_train_images and len(train_cams) > cfg.max_train_images:
        step_ = len(train_cams) / cfg.max_train_images
        train_cams = [train_cams[int(i * step_)] for i in range(cfg.max_train_images)]
    if cfg.train_scale != 1.0:
        train_cams = [c.scaled(cfg.train_scale) for c in train_cams]
    if not train_cams:
        raise PipelineError("TOO_FEW_IMAGES", "no training cameras in the scene")
    random_bg = bool(cfg.random_background and scene.background is not None)
    data = _Data(train_cams, scene.background, device, random_bg)
    bound = scene_bound(scene)
    max_res = cfg.max_resolution or int(max(64, min(4096, cfg.resolution_factor * footprint_resolution(scene, bound))))
    model = Model(cfg, bound, max_res, device, _bg(scene))
    field = model.field
    table_params = [field.table]
    mlp_params = [p for n, p in field.named_parameters() if n != "table"]
    if model.bg_logit is not None:
        mlp_params.append(model.bg_logit)
    fused = device in ("cpu", "cuda")
    opt = torch.optim.Adam([{"params": table_params, "weight_decay": 0.0},
                            {"params": mlp_params, "weight_decay": 1e-6}],
                           lr=cfg.lr, betas=(0.9, 0.99), eps=1e-15, fused=fused)
    gen = torch.Generator().manual_seed(cfg.seed)
    state: dict[str, Any] = {"step": 0, "train_time": 0.0, "samples": 0, "ema_spr": 256.0, "curve": [],
                             "best_psnr": -1.0, "since_best": 0, "rng": gen.get_state()}
    ck_path = out_dir / "model" / CKPT
    resumed_from = None
    if ctx.resume and ck_path.exists():
        ck = torch.load(ck_path, map_location=device, weights_only=False)
        if _resume_key(ck["config"]) == _resume_key(dataclasses.asdict(cfg)):
            field.load_state_dict(ck["field"])
            model.grid.load_state_dict(ck["grid"])
            if model.bg_logit is not None and ck.get("bg_logit") is not None:
                with torch.no_grad():
                    model.bg_logit.copy_(ck["bg_logit"])
            opt.load_state_dict(ck["optimizer"])
            state = ck["state"]
            gen.set_state(state["rng"])
            resumed_from = int(state["step"])
        else:
            ctx.warn(Warning_("INTERNAL", "checkpoint from another configuration ignored; training from scratch",
                              severity="info"))
    eval_cams = _eval_subset(scene, cfg)
    last_eval = state["train_time"] if resumed_from is not None else -1e9
    ctx.progress(0.0, "training", step=state["step"])
    try:
        stopped = _loop(ctx, cfg, state, model, opt, gen, data, eval_cams, scene, ck_path, last_eval)
    except Canceled:
        save_checkpoint(ck_path, model, opt, state)
        raise
    save_checkpoint(ck_path, model, opt, state)
    return _finish(scene, out_dir, cfg, ctx, model, state, stopped, resumed_from, eval_cams, device, threads,
                   max_res, val_views)


def _loop(ctx, cfg, state, model, opt, gen, data, eval_cams, scene, ck_path, last_eval) -> str:
    field = model.field
    device = model.device
    last_ckpt = time.monotonic()
    last_progress = 0.0
    losses: list[float] = []

    def progress_fraction() -> float:
        f = state["train_time"] / cfg.max_seconds if cfg.max_seconds > 0 else 0.0
        if cfg.max_steps:
            f = max(f, state["step"] / cfg.max_steps)
        return min(1.0, f)

    def lr_at() -> float:
        f = progress_fraction()
        warm = min(1.0, (state["step"] + 1) / cfg.warmup_steps) if cfg.warmup_steps else 1.0
        return cfg.lr * warm * (cfg.lr_final_factor ** f)

    stopped = "budget"
    while True:
        if cfg.max_steps and state["step"] >= cfg.max_steps:
            stopped = "max_steps"
            break
        if cfg.max_seconds > 0 and state["train_time"] >= cfg.max_seconds:
            stopped = "budget"
            break
        ctx.check_cancel()
        t0 = time.perf_counter()
        lr = lr_at()
        for g in opt.param_groups:
            g["lr"] = lr
        n_rays = int(min(cfg.max_rays_per_step, max(256, cfg.samples_per_step / max(1.0, state["ema_spr"]))))
        idx = torch.randint(0, data.total, (n_rays,), generator=gen).to(device)
        jitter = torch.rand(n_rays, generator=gen).to(device)
        o, d, gt = data.rays(idx)
        bg = model.bg
        if data.transparency is not None:
            # random backgrounds force empty space to be transparent (no white "fog" in front of white)
            bg = torch.rand(n_rays, 3, generator=gen).to(device)
            gt = data.target(idx, gt, bg)
        pred, _, n_s = render_rays_train(field, o, d, model.grid, model.dt, bg, jitter)
        loss = torch.mean((pred - gt) ** 2)
        if n_s:
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        lv = float(loss.item())
        if not math.isfinite(lv):
            raise PipelineError("TRAINING_DIVERGED", f"loss became {lv} at step {state['step']}",
                                details={"step": state["step"]})
        state["step"] += 1
        state["samples"] += n_s
        state["ema_spr"] = 0.9 * state["ema_spr"] + 0.1 * max(1.0, n_s / n_rays)
        early = state["step"] < 8 * cfg.occupancy_update_every and state["step"] % 4 == 0
        if state["step"] % cfg.occupancy_update_every == 0 or state["step"] == 1 or early:
            model.grid.update(model.density01, cfg.occupancy_samples, gen)
        state["train_time"] += time.perf_counter() - t0
        state["rng"] = gen.get_state()
        losses.append(lv)
        # held-out curve and early stop
        if eval_cams and (state["train_time"] - last_eval >= cfg.eval_every_seconds) and state["step"] >= 50 \
                and model.grid.occupied_fraction() < 0.5:
            last_eval = state["train_time"]
            p = _heldout_psnr(model, eval_cams)
            state["curve"].append({"t": round(state["train_time"], 2), "step": state["step"], "psnr": round(p, 3)})
            if p > state["best_psnr"] + cfg.early_stop_min_delta:
                state["best_psnr"], state["since_best"] = p, 0
            else:
                state["since_best"] += 1
            ctx.progress(progress_fraction(), "training", step=state["step"], psnr=p, loss=lv)
            if cfg.early_stop_patience and state["since_best"] >= cfg.early_stop_patience:
                stopped = "plateau"
                break
        now = time.monotonic()
        if now - last_progress > 2.0:
            last_progress = now
            ctx.progress(progress_fraction(), "training", step=state["step"], loss=float(np.mean(losses[-20:])),
                         samples_per_second=state["samples"] / max(1e-9, state["train_time"]),
                         occupancy=model.grid.occupied_fraction())
        if cfg.checkpoint_every_seconds > 0 and now - last_ckpt > cfg.checkpoint_every_seconds:
            save_checkpoint(ck_path, model, opt, state)
            last_ckpt = now
    return stopped


def _finish(scene, out_dir, cfg, ctx, model, state, stopped, resumed_from, eval_cams, device, threads, max_res,
            val_views):
    field = model.field
    train_seconds = state["train_time"]

    # final held-out evaluation
    ctx.progress(1.0, "evaluating")
    if eval_cams and (not state["curve"] or state["curve"][-1]["step"] != state["step"]):
        p = _heldout_psnr(model, eval_cams)
        state["curve"].append({"t": round(train_seconds, 2), "step": state["step"], "psnr": round(p, 3)})
    test_cams = scene.test
    if cfg.eval_max_views and len(test_cams) > cfg.eval_max_views:
        test_cams = test_cams[:: max(1, len(test_cams) // cfg.eval_max_views)][: cfg.eval_max_views]
    ev = evaluate_views(model.render, scene, out_dir, cameras=test_cams) if test_cams else {
        "psnr": None, "ssim": None, "n_views": 0, "views": [], "render_seconds": 0.0}
    weights = out_dir / "model" / "field.pt"
    torch.save(field.state_dict(), weights)
    metrics: dict[str, Any] = {
        "method": "nerf",
        "preset": cfg.preset,
        "psnr": ev["psnr"], "ssim": ev["ssim"], "n_views": ev["n_views"], "views": ev["views"],
        "render_seconds": ev["render_seconds"],
        "train_seconds": train_seconds, "steps": state["step"], "stopped_because": stopped,
        "samples_per_second": state["samples"] / max(1e-9, train_seconds), "train_samples": state["samples"],
        "peak_rss_bytes": _rss_peak(), "model_bytes": weights.stat().st_size, "n_params": field.n_params(),
        "curve": state["curve"], "val_views": val_views, "device": device, "threads": threads, "native_kernels": kernels.native() is not None,
        "hash_levels": cfg.n_levels, "hash_table_log2": cfg.log2_hashmap_size, "max_resolution": max_res,
        "occupancy_resolution": cfg.occupancy_resolution, "occupied_fraction": model.grid.occupied_fraction(),
        "config": dataclasses.asdict(cfg),
    }
    if resumed_from is not None:
        metrics["resumed_from_step"] = resumed_from
    if ev["psnr"] is not None and cfg.min_psnr and ev["psnr"] < cfg.min_psnr:
        ctx.warn(Warning_("LOW_QUALITY", f"held-out PSNR {ev['psnr']:.2f} dB is under the preset floor {cfg.min_psnr}"))
    # exports
    from worker.nerf import export as ex

    exports = out_dir / "exports"
    exports.mkdir(parents=True, exist_ok=True)
    try:
        if cfg.export_onnx:
            ctx.progress(1.0, "exporting ONNX")
            metrics["onnx_check"] = ex.export_onnx(model, scene, exports / "field.onnx",
                                                   render_check=cfg.onnx_render_check)
        if cfg.export_mesh:
            ctx.progress(1.0, "extracting mesh")
            metrics["mesh"] = ex.export_mesh(model, scene, exports, cfg)
    except PipelineError:
        raise
    except Exception as e:
        raise PipelineError("EXPORT_FAILED", f"export failed: {e!r}") from e
    metrics["warnings"] = [w.to_dict() for w in ctx.warnings]
    write_json(out_dir / "eval" / "metrics.json", metrics)
    return metrics


def metrics_summary(metrics: dict) -> str:
    keys = ("psnr", "ssim", "train_seconds", "samples_per_second", "stopped_because")
    return json.dumps({k: metrics.get(k) for k in keys})
