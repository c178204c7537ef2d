"""Per-image appearance: a handheld capture's exposure and white balance change from photo to photo, and a
model with one colour per gaussian explains the change with floaters. Each training view gets an affine
colour transform, rgb' = A·rgb + b (the affine case of NeRF-W's appearance codes and of gsplat's bilateral
grid), learnt with the scene and pulled towards identity. Training only: renders, exports and the plain
held-out scores never see it. The held-out protocol that shows what it is worth is `evaluate.fit_split`."""

from __future__ import annotations

from typing import Any

import torch


class Appearance:
    """One 3×3 matrix and offset per view, identity at the start. Each view's pair is its own leaf, so the
    Adam step after view i's render moves view i's transform only (no momentum carried into the others)."""

    def __init__(self, n_views: int, lr: float, reg: float, dev: str = "cpu"):
        self.lr, self.reg = lr, reg
        self.A = [torch.eye(3, device=dev).requires_grad_(True) for _ in range(n_views)]
        self.b = [torch.zeros(3, device=dev, requires_grad=True) for _ in range(n_views)]
        self.opt = torch.optim.Adam(self.A + self.b, lr=lr)

    def __len__(self) -> int:
        return len(self.A)

    def apply(self, i: int, image: torch.Tensor) -> torch.Tensor:
        """View i's transform of an H×W×3 render."""
        return image @ self.A[i].T + self.b[i]

    def penalty(self, i: int) -> torch.Tensor:
        """reg × the squared distance of view i's transform from identity."""
        eye = torch.eye(3, device=self.A[i].device)
        return self.reg * (((self.A[i] - eye) ** 2).sum() + (self.b[i] ** 2).sum())

    def step(self, lr_mult: float = 1.0) -> None:
        for g in self.opt.param_groups:
            g["lr"] = self.lr * lr_mult
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)

    def summary(self) -> dict[str, Any]:
        """How far the learnt transforms are from identity (metrics.json): per-channel gain and offset."""
        with torch.no_grad():
            A, b = torch.stack(self.A), torch.stack(self.b)
            gain = torch.diagonal(A, dim1=1, dim2=2)
            dist = (A - torch.eye(3, device=A.device)).flatten(1).norm(dim=1)
            return {"views": len(self), "gain_min": round(float(gain.min()), 4),
                    "gain_max": round(float(gain.max()), 4), "offset_abs_max": round(float(b.abs().max()), 4),
                    "matrix_dist_mean": round(float(dist.mean()), 4)}

    def state_dict(self) -> dict[str, Any]:
        return {"A": torch.stack(self.A).detach().cpu(), "b": torch.stack(self.b).detach().cpu(),
                "opt": self.opt.state_dict()}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        with torch.no_grad():
            for i in range(len(self)):
                self.A[i].copy_(sd["A"][i])
                self.b[i].copy_(sd["b"][i])
        self.opt.load_state_dict(sd["opt"])
