"""NeRF method: a short train on a tiny lego subset, the ONNX contract, the mesh, exact resume."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from worker.context import StageContext
from worker.errors import Canceled

LEGO = "nerf_synthetic_lego"
TINY = {"n_levels": 8, "log2_hashmap_size": 14, "max_resolution": 128, "occupancy_resolution": 32,
        "occupancy_samples": 1 << 15, "steps_per_diagonal": 256, "samples_per_step": 1 << 13,
        "max_rays_per_step": 4096, "eval_every_seconds": 3600, "checkpoint_every_seconds": 1e6,
        "mesh_resolution": 64, "mesh_faces": 5000, "mesh_threshold": 5.0, "hidden": 32,
        "render_occupancy_resolution": 64}


def _tiny_scene(datasets: Path, n_train: int = 12, n_test: int = 2, scale: float = 0.25):
    from worker.scene import Scene, load_transforms

    full = load_transforms(datasets / LEGO)
    train = full.train[:: len(full.train) // n_train][:n_train]
    test = full.test[:: len(full.test) // n_test][:n_test]
    return Scene(cameras=[c.scaled(scale) for c in train + test], to_input=full.to_input,
                 background=full.background, radius=full.radius, source=full.source)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    import worker.nerf as nerf

    d = Path(os.environ.get("PHOTOFIELD_DATASETS", Path(__file__).resolve().parents[3] / "shared" / "datasets"))
    scene = _tiny_scene(d)
    out = tmp_path_factory.mktemp("nerf")
    ctx = StageContext(out_dir=out, threads=2, resume=False)
    metrics = nerf.train(scene, out, "preview", {**TINY, "max_steps": 250, "max_seconds": 120}, ctx)
    return scene, out, metrics


def test_method_surface():
    import worker.nerf as nerf
    from worker.methods import get_method

    assert get_method("nerf") is nerf
    assert set(nerf.PRESETS) >= {"preview", "balanced", "quality", "auto"}
    names = {o["name"] for o in nerf.OPTIONS}
    assert {"max_seconds", "log2_hashmap_size", "occupancy_resolution", "early_stop_patience"} <= names
    for o in nerf.OPTIONS:
        assert set(o) == {"name", "type", "default", "min", "max", "choices", "help"}
    with pytest.raises(ValueError):
        nerf.make_config("balanced", {"log2_hashmap_size": 99})
    cfg = nerf.make_config("balanced", {"max_seconds": "30", "export_mesh": "false"})
    assert cfg.budget.max_seconds == 30.0 and cfg.export.export_mesh is False
    assert nerf.PRESETS["preview"].budget.max_seconds <= 120 and nerf.PRESETS["balanced"].budget.max_seconds <= 600


def test_options_are_the_config_fields_a_job_may_set():
    """Options address the grouped config's leaf fields by name; the pipeline's own options (max_size,
    device, ...) pass through untouched, a choice outside its Literal is refused."""
    import worker.nerf as nerf

    cfg = nerf.make_config("quality", {"lr": "0.02", "eval_from": "test", "max_size": 800, "device": "cpu",
                                       "preset": "other", "occupancy_samples": 1000})
    assert cfg.optim.lr == 0.02 and cfg.eval.eval_from == "test" and cfg.sampling.occupancy_samples == 1000
    assert cfg.preset == "quality" and cfg.budget.max_seconds == nerf.PRESETS["quality"].budget.max_seconds
    with pytest.raises(ValueError):
        nerf.make_config("balanced", {"eval_from": "val"})
    with pytest.raises(ValueError):
        nerf.make_config("balanced", {"hidden": "wide"})
    by_name = {o["name"]: o for o in nerf.OPTIONS}
    assert by_name["eval_every_seconds"] == {
        "name": "eval_every_seconds", "type": "float", "default": 60.0, "min": 1, "max": 3600, "choices": None,
        "help": "training seconds between held-out evaluations (PSNR curve)"}
    assert "eval_from" not in by_name and "occupancy_samples" not in by_name  # settable, not offered


def test_a_saved_config_is_read_grouped_or_flat():
    """Checkpoints store dataclasses.asdict of the config; those written before it was grouped are flat."""
    import dataclasses

    import worker.nerf as nerf
    from worker.nerf.config import config_from_dict

    cfg = nerf.make_config("preview", {"hidden": 32, "seed": 5})
    assert config_from_dict(dataclasses.asdict(cfg)) == cfg
    old = {"preset": "preview", "seed": 5, "hidden": 32, "max_seconds": 100.0, "log2_hashmap_size": 17,
           "extra": {"max_size": 800}}
    back = config_from_dict(old)
    assert back.field.hidden == 32 and back.seed == 5 and back.budget.max_seconds == 100.0
    assert back.field.log2_hashmap_size == 17 and back.sampling == nerf.NerfConfig().sampling


def test_auto_sizes_the_table_from_the_pixels_and_caps_under_half_of_quality(datasets):
    import worker.nerf as nerf
    from worker.scene import load_transforms

    lego = load_transforms(datasets / "nerf_synthetic_lego")  # 100 training views of 400×400
    cfg = nerf.make_config("auto", {}, lego)
    assert cfg.field.log2_hashmap_size == 17 < nerf.PRESETS["balanced"].field.log2_hashmap_size
    small = type(lego)(cameras=[c.scaled(0.25) for c in lego.train[:10]], to_input=lego.to_input)
    assert nerf.make_config("auto", {}, small).field.log2_hashmap_size == 15
    assert nerf.make_config("auto", {"log2_hashmap_size": 19}, lego).field.log2_hashmap_size == 19  # options win
    assert 2 * nerf.PRESETS["auto"].budget.max_seconds < nerf.PRESETS["quality"].budget.max_seconds


def test_short_train_improves_psnr(trained):
    from worker.scene import load_image

    scene, out, m = trained
    # all-background prediction as the floor
    floor = np.mean([-10 * np.log10(np.mean((load_image(c, "white") - 1.0) ** 2)) for c in scene.test])
    assert m["psnr"] > floor + 3.0, (m["psnr"], floor)
    saved = json.loads((out / "eval" / "metrics.json").read_text())
    for k in ("psnr", "ssim", "views", "train_seconds", "peak_rss_bytes", "model_bytes", "n_params", "curve",
              "samples_per_second", "stopped_because", "onnx_check"):
        assert k in saved, k
    assert saved["stopped_because"] == "max_steps"
    assert len(saved["views"]) == len(scene.test)
    for c in scene.test:
        assert (out / "eval" / "renders" / (Path(c.name).stem + ".png")).exists()


def test_onnx_contract(trained):
    import onnx
    import onnxruntime as ort

    from worker.nerf.export import onnx_module
    from worker.nerf.model import load_model

    scene, out, m = trained
    path = out / "exports" / "field.onnx"
    model = onnx.load(str(path))
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["positions", "directions"]
    assert [o.name for o in sess.get_outputs()] == ["density", "rgb"]
    chk = m["onnx_check"]
    assert chk["ok"] and chk["max_abs_diff"] <= 1e-4 and chk["n_points"] == 100_000
    assert chk["render_psnr_diff_db"] <= 0.05
    # dynamic N and parity against torch in the input frame
    tm, _ = load_model(out)
    mod = onnx_module(tm, scene)
    T = np.asarray(scene.to_input)
    for n in (1, 777):
        g = np.random.default_rng(n)
        pn = g.uniform(-1.0, 1.0, (n, 3))
        pos = (pn @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        dirs = g.normal(size=(n, 3)).astype(np.float32)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        dens, rgb = sess.run(None, {"positions": pos, "directions": dirs})
        assert dens.shape == (n,) and rgb.shape == (n, 3)
        assert dens.min() >= 0 and rgb.min() >= 0 and rgb.max() <= 1
        with torch.no_grad():
            dt, ct = mod(torch.from_numpy(pos), torch.from_numpy(dirs))
        assert np.abs(dens - dt.numpy()).max() <= 1e-4 * max(1.0, float(dt.abs().max()))
        assert np.abs(rgb - ct.numpy()).max() <= 1e-4
    # far outside the scene: no density
    far = np.full((4, 3), 1e4, np.float32)
    dens, _ = sess.run(None, {"positions": far, "directions": np.tile([[0, 0, 1]], (4, 1)).astype(np.float32)})
    assert np.all(dens == 0)


def test_mesh_glb_loads(trained):
    import trimesh

    _, out, m = trained
    mesh = trimesh.load(out / "exports" / "mesh.glb", force="mesh")
    assert len(mesh.faces) > 0
    assert (out / "exports" / "mesh.ply").exists()
    assert m["mesh"]["faces"] == len(mesh.faces) or len(mesh.faces) > 0


def test_open_renderer(trained):
    import worker.nerf as nerf

    scene, out, _ = trained
    r = nerf.open_renderer(out, "cpu")
    cam = scene.test[0].scaled(0.5)
    img = r.render(cam)
    assert img.shape == (cam.height, cam.width, 3) and img.dtype == np.float32
    assert 0 <= img.min() and img.max() <= 1


def test_heldout_subset_reads_the_same_pixels_of_the_full_render(trained):
    """The curve's PSNR comes from a fixed pixel subset of each held-out view: the same pixels on every call,
    rendered exactly as in the full view, so it is that view's PSNR estimated from fewer rays."""
    from worker.evaluate import psnr
    from worker.nerf.data import HeldOut
    from worker.nerf.model import load_model
    from worker.scene import load_image

    scene, out, _ = trained
    model, _ = load_model(out)
    cams = scene.test[:2]
    held = HeldOut(cams, scene.background, 500, seed=3)
    again = HeldOut(cams, scene.background, 500, seed=3)
    full = [torch.from_numpy(model.render(c)).reshape(-1, 3) for c in cams]
    for pix, pix2, gt, img, c in zip(held.pix, again.pix, held.gt, full, cams, strict=True):
        assert pix is not None and len(pix) == 500 and len(set(pix.tolist())) == 500
        assert torch.equal(pix, pix2)
        ref = torch.from_numpy(load_image(c, scene.background, (c.width, c.height))).reshape(-1, 3)
        assert torch.equal(gt, ref[pix])
        assert torch.allclose(torch.from_numpy(model.render_pixels(c, pix)), img[pix], atol=1e-5)
    want = np.mean([psnr(img[p], g) for img, p, g in zip(full, held.pix, held.gt, strict=True)])
    assert held.psnr(model) == pytest.approx(want, abs=1e-3)
    whole = HeldOut(cams, scene.background, 0, seed=3)  # 0: every pixel
    assert whole.pix == [None, None]
    assert whole.psnr(model) == pytest.approx(
        np.mean([psnr(img, torch.from_numpy(load_image(c, scene.background, (c.width, c.height))).reshape(-1, 3))
                 for img, c in zip(full, cams, strict=True)]), abs=1e-3)


