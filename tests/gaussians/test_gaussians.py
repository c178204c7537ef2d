"""Gaussian splatting: native CPU backend vs the pure-torch reference (images and gradients), a short train on
a tiny lego subset, the exports' byte layouts, exact resume, failure codes, and cuda dispatch.

Behaviour only, never timings. The native extension is compiled once and cached (~/.cache/photofield)."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from worker.context import StageContext
from worker.errors import Canceled, PipelineError
from worker.gaussians import OPTIONS, PRESETS, GaussiansConfig, make_config, open_renderer, train
from worker.gaussians import backends as B
from worker.gaussians import export as X

RTOL = 1e-4


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / (b.abs().max() + 1e-12))


def _cam(W=45, H=37, ang=0.3) -> B.CamT:
    vm = np.eye(4)
    vm[:3, :3] = [[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0], [0, 0, 1]]
    vm[2, 3] = 3.0
    return B.CamT(torch.tensor(vm, dtype=torch.float32), 40.0, 42.0, W / 2 + 1, H / 2 - 1, W, H)


def _params(n=80, seed=0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"means": torch.randn(n, 3, generator=g) * 0.6, "quats": torch.randn(n, 4, generator=g),
            "scales": torch.log(torch.rand(n, 3, generator=g) * 0.2 + 0.02),
            "opacities": torch.randn(n, generator=g) * 1.5, "sh0": torch.randn(n, 1, 3, generator=g) * 0.5,
            "shN": torch.randn(n, 15, 3, generator=g) * 0.2}


@pytest.fixture(scope="module")
def ext():
    from worker.gaussians import _ext

    return _ext.load()


@pytest.mark.parametrize("seed", [0, 1])
def test_rasterizer_parity_image_and_gradients(ext, seed):
    cam = _cam()
    p = _params(60, seed)
    opac = torch.sigmoid(p["opacities"])
    m2, cn, d, ex = B.project(p["means"], p["quats"], torch.exp(p["scales"]), opac, cam)
    colors = torch.rand(60, 3, generator=torch.Generator().manual_seed(seed))
    gimg = torch.rand(cam.height, cam.width, 3, generator=torch.Generator().manual_seed(7))
    out = {}
    for backend in ("cpu", "torch"):
        ins = [t.detach().clone().requires_grad_(True) for t in (m2, cn, colors, opac)]
        bg = torch.tensor([1.0, 0.5, 0.2], requires_grad=True)
        img = B.rasterize(*ins[:3], ins[3], d.detach(), ex, bg, cam.width, cam.height, backend)
        (img * gimg).sum().backward()
        out[backend] = (img.detach(), [t.grad for t in ins] + [bg.grad])
    assert (ex[:, 0] > 0).sum() > 20  # the scene is not empty
    assert torch.allclose(out["cpu"][0], out["torch"][0], atol=1e-5)
    for a, b in zip(out["cpu"][1], out["torch"][1], strict=True):
        assert _rel(a, b) < RTOL


@pytest.mark.parametrize(("deg", "n"), [(0, 80), (1, 83), (3, 83), (3, 5)])
def test_fused_render_parity_all_parameter_gradients(ext, deg, n):
    """The native projection works on 8 gaussians a vector: counts that fill no block or leave a tail too."""
    cam = _cam()
    P = _params(n, 3)
    gimg = torch.rand(cam.height, cam.width, 3, generator=torch.Generator().manual_seed(1))
    res = {}
    for backend in ("cpu", "torch"):
        ps = {k: v.clone().requires_grad_(True) for k, v in P.items()}
        bg = torch.tensor([1.0, 0.5, 0.2], requires_grad=True)
        img, info = B.render(ps, cam, backend, bg, deg)
        (img * gimg).sum().backward()
        grads = {k: (v.grad if v.grad is not None else torch.zeros_like(v)) for k, v in ps.items()}
        res[backend] = (img.detach(), grads, bg.grad, info["visible"])
    a, b = res["cpu"], res["torch"]
    assert a[3].sum() >= min(n, 20) // 2  # the view sees them
    assert torch.equal(a[3], b[3])
    assert torch.allclose(a[0], b[0], atol=1e-5)
    assert _rel(a[2], b[2]) < RTOL
    for k in P:
        assert _rel(a[1][k], b[1][k]) < RTOL, k


@pytest.mark.parametrize("size", [(37, 45), (70, 93), (37, 45)])
def test_loss_parity(ext, size):
    """The fused loss matches the torch reference; 70×93 spans several of its pointwise chunks (4096 pixels)
    and blur strips (16 rows), and the sizes alternate because its scratch buffers are kept between calls."""
    g = torch.Generator().manual_seed(0)
    a = torch.rand(*size, 3, generator=g)
    b = (a + 0.1 * torch.randn(*size, 3, generator=g)).clamp(0, 1)
    out = {}
    for backend in ("cpu", "torch"):
        x = a.clone().requires_grad_(True)
        loss = B.l1_ssim_loss(x, b, 0.2, backend)
        loss.backward()
        out[backend] = (loss.item(), x.grad)
    assert out["cpu"][0] == pytest.approx(out["torch"][0], rel=1e-5)
    assert _rel(out["cpu"][1], out["torch"][1]) < RTOL


@pytest.mark.parametrize("n", [3000, 40000])
def test_binning_lists_each_tile_front_to_back_ties_by_index(ext, n):
    """The radix depth sort gives what a sort by (depth, index) gives, negative and tied depths included; 40k
    gaussians on two threads take the chunked paths (the visibility pass's chunks and the sort's)."""
    threads = ext.num_threads()
    ext.set_num_threads(2)
    try:
        _check_binning(ext, n)
    finally:
        ext.set_num_threads(threads)


def _check_binning(ext, n):
    g = torch.Generator().manual_seed(5)
    W, H = 80, 48
    m2 = torch.rand(n, 2, generator=g) * torch.tensor([W, H])
    depth = torch.randn(n, generator=g) * 3
    depth[::5] = 1.25  # ties
    depth[1::9] = -0.5
    ext_px = torch.rand(n, 2, generator=g) * 12
    ext_px[::11] = 0.0  # culled
    cn = torch.tensor([0.5, 0.0, 0.5]).repeat(n, 1)
    out = ext.rasterize_forward(m2, cn, torch.rand(n, 3, generator=g), torch.rand(n, generator=g) * 0.3, depth,
                                ext_px, torch.zeros(3), W, H)
    offsets, ids = out[3].numpy(), out[4].numpy()
    order = np.lexsort((np.arange(n), depth.numpy()))
    m, e = m2.numpy(), ext_px.numpy()
    tx, ty = (W + 15) // 16, (H + 15) // 16
    x0, x1 = np.floor((m[:, 0] - e[:, 0]) / 16).clip(0), np.floor((m[:, 0] + e[:, 0]) / 16).clip(None, tx - 1)
    y0, y1 = np.floor((m[:, 1] - e[:, 1]) / 16).clip(0), np.floor((m[:, 1] + e[:, 1]) / 16).clip(None, ty - 1)
    live = (e[:, 0] > 0) & (e[:, 1] > 0)
    for tile in range(tx * ty):
        yy, xx = divmod(tile, tx)
        want = [i for i in order if live[i] and x0[i] <= xx <= x1[i] and y0[i] <= yy <= y1[i]]
        assert ids[offsets[tile]:offsets[tile + 1]].tolist() == want, tile
    assert offsets[-1] == len(ids) > 0


def test_needles_across_many_tiles_render_as_the_reference_does(ext):
    """Long thin tilted gaussians cross many tiles, in front of and behind each other: the pixels that stop early
    and the rows and vectors the rasterizer skips for them change nothing (image and gradients as the torch
    reference has them)."""
    cam = _cam(96, 80)
    p = _params(120, 9)
    p["scales"][:, 0] = math.log(0.6)  # along: sigma ~8 px; across: 0.1-0.5 px
    p["scales"][:, 1:] = torch.log(torch.rand(120, 2, generator=torch.Generator().manual_seed(2)) * 0.03 + 0.01)
    p["scales"][:60] = math.log(0.3)  # and opaque blobs, where pixels stop while their tiles' others go on
    p["opacities"][:60] = 6.0
    opac = torch.sigmoid(p["opacities"])
    m2, cn, d, ex = B.project(p["means"], p["quats"], torch.exp(p["scales"]), opac, cam)
    final_t = ext.rasterize_forward(m2, cn, torch.rand(120, 3), opac, d, ex, torch.zeros(3), cam.width, cam.height)[1]
    assert float((final_t < 1e-3).float().mean()) > 0.03 and float((final_t > 0.5).float().mean()) > 0.3
    gimg = torch.rand(cam.height, cam.width, 3, generator=torch.Generator().manual_seed(3))
    res = {}
    for backend, dt in (("cpu", torch.float32), ("torch", torch.float32), ("torch", torch.float64)):
        ps = {k: v.to(dt, copy=True).requires_grad_(True) for k, v in p.items()}
        bg = torch.tensor([0.3, 0.6, 0.9], requires_grad=True, dtype=dt)
        img, info = B.render(ps, dataclasses.replace(cam, viewmat=cam.viewmat.to(dt)), backend, bg, 3)
        (img * gimg.to(dt)).sum().backward()
        res[backend, dt] = (img.detach(), {k: v.grad.double() for k, v in ps.items()}, info)
    (a, ga, info), (b, gb, _) = res["cpu", torch.float32], res["torch", torch.float32]
    assert int(info["visible"].sum()) > 60
    assert float((a - 0.5).abs().mean()) > 0.01  # the view is not empty
    assert torch.allclose(a, b, atol=1e-5)
    for k in ga:
        assert _rel(ga[k], gb[k]) < RTOL, k
    # Against float64: a needle's rotation gradient is the small rest of its conic gradient, so it shows how a
    # backward rounds (the entry-wise inverse-covariance form was 9.1e-5 off here, the torch reference 7.8e-6).
    g64 = res["torch", torch.float64][1]
    for k in ("quats", "scales", "means"):
        assert _rel(ga[k], g64[k]) < 3e-5, k


def test_an_off_centre_window_renders_the_window_of_the_whole_view(ext):
    """A camera with its principal point moved and a smaller image renders that window of the whole view:
    the tile grid differs, what each pixel sums does not, except where the Jacobian's clamp (the image plus
    0.3 tan(fov/2) around the principal point, gsplat's rule) differs for gaussians centred far outside the
    window. The old clamp, ±1.3 tan(fov/2) around the optical axis, was off by 0.05 here."""
    cam = B.CamT(_cam(70, 52).viewmat, 48.0, 50.0, 36.0, 25.0, 70, 52)
    p = _params(200, 4)
    full, _ = B.render(p, cam, "cpu", torch.tensor([0.2, 0.3, 0.4]), 3)
    for x0, y0 in ((24, 24), (8, 18), (3, 2)):
        view = B.CamT(cam.viewmat, cam.fx, cam.fy, cam.cx - x0, cam.cy - y0, 35, 26)
        img, _ = B.render(p, view, "cpu", torch.tensor([0.2, 0.3, 0.4]), 3)
        d = (img - full[y0:y0 + 26, x0:x0 + 35]).abs()
        assert float(d.max()) < 0.01 and float((d < 1e-4).float().mean()) > 0.75
    assert float(full.std()) > 0.05  # the view is not empty


def test_a_tile_mask_renders_and_differentiates_only_its_tiles(ext):
    """Tiles left out of the mask are the background, with no pairs and no gradient; those in it render and
    differentiate exactly as in the whole view (their lists are the same), on the native backend and the
    torch reference alike."""
    cam = _cam(70, 52)  # 5 x 4 tiles, the last column and row partial
    p = _params(200, 6)
    bg = torch.tensor([0.2, 0.3, 0.4])
    mask = torch.tensor([[1, 0, 1, 1, 0], [0, 1, 0, 1, 1], [1, 1, 0, 0, 1], [0, 1, 1, 0, 1]], dtype=torch.bool)
    assert B.tile_grid(cam.width, cam.height) == tuple(mask.shape)
    on = B.tile_pixels(mask, cam.width, cam.height)[..., None]
    gimg = torch.rand(cam.height, cam.width, 3, generator=torch.Generator().manual_seed(1))
    res = {}
    for backend, tiles in (("cpu", None), ("cpu", mask), ("torch", mask)):
        ps = {k: v.clone().requires_grad_(True) for k, v in p.items()}
        img, info = B.render(ps, cam, backend, bg, 3, tile_mask=tiles)
        (img * gimg * on).sum().backward()
        res[backend, tiles is not None] = (img.detach(), {k: v.grad for k, v in ps.items()}, info["stats"])
    full, g_full, st_full = res["cpu", False]
    part, g_part, st_part = res["cpu", True]
    assert float(full.std()) > 0.05 and 0 < st_part["pairs"] < st_full["pairs"]
    assert torch.equal(part, torch.where(on, full, bg.expand_as(full)))
    assert torch.allclose(res["torch", True][0], part, atol=1e-5)
    for k in g_full:
        assert float(g_full[k].abs().max()) > 0, k
        assert _rel(g_part[k], g_full[k]) < RTOL, k
        assert _rel(res["torch", True][1][k], g_part[k]) < 1e-3, k


def test_a_view_at_half_resolution_with_its_dilation_scaled_is_the_full_view_averaged_down(ext):
    """A gaussian dilated by 0.3 px² at every resolution covers four times the share of a half-resolution view
    that it covers of the full one, so what is fit at half resolution is too fine at full (lego: 24.8 dB at full
    resolution against 34.6 at half). With the dilation scaled by s² (CamT.blur), the half-resolution render
    is the full one averaged down, to the error of point sampling."""
    full_cam = B.CamT(_cam(96, 80).viewmat, 90.0, 92.0, 48.5, 39.5, 96, 80)
    p = _params(600, 5)
    p["scales"] = torch.log(torch.exp(p["scales"]) * 0.3)  # 0.2-2 px at full resolution: the dilation matters
    bg = torch.tensor([1.0, 1.0, 1.0])
    full, _ = B.render(p, full_cam, "cpu", bg, 3)
    down = full.reshape(40, 2, 48, 2, 3).mean(dim=(1, 3))
    half = dict(viewmat=full_cam.viewmat, fx=45.0, fy=46.0, cx=24.25, cy=19.75, width=48, height=40)
    fixed, _ = B.render(p, B.CamT(**half), "cpu", bg, 3)
    scaled, _ = B.render(p, B.CamT(**half, blur=B.BLUR / 4), "cpu", bg, 3)
    err_fixed, err_scaled = float((fixed - down).abs().mean()), float((scaled - down).abs().mean())
    assert float((full - 1).abs().mean()) > 0.05  # the view is not empty
    assert err_scaled < 0.35 * err_fixed, (err_scaled, err_fixed)  # 0.0085 against 0.046
    # the torch reference takes the same dilation
    ref, _ = B.render(p, B.CamT(**half, blur=B.BLUR / 4), "torch", bg, 3)
    assert _rel(scaled, ref) < 1e-3


def test_a_build_killed_part_way_does_not_hang_the_next_load(ext):
    """torch's build lock is deleted only by the process that made it: a job killed while the kernels compiled
    used to leave every later load waiting forever. A load now clears a lock that no live build holds."""
    import subprocess

    from worker.gaussians import _ext

    _, build, _ = _ext.build_spec()
    (build / "lock").touch()  # what a build killed part-way leaves
    r = subprocess.run([sys.executable, "-c", "from worker.gaussians import _ext; _ext.load()"], timeout=600,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert not (build / "lock").exists()


def test_a_pose_correction_moves_the_world_as_it_would_move_the_camera(ext):
    """Rendering the gaussians moved by a view's correction through its pose is rendering the gaussians
    through the corrected pose C·w2c, the image's gradient reaches the correction, and a correction that
    every view shares (the whole scene moved: a drift the held-out views would see) is taken out."""
    import cv2

    from worker.gaussians.poses import PoseRefiner, so3_exp

    w = torch.tensor([0.02, -0.03, 0.015], dtype=torch.float64)
    assert torch.allclose(so3_exp(w), torch.from_numpy(cv2.Rodrigues(w.numpy())[0]), atol=1e-12)
    cams = [_cam(60, 48, ang) for ang in (0.3, 0.9, 1.7, 2.4)]
    for k, c in enumerate(cams):  # four centres, not all on one line
        c.viewmat[:3, 3] = torch.tensor([0.2 * k, -0.1 * k * k, 3.0])
    c2ws = [torch.linalg.inv(c.viewmat.double()).numpy() for c in cams]
    p = _params(150, 5)
    pr = PoseRefiner(c2ws, 1e-3, 1e-3)
    pr.delta[1] = torch.tensor([0.02, -0.03, 0.015, 0.05, -0.02, 0.03], dtype=torch.float64)
    C = torch.eye(4, dtype=torch.float64)
    C[:3, :3], C[:3, 3] = so3_exp(pr.delta[1, :3]), pr.delta[1, 3:]
    cam = cams[1]
    moved = B.CamT((C @ cam.viewmat.double()).float(), cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
    bg = torch.tensor([0.1, 0.2, 0.3])
    want, _ = B.render(p, moved, "cpu", bg, 0)
    rp, d = pr.moved(1, p)
    got, _ = B.render(rp, cam, "cpu", bg, 0)
    assert float((got.detach() - want).abs().max()) < 1e-3 and float((want - bg).abs().max()) > 0.1, "empty view"
    same, _ = B.render(pr.moved(0, p, grad=False)[0], cams[0], "cpu", bg, 0)  # view 0: no correction
    assert float((same - B.render(p, cams[0], "cpu", bg, 0)[0]).abs().max()) < 1e-5
    (got - want.detach() * 0.9).square().sum().backward()
    assert d.grad is not None and float(d.grad.abs().min()) > 0
    before = pr.delta[1].clone()
    pr.step(1, d.grad, 1.0)
    assert float((pr.delta[1] - before).abs().max()) > 0 and pr.summary(1.0)["views"] == 1
    # the whole scene rotated by wg, shifted by tg and scaled by s, as each view's correction: all taken out
    wg, tg, s = torch.tensor([0.01, -0.02, 0.005]), torch.tensor([0.03, 0.01, -0.02]), 0.004
    for k in range(len(cams)):
        R, o = pr.R[k], pr.o[k]
        pr.delta[k, :3] = R.T @ wg.double()
        pr.delta[k, 3:] = R.T @ (tg.double() + torch.cross(wg.double(), o, dim=0) + s * o)
    own = pr.delta.clone()
    own[2] += torch.tensor([0.01, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)  # and one view's own error
    pr.delta = own.clone()
    pr.remove_common()
    others = [k for k in range(len(cams)) if k != 2]
    assert float(pr.delta[others].abs().max()) < 4e-3 and float(pr.delta[2, 0]) > 6e-3


def test_adam_kernel_matches_reference(ext):
    g = torch.Generator().manual_seed(0)
    p0 = torch.randn(1000, generator=g)
    grads = [torch.randn(1000, generator=g) for _ in range(3)]
    p, m, v = p0.clone(), torch.zeros(1000), torch.zeros(1000)
    ref = p0.clone().requires_grad_(True)
    opt = torch.optim.Adam([ref], lr=0.01, eps=1e-15)
    for t, gr in enumerate(grads, 1):
        ext.adam_step(p, gr, m, v, 0.01, 0.9, 0.999, 1e-15, t)
        ref.grad = gr.clone()
        opt.step()
    assert _rel(p - p0, ref.detach() - p0) < 1e-4


def test_options_and_presets_surface():
    assert set(PRESETS) == {"preview", "balanced", "quality", "auto"}
    assert all(isinstance(c, GaussiansConfig) for c in PRESETS.values())
    assert PRESETS["preview"].max_seconds < PRESETS["balanced"].max_seconds < PRESETS["quality"].max_seconds
    assert PRESETS["auto"].early_stop
    names = {o["name"] for o in OPTIONS}
    assert {"preset", "max_seconds", "max_gaussians", "sh_degree", "background", "downscale", "resolution", "seed",
            "device"} <= names
    for o in OPTIONS:
        assert set(o) == {"name", "type", "default", "min", "max", "choices", "help"}
    cfg = make_config("preview", {"max_seconds": 12, "sh_degree": 0, "unknown": 1})
    assert cfg.max_seconds == 12.0 and cfg.sh_degree == 0 and cfg.preset == "preview"
    with pytest.raises(ValueError):
        make_config("nope", {})


def test_photos_train_at_most_1600_px_unless_asked():
    from worker.gaussians.trainer import base_factor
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

# the growth rule with compaction and a refinement window after it, half resolution until the count stops
# growing and sizing by pixels: `auto` until session 18 (the trainer keeps the mechanisms; `auto` now trains
# the whole schedule its views size)
GATED = {"budget_per_view": 0, "budget_per_pixel": 0.75, "budget_factor": 6.0, "seconds_per_view": 0,
         "full_res_after_growth": True, "refine_frac": 0.33, "compact_db": 0.5, "densify_until_frac": 0.4,
         "early_full_res": False, "plateau_patience": 3,
         "res_schedule": ((0.0, 0.25), (0.04, 0.5), (0.15, 1.0))}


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


def test_steps_render_the_tiles_that_hold_the_error_and_still_learn_the_view(tmp_path, datasets, ext):
    """tile_keep: after a view's first step at a resolution, its steps render the tiles holding that share of
    its error and a draw of the rest, fewer tiles than the view has, and training still fits the scene."""
    scene = _tiny_lego(datasets, n_train=6, n_test=2)
    m = train(scene, tmp_path, "preview", {**FAST, "max_steps": 200, "tile_keep": 0.6, "tile_rest": 0.25},
              StageContext(out_dir=tmp_path, threads=2, resume=False))
    ts = m["tile_sampling"]
    assert ts["keep"] == 0.6 and ts["steps"] > 100  # views' first steps at each resolution render everything
    assert 0.2 < ts["rendered_share"] < 0.85
    assert m["curve"][-1]["psnr"] > m["curve"][0]["psnr"] + 3
    assert m["profile_ms_per_step"]["tiles"] > 0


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


@pytest.mark.parametrize("tile_keep", [0.0, 0.6])
def test_resume_from_checkpoint_is_exact(tmp_path, datasets, ext, tile_keep):
    scene = _tiny_lego(datasets, n_train=6, n_test=2)
    # the poses resume too, and the views' tile error maps where steps render part of their view
    opts = {**FAST, "max_steps": 60, "eval_points": 2, "pose_refine": "on", "tile_keep": tile_keep}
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


def test_growth_sized_from_pixels_freezes_when_psnr_stops_improving(tmp_path, datasets):
    from worker.gaussians.trainer import Trainer

    scene = _tiny_lego(datasets, n_train=3, n_test=1, factor=0.5)  # known poses, no points: sized from pixels
    cfg = make_config("auto", {**GATED, "init_random": 500, "min_budget": 1000})
    tr = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    px = scene.train[0].width * scene.train[0].height
    assert tr.sizing["from"] == "pixels_per_view" and tr.budget == max(1000, int(cfg.budget_per_pixel * px))
    tr.fresh()
    assert cfg.judge_res == "train" and cfg.full_res_after_growth
    t_full = cfg.res_schedule[-1][0] * cfg.max_seconds + 1  # past the schedule's switch to full resolution
    f = (t_full + 30) / cfg.max_seconds
    assert f < cfg.densify_until_frac
    # while the count grows, training stays at the schedule's last step under full resolution
    assert tr.res_scale(f) == 0.5

    def point(t, judged, scale, n, full=None):  # one evaluation: full-resolution PSNR, and at the trained scale
        return {"t": t, "psnr": judged if full is None else full, "judge_psnr": judged, "judge_scale": scale,
                "n_gaussians": n}

    # growth is judged at the resolution being trained: a window whose ends trained at different
    # resolutions does not count, however little it gained
    tr.curve = [point(1.0, 20.0, 0.25, 300), point(2.0, 20.0, 0.25, 350), point(3.0, 20.0, 0.5, 400)]
    tr._gate_growth(f)
    assert tr.growth["stopped"] is None
    # a window at half resolution that gained well keeps growing, even where the full-resolution PSNR is flat
    tr.curve += [point(4.0, 25.0, 0.5, 450, full=20.0), point(5.0, 26.0, 0.5, 480, full=20.0)]
    tr._gate_growth(f)
    assert tr.growth["stopped"] is None and tr.budget > tr.n and tr.growth["misses"] == 0
    assert not tr._plateau(f)  # still growing: no early stop yet
    # ...a round that dips (one evaluation of a few views is noisy) does not freeze it while the window of
    # two rounds gained...
    assert cfg.grow_window == 2 and cfg.grow_patience == 1
    tr.curve.append(point(t_full + 40, 25.8, 0.5, 490))
    tr._gate_growth(f)
    assert tr.growth["stopped"] is None and tr.growth["misses"] == 0
    # ...and two rounds that together gained < 2 × grow_min_db freeze the count where it is (compacted)
    tr.curve.append(point(t_full + 60, 26.0 + cfg.grow_min_db / 2, 0.5, 500))
    tr._gate_growth(f + 30 / cfg.max_seconds)
    assert tr.growth["stopped"] == "psnr" and tr.budget == tr.n and tr.growth["gain_db"] < 2 * cfg.grow_min_db
    assert tr.compaction is not None and tr.compaction["to"] == tr.n and tr.growth["n"] == tr.n
    # refinement is where full resolution is paid for
    assert tr.res_scale(f) == 1.0
    # what is left is refinement, over refine_frac of the time growth took, the schedules compressed into it
    t0, f0, t1 = tr.refine
    assert t1 == pytest.approx(t0 * (1 + cfg.refine_frac)) and tr.growth["refine_until"] == pytest.approx(t1)
    tr.elapsed = (t0 + t1) / 2
    assert tr.frac() == pytest.approx((f0 + 1) / 2)
    tr.elapsed = t1
    assert tr.frac() == 1.0
    # judge_res="full" (the fixed presets' evaluation): a window counts only at full resolution at both ends
    trf = Trainer(scene, tmp_path, make_config("auto", {**GATED, "init_random": 500, "min_budget": 1000,
                                                        "judge_res": "full", "full_res_after_growth": False}),
                  StageContext(out_dir=tmp_path))
    trf.fresh()
    assert trf.res_scale(f) == 1.0
    trf.curve = [{"t": 1.0, "psnr": 20.0, "n_gaussians": 300}, {"t": 2.0, "psnr": 20.0, "n_gaussians": 350},
                 {"t": 3.0, "psnr": 20.0, "n_gaussians": 400}]
    trf._gate_growth(f)
    assert trf.growth["stopped"] is None
    trf.curve += [{"t": t_full + 10 * i, "psnr": 25.0, "n_gaussians": 400 + 10 * i} for i in range(3)]
    trf._gate_growth(f)
    assert trf.growth["stopped"] == "psnr"
    # a flat window that leaves less headroom under the ceiling than it grew does not freeze the count: it
    # reaches the ceiling within a window anyway, and then trains on (no compaction, no short refinement)
    tr3 = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    tr3.fresh()
    n3 = tr3.n
    tr3.curve = [point(t_full, 26.0, 0.5, n3 - 60), point(t_full + 20, 26.0, 0.5, n3 - 30), point(t_full + 40, 26.0, 0.5, n3)]
    tr3.budget = n3 + 60  # the window grew by 60
    tr3._gate_growth(f)
    assert tr3.growth["stopped"] is None and tr3.growth["near_ceiling"] == 1 and tr3.compaction is None
    tr3.budget = n3 + 61  # more headroom than the window grew: the same window freezes it
    tr3._gate_growth(f)
    assert tr3.growth["stopped"] == "psnr" and tr3.refine is not None
    # a count stopped by the ceiling is still wanting: no refinement window, it trains on to a plateau
    tr2 = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    tr2.fresh()
    tr2.budget = tr2.n
    tr2.curve = [{"t": t_full, "psnr": 25.0, "n_gaussians": tr2.n}, {"t": t_full + 30, "psnr": 26.0, "n_gaussians": tr2.n}]
    tr2._gate_growth(f)
    assert tr2.growth["stopped"] == "budget" and tr2.refine is None
    # inside the refinement window a flat stretch does not stop the run: the window is where the learning
    # rate anneals, and it has its own end
    flat = [{"t": t_full + 60 + 30 * i, "psnr": 26.05, "n_gaussians": 500} for i in range(1, 4)]
    tr.curve += flat
    assert not tr._plateau(tr.frac())
    # a count stopped by the ceiling trains on after growth's schedule ends, to a plateau: three evaluations
    # with no gain stop it
    late = cfg.densify_until_frac + 0.01
    tr2.curve += [{**x, "psnr": 26.0 + cfg.plateau_db / 2, "n_gaussians": tr2.n} for x in flat]
    assert not tr2._plateau(late - 0.02)  # still inside growth's schedule
    assert tr2._plateau(late)
    # evaluations from before the switch to full resolution are no evidence of a plateau after it (a model
    # trained at half resolution is flat at full resolution while its half-resolution PSNR climbs)
    tr2.curve = [point(t_full + 30 * i, 30.0 + i, 0.5, tr2.n, full=25.0) for i in range(3)]
    tr2.curve.append(point(t_full + 90, 25.0, 1.0, tr2.n))
    assert not tr2._plateau(late)
    tr2.curve += [point(t_full + 90 + 30 * i, 25.0 + cfg.plateau_db / 4 * i, 1.0, tr2.n) for i in range(1, 4)]
    assert tr2._plateau(late)


def test_full_resolution_comes_early_once_reduced_resolution_stops_paying_at_it(tmp_path, datasets, ext):
    from worker.gaussians.trainer import Trainer

    scene = _tiny_lego(datasets, n_train=3, n_test=1, factor=0.5)
    cfg = make_config("auto", {"init_points": "random", "init_random": 500, "min_budget": 1000})
    assert cfg.early_full_res and cfg.res_switch_db == 0 and cfg.grow_window == 2
    assert cfg.res_gap_db == 2.0 and cfg.res_gap_from == 0.25
    tr = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    tr.fresh()
    f = 0.3
    assert tr.res_scale(f) == 0.5  # the schedule's full resolution is at 0.7

    def point(t, full, scale, gap=0.5):  # full-resolution PSNR, evaluated while training at `scale`
        return {"t": t, "psnr": full, "judge_psnr": full + gap, "judge_scale": scale, "n_gaussians": 500}

    # the full-resolution PSNR climbs while training at half resolution (fox): the cheap steps go on
    tr.curve = [point(0.0, 10.0, 0.25), point(10.0, 26.0, 0.5), point(20.0, 26.8, 0.5), point(30.0, 27.0, 0.5)]
    tr._gate_resolution(f)
    assert tr.res_switch is None and tr.res_scale(f) == 0.5
    # a window across a change of training scale says nothing
    tr.curve = [point(0.0, 25.0, 0.25), point(10.0, 25.0, 0.5), point(20.0, 25.0, 0.5)]
    tr._gate_resolution(f)
    assert tr.res_switch is None
    # a window that gained a little at full resolution (fox's worst, +0.09 dB) keeps the cheap steps
    tr.curve = [point(0.0, 10.0, 0.25), point(10.0, 27.9, 0.5), point(20.0, 27.9, 0.5), point(30.0, 27.99, 0.5)]
    tr._gate_resolution(f)
    assert tr.res_switch is None
    # two rounds at half resolution that lost PSNR at full resolution (lego: it sharpened at half resolution
    # only): full resolution from here on, and a resumed run knows
    tr.curve.append(point(40.0, 27.6, 0.5))
    tr._gate_resolution(f)
    sw = tr.res_switch
    assert sw["rule"] == "gain" and sw["from_scale"] == 0.5 and sw["gain_db"] == pytest.approx(-0.3)
    assert sw["t"] == 40.0 and tr.res_scale(f) == 1.0 and tr.res_scale(0.01) == 1.0
    assert tr.state()["res_switch"] == sw
    # the views read far sharper at the resolution trained than at full (lego: 3-5 dB): full resolution
    # from that evaluation on, however the full-resolution PSNR climbs, but not before res_gap_from
    tr.res_switch = None
    climbing = [point(0.0, 10.0, 0.25), point(10.0, 26.0, 0.5), point(20.0, 26.8, 0.5)]
    tr.curve = climbing + [point(30.0, 27.6, 0.5, gap=1.9)]
    tr._gate_resolution(f)
    assert tr.res_switch is None  # under the bar
    tr.curve = climbing + [point(30.0, 27.6, 0.5, gap=3.5)]
    tr._gate_resolution(cfg.res_gap_from - 0.01)
    assert tr.res_switch is None  # too early in the schedule
    tr._gate_resolution(f)
    sw = tr.res_switch
    assert sw["rule"] == "gap" and sw["gap_db"] == pytest.approx(3.5) and sw["from_scale"] == 0.5
    assert tr.res_scale(f) == 1.0
    # the fixed presets follow their schedule
    assert not make_config("balanced").early_full_res


def test_a_run_still_improving_at_full_resolution_gets_more_time_once(tmp_path, datasets):
    """auto's time is an estimate from the views: at the first window of three full-resolution evaluations
    after growth it is decided once, on the gain a round, whether the run gets extend_to × it (under
    max_seconds), the rest of the schedules stretched over the new end, continuous where the decision falls;
    a resumed run keeps the decision."""
    from worker.gaussians.trainer import Trainer

    scene = _tiny_lego(datasets, n_train=3, n_test=1, factor=0.5)
    cfg = make_config("auto", {"init_points": "random", "init_random": 500, "min_budget": 1000})
    assert cfg.extend_db == 0.17 and cfg.extend_to == 1.48 and cfg.extend_window == 2
    assert make_config("balanced").extend_db == 0 and make_config("quality").extend_db == 0

    def trainer():
        tr = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
        tr.fresh()
        return tr

    def point(t, full, scale):
        return {"t": t, "psnr": full, "judge_psnr": full + 3, "judge_scale": scale, "n_gaussians": 500}

    tr = trainer()
    planned = tr.max_seconds
    assert planned == pytest.approx(3 * cfg.seconds_per_view)
    t_full = cfg.res_schedule[-1][0] * planned  # the schedule's switch to full resolution
    t1, t2, t3 = t_full + 1.0, t_full + 2.0, t_full + 3.0
    # while the count grows (full resolution early), nothing is decided
    tr.curve = [point(1.0, 20.0, 1.0), point(1.5, 22.0, 1.0), point(2.0, 25.0, 1.0)]
    tr._gate_time(0.9 * cfg.densify_until_frac)
    assert tr.extension is None
    # half resolution, or a window across the switch: nothing decided, however much it gained
    tr.curve = [point(1.0, 20.0, 0.5), point(1.5, 22.0, 0.5), point(2.0, 25.0, 0.5)]
    tr._gate_time(2.0 / planned)
    tr.curve = [point(t_full - 1, 20.0, 0.5), point(t1, 25.0, 1.0), point(t2, 25.22, 1.0)]
    tr._gate_time(t2 / planned)
    assert tr.extension is None and tr.max_seconds == planned
    # fox's session-26 window: +0.22 dB in its first round, -0.05 in the next, under the bar a round: the
    # planned time stands, and that was the decision
    tr.curve += [point(t3, 25.17, 1.0)]
    tr._gate_time(t3 / planned)
    assert tr.extension == {"extended": False, "gain_db": pytest.approx(0.085), "bar_db": 0.17, "t": t3,
                            "frac": pytest.approx(t3 / planned), "planned": pytest.approx(planned), "window": 2}
    tr.curve += [point(t3 + 1, 26.0, 1.0)]
    tr._gate_time((t3 + 1) / planned)
    assert not tr.extension["extended"] and tr.max_seconds == planned
    # still climbing (lego's +0.37 to +0.47 dB a round in sessions 25-26): 1.48× the time, the clock continuous
    # at the decision and 1 at the end
    tr = trainer()
    tr.curve = [point(t1, 25.0, 1.0), point(t2, 25.4, 1.0), point(t3, 25.7, 1.0)]
    tr.elapsed = t3
    f0 = tr.frac()
    tr._gate_time(f0)
    ext = tr.extension
    assert ext["extended"] and ext["gain_db"] == pytest.approx(0.35)
    assert ext["until"] == pytest.approx(cfg.extend_to * planned) and tr.max_seconds == ext["until"]
    assert tr.frac() == pytest.approx(f0)
    tr.elapsed = (t3 + ext["until"]) / 2
    assert tr.frac() == pytest.approx(f0 + (1 - f0) / 2)
    tr.elapsed = ext["until"]
    assert tr.frac() == pytest.approx(1.0)
    # a window that starts before the round of growth that filled the budget is not the one read: the next is
    grown = trainer()
    grown.growth.update(stopped="budget", t=t2)
    grown.curve = [point(t1, 25.0, 1.0), point(t2, 24.97, 1.0), point(t3, 26.17, 1.0)]
    grown._gate_time(t3 / planned)
    assert grown.extension is None
    grown.curve += [point(t3 + 1, 26.5, 1.0)]
    grown._gate_time((t3 + 1) / planned)
    assert grown.extension["extended"] and grown.extension["gain_db"] == pytest.approx(0.765)
    st = tr.state()
    resumed = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    resumed.load(st)
    assert resumed.extension == ext and resumed.max_seconds == ext["until"]
    # never past the cap
    capped = Trainer(scene, tmp_path, make_config("auto", {"init_points": "random", "max_seconds": 20,
                                                           "seconds_per_view": cfg.seconds_per_view}),
                     StageContext(out_dir=tmp_path))
    capped.fresh()
    assert capped.max_seconds == pytest.approx(planned) and 1.4 * planned > 20
    capped.curve = [point(t1, 25.0, 1.0), point(t2, 25.4, 1.0), point(t3, 25.8, 1.0)]
    capped._gate_time(0.9)
    assert capped.extension["until"] == 20 and capped.max_seconds == 20
    # and no estimate to correct where a time was asked for
    asked = Trainer(scene, tmp_path, make_config("auto", {"init_points": "random", "max_seconds": 20}),
                    StageContext(out_dir=tmp_path))
    asked.fresh()
    asked.curve = [point(t1, 25.0, 1.0), point(t2, 25.4, 1.0), point(t3, 25.8, 1.0)]
    asked._gate_time(0.9)
    assert asked.extension is None and asked.max_seconds == 20


def test_views_trained_and_judged_below_full_resolution_take_the_scaled_dilation(tmp_path, datasets,
                                                                               monkeypatch):
    """The trainer renders a view at scale s with 0.3·s² px² of dilation (the training steps, the held-out
    views judged at that scale, the contributions), and the full-resolution views with 0.3; scale_blur off
    keeps 3DGS's 0.3 everywhere. (What that buys is in the suites: lego's full-resolution PSNR while training
    at half resolution, 25.1 dB with 0.3, 31.1 with it scaled.)"""
    import worker.gaussians.trainer as T

    scene = _tiny_lego(datasets, n_train=3, n_test=1, factor=0.5)
    assert make_config("balanced").scale_blur and make_config("auto").scale_blur
    seen = []

    def spy(params, cam, *a, **k):
        seen.append((on, cam.width, cam.blur))
        return B.render(params, cam, *a, **k)

    monkeypatch.setattr(T, "render", spy)
    for on in (False, True):
        opts = {**FAST, "init_points": "random", "res_schedule": ((0.0, 0.5), (0.5, 1.0)), "scale_blur": on}
        tr = T.Trainer(scene, tmp_path / str(on), make_config("balanced", opts), StageContext(out_dir=tmp_path))
        tr.fresh()
        tr.train_step(0.1)  # half resolution
        tr.train_step(0.6)  # full
        tr.subset_psnr(scale=0.5)
        tr.subset_psnr()
        tr.contributions(0.5)
    full = scene.train[0].width
    half = [b for on, w, b in seen if on and w < full]
    assert half and all(b == pytest.approx(0.075) for b in half)
    assert all(b == pytest.approx(0.3) for on, w, b in seen if not on or w == full)
    assert {w for _, w, _ in seen} == {full, full // 2}


def test_auto_evaluates_growth_at_one_phase_of_the_densification_cycle(tmp_path, datasets):
    from worker.gaussians.trainer import Trainer

    scene = _tiny_lego(datasets, n_train=3, n_test=1, factor=0.5)
    cfg = make_config("auto", {"init_random": 500, "min_budget": 1000})
    assert cfg.eval_before_densify and not PRESETS["balanced"].eval_before_densify
    tr = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    tr.fresh()
    every, f = cfg.densify_every, cfg.densify_until_frac / 2
    due = []
    for step in range(cfg.densify_from_step, cfg.densify_from_step + 3 * every):
        tr.step = step
        if tr._at_eval_phase(f):
            due.append(step)
    # while growing: only the step before a densification (the loop's next step densifies)
    assert due and all((s + 1) % every == 0 for s in due) and len(due) == 3
    tr.step = 7
    assert tr._at_eval_phase(cfg.densify_until_frac)  # growth's schedule is over: any step
    tr.growth["stopped"] = "psnr"
    assert tr._at_eval_phase(f)  # the count is frozen: any step
    fixed = Trainer(scene, tmp_path, make_config("balanced"), StageContext(out_dir=tmp_path))
    fixed.fresh()
    fixed.step = 7
    assert fixed._at_eval_phase(f)  # the fixed presets evaluate on the clock


def test_auto_sizes_by_views_a_pixel_sizing_takes_the_larger_the_fixed_presets_the_points(datasets):
    import dataclasses

    from worker.gaussians.trainer import Trainer, _budget

    lego = _tiny_lego(datasets, n_train=4, n_test=1, factor=1.0)  # 400×400 views
    rng = np.random.default_rng(0)
    sparse = dataclasses.replace(lego, points=rng.normal(size=(2000, 3)).astype(np.float32))  # 12k by points
    # auto: the views the model is fit to decide alone, validation views included, points or not
    auto = make_config("auto")
    n, sizing = _budget(sparse, auto)
    assert sizing == {"from": "views", "views": 4, "factor": auto.budget_per_view}
    assert n == max(auto.min_budget, int(auto.budget_per_view * 4))
    n, sizing = _budget(sparse, make_config("auto", {"budget_per_view": 6000, "budget_per_pixel": 0.75}))
    assert sizing["from"] == "views" and n == 24_000
    held = dataclasses.replace(lego, cameras=[dataclasses.replace(c, split="val") if i == 0 else c
                                              for i, c in enumerate(lego.cameras)])
    assert _budget(held, make_config("auto", {"budget_per_view": 6000}))[0] == 24_000
    # and so does its training time, under the cap; a max_seconds asked for is the time budget itself
    nowhere = Path("/nonexistent")  # nothing is written: only the sizing is read
    ctx = StageContext(out_dir=nowhere)
    tr = Trainer(lego, nowhere, make_config("auto", {"init_points": "random"}), ctx)
    assert tr.max_seconds == pytest.approx(auto.seconds_per_view * 4) and tr.sizing["seconds"] == tr.max_seconds
    many = _tiny_lego(datasets, n_train=100, n_test=1)
    assert Trainer(many, nowhere, make_config("auto", {"init_points": "random"}), ctx).max_seconds == \
        min(auto.max_seconds, 100 * auto.seconds_per_view)
    asked = Trainer(lego, nowhere, make_config("auto", {"init_points": "random", "max_seconds": 500}), ctx)
    assert asked.max_seconds == 500 and "seconds" not in asked.sizing
    # a preset that sizes by pixels takes the larger of pixels and points: a sparse SfM model is no evidence
    # of a simple scene
    px = make_config("auto", {"budget_per_view": 0, "budget_per_pixel": 0.75})
    n, sizing = _budget(sparse, px)
    assert sizing["from"] == "pixels_per_view" and n == int(px.budget_per_pixel * 400 * 400)  # 120k
    assert sizing["points"] == 2000 and sizing["by_points"] == max(px.min_budget, int(px.budget_factor * 2000))
    balanced = make_config("balanced")
    n, sizing = _budget(sparse, balanced)  # no pixel sizing: the points decide
    assert sizing["from"] == "sfm_points" and n == int(balanced.budget_factor * 2000)
    dense = dataclasses.replace(lego, points=rng.normal(size=(30_000, 3)).astype(np.float32))
    n, sizing = _budget(dense, make_config("auto", {"budget_per_view": 0, "budget_per_pixel": 0.1}))  # 16k
    assert sizing["from"] == "sfm_points" and n == px.max_budget  # the larger of the two, clamped


def test_sh_bands_are_kept_only_where_the_held_out_views_need_them(tmp_path, datasets, ext):
    from worker.gaussians.trainer import Trainer

    scene = _tiny_lego(datasets, n_train=3, n_test=2, factor=0.25)
    # band by band (auto's own rule is all or none, then per gaussian: the sparse test below)
    cfg = make_config("auto", {**FAST, "sh_prune_db": 0.1, "sh_up_fracs": (0.0, 0.0, 0.0), "sh_sparse_shares": ()})
    tr = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    tr.fresh()
    with torch.no_grad():
        tr.params["opacities"].fill_(2.0)
        tr.params["shN"].copy_(torch.randn_like(tr.params["shN"]) * 0.5)  # strong view-dependent colour
    # held-out views that show the view dependence: no band can go
    tr.eval_gt = [torch.from_numpy(tr.render_np(c, 3)) for c in tr.eval_cams]
    tr.prune_sh()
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
    early.eval_gt = [torch.from_numpy(early.render_np(c, 1)) for c in early.eval_cams]  # band 1 is needed
    early.elapsed = 0.1 * early.cfg.max_seconds
    assert early.sh_degree(early.frac()) == 1
    early.prune_sh()
    assert early.sh_pruning["from"] == 1 and early.sh_pruning["to"] == 1 and early.sh_cap == 1
    assert early.sh_degree(1.0) == 1
    # the unjudged bands' coefficients leave the model (and its exports)
    assert early.params["shN"].shape[1] == 3 and early.opt.m["shN"].shape[1] == 3
    # held-out views with view-independent colour: every band goes, and the exports carry none
    tr.eval_gt = [torch.from_numpy(tr.render_np(c, 0)) for c in tr.eval_cams]
    tr.prune_sh()
    assert tr.sh_pruning == {"from": 3, "to": 0, "cost_db": tr.sh_pruning["cost_db"], "bar_db": 0.1}
    assert tr.sh_pruning["cost_db"] < 0.1 and tr.params["shN"].shape[1] == 0 and tr.sh_degree(1.0) == 0
    assert tr.opt.m["shN"].shape == tr.params["shN"].shape
    tr.render_np(tr.eval_cams[0])  # renders at degree 0 from the truncated model
    # pruned inside a refinement window (sh_prune_at), training goes on with the bands kept, and a resumed run
    # knows they were pruned
    tr.train_step(0.95)
    assert tr.params["shN"].shape[1] == 0 and tr.opt.m["shN"].shape == tr.params["shN"].shape
    st = tr.state()
    assert st["sh_cap"] == 0 and st["sh_pruning"]["to"] == 0


def test_sparse_sh_rows_are_the_fewest_holding_the_share():
    from worker.gaussians.trainer import sparse_sh_rows

    shN = torch.zeros(6, 15, 3)
    shN[:, 0, 0] = torch.tensor([1.0, 3.0, 0.0, 2.0, 5.0, 1.0])
    weight = torch.tensor([4.0, 1.0, 9.0, 1.0, 0.0, 1.0])  # energies 4, 9, 0, 4, 0 (never seen), 1: total 18
    assert sparse_sh_rows(weight, shN, 0.5).tolist() == [1]  # 9 of 18
    assert sparse_sh_rows(weight, shN, 0.51).tolist()[0] == 1 and len(sparse_sh_rows(weight, shN, 0.51)) == 2
    assert sorted(sparse_sh_rows(weight, shN, 0.99).tolist()) == [0, 1, 3, 5]  # zero energy is never needed
    assert len(sparse_sh_rows(weight, torch.zeros(6, 15, 3), 0.9)) == 0


def test_sparse_sh_keeps_the_bands_on_the_gaussians_that_show_view_dependence(tmp_path, datasets, ext):
    from worker.gaussians.trainer import Trainer, model_arrays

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
    tr.eval_gt = [torch.from_numpy(tr.render_np(c, 3)) + 0.01 * torch.randn(c.height, c.width, 3, generator=g)
                  for c in tr.eval_cams]
    dense = X.write_ply(tmp_path / "dense.ply", model_arrays(tr.params))
    tr.prune_sh()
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
    assert tr.state()["sh_rows"] == m
    tr.densify(0.1)  # the count is fixed once the rows are ordered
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
    tr2.eval_gt = [torch.from_numpy(tr2.render_np(c, 0)) for c in tr2.eval_cams]
    tr2.prune_sh()
    assert tr2.sh_pruning["to"] == 0 and tr2.sh_rows is None and tr2.params["shN"].shape[1] == 0


def test_learning_rates_anneal_only_inside_a_refinement_window(tmp_path, datasets):
    from worker.gaussians.trainer import Trainer

    scene = _tiny_lego(datasets, n_train=3, n_test=2, factor=0.25)
    cfg = make_config("auto", {**FAST, "lr_anneal_from": 0.5, "lr_anneal_to": 0.1})
    tr = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    # a run training on to a plateau has no known end: its rates stay
    assert tr._lrs(0.9)["opacities"] == cfg.lr_opacities and tr._lrs(0.9)["shN"] == cfg.lr_shN
    tr.refine = (10.0, 0.2, 20.0)
    assert tr._lrs(0.5)["sh0"] == cfg.lr_sh0  # from lr_anneal_from ...
    assert tr._lrs(0.75)["scales"] == pytest.approx(cfg.lr_scales * 0.1 ** 0.5)
    assert tr._lrs(1.0)["quats"] == pytest.approx(cfg.lr_quats * 0.1)  # ... to lr_anneal_to at the window's end
    assert tr._lrs(1.0)["means"] == tr.lr_means(1.0)  # the positions follow their own decay


def test_a_resumed_run_loads_the_furthest_trained_of_its_saved_states(tmp_path, datasets):
    from worker.gaussians.trainer import CKPT, GOOD, Trainer, _ckpt_save

    scene = _tiny_lego(datasets, n_train=3, n_test=2, factor=0.25)
    cfg = make_config("balanced", FAST)
    tr = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    tr.fresh()
    assert tr._saved_state() is None  # nothing on disk: a fresh start
    (tmp_path / "model").mkdir(exist_ok=True)
    tr.step = 40
    _ckpt_save(tmp_path / "model" / CKPT, tr.state())
    tr.step = 70  # a best evaluation after the last periodic checkpoint, then the job died
    _ckpt_save(tmp_path / "model" / GOOD, tr.state())
    assert tr._saved_state()["step"] == 70
    tr.step = 90
    _ckpt_save(tmp_path / "model" / CKPT, tr.state())
    assert tr._saved_state()["step"] == 90


def test_divergence_returns_to_the_last_best_state_with_halved_learning_rates(tmp_path, datasets):
    from worker.gaussians.trainer import GOOD, Trainer

    scene = _tiny_lego(datasets, n_train=3, n_test=2, factor=0.25)
    cfg = make_config("balanced", {**FAST, "checkpoint_seconds": 5.0, "backoff_db": 3.0, "backoff_max": 2})
    tr = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    tr.fresh()
    tr.elapsed = 10.0
    tr.curve = [{"t": 10.0, "step": 0, "psnr": 20.0, "n_gaussians": tr.n}]
    tr._keep_good(20.0)  # the run's best so far: saved
    assert (tmp_path / "model" / GOOD).exists() and tr.good_t == 10.0
    saved = {k: v.detach().clone() for k, v in tr.params.items()}
    lrs = tr._lrs(0.3)
    # training goes on and the model breaks
    tr.step, tr.elapsed = 50, 30.0
    with torch.no_grad():
        tr.params["means"].add_(1.0)
    tr.curve.append({"t": 30.0, "step": 50, "psnr": 16.5, "n_gaussians": tr.n})
    assert tr._diverged(16.5) and not tr._diverged(17.5) and tr._diverged(float("nan"))
    tr.reset_step = 50  # an opacity reset dips on purpose: nothing before it counts
    assert not tr._diverged(16.5)
    tr.reset_step = 0
    tr.back_off("held-out PSNR fell", 16.5)
    assert torch.equal(tr.params["means"], saved["means"])  # the model returns ...
    assert tr.step == 0 and tr.elapsed == 30.0  # ... the clock does not
    assert tr._lrs(0.3) == pytest.approx({k: 0.5 * v for k, v in lrs.items()})
    assert [p["psnr"] for p in tr.curve] == [20.0]
    rec = tr.backoffs[0]
    assert rec["psnr"] == 16.5 and rec["best_psnr"] == 20.0 and rec["to_step"] == 0 and rec["lr_mult"] == 0.5
    assert [p["step"] for p in rec["dropped"]] == [50]
    # a non-finite loss returns too; past backoff_max returns the run fails with a code
    tr.back_off("loss nan")
    assert tr.lr_mult == 0.25 and len(tr.backoffs) == 2
    with pytest.raises(PipelineError) as e:
        tr.back_off("loss nan")
    assert e.value.code == "TRAINING_DIVERGED" and len(e.value.details["backoffs"]) == 3


def test_compaction_drops_what_the_views_do_not_see_and_keeps_what_they_need(tmp_path, datasets, ext):
    from worker.gaussians.backends import SH_C0
    from worker.gaussians.trainer import Trainer

    scene = _tiny_lego(datasets, n_train=4, n_test=2, factor=0.25)
    cfg = make_config("auto", {**FAST, "compact_db": 0.05, "compact_keep": (0.25, 0.5, 0.75)})
    tr = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    tr.fresh()
    n = tr.n
    # half of the count made invisible (opacity ~0): they add nothing to any view; the held-out views are what
    # the other half shows (plus a little noise), so dropping any of those costs PSNR
    with torch.no_grad():
        tr.params["opacities"][: n // 2] = 2.0
        tr.params["opacities"][n // 2:] = -30.0
    g = torch.Generator().manual_seed(0)
    tr.eval_gt = [torch.from_numpy(tr.render_np(c)) + 0.01 * torch.randn(c.height, c.width, 3, generator=g)
                  for c in tr.eval_cams]
    w = tr.contributions(1.0)
    assert w.shape == (n,) and float(w[n // 2:].abs().max()) < 1e-6 and float(w[: n // 2].max()) > 0
    # the weights are exact: with a flat colour of 0.5 on black, every view's image sums to 0.5 × Σ weights
    cams, _ = tr.views.level(1.0)
    p = {k: v.detach() for k, v in tr.params.items()}
    total = 0.0
    for cam in cams:
        img, _ = B.render({**p, "sh0": torch.zeros_like(p["sh0"])}, B.CamT.from_camera(cam, "cpu"), "cpu",
                          torch.zeros(3), 0)
        total += float(img[..., 0].sum())
    assert float(w.sum()) == pytest.approx(SH_C0 * 2 * total, rel=1e-3)
    # compaction drops the invisible half at no cost (the 25 % try costs more than the bar and is refused)
    before = tr.subset_psnr(scale=1.0)
    elapsed = tr.elapsed
    tr.compact()
    assert tr.compaction["from"] == n and tr.compaction["kept"] == 0.5 and tr.n == n // 2
    assert tr.compaction["cost_db"] < cfg.compact_db and tr.budget == tr.n and tr.elapsed > elapsed
    assert tr.subset_psnr(scale=1.0) == pytest.approx(before, abs=1e-3)
    assert float(tr.contributions(1.0).sum()) == pytest.approx(float(w.sum()), rel=1e-4)  # nothing seen went
    assert tr.opt.m["means"].shape == tr.params["means"].shape
    tr.train_step(0.3)  # the optimizer follows the smaller model
    # a bar nothing meets keeps everything
    import dataclasses

    tr.cfg = dataclasses.replace(cfg, compact_db=1e-9, compact_keep=(0.1,))
    n2 = tr.n
    tr.compact()
    assert tr.compaction["kept"] == 1.0 and tr.n == n2 and tr.compaction["cost_db"] == 0.0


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
    from worker.gaussians.trainer import Trainer

    scene = _tiny_lego(datasets, n_train=3, n_test=1)
    tr = Trainer(scene, tmp_path, make_config("preview", FAST), StageContext(out_dir=tmp_path))
    tr.fresh()
    with torch.no_grad():
        tr.params["opacities"][:] = -20.0
    with pytest.raises(PipelineError) as e:
        tr.densify(0.1)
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
    from worker.gaussians.trainer import grow_stat

    info["means2d"].grad = torch.tensor([[[1.0, 0.0], [0.0, 2.0], [0.0, 0.0], [3.0, 4.0], [0.5, 0.0]]])
    stat = grow_stat(info, types.SimpleNamespace(width=20, height=10))
    assert stat.tolist() == pytest.approx([10.0, 10.0, 0.0, math.hypot(30.0, 20.0), 5.0])

    monkeypatch.setitem(sys.modules, "gsplat", None)  # import gsplat -> ImportError
    with pytest.raises(RuntimeError, match="gsplat"):
        B.render(_params(5), cam, "cuda", torch.ones(3), 0)


def test_known_poses_start_from_triangulated_points(tmp_path, datasets):
    """Known poses, no SfM points: the gaussians start on points triangulated from the training views (the
    budget still comes from pixels); init_points="random" keeps the frustum fog."""
    from worker.gaussians.trainer import Trainer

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

    from worker.gaussians.trainer import Trainer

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
    from worker.gaussians.trainer import Trainer
    from worker.scene import hold_out_validation

    scene = _tiny_lego(datasets, n_train=40, n_test=3)
    cfg = make_config("auto", {"init_points": "random", "init_random": 500})
    held, names = hold_out_validation(scene, cfg.eval_views)
    assert len(names) == 4  # 10 % of 40
    assert {c.name for c in held.val} == set(names)
    assert not set(names) & {c.name for c in held.train} and len(held.train) == 36
    assert [c.name for c in held.test] == [c.name for c in scene.test]
    assert all(c.split != "val" for c in scene.cameras)  # the caller's scene is not touched
    few = _tiny_lego(datasets, n_train=9, n_test=2)  # a 9-view capture gives one view, not a third of them
    assert len(hold_out_validation(few, cfg.eval_views)[1]) == 1
    assert hold_out_validation(_tiny_lego(datasets, n_train=5, n_test=1), cfg.eval_views)[1] == []
    tr = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    assert {c.name for c in tr.eval_cams} == set(names) and tr.val_views == names
    assert not set(names) & {c.name for c in tr.views.cams}
    fixed = Trainer(scene, tmp_path / "b", make_config("balanced", {"init_points": "random"}),
                    StageContext(out_dir=tmp_path))
    assert fixed.val_views == [] and {c.name for c in fixed.eval_cams} <= {c.name for c in scene.test}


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

    from worker.gaussians.trainer import Trainer

    scene = _tiny_lego(datasets, n_train=8, n_test=1)
    cams = []
    for i, c in enumerate(scene.cameras):
        p = tmp_path / f"grey_{i}.png"
        Image.new("RGB", (c.width, c.height), (128, 128, 128)).save(p)
        cams.append(dataclasses.replace(c, image_path=str(p)))
    scene = dataclasses.replace(scene, cameras=cams, background=None)
    tr = Trainer(scene, tmp_path / "run", make_config("balanced", {"init_random": 700}),
                 StageContext(out_dir=tmp_path, threads=1))
    assert tr.init["from"] == "random" and tr.init["points"] == 700
    assert "points triangulated" in tr.init["triangulation"]["reason"]
    tr.fresh()
    assert tr.n == 700


def test_validation_views_wait_for_the_time_check_before_joining_training(tmp_path, datasets):
    """auto's validation views join training at val_rejoin_at, but only once the time check that reads them has
    decided: a run whose check is still to come keeps them held out (fox's check falls at ~0.81 of its time)."""
    from worker.gaussians.trainer import Trainer

    scene = _tiny_lego(datasets, n_train=10, n_test=1, factor=0.5)
    cfg = make_config("auto", {"init_points": "random", "init_random": 500, "min_budget": 1000})
    assert cfg.val_rejoin_at == 0.85 and cfg.sh_prune_at < cfg.val_rejoin_at
    tr = Trainer(scene, tmp_path, cfg, StageContext(out_dir=tmp_path))
    tr.fresh()
    assert tr.val_views and tr.max_seconds < cfg.max_seconds  # the views' time: an estimate still to check
    tr.growth.update(stopped="budget", n=tr.n)
    tr.sh_pruning = {"from": 3, "to": 3}
    assert not tr._rules_done(0.9)
    tr.extension = {"extended": False}
    assert tr._rules_done(0.9)
    # a budget asked for has no check to wait for
    fixed = Trainer(scene, tmp_path / "b", make_config("auto", {"init_points": "random", "max_seconds": 60}),
                    StageContext(out_dir=tmp_path / "b"))
    fixed.fresh()
    fixed.growth.update(stopped="budget", n=fixed.n)
    fixed.sh_pruning = {"from": 3, "to": 3}
    assert fixed._rules_done(0.9)
