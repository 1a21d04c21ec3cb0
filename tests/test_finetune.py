"""Pieces of the fine-tuning stage: the prior's disparity fit."""

import torch

from cvd.finetune import fit_inverse_depth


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
