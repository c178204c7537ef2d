"""The auto rules on synthetic curves, without training: each rule's input (curve points, budgets) and its
decision. A point is one held-out evaluation: t (training seconds), psnr (full resolution), n_gaussians and,
where rules judge at the resolution trained, judge_scale and judge_psnr."""

from __future__ import annotations

import math

import pytest
import torch

from worker.gaussians import rules
from worker.gaussians.config import GrowthConfig
from worker.gaussians.sh_pruning import sparse_sh_rows
from worker.gaussians.strategy import BudgetedGrowth


def pt(t, psnr, n=1000, scale=None, judged=None):
    p = {"t": t, "step": int(t * 10), "psnr": psnr, "n_gaussians": n}
    if scale is not None:
        p.update(judge_scale=scale, judge_psnr=psnr if judged is None else judged)
    return p


def test_growth_freezes_where_a_window_of_growth_gains_under_the_bar():
    gate = rules.GrowthGate(min_db=0.1, window=2, patience=1, judge="train", until_frac=0.5)
    curve = [pt(1, 20, 300, 0.5), pt(2, 21, 400, 0.5), pt(3, 22, 500, 0.5)]
    assert gate.decide(curve, n=500, budget=5000, f=0.2, full_res_at=lambda t: False) is None
    assert gate.record["misses"] == 0  # +2 dB over two rounds: growth pays
    curve += [pt(4, 22.05, 600, 0.5), pt(5, 22.1, 700, 0.5)]  # +0.1 over two rounds: under 2 × 0.1
    assert gate.decide(curve, n=700, budget=5000, f=0.3, full_res_at=lambda t: False) == "psnr"
    assert gate.stopped == "psnr" and gate.record["n"] == 700 and gate.record["grew_from"] == 500
    # decided once
    assert gate.decide(curve + [pt(6, 22, 700, 0.5)], n=700, budget=700, f=0.3, full_res_at=lambda t: False) is None


def test_growth_reads_no_window_across_a_change_of_resolution_nor_a_flat_count():
    gate = rules.GrowthGate(min_db=0.1, window=1, judge="train", until_frac=0.5)
    across = [pt(1, 20, 300, 0.25), pt(2, 20, 400, 0.5)]
    assert gate.decide(across, 400, 5000, 0.2, lambda t: False) is None and not gate.stopped
    flat = [pt(1, 20, 400, 0.5), pt(2, 20, 400, 0.5)]
    assert gate.decide(flat, 400, 5000, 0.2, lambda t: False) is None and not gate.stopped
    # judged at full resolution: a window counts only where both ends trained at full resolution
    full = rules.GrowthGate(min_db=0.1, window=1, judge="full", until_frac=0.5)
    curve = [pt(1, 20, 300), pt(2, 20, 400)]
    assert full.decide(curve, 400, 5000, 0.2, full_res_at=lambda t: t >= 2) is None
    assert full.decide(curve, 400, 5000, 0.2, full_res_at=lambda t: True) == "psnr"


def test_growth_near_its_ceiling_or_past_its_schedule_is_not_frozen_by_the_psnr_rule():
    gate = rules.GrowthGate(min_db=0.1, window=1, judge="full", until_frac=0.5)
    curve = [pt(1, 20, 900), pt(2, 20, 960)]
    # a freeze would save less than the window grew (60 of headroom, 60 grown)
    assert gate.decide(curve, 960, 1020, 0.2, lambda t: True) is None and gate.record["near_ceiling"] == 1
    gate.decide(curve, 1000, 1020, 0.2, lambda t: True)
    assert gate.stopped == "budget"  # within 2 % of the budget
    late = rules.GrowthGate(min_db=0.1, window=1, until_frac=0.5)
    late.decide(curve, 960, 5000, 0.5, lambda t: True)
    assert late.stopped == "schedule"


def test_full_resolution_comes_early_on_a_gap_or_a_flat_window():
    def scale(p):
        return p.get("judge_scale", 0.5)

    gap = rules.ResolutionGate(gap_db=2.0, gap_from=0.25, window=2)
    curve = [pt(1, 25, scale=0.5, judged=26), pt(2, 25.5, scale=0.5, judged=27), pt(3, 26, scale=0.5, judged=28.5)]
    assert gap.decide(curve, f=0.2, step=30, scale_now=0.5, trained_scale=scale) is None  # before gap_from
    sw = gap.decide(curve, f=0.3, step=30, scale_now=0.5, trained_scale=scale)
    assert sw["rule"] == "gap" and sw["gap_db"] == pytest.approx(2.5)
    flat = rules.ResolutionGate(switch_db=0.0, window=2)
    rising = [pt(1, 25, scale=0.5), pt(2, 25.3, scale=0.5), pt(3, 25.6, scale=0.5)]
    assert flat.decide(rising, 0.3, 30, 0.5, scale) is None
    falling = rising + [pt(4, 25.4, scale=0.5), pt(5, 25.5, scale=0.5)]
    assert flat.decide(falling, 0.3, 50, 0.5, scale)["rule"] == "gain"
    # at full resolution already, or across a change of scale: nothing to decide
    assert rules.ResolutionGate(window=2).decide(falling, 0.3, 50, 1.0, scale) is None
    mixed = [pt(1, 25, scale=0.25), pt(2, 25, scale=0.5), pt(3, 24, scale=0.5)]
    assert rules.ResolutionGate(window=2).decide(mixed, 0.3, 30, 0.5, scale) is None