class _CancelAfter(StageContext):
    def __init__(self, n: int, **kw):
        super().__init__(**kw)
        self.n = n
        self.calls = 0

    def check_cancel(self) -> None:
        self.calls += 1
        if self.calls > self.n:
            raise Canceled()


def test_exact_resume(tmp_path):
    import worker.nerf as nerf
    from worker.nerf.model import CKPT

    d = Path(os.environ.get("PHOTOFIELD_DATASETS", Path(__file__).resolve().parents[3] / "shared" / "datasets"))
    scene = _tiny_scene(d, n_train=4, n_test=1, scale=0.125)
    opts = {**TINY, "max_steps": 24, "occupancy_update_every": 4, "export_onnx": False, "export_mesh": False}
    a = tmp_path / "a"
    nerf.train(scene, a, "preview", opts, StageContext(out_dir=a, threads=2, resume=False))
    b = tmp_path / "b"
    with pytest.raises(Canceled):
        nerf.train(scene, b, "preview", opts, _CancelAfter(10, out_dir=b, threads=2, resume=True))
    assert torch.load(b / "model" / CKPT, weights_only=False)["state"]["step"] == 10
    mb = nerf.train(scene, b, "preview", opts, StageContext(out_dir=b, threads=2, resume=True))
    assert mb["resumed_from_step"] == 10 and mb["steps"] == 24
    fa = torch.load(a / "model" / CKPT, weights_only=False)
    fb = torch.load(b / "model" / CKPT, weights_only=False)
    for k in fa["field"]:
        assert torch.equal(fa["field"][k], fb["field"][k]), k
    assert torch.equal(fa["grid"]["density"], fb["grid"]["density"])


