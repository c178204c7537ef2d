"""Hash-grid encoding, ray marching and compositing: native CPU kernels (C++ torch extension) and their
pure-torch references (used on CUDA, in the ONNX graph, and by the parity tests).

The extension is compiled on first use with torch.utils.cpp_extension.load into a cache folder outside
the repository (~/.cache/photofield/torch_ext/<hash of the source>), so later runs load it in a second.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import torch

_SRC = Path(__file__).parent / "csrc" / "nerf_cpu.cpp"
_EXT = None
_LOCK = threading.Lock()
_FAILED: str | None = None

HASH_PRIMES = (1, 2654435761, 805459861)


def native(required: bool = False):
    """The compiled extension module, or None when it cannot be built (then the torch paths are used)."""
    global _EXT, _FAILED
    if _EXT is not None:
        return _EXT
    if _FAILED is not None and not required:
        return None
    with _LOCK:
        if _EXT is not None:
            return _EXT
        if os.environ.get("PHOTOFIELD_NERF_NATIVE", "1") == "0" and not required:
            _FAILED = "disabled by PHOTOFIELD_NERF_NATIVE=0"
            return None
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        try:
            from worker.native import build_digest, build_extension, march_flags

            cflags = ["-O3", "-fopenmp", *march_flags(), "-DNDEBUG"]
            digest = build_digest([_SRC], cflags)
            build = Path(os.environ.get("PHOTOFIELD_CACHE", Path.home() / ".cache" / "photofield"))
            build = build / "torch_ext" / f"nerf_cpu_{digest}"
            _EXT = build_extension(f"photofield_nerf_cpu_{digest}", [_SRC], build,
                                   extra_cflags=cflags,
                                   extra_ldflags=["-fopenmp"], verbose=False)
        except Exception as e:  # no compiler: fall back to torch
            _FAILED = repr(e)
            if required:
                raise
            return None
    return _EXT


def set_threads(n: int) -> None:
    torch.set_num_threads(max(1, n))
    ext = native()
    if ext is not None:
        ext.set_threads(max(1, n))


# ----------------------------------------------------------------------------------------- hash grid
def _corner_indices_torch(x: torch.Tensor, res: int, offset: int, size: int):
    """Indices [N,8] and weights [N,8] of one level (same formulas as the C++ kernel)."""
    pos = x.clamp(0.0, 1.0) * float(res)
    i0 = torch.floor(pos).clamp(0, res - 1)
    fr = pos - i0
    i0 = i0.long()
    res1 = res + 1
    hashed = res1 ** 3 > size
    idx, ws = [], []
    for c in range(8):
        d = ((c & 1), (c >> 1) & 1, (c >> 2) & 1)
        cx, cy, cz = i0[:, 0] + d[0], i0[:, 1] + d[1], i0[:, 2] + d[2]
        if hashed:
            h = (cx * HASH_PRIMES[0] + cy * HASH_PRIMES[1] + cz * HASH_PRIMES[2]) % size
        else:
            h = cx + cy * res1 + cz * (res1 * res1)
        idx.append(h + offset)
        wx = fr[:, 0] if d[0] else 1.0 - fr[:, 0]
        wy = fr[:, 1] if d[1] else 1.0 - fr[:, 1]
        wz = fr[:, 2] if d[2] else 1.0 - fr[:, 2]
        ws.append(wx * wy * wz)
    return torch.stack(idx, 1), torch.stack(ws, 1)


def hash_encode_torch(x: torch.Tensor, table: torch.Tensor, offsets: list[int], res: list[int]) -> torch.Tensor:
    """Reference encoding: x [N,3] in [0,1] -> [N, L*2]. Exports to ONNX (int64 multiply/add/mod, no XOR)."""
    feats = []
    for level, r in enumerate(res):
        idx, w = _corner_indices_torch(x, r, offsets[level], offsets[level + 1] - offsets[level])
        f = table[idx.reshape(-1)].reshape(idx.shape[0], 8, table.shape[1])
        feats.append((f * w[..., None]).sum(1))
    return torch.cat(feats, 1)


class _HashEncodeFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, table, offsets_t, res_t):
        ext = native(required=True)
        x = x.contiguous()
        ctx.save_for_backward(x, offsets_t, res_t)
        ctx.rows = table.shape[0]
        return ext.hash_encode_fwd(x, table.contiguous(), offsets_t, res_t)

    @staticmethod
    def backward(ctx, grad):
        x, offsets_t, res_t = ctx.saved_tensors
        g = native().hash_encode_bwd(x, grad.contiguous(), ctx.rows, offsets_t, res_t)
        return None, g, None, None


def hash_encode_native(x: torch.Tensor, table: torch.Tensor, offsets_t: torch.Tensor,
                       res_t: torch.Tensor) -> torch.Tensor:
    if not torch.is_grad_enabled() or not table.requires_grad:
        return native(required=True).hash_encode_fwd(x.contiguous(), table.detach().contiguous(), offsets_t, res_t)
    return _HashEncodeFn.apply(x, table, offsets_t, res_t)


# ----------------------------------------------------------------------------------------- marching
def march_torch(rays_o, rays_d, t_min, t_max, occ, scale: float, dt: float, max_per_ray: int, mode: int = 0,
                cone: float = 0.0):
    """Reference marcher. Returns (counts, t, dt per sample, ray_index, t_next) like the native kernel."""
    if mode == 0 and cone <= 0:
        counts, ts, ray_idx, t_next = _march_lattice_torch(rays_o, rays_d, t_min, t_max, occ, scale, dt, max_per_ray)
        return counts, ts, torch.full_like(ts, dt), ray_idx, t_next
    return _march_steps_torch(rays_o, rays_d, t_min, t_max, occ, scale, dt, max_per_ray, mode, cone)


def _march_lattice_torch(rays_o, rays_d, t_min, t_max, occ, bound: float, dt: float, max_per_ray: int):
    """Every lattice point t_min + k*dt below t_max whose cell is occupied, up to max_per_ray per ray."""
    R, G = rays_o.shape[0], occ.shape[0]
    span = (t_max - t_min).clamp(min=0)
    kmax = int(torch.ceil(span.max() / dt).item()) + 1 if R else 0
    ks = torch.arange(kmax, device=rays_o.device, dtype=torch.float64)
    t = t_min.double()[:, None] + ks[None] * dt  # [R,K]
    valid = t < t_max.double()[:, None]
    p = rays_o.double()[:, None] + t[..., None] * rays_d.double()[:, None]
    cell = ((p + bound) / (2 * bound / G)).floor().long().clamp(0, G - 1)
    flat = (cell[..., 0] * G + cell[..., 1]) * G + cell[..., 2]
    valid &= occ.reshape(-1)[flat].bool()
    rank = valid.long().cumsum(1)
    keep = valid & (rank <= max_per_ray)
    counts = keep.sum(1)
    ray_idx = torch.arange(R, device=rays_o.device)[:, None].expand(R, kmax)[keep]
    ts = t[keep].float()
    # t_next: after the last kept sample when the cap was hit, else past t_max
    capped = rank[:, -1] > max_per_ray if kmax else torch.zeros(R, dtype=torch.bool)
    t_next = t_max.clone()
    if capped.any():
        last_k = (keep.long() * torch.arange(kmax, device=rays_o.device)[None]).amax(1)
        t_next = torch.where(capped, (t_min.double() + (last_k + 1) * dt).float(), t_max)
    return counts, ts, ray_idx, t_next


def _march_steps_torch(rays_o, rays_d, t_min, t_max, occ, scale, dt, max_per_ray, mode, cone):
    """Variable steps (contraction, cone stepping): all rays step together, one sample or skip per round."""
    R, G = rays_o.shape[0], occ.shape[0]
    o, d = rays_o.double(), rays_d.double()
    t, t1 = t_min.double().clone(), t_max.double()
    cell = 2.0 / G
    n = torch.zeros(R, dtype=torch.int64, device=o.device)
    out_t, out_dt, out_r = [], [], []
    inv = 1.0 / torch.where(d.abs() > 1e-12, d, torch.where(d >= 0, 1e-12, -1e-12).double())
    occ_flat = occ.reshape(-1).bool()
    while True:
        act = (t < t1) & (n < max_per_ray)
        if not act.any():
            break
        x = o + t[:, None] * d
        u = x / scale
        nrm = torch.ones(R, dtype=torch.float64, device=o.device)
        if mode == 1:
            nrm = x.abs().amax(1) / (scale / 2)
            f = torch.where(nrm > 1, (2 - 1 / nrm) / nrm, torch.ones_like(nrm))
            u = u * f[:, None]
        c = torch.floor((u + 1) / cell).long().clamp(0, G - 1)
        hit = occ_flat[(c[:, 0] * G + c[:, 1]) * G + c[:, 2]] & act
        step = torch.maximum(dt * nrm.clamp(min=1) ** 2, cone * t)
        b = scale * (-1 + (c + (d > 0).long()) * cell)
        te = ((b - o) * inv).amin(1)
        skip = act & ~hit & (nrm <= 1)
        hi = torch.nonzero(hit).squeeze(1)
        out_r.append(hi * (max_per_ray + 1) + n[hi])
        out_t.append(t[hi])
        out_dt.append(step[hi])
        n += hit.long()
        t = torch.where(hit | (act & ~hit & (nrm > 1)), t + step, t)
        t = torch.where(skip, torch.maximum(te, t) + 1e-3 * dt, t)
    key = torch.cat(out_r) if out_r else torch.zeros(0, dtype=torch.int64, device=o.device)
    order = torch.argsort(key)
    ts = torch.cat(out_t)[order].float() if out_t else torch.zeros(0, device=o.device)
    dts = torch.cat(out_dt)[order].float() if out_dt else torch.zeros(0, device=o.device)
    return n, ts, dts, key[order] // (max_per_ray + 1), t.float()


def march(rays_o, rays_d, t_min, t_max, occ, scale: float, dt: float, max_per_ray: int, mode: int = 0,
          cone: float = 0.0, mips: list[torch.Tensor] | None = None):
    """(counts, t, dt per sample, ray index, t_next): the native kernel on CPU, else the torch reference.
    mips (coarser grids of occ, coarsest last) only speed the native kernel's skipping: same samples."""
    ext = native() if rays_o.device.type == "cpu" else None
    if ext is None:
        return march_torch(rays_o, rays_d, t_min, t_max, occ, scale, dt, max_per_ray, mode, cone)
    return ext.march(rays_o.contiguous(), rays_d.contiguous(), t_min.contiguous(), t_max.contiguous(),
                     occ.contiguous(), float(scale), float(dt), int(max_per_ray), int(mode), float(cone),
                     list(mips or []))


