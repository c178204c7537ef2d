"""What the trainer takes the photos to show (the `images` group): masks honoured in the loss, a random
background behind alpha, per-image appearance learnt in training only and the held-out protocol that scores
it, the background sphere exported and rendered, and the culling of gaussians no view vouches for.

Behaviour only, never timings."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from tests.gaussians.test_training import FAST, _tiny_lego
from worker.context import StageContext
from worker.evaluate import fit_split, masked_psnr
from worker.gaussians import culling, train
from worker.gaussians.appearance import Appearance
from worker.gaussians.config import make_config
from worker.gaussians.trainer import Trainer
from worker.scene import Camera, Scene, load_image, load_mask

FULL_RES = {"res_schedule": ((0.0, 1.0),), "ssim_weight": 0.0, "ssim_from_frac": 0.0}


def _as_photos(scene: Scene, folder: Path, noise_outside: bool = False, gain: dict[int, tuple] | None = None
               ) -> Scene:
    """The scene's views written as RGB files plus mask files from their alpha (binary), optionally with
    noise where the mask is 0 or a per-view colour gain."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    cams = []
    for i, c in enumerate(scene.cameras):
        rgb = load_image(c, "white", (c.width, c.height))
        m = (load_mask(c, (c.width, c.height))[..., 0] > 0.5).astype(np.float32)
        if noise_outside:
            rgb = np.where(m[..., None] > 0, rgb, rng.uniform(0, 1, rgb.shape).astype(np.float32))
        if gain and i in gain:
            rgb = np.clip(rgb * np.asarray(gain[i], np.float32), 0, 1)
        img, mask = folder / f"{i:03d}.png", folder / f"{i:03d}.mask.png"
        cv2.imwrite(str(img), (rgb[..., ::-1] * 255 + 0.5).astype(np.uint8))
        cv2.imwrite(str(mask), (m * 255).astype(np.uint8))
        cams.append(replace(c, name=f"{i:03d}.png", image_path=str(img), mask_path=str(mask)))
    return replace(scene, cameras=cams)


def _run(scene: Scene, out: Path, **opts):
    ctx = StageContext(out_dir=out, threads=1, resume=False)
    tr = Trainer(scene, out, make_config("preview", {**FAST, "export_mesh": False, **FULL_RES, **opts}), ctx)
    m = tr.run()
    return tr, m


@pytest.fixture(scope="module")
def lego(datasets):
    return _tiny_lego(datasets, n_train=8, n_test=2)


def test_masked_out_pixels_do_not_count(tmp_path, lego):
    clean = _as_photos(lego, tmp_path / "clean")
    noisy = _as_photos(lego, tmp_path / "noisy", noise_outside=True)
    a, ma = _run(clean, tmp_path / "a", max_steps=60)
    b, _ = _run(noisy, tmp_path / "b", max_steps=60)
    assert ma["images"]["masks"] == "loss"
    for k in a.params:  # what lies outside the masks changed nothing
        assert torch.equal(a.params[k], b.params[k]), k
    c, mc = _run(noisy, tmp_path / "c", max_steps=60, masks="off")
    assert mc["images"]["masks"] == "off"
    assert not torch.equal(a.params["sh0"], c.params["sh0"])  # the control: without masks the noise is fit
    assert ma["images"]["psnr_masked"] is not None and "psnr_masked" in ma["views"][0]


def test_prune_masked_drops_what_only_masked_out_pixels_see(tmp_path, lego):
    scene = _as_photos(lego, tmp_path / "p")
    tr, m = _run(scene, tmp_path / "run", max_steps=120, prune_masked=True, init_random=3000)
    assert m["images"]["prune_masked"] and m["images"]["culled"]["masked"] > 0
    cams = tr.views.level(1.0)[0]
    out = culling.outside_masks(tr.params["means"].detach(), cams, tr.views.masks(1.0))
    assert int(out.sum()) <= 0.02 * tr.n  # only what the last round of growth added since


def test_random_background_leaves_less_opacity_outside_the_object(tmp_path, lego):
    """Behind white, white fog outside the object costs nothing; behind a new colour each step it does."""
    from worker.gaussians.backends import CamT, render

    outside = {}
    small = replace(lego, cameras=[c.scaled(0.5) for c in lego.cameras])  # 50 px: many steps, cheaply
    for bg in ("white", "random"):
        # fog everywhere to start from: behind white it may turn white; behind random colours it must go
        tr, m = _run(small, tmp_path / bg, max_steps=800, background=bg, init_points="random", init_opacity=0.5,
                     init_extent=1.0, init_random=2000)
        assert m["background"] == bg
        vals = []
        for c in tr.views.level(1.0)[0]:
            seen = [render(tr.params, CamT.from_camera(c), "cpu", torch.full((3,), v), 0)[0].detach()
                    for v in (0.0, 1.0)]
            alpha = 1.0 - (seen[1] - seen[0]).mean(-1)  # the render's opacity: what the background shows through
            mask = torch.from_numpy(load_mask(c, (c.width, c.height)))[..., 0]
            vals.append(float(alpha[mask < 0.5].mean()))
        outside[bg] = float(np.mean(vals))
    assert outside["random"] < 0.5 * outside["white"], outside


