"""Loss functions: pure, batched, shapes in the docstrings."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .geometry import in_image, pixel_grid, reproject, sample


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


def robust(residual: torch.Tensor, scale: float = 0.0) -> torch.Tensor:
    """Cauchy-like robust penalty ``c * log(1 + r / c)`` of non-negative residuals
    (identity when ``scale`` is 0): ~r for small r, grows only logarithmically
    for outliers, so a few bad flow vectors cannot dominate a pair."""
    if scale <= 0:
        return residual
    return scale * torch.log1p(residual / scale)


def geometric_pair_losses(
    depth_i: torch.Tensor,
    depth_j: torch.Tensor,
    flow_ij: torch.Tensor,
    mask_ij: torch.Tensor,
    K_i: torch.Tensor,
    K_j: torch.Tensor,
    j_from_i: torch.Tensor,
    robust_scale: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Consistent Video Depth's spatial and disparity losses of pairs (i -> j).

    For a pixel x of frame i with valid flow, p = project(K_j, j_from_i * unproject(x, D_i(x))),
    z its depth in camera j and f = x + flow_ij(x):
    spatial = ||p - f||_2 (pixels); disparity = fx_i * |1 / z - 1 / D_j(f)| (D_j bilinear).

    Args:
        depth_i, depth_j: (B, H, W) depths; flow_ij: (B, H, W, 2); mask_ij: (B, H, W) bool;
        K_i, K_j: (B, 3, 3); j_from_i: (B, 4, 4); robust_scale: see :func:`robust`.
    Returns:
        spatial, disparity: (B,) means over valid pixels; valid: (B, H, W) pixels used
        (flow mask, in front of camera j, landing inside image j).
    """
    B, H, W = depth_i.shape
    uv, z = reproject(depth_i, K_i, K_j, j_from_i)
    target = pixel_grid(H, W, depth_i.device, depth_i.dtype) + flow_ij
    d_j = sample(depth_j[:, None], target)[:, 0]
    valid = mask_ij & (z > 1e-3) & in_image(target, *depth_j.shape[-2:]) & (d_j > 1e-3)
    spatial = robust(torch.linalg.vector_norm(uv - target, dim=-1), robust_scale)
    fx = K_i[:, 0, 0].view(B, 1, 1)
    disparity = robust(fx * (1.0 / z.clamp_min(1e-3) - 1.0 / d_j.clamp_min(1e-3)).abs(), robust_scale)
    n = valid.flatten(1).sum(1).clamp_min(1)
    zero = torch.zeros_like(spatial)
    return (torch.where(valid, spatial, zero).flatten(1).sum(1) / n,
            torch.where(valid, disparity, zero).flatten(1).sum(1) / n, valid)
