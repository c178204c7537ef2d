"""The field's space (bounded cube or contracted scene), the occupancy grid baked for rendering, the choice of
space from the scene, and the ONNX contract of a contracted field."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from worker.nerf import kernels
from worker.nerf.space import Space, aabb_intersect, contract, fit_radius, uncontract


def _points(n=5000, seed=0):
    g = torch.Generator().manual_seed(seed)
    # inside the unit cube, just beyond it, and far away (up to ~1e4)
    return torch.randn(n, 3, generator=g) * torch.exp(torch.rand(n, 1, generator=g) * 9 - 2)


def test_contraction_round_trip_inside_and_beyond():
    y = _points().double()
    c = contract(y)
    n = y.abs().amax(1)
    assert (c.abs().amax(1) < 2).all()
    inside = n <= 1
    assert inside.any() and (~inside).any() and (n > 1000).any()
    assert torch.equal(c[inside], y[inside])  # identity inside the unit cube
    back = uncontract(c)
    assert torch.allclose(back, y, rtol=1e-9, atol=1e-12)
    # contracted norm 2 - 1/n beyond: monotone in distance, continuous at the unit cube's faces
    assert torch.allclose(c[~inside].abs().amax(1), 2 - 1 / n[~inside])


@pytest.mark.parametrize("kind", ["bounded", "contracted"])
def test_to_unit_and_back(kind):
    sp = Space(kind, 1.7)
    p = _points(seed=1)
    if kind == "bounded":
        p = p.clamp(-1.69, 1.69)
    x01 = sp.to_unit(p.double())
    assert x01.min() >= 0 and x01.max() <= 1
    assert torch.allclose(sp.from_unit(x01), p.double(), rtol=1e-9, atol=1e-9)
    near = p.abs().amax(1) < 10 * sp.radius  # in float32 too, where the field has resolution to spare
    assert torch.allclose(sp.from_unit(sp.to_unit(p[near])), p[near], rtol=1e-4, atol=1e-5)
    if kind == "contracted":  # the linear inner cube is half of grid space
        inner = p.abs().amax(1) <= 1.7
        assert torch.allclose((x01[inner] * 2 - 1) * sp.scale, p[inner].double(), atol=1e-9)


def test_bounded_space_is_the_former_cube():
    """A bounded scene samples as before: x01 = (p + b) / 2b clamped, the cube's ray range, the lattice."""
    b = 1.5
    sp = Space("bounded", b)
    p = _points(seed=2)
    assert torch.equal(sp.to_unit(p), ((p + b) / (2 * b)).clamp(0, 1))
    g = torch.Generator().manual_seed(3)
    o = torch.nn.functional.normalize(torch.randn(300, 3, generator=g), dim=1) * 4
    d = torch.nn.functional.normalize(-o + torch.randn(300, 3, generator=g) * 0.4, dim=1)
    t0, t1 = sp.ray_range(o, d, 64)
    r0, r1 = aabb_intersect(o, d, b)
    assert torch.equal(t0, r0) and torch.equal(t1, r1)
    occ = torch.rand(32, 32, 32, generator=g) > 0.6
    dt = 2 * math.sqrt(3) * b / 256
    a = kernels.march(o, d, t0, t1, occ, sp.scale, dt, 4096, sp.mode, 0.0)
    ref = kernels._march_lattice_torch(o, d, t0, t1, occ, b, dt, 4096)
    assert torch.equal(a[0], ref[0]) and torch.equal(a[3], ref[2]) and torch.allclose(a[1], ref[1], atol=1e-5)
    assert torch.all(a[2] == dt)


def test_scene_model_from_the_scene(datasets):
    from worker.nerf.config import make_config
    from worker.nerf.model import Model, scene_space
    from worker.scene import Camera, Scene, load_transforms

    lego = load_transforms(datasets / "nerf_synthetic_lego")
    sp = scene_space(lego)
    assert sp == Space("bounded", float(lego.radius))
    m = Model(make_config("preview", {"n_levels": 4, "log2_hashmap_size": 12}), sp, 64, "cpu", (1.0, 1.0, 1.0))
    assert m.dt == pytest.approx(2 * math.sqrt(3) * lego.radius / 512) and m.cone == 0.0
    assert scene_space(lego, "contracted").kind == "contracted"
    # real photos (no fixed background): contracted around the cameras, points far out do not shrink it
    cams = [Camera(f"c{i}", "", 64, 48, 50, 50, 32, 24,
                   np.vstack([np.hstack([np.eye(3), [[3 * math.cos(i)], [3 * math.sin(i)], [0.5]]]),
                              [[0, 0, 0, 1]]]).tolist()) for i in range(8)]
    pts = np.concatenate([np.random.default_rng(0).normal(size=(200, 3)), np.full((20, 3), 50.0)])
    real = Scene(cameras=cams, points=pts.astype(np.float32), background=None, radius=3.0)
    sp = scene_space(real)
    centres = np.stack([c.c2w_np[:3, 3] for c in cams])
    assert sp.kind == "contracted" and sp.radius == pytest.approx(1.1 * np.abs(centres).max())
    assert scene_space(real, "bounded") == Space("bounded", 3.0)
    # a forward-facing walk: the points' median lies beyond the cameras
    assert fit_radius(np.zeros((3, 3)), np.full((10, 3), 7.0)) == 7.0


def _sphere_density(x01, value=50.0):
    """A ball of density `value` of radius 0.2 at the cube's centre, 0 elsewhere."""
    return torch.where((x01 - 0.5).norm(dim=1) < 0.2, value, 0.0)