def occupancy_mips(occ: torch.Tensor, factor: int = 4, smallest: int = 8) -> list[torch.Tensor]:
    """Coarser grids of occ (a cell occupied where any finer one is), each `factor` times coarser."""
    out, g = [], occ
    while g.shape[0] % factor == 0 and g.shape[0] // factor >= smallest:
        g = torch.nn.functional.max_pool3d(g[None, None].float(), factor)[0, 0] > 0
        out.append(g.contiguous())
    return out


# ----------------------------------------------------------------------------------------- compositing
def composite_torch(sigma, rgb, dts, counts):
    """Reference compositing (no early termination): -> color [R,3] (no background), opacity [R]."""
    R = counts.shape[0]
    ray_idx = torch.repeat_interleave(torch.arange(R, device=sigma.device), counts)
    sd = (sigma * dts).double()
    cs = torch.cumsum(sd, 0)
    starts = torch.cumsum(counts, 0) - counts
    base = torch.cat([torch.zeros(1, dtype=cs.dtype, device=cs.device), cs])[starts]
    excl = cs - sd - base[ray_idx]
    T = torch.exp(-excl).to(sigma.dtype)
    alpha = 1.0 - torch.exp(-sigma * dts)
    w = T * alpha
    color = torch.zeros(R, 3, dtype=sigma.dtype, device=sigma.device).index_add(0, ray_idx, w[:, None] * rgb)
    opacity = torch.zeros(R, dtype=sigma.dtype, device=sigma.device).index_add(0, ray_idx, w)
    return color, opacity


