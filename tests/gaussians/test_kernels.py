"""The CPU rasterizer against the pure-torch reference (images and gradients), binning, windows, tile masks,
the scaled dilation, the extension's build lock, pose corrections and the Adam kernel.

Behaviour only, never timings. The native extension is compiled once and cached (~/.cache/photofield)."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from worker.gaussians import backends as B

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


