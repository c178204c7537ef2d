"""Pruning the view-dependent colour (SH bands) where the held-out views do not need it: the decision is
rules.keep_degree / rules.first_share on measured held-out losses; this module measures and carries it out.
The bands are zero-mean over the sphere, so each one dropped leaves its least-squares flat colour."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import torch

from worker.gaussians import ops, rules
from worker.gaussians.backends import render

if TYPE_CHECKING:
    from worker.gaussians.trainer import Trainer


def contributions(tr: Trainer, scale: float) -> torch.Tensor:
    """Each gaussian's summed blending weight (Σ over pixels of α·T) over up to contribution_views training
    views at `scale`: the gradient of the image's sum with respect to a flat colour, which enters the image
    linearly (image = Σ weight × colour), so one backward pass per view gives every weight."""
    cams, _ = tr.views.level(scale)
    k = min(len(cams), max(1, tr.cfg.model.contribution_views))
    p = {key: v.detach() for key, v in tr.params.items()}
    sh0 = torch.zeros_like(p["sh0"]).requires_grad_(True)  # colour 0.5 everywhere: no clamp is active
    acc = torch.zeros(tr.n)
    for i in [i * len(cams) // k for i in range(k)]:
        pv = tr.poses.moved(i, p, grad=False)[0] if tr.poses is not None else p
        img, _ = render({**pv, "sh0": sh0}, tr.camt(cams[i], scale), tr.backend, torch.zeros(3, device=tr.dev), 0)
        img[..., 0].sum().backward()
        acc += sh0.grad[:, 0, 0].detach().cpu()
        sh0.grad = None
    return acc


def sparse_sh_rows(weight: torch.Tensor, shN: torch.Tensor, share: float) -> torch.Tensor:
    """The fewest gaussians whose view-dependent energy (blending weight × |SH coefficients|²: the squared
    colour the bands add, summed over the pixels a gaussian covers) reaches `share` of the total, largest
    first."""
    e = weight.clamp_min(0) * shN.reshape(len(shN), -1).pow(2).sum(1)
    order = torch.argsort(e, descending=True)
    c = torch.cumsum(e[order].double(), 0)
    if len(c) == 0 or c[-1] <= 0:
        return order[:0]
    m = int(torch.searchsorted(c, share * c[-1]).item()) + 1
    return order[: min(m, len(order))]


@torch.no_grad()
def prune_sh(tr: Trainer) -> None:
    """Drops the top SH bands while the held-out subset loses less than sh_prune_db against the full degree
    (measured, not guessed); with sh_sparse_shares, keeps all the bands on the fewest gaussians that need
    them and none elsewhere."""
    m = tr.cfg.model
    deg = tr.sh_degree(tr.fraction())
    if deg == 0 or not tr.held.cams:
        return
    sparse = bool(m.sh_sparse_shares)
    with tr.timer("sh_prune"):
        last = tr.curve[-1] if tr.curve else None  # the loop's last evaluation measured the full degree
        full = last["psnr"] if last and last["step"] == tr.step else tr.subset_psnr(deg)
        keep, cost = rules.keep_degree(full, tr.subset_psnr, deg, m.sh_prune_db, all_or_none=sparse)
    tr.sh_pruning = {"from": deg, "to": keep, "cost_db": round(cost, 4), "bar_db": m.sh_prune_db}
    if sparse and keep > 0:
        t0 = time.perf_counter()
        with tr.timer("sh_prune"):
            tr.sh_pruning.update(_sparsify(tr, full))
        tr.elapsed += time.perf_counter() - t0  # training work (a contribution pass)
    tr.sh_cap = keep  # a band the schedule has not switched on yet stays off: it was not judged
    k = (keep + 1) ** 2 - 1
    if tr.params["shN"].shape[1] != k:  # bands above a kept degree that were never on are dropped too
        tr.params = ops.truncate_sh(tr.params, tr.opt, k)


@torch.no_grad()
def _sparsify(tr: Trainer, full_psnr: float) -> dict[str, Any]:
    """The smallest share whose held-out loss is under sh_prune_db keeps its bands (its rows moved first, so
    the exports write the bands for them alone); the other rows become view-independent (coefficients and
    moments zero, gradients zeroed every step). No share passing: every gaussian keeps its bands."""
    # a ranking needs no full-resolution pass: half resolution at most
    with torch.enable_grad():
        weight = contributions(tr, tr.floor_scale(min(tr.res_scale(tr.fraction()), 0.5)))
    shN = tr.params["shN"]
    dense = shN.detach().clone()

    def loss_at(share: float) -> float:
        off = torch.ones(tr.n, dtype=torch.bool)
        off[sparse_sh_rows(weight, dense.cpu(), share)] = False
        shN[off.to(shN.device)] = 0.0
        loss = full_psnr - tr.subset_psnr()
        shN.copy_(dense)
        return loss

    kept, tried = rules.first_share(tr.cfg.model.sh_sparse_shares, loss_at, tr.cfg.model.sh_prune_db)
    if kept is None:
        return {"mode": "dense", "tried_db": tried}
    rows = sparse_sh_rows(weight, dense.cpu(), kept)
    rest = torch.ones(tr.n, dtype=torch.bool)
    rest[rows] = False
    tr.params = ops.keep_rows(tr.params, tr.opt, torch.cat([rows, torch.nonzero(rest).squeeze(1)]))
    tr.strategy.reset(tr.n)
    n = len(rows)
    for t in (tr.params["shN"], tr.opt.m["shN"], tr.opt.v["shN"]):
        t[n:] = 0.0
    tr.sh_rows = n
    return {"mode": "sparse", "share": kept, "rows": n, "of": tr.n, "tried_db": tried,
            "sparse_cost_db": tried[str(kept)]}
