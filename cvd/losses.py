"""Loss functions: pure, batched, shapes in the docstrings."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .geometry import in_image, pixel_grid, reproject, sample
from .models.base import disparity_to_depth, disparity_to_inverse_depth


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


def relative_l1_loss(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """AbsRel, mean |s * pred - gt| / gt, with each image's scale s the median ratio gt / pred
    (not differentiated), averaged over the batch. Unlike the log loss it grows linearly with an
    over-estimate, so hedging an unsure region towards far depth costs what the metric charges.

    Args:
        pred, gt: (B, H, W) positive depths; mask: (B, H, W) bool.
    """
    ratio = gt / pred.clamp_min(1e-6)
    scale = torch.stack([r[m].median() if m.any() else r.new_ones(()) for r, m in zip(ratio.detach(), mask)])
    err = torch.where(mask, (pred * scale.view(-1, 1, 1) - gt).abs() / gt.clamp_min(1e-6), torch.zeros_like(pred))
    return (err.flatten(1).sum(1) / mask.flatten(1).sum(1).clamp_min(1)).mean()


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


# --- Monodepth-style stereo self-supervision (``cvd train-prior --data stereo``) --------------

STEREO_MAX_DISPARITY = 0.3  # a sigmoid of 1 is a disparity of 0.3 x the image width (Monodepth)


def warp_horizontal(image: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
    """Sample (B, C, H, W) ``image`` at x - disparity * W, per pixel.

    ``disparity``: (B, 1, H, W) as a fraction of the width. Warping the right
    image with the left disparity reconstructs the left image.
    """
    B, _, H, W = image.shape
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, H, device=image.device, dtype=image.dtype),
                            torch.linspace(-1, 1, W, device=image.device, dtype=image.dtype), indexing="ij")
    grid = torch.stack([xs.expand(B, H, W) - 2 * disparity[:, 0] * W / max(W - 1, 1), ys.expand(B, H, W)], -1)
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=True)


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) structural similarity over 3x3 windows (edges replicated), same size."""
    c1, c2 = 0.01**2, 0.03**2
    pool = lambda t: F.avg_pool2d(F.pad(t, (1, 1, 1, 1), mode="replicate"), 3, 1)
    mu_x, mu_y = pool(x), pool(y)
    sx = pool(x * x) - mu_x**2
    sy = pool(y * y) - mu_y**2
    sxy = pool(x * y) - mu_x * mu_y
    return ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sx + sy + c2))


