"""3DGS trainer under a wall-time budget: init, progressive resolution, SH schedule, budgeted densification,
held-out PSNR curve, early stop, checkpoints with exact resume, final evaluation and exports."""

from __future__ import annotations

import math
import os
import random
import resource
import time
from collections import defaultdict
from contextlib import contextmanager, nullcontext
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from worker.context import StageContext, free_cores, write_json
from worker.errors import Canceled, PipelineError, Warning_
from worker.evaluate import evaluate_views, psnr
from worker.gaussians import export as gexport
from worker.gaussians.backends import (
    BLUR,
    TILE,
    CamT,
    l1_ssim_loss,
    pick_backend,
    render,
    tile_grid,
    tile_pixels,
)
from worker.gaussians.config import GaussiansConfig, make_config
from worker.gaussians.poses import PoseRefiner
from worker.native import heap_reuse
from worker.scene import Camera, Scene, hold_out_validation, load_image

PARAM_NAMES = ("means", "scales", "quats", "opacities", "sh0", "shN")
CKPT = "ckpt.pt"
GOOD = "good.pt"  # the state at the last best held-out evaluation (divergence returns there)


class Timer:
    """Accumulates wall seconds per phase (the per-step profile)."""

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


# ----------------------------------------------------------------------------------------------- model

