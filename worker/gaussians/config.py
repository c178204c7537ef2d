"""Typed configuration, presets (budgets, not iteration counts) and the job options they expose."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any


@dataclass
class GaussiansConfig:
    preset: str = "balanced"
    # budget
    max_seconds: float = 600.0  # wall seconds of training (held-out evaluation and checkpoints not counted)
    max_steps: int = 0  # 0 = no step limit (tests use a small one for determinism)
    # > 0: the time budget sized from the scene, this many seconds per view the model is fit to (validation
    # views too), with max_seconds as its cap: a view is a constraint to fit, and the fewer a scene has, the
    # sooner more training fits them and not the scene (fox, 43 views: quality's 1800 s scored 0.3 dB under
    # balanced's 540 s; lego, 100 views: 1.7 dB over)
    seconds_per_view: float = 0.0
    # > 0 (with seconds_per_view): the views' time is an estimate, so at the first window of two held-out
    # evaluations both at full resolution, a run whose PSNR there still gained >= extend_db gets extend_to ×
    # its planned time (never past max_seconds), the rest of its schedules stretched over it; the plateau rule
    # still stops it. One decision a run (extension in metrics.json)
    extend_db: float = 0.0
    extend_to: float = 1.4
    # rounds (evaluation intervals) the check's window spans, the bar then per round: one evaluation of a few
    # validation views is noisy (fox's one-round windows read -0.23 to +0.22 dB over sessions 20-26; its
    # +0.22 in session 26 extended it to 0.71x balanced's time, where its two-round window read +0.085)
    extend_window: int = 1
    max_gaussians: int = 0  # 0 = from the scene: budget_factor × SfM points, clamped to [min, max]_budget
    budget_factor: float = 10.0
    min_budget: int = 20_000
    max_budget: int = 150_000
    # a scene without SfM points (known poses): budget from the training views' pixels (this many gaussians per
    # pixel of one view at the training resolution, clamped as above); 0 = max_budget
    budget_per_pixel: float = 0.0
    # > 0: the budget from the number of training views instead (this many gaussians a view, clamped as above),
    # with or without SfM points. Views are what constrain a gaussian: the fewer there are, the sooner extra
    # capacity fits the training views and not the scene (fox, 43 views: 394k gaussians scored 0.3 dB under
    # 148k; lego, 100 views: 395k scored 1.7 dB over 147k; sceaux, 9 views: preview's 16k 1.8 dB over
    # balanced's 52k)
    budget_per_view: float = 0.0
    # growth: "schedule" fills the budget on a fixed schedule; "while_improving" checks held-out PSNR at each
    # evaluation at full resolution and freezes the count where a round of growth gained < grow_min_db
    growth: str = "schedule"
    grow_min_db: float = 0.1
    grow_window: int = 1  # evaluations the gain is measured over (grow_min_db per round); 2 reads through noise
    grow_patience: int = 1  # consecutive windows under the bar that freeze the count
    # where the growth rule reads held-out PSNR: "full" (the full-resolution evaluation; a window counts only
    # where training was at full resolution at both ends) | "train" (the held-out views are also rendered at the
    # resolution being trained, and a window counts where both ends trained at the same one): a model trained at
    # half resolution gains little at full resolution while it grows (lego: flat at 25.2-25.3 dB from 57k to
    # 76k), so "full" can only judge growth once the expensive steps have begun
    judge_res: str = "full"
    # True: the schedule's full-resolution step waits until the count stops growing. Growth is then judged and
    # done with cheap steps, and full resolution is paid for only in refinement (fox: 203 s at half resolution
    # and 67 s at full made 3,605 steps and 29.87 dB, where full resolution from 126 s made 2,727 and 29.27)
    full_res_after_growth: bool = False
    # once growth stops paying (growth.stopped psnr), refine for this fraction of the time growth took, the
    # rest of the schedules (learning-rate decay, SSIM, SH bands) compressed into it; 0 = the budget's schedule
    refine_frac: float = 0.0
    # when growth stops paying (growth.stopped psnr), drop the gaussians that contribute least to the training
    # views (their summed blending weight) while the held-out subset loses < compact_db at the resolution being
    # trained, before refinement, which then recovers most of that loss (LightGaussian's prune-then-tune);
    # compact_keep are the fractions tried, smallest first (0 = no compaction)
    compact_db: float = 0.0
    compact_keep: tuple[float, ...] = (0.4, 0.5, 0.6, 0.7, 0.8)
    compact_views: int = 24  # training views the contributions are summed over
    # after training, drop the top SH bands while the held-out subset loses < sh_prune_db (0 = keep them all):
    # view-dependent colour is kept only where the scene shows it
    sh_prune_db: float = 0.0
    # where in the schedule (a refinement window's, else the run's) the bands are pruned, once growth is over:
    # the rest tunes the bands kept (1.0 = after training, nothing tuned)
    sh_prune_at: float = 1.0
    # non-empty: where the pruning keeps the bands, keep them per gaussian, on the fewest gaussians that hold
    # a share of the view-dependent colour's energy (Σ blending weight × |SH coefficients|², over the training
    # views): the shares are tried smallest first, and the first whose held-out loss is under sh_prune_db is
    # kept (none: every gaussian keeps them). The rest are view-independent; splat.ply then carries the bands
    # in an `sh_rest` element for those rows only. Fox: 30 % of the gaussians held 81 % of the energy and 80 %
    # of what the bands were worth on the test views; lego needs more (0.8 cost it 0.33 dB held out)
    sh_sparse_shares: tuple[float, ...] = ()
    # a scene without points (known poses): "triangulate" them from the poses (worker/sfm/triangulate.py) and
    # start there; "random": init_random points inside the cameras' frustums (also the fallback when
    # triangulation finds too few)
    init_points: str = "triangulate"
    init_random: int = 30_000  # random points inside the cameras' frustums when the scene has none
    init_extent: float = 0.7  # random init inside ± init_extent × scene radius
    init_color: str = "gray"  # gray (0.5 ± noise: fog that starts neutral) | random
    init_opacity: float = 0.1
    # model
    sh_degree: int = 3
    sh_up_fracs: tuple[float, ...] = (0.15, 0.3, 0.45)  # budget fraction at which each SH band is switched on
    background: str = "auto"  # auto (the scene's) | white | black
    # resolution: downscale divides the input resolution (2 = half); resolution (>0) caps the longest side;
    # without it, max_side does (3DGS's rule: photos wider than 1600 px train at 1600; a 12 MP upload would
    # otherwise cost ~8x the pixels per step and gain little: its detail is past what the budget can fit)
    downscale: float = 1.0
    resolution: int = 0
    max_side: int = 1600
    res_schedule: tuple[tuple[float, float], ...] = ((0.0, 0.25), (0.08, 0.5), (0.25, 1.0))
    # True: a view rendered at a fraction s of the full resolution dilates each gaussian by 0.3·s² px² instead
    # of 0.3 (backends.CamT.blur), so a gaussian covers the same share of the view at every scale and what is
    # learnt at reduced resolution holds at full resolution. A fixed 0.3 px² at half resolution is 1.2 px² of
    # the full view, so the gaussians shrank to fit it: lego at half resolution read 25.1 dB at full resolution
    # against 33.0 at half after 229 s, and 31.1 against 35.2 with the dilation scaled (session 19)
    scale_blur: bool = True
    # True: full resolution comes early once steps below it stop paying where it counts: over the last
    # grow_window held-out evaluations, all made while training at one reduced scale, the full-resolution
    # PSNR gained < res_switch_db a round (res_switch in metrics.json). Trained at half resolution, fox's
    # full-resolution PSNR climbed with it (26.0 to 28.6 dB), lego's stayed at 25 dB while its half-resolution
    # PSNR climbed from 28.6 to 34.6: lego's cheap steps were wasted, fox's were not (that was the fixed
    # dilation, scale_blur above: with it scaled lego's full-resolution PSNR climbs too). The bar is 0 (the
    # full-resolution PSNR fell over the window): lego's window fell 0.25 dB, fox's gained +0.09 at worst,
    # and a bar of 0.05 a round switched a fox run at that window (29.52 dB against 30.36 and 30.89)
    early_full_res: bool = False
    res_switch_db: float = 0.0
    # > 0 (with early_full_res and judge_res="train"): full resolution also comes early at an evaluation at or
    # after res_gap_from of the schedule where the validation views' PSNR at the resolution trained exceeds
    # their full-resolution PSNR by res_gap_db or more: the views hold detail the reduced resolution cannot
    # show, so its steps sharpen a picture the output never shows. Lego (sharp renders) trained at half
    # resolution read 3.0-5.0 dB over its full-resolution PSNR from its first evaluation there; fox (phone
    # video) 0.42-0.54 (session 24's runs)
    res_gap_db: float = 0.0
    res_gap_from: float = 0.25
    # > 0: a training step renders only part of its view: the 16×16 tiles that held tile_keep of the view's
    # L1 error when it was last rendered at this resolution, and each of the other tiles with probability
    # tile_rest, its loss weighted 1/tile_rest (the step's gradient is then the full view's in expectation).
    # Tiles not rendered cost no gaussian-tile pairs in either pass. A view's first step at a resolution
    # renders all of it (0 = every tile, every step). No preset uses it: on lego `auto` (0.6, 0.25) made 13 %
    # more steps in 888 s and scored 33.93 dB against 34.31 without, its validation views 0.4-1.2 dB under
    # at equal time from the first evaluation on (session 26): a step over part of the view teaches less
    # than its share of the pixels (Adam's second moments see the 4× weights)
    tile_keep: float = 0.0
    tile_rest: float = 0.25
    # camera pose refinement (worker/gaussians/poses.py): a rotation and translation per training view,
    # learned with the scene. "auto" refines known poses (not those our own SfM has just bundle-adjusted, nor a
    # COLMAP model's) when the points triangulated from them reproject worse than pose_refine_px on average:
    # exact poses give 0.60 px (lego) and 0.67 px (fox), lego with 1° of rotation noise 1.74 px. Refining exact
    # poses costs a little (a common drift is removed, each view's own jitter is not) | "on" | "off"
    pose_refine: str = "auto"
    pose_refine_px: float = 1.0
    pose_lr: float = 2e-3  # radians per update of a view (translation: × scene extent), decayed ×0.1 over the budget
    # optimisation
    ssim_weight: float = 0.2
    ssim_from_frac: float = 0.0
    # learning rates: 3DGS's (`auto` doubles them: LR2 below)
    lr_means: float = 1.6e-4  # × scene extent, decays ×0.01 over the budget
    # in a refinement window, from lr_anneal_from (the schedule's fraction) every other learning rate decays
    # geometrically to lr_anneal_to × its own by the window's end (1.0 = constant): the last steps then average
    # over the views instead of fitting the last few seen (view-dependent colour follows them most)
    lr_anneal_from: float = 1.0
    lr_anneal_to: float = 1.0
    # divergence: a held-out PSNR backoff_db under the run's best (since its last opacity reset), or a loss that
    # is not finite, sends the run back to the state saved at its last best evaluation (at most
    # checkpoint_seconds of training old) with every learning rate halved; the time spent is not given back.
    # After backoff_max such returns it fails TRAINING_DIVERGED (0 = no check: a non-finite loss fails at once).
    # Lego `auto` at 3× these rates fell from 25.4 to 17.6 dB between its second and fourth evaluations
    backoff_db: float = 3.0
    backoff_max: int = 3
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacities: float = 5e-2
    lr_sh0: float = 2.5e-3
    lr_shN: float = 2.5e-3 / 20
    # densification (budgeted growth)
    densify_every: int = 100
    densify_from_step: int = 100
    densify_until_frac: float = 0.6
    grad_threshold: float = 2e-4
    prune_opacity: float = 0.005
    percent_dense: float = 0.01
    opacity_reset_fracs: tuple[float, ...] = ()
    opacity_reg: float = 0.0
    scale_reg: float = 0.0
    # evaluation, early stop, checkpoints
    eval_points: int = 12  # held-out PSNR samples over the budget (the PSNR-vs-time curve)
    # while the count grows, a due evaluation waits (at most densify_every steps) for the step before a
    # densification, so the evaluations the growth rule compares are all the same number of steps past one
    eval_before_densify: bool = False
    eval_views: int = 8  # size of the held-out subset used during training
    # where that subset comes from: "test" (test views: fine for a curve that only reports) or "train"
    # (~10 % of the training views, at most eval_views, held out of training: the views the auto rules
    # read are then never the ones the final PSNR is measured on)
    eval_from: str = "test"
    # eval_from="train": where in the schedule the validation views join training (1.0 = never), once every
    # rule that reads them is done (growth over, SH bands pruned), so their pixels are not lost to the model.
    # No preset uses it: paired on fox (session 18), rejoining at 0.8 moved the test PSNR by -0.05 dB, within
    # the 0.16 dB between two identical branches. The curve then reads views being trained on (points marked
    # val_trained) and nothing stops at a plateau any more
    val_rejoin_at: float = 1.0
    early_stop: bool = False
    plateau_db: float = 0.05
    plateau_patience: int = 3
    checkpoint_seconds: float = 60.0
    min_psnr: float = 20.0  # LOW_QUALITY warning below this held-out PSNR
    # mesh: TSDF fusion of depth rendered from the gaussians (worker/gaussians/tsdf.py)
    export_mesh: bool = True
    mesh_resolution: int = 192
    mesh_views: int = 48
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | torch (reference; slow)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# Twice 3DGS's learning rates (tuned for its 30k steps; a CPU budget makes 5-16k). Lego `auto` cut to 300 s
# scored 32.72 dB with 3DGS's, 33.37 with 1.5× them and 33.76 with 2×; 3× diverged in its first minute (held-out
# PSNR 25 -> 18 dB), and so did quality at 2× (23.3 dB at 90 s, 17.0 at 270 s: 400k gaussians grown fast), so
# only `auto`, whose count grows under its PSNR rule to at most 150k, uses them (session 27)
LR2 = {"lr_means": 3.2e-4, "lr_scales": 1e-2, "lr_quats": 2e-3, "lr_opacities": 0.1, "lr_sh0": 5e-3,
       "lr_shN": 5e-3 / 20}

PRESETS: dict[str, GaussiansConfig] = {
    # ~1.5 min: flat-ish colour, L1 only, mostly at quarter and half resolution
    "preview": GaussiansConfig(
        preset="preview", max_seconds=80.0, budget_factor=3.0, min_budget=15_000, max_budget=40_000,
        init_random=6_000, sh_degree=1, sh_up_fracs=(0.4,), res_schedule=((0.0, 0.25), (0.12, 0.5), (0.65, 1.0)),
        densify_every=50, densify_from_step=50, densify_until_frac=0.6, eval_points=6, checkpoint_seconds=30.0,
        ssim_weight=0.0, min_psnr=18.0, mesh_resolution=128, mesh_views=32),
    # ~10 min
    "balanced": GaussiansConfig(
        preset="balanced", max_seconds=540.0, init_random=10_000, res_schedule=((0.0, 0.25), (0.05, 0.5), (0.45, 1.0)),
        densify_every=100, densify_from_step=50, densify_until_frac=0.5, ssim_weight=0.2, ssim_from_frac=0.5),
    "quality": GaussiansConfig(
        preset="quality", max_seconds=1800.0, budget_factor=25.0, min_budget=50_000, max_budget=400_000,
        init_random=20_000, res_schedule=((0.0, 0.25), (0.04, 0.5), (0.15, 1.0)), densify_until_frac=0.5,
        densify_from_step=50, eval_points=20, checkpoint_seconds=120.0, ssim_from_frac=0.3),
    # sized from the scene's views: 1,400 gaussians and 6 s of training a view (fox, 43 views: 60k, 258 s;
    # lego, 100: 140k, 600 s), capped at 888 s (under half of quality's 1800). Balanced's schedule in that
    # time, but at half resolution until 0.7 of it: fox at 60k in 270 s scored 30.90 dB against 30.32 with full
    # resolution from 0.45 (docs/benchmarks/suites/README.md, session 18). Full resolution comes early where
    # two rounds at half resolution lose PSNR at full resolution (no run has since the dilation scaled with the
    # view, session 19), or from 0.25 of the time where the validation views read 2 dB or more over their
    # full-resolution PSNR at half resolution (lego's sharp renders: 3-5 dB; fox: ~0.5, so it keeps its cheap
    # steps). The views' time is checked once, at the first window of three full-resolution evaluations after
    # growth (all after it): 0.17 dB a round or more gained there gets 1.48× the time (≤ 888 s). Lego's windows
    # gained 0.21-0.43 dB in ten runs (sessions 20-23; one ending at its last round of growth read -0.03,
    # session 26) and its extension paid (+0.61 dB, paired, session 20); fox's gained -0.23 to +0.12 in five,
    # and the one a 0.1 bar extended (+0.12, session 23) gained 0.05 dB on its validation
    # views in 81 s more and took 0.63× balanced's time. Growth stops early where two rounds together gain
    # under 0.2 dB on the validation views at the resolution trained, and training stops at a plateau; the SH
    # bands are kept only on the gaussians holding the smallest share of the view-dependent energy (80, 90, 95,
    # 98 or 99 %: at twice 3DGS's learning rates lego's 98 % cost 0.07 dB, and all its bands made 34.5 MB)
    # that loses < 0.05 dB on the validation views, decided at 0.8 of the run so that the rest tunes the bands
    # kept. Once every rule that reads the validation views has decided, they join training (0.85):
    # held out, they took the nearest training view of 14 of lego's 200 test views ~6° further away, and
    # quality (trained on all 100) led auto by 1.5 dB on those against 0.8 on the rest (session 24's runs).
    # No tile sampling (tile_keep): at 0.6 lego made 13 % more steps in its 888 s and lost 0.4 dB on the
    # validation views at 525 s, paired (session 26)
    "auto": GaussiansConfig(
        preset="auto", max_seconds=888.0, seconds_per_view=6.0, extend_db=0.17, extend_to=1.48, extend_window=2,
        budget_per_view=1400.0, min_budget=20_000,
        max_budget=150_000, growth="while_improving", grow_min_db=0.1, grow_window=2, grow_patience=1,
        judge_res="train", eval_before_densify=True, eval_from="train", val_rejoin_at=0.85, early_full_res=True,
        res_gap_db=2.0, res_gap_from=0.25,
        sh_prune_db=0.05, sh_sparse_shares=(0.8, 0.9, 0.95, 0.98, 0.99), sh_prune_at=0.8,
        early_stop=True, plateau_db=0.05, plateau_patience=4, eval_points=16, init_random=10_000,
        res_schedule=((0.0, 0.25), (0.05, 0.5), (0.7, 1.0)), densify_every=100, densify_from_step=50,
        densify_until_frac=0.5, ssim_weight=0.2, ssim_from_frac=0.5, checkpoint_seconds=120.0, **LR2),
}

OPTIONS: list[dict[str, Any]] = [
    {"name": "preset", "type": "choice", "default": "balanced", "choices": list(PRESETS), "min": None,
     "max": None, "help": "Budget: preview (~1.5 min), balanced (~10 min), quality (~30 min), auto (sized from "
                          "the scene's views: 6 s and 1,400 gaussians a view, 1.48× the time where held-out PSNR "
                          "still climbs at full resolution, ≤ 15 min; grows while held-out PSNR improves, stops "
                          "at a plateau)."},
    {"name": "max_seconds", "type": "float", "default": None, "min": 5, "max": 86_400, "choices": None,
     "help": "Training wall-time budget in seconds (overrides the preset's)."},
    {"name": "max_gaussians", "type": "int", "default": None, "min": 1_000, "max": 10_000_000,
     "choices": None, "help": "Cap on the number of gaussians (default: a multiple of the SfM point count)."},
    {"name": "sh_degree", "type": "int", "default": None, "min": 0, "max": 3, "choices": None,
     "help": "Spherical-harmonics degree of the view-dependent colour (0 = flat colour)."},
    {"name": "background", "type": "choice", "default": "auto", "choices": ["auto", "white", "black"],
     "min": None, "max": None, "help": "Background behind the gaussians (auto: the dataset's, e.g. white for "
                                       "NeRF-synthetic)."},
    {"name": "init_points", "type": "choice", "default": "triangulate", "choices": ["triangulate", "random"],
     "min": None, "max": None, "help": "Known poses without points: triangulate points from the poses and start "
                                       "there (triangulate), or start from random points in the views (random)."},
    {"name": "downscale", "type": "float", "default": 1.0, "min": 1.0, "max": 16.0, "choices": None,
     "help": "Train and evaluate at the input resolution divided by this."},
    {"name": "resolution", "type": "int", "default": 0, "min": 0, "max": 8192, "choices": None,
     "help": "Longest image side in pixels for training and evaluation (0 = the input resolution, capped at "
             "1600 px)."},
    {"name": "pose_refine", "type": "choice", "default": "auto", "choices": ["auto", "on", "off"], "min": None,
     "max": None, "help": "Refine each training view's camera pose with the scene (auto: known poses that the "
                          "points triangulated from them show to be off by more than a pixel)."},
    {"name": "checkpoint_seconds", "type": "float", "default": None, "min": 1, "max": 3600, "choices": None,
     "help": "Seconds between checkpoints (a job resumes from the last one after a crash)."},
    {"name": "export_mesh", "type": "bool", "default": True, "min": None, "max": None, "choices": None,
     "help": "Also export exports/mesh.glb and mesh.ply (TSDF fusion of depth rendered from the gaussians)."},
    {"name": "mesh_resolution", "type": "int", "default": None, "min": 32, "max": 1024, "choices": None,
     "help": "Voxels along the longest side of the mesh's TSDF volume."},
    {"name": "seed", "type": "int", "default": 0, "min": 0, "max": 2**31 - 1, "choices": None,
     "help": "Random seed."},
    {"name": "device", "type": "choice", "default": "auto", "choices": ["auto", "cpu", "cuda"], "min": None,
     "max": None, "help": "auto: CUDA (gsplat) when a GPU is visible, else the native CPU rasterizer."},
]


def make_config(preset: str | None = None, options: dict[str, Any] | None = None) -> GaussiansConfig:
    """The preset's config with job options applied (unknown options are ignored; None means default)."""
    opts = dict(options or {})
    name = preset or opts.pop("preset", None) or "balanced"
    opts.pop("preset", None)
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    cfg = PRESETS[name]
    names = {f.name: f for f in fields(GaussiansConfig)}
    updates: dict[str, Any] = {}
    for k, v in opts.items():
        if v is None or k not in names:
            continue
        cur = getattr(cfg, k)
        if isinstance(cur, bool):
            v = v.strip().lower() in ("1", "true", "yes", "on") if isinstance(v, str) else bool(v)
        elif isinstance(cur, int):
            v = int(v)
        elif isinstance(cur, float):
            v = float(v)
        elif isinstance(cur, tuple):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        updates[k] = v
    if "max_seconds" in updates and "seconds_per_view" not in updates:
        updates["seconds_per_view"] = 0.0  # a budget asked for is the budget, not a cap on the preset's sizing
    cfg = replace(cfg, **updates)
    if cfg.sh_degree < 0 or cfg.sh_degree > 3:
        raise ValueError("sh_degree must be 0..3")
    if cfg.growth not in ("schedule", "while_improving"):
        raise ValueError("growth must be schedule or while_improving")
    if cfg.judge_res not in ("full", "train"):
        raise ValueError("judge_res must be full or train")
    if cfg.eval_from not in ("test", "train"):
        raise ValueError("eval_from must be test or train")
    if cfg.pose_refine not in ("auto", "on", "off"):
        raise ValueError("pose_refine must be auto, on or off")
    if cfg.init_points not in ("triangulate", "random"):
        raise ValueError("init_points must be triangulate or random")
    return cfg


__all__ = ["GaussiansConfig", "PRESETS", "OPTIONS", "make_config", "field"]
