"""Camera pose refinement: a correction per training view, learned with the scene.

Poses that come with the photos (a phone's tracking, a rig, another tool's export) are often off by a degree,
and 3DGS renders a view only as sharp as its pose: lego's 100 views with 1° of rotation noise scored 18.9 dB
against 27.9 with exact poses. Each training view gets a rotation (axis-angle) and a translation in its own
camera frame, w2c' = C · w2c. The native rasterizer has no gradient for the camera, so the correction is
applied to the gaussians instead (the world moved by M = c2w · C · w2c renders through w2c exactly as the
world does through w2c'), and autograd carries the image's gradient from the moved means and rotations back
to C. The held-out views keep their poses: what is measured is the scene, not a per-view fit.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of the axis-angle vector w [3] (Rodrigues), differentiable at 0."""
    theta2 = (w * w).sum() + 1e-12
    theta = theta2.sqrt()
    zero = w.new_zeros(())
    K = torch.stack([torch.stack([zero, -w[2], w[1]]), torch.stack([w[2], zero, -w[0]]),
                     torch.stack([-w[1], w[0], zero])])
    return torch.eye(3, dtype=w.dtype) + (theta.sin() / theta) * K + ((1 - theta.cos()) / theta2) * (K @ K)


def quat_of_axis_angle(w: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (w, x, y, z) of the axis-angle vector w [3]."""
    theta = ((w * w).sum() + 1e-12).sqrt()
    return torch.cat([(theta / 2).cos()[None], (theta / 2).sin() / theta * w])


def quat_left(a: torch.Tensor) -> torch.Tensor:
    """The 4×4 matrix L with L @ b = a ⊗ b (Hamilton product, w x y z): b's rotation, then a's. One small
    matmul over the N quaternions costs less forward and backward than the product's dozen elementwise ops."""
    w, x, y, z = a
    return torch.stack([torch.stack([w, -x, -y, -z]), torch.stack([x, w, -z, y]),
                        torch.stack([y, z, w, -x]), torch.stack([z, -y, x, w])])


def _correction(d: torch.Tensor) -> torch.Tensor:
    """The 4×4 camera-frame correction C of d [6] (axis-angle, translation), differentiable in d."""
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=d.dtype)
    return torch.cat([torch.cat([so3_exp(d[:3]), d[3:, None]], 1), bottom], 0)


class PoseRefiner:
    """Corrections [n, 6] (rotation radians, translation in scene units) of n training views, each updated by
    Adam only at its own view's steps (a view's momentum does not move it while other views train).

    The scene and all the training poses can drift together (a rotation, translation and scale of the whole
    thing renders every training view the same), and the held-out views, whose poses stay put, would see
    that drift: with exact poses lego preview fell from 27.9 to 20.4 dB, its corrections sharing a common
    0.6 % scale and a translation of about 2 px. After each update the correction that all views share (the
    least-squares similarity) is taken out of every view's, so only what differs between views is learned."""

    def __init__(self, c2ws: list, lr_rot: float, lr_trans: float):
        self.c2w = torch.as_tensor(np.asarray(c2ws, dtype=np.float64)).clone()
        self.w2c = torch.linalg.inv(self.c2w)
        n = len(self.c2w)
        self.R, self.o = self.c2w[:, :3, :3], self.c2w[:, :3, 3]
        self.delta = torch.zeros(n, 6, dtype=torch.float64)
        self.m = torch.zeros(n, 6, dtype=torch.float64)
        self.v = torch.zeros(n, 6, dtype=torch.float64)
        self.t = torch.zeros(n, dtype=torch.int64)
        self.lr = torch.tensor([lr_rot] * 3 + [lr_trans] * 3, dtype=torch.float64)

    def moved(self, i: int, params: dict[str, torch.Tensor],
              grad: bool = True) -> tuple[dict[str, torch.Tensor], torch.Tensor | None]:
        """params with means and quats moved by view i's correction, and the leaf its gradient lands on."""
        if not grad and not bool(self.delta[i].any()):
            return params, None
        d = self.delta[i].clone().requires_grad_(grad)
        M = (self.c2w[i] @ _correction(d) @ self.w2c[i]).to(params["means"].dtype).to(params["means"].device)
        q = quat_of_axis_angle(self.R[i] @ d[:3]).to(params["quats"].dtype).to(params["quats"].device)
        return {**params, "means": torch.addmm(M[:3, 3], params["means"], M[:3, :3].T),
                "quats": params["quats"] @ quat_left(q).T}, (d if grad else None)

    @torch.no_grad()
    def step(self, i: int, grad: torch.Tensor | None, scale: float, b1: float = 0.9, b2: float = 0.999) -> None:
        if grad is None or not torch.isfinite(grad).all():
            return
        self.t[i] += 1
        t = int(self.t[i])
        self.m[i] = b1 * self.m[i] + (1 - b1) * grad
        self.v[i] = b2 * self.v[i] + (1 - b2) * grad * grad
        mhat = self.m[i] / (1 - b1 ** t)
        vhat = self.v[i] / (1 - b2 ** t)
        self.delta[i] -= scale * self.lr * mhat / (vhat.sqrt() + 1e-15)
        self.remove_common()

    @torch.no_grad()
    def remove_common(self) -> None:
        """Take the similarity that all the views' corrections share out of each (to first order): in the
        world frame a view's correction is a rotation w about its centre o and a shift u; the whole scene
        rotated by wg, shifted by tg and scaled by s about the origin is w = wg, u - w × o = tg + s·o."""
        if len(self.delta) < 3:
            return
        w = torch.einsum("nij,nj->ni", self.R, self.delta[:, :3])
        u = torch.einsum("nij,nj->ni", self.R, self.delta[:, 3:])
        v = u - torch.cross(w, self.o, dim=-1)
        wg = w.mean(0)
        oc = self.o - self.o.mean(0)
        den = float((oc * oc).sum())
        s = float((oc * (v - v.mean(0))).sum()) / den if den > 1e-12 else 0.0
        tg = v.mean(0) - s * self.o.mean(0)
        w = w - wg
        u = u - tg - torch.cross(wg.expand_as(self.o), self.o, dim=-1) - s * self.o
        self.delta[:, :3] = torch.einsum("nji,nj->ni", self.R, w)
        self.delta[:, 3:] = torch.einsum("nji,nj->ni", self.R, u)

    def corrected_c2w(self, i: int) -> np.ndarray:
        """View i's refined camera-to-world pose (normalised frame): w2c' = C · w2c, so c2w' = c2w · C⁻¹."""
        return (self.c2w[i] @ torch.linalg.inv(_correction(self.delta[i]))).numpy()

    def summary(self, extent: float) -> dict[str, Any]:
        """How far the views were moved: rotation in degrees, translation as a fraction of the scene extent."""
        rot = self.delta[:, :3].norm(dim=1) * 180 / math.pi
        tr = self.delta[:, 3:].norm(dim=1) / max(extent, 1e-12)
        moved = self.t > 0
        return {"views": int(moved.sum()), "mean_deg": round(float(rot[moved].mean()), 4) if moved.any() else 0.0,
                "max_deg": round(float(rot.max()), 4), "mean_shift": round(float(tr[moved].mean()), 5)
                if moved.any() else 0.0, "max_shift": round(float(tr.max()), 5)}

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"delta": self.delta, "m": self.m, "v": self.v, "t": self.t}

    def load_state_dict(self, sd: dict[str, torch.Tensor]) -> None:
        self.delta, self.m, self.v, self.t = (sd[k].clone() for k in ("delta", "m", "v", "t"))
