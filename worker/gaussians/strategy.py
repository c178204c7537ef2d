"""Budgeted densification (Taming-3DGS style): the gaussian count follows a schedule that reaches the budget
at densify_until_frac, filled with the gaussians of the largest screen-space gradient. The strategy keeps
the gradient statistics between densifications and decides which rows to clone, split and prune; ops.py
carries it out."""

from __future__ import annotations

import math
from typing import Any

import torch

from worker.errors import PipelineError
from worker.gaussians import ops
from worker.gaussians.config import GrowthConfig
from worker.gaussians.model import Adam
from worker.scene import Camera


class BudgetedGrowth:
    def __init__(self, cfg: GrowthConfig, n: int, far: float = float("inf")):
        self.cfg = cfg
        self.far = far  # gaussians this far from the centre (the background sphere) may be large
        self.reset(n)

    def reset(self, n: int) -> None:
        """Fresh statistics for n gaussians (after the rows changed)."""
        self.grad_acc = torch.zeros(n)
        self.grad_cnt = torch.zeros(n)

    def growing(self, f: float) -> bool:
        return f < self.cfg.densify_until_frac

    def accumulate(self, info: dict[str, Any], cam: Camera) -> None:
        """Adds a step's screen-space gradient norms of the visible gaussians."""
        g = grow_stat(info, cam)
        if g is None:
            return
        vis = info["visible"].to(g.device)
        # dense masked adds, not boolean indexing (4 gathers/scatters of ~100k rows each step)
        self.grad_acc += torch.where(vis, g, 0.0).cpu()
        self.grad_cnt += vis.cpu()

    def due(self, step: int, f: float) -> bool:
        """Whether to densify after `step` steps at schedule fraction f."""
        c = self.cfg
        return bool(c.densify_every and step >= c.densify_from_step and step % c.densify_every == 0
                    and f < c.densify_until_frac)

    def eval_phase(self, step: int, f: float, stopped: bool) -> bool:
        """Whether a due evaluation may run before step `step + 1`: while the count grows, only at the step
        before a densification, so every evaluation the growth gate compares sees the model the same number
        of steps after a split (right after one the new gaussians have not settled)."""
        c = self.cfg
        if not c.densify_every or stopped or f >= c.densify_until_frac or step + 1 < c.densify_from_step:
            return True
        return (step + 1) % c.densify_every == 0

    def target(self, budget: int, f: float) -> int:
        """The count the schedule asks for at fraction f: 15 % of the budget at once, the rest as √f."""
        ramp = min(1.0, f / max(self.cfg.densify_until_frac, 1e-6))
        return int(budget * min(1.0, 0.15 + 0.85 * math.sqrt(ramp)))

    @torch.no_grad()
    def densify(self, params: dict[str, torch.Tensor], opt: Adam, budget: int, f: float, step: int,
                extent: float, gen: torch.Generator) -> dict[str, torch.Tensor]:
        """Prunes transparent (and, later on, huge) gaussians and fills the room under the schedule's target
        with the largest average gradients above a floor of grad_threshold/10 (at most doubling a round):
        small ones are cloned, large ones split."""
        c = self.cfg
        n = len(params["means"])
        avg = self.grad_acc / self.grad_cnt.clamp_min(1)
        opac = torch.sigmoid(params["opacities"])
        scales = torch.exp(params["scales"]).max(dim=1).values
        prune = opac < c.prune_opacity
        if step > 2 * c.densify_every * 5:
            prune |= (scales > 0.1 * extent) & (params["means"].norm(dim=1) < self.far)
        room = max(0, self.target(budget, f) - (n - int(prune.sum())))
        cand = (avg >= c.grad_threshold * 0.1) & ~prune & (self.grad_cnt > 0)
        idx = torch.nonzero(cand).squeeze(1)
        room = min(room, max(0, n - int(prune.sum())))
        if len(idx) > room:
            top = torch.topk(avg[idx], room).indices if room > 0 else idx[:0]
            idx = idx[top]
        small = scales[idx] <= c.percent_dense * extent
        out = ops.clone_and_split(params, opt, prune, idx[small], idx[~small], gen)
        if out is None:
            raise PipelineError("MODEL_COLLAPSED", "every gaussian was pruned", details={"step": step, "n_before": n})
        self.reset(len(out["means"]))
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"grad_acc": self.grad_acc, "grad_cnt": self.grad_cnt}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.grad_acc, self.grad_cnt = sd["grad_acc"], sd["grad_cnt"]


def grow_stat(info: dict[str, Any], cam: Camera) -> torch.Tensor | None:
    """A step's densification statistic per gaussian: the norm of its screen-space gradient in NDC units (× half
    the view's size), as 3DGS's threshold is. gsplat's means2d carries a leading camera axis ([1, N, 2]): read
    as [N, 2] it gave every gaussian the same value."""
    g = info["stats"].get("means2d_grad")
    if g is None and info["means2d"] is not None:
        g = info["means2d"].grad
    if g is None:
        return None
    g = g.detach().reshape(-1, 2)
    return torch.stack([g[:, 0] * cam.width * 0.5, g[:, 1] * cam.height * 0.5], dim=-1).norm(dim=-1)
