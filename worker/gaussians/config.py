"""The gaussians method's configuration: nested dataclasses by concern, presets as small diffs of `balanced`,
and the job options derived from the fields' metadata (worker/options.py).

Budgets are wall seconds and gaussian counts, never iteration counts: a CPU makes 5-16k steps where 3DGS's
schedule assumes 30k. The reasons behind the presets' values are in docs/decisions.md."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from worker import options as opt
from worker.options import option


@dataclass(frozen=True)
class BudgetConfig:
    """How long training runs and how many gaussians it may grow."""

    max_seconds: float = option(540.0, "Training wall-time budget in seconds (overrides the preset's).",
                                min=5, max=86_400)
    max_steps: int = option(0, "Stop after this many steps (0: no step limit).", min=0, max=10_000_000,
                            offered=False)
    # > 0: the time budget is this many seconds per view the model is fit to, capped at max_seconds
    seconds_per_view: float = 0.0
    max_gaussians: int = option(0, "Cap on the number of gaussians (0: sized from the scene).",
                                min=0, max=10_000_000)
    budget_factor: float = 10.0  # gaussians per SfM point
    budget_per_view: float = 0.0  # > 0: gaussians per view instead of per SfM point
    min_budget: int = 20_000
    max_budget: int = 150_000
    checkpoint_seconds: float = option(60.0, "Seconds between checkpoints (a job resumes from the last one "
                                             "after a crash).", min=1, max=3600)


@dataclass(frozen=True)
class InitConfig:
    """Where the gaussians start."""

    init_points: Literal["triangulate", "random"] = option(
        "triangulate", "Known poses without points: triangulate points from the poses and start there "
                       "(triangulate), or start from random points in the views (random).")
    init_random: int = option(10_000, "Random points in the cameras' frustums where a scene has none.",
                              min=100, max=10_000_000, offered=False)
    init_extent: float = 0.7  # random points inside ± init_extent × the scene radius
    init_opacity: float = 0.1


@dataclass(frozen=True)
class ModelConfig:
    """What one gaussian carries, and how its view-dependent colour is pruned."""

    sh_degree: int = option(3, "Spherical-harmonics degree of the view-dependent colour (0 = flat colour).",
                            min=0, max=3)
    sh_up_fracs: tuple[float, ...] = (0.15, 0.3, 0.45)  # schedule fraction at which each SH band switches on
    background: Literal["auto", "white", "black", "random"] = option(
        "auto", "Background behind the gaussians (auto: the dataset's, e.g. white for NeRF-synthetic; random: a "
                "new colour each step behind images with alpha, so what lies outside the object must be empty).")
    # after training (or at sh_prune_at), drop the top SH bands while the held-out subset loses < sh_prune_db
    sh_prune_db: float = 0.0
    sh_prune_at: float = 1.0
    # non-empty: keep the bands only on the fewest gaussians holding a share of the view-dependent energy, the
    # smallest share whose held-out loss is under sh_prune_db (splat.ply then carries them in `sh_rest`)
    sh_sparse_shares: tuple[float, ...] = ()
    contribution_views: int = 24  # training views a gaussian's blending weight is summed over


@dataclass(frozen=True)
class ImagesConfig:
    """What the photos are taken to show: masks, per-image appearance, a far background, and the gaussians
    that no view can vouch for."""

    masks: Literal["auto", "loss", "off"] = option(
        "auto", "Masks (a masks/ folder uploaded with the images): pixels outside a view's mask do not count in "
                "the loss (auto and loss: where views have masks).")
    prune_masked: bool = option(False, "Drop gaussians that project only into masked-out pixels (needs masks).")
    appearance: Literal["auto", "affine", "off"] = option(
        "auto", "Learn a colour transform per training photo (exposure, white balance), pulled towards "
                "identity and used in training only (auto: for photos, not synthetic renders).")
    appearance_lr: float = 2e-3
    appearance_reg: float = 1e-2  # × the squared distance of a view's transform from identity, in the loss
    background_model: Literal["auto", "sphere", "off"] = option(
        "auto", "A far background of its own: gaussians on a sphere beyond the cameras, coloured from the photos "
                "(auto: for photos without masks), so the sky and far walls are not floaters near the cameras.")
    background_points: int = 8_000  # gaussians on the background sphere (at most a fifth of the budget)
    background_radius: float = 4.0  # × the farthest camera's distance from the scene's centre
    prune_near: Literal["auto", "on", "off"] = option(
        "auto", "Drop gaussians closer to most views that see them than those views' near planes (half the "
                "nearest points' depth): floaters in front of the cameras (auto: for photos).")


@dataclass(frozen=True)
class ResolutionConfig:
    """The resolution trained at: a cap, a schedule of reduced scales, and the rule that ends it early."""

    downscale: float = option(1.0, "Train and evaluate at the input resolution divided by this.", min=1.0,
                              max=16.0)
    resolution: int = option(0, "Longest image side in pixels for training and evaluation (0 = the input "
                                "resolution, capped at 1600 px).", min=0, max=8192)
    max_side: int = 1600  # 3DGS's cap on the longest side where `resolution` is not set
    res_schedule: tuple[tuple[float, float], ...] = ((0.0, 0.25), (0.05, 0.5), (0.45, 1.0))  # (fraction, scale)
    # a view at scale s dilates each gaussian by 0.3·s² px² (not 0.3): what is learnt at a reduced scale holds
    scale_blur: bool = True
    # full resolution comes early where training below it stops paying at it (rules.ResolutionGate)
    early_full_res: bool = False
    res_switch_db: float = 0.0
    res_gap_db: float = 0.0
    res_gap_from: float = 0.25


@dataclass(frozen=True)
class OptimConfig:
    """Loss, learning rates and camera-pose refinement."""

    ssim_weight: float = 0.2
    ssim_from_frac: float = 0.5
    lr_means: float = 1.6e-4  # × scene extent, decays ×0.01 over the budget
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacities: float = 5e-2
    lr_sh0: float = 2.5e-3
    lr_shN: float = 2.5e-3 / 20
    pose_refine: Literal["auto", "on", "off"] = option(
        "auto", "Refine each training view's camera pose with the scene (auto: known poses that the points "
                "triangulated from them show to be off by more than a pixel).")
    pose_refine_px: float = 1.0  # auto: refine where triangulated points reproject worse than this
    pose_lr: float = 2e-3  # radians per update (translation: × scene extent), decayed ×0.1 over the budget


@dataclass(frozen=True)
class GrowthConfig:
    """Budgeted densification, and the rule that freezes the count when growth stops paying."""

    densify_every: int = 100
    densify_from_step: int = 50
    densify_until_frac: float = 0.5
    grad_threshold: float = 2e-4
    prune_opacity: float = 0.005
    percent_dense: float = 0.01
    growth: Literal["schedule", "while_improving"] = "schedule"
    grow_min_db: float = 0.1  # while_improving: the gain a round of growth must make
    grow_window: int = 1  # evaluations the gain is measured over
    grow_patience: int = 1  # windows under the bar in a row that freeze the count
    judge_res: Literal["full", "train"] = "full"  # the resolution held-out PSNR is read at by the rules


@dataclass(frozen=True)
class EvalConfig:
    """Held-out evaluation during training and the rules that read it (stop, back off, extend, rejoin)."""

    eval_points: int = 12  # evaluations over the budget (the PSNR-vs-time curve)
    eval_views: int = 8  # size of the held-out subset
    eval_from: Literal["test", "train"] = "test"  # train: validation views held out of the training views
    eval_before_densify: bool = False  # while growing, an evaluation waits for the step before a densification
    val_rejoin_at: float = 1.0  # eval_from="train": fraction at which validation views join training
    early_stop: bool = False
    plateau_db: float = 0.05
    plateau_patience: int = 3
    # > 0 (with seconds_per_view): at the first window after growth, a gain of extend_db a round or more
    # gets extend_to × the planned time (never past max_seconds)
    extend_db: float = 0.0
    extend_to: float = 1.4
    extend_window: int = 1
    # a held-out PSNR backoff_db under the best, or a non-finite loss, returns to the last best state with
    # halved learning rates; TRAINING_DIVERGED after backoff_max returns (0: no check)
    backoff_db: float = 3.0
    backoff_max: int = 3
    min_psnr: float = 20.0  # LOW_QUALITY warning below this held-out PSNR


@dataclass(frozen=True)
class ExportConfig:
    """What is written after training besides the splats."""

    export_mesh: bool = option(True, "Also export exports/mesh.glb and mesh.ply (TSDF fusion of depth "
                                     "rendered from the gaussians).")
    mesh_resolution: int = option(192, "Voxels along the longest side of the mesh's TSDF volume.", min=32,
                                  max=1024)
    mesh_views: int = 48


@dataclass(frozen=True)
class GaussiansConfig:
    preset: Literal["preview", "balanced", "quality", "auto"] = option(
        "balanced", "Budget: preview (~1.5 min), balanced (~10 min), quality (~30 min), auto (sized from the "
                    "scene's views; grows while held-out PSNR improves, stops at a plateau).")
    budget: BudgetConfig = field(default_factory=BudgetConfig)
    init: InitConfig = field(default_factory=InitConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    images: ImagesConfig = field(default_factory=ImagesConfig)
    res: ResolutionConfig = field(default_factory=ResolutionConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    growth: GrowthConfig = field(default_factory=GrowthConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    seed: int = option(0, "Random seed.", min=0, max=2**31 - 1)
    device: Literal["auto", "cpu", "cuda", "torch"] = option(
        "auto", "auto: CUDA (gsplat) when a GPU is visible, else the native CPU rasterizer.",
        choices=["auto", "cpu", "cuda"])

    def to_dict(self) -> dict[str, Any]:
        """Leaf name → value (metrics.json, the benchmarks' run identity)."""
        return opt.flat(self)


BALANCED = GaussiansConfig()

# Twice 3DGS's learning rates: tuned for its 30k steps, where a CPU budget makes 5-16k (docs/decisions.md)
LR2 = {"lr_means": 3.2e-4, "lr_scales": 1e-2, "lr_quats": 2e-3, "lr_opacities": 0.1, "lr_sh0": 5e-3,
       "lr_shN": 5e-3 / 20}

PRESETS: dict[str, GaussiansConfig] = {
    # ~1.5 min: flat-ish colour, L1 only, mostly at quarter and half resolution
    "preview": opt.with_changes(
        BALANCED, preset="preview", max_seconds=80.0, budget_factor=3.0, min_budget=15_000, max_budget=40_000,
        init_random=6_000, sh_degree=1, sh_up_fracs=(0.4,), res_schedule=((0.0, 0.25), (0.12, 0.5), (0.65, 1.0)),
        densify_every=50, densify_until_frac=0.6, eval_points=6, checkpoint_seconds=30.0, ssim_weight=0.0,
        ssim_from_frac=0.0, min_psnr=18.0, mesh_resolution=128, mesh_views=32),
    "balanced": BALANCED,
    "quality": opt.with_changes(
        BALANCED, preset="quality", max_seconds=1800.0, budget_factor=25.0, min_budget=50_000, max_budget=400_000,
        init_random=20_000, res_schedule=((0.0, 0.25), (0.04, 0.5), (0.15, 1.0)), eval_points=20,
        checkpoint_seconds=120.0, ssim_from_frac=0.3),
    # sized from the scene's views (6 s and 1,400 gaussians a view, ≤ 888 s), grows while held-out PSNR
    # improves, full resolution early where reduced scales stop paying, more time once where PSNR still climbs,
    # sparse SH, validation views rejoin training once every rule that reads them has decided
    "auto": opt.with_changes(
        BALANCED, preset="auto", max_seconds=888.0, seconds_per_view=6.0, extend_db=0.17, extend_to=1.48,
        extend_window=2, budget_per_view=1400.0, growth="while_improving", grow_window=2, judge_res="train",
        eval_before_densify=True, eval_from="train", val_rejoin_at=0.85, early_full_res=True, res_gap_db=2.0,
        sh_prune_db=0.05, sh_sparse_shares=(0.8, 0.9, 0.95, 0.98, 0.99), sh_prune_at=0.8, early_stop=True,
        plateau_patience=4, eval_points=16, res_schedule=((0.0, 0.25), (0.05, 0.5), (0.7, 1.0)),
        checkpoint_seconds=120.0, **LR2),
}

OPTIONS: list[dict[str, Any]] = opt.describe(BALANCED)


def make_config(preset: str | None = None, options: dict[str, Any] | None = None) -> GaussiansConfig:
    """The preset's config with job options applied (unknown options are ignored; None means default)."""
    opts = dict(options or {})
    name = preset or opts.pop("preset", None) or "balanced"
    opts.pop("preset", None)
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    # ranges bound what jobs may ask for (the server checks them); tests and benchmarks may go past them
    cfg = opt.apply(PRESETS[name], opts, ranges=False)
    if opts.get("max_seconds") is not None and opts.get("seconds_per_view") is None:
        # a budget asked for is the budget, not a cap on the preset's sizing
        cfg = opt.with_changes(cfg, seconds_per_view=0.0)
    return cfg


__all__ = ["GaussiansConfig", "PRESETS", "OPTIONS", "make_config"]
