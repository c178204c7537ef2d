"""Gaussians training end to end on a tiny lego subset: outputs, exports, exact resume, warnings, failure
codes, sizing, SH pruning, validation views, known poses and cuda dispatch. The rules' decisions on
synthetic curves are in test_rules.py.

Behaviour only, never timings."""

from __future__ import annotations

import json
import math
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.gaussians.test_kernels import _cam, _params
from worker.context import StageContext
from worker.errors import Canceled, PipelineError
from worker.gaussians import OPTIONS, PRESETS, GaussiansConfig, make_config, open_renderer, train
from worker.gaussians import backends as B
from worker.gaussians import export as X
from worker.gaussians.sh_pruning import prune_sh
from worker.gaussians.state import snapshot
from worker.gaussians.trainer import Trainer


@pytest.fixture(scope="module")
def ext():
    from worker.gaussians import _ext

    return _ext.load()


def test_options_and_presets_surface():
    assert set(PRESETS) == {"preview", "balanced", "quality", "auto"}
    assert all(isinstance(c, GaussiansConfig) for c in PRESETS.values())
    assert PRESETS["preview"].budget.max_seconds < PRESETS["balanced"].budget.max_seconds < PRESETS["quality"].budget.max_seconds
    assert PRESETS["auto"].eval.early_stop
    names = {o["name"] for o in OPTIONS}
    assert {"preset", "max_seconds", "max_gaussians", "sh_degree", "background", "downscale", "resolution", "seed",
            "device"} <= names
    for o in OPTIONS:
        assert set(o) == {"name", "type", "default", "min", "max", "choices", "help"}
    cfg = make_config("preview", {"max_seconds": 12, "sh_degree": 0, "unknown": 1})
    assert cfg.budget.max_seconds == 12.0 and cfg.model.sh_degree == 0 and cfg.preset == "preview"
    with pytest.raises(ValueError):
        make_config("nope", {})


def test_photos_train_at_most_1600_px_unless_asked():
    from worker.gaussians.views import base_factor
    from worker.scene import Camera

    eye = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
    photo = Camera("a.jpg", "a.jpg", 2832, 2128, 2400.0, 2400.0, 1416.0, 1064.0, eye)  # a 6 MP upload
    assert base_factor(photo, make_config("balanced")) * photo.width == pytest.approx(1600)
    assert base_factor(photo, make_config("balanced", {"downscale": 4})) == pytest.approx(0.25)  # 708 px: under
    assert base_factor(photo, make_config("balanced", {"resolution": 2000})) * photo.width == pytest.approx(2000)
    small = Camera("b.png", "b.png", 800, 800, 1000.0, 1000.0, 400.0, 400.0, eye)
    assert base_factor(small, make_config("balanced")) == 1.0


# ------------------------------------------------------------------------------------------ training

FAST = {"max_seconds": 1e6, "eval_points": 3, "eval_views": 2, "max_gaussians": 3000, "init_random": 1500,
        "densify_every": 20, "densify_from_step": 20, "checkpoint_seconds": 1e6}



