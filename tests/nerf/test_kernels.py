"""Native NeRF kernels against their pure-torch references: values and gradients."""

import pytest
import torch

from worker.nerf import kernels
from worker.nerf.field import level_layout, sh_encode

ext = kernels.native()
pytestmark = pytest.mark.skipif(ext is None, reason=f"native kernels unavailable: {kernels._FAILED}")


def test_hash_encode_forward_and_backward_match_torch():
    torch.manual_seed(0)
    res, offs = level_layout(6, 12, 8, 300)  # dense and hashed levels
    assert any((r + 1) ** 3 > offs[i + 1] - offs[i] for i, r in enumerate(res))
    assert any((r + 1) ** 3 <= offs[i + 1] - offs[i] for i, r in enumerate(res))
    table = (torch.randn(offs[-1], 2) * 0.1).requires_grad_()
    x = torch.rand(4003, 3)  # not a multiple of the kernel's 8-point blocks
    x[:10] = torch.tensor([0.0, 1.0, 0.5])  # cube faces
    a = kernels.hash_encode_torch(x, table, offs, res)
    b = kernels.hash_encode_native(x, table, torch.tensor(offs), torch.tensor(res))
    assert torch.allclose(a, b, atol=1e-6)
    g = torch.randn_like(a)
    (ga,) = torch.autograd.grad(a, table, g)
    (gb,) = torch.autograd.grad(b, table, g)
    assert torch.allclose(ga, gb, atol=1e-5)


def _rays(n=200, seed=0):
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g)
    o = o / o.norm(dim=1, keepdim=True) * 3
    d = -o + torch.randn(n, 3, generator=g) * 0.5
    return o.contiguous(), (d / d.norm(dim=1, keepdim=True)).contiguous()


@pytest.mark.parametrize("cap", [10_000, 7])
def test_march_matches_dense_reference(cap):
    o, d = _rays()
    occ = torch.rand(16, 16, 16, generator=torch.Generator().manual_seed(1)) > 0.7
    tmin, tmax = torch.full((200,), 1.0), torch.full((200,), 5.0)
    c1, t1, dt1, r1, n1 = kernels.march_torch(o, d, tmin, tmax, occ, 1.5, 0.01, cap)
    c2, t2, dt2, r2, n2 = ext.march(o, d, tmin, tmax, occ, 1.5, 0.01, cap, 0, 0.0, [])
    assert torch.equal(c1, c2) and c1.sum() > 0
    assert torch.equal(r1, r2)
    assert torch.allclose(t1, t2, atol=1e-5)
    assert torch.all(dt2 == 0.01) and torch.equal(dt1, dt2)
    if cap < 100:
        capped = c2 == cap
        assert torch.allclose(n1[capped], n2[capped], atol=1e-5)


@pytest.mark.parametrize("mode,cone,cap", [(1, 0.0, 10_000), (1, 1 / 64, 10_000), (0, 1 / 64, 10_000), (1, 1 / 64, 5)])
def test_march_with_growing_steps_matches_reference(mode, cone, cap):
    """Contracted space (steps n^2 beyond the inner cube) and cone stepping: the native kernel against the
    step-by-step reference; steps never shrink below dt, samples go forward along each ray."""
    g = torch.Generator().manual_seed(2)
    o = torch.randn(150, 3, generator=g) * 0.8
    d = torch.nn.functional.normalize(torch.randn(150, 3, generator=g), dim=1)
    G = 16
    occ = torch.rand(G, G, G, generator=g) > 0.5
    scale, dt = 2.0, 0.02
    tmin = torch.full((150,), 0.05)
    tmax = torch.full((150,), 40.0 if mode == 1 else 3.0)
    c1, t1, dt1, r1, n1 = kernels.march_torch(o, d, tmin, tmax, occ, scale, dt, cap, mode, cone)
    c2, t2, dt2, r2, n2 = ext.march(o, d, tmin, tmax, occ, scale, dt, cap, mode, cone, [])
    assert torch.equal(c1, c2) and c1.sum() > 0
    assert torch.equal(r1, r2)
    assert torch.allclose(t1, t2, rtol=1e-5, atol=1e-5) and torch.allclose(dt1, dt2, rtol=1e-5, atol=1e-6)
    assert torch.allclose(n1, n2, rtol=1e-5, atol=1e-5)
    assert dt2.min() >= dt * (1 - 1e-6)
    if mode == 1 and cap > 100:
        assert dt2.max() > 10 * dt  # the far shell is sampled sparsely
    same = r2[1:] == r2[:-1]
    assert torch.all(t2[1:][same] > t2[:-1][same])


