"""Pure operations on the parameters and the optimizer's state together: append, keep, truncate. The
densification strategy and the SH pruning decide which rows; these only carry the change out."""

from __future__ import annotations

import math

import torch

from worker.gaussians.backends import quat_to_rotmat
from worker.gaussians.model import PARAM_NAMES, Adam


@torch.no_grad()
def clone_and_split(params: dict[str, torch.Tensor], opt: Adam, prune: torch.Tensor, clone_idx: torch.Tensor,
                    split_idx: torch.Tensor, gen: torch.Generator) -> dict[str, torch.Tensor] | None:
    """Rows not pruned, then a copy of each clone row, then two samples of each split row (drawn from the
    gaussian, scaled down by 1.6; the split row itself is removed). None where no row would be left."""
    new: dict[str, list[torch.Tensor]] = {k: [params[k][clone_idx]] for k in PARAM_NAMES}
    prune = prune.clone()
    if len(split_idx):
        s = torch.exp(params["scales"][split_idx])
        R = quat_to_rotmat(params["quats"][split_idx])
        for _ in range(2):
            local = torch.randn(len(split_idx), 3, generator=gen) * s
            new["means"].append(params["means"][split_idx] + (R @ local[..., None])[..., 0])
            new["scales"].append(params["scales"][split_idx] - math.log(1.6))
            for k in ("quats", "opacities", "sh0", "shN"):
                new[k].append(params[k][split_idx])
        prune[split_idx] = True
    keep = ~prune
    n_new = len(clone_idx) + 2 * len(split_idx)
    if int(keep.sum()) + n_new == 0:
        return None
    out = {k: torch.cat([params[k][keep]] + new[k]).contiguous().requires_grad_(True) for k in PARAM_NAMES}
    opt.replace(out, keep, n_new)
    return out


@torch.no_grad()
def keep_rows(params: dict[str, torch.Tensor], opt: Adam, keep: torch.Tensor) -> dict[str, torch.Tensor]:
    """The rows `keep` (a mask or an index order) of every parameter and of the optimizer's moments."""
    out = {k: params[k].detach()[keep].contiguous().requires_grad_(True) for k in PARAM_NAMES}
    opt.replace(out, keep)
    return out


@torch.no_grad()
def truncate_sh(params: dict[str, torch.Tensor], opt: Adam, coeffs: int) -> dict[str, torch.Tensor]:
    """Keep the first `coeffs` SH coefficients above band 0 (a lower degree), moments too."""
    params["shN"] = params["shN"].detach()[:, :coeffs].contiguous().requires_grad_(True)
    opt.params = params
    opt.m["shN"] = opt.m["shN"][:, :coeffs].contiguous()
    opt.v["shN"] = opt.v["shN"][:, :coeffs].contiguous()
    return params