def _shell_density(x01):
    """A thin spherical shell (radius 0.25, 0.02 thick) of density 3: most of its coarse cells are empty."""
    return torch.where(((x01 - 0.5).norm(dim=1) - 0.25).abs() < 0.01, 3.0, 0.0)


@pytest.mark.parametrize("kind", ["bounded", "contracted"])
def test_baked_grid_keeps_every_occupied_cell_and_drops_empty_ones(kind):
    from worker.nerf.render import OccupancyGrid

    sp = Space(kind, 1.0)
    grid = OccupancyGrid(16, sp, 1.0)
    for s in range(8):
        grid.update(_shell_density, 16**3, torch.Generator().manual_seed(s), decay=1.0)
    fine = grid.baked(_shell_density, 64)
    assert fine.occ.shape == (64,) * 3
    c = (torch.stack(torch.meshgrid(*[torch.arange(64)] * 3, indexing="ij"), -1).reshape(-1, 3).float() + 0.5) / 64
    inside = (_shell_density(c) > 0).reshape(64, 64, 64)
    coarse = grid.occ.repeat_interleave(4, 0).repeat_interleave(4, 1).repeat_interleave(4, 2)
    assert coarse[inside].float().mean() > 0.8
    assert fine.occ[inside & coarse].all()  # conservative inside the training grid's cells
    assert fine.occupied_fraction() < 0.6 * grid.occupied_fraction()  # and finer than the training grid
    assert fine.space == sp


def test_render_with_the_baked_grid_matches_the_training_grid():
    """Rendering through the baked grid gives the image of the training grid with fewer samples."""
    from worker.nerf.render import OccupancyGrid, render_rays_infer

    sp = Space("bounded", 1.0)
    dens = _shell_density  # rays go through it: every sample counts
    grid = OccupancyGrid(16, sp, 1.0)
    for s in range(8):  # a training grid that knows the shell
        grid.update(dens, 16**3, torch.Generator().manual_seed(s), decay=1.0)
    fine = grid.baked(dens, 128)

    def field(x01, dirs):
        return dens(x01), (x01 * 0.8 + 0.1).clamp(0, 1)

    g = torch.Generator().manual_seed(4)
    o = torch.nn.functional.normalize(torch.randn(2000, 3, generator=g), dim=1) * 3
    d = torch.nn.functional.normalize(-o + torch.randn(2000, 3, generator=g) * 0.15, dim=1)
    bg = torch.ones(3)
    dt = 2 * math.sqrt(3) / 512
    a, na = render_rays_infer(field, o, d, grid, dt, bg, t_thresh=1e-4)
    b, nb = render_rays_infer(field, o, d, fine, dt, bg, t_thresh=1e-4)
    assert nb < 0.5 * na
    assert (a - b).abs().max() < 2e-3


def test_onnx_contract_of_a_contracted_field(tmp_path, datasets):
    """field.onnx of a contracted field: the same names, dynamic N, density >= 0 and rgb in [0,1] everywhere
    (far points too: the contraction is in the graph), parity with torch."""
    import onnxruntime as ort

    from worker.nerf.config import make_config
    from worker.nerf.export import export_onnx, onnx_module
    from worker.nerf.model import Model
    from worker.scene import load_transforms

    scene = load_transforms(datasets / "nerf_synthetic_lego")
    cfg = make_config("preview", {"n_levels": 6, "log2_hashmap_size": 12, "hidden": 32})
    m = Model(cfg, Space("contracted", 2.0), 128, "cpu", None)
    with torch.no_grad():  # a field with structure, not the near-zero initial table
        m.field.table.normal_(0, 0.5, generator=torch.Generator().manual_seed(0))
    chk = export_onnx(m, scene, tmp_path / "field.onnx", n_check=20_000, render_check=False)
    assert chk["ok"] and chk["max_abs_diff"] <= 1e-4, chk
    sess = ort.InferenceSession(str(tmp_path / "field.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["positions", "directions"]
    assert [o.name for o in sess.get_outputs()] == ["density", "rgb"]
    mod = onnx_module(m, scene)
    T = np.asarray(scene.to_input)
    for n in (1, 513):
        g = np.random.default_rng(n)
        pn = g.normal(size=(n, 3)) * np.exp(g.uniform(-1, 6, (n, 1)))  # near and far (normalised frame)
        pos = (pn @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        dirs = g.normal(size=(n, 3)).astype(np.float32)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        dens, rgb = sess.run(None, {"positions": pos, "directions": dirs})
        assert dens.shape == (n,) and rgb.shape == (n, 3)
        assert np.isfinite(dens).all() and dens.min() >= 0 and rgb.min() >= 0 and rgb.max() <= 1
        with torch.no_grad():
            dt_, ct = mod(torch.from_numpy(pos), torch.from_numpy(dirs))
        assert np.abs(dens - dt_.numpy()).max() <= 1e-4 * max(1.0, float(dt_.abs().max()))
        assert np.abs(rgb - ct.numpy()).max() <= 1e-4


def test_mesh_box_of_a_contracted_field_is_the_inner_cube():
    from worker.nerf.export import mesh_box

    occ = torch.ones(32, 32, 32, dtype=torch.bool)  # the background shell occupied too
    lo, hi = mesh_box(occ, Space("contracted", 2.0))
    assert torch.allclose(lo, torch.full((3,), -2.0)) and torch.allclose(hi, torch.full((3,), 2.0))
    lo, hi = mesh_box(occ, Space("bounded", 1.5))
    assert torch.allclose(lo, torch.full((3,), -1.5)) and torch.allclose(hi, torch.full((3,), 1.5))