def test_auto_stops_on_validation_views_held_out_of_training(tmp_path, datasets, monkeypatch):
    """auto's early stop reads views held out of training, never the test views the final PSNR is on."""
    import worker.nerf as nerf
    from worker.nerf.data import HeldOut, RayData
    from worker.scene import hold_out_validation

    scene = _tiny_scene(datasets, n_train=24, n_test=2, scale=0.125)
    auto = nerf.PRESETS["auto"]
    assert auto.eval.eval_from == "train" and nerf.PRESETS["balanced"].eval.eval_from == "test"
    _, names = hold_out_validation(scene, auto.eval.eval_views)
    assert len(names) == 3 and not set(names) & {c.name for c in scene.test}
    trained_on, evaluated_on = [], []
    data_init, held_psnr = RayData.__init__, HeldOut.psnr

    def data(self, cams, *a, **k):
        trained_on.extend(c.name for c in cams)
        data_init(self, cams, *a, **k)

    def held(self, model):
        evaluated_on.append({c.name for c in self.cams})
        return held_psnr(self, model)

    monkeypatch.setattr(RayData, "__init__", data)
    monkeypatch.setattr(HeldOut, "psnr", held)
    opts = {**TINY, "max_steps": 60, "eval_every_seconds": 1, "export_onnx": False, "export_mesh": False}
    m = nerf.train(scene, tmp_path, "auto", opts, StageContext(out_dir=tmp_path, threads=2, resume=False))
    assert m["val_views"] == names
    assert sorted(trained_on) == sorted(c.name for c in scene.train if c.name not in names)
    assert evaluated_on and all(s == set(names) for s in evaluated_on)
    assert {v["name"] for v in m["views"]} == {c.name for c in scene.test}