def test_the_time_check_extends_once_where_psnr_still_climbs_after_growth():
    def full(p):
        return 1.0

    check = rules.TimeCheck(min_db=0.17, extend_to=1.48, cap=888, window=2)
    curve = [pt(100, 30), pt(150, 30.5), pt(200, 31)]
    assert check.decide(curve, 0.5, planned=600, grown_at=None, scale_now=1.0, trained_scale=full) is None
    assert check.decide(curve, 0.5, 600, grown_at=120, scale_now=1.0, trained_scale=full) is None  # window starts earlier
    ext = check.decide(curve, 0.5, 600, grown_at=100, scale_now=1.0, trained_scale=full)
    assert ext["extended"] and ext["gain_db"] == pytest.approx(0.5) and ext["until"] == 888  # capped
    assert check.decide(curve, 0.6, 888, 100, 1.0, full) is None  # once
    slow = rules.TimeCheck(min_db=0.17, extend_to=1.48, cap=888, window=2)
    ext = slow.decide([pt(100, 30), pt(150, 30.1), pt(200, 30.2)], 0.5, 300, 100, 1.0, full)
    assert not ext["extended"] and "until" not in ext
    # the planned time is the cap already: no estimate to correct
    assert rules.TimeCheck(0.17, 1.48, 300, 2).decide(curve, 0.5, 300, 100, 1.0, full) is None


def test_a_plateau_is_a_window_without_gain_at_one_scale():
    p = rules.Plateau(min_db=0.05, patience=3, judge="train")
    assert not p.decide([pt(i, 30 + 0.01 * i, scale=1.0) for i in range(3)])  # too few points
    assert p.decide([pt(i, 30 + 0.01 * i, scale=1.0) for i in range(4)])
    assert not p.decide([pt(i, 30 + 0.1 * i, scale=1.0) for i in range(4)])
    assert not p.decide([pt(0, 30, scale=0.5)] + [pt(i, 30, scale=1.0) for i in range(1, 4)])


def test_divergence_is_a_fall_under_the_best_and_returns_are_bounded():
    d = rules.Divergence(drop_db=3.0, max_returns=2, save_every=60)
    curve = [pt(1, 20), pt(2, 25), pt(3, 21.5)]
    assert d.diverged(curve, 21.5) and not d.diverged(curve[:2] + [pt(3, 22.5)], 22.5)
    assert d.diverged(curve, float("nan"))
    assert d.keep([pt(1, 20), pt(2, 25)], 25, elapsed=10)  # a new best, nothing saved yet
    d.good_t = 10
    assert not d.keep([pt(1, 20), pt(2, 26)], 26, elapsed=30)  # the saved state is under a minute old
    assert d.keep([pt(1, 20), pt(2, 26)], 26, elapsed=75)
    assert d.may_return()
    d.returns = [{}, {}]
    assert not d.may_return()
    assert not rules.Divergence(drop_db=0, max_returns=3, save_every=60).diverged(curve, float("nan"))


def test_sh_pruning_keeps_the_lowest_degree_under_the_bar():
    psnr = {3: 30.0, 2: 29.99, 1: 29.97, 0: 29.5}
    assert rules.keep_degree(30.0, psnr.get, 3, 0.05, all_or_none=False) == (1, pytest.approx(0.03))
    assert rules.keep_degree(30.0, psnr.get, 3, 0.05, all_or_none=True) == (3, 0.0)  # degree 0 costs 0.5
    share, tried = rules.first_share((0.9, 0.5, 0.99), {0.5: 0.3, 0.9: 0.04, 0.99: 0.01}.get, 0.05)
    assert share == 0.9 and list(tried) == ["0.5", "0.9"]
    assert rules.first_share((0.5,), lambda s: 1.0, 0.05)[0] is None


def test_sparse_sh_rows_are_the_fewest_holding_the_share():
    w = torch.tensor([1.0, 1.0, 1.0, 1.0])
    shN = torch.zeros(4, 3, 3)
    shN[1] = 2.0  # energy 4 × 9 = 36
    shN[3] = 1.0  # 9
    assert sparse_sh_rows(w, shN, 0.5).tolist() == [1]
    assert sorted(sparse_sh_rows(w, shN, 0.99).tolist()) == [1, 3]
    assert sparse_sh_rows(w, torch.zeros(4, 3, 3), 0.9).numel() == 0


def test_validation_views_rejoin_only_once_every_rule_that_reads_them_decided():
    assert rules.rejoin_due(0.9, 0.85, growth_done=True, time_decided=True, sh_decided=True)
    assert not rules.rejoin_due(0.8, 0.85, True, True, True)
    assert not rules.rejoin_due(0.9, 0.85, True, False, True)
    assert not rules.rejoin_due(0.9, 0.85, False, True, True)


def test_budgeted_growth_follows_its_schedule_and_evaluates_before_a_densification():
    g = BudgetedGrowth(GrowthConfig(densify_every=100, densify_from_step=50, densify_until_frac=0.5), n=10)
    assert g.target(1000, 0.0) == 150 and g.target(1000, 0.5) == 1000
    assert g.target(1000, 0.125) == int(1000 * (0.15 + 0.85 * math.sqrt(0.25)))
    assert g.due(100, 0.2) and not g.due(150, 0.2) and not g.due(100, 0.5) and not g.due(0, 0.0)
    phases = [s for s in range(50, 400) if g.eval_phase(s, 0.2, stopped=False)]
    assert phases == [99, 199, 299, 399]  # the step before each densification
    assert g.eval_phase(150, 0.2, stopped=True) and g.eval_phase(150, 0.6, stopped=False)
