"""The radiance field: multiresolution hash grid + tiny MLPs (Instant-NGP style), and its ONNX wrapper."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn

from worker.nerf import kernels


def level_layout(n_levels: int, log2_size: int, base_res: int, max_res: int) -> tuple[list[int], list[int]]:
    """Per-level grid resolutions and row offsets into the shared table (dense levels where they fit)."""
    T = 2 ** log2_size
    b = math.exp((math.log(max_res) - math.log(base_res)) / max(1, n_levels - 1))
    res = [max(2, int(math.floor(base_res * b**level))) for level in range(n_levels)]
    offsets = [0]
    for r in res:
        size = min(T, (r + 1) ** 3)
        size = (size + 7) // 8 * 8
        offsets.append(offsets[-1] + size)
    return res, offsets


def sh_encode(d: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics of degree 4 (16 coefficients) of unit directions d [N,3]."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    xx, yy, zz = x * x, y * y, z * z
    xy, yz, xz = x * y, y * z, x * z
    return torch.stack([
        torch.full_like(x, 0.28209479177387814),
        -0.48860251190291987 * y,
        0.48860251190291987 * z,
        -0.48860251190291987 * x,
        1.0925484305920792 * xy,
        -1.0925484305920792 * yz,
        0.94617469575755997 * zz - 0.31539156525251999,
        -1.0925484305920792 * xz,
        0.54627421529603959 * (xx - yy),
        0.59004358992664352 * y * (-3.0 * xx + yy),
        2.8906114426405538 * xy * z,
        0.45704579946446572 * y * (1.0 - 5.0 * zz),
        0.3731763325901154 * z * (5.0 * zz - 3.0),
        0.45704579946446572 * x * (1.0 - 5.0 * zz),
        1.4453057213202769 * z * (xx - yy),
        0.59004358992664352 * x * (-xx + 3.0 * yy),
    ], dim=1)


class NerfField(nn.Module):
    """sigma, rgb = field(x01, dirs): x01 in [0,1]^3 (the scene cube), unit directions in the scene frame."""

    def __init__(self, n_levels: int = 16, log2_size: int = 19, base_res: int = 16, max_res: int = 1024,
                 hidden: int = 64, geo_feat: int = 16, seed: int = 0, color_layers: int = 2):
        super().__init__()
        self.res, self.offsets = level_layout(n_levels, log2_size, base_res, max_res)
        g = torch.Generator().manual_seed(seed)
        self.table = nn.Parameter((torch.rand(self.offsets[-1], 2, generator=g) * 2 - 1) * 1e-4)
        self.register_buffer("offsets_t", torch.tensor(self.offsets, dtype=torch.int64), persistent=False)
        self.register_buffer("res_t", torch.tensor(self.res, dtype=torch.int64), persistent=False)
        enc = 2 * n_levels
        self.sigma_net = nn.Sequential(nn.Linear(enc, hidden, bias=False), nn.ReLU(),
                                       nn.Linear(hidden, geo_feat, bias=False))
        layers: list[nn.Module] = [nn.Linear(geo_feat + 16, hidden, bias=False), nn.ReLU()]
        for _ in range(color_layers - 1):
            layers += [nn.Linear(hidden, hidden, bias=False), nn.ReLU()]
        self.color_net = nn.Sequential(*layers, nn.Linear(hidden, 3, bias=False))
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            for m in self.modules():
                if isinstance(m, nn.Linear):
                    nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5))
        self.use_native = True

    def encode(self, x01: torch.Tensor) -> torch.Tensor:
        if self.use_native and x01.device.type == "cpu" and kernels.native() is not None:
            return kernels.hash_encode_native(x01, self.table, self.offsets_t, self.res_t)
        return kernels.hash_encode_torch(x01, self.table, self.offsets, self.res)

    def _native(self, x: torch.Tensor) -> bool:
        return self.use_native and x.device.type == "cpu" and kernels.native() is not None

    def weights(self) -> list[torch.Tensor]:
        return [self.sigma_net[0].weight, self.sigma_net[2].weight,
                *[m.weight for m in self.color_net if isinstance(m, nn.Linear)]]

    def density_only(self, x01: torch.Tensor) -> torch.Tensor:
        if self._native(x01) and not torch.is_grad_enabled():
            return kernels.mlp_density_native(self.encode(x01), self.sigma_net[0].weight, self.sigma_net[2].weight)
        return self.density(x01)[0]

    def density(self, x01: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.sigma_net(self.encode(x01))
        sigma = torch.exp(h[:, 0].clamp(-15.0, 15.0))
        return sigma, h

    def forward(self, x01: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self._native(x01):
            return kernels.mlp_native(self.encode(x01), dirs, self.weights())
        sigma, h = self.density(x01)
        rgb = torch.sigmoid(self.color_net(torch.cat([h, sh_encode(dirs)], 1)))
        return sigma, rgb

    @torch.no_grad()
    def infer_density(self, x01: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Inference: (density, the encoding) of each point; the renderer then evaluates colour with
        infer_color only where a sample's weight counts."""
        enc = self.encode(x01)
        if self._native(x01):
            return kernels.mlp_density_native(enc, self.sigma_net[0].weight, self.sigma_net[2].weight), enc
        h = self.sigma_net(enc)
        return torch.exp(h[:, 0].clamp(-15.0, 15.0)), enc

    @torch.no_grad()
    def infer_color(self, enc: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        """Colour from infer_density's encoding."""
        if self._native(enc):
            return kernels.mlp_native(enc.contiguous(), dirs.contiguous(), self.weights())[1]
        h = self.sigma_net(enc)
        return torch.sigmoid(self.color_net(torch.cat([h, sh_encode(dirs)], 1)))

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())


class OnnxField(nn.Module):
    """The exported graph: positions/directions in the INPUT frame -> density (per input unit) and rgb.

    Undoes the internal normalisation: p_norm = s R p + t, d_norm = R d / |R d|, density_in = s * sigma; then
    the field's space (worker/nerf/space.py): a bounded field gives density 0 outside its cube, a contracted
    one contracts the point in the graph and is defined everywhere.
    """

    def __init__(self, field: NerfField, to_input: np.ndarray, space):
        super().__init__()
        self.field = field
        to_norm = np.linalg.inv(np.asarray(to_input, dtype=np.float64))
        A = to_norm[:3, :3]
        s = float(np.cbrt(abs(np.linalg.det(A))))
        self.register_buffer("A", torch.tensor(A.T, dtype=torch.float32))  # row-vector form
        self.register_buffer("t", torch.tensor(to_norm[:3, 3], dtype=torch.float32))
        self.register_buffer("Rt", torch.tensor((A / s).T, dtype=torch.float32))
        self.scale = s
        self.space = space

    def forward(self, positions: torch.Tensor, directions: torch.Tensor):
        p = positions @ self.A + self.t
        d = directions @ self.Rt
        d = d / torch.sqrt((d * d).sum(1, keepdim=True) + 1e-20)
        sigma, rgb = self.field(self.space.to_unit(p), d)
        if self.space.kind == "contracted":
            return sigma * self.scale, rgb
        density = torch.where(self.space.inside(p), sigma * self.scale, torch.zeros_like(sigma))
        return density, rgb
