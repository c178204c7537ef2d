"""Where the field lives: the map from the normalised scene frame to the field's unit cube x01 in [0,1]^3.

bounded: the cube [-bound, bound]^3, linearly (objects, synthetic sets). contracted: mip-NeRF 360's scene
contraction in its L-inf form (nerfacto's, which fills a grid's cube instead of a ball inside it): y = x / R
with R a radius fitted to the cameras and points; |y|_inf <= 1 is kept, beyond it y -> (2 - 1/n) y / n with
n = |y|_inf, so all of space lands in [-2, 2]^3, the far background in a shell whose resolution falls with
distance. Grid space u = x01 * 2 - 1 is what the occupancy grid and the marching kernel index.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

Kind = Literal["bounded", "contracted"]


@dataclass(frozen=True)
class Space:
    kind: Kind
    radius: float  # bounded: the cube's half side; contracted: R, the half side of the uncontracted cube

    @property
    def mode(self) -> int:
        """The marching kernel's mode."""
        return 1 if self.kind == "contracted" else 0

    @property
    def scale(self) -> float:
        """Grid space u = x / scale where the map is linear (the whole cube, or the inner cube)."""
        return 2.0 * self.radius if self.kind == "contracted" else self.radius

    def to_unit(self, p: torch.Tensor) -> torch.Tensor:
        """Points [N,3] of the normalised frame -> x01 [N,3] (clamped to the cube when bounded)."""
        if self.kind == "bounded":
            return ((p + self.radius) / (2.0 * self.radius)).clamp(0.0, 1.0)
        return (contract(p / self.radius) * 0.5 + 1.0) * 0.5

    def from_unit(self, x01: torch.Tensor) -> torch.Tensor:
        """The inverse of to_unit inside the cube (a point of the outer face maps to a far point)."""
        if self.kind == "bounded":
            return x01 * (2.0 * self.radius) - self.radius
        return uncontract((x01 * 2.0 - 1.0) * 2.0) * self.radius

    def inside(self, p: torch.Tensor) -> torch.Tensor:
        """Where the field is defined: the cube when bounded, everywhere when contracted."""
        if self.kind == "bounded":
            return (p.abs() <= self.radius).all(1)
        return torch.ones(p.shape[0], dtype=torch.bool, device=p.device)

    def ray_range(self, o: torch.Tensor, d: torch.Tensor, grid_res: int, near: float = 0.05):
        """(t_min, t_max) of each ray: the cube when bounded; when contracted, from near to where the
        contracted point is half a grid cell from the outer face (n = grid_res)."""
        half = self.radius if self.kind == "bounded" else self.radius * grid_res
        tmin, tmax = aabb_intersect(o, d, half, near)
        if self.kind == "contracted":
            tmin = torch.full_like(tmin, near)
        return tmin, tmax

    def step_factor(self, G: int, device="cpu") -> torch.Tensor:
        """Per occupancy cell, the step length beyond the inner cube as a multiple of the inner step (n^2 at
        the cell centre; 1 when bounded): a cell is empty when its density times its step is small."""
        if self.kind == "bounded":
            return torch.ones((G,) * 3, device=device)
        c = (torch.arange(G, device=device, dtype=torch.float32) + 0.5) / G * 4.0 - 2.0  # contracted coords
        m = torch.maximum(torch.maximum(c[:, None, None].abs(), c[None, :, None].abs()), c[None, None, :].abs())
        n = 1.0 / (2.0 - m.clamp(max=2.0 - 1e-3))
        return torch.where(m <= 1.0, torch.ones_like(n), n * n)

    def state(self) -> dict:
        return {"kind": self.kind, "radius": self.radius}


def contract(y: torch.Tensor) -> torch.Tensor:
    """|y|_inf <= 1: y; beyond: (2 - 1/n) y / n, n = |y|_inf. Into [-2, 2]^3."""
    n = y.abs().amax(1, keepdim=True)
    safe = torch.clamp(n, min=1.0)
    return torch.where(n <= 1.0, y, (2.0 - 1.0 / safe) * y / safe)


def uncontract(c: torch.Tensor) -> torch.Tensor:
    """The inverse of contract on [-2, 2)^3: m = |c|_inf > 1 gives n = 1 / (2 - m), y = c n / m."""
    m = c.abs().amax(1, keepdim=True)
    safe = torch.clamp(m, min=1.0, max=2.0 - 1e-6)
    return torch.where(m <= 1.0, c, c / (safe * (2.0 - safe)))


def aabb_intersect(o: torch.Tensor, d: torch.Tensor, bound: float, near: float = 0.05):
    inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9) * torch.sign(d + 1e-12), d)
    t0 = (-bound - o) * inv
    t1 = (bound - o) * inv
    tmin = torch.minimum(t0, t1).amax(1).clamp(min=near)
    tmax = torch.maximum(t0, t1).amin(1)
    return tmin.contiguous(), tmax.contiguous()


def fit_radius(centres: np.ndarray, points: np.ndarray) -> float:
    """R of the contraction: the cameras' L-inf extent around the origin (the cameras' focus) with a 10 %
    margin, or the median point's when the points lie further out (a forward-facing walk), at least 1."""
    r = 1.1 * float(np.abs(centres).max()) if len(centres) else 1.0
    if len(points):
        r = max(r, float(np.median(np.abs(points).max(1))))
    return max(1.0, r)