class _CompositeFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sigma, rgb, dts, counts, t_thresh):
        sigma, rgb, dts = sigma.contiguous(), rgb.contiguous(), dts.contiguous()
        color, opacity = native(required=True).composite_fwd(sigma, rgb, dts, counts, t_thresh)
        ctx.save_for_backward(sigma, rgb, dts, counts, color, opacity)
        ctx.t_thresh = t_thresh
        return color, opacity

    @staticmethod
    def backward(ctx, g_color, g_opacity):
        sigma, rgb, dts, counts, color, opacity = ctx.saved_tensors
        if g_color is None:
            g_color = torch.zeros_like(color)
        if g_opacity is None:
            g_opacity = torch.zeros_like(opacity)
        gs, gr = native().composite_bwd(g_color.contiguous(), g_opacity.contiguous(), sigma, rgb, dts, counts,
                                        color, opacity, ctx.t_thresh)
        return gs, gr, None, None, None


def composite(sigma, rgb, dts, counts, t_thresh: float = 1e-4):
    if sigma.device.type == "cpu" and native() is not None:
        return _CompositeFn.apply(sigma, rgb, dts, counts, float(t_thresh))
    return composite_torch(sigma, rgb, dts, counts)


def composite_infer_torch(sigma, rgb, dts, counts, T, color, t_thresh: float = 1e-4) -> None:
    """In-place update of carried (T, color) per ray with the ray's next samples."""
    c, o = composite_torch(sigma, rgb, dts, counts)
    color += T[:, None] * c
    T *= 1.0 - o