def test_appearance_learns_a_views_exposure_and_stays_out_of_renders(tmp_path, lego):
    scene = _as_photos(lego, tmp_path / "g", gain={0: (0.6, 0.6, 0.6)})
    scene = replace(scene, background=None)  # photos: appearance on by default
    tr, m = _run(scene, tmp_path / "run", max_steps=200, masks="off", background_model="off", prune_near="off",
                 background="white", appearance_lr=1e-2)
    assert m["images"]["appearance"]
    gains = [float(torch.diagonal(a.detach()).mean()) for a in tr.appearance.A]
    assert gains[0] < min(gains[1:]) - 0.1, gains  # the dark view's transform darkens
    assert all(abs(g - 1) < 0.1 for g in gains[1:])
    assert {"psnr_right", "psnr_right_fit"} <= set(m["images"])
    assert "psnr_right_fit" in m["views"][0]
    # renders (evaluation, exports, the viewer) never see a transform: changing them all changes no render
    cam = scene.test[0]
    before = tr.render_np(cam)
    with torch.no_grad():
        for a in tr.appearance.A:
            a.mul_(0.5)
    assert np.array_equal(tr.render_np(cam), before)


def test_appearance_penalty_pulls_towards_identity():
    app = Appearance(2, lr=0.05, reg=1.0)
    with torch.no_grad():
        app.A[1].mul_(1.5)
        app.b[1].add_(0.2)
    assert float(app.penalty(0)) == 0.0 and float(app.penalty(1)) > 0
    for _ in range(200):
        app.penalty(1).backward()
        app.step()
    assert float(app.penalty(1)) < 1e-3
    assert torch.equal(app.A[0], torch.eye(3))  # a view not stepped does not move


def test_fit_split_scores_the_right_half_with_and_without_the_left_half_fit():
    rng = np.random.default_rng(0)
    gt = torch.from_numpy(rng.uniform(0.1, 0.7, (32, 48, 3)).astype(np.float32))
    dark = gt * torch.tensor([0.5, 0.6, 0.7]) + 0.05  # the render of a view taken at another exposure
    s = fit_split(dark, gt)
    assert s["psnr_right_fit"] > s["psnr_right"] + 20
    same = fit_split(gt, gt)
    assert same["psnr_right_fit"] > 60


def test_masked_psnr_reads_only_the_mask():
    gt = torch.zeros(8, 8, 3)
    pred = gt.clone()
    pred[:, 4:] = 1.0  # wrong only where the mask is 0
    mask = torch.zeros(8, 8, 1)
    mask[:, :4] = 1
    assert masked_psnr(pred, gt, mask) == float("inf")
    assert masked_psnr(pred, gt, torch.zeros(8, 8, 1)) is None


def test_background_sphere_is_trained_exported_and_rendered(tmp_path, lego):
    from worker.gaussians import open_renderer

    scene = replace(lego, background=None)
    out = tmp_path / "run"
    m = train(scene, out, "preview", {**FAST, **FULL_RES, "max_steps": 60, "export_mesh": False,
                                      "background_model": "sphere", "background_points": 600},
              StageContext(out_dir=out, threads=1, resume=False))
    sphere = m["sizing"]["background_sphere"]
    assert sphere["points"] == 600
    from worker.gaussians.export import read_ply

    v = read_ply(out / "exports" / "splat.ply")
    xyz = np.stack([v["x"], v["y"], v["z"]], 1)
    T = np.linalg.inv(np.asarray(scene.to_input))  # the exports are in the input frame
    r = np.linalg.norm(xyz @ T[:3, :3].T + T[:3, 3], axis=1)
    far = r > 0.5 * sphere["radius"]
    assert far.sum() > 300  # most of the sphere survives training and is exported
    img = open_renderer(out).render(scene.test[0])  # the viewer's renderer draws the sphere behind the object
    assert float(np.asarray(img).mean()) > 0.05


def test_near_culling_and_mask_culling_on_known_points():
    eye = np.eye(4)
    cam = Camera("a", "", 64, 64, 64.0, 64.0, 32.0, 32.0, eye.tolist())  # at the origin, looking down +z
    means = torch.tensor([[0.0, 0.0, 0.05], [0.0, 0.0, 2.0], [0.0, 0.0, -1.0], [0.9, 0.0, 2.0]])
    near = culling.before_near(means, [cam], [0.5])
    assert near.tolist() == [True, False, False, False]
    mask = torch.zeros(64, 64, 1)
    mask[:, :40] = 1  # the right strip is masked out: x = 0.9 at z = 2 lands at u = 60.8
    out = culling.outside_masks(means, [cam], [mask])
    assert out.tolist() == [False, False, False, True]
    pts = np.stack([np.zeros(100), np.zeros(100), np.linspace(1.0, 3.0, 100)], 1)
    assert culling.near_planes(pts, [cam])[0] == pytest.approx(0.5 * np.percentile(pts[:, 2], 1.0))
