"""Loss functions: pure, batched, shapes in the docstrings."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def scale_invariant_log_loss(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, lam: float = 0.85) -> torch.Tensor:
    """Eigen et al.'s scale-invariant loss on log depth, averaged over the batch.

    Args:
        pred, gt: (B, H, W) positive depths; mask: (B, H, W) bool.
        lam: 1 is fully scale invariant, 0 is plain log-MSE.
    """
    g = torch.where(mask, torch.log(pred.clamp_min(1e-6)) - torch.log(gt.clamp_min(1e-6)), torch.zeros_like(pred))
    n = mask.flatten(1).sum(1).clamp_min(1)
    mean = g.flatten(1).sum(1) / n
    mean_sq = (g**2).flatten(1).sum(1) / n
    return (mean_sq - lam * mean**2).mean()


def gradient_matching_loss(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, scales: int = 4) -> torch.Tensor:
    """Multi-scale gradient matching of the log-depth difference (MiDaS-style).

    Args:
        pred, gt: (B, H, W) positive depths; mask: (B, H, W) bool.
    """
    r = torch.where(mask, torch.log(pred.clamp_min(1e-6)) - torch.log(gt.clamp_min(1e-6)), torch.zeros_like(pred))
    m = mask.float()
    total = pred.new_zeros(())
    for k in range(scales):
        step = 2**k
        rk, mk = r[:, ::step, ::step], m[:, ::step, ::step]
        gx = (rk[:, :, 1:] - rk[:, :, :-1]).abs() * mk[:, :, 1:] * mk[:, :, :-1]
        gy = (rk[:, 1:] - rk[:, :-1]).abs() * mk[:, 1:] * mk[:, :-1]
        total = total + (gx.sum() + gy.sum()) / mk.sum().clamp_min(1)
    return total / scales


def downsample_depth(depth: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Area-average (B, H, W) depth in log space to ``size``; returns (depth, valid mask).

    Invalid pixels (depth <= 0) are left out of the average.
    """
    valid = (depth > 0).float()[:, None]
    logd = torch.log(depth.clamp_min(1e-6))[:, None] * valid
    num = F.adaptive_avg_pool2d(logd, size)
    den = F.adaptive_avg_pool2d(valid, size)
    out = torch.exp(num / den.clamp_min(1e-6))[:, 0]
    return out, den[:, 0] > 0.999