def weights_infer_torch(sigma, dts, counts, T) -> torch.Tensor:
    """Reference: each sample's weight T_i alpha_i, starting from each ray's carried T."""
    R = counts.shape[0]
    ray_idx = torch.repeat_interleave(torch.arange(R, device=sigma.device), counts)
    sd = (sigma * dts).double()
    cs = torch.cumsum(sd, 0)
    starts = torch.cumsum(counts, 0) - counts
    base = torch.cat([torch.zeros(1, dtype=cs.dtype, device=cs.device), cs])[starts]
    excl = cs - sd - base[ray_idx]
    return (T[ray_idx].double() * torch.exp(-excl)).float() * (1.0 - torch.exp(-sigma * dts))


def weights_infer(sigma, dts, counts, T) -> torch.Tensor:
    if sigma.device.type == "cpu" and native() is not None:
        return native().weights_infer(sigma.contiguous(), dts.contiguous(), counts, T.contiguous())
    return weights_infer_torch(sigma, dts, counts, T)


def composite_infer(sigma, rgb, dts, counts, T, color, t_thresh: float = 1e-4) -> None:
    if sigma.device.type == "cpu" and native() is not None:
        native().composite_infer(sigma.contiguous(), rgb.contiguous(), dts.contiguous(), counts, T, color,
                                 float(t_thresh))
    else:
        composite_infer_torch(sigma, rgb, dts, counts, T, color, t_thresh)


# ----------------------------------------------------------------------------------------- fused MLPs
def mlp_torch(enc, sh, weights):
    """Reference of the fused kernel: the field's MLPs on the encoding and SH of the directions."""
    W1, W2, C1, *mid, C3 = weights
    h = torch.relu(enc @ W1.T) @ W2.T
    sigma = torch.exp(h[:, 0].clamp(-15.0, 15.0))
    b = torch.relu(torch.cat([h, sh], 1) @ C1.T)
    for C in mid:
        b = torch.relu(b @ C.T)
    return sigma, torch.sigmoid(b @ C3.T)


class _MLPFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, enc, sh, *weights):
        ws = [w.detach() for w in weights]
        sigma, rgb = native(required=True).mlp_fwd(enc, sh, ws)
        ctx.save_for_backward(enc, sh, *ws)
        return sigma, rgb

    @staticmethod
    def backward(ctx, g_sigma, g_rgb):
        enc, sh, *ws = ctx.saved_tensors
        if g_sigma is None:
            g_sigma = torch.zeros(enc.shape[0], dtype=enc.dtype)
        if g_rgb is None:
            g_rgb = torch.zeros(enc.shape[0], 3, dtype=enc.dtype)
        d_enc, *gw = native().mlp_bwd(enc, sh, ws, g_sigma, g_rgb)
        return (d_enc, None, *gw)


def mlp_native(enc, dirs, weights):
    """Fused MLPs; takes the unit directions [N,3] (SH encoding computed in the kernel)."""
    if not torch.is_grad_enabled():
        return native(required=True).mlp_fwd(enc, dirs.contiguous(), [w.detach() for w in weights])
    return _MLPFn.apply(enc, dirs.contiguous(), *weights)


def mlp_density_native(enc, W1, W2):
    return native(required=True).mlp_density(enc, W1.detach(), W2.detach())