def _knn_scale(points: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    if len(points) < 4:
        return np.full(len(points), 0.01, np.float32)
    d, _ = cKDTree(points).query(points, k=4)
    return np.sqrt(np.mean(d[:, 1:] ** 2, axis=1)).clip(1e-4, None).astype(np.float32)


def random_points_in_frustums(scene: Scene, n: int, rng: np.random.Generator, extent: float = 1.0) -> np.ndarray:
    """Uniform points in the scene's bounds (× extent), kept when at least two training cameras see them."""
    cams = scene.train or scene.cameras
    r = float(scene.radius) * extent
    out: list[np.ndarray] = []
    have = 0
    for _ in range(50):
        p = rng.uniform(-r, r, size=(max(n, 1000) * 2, 3))
        seen = np.zeros(len(p), np.int32)
        for c in cams[:: max(1, len(cams) // 32)]:
            w2c = np.linalg.inv(c.c2w_np)
            pc = p @ w2c[:3, :3].T + w2c[:3, 3]
            z = pc[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = c.fx * pc[:, 0] / z + c.cx
                v = c.fy * pc[:, 1] / z + c.cy
            seen += (z > 0.05) & (u >= 0) & (u < c.width) & (v >= 0) & (v < c.height)
        keep = p[seen >= min(2, len(cams))]
        out.append(keep)
        have += len(keep)
        if have >= n:
            break
    pts = np.concatenate(out)[:n] if out else np.zeros((0, 3))
    if len(pts) == 0:
        pts = rng.uniform(-r, r, size=(n, 3))
    return pts.astype(np.float32)


def init_params(scene: Scene, cfg: GaussiansConfig, rng: np.random.Generator,
                points: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, torch.Tensor]:
    """Gaussians at `points` (xyz, uint8 colours), else at the scene's points, else random in the frustums."""
    if points is None and len(scene.points) >= 100:
        points = (scene.points, scene.colors)
    if points is not None:
        pts = np.asarray(points[0], np.float32)
        cols = np.asarray(points[1], np.float32) / 255.0 if len(points[1]) == len(pts) else \
            np.full((len(pts), 3), 0.5, np.float32)
    else:
        pts = random_points_in_frustums(scene, cfg.init_random, rng, cfg.init_extent)
        if cfg.init_color == "random":
            cols = rng.uniform(0, 1, size=(len(pts), 3)).astype(np.float32)
        else:
            cols = np.full((len(pts), 3), 0.5, np.float32) + rng.normal(0, 0.05, size=(len(pts), 3)).astype(np.float32)
    n = len(pts)
    scale = _knn_scale(pts)
    k = (cfg.sh_degree + 1) ** 2 - 1
    quats = np.zeros((n, 4), np.float32)
    quats[:, 0] = 1
    params = {
        "means": torch.from_numpy(pts.copy()),
        "scales": torch.from_numpy(np.log(np.repeat(scale[:, None], 3, axis=1))),
        "quats": torch.from_numpy(quats),
        "opacities": torch.full((n,), math.log(cfg.init_opacity / (1 - cfg.init_opacity))),
        "sh0": torch.from_numpy(((cols - 0.5) / 0.28209479177387814)[:, None, :].astype(np.float32)),
        "shN": torch.zeros((n, k, 3)),
    }
    return {k_: v.contiguous().requires_grad_(True) for k_, v in params.items()}


class Adam:
    """Adam over the parameter dict whose state follows densification (index / append rows)."""

    def __init__(self, params: dict[str, torch.Tensor], lrs: dict[str, float], eps: float = 1e-15,
                 native: bool = False):
        self.native = native
        self.params = params
        self.lrs = dict(lrs)
        self.eps = eps
        self.b1, self.b2 = 0.9, 0.999
        self.t = 0
        self.m = {k: torch.zeros_like(v) for k, v in params.items()}
        self.v = {k: torch.zeros_like(v) for k, v in params.items()}

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        bc1 = 1 - self.b1 ** self.t
        bc2 = 1 - self.b2 ** self.t
        ext = None
        if self.native:
            from worker.gaussians import _ext

            ext = _ext.load()
        for k, p in self.params.items():
            g = p.grad
            if g is None:
                continue
            if ext is not None and p.device.type == "cpu":
                ext.adam_step(p.data, g.contiguous(), self.m[k], self.v[k], self.lrs[k], self.b1, self.b2,
                              self.eps, self.t)
                p.grad = None
                continue
            m, v = self.m[k], self.v[k]
            m.mul_(self.b1).add_(g, alpha=1 - self.b1)
            v.mul_(self.b2).addcmul_(g, g, value=1 - self.b2)
            denom = (v / bc2).sqrt_().add_(self.eps)
            p.addcdiv_(m, denom, value=-self.lrs[k] / bc1)
            p.grad = None

    def replace(self, params: dict[str, torch.Tensor], keep: torch.Tensor | None, n_new_from: torch.Tensor | None):
        """New param dict: rows `keep` of the old ones (None = all), then fresh rows (zero moments)."""
        for k in params:
            m, v = self.m[k], self.v[k]
            if keep is not None:
                m, v = m[keep], v[keep]
            if n_new_from is not None and len(n_new_from):
                z = torch.zeros((len(n_new_from),) + m.shape[1:], dtype=m.dtype)
                m, v = torch.cat([m, z]), torch.cat([v, z])
            self.m[k], self.v[k] = m.contiguous(), v.contiguous()
        self.params = params

    def state_dict(self) -> dict[str, Any]:
        return {"t": self.t, "m": self.m, "v": self.v, "lrs": self.lrs}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.t, self.m, self.v, self.lrs = sd["t"], sd["m"], sd["v"], dict(sd["lrs"])


def _quat_rotmat(q: torch.Tensor) -> torch.Tensor:
    from worker.gaussians.backends import quat_to_rotmat

    return quat_to_rotmat(q)


# ----------------------------------------------------------------------------------------------- data

class Views:
    """Training images, cached per resolution level (float32 H×W×3 tensors)."""

    def __init__(self, cams: list[Camera], background: str | None, base_factor: float):
        self.cams = cams
        self.background = background
        self.base = base_factor
        self.cache: dict[float, tuple[list[Camera], list[torch.Tensor]]] = {}

    def preload(self, scales: list[float]) -> None:
        """Decode every image once and resize it (area averaging) to every level of the schedule."""
        import cv2

        full = [load_image(c, self.background) for c in self.cams]
        for scale in scales:
            f = self.base * scale
            if f in self.cache:
                continue
            cams = [c.scaled(f) if f != 1.0 else c for c in self.cams]
            imgs = []
            for im, c in zip(full, cams, strict=True):
                if (im.shape[1], im.shape[0]) != (c.width, c.height):
                    im = cv2.resize(im, (c.width, c.height), interpolation=cv2.INTER_AREA)
                imgs.append(torch.from_numpy(np.ascontiguousarray(im, dtype=np.float32)))
            self.cache[f] = (cams, imgs)

    def extend(self, cams: list[Camera]) -> None:
        """Appends views (their images decoded at every level already cached): indices of the others stay."""
        levels = sorted(self.cache)
        more = Views(cams, self.background, 1.0)  # keyed by the same factors as this cache
        more.preload(levels)
        for f in levels:
            c0, i0 = self.cache[f]
            c1, i1 = more.cache[f]
            self.cache[f] = (c0 + c1, i0 + i1)
        self.cams = self.cams + cams

    def level(self, scale: float) -> tuple[list[Camera], list[torch.Tensor]]:
        f = self.base * scale
        if f not in self.cache:
            cams = [c.scaled(f) if f != 1.0 else c for c in self.cams]
            imgs = [torch.from_numpy(load_image(c0, self.background, (c.width, c.height)))
                    for c0, c in zip(self.cams, cams, strict=True)]
            self.cache[f] = (cams, imgs)
        return self.cache[f]


def base_factor(cam: Camera, cfg: GaussiansConfig) -> float:
    """Scale of the training (and evaluation) resolution against the input: downscale, then a cap on the longest
    side (resolution if set, else max_side)."""
    f = 1.0 / max(1.0, cfg.downscale)
    cap = cfg.resolution or cfg.max_side
    if cap and max(cam.width, cam.height) * f > cap:
        f = cap / max(cam.width, cam.height)
    return f


# ----------------------------------------------------------------------------------------------- training

def _background(cfg: GaussiansConfig, scene: Scene) -> str:
    if cfg.background != "auto":
        return cfg.background
    return scene.background or "black"


def _bg_tensor(name: str, gen: torch.Generator) -> torch.Tensor:
    if name == "white":
        return torch.ones(3)
    if name == "random":
        return torch.rand(3, generator=gen)
    return torch.zeros(3)


def _budget(scene: Scene, cfg: GaussiansConfig, base: float = 1.0) -> tuple[int, dict[str, Any]]:
    """The gaussian count the scene gets, and what it was sized from (reported). With budget_per_view, the
    number of views the model is fit to decides alone. Otherwise SfM points say how much
    texture the scene has (budget_factor × points); pixels say how much detail one view can show
    (budget_per_pixel × a view's pixels). A preset that sizes by pixels takes the larger of the two: a sparse
    SfM model (beer can: 4.4k points from 71 views) is no evidence of a simple scene, and growth, not the
    ceiling, decides how much of it is used."""
    if cfg.max_gaussians:
        return int(cfg.max_gaussians), {"from": "max_gaussians"}
    clamp = lambda x: int(min(cfg.max_budget, max(cfg.min_budget, x)))  # noqa: E731
    if cfg.budget_per_view > 0 and scene.train:
        # every view the model is fit to, validation views too (they rejoin training or inform its rules)
        views = len(scene.train) + len(scene.val)
        return clamp(cfg.budget_per_view * views), {"from": "views", "views": views, "factor": cfg.budget_per_view}
    n = len(scene.points)
    by_px = None
    if cfg.budget_per_pixel > 0 and scene.train:  # the detail a view can show
        px = float(np.median([c.width * c.height for c in scene.train])) * base * base
        by_px = (clamp(cfg.budget_per_pixel * px), {"from": "pixels_per_view", "pixels": int(px),
                                                   "factor": cfg.budget_per_pixel})
    if n >= 100:
        by_pts = (clamp(cfg.budget_factor * n), {"from": "sfm_points", "points": n, "factor": cfg.budget_factor})
        if by_px is None or by_pts[0] >= by_px[0]:
            return by_pts
        return by_px[0], {**by_px[1], "points": n, "by_points": by_pts[0]}
    if by_px is not None:  # known poses, no points
        return by_px
    # random init: no evidence of the scene's complexity, use the preset's ceiling
    return int(cfg.max_budget), {"from": "max_budget"}


def _extent(scene: Scene) -> float:
    cs = np.stack([c.c2w_np[:3, 3] for c in scene.train or scene.cameras])
    return float(1.1 * np.linalg.norm(cs - cs.mean(0), axis=1).max()) or 1.0


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def _peak_rss() -> int:
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def _ckpt_save(path: Path, state: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def model_arrays(params: dict[str, torch.Tensor], sh_rows: int | None = None) -> dict[str, Any]:
    """The exported arrays; sh_rows (sparse SH): only the first sh_rows gaussians carry bands above 0."""
    g: dict[str, Any] = {k: params[k].detach().cpu().numpy().astype(np.float32) for k in PARAM_NAMES}
    if sh_rows is not None:
        g["sh_rows"] = int(sh_rows)
    return g


class _NonFinite(Exception):
    """A training step's loss is not finite (the loop backs off, or fails TRAINING_DIVERGED)."""


class Trainer:
    def __init__(self, scene: Scene, out_dir: Path, cfg: GaussiansConfig, ctx: StageContext):
        # eval_from="train": the held-out rules read views held out of training, not test views
        scene, self.val_views = hold_out_validation(scene, cfg.eval_views) if cfg.eval_from == "train" \
            else (scene, [])
        self.scene, self.out_dir, self.cfg, self.ctx = scene, Path(out_dir), cfg, ctx
        requested = cfg.device if cfg.device != "auto" else (ctx.device or "auto")
        self.backend = pick_backend(requested)
        if self.backend == "cuda" and not torch.cuda.is_available():
            raise PipelineError("INTERNAL", "device cuda requested but no GPU is visible")
        self.dev = "cuda" if self.backend == "cuda" else "cpu"
        self.timer = Timer()
        self.bg_name = _background(cfg, scene)
        self.extent = _extent(scene)
        if not scene.train:
            raise PipelineError("TOO_FEW_IMAGES", "the scene has no training views")
        self.base = base_factor(scene.train[0], cfg)
        self.budget, self.sizing = _budget(scene, cfg, self.base)
        self.sizing["budget"] = self.budget
        # the time budget: the config's, or seconds_per_view × the views the model is fit to, under it
        self.max_seconds = cfg.max_seconds
        if cfg.seconds_per_view > 0:
            self.max_seconds = min(cfg.max_seconds, cfg.seconds_per_view * (len(scene.train) + len(scene.val)))
            self.sizing["seconds"] = round(self.max_seconds, 3)
        self.init_points, self.init = self._init_points()
        # why the count stopped growing: schedule | psnr (a round of growth gained < grow_min_db) | budget
        self.growth: dict[str, Any] = {"rule": cfg.growth, "stopped": None}
        self.views = Views(scene.train, scene.background, self.base)
        held = scene.val or scene.test
        k = min(cfg.eval_views, len(held))
        self.eval_cams = [held[i * len(held) // k].scaled(self.base) if self.base != 1 else held[i * len(held) // k]
                          for i in range(k)] if k else []
        self.eval_gt: list[torch.Tensor] | None = None
        self.eval_views = Views(self.eval_cams, scene.background, 1.0)  # the held-out views at lower scales
        self.refine: tuple[float, float, float] | None = None  # (start seconds, start frac, end seconds)
        self.sh_cap: int | None = None  # SH degree kept after pruning
        # sparse SH (sh_sparse_shares): only the first sh_rows gaussians carry bands above 0; the rest stay zero
        self.sh_rows: int | None = None
        self.sh_pruning: dict[str, Any] | None = None
        self.compaction: dict[str, Any] | None = None
        # where the validation views joined training (val_rejoin_at), or None
        self.rejoined: dict[str, Any] | None = None
        # where full resolution came early (early_full_res), or None
        self.res_switch: dict[str, Any] | None = None
        # the time-budget decision (extend_db): {"extended": bool, ...}; where extended, t/frac/until remap the
        # clock from that point to the new end
        self.extension: dict[str, Any] | None = None
        # divergence (backoff_db): the learning rates' multiplier, the returns made, good.pt's time
        self.lr_mult, self.backoffs, self.good_t, self.reset_step = 1.0, [], None, 0
        # auto: known poses whose triangulated points show them off. The points are evidence even where too
        # few were found to start from (poses off by 2° triangulate fewer); none at all: no evidence, no refining
        tri = self.init if "mean_reproj_error" in self.init else (self.init.get("triangulation") or {})
        self.pose_reproj_px = tri.get("mean_reproj_error") if (tri.get("points") or 0) >= 50 else None
        self.refine_poses = cfg.pose_refine == "on" or (cfg.pose_refine == "auto" and self.pose_reproj_px is not None
                                                          and self.pose_reproj_px > cfg.pose_refine_px)

    def _init_points(self) -> tuple[tuple[np.ndarray, np.ndarray] | None, dict[str, Any]]:
        """Where the gaussians start (reported as metrics["init"]). Known poses without points: triangulated
        from the training views' poses (cached under out_dir/points and in the scene's shared cache), so the
        model starts on the surfaces instead of in random fog. The budget is still sized from pixels: the
        triangulated count depends on the matcher's settings, not on how much the scene holds."""
        if len(self.scene.points) >= 100:
            return None, {"from": "sfm_points", "points": len(self.scene.points)}
        if self.cfg.init_points == "triangulate":
            from worker.sfm.triangulate import TriangulateConfig, triangulate_known

            try:
                pts, cols, rep = triangulate_known(self.scene, self.out_dir / "points", TriangulateConfig(),
                                                   self.ctx, cache=self.ctx.scene_cache)
            except (Canceled, MemoryError):
                raise
            except Exception as e:  # noqa: BLE001  (a better start is a bonus: random points still train)
                self.ctx.emit("log", {"message": f"triangulating points from the poses failed ({e!r}); "
                                                 "starting from random points"})
                rep = {"used": False, "reason": f"failed: {type(e).__name__}: {e}"[:300]}
                pts = cols = None
            info = {k: rep.get(k) for k in ("points", "views", "pairs", "seconds", "mean_reproj_error",
                                            "mean_track_length", "reused", "reason") if rep.get(k) is not None}
            if rep.get("used"):
                return (pts, cols), {"from": "triangulated", **info}
            return None, {"from": "random", "points": self.cfg.init_random, "triangulation": info}
        return None, {"from": "random", "points": self.cfg.init_random}

    # -- schedules
    def frac(self) -> float:
        """Progress through the schedules, 0..1. In a refinement window (refine_frac) the rest of the schedule
        is compressed into the window."""
        ext = self.extension
        window = self.refine if self.refine is not None else \
            (ext["t"], ext["frac"], ext["until"]) if ext is not None and ext.get("extended") else None
        if window is not None:  # (start seconds, start frac, end seconds): the rest of the schedule runs to the end
            t0, f0, t1 = window
            return min(1.0, f0 + (1.0 - f0) * (self.elapsed - t0) / max(t1 - t0, 1e-9))
        f = self.elapsed / max(self.max_seconds, 1e-9)
        if self.cfg.max_steps:
            f = max(f, self.step / self.cfg.max_steps)
        return min(1.0, f)

    def res_scale(self, f: float) -> float:
        s = 1.0
        for start, scale in self.cfg.res_schedule:
            if f >= start:
                s = scale
        if self.res_switch is not None:  # reduced resolution stopped paying at full resolution
            s = 1.0
        if self.cfg.full_res_after_growth:  # full resolution waits for the count to stop growing
            below = [scale for _, scale in self.cfg.res_schedule if scale < 1.0]
            grown = self.growth["stopped"] or f >= self.cfg.densify_until_frac
            s = 1.0 if grown or not below else min(s, max(below))
        return self._floor_scale(s)

    def _floor_scale(self, s: float) -> float:
        # never render below ~64 px on the long side
        long_side = max(self.scene.train[0].width, self.scene.train[0].height) * self.base
        return max(s, min(1.0, 64.0 / long_side))

    def sh_degree(self, f: float) -> int:
        d = 0
        for i, start in enumerate(self.cfg.sh_up_fracs[: self.cfg.sh_degree]):
            if f >= start:
                d = i + 1
        return d if self.sh_cap is None else min(d, self.sh_cap)

    def lr_means(self, f: float) -> float:
        return self.cfg.lr_means * self.extent * (0.01 ** f)

    # -- state
    def fresh(self) -> None:
        cfg = self.cfg
        rng = np.random.default_rng(cfg.seed)
        self.params = init_params(self.scene, cfg, rng, self.init_points)
        self.params = {k: v.detach().to(self.dev).requires_grad_(True) for k, v in self.params.items()}
        self.opt = Adam(self.params, self._lrs(0.0), native=self.backend == "cpu")
        self.step = 0
        self.elapsed = 0.0
        self.curve: list[dict[str, Any]] = []
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.pyrng = random.Random(cfg.seed)
        self.perm: list[int] = []
        self.grad_acc = torch.zeros(self.n)
        self.grad_cnt = torch.zeros(self.n)
        self.resets_done = 0
        self.cpu_seconds = 0.0
        self.resumed_from: int | None = None
        self.poses = self._pose_refiner()
        self.view_loss: dict[int, tuple[float, float]] = {}
        self.tile_err: dict[int, tuple[float, torch.Tensor]] = {}
        self.tile_stats = {"steps": 0, "tiles": 0, "rendered": 0}
        self.lr_mult = 1.0  # halved at each return from divergence
        self.backoffs: list[dict[str, Any]] = []
        self.good_t: float | None = None  # elapsed seconds of the state in good.pt
        self.reset_step = 0  # the last opacity reset's step: PSNR dips there on purpose

    def _pose_refiner(self) -> PoseRefiner | None:
        c = self.cfg
        return PoseRefiner([cam.c2w for cam in self.scene.train], c.pose_lr, c.pose_lr * self.extent) \
            if self.refine_poses else None

    @property
    def n(self) -> int:
        return int(self.params["means"].shape[0])

    def _lrs(self, f: float) -> dict[str, float]:
        c = self.cfg
        k = 1.0
        # only inside a refinement window, whose end is known: a run that trains on to a plateau has none, and
        # annealing toward the cap flattened lego's curve until the plateau rule stopped it (33.13 dB against 33.56)
        if c.lr_anneal_from < 1.0 and f > c.lr_anneal_from and self.refine is not None:
            k = c.lr_anneal_to ** ((f - c.lr_anneal_from) / (1.0 - c.lr_anneal_from))
        lrs = {"means": self.lr_means(f), "scales": k * c.lr_scales, "quats": k * c.lr_quats,
               "opacities": k * c.lr_opacities, "sh0": k * c.lr_sh0, "shN": k * c.lr_shN}
        return lrs if self.lr_mult == 1.0 else {n: v * self.lr_mult for n, v in lrs.items()}

    def state(self) -> dict[str, Any]:
        return {"params": {k: v.detach().cpu() for k, v in self.params.items()}, "opt": self.opt.state_dict(),
                "step": self.step, "elapsed": self.elapsed, "curve": self.curve, "gen": self.gen.get_state(),
                "pyrng": self.pyrng.getstate(), "perm": self.perm, "grad_acc": self.grad_acc,
                "grad_cnt": self.grad_cnt, "resets_done": self.resets_done, "cpu_seconds": self.cpu_seconds,
                "config": self.cfg.to_dict(),
                "sh_degree": self.sh_degree(self.frac()), "bg": self.bg_name, "budget": self.budget,
                "growth": self.growth, "refine": self.refine, "sh_cap": self.sh_cap, "sh_rows": self.sh_rows,
                "compaction": self.compaction,
                "sh_pruning": self.sh_pruning, "poses": self.poses.state_dict() if self.poses else None,
                "view_loss": self.view_loss, "rejoined": self.rejoined, "res_switch": self.res_switch,
                "extension": self.extension, "tile_err": self.tile_err, "tile_stats": self.tile_stats,
                "lr_mult": self.lr_mult, "backoffs": self.backoffs, "good_t": self.good_t,
                "reset_step": self.reset_step, "version": 1}

    def load(self, st: dict[str, Any]) -> None:
        self.params = {k: v.to(self.dev).contiguous().requires_grad_(True) for k, v in st["params"].items()}
        self.opt = Adam(self.params, self._lrs(0.0), native=self.backend == "cpu")
        self.opt.load_state_dict(st["opt"])
        self.step, self.elapsed, self.curve = st["step"], st["elapsed"], list(st["curve"])
        self.gen = torch.Generator()
        self.gen.set_state(st["gen"])
        self.pyrng = random.Random()
        self.pyrng.setstate(st["pyrng"])
        self.perm = list(st["perm"])
        self.grad_acc, self.grad_cnt = st["grad_acc"], st["grad_cnt"]
        self.resets_done = st["resets_done"]
        self.cpu_seconds = float(st.get("cpu_seconds", 0.0))
        self.budget = int(st.get("budget", self.budget))
        self.growth = dict(st.get("growth", self.growth))
        self.refine = tuple(st["refine"]) if st.get("refine") else None
        self.sh_cap = st.get("sh_cap")
        self.sh_rows = st.get("sh_rows")
        self.compaction = st.get("compaction")
        self.sh_pruning = st.get("sh_pruning")
        self.resumed_from = self.step
        self.poses = self._pose_refiner()
        if self.poses is not None and st.get("poses"):
            self.poses.load_state_dict(st["poses"])
        self.view_loss = dict(st.get("view_loss") or {})
        self.rejoined = st.get("rejoined")  # the views themselves are appended once the images are loaded
        self.res_switch = st.get("res_switch")
        self.extension = st.get("extension")
        self.tile_err = dict(st.get("tile_err") or {})
        self.tile_stats = dict(st.get("tile_stats") or {"steps": 0, "tiles": 0, "rendered": 0})
        self.lr_mult = float(st.get("lr_mult", 1.0))
        self.backoffs = list(st.get("backoffs") or [])
        self.good_t = st.get("good_t")
        self.reset_step = int(st.get("reset_step", 0))
        if self.extension and self.extension.get("extended"):
            self.max_seconds = float(self.extension["until"])

    def checkpoint(self) -> None:
        with self.timer("checkpoint"):
            _ckpt_save(self.out_dir / "model" / CKPT, self.state())

    # -- divergence
    def _best_psnr(self) -> float | None:
        """The best held-out PSNR of the curve since the last opacity reset, the one just measured excluded."""
        vals = [p["psnr"] for p in self.curve[:-1] if p["psnr"] is not None and p["step"] >= self.reset_step]
        return max(vals) if vals else None

    def _diverged(self, psnr_now: float | None) -> bool:
        if self.cfg.backoff_db <= 0 or psnr_now is None:
            return False
        best = self._best_psnr()
        return not math.isfinite(psnr_now) or (best is not None and psnr_now < best - self.cfg.backoff_db)

    def _keep_good(self, psnr_now: float | None) -> None:
        """At an evaluation that is the run's best so far, save the state as the one divergence returns to,
        unless the saved one is under checkpoint_seconds of training old."""
        if self.cfg.backoff_db <= 0 or psnr_now is None:
            return
        best = self._best_psnr()
        if (best is None or psnr_now >= best) and (
                self.good_t is None or self.elapsed - self.good_t >= self.cfg.checkpoint_seconds):
            self.good_t = self.elapsed
            with self.timer("checkpoint"):
                _ckpt_save(self.out_dir / "model" / GOOD, self.state())

    def back_off(self, why: str, psnr_now: float | None = None) -> None:
        """Return to the last good state (good.pt, else a fresh start) with every learning rate halved, keeping
        the clock and the decisions about it (time extension, resolution switch, validation rejoin, refinement
        window); or fail TRAINING_DIVERGED after backoff_max returns. The curve becomes the restored state's:
        the points measured since are kept in the record."""
        cfg = self.cfg
        record = {"t": round(self.elapsed, 3), "step": self.step, "why": why,
                  "psnr": None if psnr_now is None else round(psnr_now, 3),
                  "best_psnr": None if self._best_psnr() is None else round(self._best_psnr(), 3)}
        if cfg.backoff_db <= 0 or len(self.backoffs) >= cfg.backoff_max:
            raise PipelineError("TRAINING_DIVERGED", f"training diverged ({why}) at step {self.step}"
                                + (f", after {len(self.backoffs)} return(s) with lower learning rates"
                                   if self.backoffs else ""),
                                details={"step": self.step, "backoffs": self.backoffs + [record]})
        keep = {k: getattr(self, k) for k in ("elapsed", "cpu_seconds", "extension", "res_switch", "rejoined",
                                                "refine", "max_seconds", "resumed_from")}
        curve, mult, backoffs = list(self.curve), self.lr_mult * 0.5, list(self.backoffs)
        good = self.out_dir / "model" / GOOD
        if good.exists():
            self.load(torch.load(good, weights_only=False))
        else:
            self.fresh()
        restored_step = self.step
        for k, v in keep.items():
            setattr(self, k, v)
        record.update(to_step=restored_step, to_t=self.good_t if good.exists() else 0.0, lr_mult=mult,
                      dropped=[p for p in curve if p["step"] > restored_step])
        self.lr_mult, self.backoffs = mult, backoffs + [record]
        self.good_t = self.elapsed  # what was saved is now this state: the next good one is a later best

    # -- densification
    @torch.no_grad()
    def densify(self, f: float) -> None:
        cfg = self.cfg
        if self.sh_rows is not None:  # sparse SH keeps its rows first: the count no longer changes
            return
        p = self.params
        n = self.n
        avg = self.grad_acc / self.grad_cnt.clamp_min(1)
        opac = torch.sigmoid(p["opacities"])
        scales = torch.exp(p["scales"]).max(dim=1).values
        prune = opac < cfg.prune_opacity
        if self.step > 2 * cfg.densify_every * 5:
            prune |= scales > 0.1 * self.extent
        # budgeted growth (Taming-3DGS style): the count follows a schedule that reaches the budget at
        # densify_until_frac; the room is filled with the gaussians of the largest screen-space gradient
        # (a resolution-independent rule, unlike a fixed threshold), above a floor of grad_threshold/10.
        ramp = min(1.0, f / max(cfg.densify_until_frac, 1e-6))
        target = int(self.budget * min(1.0, 0.15 + 0.85 * math.sqrt(ramp)))
        room = max(0, target - (n - int(prune.sum())))
        cand = (avg >= cfg.grad_threshold * 0.1) & ~prune & (self.grad_cnt > 0)
        idx = torch.nonzero(cand).squeeze(1)
        # at most doubling per round
        room = min(room, max(0, n - int(prune.sum())))
        if len(idx) > room:
            top = torch.topk(avg[idx], room).indices if room > 0 else idx[:0]
            idx = idx[top]
        small = scales[idx] <= cfg.percent_dense * self.extent
        clone_idx = idx[small]
        split_idx = idx[~small]
        new: dict[str, list[torch.Tensor]] = {k: [] for k in PARAM_NAMES}
        # clone: same gaussian again
        for k in PARAM_NAMES:
            new[k].append(p[k][clone_idx])
        # split: two samples from the gaussian, scaled down by 1.6; the original is removed
        if len(split_idx):
            s = torch.exp(p["scales"][split_idx])
            R = _quat_rotmat(p["quats"][split_idx])
            for _ in range(2):
                local = torch.randn(len(split_idx), 3, generator=self.gen) * s
                new["means"].append(p["means"][split_idx] + (R @ local[..., None])[..., 0])
                new["scales"].append(p["scales"][split_idx] - math.log(1.6))
                for k in ("quats", "opacities", "sh0", "shN"):
                    new[k].append(p[k][split_idx])
            prune[split_idx] = True
        keep = ~prune
        if int(keep.sum()) + len(clone_idx) + 2 * len(split_idx) == 0:
            raise PipelineError("MODEL_COLLAPSED", "every gaussian was pruned",
                                details={"step": self.step, "n_before": n})
        params = {}
        for k in PARAM_NAMES:
            params[k] = torch.cat([p[k][keep]] + new[k]).contiguous().requires_grad_(True)
        n_new = len(clone_idx) + 2 * len(split_idx)
        self.opt.replace(params, keep, torch.zeros(n_new))
        self.params = params
        self.grad_acc = torch.zeros(self.n)
        self.grad_cnt = torch.zeros(self.n)

    @torch.no_grad()
    def reset_opacity(self) -> None:
        p = self.params["opacities"]
        p.copy_(torch.minimum(p, torch.full_like(p, math.log(0.01 / 0.99))))
        self.reset_step = self.step
        self.opt.m["opacities"].zero_()
        self.opt.v["opacities"].zero_()

    # -- evaluation
    def camt(self, cam: Camera, scale: float = 1.0) -> CamT:
        """`cam` (already at `scale` of the full resolution) for rendering, its dilation scaled with it where
        scale_blur is on."""
        ct = CamT.from_camera(cam, self.dev)
        if self.cfg.scale_blur and scale < 1.0:
            ct.blur = BLUR * scale * scale
        return ct

    @torch.no_grad()
    def render_np(self, cam: Camera, sh_degree: int | None = None, scale: float = 1.0) -> np.ndarray:
        bg = _bg_tensor("white" if self.bg_name == "white" else "black", self.gen) if self.bg_name != "random" \
            else torch.zeros(3)
        img, _ = render(self.params, self.camt(cam, scale), self.backend, bg.to(self.dev),
                        self.sh_degree(self.frac()) if sh_degree is None else sh_degree)
        return img.clamp(0, 1).cpu().numpy()

    def subset_psnr(self, sh_degree: int | None = None, scale: float = 1.0) -> float:
        """Mean PSNR over the held-out subset (at the schedule's SH degree unless one is given), at full
        resolution or at `scale` of it (the images area-averaged down as the training views are)."""
        if self.eval_gt is None:
            self.eval_gt = [torch.from_numpy(load_image(c, self.scene.background, (c.width, c.height)))
                            for c in self.eval_cams]
        cams, gts = self.eval_cams, self.eval_gt
        if scale != 1.0:
            if scale not in self.eval_views.cache:
                self.eval_views.preload([scale])
            cams, gts = self.eval_views.level(scale)
        return float(np.mean([psnr(torch.from_numpy(self.render_np(c, sh_degree, scale)), gt)
                              for c, gt in zip(cams, gts, strict=True)]))

    def eval_subset(self) -> float | None:
        """One point of the curve: held-out PSNR at full resolution and, where growth is judged at the training
        resolution (judge_res="train"), also at that resolution (judge_psnr at judge_scale)."""
        if not self.eval_cams:
            return None
        t0 = time.perf_counter()
        val = self.subset_psnr()
        point = {"t": round(self.elapsed, 3), "step": self.step, "psnr": val, "n_gaussians": self.n}
        if self._val_trained:
            point["val_trained"] = True
        if self.cfg.judge_res == "train":
            s = self.res_scale(self.frac())
            point.update(judge_scale=round(s, 6), judge_psnr=val if s >= 1.0 else self.subset_psnr(scale=s))
        self.curve.append(point)
        self.timer.add("eval", time.perf_counter() - t0)
        return val

    # -- the loop
    def run(self) -> dict[str, Any]:
        ctx = self.ctx
        threads = ctx.threads if ctx.threads and ctx.threads >= 1 else free_cores()
        prev_threads = torch.get_num_threads()
        if self.backend == "cpu":
            from worker.gaussians import _ext

            with self.timer("compile"):
                _ext.load().set_num_threads(max(1, threads))
            # the native kernels use all the cores; torch's own ops stay on one thread (its thread pool's
            # wake-ups cost more than they save on small tensors, measured 5-10x on 2 shared vCPUs)
            torch.set_num_threads(1)
        else:
            torch.set_num_threads(max(1, threads))
        self.threads = threads
        try:
            # CPU: a step's gradient tensors (~95 MB at 400k gaussians with SH 3) reuse the last step's memory
            with heap_reuse() if self.backend == "cpu" else nullcontext():
                return self._run()
        except Canceled:
            # keep what was learned: the job can be resumed or viewed from this checkpoint
            if hasattr(self, "params"):
                self.checkpoint()
            raise
        finally:
            torch.set_num_threads(prev_threads)

    def _saved_state(self) -> dict[str, Any] | None:
        """The furthest-trained state on disk: the periodic checkpoint, or the last best evaluation's (good.pt),
        which can be the newer of the two where a job dies between checkpoints."""
        states = [torch.load(p, weights_only=False) for p in (self.out_dir / "model" / n for n in (CKPT, GOOD))
                  if p.exists()]
        return max(states, key=lambda st: st["step"], default=None)

    def _run(self) -> dict[str, Any]:
        cfg, ctx = self.cfg, self.ctx
        saved = self._saved_state() if ctx.resume else None
        if saved is not None:
            self.load(saved)
        else:
            self.fresh()
        with self.timer("load_images"):  # decoded once, before the clock starts (as 3DGS timings do)
            self.views.preload(sorted({self._floor_scale(s) for _, s in cfg.res_schedule} | {self.res_scale(0.0)}
                                      | {self._floor_scale(1.0)}))
            if self._val_trained:  # resumed after the validation views joined training
                self.views.extend(self._val_cams())
        stopped = "budget"
        eval_every = self.max_seconds / max(1, cfg.eval_points)
        next_eval = (math.floor(self.elapsed / eval_every) + 1) * eval_every if self.curve else 0.0
        last_ckpt = time.perf_counter()
        last_progress = 0.0
        reset_fracs = list(cfg.opacity_reset_fracs)
        psnr_now = self.curve[-1]["psnr"] if self.curve else None
        steps_here = 0
        while True:
            f = self.frac()
            if f >= 1.0:
                stopped = "max_steps" if cfg.max_steps and self.step >= cfg.max_steps else \
                    "refined" if self.refine is not None else "budget"
                break
            ctx.check_cancel()
            if cfg.sh_prune_db > 0 and self.sh_pruning is None and f >= cfg.sh_prune_at \
                    and (self.refine is not None or f >= cfg.densify_until_frac) \
                    and self.sh_degree(f) >= self.sh_degree(1.0):
                self.prune_sh()  # every band is on and trained; the rest of the schedule tunes the kept ones
            if self.val_views and self.rejoined is None and f >= cfg.val_rejoin_at and self._rules_done(f):
                self.rejoin_validation(f)
            if self.elapsed >= next_eval and self._at_eval_phase(f):
                psnr_now = self.eval_subset()
                next_eval += eval_every
                if self._diverged(psnr_now):
                    self.back_off("held-out PSNR fell", psnr_now)
                    psnr_now = self.curve[-1]["psnr"] if self.curve else None
                    continue  # the rules read the restored curve from the next evaluation on
                self._keep_good(psnr_now)
                if cfg.growth == "while_improving":
                    self._gate_growth(f)
                if cfg.early_full_res:
                    self._gate_resolution(f)
                if cfg.extend_db > 0:
                    self._gate_time(f)
                if cfg.early_stop and self._plateau(f):
                    stopped = "plateau"
                    break
            t_step = time.perf_counter()
            c_step = time.process_time()
            try:
                self.train_step(f)
            except _NonFinite as e:
                self.back_off(str(e))
                continue
            steps_here += 1
            f_after = self.frac()
            if (cfg.densify_every and self.step >= cfg.densify_from_step and self.step % cfg.densify_every == 0
                    and f_after < cfg.densify_until_frac):
                with self.timer("densify"):
                    self.densify(f_after)
            if reset_fracs and self.resets_done < len(reset_fracs) and f_after >= reset_fracs[self.resets_done]:
                self.reset_opacity()
                self.resets_done += 1
            self.elapsed += time.perf_counter() - t_step
            self.cpu_seconds += time.process_time() - c_step
            now = time.perf_counter()
            if now - last_ckpt >= cfg.checkpoint_seconds:
                self.checkpoint()
                last_ckpt = time.perf_counter()
            if now - last_progress >= 0.5:
                last_progress = now
                ctx.progress(f_after, "training", step=self.step, psnr=psnr_now, n_gaussians=self.n,
                             elapsed=round(self.elapsed, 2))
        self.stopped = stopped
        self.steps_here = steps_here
        (self.out_dir / "model" / GOOD).unlink(missing_ok=True)  # only training returns to it
        if not self.growth["stopped"]:
            self.growth.update(stopped="schedule", n=self.n)
        psnr_now = self.eval_subset() if (not self.curve or self.curve[-1]["step"] != self.step) else psnr_now
        if cfg.sh_prune_db > 0 and self.sh_pruning is None:
            self.prune_sh()
        self.checkpoint()
        return self.finish()

    def _at_eval_phase(self, f: float) -> bool:
        """Whether a due evaluation may run at this step. With eval_before_densify, while the count grows
        it waits for the step before a densification, so every evaluation the growth rule compares sees the
        model the same number of steps after the last one. Right after a split the new gaussians have not
        settled: the evaluation that froze fox's v7a run came at the step of a densification, 0.39 dB under
        the one before it."""
        c = self.cfg
        if not (c.eval_before_densify and c.densify_every) or self.growth["stopped"]:
            return True
        if f >= c.densify_until_frac or self.step + 1 < c.densify_from_step:
            return True
        return (self.step + 1) % c.densify_every == 0

    def _gate_growth(self, f: float) -> None:
        """Freezes the gaussian count where growth stopped paying: over the last grow_window held-out
        evaluations, all at full resolution (a resolution switch moves PSNR for other reasons), the count grew
        and PSNR gained less than grow_min_db per round. A window of two rounds reads through the noise of one
        evaluation (a few held-out views: one round dips, the next recovers) without waiting for two misses in
        a row, which on a noisy scene is a long wait."""
        c = self.cfg
        w = max(1, c.grow_window)
        if self.growth["stopped"] or len(self.curve) < 2:
            return
        cur = self.curve[-1]
        if self.n >= 0.98 * self.budget:
            self.growth.update(stopped="budget", n=self.n, t=cur["t"])
            return
        if f >= c.densify_until_frac:
            self.growth.update(stopped="schedule", n=self.n, t=cur["t"])
            return
        if len(self.curve) < w + 1:
            return
        prev = self.curve[-1 - w]
        if c.judge_res == "train":  # both ends rendered at the resolution both trained at
            same_res = "judge_psnr" in prev and prev.get("judge_scale") == cur.get("judge_scale")
            gain = cur.get("judge_psnr", cur["psnr"]) - prev.get("judge_psnr", prev["psnr"])
        else:
            same_res = self.res_scale(prev["t"] / max(self.max_seconds, 1e-9)) >= 1.0
            gain = cur["psnr"] - prev["psnr"]
        if not (same_res and cur["n_gaussians"] > prev["n_gaussians"]):
            return
        if gain >= c.grow_min_db * w:
            self.growth["misses"] = 0
            return
        if self.budget - self.n <= cur["n_gaussians"] - prev["n_gaussians"]:
            # a freeze would save less than this window grew: the count reaches the ceiling within a window
            # and then trains on to a plateau, so one flat window (a few held-out views, noisy) must not flip
            # the run to compaction and a short refinement (lego on a slow machine froze at 113k of 120k,
            # was compacted to 68k and refined to 411 s: 30.69 dB, where reaching the ceiling gave 31.85)
            self.growth["near_ceiling"] = self.growth.get("near_ceiling", 0) + 1
            return
        # a window that did not pay; the count freezes after grow_patience of them in a row
        self.growth["misses"] = self.growth.get("misses", 0) + 1
        if self.growth["misses"] >= c.grow_patience:
            self.budget = self.n
            self.growth.update(stopped="psnr", n=self.n, t=cur["t"], gain_db=round(gain, 4),
                               grew_from=prev["n_gaussians"], window=w)
            self.compact(cur.get("judge_scale", 1.0) if c.judge_res == "train" else 1.0)
            self._start_refine(f, cur["t"])

    def _gate_resolution(self, f: float) -> None:
        """Switches to full resolution before the schedule does once training below it stops paying at it:
        over the last grow_window evaluations, all made while training at one reduced scale, the
        full-resolution held-out PSNR gained less than res_switch_db a round. A model trained at half
        resolution may sharpen at half resolution and not at full (lego), and then every cheap step is
        wasted; where it gains at full resolution too (fox), the cheap steps go on to the schedule's switch.
        Also (res_gap_db) once the validation views at the resolution trained read res_gap_db over their
        full-resolution PSNR: the scene has detail past that resolution (lego: 3-5 dB; fox: ~0.5)."""
        c = self.cfg
        w = max(1, c.grow_window)
        if self.res_switch is not None or len(self.curve) < w + 1 or self.res_scale(f) >= 1.0:
            return
        cur = self.curve[-1]
        if c.res_gap_db > 0 and f >= c.res_gap_from and "judge_psnr" in cur and self._trained_scale(cur) < 1.0:
            gap = cur["judge_psnr"] - cur["psnr"]
            if gap >= c.res_gap_db:  # detail the reduced resolution cannot show: its steps are spent on it
                self.res_switch = {"t": cur["t"], "step": self.step, "frac": round(f, 4), "rule": "gap",
                                   "gap_db": round(gap, 4), "bar_db": c.res_gap_db,
                                   "from_scale": self._trained_scale(cur)}
                return
        last = self.curve[-(w + 1):]
        scales = {self._trained_scale(x) for x in last}
        if len(scales) > 1:  # a window across a change of training scale says nothing of either
            return
        gain = last[-1]["psnr"] - last[0]["psnr"]
        if gain < c.res_switch_db * w:
            self.res_switch = {"t": last[-1]["t"], "step": self.step, "frac": round(f, 4), "rule": "gain",
                               "gain_db": round(gain, 4), "from_scale": next(iter(scales)), "window": w}

    def _trained_scale(self, point: dict[str, Any]) -> float:
        """The resolution scale being trained at a curve point (recorded where judge_res is "train")."""
        return point.get("judge_scale", self.res_scale(point["t"] / max(self.max_seconds, 1e-9)))

    def _gate_time(self, f: float) -> None:
        """Decides once whether the planned time (seconds_per_view) is enough: at the first window of
        extend_window + 1 held-out evaluations all at full resolution (the output's; a window across the
        switch to it reads the switch), a gain of extend_db or more a round means the model is still being
        made, not polished, and the run
        gets extend_to × its planned time (at most max_seconds), the rest of every schedule (learning rate,
        SH) stretched over it. Lego's window gained 0.30 dB, and its 840 s scored 33.28 dB against 32.67 in the
        planned 600 (paired, session 20); fox's gained 0.05 and it kept its 258 s. The window lies after growth."""
        c = self.cfg
        if self.extension is not None or self.refine is not None or self._val_trained or len(self.curve) < 2:
            return
        if c.seconds_per_view <= 0 or self.max_seconds >= c.max_seconds:
            return  # no estimate to correct, or it is the cap already
        if not (self.growth["stopped"] or f >= c.densify_until_frac):
            return  # while the count grows, a gain says more about the growth than about the time
        w = max(1, c.extend_window)
        if len(self.curve) < w + 1:
            return
        window = self.curve[-1 - w:]
        prev, cur = window[0], window[-1]
        if self.res_scale(f) < 1.0 or not all(self._trained_scale(x) >= 1.0 and x["t"] > 0 for x in window):
            return
        # the window starts once the count is fixed: a window whose end is the last round of growth reads that
        # round's new, unsettled gaussians (lego: -0.03 dB from 267 to 300 s where its count filled the budget at
        # 300, then +1.19 by 337; session 25's same window read +0.37)
        grown = self.growth.get("t") if self.growth["stopped"] else c.densify_until_frac * self.max_seconds
        if prev["t"] < grown:
            return
        gain = (cur["psnr"] - prev["psnr"]) / w  # a round
        ext: dict[str, Any] = {"extended": gain >= c.extend_db, "gain_db": round(gain, 4), "bar_db": c.extend_db,
                               "t": cur["t"], "frac": round(f, 6), "planned": round(self.max_seconds, 3)}
        if w > 1:
            ext["window"] = w
        if ext["extended"]:
            ext["until"] = round(min(c.max_seconds, c.extend_to * self.max_seconds), 3)
            self.max_seconds = ext["until"]
            self.ctx.emit("log", {"message": f"held-out PSNR still rising ({gain:+.2f} dB a window): training "
                                             f"time {ext['planned']:.0f} s -> {ext['until']:.0f} s"})
        self.extension = ext

    def _start_refine(self, f: float, t: float) -> None:
        """Growth stopped paying, so the model has the capacity the scene needs and what is left is polish:
        give it refine_frac of the time growth took (never past the budget) instead of the rest of the
        budget. (A count stopped by the ceiling is still wanting: it trains on to a plateau.)"""
        c = self.cfg
        if c.refine_frac <= 0 or self.refine is not None:
            return
        end = min(self.max_seconds, t * (1.0 + c.refine_frac))
        self.refine = (t, f, end)
        self.growth["refine_until"] = round(end, 3)

    def contributions(self, scale: float) -> torch.Tensor:
        """Each gaussian's summed blending weight (Σ over pixels of α·T) over up to compact_views training
        views at `scale`: the gradient of the image's sum with respect to a flat colour, which enters the
        image linearly (image = Σ weight × colour), so one backward pass per view gives every weight."""
        cams, _ = self.views.level(scale)
        k = min(len(cams), max(1, self.cfg.compact_views))
        picks = [i * len(cams) // k for i in range(k)]
        p = {key: v.detach() for key, v in self.params.items()}
        sh0 = torch.zeros_like(p["sh0"]).requires_grad_(True)  # colour 0.5 everywhere: no clamp is active
        acc = torch.zeros(self.n)
        for i in picks:
            camt = self.camt(cams[i], scale)
            pv = self.poses.moved(i, p, grad=False)[0] if self.poses is not None else p
            img, _ = render({**pv, "sh0": sh0}, camt, self.backend, torch.zeros(3, device=self.dev), 0)
            img[..., 0].sum().backward()
            acc += sh0.grad[:, 0, 0].detach().cpu()
            sh0.grad = None
        return acc

    @torch.no_grad()
    def _keep_rows(self, keep: torch.Tensor) -> None:
        params = {k: self.params[k].detach()[keep].contiguous().requires_grad_(True) for k in PARAM_NAMES}
        self.opt.replace(params, keep, None)
        self.params = params
        self.grad_acc = torch.zeros(self.n)
        self.grad_cnt = torch.zeros(self.n)

    def compact(self, scale: float = 1.0) -> None:
        """Drops the least-contributing gaussians while the held-out subset loses < compact_db (measured at
        `scale`, the resolution the model was judged at, before the refinement that recovers most of it). The
        count is the budget from here on."""
        c = self.cfg
        if c.compact_db <= 0 or not self.eval_cams or not c.compact_keep or self.sh_rows is not None:
            return
        t0 = time.perf_counter()
        with self.timer("compact"):
            n0 = self.n
            order = torch.argsort(self.contributions(scale), descending=True)
            with torch.no_grad():
                base = self.subset_psnr(scale=scale)
                full = dict(self.params)
                chosen, loss = 1.0, 0.0
                for frac in sorted(c.compact_keep):
                    rows = order[: max(1, int(frac * n0))]
                    self.params = {k: v[rows] for k, v in full.items()}
                    drop = base - self.subset_psnr(scale=scale)
                    if drop < c.compact_db:
                        chosen, loss = frac, drop
                        break
                self.params = full
            if chosen < 1.0:
                keep = torch.zeros(n0, dtype=torch.bool)
                keep[order[: max(1, int(chosen * n0))]] = True
                self._keep_rows(keep)
                self.budget = self.n
        # training work (the contribution pass and the choice), so it counts in the training time
        self.elapsed += time.perf_counter() - t0
        self.compaction = {"from": n0, "to": self.n, "kept": chosen, "cost_db": round(loss, 4),
                           "bar_db": c.compact_db, "scale": scale}
        self.growth["n"] = self.n

    @torch.no_grad()
    def prune_sh(self) -> None:
        """Drops the top SH bands while the held-out subset loses less than sh_prune_db against the full
        degree (the loss is measured, not guessed). The SH bands are zero-mean over the sphere, so the kept
        colour is the least-squares view-independent part."""
        deg = self.sh_degree(self.frac())
        if deg == 0 or not self.eval_cams:
            return
        sparse = bool(self.cfg.sh_sparse_shares)
        with self.timer("sh_prune"):
            # the evaluation at this step (the loop's last) already measured the full degree
            last = self.curve[-1] if self.curve else None
            full = last["psnr"] if last and last["step"] == self.step else self.subset_psnr(deg)
            keep, cost = deg, 0.0
            # sparse: all the bands or none (they then cost bytes only where they are kept)
            for d in ([0] if sparse else range(deg - 1, -1, -1)):
                loss = full - self.subset_psnr(d)
                if loss >= self.cfg.sh_prune_db:
                    break
                keep, cost = d, loss
        self.sh_pruning = {"from": deg, "to": keep, "cost_db": round(cost, 4), "bar_db": self.cfg.sh_prune_db}
        if sparse and keep > 0:
            t0 = time.perf_counter()
            with self.timer("sh_prune"):
                self.sh_pruning.update(self._sparsify_sh(full))
            self.elapsed += time.perf_counter() - t0  # training work (a contribution pass), as compaction's
        self.sh_cap = keep  # a band the schedule has not switched on yet stays off: it was not judged
        k = (keep + 1) ** 2 - 1
        if self.params["shN"].shape[1] == k:
            return  # (bands above a kept degree that were never on are dropped too: the exports carry none)
        shN = self.params["shN"].detach()[:, :k].contiguous().requires_grad_(True)
        self.params["shN"] = shN
        self.opt.params = self.params
        self.opt.m["shN"] = self.opt.m["shN"][:, :k].contiguous()
        self.opt.v["shN"] = self.opt.v["shN"][:, :k].contiguous()
        self.sh_cap = keep

    @torch.no_grad()
    def _sparsify_sh(self, full_psnr: float) -> dict[str, Any]:
        """Keeps the SH bands on the fewest gaussians that hold a share of the view-dependent colour's energy,
        the smallest of sh_sparse_shares that loses < sh_prune_db held out; the others become view-independent
        (coefficients and moments zero, gradients zeroed every step). The kept rows are moved first, so the
        exports write the bands for them alone. No share passing: every gaussian keeps its bands."""
        # the weights are a backward pass (prune_sh runs without grad), at half resolution at most: a ranking
        # needs no full-resolution pass, which on fox took 7 s of a 100 s refinement window (24 views)
        with torch.enable_grad():
            weight = self.contributions(self._floor_scale(min(self.res_scale(self.frac()), 0.5)))
        shN = self.params["shN"]
        dense = shN.detach().clone()
        tried: dict[str, float] = {}
        rows = None
        for share in sorted(self.cfg.sh_sparse_shares):
            r = sparse_sh_rows(weight, dense.cpu(), share)
            off = torch.ones(self.n, dtype=torch.bool)
            off[r] = False
            shN[off.to(shN.device)] = 0.0
            loss = full_psnr - self.subset_psnr()
            shN.copy_(dense)
            tried[str(share)] = round(loss, 4)
            if loss < self.cfg.sh_prune_db:
                rows, kept = r, share
                break
        if rows is None:
            return {"mode": "dense", "tried_db": tried}
        rest = torch.ones(self.n, dtype=torch.bool)
        rest[rows] = False
        self._keep_rows(torch.cat([rows, torch.nonzero(rest).squeeze(1)]))
        m = len(rows)
        for t in (self.params["shN"], self.opt.m["shN"], self.opt.v["shN"]):
            t[m:] = 0.0
        self.sh_rows = m
        return {"mode": "sparse", "share": kept, "rows": m, "of": self.n, "tried_db": tried,
                "sparse_cost_db": tried[str(kept)]}

    def _rules_done(self, f: float) -> bool:
        """Whether every rule that reads the validation views has decided: the count no longer grows, the SH
        bands (where the preset prunes them) are pruned and the time check (where there is one) has been made."""
        c = self.cfg
        grown = bool(self.growth["stopped"]) or f >= c.densify_until_frac
        timed = (c.extend_db <= 0 or c.seconds_per_view <= 0 or self.extension is not None
                 or self.refine is not None or self.max_seconds >= c.max_seconds)
        return grown and timed and (c.sh_prune_db <= 0 or self.sh_pruning is not None)

    @property
    def _val_trained(self) -> bool:
        """Whether the validation views have joined training (not where the rejoin was skipped)."""
        return self.rejoined is not None and "skipped" not in self.rejoined

    def _val_cams(self) -> list[Camera]:
        names = set(self.val_views)
        return [c for c in self.scene.val if c.name in names]  # at the input's scale, as scene.train

    def rejoin_validation(self, f: float) -> None:
        """The validation views join the training views for the rest of the schedule (val_rejoin_at). Not
        where poses are refined: the refiner holds one pose per training view from the start."""
        if self.poses is not None:
            self.rejoined = {"skipped": "pose refinement holds the training views' poses"}
            return
        cams = self._val_cams()
        self.views.extend(cams)
        self.perm = []  # the next epoch shuffles all of them
        self.rejoined = {"frac": round(f, 4), "t": round(self.elapsed, 3), "step": self.step, "views": len(cams)}
        self.ctx.emit("log", {"message": f"{len(cams)} validation view(s) join training at step {self.step}"})

    def _plateau(self, f: float) -> bool:
        c = self.cfg
        if self._val_trained:
            return False  # the validation views are trained on now: a plateau there says nothing
        growing = f < c.densify_until_frac and self.growth["stopped"] != "psnr"
        # a refinement window is where the learning rate anneals and the last dB comes (fox: +0.8 dB in
        # balanced's second half); it has its own end, so a flat stretch inside it is no reason to stop
        if growing or self.refine is not None or len(self.curve) < c.plateau_patience + 1:
            return False
        last = self.curve[-(c.plateau_patience + 1):]
        if c.judge_res == "train":  # read at the scale trained, and only across evaluations at one scale
            if len({x.get("judge_scale") for x in last}) > 1:
                return False
            recent = [x.get("judge_psnr", x["psnr"]) for x in last]
        else:
            recent = [x["psnr"] for x in last]
        return max(recent[1:]) - recent[0] < c.plateau_db

    def train_step(self, f: float) -> None:
        cfg, tm = self.cfg, self.timer
        p = self.params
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
            self.opt.lrs.update(self._lrs(f))
        deg = self.sh_degree(f)
        rp, dpose = self.poses.moved(i, p) if self.poses is not None else (p, None)
        tiles = None
        if cfg.tile_keep > 0:
            with tm("tiles"):
                tiles = self._tile_plan(i, scale)
        image, info = render(rp, camt, self.backend, bg, deg, timer=tm,
                             tile_mask=None if tiles is None else tiles > 0)
        with tm("loss"):
            pred = image
            if tiles is not None:
                # tiles not rendered take the target (no loss, no gradient); those sampled among the rest count
                # 1/tile_rest, so that the step's gradient is the full view's in expectation
                wpx = tile_pixels(tiles, cam.width, cam.height)[..., None].to(image)
                pred = torch.where(wpx > 0, image * wpx + (image * (1.0 - wpx)).detach(), gt)
            w = cfg.ssim_weight if f >= cfg.ssim_from_frac else 0.0
            loss = l1_ssim_loss(pred, gt, w, self.backend)
            if cfg.opacity_reg > 0:
                loss = loss + cfg.opacity_reg * torch.sigmoid(p["opacities"]).mean()
            if cfg.scale_reg > 0:
                loss = loss + cfg.scale_reg * torch.exp(p["scales"]).mean()
        if not torch.isfinite(loss):
            raise _NonFinite(f"loss {loss.item()}")
        with tm("backward"):
            loss.backward()
        st = info["stats"]
        tm.add("project_fwd_kernel", st.get("project_s", 0.0))
        tm.add("project_bwd_kernel", st.get("project_bwd_s", 0.0))
        tm.add("bin_sort", st.get("bin_s", 0.0))
        tm.add("raster_fwd_kernel", st.get("raster_s", 0.0))
        tm.add("raster_bwd_kernel", st.get("raster_bwd_s", 0.0))
        with tm("densify_stats"):
            g = grow_stat(info, cam) if f < cfg.densify_until_frac else None
            if g is not None:
                vis = info["visible"].to(g.device)
                # dense masked adds, not boolean indexing (4 gathers/scatters of ~100k rows each step)
                self.grad_acc += torch.where(vis, g, 0.0).cpu()
                self.grad_cnt += vis.cpu()
        with tm("optimizer"):
            if self.sh_rows is not None and p["shN"].grad is not None:
                p["shN"].grad[self.sh_rows:] = 0.0  # view-independent rows stay so
            self.opt.step()
            if dpose is not None:
                self.poses.step(i, dpose.grad, 0.1 ** f)
        if cfg.tile_keep > 0:
            with tm("tiles"):
                self._tile_update(i, scale, cam, image.detach(), gt, tiles)
        self.step += 1
        self.last_loss = float(loss.detach())
        self.view_loss[i] = (self.last_loss, scale)  # each view's latest loss: views the model cannot fit

    def _tile_plan(self, i: int, scale: float) -> torch.Tensor | None:
        """Which tiles of view i this step renders, as weights [tiles_y, tiles_x] (0 = not rendered), or None
        (all of them): the tiles holding tile_keep of the view's error where it was last measured at this
        scale, each of the rest with probability tile_rest (weighted 1/tile_rest)."""
        cfg = self.cfg
        rec = self.tile_err.get(i)
        if rec is None or rec[0] != scale:
            return None
        err = rec[1].reshape(-1)
        total = float(err.sum())
        if not total > 0:
            return None
        val, order = torch.sort(err, descending=True)
        n_top = int(torch.searchsorted(torch.cumsum(val, 0), cfg.tile_keep * total)) + 1
        top = torch.zeros_like(err, dtype=torch.bool)
        top[order[:n_top]] = True
        drawn = torch.rand(err.shape, generator=self.gen) < cfg.tile_rest
        weights = torch.where(top, 1.0, torch.where(drawn, 1.0 / cfg.tile_rest, 0.0))
        st = self.tile_stats
        st["steps"] += 1
        st["tiles"] += err.numel()
        st["rendered"] += int((weights > 0).sum())
        return weights.reshape(rec[1].shape)

    def _tile_summary(self) -> dict[str, Any] | None:
        st, cfg = self.tile_stats, self.cfg
        if cfg.tile_keep <= 0:
            return None
        return {"keep": cfg.tile_keep, "rest": cfg.tile_rest, "steps": st["steps"],
                "rendered_share": round(st["rendered"] / st["tiles"], 4) if st["tiles"] else None}

    @torch.no_grad()
    def _tile_update(self, i: int, scale: float, cam: Camera, image: torch.Tensor, gt: torch.Tensor,
                     tiles: torch.Tensor | None) -> None:
        """Each rendered tile's L1 error (summed over its pixels) as view i's error map at this scale."""
        ty, tx = tile_grid(cam.width, cam.height)
        e = (image - gt).abs().sum(-1).cpu()
        e = torch.nn.functional.pad(e, (0, tx * TILE - cam.width, 0, ty * TILE - cam.height))
        e = e.reshape(ty, TILE, tx, TILE).sum(dim=(1, 3))
        rec = self.tile_err.get(i)
        if tiles is not None and rec is not None and rec[0] == scale:
            e = torch.where(tiles.cpu() > 0, e, rec[1])
        self.tile_err[i] = (scale, e)

    # -- final evaluation and exports
    def finish(self) -> dict[str, Any]:
        cfg, scene, out = self.cfg, self.scene, self.out_dir
        t0 = time.perf_counter()
        test = [c.scaled(self.base) if self.base != 1 else c for c in scene.test]
        final_deg = self.sh_degree(self.frac())
        ev = evaluate_views(lambda c: self.render_np(c, final_deg), scene, out, cameras=test) if test else {
            "psnr": None, "ssim": None, "views": [], "n_views": 0}
        eval_s = time.perf_counter() - t0
        try:
            sizes = gexport.export_all(out, model_arrays(self.params, self.sh_rows), scene)
        except Exception as e:  # pragma: no cover
            raise PipelineError("EXPORT_FAILED", f"export failed: {e}") from e
        train_cams = self.views.cams
        if self.poses is not None:  # the refined poses: for the mesh, and as their own cameras document
            from worker.pipeline import cameras_document

            train_cams = [replace(c, c2w=self.poses.corrected_c2w(i).tolist()) for i, c in enumerate(train_cams)]
            write_json(out / "exports" / "cameras_refined.json",
                       cameras_document(replace(scene, cameras=train_cams + [c for c in scene.cameras
                                                                             if c.split != "train"])))
        mesh_stats = None
        if cfg.export_mesh:
            from worker.gaussians.tsdf import TsdfConfig, export_tsdf_mesh

            self.ctx.progress(1.0, "extracting mesh")
            try:
                mesh_stats = export_tsdf_mesh(
                    self.params, train_cams, np.asarray(scene.to_input), out / "exports",
                    TsdfConfig(resolution=cfg.mesh_resolution, views=cfg.mesh_views), self.backend, final_deg)
            except Exception as e:  # a mesh is a bonus: the splats are the result
                self.ctx.warn(Warning_("EXPORT_FAILED", f"mesh extraction failed: {e!r}", severity="info"))
        prof = dict(self.timer.total)
        steps = max(1, self.steps_here)
        per_step = {k: v / steps * 1000 for k, v in prof.items()
                    if k not in ("compile", "eval", "checkpoint", "load_images")}
        metrics: dict[str, Any] = {
            "method": "gaussians", "preset": cfg.preset, "device": self.backend,
            "psnr": ev["psnr"], "ssim": ev["ssim"], "n_views": ev.get("n_views", 0), "views": ev["views"],
            "train_seconds": round(self.elapsed, 3), "eval_seconds": round(eval_s, 3),
            # CPU seconds of this process over the training steps (all threads): with the wall time it shows
            # how much of the machine the run actually got when other processes share it
            "train_cpu_seconds": round(self.cpu_seconds, 3), "load_average": _loadavg(),
            "steps": self.step, "n_gaussians": self.n, "budget_gaussians": self.budget, "sizing": self.sizing,
            "init": self.init, "val_views": self.val_views, "val_rejoined": self.rejoined,
            "res_switch": self.res_switch, "extension": self.extension, "tile_sampling": self._tile_summary(),
            "growth": self.growth, "compaction": self.compaction, "sh_pruning": self.sh_pruning,
            "lr_backoff": {"returns": self.backoffs, "lr_mult": self.lr_mult} if self.backoffs else None,
            "pose_refine": {"mode": cfg.pose_refine, "refined": self.poses is not None,
                            "reproj_px": self.pose_reproj_px,
                            **(self.poses.summary(self.extent) if self.poses is not None else {})},
            "model_bytes": sizes["splat.ply"], "splat_bytes": sizes["scene.splat"], "spz_bytes": sizes["scene.spz"],
            "peak_rss_bytes": _peak_rss(), "curve": self.curve, "stopped_because": self.stopped,
            "resolution": [test[0].width, test[0].height] if test else None, "background": self.bg_name,
            "sh_degree": final_deg, "threads": self.threads,
            "profile_ms_per_step": {k: round(v, 3) for k, v in sorted(per_step.items())},
            "profile_seconds": {k: round(v, 3) for k, v in sorted(prof.items())},
            "config": cfg.to_dict(),
        }
        if mesh_stats is not None:
            metrics["mesh"] = mesh_stats
        if self.resumed_from is not None:
            metrics["resumed_from_step"] = self.resumed_from
        metrics["view_fit"] = fit = view_fit(self.view_loss, [c.name for c in self.views.cams])
        if fit["outliers"]:
            names = [o["name"] for o in fit["outliers"]]
            self.ctx.warn(Warning_(
                "OUTLIER_VIEWS", f"{len(names)} training image(s) are reproduced far worse than the rest "
                                 f"({', '.join(names[:5])}{', ...' if len(names) > 5 else ''}): they may show "
                                 "something else, or their poses are off.",
                hint="Remove photos that do not show the scene, or check their poses.",
                details={"images": names, "loss": {o["name"]: o["loss"] for o in fit["outliers"]},
                         "median_loss": fit["median_loss"]}))
        if ev["psnr"] is not None and ev["psnr"] < cfg.min_psnr:
            self.ctx.warn(Warning_("LOW_QUALITY", f"held-out PSNR {ev['psnr']:.2f} dB is under the preset's "
                                                  f"floor of {cfg.min_psnr} dB", details={"psnr": ev["psnr"]}))
        write_json(out / "eval" / "metrics.json", metrics)
        self.ctx.progress(1.0, "done", step=self.step, psnr=ev["psnr"], n_gaussians=self.n)
        return metrics


def sparse_sh_rows(weight: torch.Tensor, shN: torch.Tensor, share: float) -> torch.Tensor:
    """The fewest gaussians whose view-dependent energy (blending weight × |SH coefficients|²: the squared
    colour the bands add, summed over the pixels a gaussian covers) reaches `share` of the total, largest
    first. The bands are zero-mean over the sphere, so each one dropped leaves its least-squares flat colour."""
    e = weight.clamp_min(0) * shN.reshape(len(shN), -1).pow(2).sum(1)
    order = torch.argsort(e, descending=True)
    c = torch.cumsum(e[order].double(), 0)
    if len(c) == 0 or c[-1] <= 0:
        return order[:0]
    m = int(torch.searchsorted(c, share * c[-1]).item()) + 1
    return order[: min(m, len(order))]


def grow_stat(info: dict[str, Any], cam: Camera) -> torch.Tensor | None:
    """A step's densification statistic per gaussian: the norm of its screen-space gradient in NDC units (× half
    the view's size), as 3DGS's threshold is. gsplat's means2d carries a leading camera axis ([1, N, 2]): read
    as [N, 2] it gave every gaussian the same value."""
    g = info["stats"].get("means2d_grad")
    if g is None and info["means2d"] is not None:
        g = info["means2d"].grad
    if g is None:
        return None
    g = g.detach().reshape(-1, 2)
    return torch.stack([g[:, 0] * cam.width * 0.5, g[:, 1] * cam.height * 0.5], dim=-1).norm(dim=-1)


def view_fit(view_loss: dict[int, tuple[float, float]], names: list[str], ratio: float = 3.0,
             mads: float = 5.0) -> dict[str, Any]:
    """Training views the model could not fit: each view's latest training loss against the others' (only
    those last trained at the same, final resolution). An outlier is over `ratio` × the median loss and over
    `mads` robust deviations above it. A photo of something else, or one whose pose is off, cannot be fit by
    the gaussians every other view agrees on; a blurred view of the scene is fit nearly as well as the rest."""
    if not view_loss:
        return {"median_loss": None, "views": 0, "outliers": []}
    final = max(sc for _, sc in view_loss.values())
    same = {i: lo for i, (lo, sc) in view_loss.items() if sc == final}
    vals = np.array(list(same.values()))
    med = float(np.median(vals))
    mad = float(np.median(np.abs(vals - med))) * 1.4826
    out = [] if len(vals) < 5 else [  # too few views to say what the rest look like
        {"name": names[i], "loss": round(lo, 5), "ratio": round(lo / max(med, 1e-12), 2)}
        for i, lo in sorted(same.items()) if lo > ratio * med and lo > med + mads * mad]
    return {"median_loss": round(med, 5), "views": len(same), "scale": final, "outliers": out}


def train(scene: Scene, out_dir: Path, preset: str | None = "balanced", options: dict[str, Any] | None = None,
          ctx: StageContext | None = None) -> dict[str, Any]:
    cfg = make_config(preset, options)
    ctx = ctx or StageContext(out_dir=Path(out_dir))
    if (options or {}).get("seed") is None and ctx.seed:
        cfg = replace(cfg, seed=int(ctx.seed))
    try:
        return Trainer(scene, Path(out_dir), cfg, ctx).run()
    except MemoryError as e:
        raise PipelineError("OUT_OF_MEMORY", f"out of host memory while training ({e})",
                            details={"max_gaussians": cfg.max_gaussians or cfg.max_budget}) from e
    except RuntimeError as e:
        msg = str(e)
        if "out of memory" in msg.lower() or "can't allocate memory" in msg.lower():
            raise PipelineError("OUT_OF_MEMORY", f"out of memory while training: {msg[:200]}",
                                details={"max_gaussians": cfg.max_gaussians or cfg.max_budget}) from e
        raise
