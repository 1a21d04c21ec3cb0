"""Pieces of the fine-tuning stage: the prior's disparity fit, the warm-start schedule."""

import pytest
import torch

from cvd.finetune import fit_inverse_depth, warm_start_lr


def test_prior_fit_recovers_scale_and_shift_in_disparity():
    torch.manual_seed(0)
    prior = 0.5 + 4 * torch.rand(32, 48)
    depth = 1.0 / (2.0 / prior + 0.1)
    mask = torch.rand(32, 48) < 0.5
    fitted = fit_inverse_depth(prior, torch.where(mask, depth, torch.nan), mask)
    torch.testing.assert_close(fitted, depth, rtol=1e-4, atol=1e-5)  # also where the mask is off
    few = torch.zeros_like(mask)
    few[0, :10] = True
    assert torch.equal(fit_inverse_depth(prior, depth, few), prior)  # too few pixels: unchanged
    assert torch.equal(fit_inverse_depth(prior, 1.0 / (-1.0 / prior + 5), mask), prior)  # reversed order: unchanged


def test_warm_start_lr_warms_up_then_decays_to_five_percent():
    steps, peak = 300, 3e-3
    lrs = [warm_start_lr(s, steps, peak) for s in range(steps)]
    assert lrs[0] == pytest.approx(peak / 30) and lrs[29] == pytest.approx(peak)
    assert all(a <= b for a, b in zip(lrs[:30], lrs[1:30]))  # warm-up rises
    assert all(a >= b for a, b in zip(lrs[30:], lrs[31:]))  # then falls
    assert lrs[-1] == pytest.approx(0.05 * peak, rel=1e-3)
    short = [warm_start_lr(s, 20, peak) for s in range(20)]  # a short warm start stays gentler
    assert max(short) == pytest.approx(peak * 20 / 150) and short[-1] < 0.1 * max(short)