def test_march_skips_with_mips_to_the_same_lattice_samples():
    """Coarser grids only let the marcher skip larger empty cells: on the lattice, the same samples."""
    o, d = _rays(400, seed=5)
    g = torch.Generator().manual_seed(6)
    occ = torch.zeros(64, 64, 64, dtype=torch.bool)
    occ[20:40, 24:30, 10:50] = torch.rand(20, 6, 40, generator=g) > 0.5  # sparse, like a trained scene's
    tmin, tmax = torch.full((400,), 1.0), torch.full((400,), 5.0)
    mips = kernels.occupancy_mips(occ)
    assert [m.shape[0] for m in mips] == [16] and mips[0].sum() < occ.numel() // 64
    a = ext.march(o, d, tmin, tmax, occ, 1.5, 0.005, 10_000, 0, 0.0, [])
    b = ext.march(o, d, tmin, tmax, occ, 1.5, 0.005, 10_000, 0, 0.0, mips)
    assert a[0].sum() > 0
    for x, y in zip(a[:4], b[:4], strict=True):
        assert torch.equal(x, y)
    assert torch.all(a[4] >= tmax) and torch.all(b[4] >= tmax)  # both past the end (a larger skip goes further)


def test_weights_infer_matches_torch():
    torch.manual_seed(2)
    counts = torch.randint(0, 30, (200,))
    S = int(counts.sum())
    sigma, dts, T = torch.rand(S) * 40, torch.rand(S) * 0.02, torch.rand(200)
    assert torch.allclose(ext.weights_infer(sigma, dts, counts, T), kernels.weights_infer_torch(sigma, dts, counts, T),
                          atol=1e-6)


def test_composite_forward_backward_match_torch():
    torch.manual_seed(0)
    counts = torch.randint(0, 40, (300,))
    S = int(counts.sum())
    sigma = (torch.rand(S) * 30).requires_grad_()
    rgb = torch.rand(S, 3).requires_grad_()
    dts = torch.rand(S) * 0.02
    ca, oa = kernels.composite_torch(sigma, rgb, dts, counts)
    cb, ob = kernels._CompositeFn.apply(sigma, rgb, dts, counts, 0.0)
    assert torch.allclose(ca, cb, atol=1e-5) and torch.allclose(oa, ob, atol=1e-5)
    gc, go = torch.randn_like(ca), torch.randn_like(oa)
    g1 = torch.autograd.grad((ca * gc).sum() + (oa * go).sum(), [sigma, rgb])
    g2 = torch.autograd.grad((cb * gc).sum() + (ob * go).sum(), [sigma, rgb])
    assert torch.allclose(g1[0], g2[0], atol=1e-5)
    assert torch.allclose(g1[1], g2[1], atol=1e-5)


def test_composite_infer_carries_state_like_one_pass():
    torch.manual_seed(1)
    counts = torch.randint(1, 30, (100,))
    S = int(counts.sum())
    sigma, rgb, dts = torch.rand(S) * 20, torch.rand(S, 3), torch.full((S,), 0.01)
    ref_c, ref_o = kernels.composite_torch(sigma, rgb, dts, counts)
    # split every ray's samples in two rounds
    first = counts // 2
    second = counts - first
    starts = torch.cumsum(counts, 0) - counts
    idx1 = torch.cat([torch.arange(s, s + f) for s, f in zip(starts.tolist(), first.tolist(), strict=True)])
    idx2 = torch.cat([torch.arange(s + f, s + c) for s, f, c in zip(starts.tolist(), first.tolist(), counts.tolist(),
                                                                   strict=True)])
    T, color = torch.ones(100), torch.zeros(100, 3)
    ext.composite_infer(sigma[idx1].contiguous(), rgb[idx1].contiguous(), dts[idx1].contiguous(), first, T, color, 0.0)
    ext.composite_infer(sigma[idx2].contiguous(), rgb[idx2].contiguous(), dts[idx2].contiguous(), second, T, color,
                        0.0)
    assert torch.allclose(color, ref_c, atol=1e-5)
    assert torch.allclose(1 - T, ref_o, atol=1e-5)


@pytest.mark.parametrize("E,H,G,layers", [(32, 64, 16, 2), (16, 32, 8, 2), (32, 64, 16, 1)])
def test_fused_mlp_matches_torch(E, H, G, layers):
    torch.manual_seed(0)
    N = 1003  # not a multiple of the 64-row blocks, the last one not of the 4-row tiles
    enc = (torch.randn(N, E) * 0.5).requires_grad_()
    dirs = torch.nn.functional.normalize(torch.randn(N, 3), dim=1)
    sh = sh_encode(dirs)
    shapes = [(H, E), (G, H), (H, G + 16)] + [(H, H)] * (layers - 1) + [(3, H)]
    ws = [(torch.randn(o, i) / i**0.5).requires_grad_() for o, i in shapes]
    sa, ra = kernels.mlp_torch(enc, sh, ws)
    sb, rb = kernels.mlp_native(enc, dirs, ws)
    assert torch.allclose(sa, sb, rtol=1e-4, atol=1e-5) and torch.allclose(ra, rb, atol=1e-5)
    gs, gr = torch.randn_like(sa), torch.randn_like(ra)
    ga = torch.autograd.grad((sa * gs).sum() + (ra * gr).sum(), [enc, *ws])
    gb = torch.autograd.grad((sb * gs).sum() + (rb * gr).sum(), [enc, *ws])
    for a, b in zip(ga, gb, strict=True):
        assert torch.allclose(a, b, rtol=1e-3, atol=1e-4), (a - b).abs().max()
    with torch.no_grad():
        d = kernels.mlp_density_native(enc, ws[0], ws[1])
    assert torch.allclose(d, sa, rtol=1e-4, atol=1e-5)