def _tiny_lego(datasets: Path, n_train=10, n_test=3, factor=0.125):
    from worker.scene import Scene, load_transforms

    full = load_transforms(datasets / "nerf_synthetic_lego")
    cams = [c.scaled(factor) for c in full.train[:: len(full.train) // n_train][:n_train]]
    cams += [c.scaled(factor) for c in full.test[:: len(full.test) // n_test][:n_test]]
    return Scene(cameras=cams, to_input=full.to_input, background=full.background, radius=full.radius,
                 source=full.source)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, datasets, ext):
    out = tmp_path_factory.mktemp("gs_train")
    scene = _tiny_lego(datasets)
    events = []
    ctx = StageContext(out_dir=out, threads=2, resume=False, on_event=lambda k, d: events.append((k, d)))
    m = train(scene, out, "preview", {**FAST, "max_steps": 200}, ctx)
    return out, scene, m, events


def test_short_train_improves_and_writes_outputs(trained):
    out, scene, m, events = trained
    assert m["steps"] == 200 and m["stopped_because"] == "max_steps"
    assert m["curve"][-1]["psnr"] > m["curve"][0]["psnr"] + 3
    assert m["psnr"] > 14
    saved = json.loads((out / "eval" / "metrics.json").read_text())
    for k in ("psnr", "ssim", "views", "train_seconds", "peak_rss_bytes", "model_bytes", "n_gaussians", "curve",
              "stopped_because", "preset", "device"):
        assert k in saved, k
    assert saved["device"] == "cpu" and saved["preset"] == "preview"
    assert len(saved["views"]) == len(scene.test)
    assert all({"t", "step", "psnr"} <= set(c) for c in saved["curve"])
    for c in scene.test:
        assert (out / "eval" / "renders" / (Path(c.name).stem + ".png")).exists()
    for f in ("splat.ply", "scene.splat"):  # cameras.json is written by the pipeline for every method
        assert (out / "exports" / f).stat().st_size > 0
    assert (out / "model" / "ckpt.pt").exists()
    assert any(k == "progress" and "n_gaussians" in d["metrics"] for k, d in events)
    assert 0 < m["n_gaussians"] <= FAST["max_gaussians"]
    assert m["sizing"] == {"from": "max_gaussians", "budget": FAST["max_gaussians"]}
    assert m["growth"]["rule"] == "schedule" and m["growth"]["stopped"] == "schedule"
    assert m["profile_ms_per_step"]["raster_bwd_kernel"] > 0
    assert m["view_fit"]["views"] == len(scene.train) and m["view_fit"]["outliers"] == []
    assert not any(k == "warning" and d.get("code") == "OUTLIER_VIEWS" for k, d in events)


def test_an_unrelated_photo_among_the_training_views_is_named_in_a_warning(tmp_path, datasets):
    """A photo of another scene, posed 15° off a real view (as the stability suite mixes one in), cannot be fit
    by the gaussians the other views agree on: the job succeeds and warns OUTLIER_VIEWS with its name."""
    from dataclasses import replace

    import cv2

    lego = _tiny_lego(datasets)
    c0 = lego.train[0]
    other = sorted((datasets / "ngp_fox").rglob("*.jpg"))[0]
    cv2.imwrite(str(tmp_path / "unrelated.png"),
                cv2.resize(cv2.imread(str(other)), (c0.width, c0.height), interpolation=cv2.INTER_AREA))
    m = np.asarray(c0.c2w, np.float64)
    m[:3, :3] = cv2.Rodrigues(np.array([0.0, 1.0, 0.0]) * np.radians(15.0))[0] @ m[:3, :3]
    odd = replace(c0, name="unrelated.png", image_path=str(tmp_path / "unrelated.png"), c2w=m.tolist())
    scene = replace(lego, cameras=[*lego.train, odd, *lego.test])
    warned = []
    ctx = StageContext(out_dir=tmp_path, threads=2,
                       on_event=lambda k, d: warned.append(d) if k == "warning" else None)
    res = train(scene, tmp_path / "run", "preview", {**FAST, "max_steps": 200}, ctx)
    fit = res["view_fit"]
    assert [o["name"] for o in fit["outliers"]] == ["unrelated.png"] and fit["outliers"][0]["ratio"] > 3
    w = [d for d in warned if d.get("code") == "OUTLIER_VIEWS"]
    assert len(w) == 1 and w[0]["details"]["images"] == ["unrelated.png"]
    assert res["psnr"] is not None


def test_exports_parse_in_input_frame(trained):
    out, scene, m, _ = trained
    ck = torch.load(out / "model" / "ckpt.pt", weights_only=False)["params"]
    n = m["n_gaussians"]
    ply = X.read_ply(out / "exports" / "splat.ply")
    k = ck["shN"].shape[1]
    assert list(ply) == X.ply_properties(k)
    assert len(ply["x"]) == n
    assert m["model_bytes"] == (out / "exports" / "splat.ply").stat().st_size
    s = np.cbrt(np.linalg.det(scene.to_input[:3, :3]))
    means_in = ck["means"].numpy() @ scene.to_input[:3, :3].T + scene.to_input[:3, 3]
    xyz = np.stack([ply["x"], ply["y"], ply["z"]], 1)
    assert np.allclose(xyz, means_in, atol=1e-4 * max(1.0, np.abs(means_in).max()))
    assert np.allclose(ply["scale_0"], ck["scales"][:, 0].numpy() + np.log(s), atol=1e-5)
    assert np.allclose(ply["opacity"], ck["opacities"].numpy(), atol=1e-6)
    assert np.allclose(ply["f_dc_1"], ck["sh0"][:, 0, 1].numpy(), atol=1e-6)
    assert np.allclose(ply[f"f_rest_{k}"], ck["shN"][:, 0, 1].numpy(), atol=1e-6)  # channel-major f_rest
    # scene.splat: 32-byte rows sorted by size × opacity
    raw = (out / "exports" / "scene.splat").read_bytes()
    assert len(raw) == 32 * n
    sp = X.read_splat(out / "exports" / "scene.splat")
    imp = np.exp(ply["scale_0"] + ply["scale_1"] + ply["scale_2"]) / (1 + np.exp(-ply["opacity"]))
    # every splat row is one of the ply's gaussians, and rows run from most to least important
    # (compared with a tolerance: near-equal importances may sort either way in float32)
    index = {tuple(r): i for i, r in enumerate(xyz.astype(np.float32).tolist())}
    order = np.array([index[tuple(r)] for r in sp["means"].astype(np.float32).tolist()])
    assert len(set(order.tolist())) == n
    assert np.all(np.diff(imp[order]) <= 1e-5 * imp[order][:-1] + 1e-12)
    assert np.allclose(sp["scales"], np.exp(np.stack([ply[f"scale_{i}"] for i in range(3)], 1))[order], rtol=1e-5)
    assert np.abs(np.linalg.norm(sp["quats"], axis=1) - 1).max() < 0.05
    from worker.pipeline import cameras_document

    cams = cameras_document(scene)["cameras"]
    c0 = next(c for c in cams if c["name"] == scene.cameras[0].name)
    exp = scene.to_input @ np.asarray(scene.cameras[0].c2w)
    assert np.allclose(np.asarray(c0["c2w"])[:3, 3], exp[:3, 3], atol=1e-6)
    # trimesh reads the same vertex count
    import trimesh

    pc = trimesh.load(out / "exports" / "splat.ply", process=False)
    assert len(pc.vertices) == n


def test_tsdf_mesh_lies_on_the_gaussians_in_the_input_frame(trained):
    import trimesh
    from scipy.spatial import cKDTree

    out, scene, m, _ = trained
    assert m["mesh"]["method"] == "tsdf" and m["mesh"]["faces"] > 0, m["mesh"]
    mesh = trimesh.load(out / "exports" / "mesh.glb", force="mesh")
    assert len(mesh.faces) > 0 and (out / "exports" / "mesh.ply").stat().st_size > 0
    ply = X.read_ply(out / "exports" / "splat.ply")
    xyz = np.stack([ply["x"], ply["y"], ply["z"]], 1)[1 / (1 + np.exp(-ply["opacity"])) > 0.5]
    diag = float(np.linalg.norm(xyz.max(0) - xyz.min(0)))
    d = cKDTree(xyz).query(np.asarray(mesh.vertices))[0]
    assert np.median(d) < 0.05 * diag  # the surface is where the opaque gaussians are (same frame)
    assert np.asarray(mesh.visual.vertex_colors).shape[0] == len(mesh.vertices)


def test_spz_export_decodes_to_the_ply_within_quantisation(trained):
    out, scene, m, _ = trained
    ply = X.read_ply(out / "exports" / "splat.ply")
    spz_path = out / "exports" / "scene.spz"
    raw = spz_path.read_bytes()
    assert raw[:2] == b"\x1f\x8b" and m["spz_bytes"] == len(raw) < m["model_bytes"] / 4  # gzip, >4x smaller
    g = X.read_spz(spz_path)
    n = m["n_gaussians"]
    xyz = np.stack([ply["x"], ply["y"], ply["z"]], 1)
    assert g["means"].shape == (n, 3) and np.abs(g["means"] - xyz).max() <= 2.0 ** -11 * max(1, np.abs(xyz).max())
    sc = np.stack([ply[f"scale_{i}"] for i in range(3)], 1)
    inside = (sc > -10) & (sc < 5.9)  # the 8-bit log encoding covers [-10, 5.9]
    assert np.abs(g["scales"] - sc)[inside].max() <= 1 / 32 + 1e-6
    alpha = 1 / (1 + np.exp(-ply["opacity"]))
    assert np.abs(1 / (1 + np.exp(-g["opacities"])) - alpha).max() <= 0.5 / 255 + 1e-4
    q = np.stack([ply[f"rot_{i}"] for i in range(4)], 1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    assert np.abs(np.abs((q * g["quats"]).sum(1)) - 1).max() < 0.02  # same rotation up to sign
    dc = np.stack([ply[f"f_dc_{i}"] for i in range(3)], 1)
    ok = np.abs(dc) < 3.3  # the colour byte holds 0.5 ± 0.15·f_dc
    assert np.abs(g["sh0"][:, 0] - dc)[ok].max() <= 0.5 / (0.15 * 255) + 1e-4
    k = g["shN"].shape[1]
    assert k == (len(ply) - 17) // 3
    if k:
        rest = np.stack([ply[f"f_rest_{i}"] for i in range(3 * k)], 1).reshape(n, 3, k).transpose(0, 2, 1)
        small = np.abs(rest) < 0.9
        assert np.abs(g["shN"] - rest)[small].max() <= 8.5 / 128  # 4-bit buckets of 16/128


def test_renderer_reads_latest_checkpoint(trained):
    out, scene, m, _ = trained
    r = open_renderer(out, "cpu")
    img = r.render(scene.test[0])
    assert img.shape == (scene.test[0].height, scene.test[0].width, 3) and img.dtype == np.float32
    assert 0 <= img.min() and img.max() <= 1
    small = r.render(scene.test[0], 32, 24)
    assert small.shape == (24, 32, 3)
    assert r.n_gaussians == m["n_gaussians"]


class _CancelAfter(StageContext):
    def __init__(self, *a, after: int, **kw):
        super().__init__(*a, **kw)
        self.calls, self.after = 0, after

    def check_cancel(self) -> None:
        self.calls += 1
        if self.calls > self.after:
            raise Canceled()


def test_resume_from_checkpoint_is_exact(tmp_path, datasets, ext):
    scene = _tiny_lego(datasets, n_train=6, n_test=2)
    # the poses resume too, and the views' tile error maps where steps render part of their view
    opts = {**FAST, "max_steps": 60, "eval_points": 2, "pose_refine": "on"}
    ref = tmp_path / "ref"
    train(scene, ref, "preview", opts, StageContext(out_dir=ref, threads=1, resume=False))
    run = tmp_path / "run"
    with pytest.raises(Canceled):
        train(scene, run, "preview", opts, _CancelAfter(out_dir=run, threads=1, resume=True, after=35))
    st = torch.load(run / "model" / "ckpt.pt", weights_only=False)
    assert 0 < st["step"] < 60
    m = train(scene, run, "preview", opts, StageContext(out_dir=run, threads=1, resume=True))
    assert m["resumed_from_step"] == st["step"] and m["steps"] == 60
    a = torch.load(ref / "model" / "ckpt.pt", weights_only=False)["params"]
    b = torch.load(run / "model" / "ckpt.pt", weights_only=False)["params"]
    for k in a:
        assert a[k].shape == b[k].shape and torch.allclose(a[k], b[k], atol=1e-6), k


def test_views_trained_and_judged_below_full_resolution_take_the_scaled_dilation(tmp_path, datasets,
                                                                               monkeypatch):
    """The trainer renders a view at scale s with 0.3·s² px² of dilation (the training steps, the held-out
    views judged at that scale, the contributions), and the full-resolution views with 0.3; scale_blur off
    keeps 3DGS's 0.3 everywhere. (What that buys is in the suites: lego's full-resolution PSNR while training
    at half resolution, 25.1 dB with 0.3, 31.1 with it scaled.)"""
    import worker.gaussians.trainer as T

    scene = _tiny_lego(datasets, n_train=3, n_test=1, factor=0.5)
    assert make_config("balanced").res.scale_blur and make_config("auto").res.scale_blur
    seen = []

    def spy(params, cam, *a, **k):
        seen.append((on, cam.width, cam.blur))
        return B.render(params, cam, *a, **k)

    import worker.gaussians.sh_pruning as S

    monkeypatch.setattr(T, "render", spy)
    monkeypatch.setattr(S, "render", spy)
    for on in (False, True):
        opts = {**FAST, "init_points": "random", "res_schedule": ((0.0, 0.5), (0.5, 1.0)), "scale_blur": on}
        tr = T.Trainer(scene, tmp_path / str(on), make_config("balanced", opts), StageContext(out_dir=tmp_path))
        tr.fresh()
        tr.train_step(0.1)  # half resolution
        tr.train_step(0.6)  # full
        tr.subset_psnr(scale=0.5)
        tr.subset_psnr()
        S.contributions(tr, 0.5)
    full = scene.train[0].width
    half = [b for on, w, b in seen if on and w < full]
    assert half and all(b == pytest.approx(0.075) for b in half)
    assert all(b == pytest.approx(0.3) for on, w, b in seen if not on or w == full)
    assert {w for _, w, _ in seen} == {full, full // 2}


def test_auto_sizes_by_views_the_fixed_presets_by_points(datasets):
    import dataclasses

    from worker.gaussians.sizing import gaussian_budget as _budget

    lego = _tiny_lego(datasets, n_train=4, n_test=1, factor=1.0)  # 400×400 views
    rng = np.random.default_rng(0)
    sparse = dataclasses.replace(lego, points=rng.normal(size=(2000, 3)).astype(np.float32))  # 12k by points
    # auto: the views the model is fit to decide alone, validation views included, points or not
    auto = make_config("auto")
    n, sizing = _budget(sparse, auto)
    assert sizing == {"from": "views", "views": 4, "factor": auto.budget.budget_per_view}
    assert n == max(auto.budget.min_budget, int(auto.budget.budget_per_view * 4))
    n, sizing = _budget(sparse, make_config("auto", {"budget_per_view": 6000}))
    assert sizing["from"] == "views" and n == 24_000
    held = dataclasses.replace(lego, cameras=[dataclasses.replace(c, split="val") if i == 0 else c
                                              for i, c in enumerate(lego.cameras)])
    assert _budget(held, make_config("auto", {"budget_per_view": 6000}))[0] == 24_000
    # and so does its training time, under the cap; a max_seconds asked for is the time budget itself
    nowhere = Path("/nonexistent")  # nothing is written: only the sizing is read
    ctx = StageContext(out_dir=nowhere)
    tr = Trainer(lego, nowhere, make_config("auto", {"init_points": "random"}), ctx)
    assert tr.max_seconds == pytest.approx(auto.budget.seconds_per_view * 4) and tr.sizing["seconds"] == tr.max_seconds
    many = _tiny_lego(datasets, n_train=100, n_test=1)
    assert Trainer(many, nowhere, make_config("auto", {"init_points": "random"}), ctx).max_seconds == \
        min(auto.budget.max_seconds, 100 * auto.budget.seconds_per_view)
    asked = Trainer(lego, nowhere, make_config("auto", {"init_points": "random", "max_seconds": 500}), ctx)
    assert asked.max_seconds == 500 and "seconds" not in asked.sizing
    balanced = make_config("balanced")
    n, sizing = _budget(sparse, balanced)  # no pixel sizing: the points decide
    assert sizing["from"] == "sfm_points" and n == int(balanced.budget.budget_factor * 2000)
    dense = dataclasses.replace(lego, points=rng.normal(size=(30_000, 3)).astype(np.float32))
    n, sizing = _budget(dense, balanced)
    assert sizing["from"] == "sfm_points" and n == balanced.budget.max_budget  # clamped



def test_sh_bands_are_kept_only_where_the_held_out_views_need_them(tmp_path, datasets, ext):

    scene = _tiny_lego(datasets, n_train=3, n_test=2, factor=0.25)
    # band by band (auto's own rule is all or none, then per gaussian: the sparse test below)
    cfg = make_config("auto", {**FAST, "sh_prune_db": 0.1, "sh_up_fracs": (0.0, 0.0, 0.0), "sh_sparse_shares": ()})
    tr = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    tr.fresh()
    with torch.no_grad():
        tr.params["opacities"].fill_(2.0)
        tr.params["shN"].copy_(torch.randn_like(tr.params["shN"]) * 0.5)  # strong view-dependent colour
    # held-out views that show the view dependence: no band can go
    tr.held.gt = [torch.from_numpy(tr.render_np(c, 3)) for c in tr.held.cams]
    prune_sh(tr)
    assert tr.sh_pruning["to"] == 3 and tr.params["shN"].shape[1] == 15 and tr.sh_cap == 3
    # judged where the schedule had one band on, a kept band caps the degree: the bands after it were never
    # judged, so they never switch on (a run once ended at SH 3 with bands 2 and 3 unjudged)
    early = Trainer(scene, tmp_path / "early", make_config("auto", {**FAST, "sh_up_fracs": (0.0, 0.5, 0.5),
                                                                    "sh_sparse_shares": ()}),
                    StageContext(out_dir=tmp_path / "early"))
    early.fresh()
    with torch.no_grad():
        early.params["opacities"].fill_(2.0)
        early.params["shN"].copy_(torch.randn_like(early.params["shN"]) * 0.5)
    early.held.gt = [torch.from_numpy(early.render_np(c, 1)) for c in early.held.cams]  # band 1 is needed
    early.elapsed = 0.1 * early.cfg.budget.max_seconds
    assert early.sh_degree(early.fraction()) == 1
    prune_sh(early)
    assert early.sh_pruning["from"] == 1 and early.sh_pruning["to"] == 1 and early.sh_cap == 1
    assert early.sh_degree(1.0) == 1
    # the unjudged bands' coefficients leave the model (and its exports)
    assert early.params["shN"].shape[1] == 3 and early.opt.m["shN"].shape[1] == 3
    # held-out views with view-independent colour: every band goes, and the exports carry none
    tr.held.gt = [torch.from_numpy(tr.render_np(c, 0)) for c in tr.held.cams]
    prune_sh(tr)
    assert tr.sh_pruning == {"from": 3, "to": 0, "cost_db": tr.sh_pruning["cost_db"], "bar_db": 0.1}
    assert tr.sh_pruning["cost_db"] < 0.1 and tr.params["shN"].shape[1] == 0 and tr.sh_degree(1.0) == 0
    assert tr.opt.m["shN"].shape == tr.params["shN"].shape
    tr.render_np(tr.held.cams[0])  # renders at degree 0 from the truncated model
    # pruned inside a refinement window (sh_prune_at), training goes on with the bands kept, and a resumed run
    # knows they were pruned
    tr.train_step(0.95)
    assert tr.params["shN"].shape[1] == 0 and tr.opt.m["shN"].shape == tr.params["shN"].shape
    st = snapshot(tr)
    assert st["sh_cap"] == 0 and st["sh_pruning"]["to"] == 0


def test_sparse_sh_keeps_the_bands_on_the_gaussians_that_show_view_dependence(tmp_path, datasets, ext):
    from worker.gaussians.model import model_arrays

    scene = _tiny_lego(datasets, n_train=3, n_test=2, factor=0.25)
    cfg = make_config("auto", {**FAST, "sh_prune_db": 0.02, "sh_sparse_shares": (1.0, 0.5),
                               "sh_up_fracs": (0.0, 0.0, 0.0)})
    tr = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    tr.fresh()
    n = tr.n
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        tr.params["opacities"].fill_(2.0)
        tr.params["shN"].zero_()
        tr.params["shN"][: n // 3] = torch.randn(n // 3, 15, 3, generator=g) * 0.5  # a third view-dependent
        marked = tr.params["means"][: n // 3].clone()
    # held-out views that show the view dependence (plus a little noise, so PSNR is finite)
    tr.held.gt = [torch.from_numpy(tr.render_np(c, 3)) + 0.01 * torch.randn(c.height, c.width, 3, generator=g)
                  for c in tr.held.cams]
    dense = X.write_ply(tmp_path / "dense.ply", model_arrays(tr.params))
    prune_sh(tr)
    sp = tr.sh_pruning
    assert sp["mode"] == "sparse" and sp["to"] == 3 and tr.sh_degree(1.0) == 3
    # the smallest share is tried first: half the energy costs the held-out views more than the bar; all of it
    # is (about) the view-dependent third, under the bar
    assert sp["tried_db"]["0.5"] >= 0.02 and sp["share"] == 1.0 and sp["sparse_cost_db"] < 0.02
    m = tr.sh_rows
    assert sp["rows"] == m and 0 < m <= n // 3 and tr.n == n  # only gaussians with bands can need them
    # the rows kept come first and are the view-dependent ones; the rest carry no bands, nor moments
    kept = tr.params["means"][:m]
    assert bool((kept[:, None, :] == marked[None]).all(-1).any(1).all())
    assert float(tr.params["shN"][m:].detach().abs().max()) == 0.0 and float(tr.opt.m["shN"][m:].abs().max()) == 0.0
    # training on keeps them view-independent while the kept bands go on learning
    before = tr.params["shN"][:m].detach().clone()
    tr.train_step(0.95)
    assert float(tr.params["shN"][m:].detach().abs().max()) == 0.0
    assert not torch.equal(tr.params["shN"][:m].detach(), before)
    assert snapshot(tr)["sh_rows"] == m
    tr.step = tr.cfg.growth.densify_every
    tr.after_step(0.1)  # the count is fixed once the rows are ordered
    assert tr.n == n
    # splat.ply carries the bands for those rows alone, and reads back whole
    arrays = model_arrays(tr.params, tr.sh_rows)
    size = X.write_ply(tmp_path / "sparse.ply", arrays)
    assert size < dense
    header = (tmp_path / "sparse.ply").read_bytes()[:4000].split(b"end_header")[0].decode()
    assert f"element sh_rest {m}" in header and "f_rest" not in header.split("element sh_rest")[0]
    back = X.read_ply(tmp_path / "sparse.ply")
    rest = arrays["shN"].transpose(0, 2, 1).reshape(n, 45)
    assert np.array_equal(np.stack([back[f"f_rest_{i}"] for i in range(45)], axis=1), rest)
    # held-out views without view dependence: every band goes, none kept sparse
    tr2 = Trainer(scene, tmp_path / "flat", cfg, StageContext(out_dir=tmp_path / "flat"))
    tr2.fresh()
    with torch.no_grad():
        tr2.params["shN"].copy_(torch.randn_like(tr2.params["shN"]) * 0.01)
    tr2.eval_gt = [torch.from_numpy(tr2.render_np(c, 0)) for c in tr2.held.cams]
    prune_sh(tr2)
    assert tr2.sh_pruning["to"] == 0 and tr2.sh_rows is None and tr2.params["shN"].shape[1] == 0


def test_a_nan_loss_returns_to_the_last_good_state_and_fails_only_when_it_persists(tmp_path, datasets, ext,
                                                                                     monkeypatch):
    from worker.gaussians import trainer as tmod

    scene = _tiny_lego(datasets, n_train=3, n_test=1)
    real = tmod.l1_ssim_loss
    calls = {"n": 0}

    def once(pred, gt, w, backend):  # the 30th step's loss is NaN
        calls["n"] += 1
        out = real(pred, gt, w, backend)
        return out * float("nan") if calls["n"] == 30 else out

    monkeypatch.setattr(tmod, "l1_ssim_loss", once)
    m = tmod.train(scene, tmp_path / "once", "preview", {**FAST, "max_steps": 60},
                   StageContext(out_dir=tmp_path / "once"))
    (ret,) = m["lr_backoff"]["returns"]
    assert "nan" in ret["why"] and ret["step"] == 29 and ret["to_step"] == 0  # good.pt: the first evaluation's
    assert m["lr_backoff"]["lr_mult"] == 0.5 and m["steps"] == 60 and m["stopped_because"] == "max_steps"
    assert np.isfinite(m["psnr"]) and m["psnr"] > m["curve"][0]["psnr"]
    assert not (tmp_path / "once" / "model" / "good.pt").exists()  # training is over: nothing returns to it
    # a loss that stays NaN: backoff_max returns, then a failure with a code and what was tried
    monkeypatch.setattr(tmod, "l1_ssim_loss", lambda pred, gt, w, backend: real(pred, gt, w, backend) * float("nan"))
    with pytest.raises(PipelineError) as e:
        tmod.train(scene, tmp_path / "always", "preview", {**FAST, "max_steps": 60},
                   StageContext(out_dir=tmp_path / "always"))
    assert e.value.code == "TRAINING_DIVERGED"
    assert [r["lr_mult"] for r in e.value.details["backoffs"][:3]] == [0.5, 0.25, 0.125]


def test_all_pruned_raises_model_collapsed(tmp_path, datasets, ext):

    scene = _tiny_lego(datasets, n_train=3, n_test=1)
    tr = Trainer(scene, tmp_path, make_config("preview", FAST), StageContext(out_dir=tmp_path))
    tr.fresh()
    with torch.no_grad():
        tr.params["opacities"][:] = -20.0
    with pytest.raises(PipelineError) as e:
        tr.strategy.densify(tr.params, tr.opt, tr.budget, 0.1, tr.step, tr.extent, tr.gen)
    assert e.value.code == "MODEL_COLLAPSED"


# ------------------------------------------------------------------------------------------ cuda dispatch

def test_cuda_backend_dispatch(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert B.pick_backend("auto") == "cuda"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert B.pick_backend("auto") == "cpu"
    assert B.pick_backend("torch") == "torch"

    calls = {}

    def rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kw):
        calls.update(n=means.shape[0], sh=colors.shape, K=Ks, w=width, h=height, **kw)
        return (torch.zeros(1, height, width, 3), torch.zeros(1, height, width, 1),
                {"means2d": torch.zeros(1, means.shape[0], 2), "radii": torch.ones(1, means.shape[0])})

    monkeypatch.setitem(sys.modules, "gsplat", types.SimpleNamespace(rasterization=rasterization))
    cam = _cam(20, 10)
    img, info = B.render(_params(5), cam, "cuda", torch.ones(3), 3)
    assert img.shape == (10, 20, 3) and calls["n"] == 5 and calls["sh_degree"] == 3
    assert calls["sh"] == (5, 16, 3) and calls["w"] == 20 and float(calls["K"][0, 0, 0]) == 40.0
    assert calls["eps2d"] == B.BLUR
    assert info["visible"].shape == (5,)
    # densification reads each gaussian's own gradient through gsplat's camera axis
    from worker.gaussians.strategy import grow_stat

    info["means2d"].grad = torch.tensor([[[1.0, 0.0], [0.0, 2.0], [0.0, 0.0], [3.0, 4.0], [0.5, 0.0]]])
    stat = grow_stat(info, types.SimpleNamespace(width=20, height=10))
    assert stat.tolist() == pytest.approx([10.0, 10.0, 0.0, math.hypot(30.0, 20.0), 5.0])

    monkeypatch.setitem(sys.modules, "gsplat", None)  # import gsplat -> ImportError
    with pytest.raises(RuntimeError, match="gsplat"):
        B.render(_params(5), cam, "cuda", torch.ones(3), 0)


def test_known_poses_start_from_triangulated_points(tmp_path, datasets):
    """Known poses, no SfM points: the gaussians start on points triangulated from the training views (the
    budget still comes from pixels); init_points="random" keeps the frustum fog."""

    scene = _tiny_lego(datasets, n_train=20, n_test=1)
    tr = Trainer(scene, tmp_path / "tri", make_config("balanced"), StageContext(out_dir=tmp_path, threads=2))
    assert tr.init["from"] == "triangulated" and tr.init["points"] >= 300
    assert tr.sizing["from"] != "sfm_points"
    tr.fresh()
    assert tr.n == tr.init["points"]
    means = tr.params["means"].detach().numpy()
    assert np.allclose(means, tr.init_points[0])  # the gaussians sit on the triangulated points
    assert np.abs(means).max() < scene.radius
    rnd = Trainer(scene, tmp_path / "rnd", make_config("balanced", {"init_points": "random", "init_random": 800}),
                  StageContext(out_dir=tmp_path, threads=2))
    assert rnd.init == {"from": "random", "points": 800}
    assert not (tmp_path / "rnd" / "points").exists()


def test_known_poses_are_refined_where_their_triangulated_points_show_them_off(tmp_path, datasets):
    """pose_refine="auto": exact poses triangulate to well under a pixel and are left alone; the same views
    with 2° of rotation noise reproject worse, and their poses are refined with the scene. The held-out
    views keep their poses."""
    from dataclasses import replace

    import cv2


    exact = _tiny_lego(datasets, n_train=20, n_test=1, factor=0.25)
    rng = np.random.default_rng(3)

    def rotated(c):  # 2° about a random axis through the camera's centre
        m = np.asarray(c.c2w, np.float64)
        axis = rng.normal(size=3)
        m[:3, :3] = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(2.0))[0] @ m[:3, :3]
        return replace(c, c2w=m.tolist())

    noisy = replace(exact, cameras=[rotated(c) if c.split == "train" else c for c in exact.cameras])
    ctx = StageContext(out_dir=tmp_path, threads=2)
    a = Trainer(exact, tmp_path / "exact", make_config("preview"), ctx)
    b = Trainer(noisy, tmp_path / "noisy", make_config("preview"), ctx)
    assert a.pose_reproj_px < 1.0 < b.pose_reproj_px  # b's too few to start from: still evidence
    assert not a.refine_poses and b.refine_poses
    assert Trainer(exact, tmp_path / "on", make_config("preview", {"pose_refine": "on"}), ctx).refine_poses
    m = train(noisy, tmp_path / "run", "preview", {**FAST, "max_steps": 40, "eval_points": 1}, ctx)
    pr = m["pose_refine"]
    assert pr["refined"] and pr["views"] == len(noisy.train) and 0 < pr["mean_deg"] < 5
    assert m["pose_refine"]["reproj_px"] > 1.0  # its own triangulation (multi-threaded matching varies a little)
    doc = json.loads((tmp_path / "run" / "exports" / "cameras_refined.json").read_text())
    assert [c["name"] for c in doc["cameras"] if c["split"] == "train"] == [c.name for c in noisy.train]


def test_auto_reads_validation_views_held_out_of_training_not_the_test_views(tmp_path, datasets):
    from worker.scene import hold_out_validation

    scene = _tiny_lego(datasets, n_train=40, n_test=3)
    cfg = make_config("auto", {"init_points": "random", "init_random": 500})
    held, names = hold_out_validation(scene, cfg.eval.eval_views)
    assert len(names) == 4  # 10 % of 40
    assert {c.name for c in held.val} == set(names)
    assert not set(names) & {c.name for c in held.train} and len(held.train) == 36
    assert [c.name for c in held.test] == [c.name for c in scene.test]
    assert all(c.split != "val" for c in scene.cameras)  # the caller's scene is not touched
    few = _tiny_lego(datasets, n_train=9, n_test=2)  # a 9-view capture gives one view, not a third of them
    assert len(hold_out_validation(few, cfg.eval.eval_views)[1]) == 1
    assert hold_out_validation(_tiny_lego(datasets, n_train=5, n_test=1), cfg.eval.eval_views)[1] == []
    tr = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    assert {c.name for c in tr.held.cams} == set(names) and tr.val_views == names
    assert not set(names) & {c.name for c in tr.views.cams}
    fixed = Trainer(scene, tmp_path / "b", make_config("balanced", {"init_points": "random"}),
                    StageContext(out_dir=tmp_path))
    assert fixed.val_views == [] and {c.name for c in fixed.held.cams} <= {c.name for c in scene.test}


def test_validation_views_join_training_once_the_rules_that_read_them_are_done(tmp_path, datasets, ext):
    scene = _tiny_lego(datasets, n_train=10, n_test=2)
    opts = {**FAST, "max_steps": 60, "eval_points": 6, "eval_from": "train", "val_rejoin_at": 0.5,
            "densify_until_frac": 0.3, "init_points": "random"}
    ref = tmp_path / "ref"
    m = train(scene, ref, "balanced", opts, StageContext(out_dir=ref, threads=1, resume=False))
    rj = m["val_rejoined"]
    assert m["val_views"] and rj["views"] == len(m["val_views"]) and rj["step"] == 30
    # every view, the rejoined one too, was trained on (each view's loss is kept by its index)
    assert m["view_fit"]["views"] == 10
    assert m["curve"][-1]["step"] == 60 and m["curve"][-1]["val_trained"]  # the last point is after the join
    assert all(p.get("val_trained") for p in m["curve"] if p["step"] > 30)
    assert not any(p.get("val_trained") for p in m["curve"] if p["step"] < 30)
    # never before the rules are done: a growth that runs to 0.8 of the schedule holds the views until then
    late = train(scene, tmp_path / "late", "balanced", {**opts, "densify_until_frac": 0.8},
                 StageContext(out_dir=tmp_path / "late", threads=1, resume=False))
    assert late["val_rejoined"]["step"] == 48
    # a run resumed after the views joined trains on all of them again, exactly as the uninterrupted one
    run = tmp_path / "run"
    with pytest.raises(Canceled):
        train(scene, run, "balanced", opts, _CancelAfter(out_dir=run, threads=1, resume=True, after=45))
    assert torch.load(run / "model" / "ckpt.pt", weights_only=False)["rejoined"]["step"] == 30
    again = train(scene, run, "balanced", opts, StageContext(out_dir=run, threads=1, resume=True))
    assert again["resumed_from_step"] == 45
    assert {k: v for k, v in again["val_rejoined"].items() if k != "t"} == {k: v for k, v in rj.items() if k != "t"}
    a = torch.load(ref / "model" / "ckpt.pt", weights_only=False)["params"]
    b = torch.load(run / "model" / "ckpt.pt", weights_only=False)["params"]
    for k in a:
        assert a[k].shape == b[k].shape and torch.allclose(a[k], b[k], atol=1e-6), k


def test_textureless_views_fall_back_to_random_points(tmp_path, datasets):
    """Flat grey views give SIFT nothing to triangulate: training still starts, from random points, and
    says why."""
    import dataclasses

    from PIL import Image


    scene = _tiny_lego(datasets, n_train=8, n_test=1)
    cams = []
    for i, c in enumerate(scene.cameras):
        p = tmp_path / f"grey_{i}.png"
        Image.new("RGB", (c.width, c.height), (128, 128, 128)).save(p)
        cams.append(dataclasses.replace(c, image_path=str(p)))
    scene = dataclasses.replace(scene, cameras=cams, background=None)
    tr = Trainer(scene, tmp_path / "run", make_config("balanced", {"init_random": 700, "background_model": "off"}),
                 StageContext(out_dir=tmp_path, threads=1))
    assert tr.init["from"] == "random" and tr.init["points"] == 700
    assert "points triangulated" in tr.init["triangulation"]["reason"]
    tr.fresh()
    assert tr.n == 700