def photometric_error(reconstructed: torch.Tensor, target: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """Per pixel alpha * (1 - SSIM) / 2 + (1 - alpha) * L1, averaged over channels: (B, C, H, W) -> (B, 1, H, W)."""
    s = ((1 - ssim(reconstructed, target)) / 2).clamp(0, 1).mean(1, keepdim=True)
    return alpha * s + (1 - alpha) * (reconstructed - target).abs().mean(1, keepdim=True)


def appearance_loss(reconstructed: torch.Tensor, target: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """Mean :func:`photometric_error` of (B, C, H, W) images."""
    return photometric_error(reconstructed, target, alpha).mean()


def edge_aware_smoothness(disparity: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Mean |grad d| * exp(-|grad I|) of (B, 1, H, W) disparity and (B, C, H, W) image."""
    dx = (disparity[..., 1:] - disparity[..., :-1]).abs()
    dy = (disparity[..., 1:, :] - disparity[..., :-1, :]).abs()
    wx = torch.exp(-(image[..., 1:] - image[..., :-1]).abs().mean(1, keepdim=True))
    wy = torch.exp(-(image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True))
    mean = lambda t: t.sum() / max(t.numel(), 1)  # a 1-pixel-high coarse scale has no vertical gradient
    return mean(dx * wx) + mean(dy * wy)


def stereo_losses(disp_left: torch.Tensor, disp_right: torch.Tensor, left: torch.Tensor, right: torch.Tensor,
                  smoothness_weight: float = 0.1, lr_weight: float = 1.0) -> dict[str, torch.Tensor]:
    """Monodepth losses at one scale, both views.

    Args:
        disp_left, disp_right: (B, 1, h, w) disparities as fractions of the width
            (left-to-right and right-to-left); left, right: (B, 3, H, W) rectified images
            (resized to (h, w) here).
    Returns:
        appearance, smoothness, left_right and their weighted ``total``.
    """
    size = disp_left.shape[-2:]
    L = F.interpolate(left, size=size, mode="area") if left.shape[-2:] != size else left
    R = F.interpolate(right, size=size, mode="area") if right.shape[-2:] != size else right
    left_rec = warp_horizontal(R, disp_left)
    right_rec = warp_horizontal(L, -disp_right)
    appearance = appearance_loss(left_rec, L) + appearance_loss(right_rec, R)
    smooth = edge_aware_smoothness(disp_left, L) + edge_aware_smoothness(disp_right, R)
    lr = ((disp_left - warp_horizontal(disp_right, disp_left)).abs().mean()
          + (disp_right - warp_horizontal(disp_left, -disp_right)).abs().mean())
    return {"appearance": appearance, "smoothness": smooth, "left_right": lr,
            "total": appearance + smoothness_weight * smooth + lr_weight * lr}


def monocular_video_losses(disparities: list[torch.Tensor], target: torch.Tensor, sources: list[torch.Tensor],
                           K: torch.Tensor, source_from_target: list[torch.Tensor],
                           smoothness_weight: float = 1e-3) -> dict[str, torch.Tensor]:
    """Monodepth2-style self-supervision of a target frame by its neighbours, averaged over scales.

    Every scale's disparity is upsampled to the input size; each source is warped into the
    target with the depth and relative pose; the photometric error (0.85 SSIM + 0.15 L1) takes
    the per-pixel minimum over sources, and pixels whose un-warped error is lower (no motion
    relative to the camera) are auto-masked. Edge-aware smoothness of the mean-normalised
    inverse depth at each scale's own resolution, weighted by ``smoothness_weight`` / 2^scale.

    Args:
        disparities: normalised disparities (B, 1, h_k, w_k), finest first; target: (B, 3, H, W);
        sources: (B, 3, H, W) each; K: (B, 3, 3) at (H, W); source_from_target: (B, 4, 4) each.
    Returns:
        photometric, smoothness, their weighted ``total`` and ``auto_mask`` (share of pixels kept).
    """
    H, W = target.shape[-2:]
    identity = torch.cat([photometric_error(s, target) for s in sources], 1).amin(1, keepdim=True)
    identity = identity + 1e-5 * torch.randn_like(identity)  # break ties on static pixels (Monodepth2)
    photo_total = smooth_total = kept_total = target.new_zeros(())
    for level, disp in enumerate(disparities):
        depth = disparity_to_depth(F.interpolate(disp, size=(H, W), mode="bilinear", align_corners=False))[:, 0]
        errors = []
        for src, T in zip(sources, source_from_target):
            uv, z = reproject(depth, K, K, T)
            err = photometric_error(sample(src, uv), target)
            errors.append(torch.where(((z > 0) & in_image(uv, H, W))[:, None], err, torch.full_like(err, 1e3)))
        reprojection = torch.cat(errors, 1).amin(1, keepdim=True)
        keep = (reprojection < identity).to(target.dtype)
        photo_total = photo_total + (reprojection * keep).sum() / keep.sum().clamp(min=1)
        inverse = disparity_to_inverse_depth(disp)
        small = F.interpolate(target, size=disp.shape[-2:], mode="area")
        smooth_total = smooth_total + edge_aware_smoothness(inverse / inverse.mean((2, 3), keepdim=True), small) / 2**level
        kept_total = kept_total + keep.mean()
    n = len(disparities)
    photo, smooth = photo_total / n, smooth_total / n
    return {"photometric": photo, "smoothness": smooth, "auto_mask": kept_total / n,
            "total": photo + smoothness_weight * smooth}
